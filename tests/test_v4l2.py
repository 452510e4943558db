"""v4l2 image source: the pure conversion on synthetic raw buffers, the timestamp logic, the grabber thread on
the capture double of ``tests/doubles/capture.py`` (a device that stalls, drops frames, grants more buffers than
asked and drops off USB), the capture loop through real OpenCV on a video file, and clear errors at open."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import WALL_CLOCK
from doubles.capture import FakeGrabber, frame_number
from usrobot.drivers.v4l2 import Crop, FrameTimer, V4L2ImageSource, to_gray

from usrobot.interfaces import DriverContext, DriverError, FrameTimeout, ImageSourceError, WallClock
from usrobot.sim.clock import SimClock

pytestmark = WALL_CLOCK  # the capture double delivers its frames on the wall clock
RNG = np.random.default_rng(3)
GRAY = RNG.integers(0, 256, (6, 8), dtype=np.uint8)


def yuyv(gray: np.ndarray, uyvy: bool = False) -> np.ndarray:
    """Packed YUYV (or UYVY) bytes of a gray picture with random chroma, as OpenCV's raw (h, w, 2) array."""
    chroma = RNG.integers(0, 256, gray.shape, dtype=np.uint8)
    pair = (chroma, gray) if uyvy else (gray, chroma)
    return np.stack(pair, axis=2)


def test_raw_grey_passes_through() -> None:
    assert np.array_equal(to_gray(GRAY, "GREY", None), GRAY)


def test_flat_grey_needs_and_uses_the_frame_size() -> None:
    flat = GRAY.reshape(1, -1)
    assert np.array_equal(to_gray(flat, "GREY", None, shape=(6, 8)), GRAY)
    with pytest.raises(ImageSourceError, match="no frame size"):
        to_gray(flat, "GREY", None)
    with pytest.raises(ImageSourceError, match="does not fit"):
        to_gray(flat, "GREY", None, shape=(5, 8))


@pytest.mark.parametrize("fmt", ["YUYV", "YUY2", "UYVY"])
def test_packed_yuv_gives_the_luma(fmt: str) -> None:
    raw = yuyv(GRAY, uyvy=fmt == "UYVY")
    assert raw.shape == (6, 8, 2)
    assert np.array_equal(to_gray(raw, fmt, None), GRAY)
    # the same bytes as a flat buffer: byte order Y0 U0 Y1 V0 (YUYV) or U0 Y0 V0 Y1 (UYVY)
    flat = raw.reshape(1, -1)
    luma = flat[0, 1::2] if fmt == "UYVY" else flat[0, 0::2]
    assert np.array_equal(luma.reshape(6, 8), GRAY)
    assert np.array_equal(to_gray(flat, fmt, None, shape=(6, 8)), GRAY)


