"""v4l2 image source: the pure conversion on synthetic raw buffers, the capture loop through OpenCV on a
video file, the timestamp logic, and clear errors at open."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from usrobot.drivers.v4l2 import Crop, FrameTimer, V4L2ImageSource, to_gray

from usrobot.interfaces import DriverContext, DriverError, FrameTimeout, ImageSourceError, SimClock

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
def test_driver_timestamps_mapped_on_the_clock_and_gaps_counted() -> None:
    timer = FrameTimer(period_s=0.04)
    # driver stamps in its own time base (e.g. 1000 s since boot), read 5 ms later on the run's clock
    stamps = [1000.00, 1000.04, 1000.08, 1000.20, 1000.24]  # 0.08 -> 0.20 misses two frames
    out = [timer.stamp(d, now_s=10.005 + (d - 1000.0) + 0.002 * k) for k, d in enumerate(stamps)]
    assert np.allclose(np.diff(out), np.diff(stamps))
    assert out[0] == pytest.approx(10.005)
    assert timer.dropped == 2 and timer.source == "driver"


def test_non_increasing_driver_timestamps_fall_back_to_the_clock() -> None:
    timer = FrameTimer(period_s=0.04)
    a = timer.stamp(5.00, now_s=1.00)
    b = timer.stamp(5.04, now_s=1.04)
    c = timer.stamp(5.04, now_s=1.08)  # not increasing -> clock from now on
    d = timer.stamp(9.99, now_s=1.12)
    assert (a, b) == (pytest.approx(1.00), pytest.approx(1.04))
    assert (c, d) == (pytest.approx(1.08), pytest.approx(1.12))
    assert timer.source == "clock" and timer.dropped == 0
    t2 = FrameTimer(period_s=0.04)
    assert t2.stamp(float("nan"), now_s=2.0) == 2.0 and t2.source == "clock"
    assert FrameTimer(0.04, use_driver=False).stamp(7.0, now_s=3.0) == 3.0


# -- capture loop through OpenCV on a file ----------------------------------------------------------------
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


def test_capture_loop_on_a_video_file(video: Path) -> None:
    src = make(
        video, fourcc="MJPG", width_px=64, height_px=48, fps_hz=25.0, crop={"row": 5, "col": 25, "rows": 20, "cols": 20}
    )
    with src:
        assert src.frame_period_s == pytest.approx(0.04)
        frames = [src.grab() for _ in range(N_FRAMES - 1)]  # the first frame of the file was the open check
        with pytest.raises(FrameTimeout):
            src.grab()
    for k, f in enumerate(frames, start=1):
        assert f.image.shape == (20, 20) and f.image.dtype == np.uint8
        assert f.index == k - 1
        assert abs(int(f.image[0, 0]) - 10 * k) <= 2  # background level of file frame k
        assert f.image[10, 10] >= 240  # the square, at (row 15, col 35) of the full picture
    ts = np.array([f.timestamp_s for f in frames])
    assert ts[0] == pytest.approx(100.0)  # the simulated clock did not move: stamps come from the driver
    assert np.allclose(np.diff(ts), 0.04, atol=1e-6)
    assert src.timestamp_source == "driver" and src.dropped_frames == 0


def test_source_that_stops_delivering_is_dead(video: Path) -> None:
    with make(video, max_consecutive_timeouts=2) as src:
        for _ in range(N_FRAMES - 1):
            src.grab()
        with pytest.raises(FrameTimeout):
            src.grab()
        with pytest.raises(ImageSourceError, match="2 times in a row"):
            src.grab()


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
