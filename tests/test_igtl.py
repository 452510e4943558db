"""The ``igtl`` image source and its codec (``usrobot.formats.igtl``), over real sockets on loopback.

The sender is PLUS-Server-like: STATUS keep-alives every 0.25 s, IMAGE messages of ``Image_Reference`` at 25 Hz
stamped with the sender's UTC clock (``time.time()``), another device's images beside them, header version 1 or 2.
"""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from usrobot.drivers.igtl import IgtlImageSource, IgtlOptions

from usrobot.formats import igtl
from usrobot.interfaces import DriverContext, DriverError, FrameTimeout, ImageSourceError, WallClock

pytestmark = pytest.mark.xdist_group("igtl")  # wall-clock timing: one worker
ROWS, COLS = 60, 80
PERIOD = 0.04


def _picture(k: int, comps: int = 1) -> np.ndarray:
    """Frame ``k``: a bright square whose column says k (readable back from the grey image)."""
    a = np.full((ROWS, COLS), 10, np.uint8)
    a[20:30, k % 70:(k % 70) + 10] = 200
    return a if comps == 1 else np.dstack([a, a, a])


class Sender:
    """A PLUS-Server-like OpenIGTLink server on an ephemeral loopback port, one client at a time.

    ``make(k, good)`` gives the bytes of the k-th IMAGE message sent (default: the good one); the keep-alives and
    the other device's images are sent between them; at ``hang_up_at`` the connection is closed right after
    the image's bytes, once."""

    def __init__(self, version: int = 1, latency_s: float = 0.0, comps: int = 1,
                 make: Callable[[int, bytes], bytes] | None = None, hang_up_at: int | None = None) -> None:
        self.version, self.latency_s, self.comps, self.make = version, latency_s, comps, make
        self.hang_up_at = hang_up_at
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.stop = threading.Event()
        self.clients = 0
        self.sent: list[tuple[int, float]] = []  #: (k, UTC stamp) of the good images sent
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def image(self, k: int, device: str = "Image_Reference") -> tuple[bytes, float]:
        stamp = time.time() - self.latency_s
        msg = igtl.pack_message("IMAGE", device, igtl.pack_image(_picture(k, self.comps)), stamp, self.version)
        return msg, stamp

    def _serve(self) -> None:
        self.srv.settimeout(0.1)
        k = 0
        while not self.stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except TimeoutError:
                continue
            self.clients += 1
            next_status = time.time()
            try:
                while not self.stop.is_set():
                    if time.time() >= next_status:
                        conn.sendall(igtl.pack_message("STATUS", "", igtl.pack_status(), time.time(), self.version))
                        next_status += 0.25
                    good, stamp = self.image(k)
                    msg = good if self.make is None else self.make(k, good)
                    conn.sendall(msg)
                    if k == self.hang_up_at:
                        k += 1
                        break
                    if msg == good:
                        self.sent.append((k, stamp))
                    conn.sendall(self.image(k, "Other_Device")[0])
                    k += 1
                    time.sleep(PERIOD)
            except OSError:
                pass
            finally:
                conn.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.srv.close()


@pytest.fixture
def sender_factory():
    made: list[Sender] = []

    def make(**kw) -> Sender:
        s = Sender(**kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def _source(port: int, **opts) -> IgtlImageSource:
    ctx = DriverContext(clock=WallClock(), image_size_rc=(ROWS, COLS))
    options = {"port": port, "timeout_s": 0.5, "reconnect_interval_s": 0.1, **opts}
    return IgtlImageSource(IgtlOptions(**options), ctx)


def _column(frame_image: np.ndarray) -> int:
    return int(np.flatnonzero(frame_image[25] > 100)[0])


# -- the codec --------------------------------------------------------------------------------------------------
def test_the_crc_is_ecma_182_as_openigtlink_computes_it() -> None:
    assert igtl.crc64(b"123456789") == 0x6C40DF5F0B497347  # CRC-64/ECMA-182's check value
    assert igtl.crc64(b"") == 0


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("comps", [1, 3])
def test_an_image_message_packs_and_unpacks(version: int, comps: int) -> None:
    """Header, version-2 extended header, image header (size i fastest: cols, rows), matrix and pixels."""
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 3] = [0.12, 0, 0], [0, 0.13, 0], [1.0, 2.0, 3.0]
    pixels = _picture(7, comps)
    msg = igtl.pack_message("IMAGE", "Image_Reference", igtl.pack_image(pixels, M), 1.5e9 + 0.25, version)
    head = igtl.unpack_header(msg)
    assert (head.version, head.type, head.device_name) == (version, "IMAGE", "Image_Reference")
    assert head.timestamp_s == pytest.approx(1.5e9 + 0.25, abs=1e-6)
    body = msg[igtl.HEADER_SIZE:]
    assert head.body_size == len(body) and head.crc == igtl.crc64(body)
    cols, rows = np.frombuffer(igtl.content_of(head, body)[6:10], ">u2")
    assert (cols, rows) == (COLS, ROWS)
    img = igtl.unpack_image(igtl.content_of(head, body))
    np.testing.assert_array_equal(img.pixels, pixels)
    np.testing.assert_allclose(img.matrix, M, atol=1e-6)


