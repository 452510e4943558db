"""``image_source: {driver: igtl}``: ultrasound frames from an OpenIGTLink server (PLUS Server, a scanner's app).

A receiver thread connects to ``host:port``, reads every message and keeps only the newest IMAGE of
``device_name`` (PLUS Server's ``Image_Reference`` by default): a slow reader never queues frames. STATUS
keep-alives (PLUS sends one every 0.25 s) and other devices' or types' messages are read and passed over. Each
frame's time is its message timestamp (the sender's clock, UTC seconds) mapped to the run's clock by the offset
between the host's UTC clock and the run's clock at receipt: a sender whose clock is off by d gives frames d off,
which is what the temporal calibration (``usrobot latency``, ``image_source.time_offset_s``) measures with the
scanner's own latency; a message without a timestamp (0) is stamped when it arrives.

Bad input is bounded: a header that does not parse or a body larger than ``max_image_bytes`` loses the stream's
framing (the link is closed and opened again); a CRC mismatch or an IMAGE this source cannot show (not 8-bit, a
sub-volume, pixels missing) is skipped with a log line; a silence longer than ``timeout_s`` (no keep-alive either) or
a server that stops mid-message closes the link; reconnecting is tried every ``reconnect_interval_s`` up to
``max_reconnects`` times in a row, then the source is lost (``ImageSourceError``). A frame whose size (after
``crop``) is not ``probe.image_size_px`` is refused in one line.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from usrobot.drivers.v4l2 import Crop

from usrobot.formats import igtl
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

DEFAULT_PORT = 18944
#: weight of a new frame interval in the measured frame period
PERIOD_SMOOTHING = 0.1


class IgtlOptions(DriverOptions):
    """Options of the OpenIGTLink client (keys of the ``image_source:`` block)."""

    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=DEFAULT_PORT, ge=1, le=65535)
    device_name: str = Field(default="Image_Reference", min_length=1, max_length=20)
    timeout_s: float = Field(default=2.0, gt=0, le=60,
                             description="connecting, and the silence after which the link is taken as lost")
    fps_hz: float | None = Field(default=None, gt=0, le=1000,
                                 description="the frame rate until it is measured from the stamps (default 25)")
    crop: Crop | None = None
    reconnect_interval_s: float = Field(default=1.0, gt=0, le=60)
    max_reconnects: int = Field(default=5, ge=0, le=1000, description="in a row without a frame; 0: none")
    max_image_bytes: int = Field(default=64 * 2**20, ge=1024, le=2**31,
                                 description="a larger message body is taken as a corrupted header")


class _LinkLost(Exception):
    """The link to the server is gone or out of step (reconnect)."""


class _Refused(Exception):
    """A frame the run cannot use at all (its size): the source is lost with this message."""


@dataclass(frozen=True)
class _Received:
    """The newest usable frame: its picture, its time on the run's clock, its number."""

    image: np.ndarray
    t_s: float
    seq: int


