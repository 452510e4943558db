"""The servo loop end to end on the simulated world: sec. V.B converges; every stop cause stops the robot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from usrobot.config import load_config, parse_config, read_yaml
from usrobot.runtime import open_devices
from usrobot.servo.loop import ServoTask
from usrobot.servo.task import run_servo_command


def _cfg(repo, name="sim.yaml", **edits):
    data = read_yaml(repo / "configs" / name)
    for dotted, value in edits.items():
        node = data
        keys = dotted.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return parse_config(data, str(repo / "configs" / name))


@pytest.mark.parametrize("name", ["sim.yaml", "sim_true.yaml"])
def test_section_vb_task_converges(repo, tmp_path, name):
    cfg = load_config(repo / "configs" / name)
    res = run_servo_command(cfg, tmp_path, plots=False)
    assert res.converged, res.message
    assert res.final_error_px <= 1.0 and res.final_theta_u_deg <= 0.5
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["converged"] and summary["iterations"] == res.iterations
    header = (tmp_path / "telemetry.csv").read_text().splitlines()[0].split(",")
    for col in ("t_s", "u1", "v1", "u2", "v2", "err_norm_px", "theta_u_deg", "rank", "compute_ms"):
        assert col in header
    data = np.loadtxt(tmp_path / "telemetry.csv", delimiter=",", skiprows=1, ndmin=2)
    rank = data[:, header.index("rank")]
    rank = rank[np.isfinite(rank)]
    assert rank[0] == 4 and rank[-1] == 3  # the rank switches 4 -> 3 as the points join


def _run_task(cfg, **task_kw):
    with open_devices(cfg) as dev:
        task = ServoTask(dev.robot, dev.source, cfg.servo, cfg.safety, cfg.vision, cfg.probe.initial_calibration,
                         cfg.probe.center_rc(), switch=dev.switch, world=dev.world, **task_kw)
        res = task.run()
        return res, dev.robot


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
    import usrobot.servo.loop as loop

    calls = {"n": 0}
    real = loop.extract_points

    def interrupting(*a, **k):
        calls["n"] += 1
        if calls["n"] == 30:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(loop, "extract_points", interrupting)
    res, robot = _run_task(cfg)
    assert res.reason == "interrupted"
    assert np.all(robot.command_log[-1][1] == 0)
