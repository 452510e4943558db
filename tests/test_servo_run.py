"""The servo loop end to end on the simulated world: sec. V.B converges; every stop cause stops the robot."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import OFFSET_KNOWN, apply_edits
from margins import at_least, within

from usrobot.config import parse_config, read_yaml
from usrobot.runtime import open_devices
from usrobot.servo.run import run_servo_command
from usrobot.servo.task import ServoTask

pytestmark = [pytest.mark.slow, pytest.mark.closed_loop]  # end to end: not in the quick loop (pytest -m 'not slow')


def _cfg(repo, name="sim.yaml", **edits):
    data = apply_edits(read_yaml(repo / "configs" / name), edits)
    return parse_config(data, str(repo / "configs" / name))


def _vb_runs(tmp_path_factory, style: str | None) -> dict:
    from conftest import REPO

    out = {}
    for name in ("sim.yaml", "sim_true.yaml"):
        d = tmp_path_factory.mktemp(name.replace(".", "_"))
        # the paper's experiment in the late world, its latency measured (as usrobot latency would): the wire
        # estimates pair each frame with the pose it was imaged at
        edits = dict(OFFSET_KNOWN) if style is None else {"image_source.render.style": style, **OFFSET_KNOWN}
        cfg = _cfg(REPO, name, **edits)
        res = run_servo_command(cfg, d, plots=style is None)
        header = (d / "telemetry.csv").read_text().splitlines()[0].split(",")
        data = np.loadtxt(d / "telemetry.csv", delimiter=",", skiprows=1, ndmin=2)
        out[name] = (res, d, {h: data[:, i] for i, h in enumerate(header)})
    return out


@pytest.fixture(scope="module")
def vb_runs(tmp_path_factory):
    """The sec. V.B task run once with the rough and once with the true spatial parameters (B-mode frames)."""
    return _vb_runs(tmp_path_factory, None)


@pytest.fixture(scope="module")
def vb_runs_disk(tmp_path_factory):
    """The same on round disks: the law's own image paths, without the fused B-mode sections' jitter (about
    1 px per section, which lengthens the path where the sections are held fused)."""
    return _vb_runs(tmp_path_factory, "disk")


@pytest.mark.parametrize("name", ["sim.yaml", "sim_true.yaml"])
def test_section_vb_task_converges(vb_runs, name):
    res, d, tel = vb_runs[name]
    assert res.converged, res.message
    assert res.final_error_px <= 1.0 and res.final_theta_u_deg <= 0.5
    summary = json.loads((d / "summary.json").read_text())
    assert summary["converged"] and summary["iterations"] == res.iterations
    for key in ("time_to_converge_s", "final_error_px", "final_theta_u_deg"):
        assert summary[key] is not None
    for col in ("t_s", "u1", "v1", "u2", "v2", "err_norm_px", "theta_u_deg", "rank", "compute_ms"):
        assert col in tel
    rank = tel["rank"][np.isfinite(tel["rank"])]
    assert rank[0] == 4 and rank[-1] == 3  # the rank switches 4 -> 3 as the points join
    for png in ("fig4_errors.png", "fig5_unit_vectors.png", "fig6_trajectories.png"):
        assert (d / png).stat().st_size > 10_000


def _log_linearity(tel) -> float:
    """R^2 of a straight-line fit of log(error) against time: 1 for a pure exponential decrease."""
    ok = np.isfinite(tel["err_norm_px"]) & (tel["err_norm_px"] > 1.0)
    r = np.corrcoef(tel["t_s"][ok], np.log(tel["err_norm_px"][ok]))[0, 1]
    return float(r * r)


def test_true_parameters_give_straighter_paths_and_a_closer_to_exponential_decrease(vb_runs_disk):
    rough, _, tel_rough = vb_runs_disk["sim.yaml"]
    true, _, tel_true = vb_runs_disk["sim_true.yaml"]
    assert true.path_ratio < rough.path_ratio  # image path length / straight distance
    # the paper's Fig. 4-6 claims, on disks: these runs are the same to the last bit under every BLAS kernel and
    # OpenCV path (tools/margins.py: path ratio 1.092, R^2 0.966 under each), so fixed bounds are not one chaotic draw
    within("path ratio", true.path_ratio, 1.3)
    assert _log_linearity(tel_true) > _log_linearity(tel_rough)
    at_least("log-linearity", _log_linearity(tel_true), 0.9)


def test_wire_directions_converge_with_the_true_parameters(vb_runs):
    res, _, _ = vb_runs["sim_true.yaml"]
    within("wire direction error (deg)", max(res.extras["wire_direction_error_deg"]), 1.0)


def _run_task(cfg, **task_kw):
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev, **task_kw)
        res = task.run()
        return res, dev.robot.driver


@pytest.mark.parametrize(
    ("edits", "reason"),
    [
        ({"robot.faults": [{"kind": "protective_stop", "at_s": 1.0}]}, "robot_fault"),
        ({"robot.faults": [{"kind": "disconnect", "at_s": 1.0}]}, "robot_fault"),
        ({"robot.faults": [{"kind": "exception", "at_s": 1.0}]}, "exception"),
        ({"image_source.faults": [{"kind": "blank_frames", "at_s": 1.0}]}, "features_lost"),
        ({"image_source.faults": [{"kind": "source_dies", "at_s": 1.0}]}, "image_source"),
        ({"servo.timeout_s": 1.0}, "timeout"),
        ({"safety.max_tilt_deg": 2.0}, "safety"),
    ],
)
def test_every_stop_cause_stops_the_robot(repo, edits, reason):
    cfg = _cfg(repo, **edits)
    res, robot = _run_task(cfg)
    assert res.reason == reason, res.message
    assert robot.stop_times, "robot.stop() never called"
    # the robot is commanded to zero within the same simulated instant the fault was seen
    assert res.fault_seen_time_s is None or res.stop_time_s - res.fault_seen_time_s <= robot.control_period_s
    _, last_twist, _ = robot.command_log[-1]
    assert np.all(last_twist == 0)


def test_keyboard_interrupt_stops_the_robot(repo, monkeypatch):
    cfg = _cfg(repo)
    from usrobot.vision.extract import SectionTracker

    calls = {"n": 0}
    real = SectionTracker.extract

    def interrupting(*a, **k):
        calls["n"] += 1
        if calls["n"] == 30:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(SectionTracker, "extract", interrupting)
    res, robot = _run_task(cfg)
    assert res.reason == "interrupted"
    assert np.all(robot.command_log[-1][1] == 0)
