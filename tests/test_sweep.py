"""``usrobot sweep`` on the simulated world: frames, poses and timestamps of the recorded PLUS sequence agree with
the world's truth; the validation string, located in the frames and mapped through the file's transforms, lies
on a straight line where the world puts it; steps are ramped by the guard; faults and Ctrl-C stop the arm and
leave a readable file; a crash leaves a valid durable .igs.mhd; bad sweeps are refused before anything moves."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import OFFSET_KNOWN, REPO, apply_edits

from usrobot import geometry as geo
from usrobot.cli import main
from usrobot.config import load_config, read_yaml
from usrobot.formats.export import plus_image_to_probe
from usrobot.formats.sequence import SequenceWriter, copy_sequence, open_sequence
from usrobot.interfaces import Frame
from usrobot.motion import LinearSweep, PoseHistory, TiltSweep, interpolate_pose, plan_path
from usrobot.runtime import open_devices
from usrobot.sim.world import World
from usrobot.spatial import PAPER_TRUE, SpatialCalibration
from usrobot.validation import fit_line
from usrobot.vision.extract import extract_points
from usrobot.vision.params import VisionParams
from usrobot.wrappers import SourceWrapper

PERIOD = 0.04
SHORT = {"kind": "linear", "length_m": 0.01, "speed_m_s": 0.005}  # 2.5 s, about 63 frames
#: 240x320 frames (cheaper to render and record) where the test needs no string in view
SMALL = {"probe.image_size_px": {"rows": 240, "cols": 320}, "probe.image_center_px": {"row": 120, "col": 160},
         "servo.target_px": {"row": 60, "col": 160},
         "campaign.generate.region_px": {"row_min": 30, "row_max": 200, "col_min": 40, "col_max": 280}}


#: The sweeps here measure the string's straightness against figures taken on round sections (disk frames): on
#: the B-mode sections of configs/sim.yaml's default look the string's single-section centroid carries the
#: section's speckle and echo (the issue-18 report: to be re-measured there).
DISK = {"image_source.render.style": "disk"}
#: A scanner on time (the shipped world's is late: ``_config`` gives its offset as measured): for the tests of a
#: grabber's own stamps and lag, which compare each frame with the world at its capture time
ON_TIME = {"image_source.scanner_latency_s": 0.0, "image_source.scanner_latency_jitter_s": 0.0,
           "image_source.time_offset_s": 0.0}


def _config(tmp_path: Path, sweep: dict[str, Any], name: str = "sweep.yaml", **edits: Any) -> Path:
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), {"sweep": sweep, **DISK, **OFFSET_KNOWN, **edits})
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _calibration_dir(tmp_path: Path, calib: SpatialCalibration, rows: int = 576, cols: int = 768) -> Path:
    d = tmp_path / "campaign"
    d.mkdir(exist_ok=True)
    probe = {"image_size_px": {"rows": rows, "cols": cols}, "image_center_px": {"row": rows / 2, "col": cols / 2}}
    (d / "calibration.json").write_text(json.dumps({**calib.model_dump(), "probe": probe}))
    return d


class Watched(SourceWrapper):
    """The image source, noting the world's true flange pose when each frame is captured; ``lag_s`` > 0 hands
    the frame over that long after its capture (a grabber's transfer: the pose read after grab is later)."""

    def __init__(self, inner: Any, world: Any, clock: Any, lag_s: float = 0.0, interrupt_at: int | None = None):
        super().__init__(inner)
        self.world, self.clock, self.lag_s, self.interrupt_at = world, clock, lag_s, interrupt_at
        self.truth: dict[int, np.ndarray] = {}
        self.truth_after: dict[int, np.ndarray] = {}
        self.grabs = 0

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = self.inner.grab(timeout_s)
        self.truth[frame.index] = self.world.true_base_T_ee().copy()
        self.grabs += 1
        if self.interrupt_at is not None and self.grabs >= self.interrupt_at:
            raise KeyboardInterrupt
        if self.lag_s:
            self.clock.sleep(self.lag_s)
        self.truth_after[frame.index] = self.world.true_base_T_ee().copy()
        return frame


def _watching(lag_s: float = 0.0, interrupt_at: int | None = None):
    """A device factory that wraps the source in ``Watched`` and keeps the opened devices for the test."""
    seen: dict[str, Any] = {}

    @contextlib.contextmanager
    def devices(cfg):
        def wrap(robot, source, switch):
            ctx = source.context
            seen["source"] = Watched(source, ctx.service(World), ctx.clock, lag_s, interrupt_at)
            return robot, seen["source"], switch

        with open_devices(cfg, wrap=wrap) as dev:
            seen["dev"] = dev
            yield dev

    return devices, seen


def _string_points(path: Path, vision: VisionParams) -> tuple[np.ndarray, int]:
    """The string's section in every frame of the file, mapped through its ImageToReference (mm)."""
    seq = open_sequence(path)
    pts = []
    for k, image in seq.frames():
        res = extract_points(image, None, vision)
        if res.n_found >= 1:
            r, c = np.asarray(res.points_px, float)[0]
            T, ok = seq.transform(k, "ImageToReference")
            assert ok
            pts.append((T @ [c, r, 0.0, 1.0])[:3])  # PLUS's Image frame: x = col, y = row
    return np.array(pts), len(seq)


def _line_vs_world(P: np.ndarray, point_mm: np.ndarray, direction: np.ndarray) -> dict[str, float]:
    c, u, dist = fit_line(P)
    d = direction / np.linalg.norm(direction)
    off = (c - point_mm) - ((c - point_mm) @ d) * d
    return {
        "rms_mm": float(np.sqrt(np.mean(dist**2))),
        "max_mm": float(dist.max()),
        "line_offset_mm": float(np.linalg.norm(off)),
        "angle_deg": float(np.degrees(np.arccos(min(1.0, abs(float(u @ d)))))),
        "length_mm": float(np.ptp(P @ u)),
    }


def _world_string(cfg_path: Path) -> tuple[np.ndarray, np.ndarray]:
    s = load_config(cfg_path).world.options.phantom.strings[0]
    return np.array(s.point_m) * 1e3, np.array(s.direction, float)


# -- the pose at a frame's capture time ---------------------------------------------------------------------------
def test_pose_history_interpolates_between_readings() -> None:
    rng = np.random.default_rng(4)
    a = geo.make_T(geo.rotation_from_theta_u(rng.normal(0, 0.3, 3)), rng.normal(0, 0.1, 3))
    step = geo.make_T(geo.rotation_from_theta_u([0.0, 0.2, 0.0]), [0.01, 0.0, 0.0])
    b = a @ step
    h = PoseHistory(keep=3)
    with pytest.raises(ValueError, match="no pose"):
        h.at(0.0)
    h.add(1.0, a)
    h.add(2.0, b)
    mid = h.at(1.25)
    expect = a @ geo.make_T(geo.rotation_from_theta_u([0.0, 0.05, 0.0]), [0.0, 0.0, 0.0])
    assert np.allclose(mid[:3, :3], expect[:3, :3], atol=1e-12)
    assert np.allclose(mid[:3, 3], 0.75 * a[:3, 3] + 0.25 * b[:3, 3], atol=1e-12)
    assert h.at(0.5) is a and h.at(2.0) is b and h.at(9.0) is b  # outside: the nearest reading
    assert np.array_equal(interpolate_pose(a, b, 0.0), a)
    for t in (3.0, 4.0):  # keep=3: the oldest reading drops out
        h.add(t, b)
    assert h.at(1.5) is b
    with pytest.raises(ValueError, match="time order"):
        h.add(3.5, a)


@pytest.mark.slow  # two 2.5 s sweeps on the simulated world
def test_recorded_pose_is_the_pose_at_capture_even_when_frames_arrive_late(tmp_path: Path) -> None:
    """A grabber delivering each frame 25 ms after its capture: the pose read after grab is 0.125 mm further
    on at 5 mm/s; the pose recorded is interpolated back to the capture time."""
    errors = {}
    for lag in (0.0, 0.025):
        out = tmp_path / f"lag{lag}"
        devices, seen = _watching(lag_s=lag)
        cfg = load_config(_config(tmp_path, SHORT, **SMALL, **ON_TIME))
        from usrobot.sweep import run_sweep

        res = run_sweep(cfg, out, progress=False, devices=devices)
        assert res.completed, res.message
        seq = open_sequence(res.path)
        truth, after = seen["source"].truth, seen["source"].truth_after
        err, late = [], []
        for k in range(len(seq)):
            n = int(seq.frame_fields[k]["FrameNumber"])
            T, ok = seq.transform(k, "ProbeToReference")
            assert ok
            err.append(np.linalg.norm(T[:3, 3] - truth[n][:3, 3] * 1e3))
            late.append(np.linalg.norm(after[n][:3, 3] - truth[n][:3, 3]) * 1e3)
        errors[lag] = (max(err), max(late))
    assert errors[0.0][0] < 1e-9  # no lag: the pose read after the grab is the capture pose itself
    assert errors[0.025][1] > 0.1  # reading the pose after a late frame would be 0.125 mm off
    assert errors[0.025][0] < 0.005, errors  # interpolated between the readings around the capture


class Queued(SourceWrapper):
    """A grabber that kept ``backlog`` old buffers in its queue (a V4L2 device read without a newest-frame thread):
    the first grabs hand them out, stamped when they were captured, long before the motion started."""

    def __init__(self, inner: Any, backlog: int) -> None:
        super().__init__(inner)
        self.backlog = backlog

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = self.inner.grab(timeout_s)
        if self.backlog:
            self.backlog -= 1
            return Frame(image=frame.image, timestamp_s=frame.timestamp_s - 1.0 - 0.04 * self.backlog, index=-1)
        return frame


def test_frames_left_in_a_queue_before_the_motion_are_dropped_and_counted() -> None:
    """run_motion never records a frame captured before the motion began (its pose would be a guess)."""
    from usrobot.motion import MotionStats, run_motion

    cfg = load_config(REPO / "configs" / "sim.yaml")
    traj = LinearSweep(kind="linear", length_m=0.002, speed_m_s=0.005, ramp_s=0.1).trajectory(
        cfg.probe.initial_calibration, (288.0, 384.0)
    )
    seen: list[int] = []
    with open_devices(cfg, wrap=lambda r, s, w: (r, Queued(s, 3), w)) as dev:
        st = run_motion(dev, traj, cfg.probe.initial_calibration.ee_T_probe(),
                        lambda f, T: seen.append(f.index), MotionStats())  # fmt: skip
    assert st.stale_frames == 3 and -1 not in seen and st.frames == len(seen) > 0


# -- the sweep on the simulated world: frames, poses, timestamps -----------------------------------------------------
@pytest.mark.slow  # a guarded transfer and a 6.5 s sweep of 576x768 frames
def test_linear_sweep_of_the_validation_string(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """configs/sim.yaml's own sweep: frames, poses and timestamps consistent with the world; the string,
    mapped through the file, on a straight line where the world puts it (true calibration); far from it
    with the rough one (on disk frames: on the default B-mode ones, measured rms 0.037 mm, max 0.144 mm)."""
    cfg_path = _config(tmp_path, read_yaml(REPO / "configs" / "sim.yaml")["sweep"], **ON_TIME)
    cal = _calibration_dir(tmp_path, load_config(cfg_path).world.options.truth)
    devices, seen = _watching()
    out = tmp_path / "true"
    assert main(["sweep", str(cfg_path), "--out", str(out), "--calibration", str(cal / "calibration.json"),
                 "--quiet"], devices=devices) == 0
    assert "wrote" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["sweep.igs.mha", "sweep.json"]  # the durable pair packed
    seq = open_sequence(out / "sweep.igs.mha")
    dev, truth = seen["dev"], seen["source"].truth
    assert seq.shape == (576, 768) and seq.orientation == "MF" and not seq.compressed
    assert 160 <= len(seq) <= 166  # 30 mm at 5 mm/s plus the 0.5 s ramp: 6.5 s of 25 fps
    M = plus_image_to_probe(load_config(cfg_path).world.options.truth, (288.0, 384.0))
    numbers = [int(seq.frame_fields[k]["FrameNumber"]) for k in range(len(seq))]
    stamps = np.array([seq.timestamp(k) for k in range(len(seq))])
    assert np.all(np.diff(numbers) == 1) and np.allclose(np.diff(stamps), PERIOD, atol=1e-6)
    t0 = dev.source.inner._t0
    assert np.allclose(stamps, [t0 + n * PERIOD for n in numbers], atol=1e-6)  # the source's capture times
    positions = []
    for k in range(len(seq)):
        P, ok = seq.transform(k, "ProbeToReference")
        I, oki = seq.transform(k, "ImageToReference")
        assert ok and oki and np.allclose(I, P @ M, atol=1e-6)
        assert np.allclose(P[:3, :3], truth[numbers[k]][:3, :3], atol=1e-9)
        assert np.allclose(P[:3, 3], truth[numbers[k]][:3, 3] * 1e3, atol=1e-6)
        positions.append(P[:3, 3])
    travel = positions[-1] - positions[0]
    normal = (dev.robot.pose() @ load_config(cfg_path).world.options.truth.ee_T_probe())[:3, 2]
    assert abs(np.linalg.norm(travel) - 30.0) < 0.3 and abs(travel @ normal / np.linalg.norm(travel)) > 0.9999
    point, direction = _world_string(cfg_path)
    P, n = _string_points(out / "sweep.igs.mha", load_config(cfg_path).vision)
    assert len(P) == n
    fit = _line_vs_world(P, point, direction)
    # measured: rms 0.015 mm, max 0.040 mm, line 0.009 mm from the world's string, 0.005 deg, 30.6 mm long
    assert fit["rms_mm"] < 0.05 and fit["max_mm"] < 0.12, fit
    assert fit["line_offset_mm"] < 0.05 and fit["angle_deg"] < 0.1 and fit["length_mm"] > 29, fit
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["outcome"] == "completed" and summary["frames"] == len(seq)
    assert summary["stale_frames_dropped"] == 0  # the synthetic source hands out its newest frame: no queue

    rough = tmp_path / "rough"  # default: probe.initial_calibration, the paper's rough guess; 10 mm of the scan
    short = _config(tmp_path, {**SHORT, "start_offset_m": [0.0, 0.12, 0.0]}, "short.yaml")
    assert main(["sweep", str(short), "--out", str(rough), "--quiet"]) == 0
    fit_rough = _line_vs_world(_string_points(rough / "sweep.igs.mha", load_config(cfg_path).vision)[0], point,
                               direction)
    assert fit_rough["line_offset_mm"] > 20 and fit_rough["angle_deg"] > 3, fit_rough  # 40.5 mm, 6.2 deg


def _varied_world(tmp_path: Path, sweep: dict[str, Any], seed: int) -> tuple[Path, SpatialCalibration]:
    """Another truth, another string under the sweep's start (probe frame), another speckle seed, 240x320 px."""
    rng = np.random.default_rng(seed)
    truth = SpatialCalibration(
        sx_m_per_px=float(rng.uniform(1.0e-4, 1.4e-4)), sy_m_per_px=float(rng.uniform(1.0e-4, 1.4e-4)),
        translation_m=tuple(float(x) for x in (rng.uniform(0.18, 0.22), *rng.uniform(-0.01, 0.01, 2))),
        euler_xyz_deg=tuple(float(x) for x in rng.uniform(-5, 5, 3)),
    )
    start = geo.make_T(np.eye(3), [0.30, 0.12, 0.20])
    base_T_probe = start @ truth.ee_T_probe()
    p_probe = np.array([rng.uniform(-0.006, 0.006), rng.uniform(-0.008, 0.008), 0.0])
    d_probe = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0])
    string = {"point_m": geo.transform_points(base_T_probe, p_probe).tolist(),
              "direction": (base_T_probe[:3, :3] @ d_probe).tolist()}
    edits = {"sim.truth": truth.model_dump(), "sim.phantom.strings": [string],
             "image_source.render.seed": seed, "probe.image_size_px": {"rows": 240, "cols": 320},
             "probe.image_center_px": {"row": 120, "col": 160},
             "servo.target_px": {"row": 60, "col": 160}, "campaign.generate.region_px":
             {"row_min": 30, "row_max": 200, "col_min": 40, "col_max": 280}}
    return _config(tmp_path, {**sweep, "start_offset_m": [0.0, 0.12, 0.0]}, f"world{seed}.yaml", **edits), truth