def test_images_the_source_cannot_show_are_refused_by_the_codec() -> None:
    good = igtl.pack_image(_picture(0))
    head = bytearray(good[:igtl.IMAGE_HEADER_SIZE])
    with pytest.raises(igtl.IgtlError, match="pixels"):
        igtl.unpack_image(good[:-1])
    head16 = bytearray(head)
    head16[3] = 5  # uint16 pixels
    with pytest.raises(igtl.IgtlError, match="scalar type 5"):
        igtl.unpack_image(bytes(head16) + good[igtl.IMAGE_HEADER_SIZE:])
    with pytest.raises(igtl.IgtlError, match="header version 7"):
        igtl.unpack_header(b"\x00\x07" + bytes(56))


# -- the source over loopback -------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [1, 2])
def test_frames_from_a_plus_like_server_at_their_message_time(sender_factory, version: int) -> None:
    """Newest IMAGE of ``Image_Reference`` only (keep-alives and the other device's images read and passed over),
    grey, at its message timestamp on the run's clock: a sender stamping 0.1 s in the past gives frames 0.1 s old."""
    s = sender_factory(version=version, latency_s=0.1)
    src = _source(s.port)
    with src:
        frames = [src.grab(timeout_s=1.0) for _ in range(10)]
        now = src.context.clock.now()
    assert all(f.image.shape == (ROWS, COLS) and f.image.dtype == np.uint8 for f in frames)
    assert all(b.timestamp_s > a.timestamp_s for a, b in itertools.pairwise(frames))
    age = now - frames[-1].timestamp_s
    assert 0.1 <= age < 0.1 + 3 * PERIOD, age
    assert src.skipped >= 10  # the other device's images and the keep-alives
    # each frame is a sent image, at that image's own stamp: UTC mapped to the run's (monotonic) clock
    utc_minus_run = time.time() - src.context.clock.now()
    for f in frames:
        stamps = [t for k, t in s.sent if k % 70 == _column(f.image)]
        assert min(abs(t - utc_minus_run - f.timestamp_s) for t in stamps) < 0.002


def test_rgb_frames_are_converted_once_to_grey(sender_factory) -> None:
    s = sender_factory(comps=3)
    with _source(s.port) as src:
        f = src.grab(timeout_s=1.0)
    assert f.image.ndim == 2 and f.image.max() == 200


def test_a_slow_reader_gets_the_newest_frame_not_a_queue(sender_factory) -> None:
    s = sender_factory()
    with _source(s.port) as src:
        src.grab(timeout_s=1.0)
        time.sleep(0.4)  # ten frames sent meanwhile
        f = src.grab(timeout_s=1.0)
        assert src.context.clock.now() - f.timestamp_s < 2 * PERIOD


def test_a_frame_size_not_the_probe_s_is_refused_in_one_line(sender_factory) -> None:
    s = sender_factory()
    ctx = DriverContext(clock=WallClock(), image_size_rc=(ROWS + 1, COLS))
    src = IgtlImageSource(IgtlOptions(port=s.port, timeout_s=0.5), ctx)
    with pytest.raises(DriverError) as err:
        src.open()
    msg = str(err.value)
    assert "\n" not in msg and "60x80" in msg and "probe.image_size_px is 61x80" in msg


