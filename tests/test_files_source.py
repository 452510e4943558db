"""files image source: image folders, video files and recorded sessions, realtime or fast, looping."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from usrobot.drivers.files import FilesImageSource

from usrobot.interfaces import DriverContext, DriverError, EndOfRecording, Frame, FrameTimeout, ImageSourceError
from usrobot.recording import Recorder
from usrobot.sim.clock import SimClock

RNG = np.random.default_rng(5)


def make(path: Path | str, clock: SimClock | None = None, config_dir: Path | None = None, **opts) -> FilesImageSource:
    ctx = DriverContext(clock=clock or SimClock(50.0), config_dir=str(config_dir or "."))
    return FilesImageSource(FilesImageSource.Options(path=str(path), **opts), ctx)


@pytest.fixture
def folder(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """img1, img2, img10 (natural order) in three formats, plus a stray text file that is ignored."""
    d = tmp_path / "imgs"
    d.mkdir()
    imgs = [RNG.integers(0, 256, (20, 30), dtype=np.uint8) for _ in range(3)]
    for name, img in zip(["img1.png", "img2.bmp", "img10.tif"], imgs, strict=True):
        assert cv2.imwrite(str(d / name), img)
    (d / "notes.txt").write_text("acquired 2024")
    return d, imgs


def test_folder_in_natural_order_at_its_rate(folder) -> None:
    d, imgs = folder
    clock = SimClock(50.0)
    with make(d.name, clock=clock, config_dir=d.parent, fps_hz=10.0) as src:
        assert src.kind == "folder" and src.frame_period_s == pytest.approx(0.1)
        got = [src.grab() for _ in range(3)]
        with pytest.raises(EndOfRecording, match="end of recording"):  # an ImageSourceError, told by its type
            src.grab()
    assert all(np.array_equal(f.image, img) for f, img in zip(got, imgs, strict=True))
    assert [f.index for f in got] == [0, 1, 2]
    assert [f.timestamp_s for f in got] == pytest.approx([50.0, 50.1, 50.2])
    assert clock.now() == pytest.approx(50.2)  # realtime replay slept on the run's clock


def test_loop_continues_time_and_index(folder) -> None:
    d, imgs = folder
    with make(d, fps_hz=10.0, loop=True) as src:
        got = [src.grab() for _ in range(7)]
    assert [f.index for f in got] == list(range(7))
    assert np.allclose(np.diff([f.timestamp_s for f in got]), 0.1)
    assert np.array_equal(got[3].image, imgs[0]) and np.array_equal(got[6].image, imgs[0])


def test_fast_mode_does_not_wait(folder) -> None:
    d, _ = folder
    clock = SimClock(7.0)
    with make(d, clock=clock, realtime=False) as src:
        got = [src.grab() for _ in range(3)]
    assert clock.now() == 7.0 and [f.timestamp_s for f in got] == [7.0, 7.0, 7.0]


def test_crop_applies_to_files(folder) -> None:
    d, imgs = folder
    with make(d, crop={"row": 2, "col": 3, "rows": 10, "cols": 12}) as src:
        f = src.grab()
    assert np.array_equal(f.image, imgs[0][2:12, 3:15])


def test_unreadable_image_names_the_file(folder) -> None:
    d, _ = folder
    (d / "img2.bmp").write_bytes(b"this is not a bitmap")
    with make(d, realtime=False) as src:
        src.grab()
        with pytest.raises(ImageSourceError, match=r"img2\.bmp is not a readable image") as e:
            src.grab()
    assert isinstance(e.value, DriverError)
    (d / "img1.png").write_bytes(b"nope")
    with pytest.raises(DriverError, match=r"img1\.png is not a readable image"):
        make(d).open()


def test_frames_of_different_size_are_refused(folder) -> None:
    d, _ = folder
    cv2.imwrite(str(d / "img2.bmp"), np.zeros((5, 5), np.uint8))
    with make(d, realtime=False) as src:
        src.grab()
        with pytest.raises(ImageSourceError, match=r"\(5, 5\), not \(20, 30\)"):
            src.grab()


def test_missing_empty_and_wrong_kind(tmp_path: Path) -> None:
    with pytest.raises(DriverError, match="does not exist"):
        make(tmp_path / "nothing").open()
    with pytest.raises(DriverError, match="no image files"):
        make(tmp_path).open()
    text = tmp_path / "config.yaml"
    text.write_text("robot: {}\n")
    with pytest.raises(DriverError, match=r"config\.yaml is not a video file OpenCV can read"):
        make(text).open()
    with pytest.raises(DriverError, match="is a folder, not a video"):
        make(tmp_path, kind="video").open()


def test_video_file_at_its_own_rate(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (32, 24), isColor=True)
    for k in range(5):
        w.write(np.full((24, 32, 3), 40 * k, np.uint8))
    w.release()
    with make(path, loop=True) as src:
        assert src.kind == "video" and src.frame_period_s == pytest.approx(0.05)
        got = [src.grab() for _ in range(7)]
    levels = [int(np.median(f.image)) for f in got]
    assert np.allclose(levels, [0, 40, 80, 120, 160, 0, 40], atol=2)
    assert got[0].image.shape == (24, 32)
    assert np.allclose(np.diff([f.timestamp_s for f in got]), 0.05)


@pytest.fixture
def session(tmp_path: Path) -> tuple[Path, list[Frame], list[np.ndarray]]:
    """A recorded session with irregular timestamps and a gap in the source's indices (a drop)."""
    d = tmp_path / "run1"
    times = [100.0, 100.04, 100.09, 100.13]
    idx = [0, 1, 3, 4]
    frames = [Frame(RNG.integers(0, 256, (16, 16), dtype=np.uint8), t, i) for t, i in zip(times, idx, strict=True)]
    Ts = [np.eye(4) for _ in frames]
    for k, T in enumerate(Ts):
        T[:3, 3] = [0.1 * k, 0.0, 0.3]
    with Recorder(d, frame_period_s=0.04) as rec:
        for f, T in zip(frames, Ts, strict=True):
            rec.write(f, T)
    return d, frames, Ts