@pytest.mark.slow  # two sweeps of 240x320 frames on varied worlds
@pytest.mark.parametrize(
    ("sweep", "seed"),
    [
        ({"kind": "tilt", "from_deg": -8, "to_deg": 8, "speed_deg_s": 5}, 31),
        ({"kind": "validation", "duration_s": 5}, 32),
    ],
    ids=["tilt", "sec_VC"],
)
def test_string_lies_where_the_world_puts_it_on_varied_worlds(tmp_path: Path, sweep: dict, seed: int) -> None:
    cfg_path, truth = _varied_world(tmp_path, sweep, seed)
    cal = _calibration_dir(tmp_path, truth, 240, 320)
    out = tmp_path / "out"
    assert main(["sweep", str(cfg_path), "--out", str(out), "--calibration", str(cal), "--quiet"]) == 0
    P, n = _string_points(out / "sweep.igs.mha", load_config(cfg_path).vision)
    assert len(P) >= 0.95 * n > 80
    fit = _line_vs_world(P, *_world_string(cfg_path))
    # measured, seeds 31-34: rms 0.014-0.018 mm (max <= 0.05), line 0.008-0.010 mm from the world's string, <= 0.22 deg
    assert fit["rms_mm"] < 0.06 and fit["line_offset_mm"] < 0.06 and fit["angle_deg"] < 0.5, fit
    if sweep["kind"] == "tilt":  # the pivot (first row, centre column) stays where it was
        seq = open_sequence(out / "sweep.igs.mha")
        pivot = np.array([(seq.transform(k, "ImageToReference")[0] @ [160, 0, 0, 1])[:3] for k in range(len(seq))])
        assert np.ptp(pivot, axis=0).max() < 0.02, np.ptp(pivot, axis=0)
        first, last = (geo.theta_u(seq.transform(k, "ProbeToReference")[0][:3, :3]) for k in (0, len(seq) - 1))
        assert abs(math.degrees(np.linalg.norm(last - first)) - 16.0) < 0.3