def _corrupt_at(k0: int, how: Callable[[bytes], bytes]) -> Callable[[int, bytes], bytes]:
    return lambda k, good: how(good) if k == k0 else good


@pytest.mark.parametrize("case", ["bad_header", "huge_body", "server_hangs_up_mid_message"])
def test_a_stream_out_of_step_is_reconnected(sender_factory, case: str, caplog) -> None:
    """A header that does not parse, a body size beyond any image, the server closing mid-message: the link is
    closed and opened again, frames come again, within the reconnect interval and the timeout."""
    how = {
        "bad_header": lambda good: b"\x00\x07" + good[2:],
        "huge_body": lambda good: good[:42] + (2**40).to_bytes(8, "big") + good[50:],
        "server_hangs_up_mid_message": lambda good: good[:1000],
    }[case]
    hang_up = case == "server_hangs_up_mid_message"  # the first 1000 bytes of message 15, then the close
    s = sender_factory(make=_corrupt_at(15, how), hang_up_at=15 if hang_up else None)
    with _source(s.port) as src:
        t0 = time.monotonic()
        got = 0
        while got < 25 and time.monotonic() - t0 < 5.0:
            try:
                src.grab(timeout_s=1.0)
                got += 1
            except FrameTimeout:
                pass
        assert got == 25 and src.reconnects >= 1 and s.clients >= 2
    said = {"bad_header": "header version 7", "huge_body": "a corrupted header",
            "server_hangs_up_mid_message": "closed the connection mid-message"}[case]
    assert any(said in r.getMessage() for r in caplog.records), [r.getMessage() for r in caplog.records]


@pytest.mark.parametrize("case", ["crc", "unknown_type", "uint16_image"])
def test_a_bad_message_in_step_is_skipped(sender_factory, case: str, caplog) -> None:
    """A CRC mismatch, a type nobody asked for, an IMAGE that is not 8-bit: passed over (the first and last
    with a log line), the link kept."""
    how = {
        "crc": lambda good: good[:50] + bytes(8) + good[58:],
        "unknown_type": lambda good: good[:2] + b"FOOBAR\0\0\0\0\0\0" + good[14:],
        "uint16_image": lambda good: _retyped(good),
    }[case]
    s = sender_factory(make=_corrupt_at(5, how))
    with _source(s.port) as src:
        for _ in range(12):
            src.grab(timeout_s=1.0)
        assert src.reconnects == 0 and s.clients == 1
    if case != "unknown_type":
        assert any("skipped" in r.getMessage() for r in caplog.records)


def _retyped(good: bytes) -> bytes:
    """The message with its scalar type set to uint16 (CRC recomputed: a well-formed message this source refuses)."""
    head = igtl.unpack_header(good)
    content = bytearray(igtl.content_of(head, good[igtl.HEADER_SIZE:]))
    content[3] = 5
    return igtl.pack_message("IMAGE", head.device_name, bytes(content), head.timestamp_s, head.version)


def test_a_server_gone_times_out_each_grab_then_loses_the_source(sender_factory) -> None:
    """The server goes away: each grab times out within its bound; after ``max_reconnects`` failed attempts the
    source is lost (``ImageSourceError``), in bounded time, without a hang."""
    s = sender_factory()
    src = _source(s.port, max_reconnects=2)
    with src:
        src.grab(timeout_s=1.0)
        s.close()
        t0 = time.monotonic()
        with pytest.raises((FrameTimeout, ImageSourceError)):
            while True:
                src.grab(timeout_s=0.3)
        lost_after = time.monotonic() - t0
        with pytest.raises(ImageSourceError, match="attempts in a row"):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                try:
                    src.grab(timeout_s=0.3)
                except FrameTimeout:
                    continue
        assert lost_after < 2.0 and time.monotonic() - t0 < 5.0


def test_no_server_at_open_is_a_one_line_error_in_bounded_time() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nothing listens there once closed
    src = _source(port, max_reconnects=1)
    t0 = time.monotonic()
    with pytest.raises(DriverError) as err:
        src.open()
    assert time.monotonic() - t0 < 3.0
    assert "\n" not in str(err.value) and f"127.0.0.1:{port}" in str(err.value) and "connect" in str(err.value)
