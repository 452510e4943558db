"""The core's stamp filter (``usrobot.stamps``): the grabber's arrival jitter taken out on the frame clock."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import REPO

from usrobot.cli import main
from usrobot.config import load_config, read_yaml
from usrobot.interfaces import ConfigError, Frame
from usrobot.runtime import open_devices
from usrobot.stamps import MIN_FIT_FRAMES, StampFilter, residual_sd_factor

PERIOD = 0.04
JITTER = 0.005


class _Stamped:
    """A source double serving frames at the given stamps (its own clock's, as a driver stamps them)."""

    frame_period_s = PERIOD
    dropped_frames = 0
    stamp_filter_frames = None  # the config's window, as a driver's own stamps
    is_open = True

    def __init__(self, stamps: np.ndarray) -> None:
        self.stamps = iter(stamps)
        self.k = 0

    def grab(self, timeout_s: float = 1.0) -> Frame:
        self.k += 1
        return Frame(image=np.zeros((2, 2), np.uint8), timestamp_s=float(next(self.stamps)), index=self.k)

    def open(self) -> None:
        pass


def _filtered(stamps: np.ndarray, frames: int = 50) -> tuple[np.ndarray, StampFilter]:
    f = StampFilter(_Stamped(stamps), frames)  # type: ignore[arg-type]
    f.open()
    return np.array([f.grab().timestamp_s for _ in stamps]), f


@pytest.mark.parametrize("frames", [20, 50])
def test_jittered_stamps_come_back_to_the_frame_clock(frames: int) -> None:
    """U(-5, 5) ms arrival jitter on a 25 Hz clock: the filtered stamps' error is the line's at its newest point,
    sqrt(1/n + 3 (n-1) / (n (n+1))) of the jitter's sd (0.43 at 20, 0.28 at 50), within 15 % over 3000 frames
    (0.93-1.05 of it over six seeds at 50, 0.99-1.10 at 20; the errors of neighbouring frames share most of their
    window, so 3000 frames hold some 60 independent draws of it)."""
    rng = np.random.default_rng(7)
    ticks = 12.3 + PERIOD * np.arange(3000)
    out, f = _filtered(ticks + rng.uniform(-JITTER, JITTER, ticks.size), frames)
    err = (out - ticks)[frames:]
    expected = JITTER / math.sqrt(3) * residual_sd_factor(frames)
    assert abs(err.mean()) < 0.2 * expected
    assert 0.85 * expected < err.std() < 1.15 * expected
    # three tail draws in a row on one side can restart a 20-frame fit (7 in 60000 frames over 20 seeds; none at 50)
    assert f.restarts <= 2 and np.all(np.diff(out) > 0)


def test_dropped_frames_keep_their_place_on_the_clock() -> None:
    """Gaps of 2 and 5 periods (frames the grabber missed) count as those frames: no restart, the error as without."""
    rng = np.random.default_rng(8)
    ticks = PERIOD * np.delete(np.arange(600), [100, 101, 300, 301, 302, 303, 304])
    out, f = _filtered(ticks + rng.uniform(-JITTER, JITTER, ticks.size))
    assert f.restarts == 0
    assert np.abs(out - ticks)[50:].max() < 0.6 * JITTER


def test_a_clock_moved_under_the_fit_starts_it_again() -> None:
    """The clock moved by 0.335 s (8.375 periods: a reopened grabber, 15 ms out of phase): after a run of
    OUTLIER_RUN frames off the line the fit starts again from it, and the new clock's line takes over."""
    rng = np.random.default_rng(9)
    ticks = PERIOD * np.arange(300)
    ticks[100:] += 0.335
    raw = ticks + rng.uniform(-JITTER, JITTER, ticks.size)
    out, f = _filtered(raw)
    assert f.restarts == 1
    # the frames off the old line, then the new fit's first, keep their own stamps
    np.testing.assert_array_equal(out[100:100 + MIN_FIT_FRAMES], raw[100:100 + MIN_FIT_FRAMES])
    assert np.abs(out - ticks)[160:].max() < 0.6 * JITTER and np.all(np.diff(out) > 0)


def test_a_frame_held_up_on_its_way_keeps_its_stamp_out_of_the_fit() -> None:
    """One frame arriving 12 ms late and one 15 ms early (beyond the fit's band): their own stamps, left out of the
    fit (the frames after them as without); no restart."""
    rng = np.random.default_rng(10)
    ticks = PERIOD * np.arange(200)
    raw = ticks + rng.uniform(-JITTER, JITTER, ticks.size)
    clean, _f = _filtered(raw.copy())
    raw[120] = ticks[120] + 0.012
    raw[150] = ticks[150] - 0.015
    out, f = _filtered(raw)
    assert f.restarts == 0 and out[120] == raw[120] and out[150] == raw[150]
    keep = np.setdiff1d(np.arange(200), [120, 150])
    assert np.abs(out[keep] - clean[keep]).max() < 0.1 * JITTER  # one stamp fewer in the fit, no more


def test_a_held_frame_and_the_one_bunched_behind_it_keep_the_fit_and_the_order() -> None:
    """Every 200 frames one arrives 35 ms late and the next 2 ms after it (the grabber's queue releasing both; the
    sim's ``late_frames`` fault): the second is too soon after the first to be the next frame on the clock. Neither
    restarts the fit, the stamps stay in order, and the frames between are as without the hold-ups."""
    rng = np.random.default_rng(12)
    ticks = PERIOD * np.arange(2000)
    raw = ticks + rng.uniform(-JITTER, JITTER, ticks.size)
    for k in range(100, 2000, 200):
        raw[k] = ticks[k] + 0.035
        raw[k + 1] = raw[k] + 0.002
    out, f = _filtered(raw)
    assert f.restarts == 0 and np.all(np.diff(out) > 0)
    held = np.zeros(ticks.size, bool)
    for k in range(100, 2000, 200):
        held[k:k + 2] = True
    assert np.abs(out - ticks)[50:][~held[50:]].max() < 0.6 * JITTER


def test_regular_stamps_pass_bit_for_bit() -> None:
    """A clock without jitter: the driver's stamps, every bit (an on-time world's runs are unchanged by the filter)."""
    ticks = 3.0 + np.arange(500) * PERIOD
    out, _f = _filtered(ticks)
    np.testing.assert_array_equal(out, ticks)


def test_the_config_key(tmp_path) -> None:
    """``image_source.stamp_filter_frames``: 50 by default, the window in use; 0 leaves the driver's stamps; 1-4
    refused by key."""
    data = read_yaml(REPO / "configs" / "sim.yaml")
    assert load_config(REPO / "configs" / "sim.yaml").image_source.stamp_filter_frames == 50
    for n in (0, 20):
        data["image_source"]["stamp_filter_frames"] = n
        p = tmp_path / f"f{n}.yaml"
        p.write_text(__import__("yaml").safe_dump(data))
        with open_devices(load_config(p)) as dev:
            assert dev.source.window == n
    data["image_source"]["stamp_filter_frames"] = 3
    bad = tmp_path / "bad.yaml"
    bad.write_text(__import__("yaml").safe_dump(data))
    with pytest.raises(ConfigError, match=r"image_source\.stamp_filter_frames.*at least 5"):
        load_config(bad)
    assert main(["check", str(bad)]) == 2


def test_the_late_world_frames_get_their_content_time() -> None:
    """configs/sim.yaml's world (0.15 s late, 5 ms arrival jitter) through open_devices: each frame's stamp +
    the true offset is its content time to the filter's error (0.28 of the jitter's sd at 50 frames, 0.8 ms),
    where the driver's own stamps are off by the jitter (2.9 ms)."""
    cfg = load_config(REPO / "configs" / "sim.yaml")
    filtered, raw = [], []
    with open_devices(cfg) as dev:
        src = dev.source
        for _ in range(400):
            frame = src.grab()
            stamp, content = src.content_log[-1]
            raw.append(stamp - 0.15 - content)
            filtered.append(frame.timestamp_s - 0.15 - content)
    expected = JITTER / math.sqrt(3) * residual_sd_factor(50)
    raw_err, err = np.array(raw[50:]), np.array(filtered[50:])
    assert raw_err.std() > 0.9 * JITTER / math.sqrt(3)
    assert np.sqrt(np.mean(err ** 2)) < 1.2 * expected


def test_convert_gives_a_recorded_frame_the_stamp_the_run_used(tmp_path) -> None:
    """A session recorded with the driver's jittered stamps and the run's filter window: ``usrobot convert`` times
    each frame as the run did (the recorded stamps filtered so, + the offset) and interpolates the recorded poses,
    each at its own stamp, there: a probe moving at 10 mm/s along x is placed at its content time."""
    from usrobot.formats.convert import convert_session
    from usrobot.formats.sequence import open_sequence
    from usrobot.recording import Recorder
    from usrobot.stamps import filter_stamps

    rng = np.random.default_rng(11)
    ticks = 2.0 + PERIOD * np.arange(120)
    raw = ticks + rng.uniform(-JITTER, JITTER, ticks.size)
    off, v = -0.15, 0.01
    d = tmp_path / "rec"
    with Recorder(d, frame_period_s=PERIOD, background=False, time_offset_s=off, stamp_filter_frames=50) as rec:
        for k, t in enumerate(raw):
            T = np.eye(4)
            T[0, 3] = v * t  # read when the frame was delivered, at its own stamp
            rec.write(Frame(np.zeros((8, 8), np.uint8), float(t), k), T)
    convert_session(d, tmp_path / "rec.igs.mha", compress=False)
    seq = open_sequence(tmp_path / "rec.igs.mha")
    run = filter_stamps(raw, PERIOD, 50) + off
    for k in range(10, len(seq)):  # from the first frame whose content time has poses around it
        assert seq.timestamp(k) == pytest.approx(run[k], abs=1e-6)
        T, ok = seq.transform(k, "ProbeToReference")
        assert ok and T[0, 3] == pytest.approx(v * run[k] * 1e3, abs=1e-6)  # mm
    assert np.std(run[50:] - off - ticks[50:]) < 0.5 * np.std(raw - ticks)  # the run's stamps, nearer the clock


def test_a_replay_is_filtered_as_its_run_was_and_written_stamps_not_again(tmp_path) -> None:
    """The ``files`` source tells the filter what its stamps are: a session's, its run's window (20 here, whatever
    the replay config's); a PLUS sequence's, already filtered (0); ``realtime: false``, the clock's (0)."""
    import yaml

    from usrobot.formats.convert import convert_session
    from usrobot.recording import Recorder

    rng = np.random.default_rng(13)
    d = tmp_path / "rec"
    with Recorder(d, frame_period_s=PERIOD, background=False, stamp_filter_frames=20) as rec:
        for k in range(40):
            rec.write(Frame(rng.integers(0, 255, (24, 32), dtype=np.uint8), 1.0 + PERIOD * k, k), np.eye(4))
    convert_session(d, tmp_path / "rec.igs.mha", compress=False)
    data = yaml.safe_load((REPO / "configs" / "replay.yaml").read_text())
    data["probe"].update(image_size_px={"rows": 24, "cols": 32}, image_center_px={"row": 12, "col": 16})
    data["servo"]["target_px"] = {"row": 6, "col": 16}
    for path, realtime, window in ((d, True, 20), (d, False, 0), (tmp_path / "rec.igs.mha", True, 0)):
        data["image_source"].update(path=str(path), kind="auto", realtime=realtime)
        p = tmp_path / "replay.yaml"
        p.write_text(yaml.safe_dump(data))
        with open_devices(load_config(p)) as dev:
            dev.source.grab()
            assert dev.source.window == window, (path, realtime)


def test_recording_a_replay_keeps_the_window_its_stamps_were_filtered_with(tmp_path) -> None:
    """A session recorded with a 20-frame window, replayed (config window 50) and recorded again: the new session
    says 20, the window the replay's stamps were filtered with, and the source's period once open."""
    import json

    import yaml

    from usrobot.recording import Recorder, read_session

    d = tmp_path / "rec"
    rng = np.random.default_rng(14)
    with Recorder(d, frame_period_s=PERIOD, background=False, stamp_filter_frames=20) as rec:
        for k in range(30):
            rec.write(Frame(rng.integers(0, 255, (24, 32), dtype=np.uint8), 1.0 + PERIOD * k, k), np.eye(4))
    data = yaml.safe_load((REPO / "configs" / "replay.yaml").read_text())
    data["probe"].update(image_size_px={"rows": 24, "cols": 32}, image_center_px={"row": 12, "col": 16})
    data["servo"]["target_px"] = {"row": 6, "col": 16}
    data["image_source"].update(path=str(d), kind="session")
    data["recording_dir"] = str(tmp_path / "again")
    p = tmp_path / "replay.yaml"
    p.write_text(yaml.safe_dump(data))
    with open_devices(load_config(p)) as dev:
        assert dev.source.window == 20
        for _ in range(5):
            dev.source.grab()
    meta = json.loads((tmp_path / "again" / "session.json").read_text())
    assert meta["stamp_filter_frames"] == 20 and meta["frame_period_s"] == pytest.approx(PERIOD)
    assert read_session(tmp_path / "again").stamp_filter_frames == 20
