"""Fault matrix (issue 8): every injected fault, during one servo task and during a campaign, stops the robot
within one control period of being seen (simulated time), ends or rides through by policy, names itself, gives
the documented exit code, and leaves ``samples.jsonl`` with every sample recorded before it, intact. Then the
controller's safety envelope: workspace box and sphere, tilt, per-pose timeout, speed and acceleration limits.

The runs and measurements are ``tests/faults`` (``python tools/fault_matrix.py`` also writes ``docs/fault_matrix.md``).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import faults as fm
import numpy as np
import pytest
from margins import within

from usrobot import geometry as geo
from usrobot.cli import EXIT_CODES
from usrobot.spatial import SpatialCalibration

pytestmark = [pytest.mark.slow, pytest.mark.closed_loop]  # end to end: not in the quick loop (pytest -m 'not slow')

TERMINAL = [f for f in fm.FAULTS if not f.recovers]
SAFETY = fm.base_config()["safety"]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Any:
    """The fault-free servo task (first campaign pose), for the fault times and the envelope limits."""
    return fm.run_servo(None, tmp_path_factory.mktemp("baseline") / "out")


def _robot_events(row: Any, method: str) -> list[Any]:
    return [e for e in row.extra["run"].events if e.who == "robot" and e.method == method]


def _check(row: Any, fault: Any, exit_code: int) -> None:
    """What every fault must give, at either level."""
    assert row.exit_code == exit_code, (row.outcome, row.message)
    if fault.recovers:
        assert row.outcome == "recovered", row.message
    else:
        assert row.outcome == fault.reason or row.level == "campaign", row.message
        assert re.search(fault.message, row.message), row.message
    assert row.exposed_s is not None, "the fault never showed"
    if fault.stops or not fault.recovers:
        # zero velocity commanded within one control period of the fault being seen (simulated time)
        assert row.first_stop_s is not None, "no zero-velocity command after the fault"
        assert 0.0 <= row.stop_latency_s <= row.control_period_s, row.stop_latency_s
    if not fault.recovers:
        events = row.extra["run"].events[row.extra["exposed_index"] :]
        moving = [e.t for e in events if e.who == "robot" and e.method == "send_velocity" and e.error is None]
        assert not moving, f"velocity commanded after the fault at {moving[:3]}"
        assert row.moved_after_fault in (None, False)
    # whatever happened, the commanded twists stayed within the safety limits
    assert row.max_linear_m_s <= SAFETY["max_linear_m_s"] * (1 + 1e-9)
    assert row.max_angular_deg_s <= SAFETY["max_angular_deg_s"] * (1 + 1e-9)


def test_fault_free_task_converges_on_the_wires(baseline) -> None:
    assert baseline.outcome == "converged" and baseline.exit_code == 0, baseline.message
    target = np.array(fm.CAMPAIGN_POSES[0][0], dtype=float)
    # each extracted section within the 1 px tolerance, each true one within the fused fit's 1 px of it (Fig. 3b)
    within("true sections off target (px)", np.max(np.linalg.norm(baseline.extra["true_px"] - target, axis=1)), 2.0)
    assert baseline.max_linear_m_s <= SAFETY["max_linear_m_s"] * (1 + 1e-9)


@pytest.mark.parametrize("fault", fm.FAULTS, ids=[f.name for f in fm.FAULTS])
def test_fault_during_a_servo_task(fault, tmp_path) -> None:
    row = fm.run_servo(fault, tmp_path / "out")
    _check(row, fault, 0 if fault.recovers else EXIT_CODES[fault.reason])
    if fault.recovers:
        target = np.array(fm.CAMPAIGN_POSES[0][0], dtype=float)
        within("true sections off target (px)", np.max(np.linalg.norm(row.extra["true_px"] - target, axis=1)), 2.0)


@pytest.mark.parametrize("fault", TERMINAL, ids=[f.name for f in TERMINAL])
def test_fault_during_a_campaign(fault, baseline, tmp_path) -> None:
    at = fm.campaign_fault_time(baseline)
    row = fm.run_campaign(fault, tmp_path / "out", at)
    _check(row, fault, fault.exit_code)
    assert "robot stopped" in row.message and f"samples kept: {row.samples_kept} in" in row.message
    # every sample recorded before the fault is in samples.jsonl, intact, and nothing after it
    assert row.samples_intact, row.extra["records"]
    assert row.samples_kept >= 1
    recs = row.extra["records"]
    assert [r["pose_index"] for r in recs] == list(range(len(recs)))
    assert all(r["t_s"] <= row.exposed_s for r in recs)
    assert not (row.extra["run"].out / "calibration.json").exists()


def test_campaign_rides_through_transient_faults(tmp_path) -> None:
    whole, rows = fm.recovered_campaign(tmp_path / "out")
    assert whole.exit_code == 0, whole.message
    assert whole.samples_intact and whole.samples_kept == len(fm.CAMPAIGN_POSES)
    assert (tmp_path / "out" / "calibration.json").exists()
    for name, row in rows.items():
        _check(row, fm.BY_NAME[name], 0)


def _with_verification_and_sweep() -> dict:
    d = fm.base_config()
    d["campaign"]["verification"] = {"enabled": True}
    d["campaign"]["validation"] = {"enabled": True, "duration_s": 4.0, "start_offset_m": [0.0, 0.12, 0.0]}
    return d


@pytest.fixture(scope="module")
def after_the_poses(tmp_path_factory) -> tuple[float, float]:
    """Simulated times of the last sample and of the start of the sweep, from a fault-free run."""
    row = fm.run_campaign(None, tmp_path_factory.mktemp("verified") / "out", d=_with_verification_and_sweep())
    assert row.exit_code == 0, row.message
    moves = [e.t for e in row.extra["run"].events if e.method == "send_velocity"]
    return row.extra["records"][-1]["t_s"], moves[-1] - 2.0


def test_robot_fault_during_verification_ends_the_campaign(tmp_path, after_the_poses) -> None:
    d = _with_verification_and_sweep()
    d["campaign"]["validation"]["enabled"] = False
    row = fm.run_campaign(fm.BY_NAME["protective stop"], tmp_path / "out", after_the_poses[0] + 4.0, d=d)
    _check(row, fm.BY_NAME["protective stop"], 3)
    assert row.samples_kept == len(fm.CAMPAIGN_POSES) and row.samples_intact


@pytest.mark.parametrize("during", ["verification", "sweep"])
def test_enable_switch_is_honoured_after_the_poses(tmp_path, after_the_poses, during) -> None:
    last, sweep = after_the_poses
    fault = fm.BY_NAME["enable switch released (sim)"]
    at = last + 4.0 if during == "verification" else sweep
    row = fm.run_campaign(fault, tmp_path / "out", at, d=_with_verification_and_sweep())
    _check(row, fault, 3)


# -- safety envelope ---------------------------------------------------------------------------------------
def _probe_path(row: Any) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Probe origins (rough calibration, as the controller sees them) and flange rotations at each pose()."""
    ee_T_probe = SpatialCalibration(**fm.base_config()["probe"]["initial_calibration"]).ee_T_probe()
    ev = [e for e in _robot_events(row, "pose") if e.pose is not None]
    return (
        np.array([(e.pose @ ee_T_probe)[:3, 3] for e in ev]),
        np.array([e.pose[:3, :3] for e in ev]),
        [e.t for e in ev],
    )