# -- the guard, faults, Ctrl-C, crashes ------------------------------------------------------------------------------
@pytest.mark.slow  # a 2.5 s sweep
def test_a_step_into_the_guards_limits_is_ramped(tmp_path: Path) -> None:
    """No ramp asked (ramp_s 0) and a low acceleration limit: the step to 15 mm/s reaches the arm as a ramp of
    at most max_linear_acc * period per command."""
    cfg = load_config(_config(tmp_path, {**SHORT, "speed_m_s": 0.015, "length_m": 0.03, "ramp_s": 0.0},
                              **{"safety.max_linear_acc_m_s2": 0.05}, **SMALL))
    devices, seen = _watching()
    from usrobot.sweep import run_sweep

    res = run_sweep(cfg, tmp_path / "out", progress=False, devices=devices)
    assert res.completed
    log = [(t, tw) for t, tw, frame in seen["dev"].robot.driver.command_log if frame == "ee"]
    speeds = np.array([np.linalg.norm(tw[:3]) for _, tw in log])
    step = 0.05 * PERIOD
    assert speeds[0] <= step * (1 + 1e-9) and np.all(np.diff(speeds) <= step * (1 + 1e-9))
    ramp = int(np.argmax(speeds >= 0.015 * (1 - 1e-9)))
    assert 7 <= ramp <= 8 and speeds.max() <= 0.015 * (1 + 1e-12)  # 0.015 / 0.002 = 7.5 commands
    seq = open_sequence(res.path)
    z = np.array([seq.transform(k, "ProbeToReference")[0][:3, 3] for k in range(12)])
    moves = np.linalg.norm(np.diff(z, axis=0), axis=1)
    assert moves[1] < moves[6] < moves[10]  # the recorded poses show the ramp


