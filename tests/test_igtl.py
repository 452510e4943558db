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
                 make: Callable[[int, bytes], bytes] | None = None, hang_up_at: int | None = None,
                 period_s: float = PERIOD, images: bool = True) -> None:
        self.version, self.latency_s, self.comps, self.make = version, latency_s, comps, make
        self.hang_up_at, self.period_s, self.images = hang_up_at, period_s, images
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
                    if not self.images:  # keep-alives only
                        time.sleep(self.period_s)
                        continue
                    good, stamp = self.image(k)
                    msg = good if self.make is None else self.make(k, good)
                    if msg == good:  # noted before it can be read
                        self.sent.append((k, stamp))
                    conn.sendall(msg)
                    if k == self.hang_up_at:
                        k += 1
                        break
                    conn.sendall(self.image(k, "Other_Device")[0])
                    k += 1
                    time.sleep(self.period_s)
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


def test_a_version_2_image_as_the_cpp_library_packs_it() -> None:
    """Bytes laid out by hand from the specification (not by this codec): header v2, extended header (12 bytes,
    counted in the body), the image header, the pixels, then the metadata header (count 1, one 8-byte entry) and
    its key and value at the end of the body."""
    import struct

    pixels = _picture(3)
    spacing, centre = (0.1, 0.2, 1.0), (5.0, 6.0, 7.0)
    image_header = struct.pack(">HBBBB3H12f3H3H", 1, 1, 3, 2, 1, COLS, ROWS, 1,
                               spacing[0], 0, 0, 0, spacing[1], 0, 0, 0, spacing[2], *centre,
                               0, 0, 0, COLS, ROWS, 1)
    key, value = b"Key", b"Value"
    meta_header = struct.pack(">HHHI", 1, len(key), 3, len(value))  # count; key size, encoding (US-ASCII), size
    ext = struct.pack(">HHII", 12, len(meta_header), len(key) + len(value), 42)
    body = ext + image_header + pixels.tobytes() + meta_header + key + value
    stamp = (1_700_000_000 << 32) | (1 << 31)  # .5 s
    msg = struct.pack(">H12s20sQQQ", 2, b"IMAGE", b"Image_Reference", stamp, len(body), igtl.crc64(body)) + body
    head = igtl.unpack_header(msg)
    assert head.timestamp_s == 1_700_000_000.5 and head.body_size == len(body)
    img = igtl.unpack_image(igtl.content_of(head, msg[igtl.HEADER_SIZE:]))
    np.testing.assert_array_equal(img.pixels, pixels)
    assert np.allclose(np.diag(img.matrix)[:3], spacing) and np.allclose(img.matrix[:3, 3], centre)
    ours = igtl.pack_message("IMAGE", "Image_Reference", igtl.pack_image(pixels), 1.0, 2)
    ext_ours = struct.unpack_from(">HHII", ours, igtl.HEADER_SIZE)
    assert ext_ours[:3] == (12, 2, 0) and ours.endswith(b"\0\0")  # a metadata header of 0 entries, as C++ writes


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
    age = now - frames[-1].timestamp_s  # the latency, up to a period since it was sent, and the scheduling
    assert 0.1 <= age < 0.1 + PERIOD + 0.1, age
    assert src.skipped >= 10  # the other device's images and the keep-alives
    # each frame is a sent image, at that image's own stamp: UTC mapped to the run's (monotonic) clock
    before = time.time()
    utc_minus_run = (before + time.time()) / 2 - src.context.clock.now()
    for f in frames:
        stamps = [t for k, t in s.sent if k % 70 == _column(f.image)]
        assert min(abs(t - utc_minus_run - f.timestamp_s) for t in stamps) < 0.005


def test_rgb_frames_are_converted_once_to_grey(sender_factory) -> None:
    s = sender_factory(comps=3)
    with _source(s.port) as src:
        f = src.grab(timeout_s=1.0)
    assert f.image.ndim == 2 and f.image.max() == 200


def test_a_slow_reader_gets_the_newest_frame_not_a_queue(sender_factory) -> None:
    s = sender_factory()
    with _source(s.port) as src:
        a = src.grab(timeout_s=1.0)
        time.sleep(0.4)  # ten frames sent meanwhile
        b = src.grab(timeout_s=1.0)
        c = src.grab(timeout_s=1.0)
    assert b.index - a.index >= 5 and c.index == b.index + 1  # the newest, then the next: no queue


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
        served = [_column(src.grab(timeout_s=1.0).image) for _ in range(12)]
        assert src.reconnects == 0 and s.clients == 1
    assert 5 not in served and {4, 6} <= set(served)  # image 5 (the spoilt one) never served, its neighbours were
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
        with pytest.raises(ImageSourceError):  # a FrameTimeout first (a subclass), or the source lost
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


def test_a_crop_is_applied_and_one_outside_the_frames_refused(sender_factory) -> None:
    s = sender_factory()
    ctx = DriverContext(clock=WallClock(), image_size_rc=(20, 40))
    with IgtlImageSource(IgtlOptions(port=s.port, crop={"row": 15, "col": 0, "rows": 20, "cols": 40}), ctx) as src:
        crops = [src.grab(timeout_s=1.0).image for _ in range(12)]
    assert all(c.shape == (20, 40) and (c[:5] == 10).all() and (c[15:] == 10).all() for c in crops)
    assert any((c[5:15] == 200).any() for c in crops)  # the square (frame rows 20-30) at crop rows 5-15
    bad = IgtlImageSource(IgtlOptions(port=s.port, crop={"row": 50, "col": 0, "rows": 20, "cols": 40}), ctx)
    with pytest.raises(DriverError, match=r"does not fit in the 60x80 grabbed image: fix image_source\.crop"):
        bad.open()


def test_a_server_that_sends_only_keep_alives_is_named_at_open(sender_factory) -> None:
    """No image comes: the open fails in bounded time saying what was read (the keep-alives), not 'closed'."""
    s = sender_factory(images=False)
    src = _source(s.port, max_reconnects=0)
    with pytest.raises(DriverError) as err:
        src.open()
    msg = str(err.value)
    assert "\n" not in msg and "STATUS -" in msg and "closed" not in msg, msg


def test_the_frame_period_is_measured_before_the_first_grab(sender_factory) -> None:
    """A 10 Hz server and no fps_hz: the period the core's frame reader sets its grab timeout from is 0.1 s at
    open (the first frames' stamps), not the 25 Hz default."""
    s = sender_factory(period_s=0.1)
    with _source(s.port) as src:
        assert src.frame_period_s == pytest.approx(0.1, abs=0.02)


def test_the_benchmark_counts_what_a_sender_process_sent() -> None:
    """``benchmarks.bench_igtl`` (a sender in its own process, the source here): every frame but those in flight at
    the end received, a CPU figure per frame, the report saying whether the 2 ms target holds."""
    from benchmarks import bench_igtl

    res = bench_igtl.run(seconds=1.5, size_rc=(ROWS, COLS))
    assert res["frames_sent"] is not None and res["frames_sent"] - 3 <= res["frames_received"] <= res["frames_sent"]
    assert res["frames_received"] >= 30 and 0 < res["cpu_ms_per_frame"] < 1000
    assert 0 < res["crc_ms"] and 0 < res["decode_ms"]
    text = bench_igtl.report(res)
    assert f"{COLS}x{ROWS} grey" in text and ("PASS" in text) == res["pass"]