def _stopped_at_violation(row: Any, inside: Any) -> float:
    """The first measured pose outside the envelope: the robot is stopped there and then, never commanded after."""
    ee_T_probe = SpatialCalibration(**fm.base_config()["probe"]["initial_calibration"]).ee_T_probe()
    bad = [e for e in _robot_events(row, "pose") if e.pose is not None and not inside(e.pose, e.pose @ ee_T_probe)]
    assert bad, "the envelope was never left"
    t = bad[0].t
    robot = row.extra["run"].robot
    assert min(s for s in robot.stop_times if s >= t) - t <= robot.control_period_s
    assert not [e for e in _robot_events(row, "send_velocity") if e.error is None and e.t >= t]
    return t


def _run_edited(tmp_path: Path, edit: Any, level: str = "servo") -> Any:
    d = fm.base_config()
    edit(d)
    if level == "servo":
        return fm.run_servo(None, tmp_path / "out", d=d)
    return fm.run_campaign(None, tmp_path / "out", d=d)


def test_workspace_box(baseline, tmp_path) -> None:
    p, _, _ = _probe_path(baseline)
    exc = p - p[0]
    axis = int(np.argmax(np.max(np.abs(exc), axis=0)))
    k = int(np.argmax(np.abs(exc[:, axis])))
    wall = p[0, axis] + 0.5 * exc[k, axis]
    lo, hi = p[0] - 1.0, p[0] + 1.0
    (hi if exc[k, axis] > 0 else lo)[axis] = wall
    box = {"min_m": lo.tolist(), "max_m": hi.tolist()}
    row = _run_edited(tmp_path, lambda d: d["safety"].update(workspace=box))
    assert row.exit_code == 5 and row.outcome == "safety"
    assert "left the workspace box" in row.message
    t = _stopped_at_violation(row, lambda T, Tp: bool(np.all(Tp[:3, 3] >= lo) and np.all(Tp[:3, 3] <= hi)))
    # the check runs on every frame: the probe origin is past the wall by at most one frame of motion
    pv, _, tv = _probe_path(row)
    lever = float(np.linalg.norm(SpatialCalibration(**fm.base_config()["probe"]["initial_calibration"]).translation_m))
    step = (SAFETY["max_linear_m_s"] + math.radians(SAFETY["max_angular_deg_s"]) * lever) * 0.04
    assert abs(pv[tv.index(t), axis] - wall) <= step * 1.1


