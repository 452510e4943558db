"""The image source's time offset (``image_source.time_offset_s``): added once, by the frame reader, to every
frame's stamp; every pairing of an image with a pose uses the resulting content time (the servo loop, the
crossing check, sweeps, ``usrobot convert``); recorded with the session, written to calibration.json and to the
PLUS device set as the video device's ``LocalTimeOffsetSec``."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import REPO, apply_edits

from usrobot import geometry as geo
from usrobot.config import load_config, read_yaml
from usrobot.formats.convert import convert_session
from usrobot.formats.sequence import open_sequence
from usrobot.frames import FrameReader
from usrobot.interfaces import ConfigError, Frame
from usrobot.recording import Recorder, read_session
from usrobot.runtime import open_devices
from usrobot.wrappers import SourceWrapper

PERIOD = 0.04
SPEED = np.array([0.01, 0.0, 0.0])  # m/s along x


def _cfg(tmp_path: Path, **edits: Any) -> Path:
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _pose(t: float) -> np.ndarray:
    """A flange moving at ``SPEED`` and turning 0.1 rad/s about z: the pose at time ``t``."""
    return geo.make_T(geo.rotation_from_theta_u([0.0, 0.0, 0.1 * t]), SPEED * t)


# -- the config key ------------------------------------------------------------------------------------------------
def test_the_offset_is_a_core_key_of_the_image_source_block(tmp_path: Path) -> None:
    cfg = load_config(_cfg(tmp_path, **{"image_source.time_offset_s": -0.15}))
    assert cfg.image_source.time_offset_s == -0.15
    assert "time_offset_s" not in cfg.drivers["image_source"].options.model_dump()  # not the driver's option
    assert load_config(REPO / "configs" / "sim.yaml").image_source.time_offset_s == 0.0
    for bad in (2.5, -3.0, "soon"):
        with pytest.raises(ConfigError) as info:
            load_config(_cfg(tmp_path, **{"image_source.time_offset_s": bad}))
        assert info.value.key_path == "image_source.time_offset_s"


# -- the frame reader: the one place ---------------------------------------------------------------------------------
class _Source:
    frame_period_s = PERIOD

    def __init__(self, clock: SimpleNamespace) -> None:
        self.clock, self.k = clock, 0

    def grab(self, timeout_s: float = 1.0) -> Frame:
        self.clock.t = self.k * PERIOD  # the frame is captured, then handed over
        frame = Frame(np.zeros((4, 4), np.uint8), self.k * PERIOD, self.k)
        self.k += 1
        return frame


def _fake_devices(offset: float) -> SimpleNamespace:
    clock = SimpleNamespace(t=0.0)
    clock.now = lambda: clock.t
    robot = SimpleNamespace(pose=lambda: _pose(clock.t), stop=lambda: None)
    return SimpleNamespace(source=_Source(clock), robot=robot, clock=clock, time_offset_s=offset)


def test_the_frame_reader_adds_the_offset_once_and_pairs_the_pose_at_the_content_time() -> None:
    reader = FrameReader(_fake_devices(-0.1))
    frames = [reader.read() for _ in range(12)]
    last = frames[-1]
    assert last.timestamp_s == pytest.approx(11 * PERIOD - 0.1) and last.time_offset_s == -0.1
    assert last.stamp_s == pytest.approx(11 * PERIOD)
    T = reader.pose()  # the pose when the last frame's content was imaged, 0.1 s before its stamp
    assert np.allclose(T, _pose(11 * PERIOD - 0.1), atol=1e-12)
    assert not np.allclose(T, _pose(11 * PERIOD), atol=1e-4)
    plain = FrameReader(_fake_devices(0.0))
    f0 = [plain.read() for _ in range(3)][-1]
    assert f0.timestamp_s == 2 * PERIOD and f0.time_offset_s == 0.0 and plain.poses is None  # untouched
    assert np.array_equal(plain.pose(), _pose(2 * PERIOD))  # no offset: the pose read now


# -- recordings and usrobot convert ----------------------------------------------------------------------------------
def _session(tmp_path: Path, offset: float, n: int = 10) -> Path:
    d = tmp_path / f"rec{offset}"
    with Recorder(d, frame_period_s=PERIOD, background=False, time_offset_s=offset) as rec:
        for k in range(n):
            rec.write(Frame(np.full((8, 8), k, np.uint8), 5.0 + PERIOD * k, k), _pose(5.0 + PERIOD * k))
    return d


def test_a_session_records_the_stamps_and_the_offset(tmp_path: Path) -> None:
    d = _session(tmp_path, -0.08)
    assert json.loads((d / "session.json").read_text())["time_offset_s"] == -0.08
    s = read_session(d)
    assert s.time_offset_s == -0.08 and s.frames[3].timestamp_s == pytest.approx(5.0 + 3 * PERIOD)  # the stamp
    meta = json.loads((d / "session.json").read_text())
    (d / "session.json").write_text(json.dumps({**meta, "time_offset_s": "late"}))
    from usrobot.interfaces import DriverError

    with pytest.raises(DriverError, match="time_offset_s"):
        read_session(d)


def test_convert_pairs_each_frame_with_the_pose_at_its_content_time(tmp_path: Path) -> None:
    off = -0.08  # two frame periods
    out = tmp_path / "late.igs.mha"
    convert_session(_session(tmp_path, off), out)
    seq = open_sequence(out)
    assert seq.header.get("UsrobotTimeOffsetSec") == "-0.08"
    for k in range(2, len(seq)):  # the first two frames' content precedes the first recorded pose
        t = 5.0 + PERIOD * k + off
        assert seq.timestamp(k) == pytest.approx(t, abs=1e-6)
        T, ok = seq.transform(k, "ProbeToReference")
        expect = _pose(t)
        expect[:3, 3] *= 1000
        assert ok and np.allclose(T, expect, atol=1e-6), k
    out0 = tmp_path / "zero.igs.mha"
    convert_session(_session(tmp_path, 0.0), out0)
    seq0 = open_sequence(out0)
    assert "UsrobotTimeOffsetSec" not in seq0.header
    T, _ = seq0.transform(4, "ProbeToReference")
    expect = _pose(5.0 + 4 * PERIOD)
    expect[:3, 3] *= 1000
    assert np.allclose(T, expect, atol=1e-6) and seq0.timestamp(4) == pytest.approx(5.0 + 4 * PERIOD, abs=1e-6)


# -- usrobot sweep ---------------------------------------------------------------------------------------------------
class _Truth(SourceWrapper):
    """The image source, noting each frame's stamp, and the world's true flange pose when it was delivered."""

    def __init__(self, inner: Any, world: Any) -> None:
        super().__init__(inner)
        self.world, self.stamps, self.poses, self.delivered = world, [], [], []

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = self.inner.grab(timeout_s)
        self.stamps.append(frame.timestamp_s)
        self.delivered.append(self.inner.context.clock.now())
        self.poses.append(self.world.true_base_T_ee().copy())
        return frame


@pytest.mark.slow  # a 2.5 s sweep on the simulated world
def test_a_sweep_frame_gets_the_pose_at_its_content_time(tmp_path: Path) -> None:
    """With ``time_offset_s`` -0.12 s each frame of the sweep is stamped 0.12 s earlier and carries the flange pose of
    then (0.6 mm back at 5 mm/s), not the pose at its stamp."""
    import contextlib

    from usrobot.sim.world import World
    from usrobot.sweep import run_sweep

    off = -0.12
    small = {"probe.image_size_px": {"rows": 240, "cols": 320}, "probe.image_center_px": {"row": 120, "col": 160},
             "servo.target_px": {"row": 60, "col": 160},
             "campaign.generate.region_px": {"row_min": 30, "row_max": 200, "col_min": 40, "col_max": 280}}
    sweep = {"kind": "linear", "length_m": 0.01, "speed_m_s": 0.005}
    cfg = load_config(_cfg(tmp_path, sweep=sweep, **small, **{"image_source.time_offset_s": off}))
    seen: dict[str, _Truth] = {}

    @contextlib.contextmanager
    def devices(c):
        def wrap(robot, source, switch):
            seen["src"] = _Truth(source, source.context.service(World))
            return robot, seen["src"], switch

        with open_devices(c, wrap=wrap) as dev:
            yield dev

    res = run_sweep(cfg, tmp_path / "sweep", progress=False, devices=devices)
    assert res.completed, res.message
    src, seq = seen["src"], open_sequence(res.path)
    assert seq.header.get("UsrobotTimeOffsetSec") == "-0.12" and res.summary["time_offset_s"] == off
    stamps, xs = np.array(src.stamps), np.array([T[:3, 3] for T in src.poses])
    worst_content, worst_stamp = 0.0, 0.0
    for k in range(len(seq)):
        t = seq.timestamp(k)
        n = int(seq.frame_fields[k]["FrameNumber"])
        i = n  # the source numbers its frames from 0, one per grab
        assert t == pytest.approx(stamps[i] + off, abs=1e-6)  # the content time
        if t < stamps[0]:
            continue
        at_content = np.array([np.interp(t, src.delivered, xs[:, j]) for j in range(3)]) * 1e3
        T, ok = seq.transform(k, "ProbeToReference")
        assert ok
        worst_content = max(worst_content, float(np.linalg.norm(T[:3, 3] - at_content)))
        worst_stamp = max(worst_stamp, float(np.linalg.norm(T[:3, 3] - xs[i] * 1e3)))
    assert worst_content < 0.005, worst_content
    assert worst_stamp > 0.4, worst_stamp  # the pose at the stamp would be 0.6 mm off at full speed


# -- calibration.json and the PLUS device set ------------------------------------------------------------------------
def _solved_campaign(tmp_path: Path, offset: float) -> Path:
    """A campaign folder (``configs/sim.yaml`` with ``offset``, exact samples) solved by ``usrobot solve``."""
    from test_solve_bad_data import _samples

    from usrobot.cli import main

    d = tmp_path / f"campaign{offset}"
    d.mkdir()
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), {"image_source.time_offset_s": offset})
    (d / "campaign.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    (d / "samples.jsonl").write_text("".join(json.dumps(s) + "\n" for s in _samples(REPO)))
    assert main(["solve", str(d)]) in (0, 1)
    return d


def test_calibration_json_and_the_plus_device_set_carry_the_offset(tmp_path: Path) -> None:
    import xml.etree.ElementTree as ET

    from usrobot.formats.export import PLUS_FILE, SLICER_FILES, export_calibration
    from usrobot.formats.plus_xml import read_plus_config

    late, zero = _solved_campaign(tmp_path, -0.153), _solved_campaign(tmp_path, 0.0)
    assert json.loads((late / "calibration.json").read_text())["time_offset_s"] == -0.153
    assert json.loads((zero / "calibration.json").read_text())["time_offset_s"] == 0.0
    export_calibration(late)
    export_calibration(zero)
    root = ET.parse(late / "export" / PLUS_FILE).getroot()
    devices = root.findall("DataCollection/Device")
    assert [(d.get("Id"), float(d.get("LocalTimeOffsetSec"))) for d in devices] == [("VideoDevice", -0.153)]
    assert read_plus_config(late / "export" / PLUS_FILE).transform("Image", "Probe") is not None
    assert ET.parse(zero / "export" / PLUS_FILE).getroot().findall("DataCollection/Device") == []  # 0: unwritten
    import SimpleITK as sitk

    for name in SLICER_FILES:  # Slicer's transforms carry no time: unaffected (ITK's HDF5 files stamp their
        a, b = (str(d / "export" / name) for d in (late, zero))  # writing time: compared as transforms)
        assert sitk.ReadTransform(a).GetParameters() == sitk.ReadTransform(b).GetParameters()
        assert sitk.ReadTransform(a).GetFixedParameters() == sitk.ReadTransform(b).GetFixedParameters()


# -- the crossing check ------------------------------------------------------------------------------------------------
def test_the_crossing_check_counts_no_frame_imaged_before_the_step_ended() -> None:
    """With the scanner 0.1 s late (offset -0.1) the frames stamped in the first 0.1 s after the step show the
    probe still moving: skipped; the first still frame is the one whose content time is after the step ended."""
    from usrobot.campaign.crossing import MEASURE_FRAMES, SETTLE_FRAMES, _PendingEnd, settle_s

    dev = _fake_devices(-0.1)
    dev.clock.t = 1.0  # the step ended here; the next frame is stamped now
    dev.source.k = 25
    reader = FrameReader(dev)
    seen: list[int] = []

    def extract(image: np.ndarray) -> SimpleNamespace:
        seen.append(reader.last.index)
        return SimpleNamespace(n_found=2, fused=False, points_px=[[10.0, 10.0], [20.0, 30.0]])

    m0 = np.array([15.0, 20.0])
    pending = _PendingEnd(extract, m0, np.array([[10.0, 10.0], [20.0, 30.0]]), dev.clock.now(),
                          settle_s=settle_s(dev.source.frame_period_s))  # one end, as the check makes it
    while pending.result is None:  # fed every frame read, as the check feeds its ends (here at rest)
        pending.feed(reader, reader.grab())
    end = pending.result
    assert end.problem == "" and len(seen) == MEASURE_FRAMES
    first_still = 25 + 3  # stamped 1.12 s: content 1.02 s, the first after 1.0 s
    assert SETTLE_FRAMES < 3 and seen == list(range(first_still, first_still + MEASURE_FRAMES))


# -- the servo loop --------------------------------------------------------------------------------------------------
@pytest.mark.slow  # 3 s of servoing on the simulated world
def test_the_servo_loop_pairs_each_frame_with_the_pose_at_its_content_time(tmp_path: Path) -> None:
    """The features of a frame are put in the base frame with the flange pose when the frame was imaged (its
    stamp + the offset), not the pose when it is processed."""
    from usrobot.servo.task import ServoTask
    from usrobot.sim.world import World

    off = -0.1
    cfg = load_config(_cfg(tmp_path, **{"image_source.time_offset_s": off, "servo.timeout_s": 3.0}))
    seen: dict[str, _Truth] = {}

    def wrap(robot, source, switch):
        seen["src"] = _Truth(source, source.context.service(World))
        return robot, seen["src"], switch

    pairs: list[tuple[float, np.ndarray]] = []
    with open_devices(cfg, wrap=wrap) as dev:
        task = ServoTask.from_config(cfg, dev)
        measure = task.measure

        def spy(st: Any, res: Any, goal: Any) -> Any:
            m = measure(st, res, goal)
            if m is not None:
                pairs.append((task.frames.last.timestamp_s, m.base_T_ee[:3, 3].copy()))
            return m

        task.measure = spy
        task.run()
    src = seen["src"]
    stamps, xs = np.array(src.stamps), np.array([T[:3, 3] for T in src.poses])
    late = [(t, x) for t, x in pairs if t > stamps[0] + 0.2]
    assert len(late) > 30

    def truth(t: float) -> np.ndarray:
        return np.array([np.interp(t, stamps, xs[:, j]) for j in range(3)])

    at_content = max(float(np.linalg.norm(x - truth(t))) for t, x in late)
    at_stamp = max(float(np.linalg.norm(x - truth(t - off))) for t, x in late)
    assert at_content < 0.1 * at_stamp and at_stamp > 5e-4, (at_content, at_stamp)  # 1 mm apart here


def test_a_sweep_takes_the_campaigns_offset_unless_the_config_sets_one(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A campaign that measured its scanner's offset wrote it to calibration.json: a sweep with that calibration
    and no offset in its config pairs its frames at it; an offset the config sets wins, a disagreement warned."""
    from usrobot.sweep import SweepCalibration, sweep_time_offset

    unset = load_config(_cfg(tmp_path))
    cal = SweepCalibration(unset.probe.initial_calibration, unset.probe.center_rc(), "c/calibration.json", -0.2)
    used = sweep_time_offset(unset, cal)
    assert used.image_source.time_offset_set and used.image_source.time_offset_s == -0.2
    assert "using the calibration's -0.2000 s" in caplog.text
    caplog.clear()
    given = load_config(_cfg(tmp_path, **{"image_source.time_offset_s": -0.1}))
    assert sweep_time_offset(given, cal).image_source.time_offset_s == -0.1
    assert "differs from the calibration's -0.2000 s" in caplog.text
    caplog.clear()
    near = SweepCalibration(cal.calibration, cal.center_rc, cal.source, -0.101)
    assert sweep_time_offset(given, near) is given and not caplog.text  # within OFFSET_DISAGREEMENT_S
    no_file = SweepCalibration(cal.calibration, cal.center_rc, "probe.initial_calibration")
    assert sweep_time_offset(unset, no_file) is unset and not unset.image_source.time_offset_set
