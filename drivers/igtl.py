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
``crop``) is not ``probe.image_size_px`` is refused in one line. A reconnect takes ``timeout_s`` +
``reconnect_interval_s`` at least, longer than the core waits for frames while the arm moves (``max_lost_frames``):
mid-run it stops the motion (the arm stopped, the pose failed or the run ended, as any lost image); it lets a run
open on a server that starts late or restarts between runs. A link that keeps sending but never a usable image is
never lost here: the core's lost-frame count ends that motion.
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
from usrobot.drivers.v4l2 import Crop, to_gray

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
#: weight of a new reading of the host's UTC clock against the run's clock (they drift by NTP's slewing only)
OFFSET_SMOOTHING = 0.05
#: frames read at open without ``fps_hz``: their stamps give the frame period before the first grab
FIRST_FRAMES = 3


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
            if stop.is_set():
                raise _LinkLost("closed")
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
        self._period_measured = False
        self._utc_minus_run: float | None = None  #: the host's UTC clock minus the run's clock, smoothed
        self._cond = threading.Condition()
        self._latest: _Received | None = None
        self._served = -1
        self._fatal: str | None = None
        self._problem = ""  #: the last thing that went wrong (said when no frame comes)
        self._seen: dict[str, int] = {}  #: messages read, by "TYPE device" (said when no frame comes)
        self._skips: dict[str, int] = {}  #: skipped messages by reason (each logged at its 1st, 10th, 100th, ...)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.skipped = 0  #: messages read and passed over (other devices and types, bad CRCs, unusable images)
        self.reconnects = 0  #: attempts to connect again after a link was lost or refused

    @property
    def where(self) -> str:
        """``host:port``, for messages."""
        return f"{self.options.host}:{self.options.port}"

    def _open(self) -> None:
        self._stop = threading.Event()  # the thread of an earlier open keeps its own (set) event
        self._fatal, self._latest, self._served = None, None, -1
        self._seen, self._skips, self._problem = {}, {}, ""
        self._thread = threading.Thread(target=self._receive, args=(self._stop,), name="igtl receiver", daemon=True)
        self._thread.start()
        o = self.options
        wait = (o.timeout_s + o.reconnect_interval_s) * (o.max_reconnects + 1) + o.timeout_s
        # the first frame proves the link; with no fps_hz the first FIRST_FRAMES measure the period (the grab
        # timeout of the core's frame reader is set from it)
        need = 1 if o.fps_hz else FIRST_FRAMES
        with self._cond:
            self._cond.wait_for(lambda: (self._latest is not None and self._latest.seq >= need - 1)
                                or self._fatal is not None, timeout=wait)
            first, fatal = self._latest, self._fatal
        problem = self._problem
        if first is None or fatal is not None:
            self._end()
            if fatal is not None:
                raise DriverError(fatal)
            seen = ", ".join(f"{n} {k}" for k, n in sorted(self._seen.items())) or "no message"
            raise DriverError(f"igtl: no {o.device_name!r} image from {self.where} within {wait:g} s "
                              f"({problem or 'nothing usable'}; read: {seen})")
        self._served = first.seq  # not served: stale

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
            if self._thread.is_alive():  # stuck in the OS (a name lookup): it ends on its own, its event set
                log.warning("igtl: %s: the receiver thread did not end within %g s", self.where,
                            self.options.timeout_s + 1.0)
            self._thread = None

    @property
    def frame_period_s(self) -> float:
        return self._period

    # -- the receiver thread -------------------------------------------------------------------------------
    def _receive(self, stop: threading.Event) -> None:
        failures, seq, last_t = 0, 0, None
        while not stop.is_set():
            try:
                sock = socket.create_connection((self.options.host, self.options.port), timeout=self.options.timeout_s)
            except OSError as exc:
                self._problem = f"cannot connect: {exc}"
            else:
                self._sock = sock
                sock.settimeout(self.options.timeout_s)
                try:
                    while True:
                        got = self._message(sock, stop)
                        if got is None:
                            continue
                        image, t_s = got
                        if last_t is not None and t_s > last_t and not self.options.fps_hz:
                            step = min(t_s - last_t, 1.0)
                            first = not self._period_measured
                            self._period = step if first else self._period + PERIOD_SMOOTHING * (step - self._period)
                            self._period_measured = True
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
            if stop.is_set():
                return
            failures += 1
            if failures > self.options.max_reconnects:
                self._lose(f"{self._problem} ({failures} attempts in a row)")
                return
            log.warning("igtl: %s: %s; connecting again in %g s", self.where, self._problem,
                        self.options.reconnect_interval_s)
            self.reconnects += 1
            if stop.wait(self.options.reconnect_interval_s):
                return

    def _lose(self, why: str) -> None:
        with self._cond:
            self._fatal = f"igtl: {self.where}: {why}"
            self._cond.notify_all()

    def _message(self, sock: socket.socket, stop: threading.Event) -> tuple[np.ndarray, float] | None:
        """Read one message: the picture and run-clock time of a usable IMAGE of the device, else None."""
        try:
            head = igtl.unpack_header(_recv_exact(sock, igtl.HEADER_SIZE, stop))
        except igtl.IgtlError as exc:
            raise _LinkLost(f"bad header ({exc})") from None
        if head.body_size > self.options.max_image_bytes:
            raise _LinkLost(f"a {head.type} body of {head.body_size} bytes (over max_image_bytes "
                            f"{self.options.max_image_bytes}): a corrupted header")
        body = _recv_exact(sock, head.body_size, stop)
        arrived_s = self._map_utc()
        key = f"{head.type} {head.device_name or '-'}"
        self._seen[key] = self._seen.get(key, 0) + 1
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
        try:  # the v4l2 driver's crop (a 2-D picture passes through as it is)
            gray = to_gray(gray, None, self.options.crop)
        except ImageSourceError as exc:
            raise _Refused(f"{exc}: fix image_source.crop") from None
        want = self.context.image_size_rc
        if want is not None and gray.shape != tuple(want):
            raise _Refused(f"{head.device_name} frames are {gray.shape[0]}x{gray.shape[1]} px"
                           f"{' after the crop' if self.options.crop else ''}, probe.image_size_px is "
                           f"{want[0]}x{want[1]}: set image_source.crop or probe.image_size_px")
        if head.timestamp_s > 0 and self._utc_minus_run is not None:
            t_s = head.timestamp_s - self._utc_minus_run
        else:
            t_s = arrived_s
        return gray, t_s

    def _map_utc(self) -> float:
        """The run's clock now, and the UTC-minus-run offset updated from it (UTC read on both sides of it)."""
        before = time.time()
        now = self.context.clock.now()
        offset = (before + time.time()) / 2.0 - now
        if self._utc_minus_run is None:
            self._utc_minus_run = offset
        else:
            self._utc_minus_run += OFFSET_SMOOTHING * (offset - self._utc_minus_run)
        return now

    def _skip(self, why: str) -> None:
        """A message passed over for ``why``: counted, said when no frame comes, logged at its 1st, 10th, 100th."""
        self.skipped += 1
        self._problem = why
        n = self._skips[why] = self._skips.get(why, 0) + 1
        if n in (1, 10) or n % 100 == 0:
            log.warning("igtl: %s: %s (%d times)", self.where, why, n)
        return None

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