def test_bgr_uses_rec601_luma() -> None:
    bgr = RNG.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    expected = 0.114 * bgr[..., 0] + 0.587 * bgr[..., 1] + 0.299 * bgr[..., 2]
    out = to_gray(bgr, None, None)
    assert out.shape == (6, 8) and out.dtype == np.uint8
    assert np.max(np.abs(out - expected)) <= 0.5 + 1e-9
    bgra = np.concatenate([bgr, np.full((6, 8, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(to_gray(bgra, None, None), out)
    # a gray picture converted to BGR by OpenCV comes back exactly
    assert np.array_equal(to_gray(np.repeat(GRAY[..., None], 3, axis=2), "GREY", None), GRAY)


def test_mjpg_buffer_is_decoded() -> None:
    smooth = np.add.outer(np.arange(16) * 8, np.arange(24) * 4).astype(np.uint8)
    ok, jpg = cv2.imencode(".jpg", smooth, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    out = to_gray(jpg.reshape(1, -1), "MJPG", None)
    assert out.shape == (16, 24)
    assert np.max(np.abs(out.astype(int) - smooth)) <= 3
    with pytest.raises(ImageSourceError, match="corrupt MJPG"):
        to_gray(np.zeros((1, 50), np.uint8), "MJPG", None)


def test_crop_rows_and_cols_in_paper_convention() -> None:
    crop = Crop(row=1, col=2, rows=3, cols=4)
    out = to_gray(yuyv(GRAY), "YUYV", crop)
    assert np.array_equal(out, GRAY[1:4, 2:6])
    assert out.flags["C_CONTIGUOUS"]
    with pytest.raises(ImageSourceError, match="does not fit in the 6x8"):
        to_gray(GRAY, "GREY", Crop(row=4, col=0, rows=3, cols=8))


def test_unusable_buffers_are_refused() -> None:
    with pytest.raises(ImageSourceError, match="dtype uint16"):
        to_gray(np.zeros((4, 4), np.uint16), "Y16 ", None)
    with pytest.raises(ImageSourceError, match="not an image"):
        to_gray(np.zeros((4, 4, 5), np.uint8), None, None)


# -- timestamps ------------------------------------------------------------------------------------------
def test_kernel_timestamps_are_capture_times_without_a_first_frame_offset() -> None:
    """V4L2 buffer stamps are CLOCK_MONOTONIC: a frame's time is the run's clock at the read minus the frame's
    age at the read, whatever the latency of the first frame; gaps count missing frames."""
    timer = FrameTimer(period_s=0.04, mode="kernel")
    stamps = [1000.00, 1000.04, 1000.08, 1000.20, 1000.24]  # 0.08 -> 0.20 misses two frames
    latency = [0.030, 0.006, 0.011, 0.004, 0.008]  # read that long after capture (the first one late)
    clock_offset = 5.0  # the run's clock = time.monotonic() + 5 s
    out = [timer.stamp(d, mono_s=d + lat, now_s=d + lat + clock_offset) for d, lat in zip(stamps, latency, strict=True)]
    assert np.allclose(out, np.array(stamps) + clock_offset, atol=1e-9)
    assert timer.dropped == 2 and timer.source == "driver"
    assert timer.age_s == pytest.approx(0.008)


@pytest.mark.parametrize(
    ("driver_s", "why"),
    [
        (1.7e9, "another clock (CLOCK_REALTIME)"),
        (1000.5, "in the future"),
        (float("nan"), "not a number"),
        (0.0, "none"),
    ],
)
def test_kernel_stamp_not_on_the_monotonic_clock_switches_to_the_clock(driver_s: float, why: str) -> None:
    timer = FrameTimer(period_s=0.04, mode="kernel")
    assert timer.stamp(999.96, mono_s=1000.0, now_s=1000.0) == pytest.approx(999.96)
    assert timer.stamp(driver_s, mono_s=1000.04, now_s=1000.04) == pytest.approx(1000.04), why
    assert timer.source == "clock"
    assert timer.stamp(1000.05, mono_s=1000.08, now_s=1000.08) == pytest.approx(1000.08)  # for good


def test_non_increasing_driver_timestamps_fall_back_to_the_clock() -> None:
    timer = FrameTimer(period_s=0.04, mode="media")
    a = timer.stamp(5.00, mono_s=0.0, now_s=1.00)
    b = timer.stamp(5.04, mono_s=0.0, now_s=1.04)
    c = timer.stamp(5.04, mono_s=0.0, now_s=1.08)  # not increasing -> clock from now on
    d = timer.stamp(9.99, mono_s=0.0, now_s=1.12)
    assert (a, b) == (pytest.approx(1.00), pytest.approx(1.04))  # media position mapped at the first frame
    assert (c, d) == (pytest.approx(1.08), pytest.approx(1.12))
    assert timer.source == "clock" and timer.dropped == 0
    assert FrameTimer(0.04, mode="clock").stamp(7.0, mono_s=2.0, now_s=3.0) == 3.0


# -- the grabber thread on the capture double ----------------------------------------------------------
@pytest.fixture
def grabber(tmp_path, monkeypatch):
    """``grabber(**kw)`` -> a ``FakeGrabber`` that ``cv2.VideoCapture`` opens, and sources opened on it."""
    sources: list[V4L2ImageSource] = []

    def make(**kw) -> FakeGrabber:
        dev = FakeGrabber(tmp_path / "video0", **kw)
        monkeypatch.setattr(cv2, "VideoCapture", dev.open)
        return dev

    def source(dev: FakeGrabber, **opts) -> V4L2ImageSource:
        opts = {"device": str(dev.path), "fourcc": "GREY", **opts}
        src = V4L2ImageSource(V4L2ImageSource.Options(**opts), DriverContext(clock=WallClock()))
        sources.append(src)
        return src

    make.source = source
    yield make
    for src in sources:
        src.close()


def test_grab_never_blocks_longer_than_its_timeout(grabber) -> None:
    """A grabber that loses its input: OpenCV's read waits in select() (here 1 s, 10 s by default) and ignores
    CAP_PROP_READ_TIMEOUT_MSEC; grab() returns at its own timeout."""
    dev = grabber(select_timeout_s=1.0)
    src = grabber.source(dev, max_consecutive_timeouts=3)
    src.open()
    src.grab(timeout_s=0.5)
    dev.stall()
    time.sleep(0.05)  # frames already on their way are served
    while True:
        try:
            src.grab(timeout_s=0.05)
        except FrameTimeout:
            break
    for expect in (FrameTimeout, ImageSourceError):
        t0 = time.monotonic()
        with pytest.raises(expect):
            src.grab(timeout_s=0.1)
        assert time.monotonic() - t0 < 0.1 + 0.15
    dev.resume()
    assert frame_number(src.grab(timeout_s=1.5).image) > 0  # frames again, the timeouts forgotten


@pytest.mark.slow  # the device's frame timing on the wall clock
def test_grab_returns_the_newest_frame_when_the_device_queues_more_buffers(grabber) -> None:
    """Asked for 1 buffer, the driver grants 4 and hands them out oldest first: a reader that pauses would get
    frames from the start of its pause. The grabber thread drains the queue: grab() gives the newest."""
    dev = grabber(min_buffers=4, fps=50.0)
    src = grabber.source(dev, buffer_size=1)
    src.open()
    checked = dev.newest_captured()  # about the frame checked at open: a FIFO would serve the next ones
    time.sleep(0.5)  # the servo loop busy elsewhere for 25 frame periods
    k = frame_number(src.grab().image)
    newest = dev.newest_captured()
    assert k > checked + 8 and k >= newest - 10, (checked, k, newest)
    assert src.skipped_frames > 0 and src.frame_age_s is not None and src.frame_age_s < 0.1


def test_timestamps_are_the_kernel_capture_times(grabber) -> None:
    dev = grabber(fps=25.0, latency_s=0.02)  # each frame dequeued 20 ms after its capture
    src = grabber.source(dev)
    src.open()
    frames = [src.grab(timeout_s=1.0) for _ in range(5)]
    t0, fps = dev.last_capture.t0, dev.last_capture.fps
    for f in frames:
        assert f.timestamp_s == pytest.approx(t0 + frame_number(f.image) / fps, abs=1e-3)
    assert src.timestamp_source == "driver"


@pytest.mark.slow  # the device's frame timing on the wall clock
def test_frames_the_device_drops_are_counted(grabber) -> None:
    dev = grabber(fps=25.0)
    dev.lose(6, 7, 11)
    src = grabber.source(dev)
    src.open()
    served = [frame_number(src.grab(timeout_s=1.0).image) for _ in range(10)]
    assert not {6, 7, 11} & set(served)
    missing = served[-1] - served[0] + 1 - len(served)
    assert missing >= 3 and src.dropped_frames == missing
    assert src.dropped_frames == 3 + src.skipped_frames


def test_every_set_is_checked_and_read_back(grabber, caplog) -> None:
    dev = grabber(formats=("GREY", "Y12 "), rates=(25.0, 50.0))
    with pytest.raises(DriverError, match=r"refused the format: fourcc YUYV \(it gives 'GREY'\)"):
        grabber.source(dev, fourcc="YUYV").open()
    with pytest.raises(DriverError, match=r"refused the format: size 320x240 \(it gives 64x48\)"):
        grabber.source(dev, width_px=320, height_px=240).open()
    with pytest.raises(DriverError, match=r"refused the format: fps 60 \(it gives 50\)"):
        grabber.source(dev, fps_hz=60.0).open()
    with pytest.raises(DriverError, match=r"convert_rgb true \(OpenCV cannot convert 'Y12 ' to BGR"):
        grabber.source(dev, fourcc="Y12 ", convert_rgb=True).open()
    src = grabber.source(dev, width_px=64, height_px=48, fps_hz=50.0)
    src.open()
    assert src.frame_period_s == pytest.approx(0.02)
    src.close()
    fixed = grabber(fixed_buffer_count=True)
    with caplog.at_level(logging.WARNING, logger="usrobot.drivers.v4l2"):
        src = grabber.source(fixed, buffer_size=2)
        src.open()
    assert "did not take buffer_size 2" in caplog.text
    src.grab(timeout_s=1.0)


def test_reopen_after_the_grabber_drops_off_usb(grabber) -> None:
    dev = grabber(select_timeout_s=0.3)
    src = grabber.source(dev, reopen=True, reopen_interval_s=0.05)
    src.open()
    src.grab(timeout_s=1.0)
    dev.unplug()
    with pytest.raises(ImageSourceError, match=r"lost \(device node gone\); reopening every 0\.05 s"):
        for _ in range(50):
            src.grab(timeout_s=0.05)
    dev.replug()
    deadline = time.monotonic() + 2.0
    while True:
        try:
            frame = src.grab(timeout_s=0.2)
            break
        except ImageSourceError:
            assert time.monotonic() < deadline, "not reopened"
            time.sleep(0.02)
    assert src.reopen_count == 1 and dev.opened == 2
    assert frame.timestamp_s == pytest.approx(dev.last_capture.t0 + frame_number(frame.image) / dev.fps, abs=1e-3)


def test_without_reopen_an_unplugged_grabber_stays_lost(grabber) -> None:
    dev = grabber(select_timeout_s=0.3)
    src = grabber.source(dev)
    src.open()
    dev.unplug()
    with pytest.raises(ImageSourceError, match=r"lost \(device node gone: grabber unplugged\?\)"):
        for _ in range(50):
            src.grab(timeout_s=0.05)
    dev.replug()
    time.sleep(0.1)
    with pytest.raises(ImageSourceError, match="lost"):
        src.grab(timeout_s=0.1)
    assert dev.opened == 1


@pytest.mark.slow  # waits out the device's stall
def test_close_with_a_stalled_device_is_bounded(grabber) -> None:
    dev = grabber(select_timeout_s=0.5)
    src = grabber.source(dev)
    src.open()
    dev.stall()
    time.sleep(0.1)
    t0 = time.monotonic()
    src.close()
    assert time.monotonic() - t0 < 0.5 + 0.3  # the grabber thread's read ends at the select timeout


# -- capture loop through real OpenCV on a file ------------------------------------------------------------
N_FRAMES = 12


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """A 64x48 MJPG .avi at 25 fps whose frame k is a flat gray 10*k with a bright square."""
    path = tmp_path_factory.mktemp("v4l2") / "grab.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48), isColor=True)
    assert w.isOpened()
    for k in range(N_FRAMES):
        img = np.full((48, 64, 3), 10 * k, np.uint8)
        img[10:20, 30:40] = 250
        w.write(img)
    w.release()
    return path


def make(video: Path, clock=None, **opts) -> V4L2ImageSource:
    opts = {"device": video.name, "backend": "any", **opts}
    ctx = DriverContext(clock=clock or SimClock(100.0), config_dir=str(video.parent))
    return V4L2ImageSource(V4L2ImageSource.Options(**opts), ctx)


def grab_all(src: V4L2ImageSource) -> list:
    frames = []
    while True:
        try:
            frames.append(src.grab(timeout_s=0.2))
        except FrameTimeout:
            return frames


@pytest.mark.slow  # plays the file at its 25 fps
def test_capture_loop_on_a_video_file(video: Path) -> None:
    """Real OpenCV decoding and cropping; the file plays at its 25 fps and grab() serves the newest frame: each
    served frame is the file frame its media timestamp says, and indices count the frames read."""
    src = make(
        video, fourcc="MJPG", width_px=64, height_px=48, fps_hz=25.0, crop={"row": 5, "col": 25, "rows": 20, "cols": 20}
    )
    with src:
        assert src.frame_period_s == pytest.approx(0.04)
        frames = grab_all(src)
    assert len(frames) >= 2
    ts = np.array([f.timestamp_s for f in frames])
    assert ts[0] == pytest.approx(100.0)  # the simulated clock did not move: stamps come from the file
    k0 = round(int(frames[0].image[0, 0]) / 10)
    k = k0 + np.round((ts - ts[0]) / 0.04).astype(int)  # file frame numbers, from the media timestamps
    for f, kf in zip(frames, k, strict=True):
        assert f.image.shape == (20, 20) and f.image.dtype == np.uint8
        assert abs(int(f.image[0, 0]) - 10 * kf) <= 2  # background level of file frame kf
        assert f.image[10, 10] >= 240  # the square, at (row 15, col 35) of the full picture
    assert np.array_equal(np.diff([f.index for f in frames]), np.diff(k)) and k[-1] == N_FRAMES - 1
    assert src.timestamp_source == "driver" and src.dropped_frames == k[-1] - k[0] + 1 - len(frames)


def test_source_that_stops_delivering_is_dead(video: Path) -> None:
    with make(video, max_consecutive_timeouts=2) as src:
        assert grab_all(src)  # ends with a first timeout at the end of the file
        with pytest.raises(ImageSourceError, match="2 times in a row"):
            src.grab(timeout_s=0.1)


def test_refused_format_is_a_clear_error_at_open(video: Path) -> None:
    with pytest.raises(DriverError, match=r"refused the format: size 320x240 \(it gives 64x48\)"):
        make(video, width_px=320, height_px=240).open()
    with pytest.raises(DriverError, match=r"fourcc GREY \(it gives 'MJPG'\)"):
        make(video, fourcc="GREY").open()
    with pytest.raises(DriverError, match=r"fps 60 \(it gives 25\)"):
        make(video, fps_hz=60.0).open()


def test_crop_outside_the_picture_is_an_error_at_open(video: Path) -> None:
    src = make(video, crop={"row": 40, "col": 0, "rows": 20, "cols": 10})
    with pytest.raises(DriverError, match="no usable frame: crop"):
        src.open()
    assert not src.is_open


def test_missing_device_is_a_clear_error_at_open(tmp_path: Path) -> None:
    missing = tmp_path / "video99"
    src = V4L2ImageSource(V4L2ImageSource.Options(device=str(missing)), DriverContext(clock=SimClock()))
    with pytest.raises(DriverError, match=rf"device {missing} does not exist"):
        src.open()
    not_video = tmp_path / "notes.txt"
    not_video.write_text("not a video")
    src = V4L2ImageSource(V4L2ImageSource.Options(device=str(not_video)), DriverContext(clock=SimClock()))
    with pytest.raises(DriverError, match=r"cannot open .*notes\.txt with the v4l2 backend"):
        src.open()


def test_grab_on_closed_source_and_bad_options(video: Path) -> None:
    with pytest.raises(ImageSourceError, match="closed"):
        make(video).grab()
    with pytest.raises(ValueError):
        V4L2ImageSource.Options(fourcc="GRE")
    with pytest.raises(ValueError):
        V4L2ImageSource.Options(fps_hz=float("inf"))
    with pytest.raises(ValueError):
        V4L2ImageSource.Options(crop={"row": 0, "col": 0, "rows": 0, "cols": 4})
    with pytest.raises(ValueError):
        V4L2ImageSource.Options(buffer_size=11)  # OpenCV's V4L2 backend takes 1..10
