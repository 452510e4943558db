"""``v4l2`` image source: a frame grabber or camera through OpenCV's ``VideoCapture`` (V4L2 backend).

The conversion of what OpenCV hands back (raw GREY, raw YUYV/UYVY, MJPG, BGR) to a 2-D uint8 frame and the
crop of the ultrasound picture inside the grabbed screen is the pure function ``to_gray``.

What OpenCV's V4L2 backend does at run time (``cap_v4l.cpp``), and what this driver does about it:

- ``read`` waits in ``select`` up to ``OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT`` (10 s by default) and ignores
  ``CAP_PROP_READ_TIMEOUT_MSEC`` (its ``set`` returns False). A grabber thread owns the capture and reads in a
  loop; ``grab(timeout_s)`` waits for it with a bound, whatever the backend. The driver sets that variable to
  1 s (unless it is set) so that a stalled device does not hold ``close()`` for 10 s.
- The kernel may grant more buffers than ``CAP_PROP_BUFFERSIZE`` asked (OpenCV reads back what was asked) and
  hands them out oldest first: a reader that pauses gets frames several periods old. The grabber thread drains
  the queue as frames come and keeps only the newest, so ``grab`` always returns the newest frame.
- ``CAP_PROP_POS_MSEC`` on V4L2 is the dequeued buffer's timestamp, on CLOCK_MONOTONIC (``time.monotonic``):
  a frame's time on the run's clock is the clock at the read minus the frame's age at the read, with no offset
  taken from a first frame. Other backends (files, streams) give a media position: mapped onto the clock at the
  first frame served (a video file is played at its own rate, as a live device would deliver it). A stamp that is
  not on that clock or stops increasing switches to the clock for good.
- Every ``cap.set`` is checked: a refused or adjusted format, size, rate or BGR conversion is an error at open;
  a refused buffer count a warning (the grabber thread serves the newest frame anyway).
- With ``reopen``, a grabber that drops off USB (its device node gone, or reads failing) is opened again with
  the same checks; ``grab`` raises ``ImageSourceError`` while it is away.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from usrobot.interfaces import (
    DriverContext,
    DriverError,
    DriverOptions,
    Frame,
    FrameTimeout,
    ImageSource,
    ImageSourceError,
)

log = logging.getLogger(__name__)

#: pixel formats OpenCV hands back unconverted when ``CAP_PROP_CONVERT_RGB`` is off
RAW_FORMATS = frozenset({"GREY", "Y800", "YUYV", "YUY2", "UYVY"})
_BACKENDS = {"v4l2": cv2.CAP_V4L2, "any": cv2.CAP_ANY}


class Crop(BaseModel):
    """Rectangle of the ultrasound picture inside the grabbed image, in pixels: ``{row, col, rows, cols}``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    row: int = Field(ge=0)
    col: int = Field(ge=0)
    rows: int = Field(gt=0)
    cols: int = Field(gt=0)


def fourcc_code(fourcc: str) -> int:
    """OpenCV integer of a four-character code."""
    return cv2.VideoWriter_fourcc(*fourcc)


def fourcc_str(code: float) -> str:
    """Four-character code of OpenCV's ``CAP_PROP_FOURCC`` value."""
    return int(code).to_bytes(4, "little").decode("ascii", errors="replace")


def _flat_to_gray(buf: np.ndarray, fmt: str, shape: tuple[int, int] | None) -> np.ndarray:
    """2-D uint8 picture of a flat byte buffer: MJPG decoded, raw GREY / YUYV / UYVY / BGR of ``shape`` reshaped."""
    if fmt in ("MJPG", "JPEG"):
        gray = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise ImageSourceError(f"corrupt {fmt} frame ({buf.size} bytes)")
        return gray
    if shape is None:
        raise ImageSourceError(f"flat {buf.size}-byte buffer of format {fmt or '?'} and no frame size")
    h, w = shape
    if buf.size == h * w:
        return buf.reshape(h, w)
    if buf.size == 2 * h * w and fmt in ("YUYV", "YUY2", "UYVY"):
        return buf.reshape(h, w, 2)[:, :, 1 if fmt == "UYVY" else 0]
    if buf.size == 3 * h * w:
        return cv2.cvtColor(buf.reshape(h, w, 3), cv2.COLOR_BGR2GRAY)
    raise ImageSourceError(f"{buf.size}-byte buffer does not fit a {h}x{w} {fmt or '?'} frame")