def test_session_replayed_at_its_own_timestamps_with_poses(session) -> None:
    d, frames, Ts = session
    clock = SimClock(3.0)
    with make(d, clock=clock) as src:
        assert src.kind == "session" and src.frame_period_s == 0.04
        got = [src.grab() for _ in range(4)]
        with pytest.raises(ImageSourceError, match="end of recording"):
            src.grab()
        for f in got:
            assert np.array_equal(src.pose_at(f.index), Ts[f.index])
        assert src.dropped_frames == 1
        assert len(src.session) == 4
    assert all(np.array_equal(g.image, f.image) for g, f in zip(got, frames, strict=True))
    assert [g.timestamp_s for g in got] == pytest.approx([3.0, 3.04, 3.09, 3.13])


def test_session_loop_maps_poses_by_served_index(session) -> None:
    d, _, Ts = session
    with make(d, loop=True, realtime=False) as src:
        got = [src.grab() for _ in range(6)]
        assert np.array_equal(src.pose_at(got[5].index), Ts[1])
        with pytest.raises(IndexError):
            src.pose_at(-1)


def test_realtime_wait_longer_than_timeout_is_a_frame_timeout(session) -> None:
    d, frames, _ = session
    clock = SimClock(0.0)
    with make(d, clock=clock) as src:
        src.grab()
        with pytest.raises(FrameTimeout):
            src.grab(timeout_s=0.01)
        assert clock.now() == pytest.approx(0.01)
        f = src.grab(timeout_s=1.0)  # the same frame is still served, on time
    assert np.array_equal(f.image, frames[1].image) and f.timestamp_s == pytest.approx(0.04)


def test_pose_at_needs_a_session(folder) -> None:
    d, _ = folder
    with make(d) as src, pytest.raises(DriverError, match="not a recorded session"):
        src.pose_at(0)