@pytest.mark.slow  # short sweeps with injected faults
@pytest.mark.parametrize(
    ("edits", "code", "outcome"),
    [
        ({"robot.faults": [{"kind": "protective_stop", "at_s": 1.2}]}, 3, "robot_fault"),
        ({"image_source.faults": [{"kind": "source_dies", "at_s": 1.2}]}, 4, "image_source"),
        ({"enable_switch": {"driver": "sim", "faults": [{"kind": "release", "at_s": 1.2}]}}, 3, "switch_released"),
        # the probe origin (rough calibration) starts at z = 0.2 m and crosses 0.20475 m 1.2 s into the scan
        ({"safety.workspace": {"min_m": [0.3, -0.2, 0.1], "max_m": [0.6, 0.2, 0.20475]}}, 5, "safety"),
    ],
    ids=["protective_stop", "source_dies", "switch_released", "leaves_the_box"],
)
def test_a_fault_mid_sweep_stops_the_arm_and_keeps_the_frames(tmp_path: Path, capsys, edits, code, outcome) -> None:
    cfg_path = _config(tmp_path, SHORT, **edits, **SMALL)
    devices, seen = _watching()
    out = tmp_path / "out"
    assert main(["sweep", str(cfg_path), "--out", str(out), "--quiet"], devices=devices) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sweep stopped: {outcome}:") and "robot stopped" in err[0]
    dev = seen["dev"]
    world = dev.context.service(World)
    assert dev.robot.driver.stop_times and dev.robot.driver.stop_times[-1] >= 1.2 - PERIOD - 1e-9
    T0 = world.true_base_T_ee().copy()
    dev.clock.advance(1.0)  # the arm decelerates at its own limit (1 m/s^2): 5 mm/s stop in 5 ms
    T1 = world.true_base_T_ee().copy()
    dev.clock.advance(1.0)
    assert np.allclose(world.true_base_T_ee(), T1, atol=1e-12)  # at rest
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) < 5e-5
    seq = open_sequence(out / "sweep.igs.mha")
    stop_t = dev.robot.driver.stop_times[-1]
    assert stop_t < 1.5 and abs(len(seq) - stop_t / PERIOD) <= 2  # every frame up to the stop
    assert f"{len(seq)} frames kept" in err[0]
    for k, image in seq.frames():
        assert image.shape == (240, 320) and seq.transform(k, "ProbeToReference")[1]
    assert json.loads((out / "sweep.json").read_text())["outcome"] == outcome