def _recv_exact(sock: socket.socket, n: int, stop: threading.Event) -> bytes:
    """``n`` bytes from ``sock`` (its timeout bounds each wait); ``_LinkLost`` on a close, a silence or a stop."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        if stop.is_set():
            raise _LinkLost("closed")
        try:
            k = sock.recv_into(view[got:], n - got)
        except TimeoutError:
            raise _LinkLost("no message (not even a keep-alive) within the timeout") from None
        except OSError as exc:
            raise _LinkLost(str(exc)) from None
        if k == 0:
            raise _LinkLost("the server closed the connection" + (" mid-message" if got else ""))
        got += k
    return bytes(buf)


class IgtlImageSource(ImageSource):
    """OpenIGTLink client: the newest IMAGE of one device, grey, cropped, at its message timestamp."""

    description = "OpenIGTLink client: IMAGE messages from PLUS Server or a scanner app (newest frame, reconnect)"
    Options = IgtlOptions

    def __init__(self, options: IgtlOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: IgtlOptions = options
        self._period = 1.0 / (options.fps_hz or 25.0)
        self._cond = threading.Condition()
        self._latest: _Received | None = None
        self._served = -1
        self._fatal: str | None = None
        self._problem = ""  #: the last thing that went wrong (said when no frame comes)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.skipped = 0  #: messages read and passed over (other devices and types, bad CRCs, unusable images)
        self.reconnects = 0  #: links opened again after one was lost

    @property
    def where(self) -> str:
        """``host:port``, for messages."""
        return f"{self.options.host}:{self.options.port}"

    def _open(self) -> None:
        self._stop.clear()
        self._fatal, self._latest, self._served = None, None, -1
        self._thread = threading.Thread(target=self._receive, name="igtl receiver", daemon=True)
        self._thread.start()
        wait = self.options.timeout_s * (self.options.max_reconnects + 1) + self.options.reconnect_interval_s
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self._fatal is not None, timeout=wait)
            first, fatal = self._latest, self._fatal
        if first is None:
            self._end()
            if fatal is not None:
                raise DriverError(fatal)
            raise DriverError(f"igtl: no {self.options.device_name!r} image from {self.where} within {wait:g} s: "
                              f"{self._problem or 'nothing received'}")
        self._served = first.seq  # the first frame proves the link; it is not served (stale)

    def _close(self) -> None:
        self._end()

    def _end(self) -> None:
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=self.options.timeout_s + 1.0)
            self._thread = None

    @property
    def frame_period_s(self) -> float:
        return self._period

    # -- the receiver thread -------------------------------------------------------------------------------
    def _receive(self) -> None:
        failures, seq, last_t = 0, 0, None
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.options.host, self.options.port), timeout=self.options.timeout_s)
            except OSError as exc:
                self._problem = f"cannot connect: {exc}"
            else:
                self._sock = sock
                sock.settimeout(self.options.timeout_s)
                try:
                    while True:
                        got = self._message(sock)
                        if got is None:
                            continue
                        image, t_s = got
                        if last_t is not None and t_s > last_t:
                            self._period += PERIOD_SMOOTHING * (min(t_s - last_t, 1.0) - self._period)
                        last_t = t_s
                        with self._cond:
                            self._latest = _Received(image, t_s, seq)
                            self._cond.notify_all()
                        seq += 1
                        failures = 0
                except _LinkLost as exc:
                    self._problem = f"link lost: {exc}"
                except _Refused as exc:
                    self._lose(str(exc))
                    return
                finally:
                    sock.close()
                    self._sock = None
            if self._stop.is_set():
                return
            failures += 1
            if failures > self.options.max_reconnects:
                self._lose(f"{self._problem} ({failures} attempts in a row)")
                return
            log.warning("igtl: %s: %s; connecting again in %g s", self.where, self._problem,
                        self.options.reconnect_interval_s)
            self.reconnects += 1
            if self._stop.wait(self.options.reconnect_interval_s):
                return

    def _lose(self, why: str) -> None:
        with self._cond:
            self._fatal = f"igtl: {self.where}: {why}"
            self._cond.notify_all()

    def _message(self, sock: socket.socket) -> tuple[np.ndarray, float] | None:
        """Read one message: the picture and run-clock time of a usable IMAGE of the device, else None."""
        stop = self._stop
        try:
            head = igtl.unpack_header(_recv_exact(sock, igtl.HEADER_SIZE, stop))
        except igtl.IgtlError as exc:
            raise _LinkLost(f"bad header ({exc})") from None
        if head.body_size > self.options.max_image_bytes:
            raise _LinkLost(f"a {head.type} body of {head.body_size} bytes (over max_image_bytes "
                            f"{self.options.max_image_bytes}): a corrupted header")
        body = _recv_exact(sock, head.body_size, stop)
        arrived_s = self.context.clock.now()
        if head.type != "IMAGE" or head.device_name != self.options.device_name:
            self.skipped += 1
            return None
        if igtl.crc64(body) != head.crc:
            return self._skip(f"{head.device_name}: CRC mismatch, message skipped")
        try:
            img = igtl.unpack_image(igtl.content_of(head, body))
        except igtl.IgtlError as exc:
            return self._skip(f"{head.device_name}: {exc}; skipped")
        gray = img.pixels if img.pixels.ndim == 2 else cv2.cvtColor(img.pixels, cv2.COLOR_RGB2GRAY)
        gray = self._cropped(gray)
        want = self.context.image_size_rc
        if want is not None and gray.shape != tuple(want):
            raise _Refused(f"{head.device_name} frames are {gray.shape[0]}x{gray.shape[1]} px"
                           f"{' after the crop' if self.options.crop else ''}, probe.image_size_px is "
                           f"{want[0]}x{want[1]}: set image_source.crop or probe.image_size_px")
        if head.timestamp_s > 0:
            t_s = head.timestamp_s - (time.time() - self.context.clock.now())
        else:
            t_s = arrived_s
        return np.ascontiguousarray(gray), t_s

    def _skip(self, why: str) -> None:
        self.skipped += 1
        self._problem = why
        log.warning("igtl: %s: %s", self.where, why)
        return None

    def _cropped(self, gray: np.ndarray) -> np.ndarray:
        c = self.options.crop
        if c is None:
            return gray
        h, w = gray.shape
        if c.row + c.rows > h or c.col + c.cols > w:
            raise _Refused(f"crop rows {c.row}..{c.row + c.rows}, cols {c.col}..{c.col + c.cols} is outside the "
                           f"{h}x{w} px frames: fix image_source.crop")
        return gray[c.row:c.row + c.rows, c.col:c.col + c.cols]

    # -- the interface ---------------------------------------------------------------------------------------
    def grab(self, timeout_s: float = 1.0) -> Frame:
        if not self.is_open:
            raise ImageSourceError("igtl: grab() before open()")
        with self._cond:
            self._cond.wait_for(lambda: self._fatal is not None or (self._latest is not None
                                                                     and self._latest.seq > self._served),
                                timeout=timeout_s)
            got, fatal = self._latest, self._fatal
        if fatal is not None:
            raise ImageSourceError(fatal)
        if got is None or got.seq <= self._served:
            raise FrameTimeout(f"igtl: no new frame from {self.where} within {timeout_s:.3f} s"
                               f"{f' ({self._problem})' if self._problem else ''}")
        self._served = got.seq
        return Frame(image=got.image, timestamp_s=got.t_s, index=got.seq)