def test_workspace_sphere(baseline, tmp_path) -> None:
    p, _, _ = _probe_path(baseline)
    radius = 0.5 * float(np.max(np.linalg.norm(p - p[0], axis=1)))
    row = _run_edited(tmp_path, lambda d: d["safety"].update(max_workspace_radius_m=radius))
    assert row.exit_code == 5 and row.outcome == "safety"
    assert re.search(rf"mm from its start, limit {radius * 1e3:.1f} mm", row.message), row.message
    _stopped_at_violation(row, lambda T, Tp: np.linalg.norm(Tp[:3, 3] - p[0]) <= radius)


def _max_tilt_deg(row: Any) -> float:
    _, R, _ = _probe_path(row)
    return max(math.degrees(float(np.linalg.norm(geo.theta_u(R[0].T @ r)))) for r in R)


def test_max_tilt(baseline, tmp_path) -> None:
    limit = 0.5 * _max_tilt_deg(baseline)
    row = _run_edited(tmp_path, lambda d: d["safety"].update(max_tilt_deg=limit))
    assert row.exit_code == 5 and row.outcome == "safety"
    assert f"limit {limit:g} deg" in row.message
    R0 = _probe_path(baseline)[1][0]
    _stopped_at_violation(row, lambda T, Tp: np.linalg.norm(geo.theta_u(R0.T @ T[:3, :3])) <= math.radians(limit))


def test_max_tilt_in_a_campaign_and_with_the_can_arm(baseline, tmp_path) -> None:
    """The envelope is the controller's, whatever the driver, and a violation ends a campaign (exit 5)."""
    limit = 0.5 * _max_tilt_deg(baseline)

    def edit(d: dict) -> None:
        d["safety"]["max_tilt_deg"] = limit
        fm.use_can_arm(d, [])

    row = _run_edited(tmp_path, edit, "campaign")
    assert row.exit_code == 5, row.message
    assert re.search(rf"campaign stopped: safety: pose 0: safety envelope: tilt .* limit {limit:g} deg", row.message)
    assert "the probe beyond safety.max_tilt_deg" in row.message  # the key the violation carries
    assert row.samples_kept == 0 and row.samples_intact


def test_per_pose_timeout(baseline, tmp_path) -> None:
    timeout = 0.5 * baseline.extra["summary"]["time_to_converge_s"]
    row = _run_edited(tmp_path, lambda d: d["servo"].update(timeout_s=timeout))
    assert row.exit_code == 1 and row.outcome == "timeout"
    assert f"not converged within {timeout:g} s" in row.message
    robot = row.extra["run"].robot
    assert timeout <= robot.stop_times[-1] <= timeout + 0.04 + 1e-9  # stopped at the first frame past it
    assert not np.any(robot.command_log[-1][1])
    crow = _run_edited(tmp_path / "c", lambda d: d["servo"].update(timeout_s=timeout), "campaign")
    assert crow.exit_code == 1, crow.message  # a failed pose; max_failures 0 ends the campaign
    assert re.search(rf"campaign_failed: pose 0: not converged within {timeout:g} s; aborting", crow.message)


def test_speed_saturation(tmp_path) -> None:
    """Low speed limits: the commanded twists reach them and never exceed them."""
    lin, ang = 0.01, 1.0

    def edit(d: dict) -> None:
        d["safety"].update(max_linear_m_s=lin, max_angular_deg_s=ang)
        d["servo"]["timeout_s"] = 6.0  # long enough to reach rank 3 and the rotation

    row = _run_edited(tmp_path, edit)
    assert 0.99 * lin <= row.max_linear_m_s <= lin * (1 + 1e-9)
    assert 0.99 * ang <= row.max_angular_deg_s <= ang * (1 + 1e-9)


LOW_ACC = {"max_linear_acc_m_s2": 0.05, "max_angular_acc_deg_s2": 20.0}


def test_acceleration_limit(tmp_path) -> None:
    """Low acceleration limits: no command changes by more than limit x frame period from the last one."""
    row = _run_edited(tmp_path, lambda d: d["safety"].update(LOW_ACC))
    assert row.outcome == "converged", row.message
    step_lin = LOW_ACC["max_linear_acc_m_s2"] * 0.04
    step_ang = LOW_ACC["max_angular_acc_deg_s2"] * 0.04
    assert 0.99 * step_lin <= row.max_linear_step_m_s <= step_lin * (1 + 1e-9)
    assert 0.99 * step_ang <= row.max_angular_step_deg_s <= step_ang * (1 + 1e-9)


def test_acceleration_limit_holds_after_a_lost_frame_stop(tmp_path) -> None:
    fault = fm.BY_NAME["dropped frames (0.1 s)"]
    d = fm.base_config()
    d["safety"].update(LOW_ACC)
    row = fm.run_servo(fault, tmp_path / "out", d=d)
    assert row.outcome == "recovered"
    assert row.max_linear_step_m_s <= LOW_ACC["max_linear_acc_m_s2"] * 0.04 * (1 + 1e-9)
    assert row.max_angular_step_deg_s <= LOW_ACC["max_angular_acc_deg_s2"] * 0.04 * (1 + 1e-9)