@pytest.mark.slow
def test_ctrl_c_stops_the_arm_and_keeps_the_frames(tmp_path: Path, capsys) -> None:
    devices, seen = _watching(interrupt_at=20)
    out = tmp_path / "out"
    assert main(["sweep", str(_config(tmp_path, SHORT, **SMALL)), "--out", str(out), "--quiet"],
                devices=devices) == 130
    assert "sweep stopped: interrupted: interrupted by SIGINT" in capsys.readouterr().err
    assert seen["dev"].robot.driver.stop_times and not seen["dev"].robot.moving
    assert len(open_sequence(out / "sweep.igs.mha")) == 19


def test_durable_writer_is_a_valid_sequence_at_every_checkpoint(tmp_path: Path) -> None:
    """What a crash leaves: the header lists the frames up to its last checkpoint, the .raw may hold more."""
    rng = np.random.default_rng(5)
    path = tmp_path / "rec.igs.mhd"
    w = SequenceWriter(path, compress=False, durable=True, checkpoint_s=3600.0, fields={"Note": "crash test"})
    frames = [rng.integers(0, 256, (12, 16), dtype=np.uint8) for _ in range(5)]
    poses = [geo.make_T(np.eye(3), [k, 0, 0]) for k in range(5)]
    w.write(frames[0], timestamp_s=0.0, transforms={"ProbeToReference": poses[0]})
    assert w.frames_on_disk == 1 and len(open_sequence(path)) == 1  # on disk from the first frame
    for k in (1, 2):
        w.write(frames[k], timestamp_s=0.04 * k, transforms={"ProbeToReference": poses[k]})
    w.checkpoint()
    w.write(frames[3], timestamp_s=0.12, transforms={"ProbeToReference": poses[3]})
    w._data.flush()  # frame 3's pixels reached the disk, its header line did not: then the process dies
    with pytest.raises(ValueError, match="durable"):
        SequenceWriter(tmp_path / "x.igs.mha", durable=True)
    seq = open_sequence(path)
    assert len(seq) == 3 and seq.header["Note"] == "crash test"
    assert (tmp_path / "rec.igs.raw").stat().st_size == 4 * 12 * 16
    for k, image in seq.frames():
        assert np.array_equal(image, frames[k]) and np.allclose(seq.transform(k, "ProbeToReference")[0], poses[k])
    w.write(frames[4], timestamp_s=0.16)
    w.close()
    assert len(open_sequence(path)) == 5
    with pytest.raises(Exception, match="exists"):
        SequenceWriter(path, compress=False, durable=True)  # never over a recording
    packed = copy_sequence(open_sequence(path), tmp_path / "rec.igs.mha", compress=True)
    seq2 = open_sequence(packed)
    assert seq2.compressed and len(seq2) == 5 and seq2.header["Note"] == "crash test"
    for k, image in seq2.frames():
        assert np.array_equal(image, frames[k])
        assert seq2.frame_fields[k] == open_sequence(path).frame_fields[k]


