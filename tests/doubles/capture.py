"""Test double of OpenCV's V4L2 capture (``cv2.VideoCapture(dev, cv2.CAP_V4L2)``) on a frame grabber.

``FakeGrabber`` is the device as the kernel presents it; ``FakeGrabber.open`` replaces ``cv2.VideoCapture``
(tests monkeypatch it). What it does follows OpenCV's ``modules/videoio/src/cap_v4l.cpp`` and V4L2:

- frames are captured at ``fps`` from the first read (``VIDIOC_STREAMON``), stamped with the capture time on
  CLOCK_MONOTONIC (``time.monotonic``), and can be dequeued ``latency_s`` later (the transfer);
- the driver grants ``max(requested, min_buffers)`` buffers (``VIDIOC_REQBUFS`` may give more than asked) and
  OpenCV still reports the requested count in ``CAP_PROP_BUFFERSIZE``; a frame that finds every buffer full is
  dropped by the device, so a reader that pauses gets the *oldest* frames (FIFO);
- ``read`` re-queues the previous buffer and dequeues the oldest filled one, waiting in ``select`` up to
  ``select_timeout_s`` (``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT``, 10 s by default; the first grab skips one frame);
  ``CAP_PROP_POS_MSEC`` is the dequeued buffer's timestamp in ms (0 before the first frame);
- ``set`` returns False for what the backend does not do (``CAP_PROP_READ_TIMEOUT_MSEC``, a buffer count outside
  1..10, a pixel format the device lacks, BGR conversion of a format OpenCV cannot convert); a size or rate the
  device lacks is taken and adjusted (``VIDIOC_S_FMT`` / ``S_PARM`` succeed with other values), as the read-back
  shows;
- ``stall()`` stops the frames (a grabber that loses its input signal), ``lose(k)`` drops frame k on the device,
  ``unplug()`` / ``replug()`` take the device node away and back (reads then fail at once: ENODEV).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: OpenCV's MAX_V4L_BUFFERS: CAP_PROP_BUFFERSIZE outside 1..10 is refused
MAX_V4L_BUFFERS = 10
#: pixel formats OpenCV's V4L2 backend converts to BGR (a subset of convertableToRgb())
CONVERTIBLE = frozenset({"GREY", "YUYV", "UYVY", "MJPG", "RGB3", "BGR3", "NV12", "YU12"})


def fourcc(code: str) -> int:
    return cv2.VideoWriter_fourcc(*code)


def frame_number(image: np.ndarray) -> int:
    """The frame number a ``FakeGrabber`` wrote into row 0, columns 0..3 of its picture (grey or BGR)."""
    row = np.asarray(image)[0, :4]
    if row.ndim == 2:
        row = row[:, 0]
    return int.from_bytes(row.astype(np.uint8).tobytes(), "little")


@dataclass(frozen=True)
class GrabberSpec:
    """What the device is: picture size (rows, cols), frame rate, pixel formats and rates it offers, the buffers
    the driver grants at least, the transfer latency, OpenCV's select() timeout, and whether VIDIOC_REQBUFS
    refuses any buffer count but its own (``set`` then says False)."""

    shape: tuple[int, int] = (48, 64)
    fps: float = 50.0
    formats: tuple[str, ...] = ("GREY", "YUYV", "Y12 ")
    rates: tuple[float, ...] = (25.0, 30.0, 50.0)
    min_buffers: int = 4
    latency_s: float = 0.004
    select_timeout_s: float = 1.0
    fixed_buffer_count: bool = False


class FakeGrabber:
    """A V4L2 capture device at ``path`` (a file the test creates: the device node), as ``spec`` describes it
    (keyword arguments replace the spec's fields: ``FakeGrabber(path, fps=25.0)``)."""

    def __init__(self, path: Path, spec: GrabberSpec | None = None, **changes: Any) -> None:
        self.path = Path(path)
        self.path.write_text("fake V4L2 device node")
        self.spec = replace(spec or GrabberSpec(), **changes)
        self.fps = self.spec.fps  #: the nominal frame rate (a capture keeps its own, VIDIOC_S_PARM may change it)
        self.lock = threading.Lock()
        self.stalls: list[list[float | None]] = []  #: [start, end] of each stall (end None: still stalled)
        self.lost: set[int] = set()
        self.plugged = True
        self.generation = 0  #: bumped by unplug(): captures opened before are dead
        self.opened = 0
        self.device_drops = 0  #: frames dropped because every buffer was full
        self.last_capture: FakeCapture | None = None  #: the capture opened last

    # -- what a test does to it --------------------------------------------------------------------------
    def stall(self) -> None:
        with self.lock:
            self.stalls.append([time.monotonic(), None])

    def resume(self) -> None:
        with self.lock:
            self.stalls[-1][1] = time.monotonic()

    def stalled_at(self, t: float) -> bool | None:
        """None: a frame captured at ``t`` is sent; True: it is not, and the stall goes on; False: never sent."""
        for start, end in self.stalls:
            if start is not None and t >= start and (end is None or t < end):
                return end is None
        return None

    def lose(self, *frames: int) -> None:
        with self.lock:
            self.lost.update(frames)

    def unplug(self) -> None:
        with self.lock:
            self.plugged = False
            self.generation += 1
            self.path.unlink()

    def replug(self) -> None:
        with self.lock:
            self.path.write_text("fake V4L2 device node")
            self.plugged = True

    def open(self, device: object, api: int = cv2.CAP_ANY) -> FakeCapture:
        """Stands in for ``cv2.VideoCapture(device, api)``."""
        ok = str(device) == str(self.path) and self.plugged and os.path.exists(self.path)
        if ok:
            self.opened += 1
        cap = FakeCapture(self, ok)
        if ok:
            self.last_capture = cap
        return cap

    def newest_captured(self) -> int:
        """Number of the frame the device captured last (on the capture opened last)."""
        cap = self.last_capture
        assert cap is not None and cap.t0 is not None
        return int((time.monotonic() - cap.t0) * cap.fps)

    def image(self, k: int) -> np.ndarray:
        img = np.full(self.spec.shape, (17 * k) % 256, np.uint8)
        img[0, :4] = np.frombuffer(int(k).to_bytes(4, "little"), np.uint8)
        return img


class FakeCapture:
    """One open ``VideoCapture`` on a ``FakeGrabber``: its own buffer queue and stream."""

    def __init__(self, dev: FakeGrabber, opened: bool) -> None:
        self._dev = dev
        self._open = opened
        self._generation = dev.generation
        self._fourcc = dev.spec.formats[0]
        self._size = dev.spec.shape
        self._size_set: list[int | None] = [None, None]
        self.fps = dev.fps
        self._requested = 4  # OpenCV's DEFAULT_V4L_BUFFERS
        self._convert = True
        self.t0: float | None = None
        self._next = 0
        self._filled: list[int] = []
        self._held: int | None = None
        self._pos_ms = 0.0
        self.sets: list[tuple[int, float, bool]] = []  #: every set(prop, value) and what it returned

    # -- the device's side ---------------------------------------------------------------------------------
    def _capture_time(self, k: int) -> float:
        assert self.t0 is not None
        return self.t0 + k / self.fps

    def _granted(self) -> int:
        return max(self._requested, self._dev.spec.min_buffers)

    def _arrivals(self, now: float) -> None:
        """Frames whose transfer ended by ``now`` go to free buffers, or are dropped when none is free."""
        dev = self._dev
        while self._capture_time(self._next) + dev.spec.latency_s <= now:
            k, t = self._next, self._capture_time(self._next)
            stalled = dev.stalled_at(t)
            if stalled:
                return  # nothing is captured while the input is stalled
            self._next += 1
            if stalled is False:
                continue  # captured during a stall that ended: never sent
            if k in dev.lost:
                continue
            if len(self._filled) + (self._held is not None) < self._granted():
                self._filled.append(k)
            else:
                dev.device_drops += 1

    def _alive(self) -> bool:
        return self._open and self._dev.plugged and self._generation == self._dev.generation

    # -- cv2.VideoCapture ----------------------------------------------------------------------------------
    def isOpened(self) -> bool:
        return self._open

    def release(self) -> None:
        self._open = False

    def set(self, prop: int, value: float) -> bool:
        ok = self._set(prop, value)
        self.sets.append((prop, value, ok))
        return ok

    def _set(self, prop: int, value: float) -> bool:
        dev = self._dev
        if prop == cv2.CAP_PROP_FOURCC:
            code = int(value).to_bytes(4, "little").decode("ascii", "replace")
            if code not in dev.spec.formats:
                return False
            self._fourcc = code
            return True
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            self._size_set[prop == cv2.CAP_PROP_FRAME_HEIGHT] = round(value)
            w, h = self._size_set
            if w is not None and h is not None:  # both given: VIDIOC_S_FMT adjusts to what the device has
                self._size = (h, w) if (h, w) == dev.spec.shape else dev.spec.shape
                self._size_set = [None, None]
            return True
        if prop == cv2.CAP_PROP_FPS:
            self.fps = min(dev.spec.rates, key=lambda r: abs(r - value))  # VIDIOC_S_PARM picks a supported rate
            return True
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            if not 1 <= round(value) <= MAX_V4L_BUFFERS or dev.spec.fixed_buffer_count:
                return False
            self._requested = round(value)
            return True
        if prop == cv2.CAP_PROP_CONVERT_RGB:
            self._convert = bool(value) and self._fourcc in CONVERTIBLE
            return self._convert or not value
        return False  # CAP_PROP_READ_TIMEOUT_MSEC and the rest: "property is not supported"

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FOURCC:
            return float(fourcc(self._fourcc))
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self._size[1])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self._size[0])
        if prop == cv2.CAP_PROP_FPS:
            return float(self.fps)
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            return float(self._requested)  # what was asked, not what the driver granted
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._pos_ms
        if prop == cv2.CAP_PROP_CONVERT_RGB:
            return float(self._convert)
        return -1.0

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self._alive():
            return False, None  # ENODEV at once
        first = self.t0 is None
        if first:
            self.t0 = time.monotonic()  # VIDIOC_STREAMON
        k = self._dequeue()
        if k is not None and first:
            k = self._dequeue()  # OpenCV skips the first frame ("it is often bad")
        if k is None:
            return False, None
        self._pos_ms = 1000.0 * self._capture_time(k)
        img = self._dev.image(k)
        if self._convert:
            img = np.repeat(img[:, :, None], 3, axis=2)
        return True, img

    def _dequeue(self) -> int | None:
        """QBUF the held buffer, then DQBUF the oldest filled one, waiting in select() up to its timeout."""
        self._held = None
        deadline = time.monotonic() + self._dev.spec.select_timeout_s
        while True:
            with self._dev.lock:
                if not self._alive():
                    return None
                self._arrivals(time.monotonic())
                if self._filled:
                    self._held = self._filled.pop(0)
                    return self._held
            if time.monotonic() >= deadline:
                return None  # select() timeout
            time.sleep(0.001)