def test_grab_on_closed_source() -> None:
    with pytest.raises(ImageSourceError, match="closed"):
        make("x").grab()


# -- PLUS sequence files -------------------------------------------------------------------------------------
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "plus-volrec"


@pytest.fixture
def sequence(tmp_path: Path) -> tuple[Path, list[np.ndarray], list[np.ndarray | None]]:
    """A sequence file with irregular timestamps, a frame without a pose and one with an invalid image."""
    from usrobot.formats.sequence import SequenceWriter

    imgs = [RNG.integers(0, 256, (12, 18), dtype=np.uint8) for _ in range(5)]
    poses: list[np.ndarray | None] = []
    path = tmp_path / "sweep.igs.mha"
    with SequenceWriter(path) as w:
        for k, (im, t) in enumerate(zip(imgs, [20.0, 20.05, 20.09, 20.15, 20.2], strict=True)):
            T = np.eye(4)
            T[:3, 3] = [100.0 * k, 5.0, 300.0]  # mm in the file
            pose = None if k == 1 else T
            poses.append(pose)
            w.write(im, timestamp_s=t, transforms={"ProbeToReference": pose, "StylusToTracker": np.eye(4)},
                    image_ok=k != 3, frame_number=k)
    return path, imgs, poses


def test_sequence_file_replayed_at_its_timestamps_with_poses_in_metres(sequence) -> None:
    path, imgs, poses = sequence
    clock = SimClock(1.0)
    with make(path, clock=clock) as src:
        assert src.kind == "sequence" and src.frame_period_s == pytest.approx(0.05)
        got = [src.grab() for _ in range(4)]  # frame 3 has an invalid image: skipped, counted as dropped
        with pytest.raises(ImageSourceError, match="end of recording"):
            src.grab()
        assert src.dropped_frames == 1
        for f, k in zip(got, [0, 1, 2, 4], strict=True):
            assert np.array_equal(f.image, imgs[k])
            pose = src.pose_at(f.index)
            if poses[k] is None:
                assert pose is None
            else:
                assert np.allclose(pose[:3, 3], poses[k][:3, 3] / 1000)  # base_T_ee in m
    assert [f.timestamp_s for f in got] == pytest.approx([1.0, 1.05, 1.09, 1.2])


def test_sequence_loops_and_other_pose_transforms(sequence) -> None:
    path, imgs, _ = sequence
    with make(path, loop=True, realtime=False, pose_transform="StylusToTracker") as src:
        got = [src.grab() for _ in range(9)]
        assert np.array_equal(got[4].image, imgs[0]) and np.array_equal(got[8].image, imgs[0])
        assert np.array_equal(src.pose_at(got[5].index), np.eye(4))
    with make(path, pose_transform="NoSuchToThing") as src:
        assert src.pose_at(src.grab().index) is None


def test_bad_sequence_files_are_driver_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.igs.mha"
    bad.write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4 4 2\nElementType = MET_UCHAR\n"
                    b"ElementDataFile = LOCAL\n" + bytes(5))
    with pytest.raises(DriverError, match=r"bad\.igs\.mha.*truncated"):
        make(bad).open()
    with pytest.raises(DriverError, match="is a folder, not a sequence"):
        make(tmp_path, kind="sequence").open()


@pytest.mark.skipif(not (DATA / "NwirePhantomFreehand.igs.mha").is_file(), reason=f"PLUS test data not in {DATA}")
def test_plus_recording_replays_with_its_tracker_pose() -> None:
    with make(DATA / "NwirePhantomFreehand.igs.mha", realtime=False, pose_transform="ProbeToTracker") as src:
        frames = [src.grab() for _ in range(97)]
        T = src.pose_at(frames[0].index)
        assert src.frame_period_s == pytest.approx(0.078, abs=0.01)
    assert frames[0].image.shape == (616, 820)
    assert np.allclose(T[:3, 3], [-0.190886, -0.0980911, -1.94907])  # the file's mm, in m