def test_an_interrupted_copy_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "a.igs.mha"
    with SequenceWriter(path, compress=False) as w:
        for k in range(4):
            w.write(np.full((8, 8), k, np.uint8), timestamp_s=k)

    def stop(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        copy_sequence(open_sequence(path), tmp_path / "b.igs.mha", progress=stop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.igs.mha"]


_CRASH_CHILD = """
import sys
from pathlib import Path
from usrobot.config import load_config
from usrobot.sweep import run_sweep
run_sweep(load_config(sys.argv[1]), Path(sys.argv[2]), progress=False)
"""


@pytest.mark.slow  # a subprocess killed with SIGKILL in the middle of its sweep
def test_kill_9_mid_sweep_leaves_a_valid_durable_sequence(tmp_path: Path) -> None:
    cfg = _config(tmp_path, {"kind": "linear", "length_m": 0.06, "speed_m_s": 0.0005}, **SMALL)  # 2 min of 25 fps
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _CRASH_CHILD, str(cfg), str(out)], stderr=subprocess.PIPE)
    mhd = out / "sweep.igs.mhd"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if mhd.exists() and mhd.stat().st_size > 0 and "0002_Timestamp" in mhd.read_text("latin-1"):
                break  # the second checkpoint is on disk (a second of frames at least)
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        else:
            pytest.fail("no checkpoint within 60 s")
        time.sleep(0.3)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    seq = open_sequence(mhd)  # whatever instant it died at
    assert len(seq) >= 3
    for k, image in seq.frames():
        assert image.shape == (240, 320) and seq.transform(k, "ImageToReference")[1] and seq.timestamp(k) is not None
    assert not (out / "sweep.igs.mha").exists()