def to_gray(raw: np.ndarray, fourcc: str | None, crop: Crop | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """2-D uint8 picture from a grabbed buffer, cropped.

    ``raw`` is what ``VideoCapture.read`` returned: BGR/BGRA (converted by OpenCV), 2-D (raw GREY),
    ``(h, w, 2)`` (raw YUYV or UYVY: the luma is taken as is), or a flat byte buffer (MJPG, or raw GREY /
    YUYV when ``shape=(rows, cols)`` is given). Raises ``ImageSourceError`` for anything else.
    """
    a = np.asarray(raw)
    if a.dtype != np.uint8:
        raise ImageSourceError(f"grabbed buffer has dtype {a.dtype}, expected uint8")
    fmt = (fourcc or "").upper()
    flat = a.ndim == 1 or (a.ndim == 2 and a.shape[0] == 1)
    if flat:
        gray = _flat_to_gray(a.reshape(-1), fmt, shape)
    elif a.ndim == 2:
        gray = a
    elif a.ndim == 3 and a.shape[2] == 3:
        gray = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    elif a.ndim == 3 and a.shape[2] == 4:
        gray = cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    elif a.ndim == 3 and a.shape[2] == 2:
        gray = a[:, :, 1 if fmt == "UYVY" else 0]
    elif a.ndim == 3 and a.shape[2] == 1:
        gray = a[:, :, 0]
    else:
        raise ImageSourceError(f"grabbed buffer of shape {a.shape} is not an image")
    if crop is not None:
        h, w = gray.shape
        if crop.row + crop.rows > h or crop.col + crop.cols > w:
            raise ImageSourceError(
                f"crop rows {crop.row}..{crop.row + crop.rows}, cols {crop.col}..{crop.col + crop.cols} "
                f"does not fit in the {h}x{w} grabbed image"
            )
        gray = gray[crop.row : crop.row + crop.rows, crop.col : crop.col + crop.cols]
    return np.ascontiguousarray(gray)


#: a kernel timestamp older than this at the read, or in the future, is not on CLOCK_MONOTONIC
MAX_KERNEL_AGE_S = 5.0
#: OpenCV's select() timeout for V4L2 reads (seconds), set at open unless the environment has it
V4L_SELECT_TIMEOUT_S = "1"
#: the first frame at open must come within this long
FIRST_FRAME_TIMEOUT_S = 2.0
#: a read that fails at once (end of a file, a dead device) is retried after at most this long
READ_RETRY_S = 0.05


class FrameTimer:
    """Frame timestamps on the run's clock, and the frames missing between two served ones (gaps > 1.5 periods).

    ``mode`` ``"kernel"``: V4L2 buffer timestamps on CLOCK_MONOTONIC; ``"media"``: a media position (files,
    streams) mapped onto the clock at the first frame; ``"clock"``: the clock at the read. A driver stamp that is
    not usable (not finite, not increasing, not on CLOCK_MONOTONIC) switches to the clock for good."""

    def __init__(self, period_s: float, mode: Literal["kernel", "media", "clock"] = "kernel") -> None:
        self.period_s = period_s
        self.mode = mode
        self.dropped = 0
        self.age_s: float | None = None  #: age of the last kernel-stamped frame when the grabber read it
        self._offset: float | None = None
        self._last_driver: float | None = None
        self._last: float | None = None

    @property
    def source(self) -> str:
        """``"driver"`` while driver timestamps are used, else ``"clock"``."""
        return "clock" if self.mode == "clock" else "driver"

    def _usable(self, driver_s: float | None, mono_s: float) -> bool:
        if (
            driver_s is None
            or not math.isfinite(driver_s)
            or driver_s < 0.0
            or (driver_s == 0.0 and self.mode == "kernel")
        ):
            return False  # V4L2 gives 0 before a first frame
        if self._last_driver is not None and driver_s <= self._last_driver:
            return False
        return self.mode != "kernel" or -1e-3 <= mono_s - driver_s <= MAX_KERNEL_AGE_S

    def stamp(self, driver_s: float | None, mono_s: float, now_s: float) -> float:
        """Timestamp of a frame on the run's clock, from its driver stamp where it has one.

        ``driver_s``: the driver stamp (s; None: none), read at ``time.monotonic() == mono_s`` and at ``now_s`` on the
        run's clock."""
        t = now_s
        if self.mode != "clock":
            if not self._usable(driver_s, mono_s):
                log.warning(
                    "v4l2: driver timestamp %r not usable (%s): timestamps from the clock now", driver_s, self.mode
                )
                self.mode = "clock"
            elif self.mode == "kernel":
                self.age_s = mono_s - driver_s
                t = now_s - self.age_s
                self._last_driver = driver_s
            else:
                if self._offset is None:
                    self._offset = now_s - driver_s
                t = driver_s + self._offset
                self._last_driver = driver_s
        if self._last is not None:
            t = max(t, self._last)
            gap = t - self._last
            if gap > 1.5 * self.period_s:
                self.dropped += round(gap / self.period_s) - 1
        self._last = t
        return t


class V4L2Options(DriverOptions):
    """Options of the V4L2 grabber (keys of the ``image_source:`` block)."""

    model_config = ConfigDict(allow_inf_nan=False)

    device: str | int = "/dev/video0"
    backend: Literal["v4l2", "any"] = "v4l2"
    width_px: int | None = Field(default=None, gt=0, le=16384)
    height_px: int | None = Field(default=None, gt=0, le=16384)
    fps_hz: float | None = Field(default=None, gt=0, le=1000)
    fourcc: str | None = Field(default=None, min_length=4, max_length=4)
    convert_rgb: bool | None = None
    buffer_size: int = Field(default=4, ge=1, le=10)
    crop: Crop | None = None
    timestamps: Literal["driver", "clock"] = "driver"
    max_consecutive_timeouts: int = Field(default=3, ge=1)
    reopen: bool = False
    reopen_interval_s: float = Field(default=1.0, gt=0, le=60)

    @field_validator("fourcc")
    @classmethod
    def _ascii(cls, v: str | None) -> str | None:
        if v is not None and not (v.isascii() and v.isprintable()):
            raise ValueError("fourcc must be four printable ASCII characters, e.g. GREY, YUYV, MJPG")
        return v


@dataclass(frozen=True)
class _Grabbed:
    """What the grabber thread read: the buffer, its number, the driver stamp and when it was read."""

    raw: np.ndarray
    seq: int
    driver_s: float | None
    mono_s: float
    now_s: float


class _Pace:
    """Plays a video file at its own rate: the wait before serving the frame at media position ``pos_s``."""

    def __init__(self) -> None:
        self._start: tuple[float, float] | None = None

    def wait_s(self, mono_s: float, pos_s: float) -> float:
        if self._start is None:
            self._start = (mono_s, pos_s)
        return max(0.0, self._start[0] + (pos_s - self._start[1]) - time.monotonic())


class _CannotOpen(DriverError):
    """The device is missing or busy (may come back), as opposed to refusing the format (will not)."""


class V4L2ImageSource(ImageSource):
    """Frame grabber / camera by OpenCV ``VideoCapture``: a grabber thread keeps the newest frame.

    Grayscale, cropped, kernel-timestamped; bounded grab; optional reopen."""

    description = "V4L2 frame grabber or camera via OpenCV (newest frame, bounded grab, kernel timestamps, reopen)"
    Options = V4L2Options

    def __init__(self, options: V4L2Options, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: V4L2Options = options
        self._period = 1.0 / (options.fps_hz or 25.0)
        self._timer = FrameTimer(self._period, self._timer_mode())
        self._shape: tuple[int, int] | None = None
        self._cond = threading.Condition()
        self._latest: _Grabbed | None = None
        self._seq = 0  # frames the grabber thread read (the next one's number)
        self._served = -1  # number of the last frame served (or checked at open)
        self._first = 0  # number of the first frame after the open check: Frame.index 0
        self._lost: str | None = None
        self._timeouts = 0
        self._skipped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: times the device was opened again after it dropped off
        self.reopen_count = 0

    def _timer_mode(self) -> Literal["kernel", "media", "clock"]:
        if self.options.timestamps == "clock":
            return "clock"
        return "kernel" if self.options.backend == "v4l2" else "media"

    def _device(self) -> str | int:
        dev = self.options.device
        if isinstance(dev, str) and dev.isdigit():
            return int(dev)
        if isinstance(dev, str) and self.options.backend == "any" and not os.path.isabs(dev):
            return os.path.join(self.context.config_dir, dev)
        return dev

    @staticmethod
    def _node_gone(dev: str | int) -> bool:
        return isinstance(dev, str) and "://" not in dev and not os.path.exists(dev)

    # -- open / configure ----------------------------------------------------------------------------
    def _open(self) -> None:
        dev = self._device()
        if self.options.backend == "v4l2":
            os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", V4L_SELECT_TIMEOUT_S)
        cap = self._connect(dev)
        self._stop.clear()
        self._lost = None
        self._thread = threading.Thread(target=self._grab_loop, args=(cap, dev), name="v4l2 grabber", daemon=True)
        self._thread.start()
        try:  # a first frame proves the format converts and the crop fits; it is not served (stale)
            first = self._wait_frame(FIRST_FRAME_TIMEOUT_S)
            if first is None:
                raise ImageSourceError(self._lost or f"no frame within {FIRST_FRAME_TIMEOUT_S:g} s")
            to_gray(first.raw, self.options.fourcc, self.options.crop, self._shape)
        except ImageSourceError as exc:
            self._end_thread()
            raise DriverError(f"v4l2: {dev} opened but gave no usable frame: {exc}") from exc
        self._served = first.seq
        self._first = first.seq + 1
        self._timer = FrameTimer(self._period, self._timer_mode())
        self._timeouts = 0

    def _connect(self, dev: str | int) -> Any:
        """A configured capture on ``dev``; ``_CannotOpen`` if missing or busy, ``DriverError`` if refused."""
        o = self.options
        if self._node_gone(dev):
            raise _CannotOpen(f"v4l2: device {dev} does not exist (grabber unplugged? see `v4l2-ctl --list-devices`)")
        cap = cv2.VideoCapture(dev, _BACKENDS[o.backend])
        if not cap.isOpened():
            cap.release()
            raise _CannotOpen(f"v4l2: cannot open {dev} with the {o.backend} backend (busy, or not a capture device?)")
        try:
            self._configure(cap, dev)
        except Exception:
            cap.release()
            raise
        return cap

    def _configure(self, cap: Any, dev: str | int) -> None:
        """Ask for the configured format, check every ``set`` and read back what the device took."""
        o = self.options
        fmt = o.fourcc.upper() if o.fourcc else None
        convert = o.convert_rgb if o.convert_rgb is not None else fmt not in RAW_FORMATS
        asked: list[tuple[int, float]] = []
        if o.fourcc:
            asked.append((cv2.CAP_PROP_FOURCC, fourcc_code(o.fourcc)))
        if o.width_px:
            asked.append((cv2.CAP_PROP_FRAME_WIDTH, o.width_px))
        if o.height_px:
            asked.append((cv2.CAP_PROP_FRAME_HEIGHT, o.height_px))
        if o.fps_hz:
            asked.append((cv2.CAP_PROP_FPS, o.fps_hz))
        asked += [(cv2.CAP_PROP_BUFFERSIZE, o.buffer_size), (cv2.CAP_PROP_CONVERT_RGB, 1.0 if convert else 0.0)]
        said_no = {prop for prop, value in asked if not cap.set(prop, value)}

        got_fourcc = fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        refused = []
        if fmt and got_fourcc.upper() != fmt:
            refused.append(f"fourcc {o.fourcc} (it gives {got_fourcc!r})")
        if (o.width_px and w != o.width_px) or (o.height_px and h != o.height_px):
            refused.append(f"size {o.width_px or w}x{o.height_px or h} (it gives {w}x{h})")
        if o.fps_hz and fps > 0 and abs(fps - o.fps_hz) > 0.05 * o.fps_hz:
            refused.append(f"fps {o.fps_hz:g} (it gives {fps:g})")
        if cv2.CAP_PROP_CONVERT_RGB in said_no and bool(cap.get(cv2.CAP_PROP_CONVERT_RGB)) != convert:
            refused.append(
                f"convert_rgb {str(convert).lower()} (OpenCV cannot convert {got_fourcc!r} to BGR: set convert_rgb: "
                "false and a raw format)"
            )
        if refused:
            raise DriverError(f"v4l2: {dev} refused the format: {'; '.join(refused)}")
        granted = cap.get(cv2.CAP_PROP_BUFFERSIZE)
        if cv2.CAP_PROP_BUFFERSIZE in said_no or round(granted) != o.buffer_size:
            log.warning(
                "v4l2: %s did not take buffer_size %d (reads back %g); the grabber thread still serves the newest",
                dev,
                o.buffer_size,
                granted,
            )
        if o.fps_hz and not (fps > 0 and math.isfinite(fps)):
            log.warning("v4l2: %s does not report its frame rate: fps_hz %g is not checked", dev, o.fps_hz)
        elif fps > 0 and math.isfinite(fps):
            self._period = 1.0 / fps
        self._shape = (h, w) if w > 0 and h > 0 else None

    # -- the grabber thread --------------------------------------------------------------------------
    def _grab_loop(self, cap: Any, dev: str | int) -> None:
        """Read frames as they come (draining the kernel's queue), keep the newest.

        On a lost device reopen or give up. Owns ``cap`` and releases it."""
        failures = 0
        pace = _Pace() if self.options.backend == "any" and isinstance(dev, str) and os.path.isfile(dev) else None
        try:
            while not self._stop.is_set():
                ok, raw = cap.read()
                mono, now = time.monotonic(), self.context.clock.now()
                if self._stop.is_set():
                    break
                if ok and raw is not None:
                    failures = 0
                    pos_s = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    if pace is not None:  # a video file plays at its own rate, as a live device would
                        if self._stop.wait(pace.wait_s(mono, pos_s)):
                            break
                        mono, now = time.monotonic(), self.context.clock.now()
                    self._publish(raw, pos_s, mono, now)
                    continue
                failures += 1
                gone = self._node_gone(dev)
                if gone or (self.options.reopen and failures >= self.options.max_consecutive_timeouts):
                    cap.release()
                    cap = self._reopen(dev, "device node gone" if gone else f"{failures} reads failed")
                    if cap is None:
                        return
                    failures = 0
                else:
                    self._stop.wait(min(READ_RETRY_S, self._period))
        finally:
            if cap is not None:
                cap.release()

    def _publish(self, raw: np.ndarray, driver_s: float | None, mono: float, now: float) -> None:
        with self._cond:
            self._latest = _Grabbed(raw, self._seq, driver_s, mono, now)
            self._seq += 1
            self._cond.notify_all()

    def _set_lost(self, msg: str | None) -> None:
        with self._cond:
            self._lost = msg
            self._cond.notify_all()

    def _reopen(self, dev: str | int, why: str) -> Any:
        """The device dropped off: without ``reopen`` it stays lost; with it, try every ``reopen_interval_s``."""
        o = self.options
        if not o.reopen:
            self._set_lost(f"v4l2: {dev} lost ({why}: grabber unplugged?)")
            return None
        self._set_lost(f"v4l2: {dev} lost ({why}); reopening every {o.reopen_interval_s:g} s")
        log.warning("v4l2: %s lost (%s); reopening every %g s", dev, why, o.reopen_interval_s)
        while not self._stop.wait(o.reopen_interval_s):
            try:
                cap = self._connect(dev)
            except _CannotOpen:
                continue
            except DriverError as exc:  # it came back with another format: that does not fix itself
                self._set_lost(f"{exc} (after it dropped off)")
                return None
            self.reopen_count += 1
            log.warning("v4l2: %s open again", dev)
            self._set_lost(None)
            return cap
        return None

    def _wait_frame(self, timeout_s: float) -> _Grabbed | None:
        """The newest frame not served yet, waiting at most ``timeout_s``; None on timeout or loss."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                g = self._latest
                if g is not None and g.seq > self._served:
                    return g
                if self._lost is not None:
                    return None
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def _end_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=float(V4L_SELECT_TIMEOUT_S) + 1.0)
            if self._thread.is_alive():
                log.warning("v4l2: the grabber thread is still inside read(); it releases the device when it returns")
            self._thread = None

    def _close(self) -> None:
        self._end_thread()
        with self._cond:
            self._latest = None

    # -- ImageSource ---------------------------------------------------------------------------------
    @property
    def frame_period_s(self) -> float:
        return self._period

    @property
    def dropped_frames(self) -> int:
        """Frames missing between two served ones (the device dropped them, or newer ones replaced them)."""
        return self._timer.dropped

    @property
    def skipped_frames(self) -> int:
        """Frames the grabber read that a newer one replaced before ``grab`` took them."""
        return self._skipped

    @property
    def timestamp_source(self) -> str:
        """Where timestamps currently come from: ``"driver"`` or ``"clock"``."""
        return self._timer.source

    @property
    def frame_age_s(self) -> float | None:
        """Age (s) of the last served frame, from its kernel timestamp, when the grabber read it."""
        return self._timer.age_s

    def grab(self, timeout_s: float = 1.0) -> Frame:
        """The newest frame not served yet, within ``timeout_s`` whatever the backend."""
        if not self.is_open:
            raise ImageSourceError("v4l2: grab() on a closed source")
        g = self._wait_frame(timeout_s)
        if g is None:
            if self._lost is not None:
                raise ImageSourceError(self._lost)
            self._timeouts += 1
            if self._timeouts >= self.options.max_consecutive_timeouts:
                raise ImageSourceError(
                    f"v4l2: {self.options.device} gave no frame {self._timeouts} times in a row (device lost?)"
                )
            raise FrameTimeout(f"v4l2: no frame from {self.options.device} within {timeout_s:g} s")
        with self._cond:
            self._skipped += g.seq - self._served - 1
            self._served = g.seq
        self._timeouts = 0
        image = to_gray(g.raw, self.options.fourcc, self.options.crop, self._shape)
        ts = self._timer.stamp(g.driver_s, g.mono_s, g.now_s)
        return Frame(image=image, timestamp_s=ts, index=g.seq - self._first)
