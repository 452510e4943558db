"""Session recording: lossless frames, append-only journal with poses, torn tail tolerated, bad lines refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot.interfaces import DriverContext, DriverError, Frame, ImageSource
from usrobot.recording import FRAMES_FILE, Recorder, RecordingSource, is_session, read_session
from usrobot.sim.clock import SimClock

RNG = np.random.default_rng(11)


def frames(n: int, t0: float = 5.0, period: float = 0.04) -> list[Frame]:
    return [Frame(RNG.integers(0, 256, (30, 40), dtype=np.uint8), t0 + k * period, 10 + k) for k in range(n)]


def poses(n: int) -> list[np.ndarray]:
    return [geo.make_T(geo.euler_xyz_to_matrix(RNG.normal(0, 0.5, 3)), RNG.normal(0, 0.2, 3)) for _ in range(n)]


def test_round_trip_is_lossless_with_poses(tmp_path: Path) -> None:
    fs, Ts = frames(4), poses(4)
    with Recorder(tmp_path / "s", frame_period_s=0.04) as rec:
        for k, (f, T) in enumerate(zip(fs, Ts, strict=True)):
            rec.write(f, T if k != 2 else None)
    assert rec.frames_written == 4
    assert is_session(tmp_path / "s") and not is_session(tmp_path)
    s = read_session(tmp_path / "s")
    assert len(s) == 4 and s.frame_period_s == 0.04 and not s.torn_tail
    for k, (f, T) in enumerate(zip(fs, Ts, strict=True)):
        r = s.frames[k]
        assert r.index == f.index and r.timestamp_s == f.timestamp_s
        assert np.array_equal(s.load_image(k), f.image)
        if k == 2:
            assert r.base_T_ee is None
        else:
            assert np.array_equal(r.base_T_ee, T)


@pytest.mark.parametrize("background", [False, True])
def test_journal_is_flushed_after_each_frame(tmp_path: Path, background: bool) -> None:
    rec = Recorder(tmp_path, background=background, queue_frames=1)
    for k, f in enumerate(frames(3)):
        rec.write(f)
        if background:
            rec.flush()
        # visible to a reader before close: nothing buffered
        assert len(read_session(tmp_path)) == rec.frames_written == k + 1
    rec.close()
    rec.close()
    with pytest.raises(DriverError, match="closed"):
        rec.write(frames(1)[0])


@pytest.mark.parametrize("background", [False, True])
def test_write_failure_is_reported_and_nothing_after_it_is_stored(tmp_path: Path, background: bool) -> None:
    d = tmp_path / "gone"
    rec = Recorder(d, background=background)
    rec.write(frames(1)[0])
    rec.flush()
    shutil.rmtree(d)  # the folder disappears (unmounted disk)
    f = frames(1)[0]
    with pytest.raises(DriverError, match=r"cannot write .*frame_0000001\.png"):
        rec.write(f)
        rec.flush()
    with pytest.raises(DriverError, match="cannot write"):
        rec.write(f)
    assert rec.frames_written == 1
    with pytest.raises(DriverError, match="cannot write"):
        rec.close()


def test_background_writer_keeps_order_and_owns_a_copy(tmp_path: Path) -> None:
    fs = frames(20)
    buf = np.zeros((30, 40), np.uint8)
    with Recorder(tmp_path, queue_frames=4) as rec:
        for f in fs:
            buf[...] = f.image  # a source reusing its buffer must not corrupt queued frames
            rec.write(Frame(buf, f.timestamp_s, f.index))
    s = read_session(tmp_path)
    assert [r.index for r in s.frames] == [f.index for f in fs]
    assert all(np.array_equal(s.load_image(k), f.image) for k, f in enumerate(fs))


def test_torn_last_line_is_dropped_but_a_bad_middle_line_is_an_error(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        for f in frames(3):
            rec.write(f)
    journal = tmp_path / FRAMES_FILE
    text = journal.read_text()
    journal.write_text(text + text.splitlines()[0][:25])  # crash in the middle of a line
    s = read_session(tmp_path)
    assert len(s) == 3 and s.torn_tail
    lines = text.splitlines()
    journal.write_text(lines[0] + "\n" + lines[1][:30] + "\n" + lines[2] + "\n")
    with pytest.raises(DriverError, match=rf"{FRAMES_FILE}:2: not a frame record"):
        read_session(tmp_path)


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"index": 1.5}, "index must be an integer"),
        ({"timestamp_s": None}, "timestamp_s must be a finite"),
        ({"file": "../etc/passwd"}, "plain file name"),
        ({"file": "frame_9999999.png"}, "is missing"),
        ({"base_T_ee": [[1, 0], [0, 1]]}, "base_T_ee: .*4x4"),
    ],
)
def test_bad_records_name_the_line(tmp_path: Path, patch: dict, message: str) -> None:
    with Recorder(tmp_path) as rec:
        for f in frames(2):
            rec.write(f)
    journal = tmp_path / FRAMES_FILE
    recs = [json.loads(ln) for ln in journal.read_text().splitlines()]
    recs[1].update(patch)
    journal.write_text("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(DriverError, match=rf":2: .*{message}"):
        read_session(tmp_path)


def test_backwards_timestamps_and_unreadable_png_are_errors(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.write(Frame(np.zeros((4, 4), np.uint8), 2.0, 0))
        rec.write(Frame(np.zeros((4, 4), np.uint8), 1.0, 1))
    with pytest.raises(DriverError, match="backwards"):
        read_session(tmp_path)
    other = tmp_path / "b"
    with Recorder(other) as rec:
        png = rec.write(Frame(np.zeros((4, 4), np.uint8), 0.0, 0))
    png.write_bytes(b"not a png")
    with pytest.raises(DriverError, match=r"frame_0000000\.png is not a readable image"):
        read_session(other).load_image(0)


def test_recorder_refuses_bad_input_and_existing_sessions(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        with pytest.raises(ValueError, match="2-D uint8"):
            rec.write(Frame(np.zeros((4, 4, 3), np.uint8), 0.0, 0))
        with pytest.raises(ValueError, match="finite 4x4"):
            rec.write(Frame(np.zeros((4, 4), np.uint8), 0.0, 0), np.full((4, 4), np.nan))
        rec.write(Frame(np.zeros((4, 4), np.uint8), 0.0, 0))
    with pytest.raises(DriverError, match="already holds a recording"):
        Recorder(tmp_path)


class _ListSource(ImageSource):
    def __init__(self, items: list[Frame]) -> None:
        super().__init__(ImageSource.Options(), DriverContext(clock=SimClock()))
        self.items = list(items)

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def grab(self, timeout_s: float = 1.0) -> Frame:
        return self.items.pop(0)

    @property
    def frame_period_s(self) -> float:
        return 0.04


def test_recording_source_records_what_it_passes_on(tmp_path: Path) -> None:
    fs, Ts = frames(3), poses(3)
    it = iter(Ts)
    src = RecordingSource(_ListSource(fs), Recorder(tmp_path), pose_fn=lambda: next(it))
    with src:
        got = [src.grab() for _ in range(3)]
        assert src.frame_period_s == 0.04 and src.dropped_frames == 0
    assert got == fs
    s = read_session(tmp_path)
    assert [r.index for r in s.frames] == [f.index for f in fs]
    assert all(np.array_equal(r.base_T_ee, T) for r, T in zip(s.frames, Ts, strict=True))