# -- refused before anything moves -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("sweep", "edits", "message"),
    [
        ({**SHORT, "speed_m_s": 0.05}, {}, "sweep.speed_m_s: the sweep moves the flange at up to 50.00 mm/s"),
        ({"kind": "tilt", "speed_deg_s": 12}, {"safety.max_linear_m_s": 0.5}, "sweep.speed_deg_s: the sweep turns"),
        ({"kind": "tilt", "speed_deg_s": 2}, {"safety.max_linear_m_s": 0.001}, "sweep.speed_deg_s: the sweep moves"),
        ({**SHORT, "length_m": 0.1}, {}, "sweep: the sweep takes the probe 100.0 mm from its start"),
        ({"kind": "tilt", "from_deg": -30, "to_deg": 30}, {"safety.max_tilt_deg": 20}, "tilts the probe 30.0 deg"),
        ({"kind": "tilt", "pivot_px": {"row": -5, "col": 10}}, {}, "sweep.pivot_px: pixel (-5.0, 10.0) lies outside"),
        ({"kind": "tilt", "from_deg": 5, "to_deg": 5}, {}, "from_deg and to_deg must differ"),
        ({"kind": "spiral"}, {}, "sweep"),
        ({**SHORT, "length_m": -1}, {}, "sweep.linear.length_m"),
    ],
)
def test_bad_sweeps_are_refused_before_anything_moves(tmp_path: Path, capsys, sweep, edits, message) -> None:
    out = tmp_path / "out"
    assert main(["sweep", str(_config(tmp_path, sweep, **edits)), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("config error: ") and "\n" not in err and message in err, err
    assert not out.exists()


def test_sweep_command_errors(tmp_path: Path, capsys) -> None:
    data = read_yaml(REPO / "configs" / "sim.yaml")
    del data["sweep"]
    bare = tmp_path / "bare.yaml"
    bare.write_text(yaml.safe_dump(data))
    assert main(["sweep", str(bare), "--out", str(tmp_path / "o")]) == 2
    assert "sweep: the config has no sweep: block" in capsys.readouterr().err
    cfg = _config(tmp_path, SHORT)
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--calibration", str(tmp_path)]) == 2
    assert "no calibration.json" in capsys.readouterr().err
    cal = _calibration_dir(tmp_path, PAPER_TRUE, 240, 320)
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--calibration", str(cal)]) == 2
    assert "the calibration is for 240x320 px images" in capsys.readouterr().err
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "sweep.igs.mhd").write_text("left by a crash")
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "already holds a sweep" in capsys.readouterr().err
    assert (tmp_path / "o" / "sweep.igs.mhd").read_text() == "left by a crash"


def test_planned_paths() -> None:
    """The nominal path: a linear scan ends its length along its direction, a tilt turns about its pivot."""
    lin = LinearSweep(kind="linear", length_m=0.02, speed_m_s=0.004, direction_probe=(0, 1, 1), ramp_s=1.0)
    traj = lin.trajectory(PAPER_TRUE, (288.0, 384.0))
    assert traj.duration_s == pytest.approx(6.0)
    e = PAPER_TRUE.ee_T_probe()
    plan = plan_path(traj, e, e)
    end_probe = geo.inv(e) @ plan.end_ee0_T_ee @ e  # probe0_T_probe
    assert np.allclose(end_probe[:3, 3], [0, 0.02 / math.sqrt(2), 0.02 / math.sqrt(2)], atol=2e-5)
    assert plan.peak_linear_m_s == pytest.approx(0.004) and plan.max_distance_m == pytest.approx(0.02, abs=2e-5)
    tilt = TiltSweep(kind="tilt", from_deg=-5, to_deg=10, speed_deg_s=3, pivot_px={"row": 100, "col": 300})
    traj = tilt.trajectory(PAPER_TRUE, (288.0, 384.0))
    assert traj.lead_in is not None and traj.duration_s == pytest.approx(5.5)
    plan = plan_path(traj, e, e)
    end = geo.inv(e) @ plan.end_ee0_T_ee @ e
    pivot = np.array([(100 - 288) * PAPER_TRUE.sx_m_per_px, (300 - 384) * PAPER_TRUE.sy_m_per_px, 0.0])
    assert np.allclose(end[:3, :3] @ pivot + end[:3, 3], pivot, atol=1e-6)  # the pivot did not move
    assert np.allclose(geo.theta_u(end[:3, :3]), [0, math.radians(10), 0], atol=1e-4)
    assert math.degrees(plan.max_tilt_rad) == pytest.approx(10.0, abs=0.01)


# -- the campaign's validation sweep: straightness from the reconstructed volume too ------------------------------
@pytest.mark.slow  # two 6 s validation sweeps on the simulated world
@pytest.mark.parametrize("seed", [0, 41])
def test_validation_sweep_measures_the_straightness_in_a_volume_too(tmp_path: Path, seed: int) -> None:
    """The true calibration gives a straight string in the volume as in the points; the rough one bends it."""
    from usrobot.validation import run_validation_sweep

    edits = {"campaign.validation": {"duration_s": 6, "start_offset_m": [0.0, 0.12, 0.0]}}
    # seed 0: configs/sim.yaml's world; else another truth and the string elsewhere under the sweep
    base = _varied_world(tmp_path, SHORT, seed)[0] if seed else REPO / "configs" / "sim.yaml"
    data = apply_edits(read_yaml(base), {**DISK, **OFFSET_KNOWN, **edits})
    cfg_path = tmp_path / "v.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    cfg = load_config(cfg_path)
    with open_devices(cfg) as dev:
        v = run_validation_sweep(cfg, dev, tmp_path, dev.robot.pose(), cfg.world.options.truth)
    vc, vi = v["volume_calibrated"], v["volume_initial"]
    # measured, volume (points): true 0.042 (0.017) mm, rough 1.83 (1.67) mm; seed 41: 0.037 (0.019), 0.71 (0.71)
    assert vc["rms_mm"] < 0.06 and vc["length_mm"] > 10, (vc, v["rms_calibrated_mm"])
    assert vi["rms_mm"] > 10 * vc["rms_mm"], (vi, vc)
    assert v["rms_calibrated_mm"] < 0.05 and v["stale_frames_dropped"] == 0  # a newest-frame source: no queue
    assert v["n_frames"] == pytest.approx(6 / PERIOD, abs=2)  # every frame of the sweep


def test_an_observer_sees_the_sweep_as_a_task_with_every_recorded_frame(tmp_path: Path) -> None:
    """What ``usrobot sweep --monitor`` shows: one task of kind "sweep", each recorded frame, the end reason."""
    from usrobot.observer import Observer

    class Seen(Observer):
        def __init__(self) -> None:
            self.started: list[dict] = []
            self.ended: list[dict] = []
            self.frames: list[float] = []

        def task_started(self, info) -> None:
            self.started.append(dict(info))

        def frame(self, image, row, features) -> None:
            assert image.shape == (240, 320) and np.isnan(features["points_px"]).all()
            self.frames.append(float(row[0]))

        def task_ended(self, info) -> None:
            self.ended.append(dict(info))

    seen = Seen()
    out = tmp_path / "out"
    assert main(["sweep", str(_config(tmp_path, SHORT, **SMALL)), "--out", str(out), "--quiet"], observer=seen) == 0
    n = len(open_sequence(out / "sweep.igs.mha"))
    assert [s["kind"] for s in seen.started] == ["sweep"] and len(seen.ended) == 1
    assert seen.ended[0]["reason"] == "completed" and seen.ended[0]["iterations"] == n
    assert len(seen.frames) == n and seen.frames[0] == 0.0 and np.all(np.diff(seen.frames) > 0)
