"""The safety guard (``usrobot.safety``): every motion path is ramped and saturated and stops at the envelope,
the watchdog stops a stalled command stream, and no module but the guard commands a driver."""

from __future__ import annotations

import ast
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import REPO, WALL_CLOCK, apply_edits, parsed_source
from hypothesis import given, settings
from hypothesis import strategies as st

from usrobot import geometry as geo
from usrobot.config import SafetyConfig, parse_config, read_yaml
from usrobot.interfaces import DriverContext, DriverOptions, Robot, SwitchReleased, WallClock, checked_twist
from usrobot.motion import move_to
from usrobot.runtime import open_devices
from usrobot.safety import Envelope, SafetyGuard, SafetyViolation, limit_acceleration
from usrobot.sim.clock import SimClock
from usrobot.sim.robot import SimRobot, SimRobotOptions
from usrobot.sim.switch import SimEnableSwitch, SimSwitchOptions
from usrobot.sim.world import SimWorldOptions, World
from usrobot.spatial import PAPER_ROUGH, PAPER_TRUE, PoseModel
from usrobot.validation import run_validation_sweep

SAFETY = SafetyConfig(max_linear_m_s=0.02, max_angular_deg_s=10.0, max_linear_acc_m_s2=0.5,
                      max_angular_acc_deg_s2=200.0, max_workspace_radius_m=0.08, max_tilt_deg=45.0)  # fmt: skip
PERIOD = 0.04


def _cfg(**edits: Any):
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
    return parse_config(data, str(REPO / "configs" / "sim.yaml"))


def _sim_guard(safety: SafetyConfig = SAFETY, start_deg=(0.0, 0.0, 0.0), switch=None) -> SafetyGuard:
    ctx = DriverContext(clock=SimClock())
    ctx.provide(World(SimWorldOptions(start_pose=PoseModel(translation_m=(0.3, 0.0, 0.2),
                                                           euler_xyz_deg=start_deg))))  # fmt: skip
    robot = SimRobot(SimRobotOptions(latency_s=0.0), ctx)
    robot.open()
    return SafetyGuard(robot, safety, PAPER_ROUGH, ctx.clock, PERIOD, switch)


def _about_probe(T: np.ndarray, tilt_deg: float, offset_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``T`` tilted by ``tilt_deg`` about y around the probe origin (of the rough calibration), then moved."""
    ee_T_probe = PAPER_ROUGH.ee_T_probe()
    base_T_probe = T @ ee_T_probe
    R = geo.rotation_from_theta_u(np.deg2rad([0.0, tilt_deg, 0.0])) @ base_T_probe[:3, :3]
    return geo.make_T(R, base_T_probe[:3, 3] + offset_m) @ geo.inv(ee_T_probe)


def _steps(log: list, safety: SafetyConfig, period: float) -> tuple[float, float]:
    """Largest change between successive commands of one frame (a stop may drop to zero at once, a command must
    ramp even from a stop), over its limit: linear, angular. Each must be <= 1."""
    worst_lin = worst_ang = 0.0
    prev, prev_frame = np.zeros(6), None
    for _, tw, frame in log:
        if np.any(tw):
            d = tw - (prev if frame == prev_frame or not np.any(prev) else np.full(6, np.nan))
            assert np.all(np.isfinite(d)), "frame changed while moving"
            worst_lin = max(worst_lin, float(np.linalg.norm(d[:3])) / (safety.max_linear_acc_m_s2 * period))
            worst_ang = max(
                worst_ang, float(np.linalg.norm(d[3:])) / (math.radians(safety.max_angular_acc_deg_s2) * period)
            )
        prev, prev_frame = tw, frame
    return worst_lin, worst_ang


# -- the guard alone ---------------------------------------------------------------------------------------
def test_a_step_command_is_saturated_and_ramped_from_rest() -> None:
    guard = _sim_guard()
    want = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # far over both speed limits
    sent = [guard.command(want, "base") for _ in range(10)]
    step_lin, step_ang = SAFETY.max_linear_acc_m_s2 * PERIOD, math.radians(SAFETY.max_angular_acc_deg_s2) * PERIOD
    assert np.linalg.norm(sent[0][:3]) == pytest.approx(step_lin)  # one period of acceleration, from rest
    assert np.linalg.norm(sent[0][3:]) == pytest.approx(step_ang)
    assert np.linalg.norm(sent[-1][:3]) == pytest.approx(SAFETY.max_linear_m_s)  # then the speed limit
    assert np.linalg.norm(sent[-1][3:]) == pytest.approx(math.radians(SAFETY.max_angular_deg_s))
    log = list(guard.driver.command_log)
    assert [tw.tolist() for _, tw, _ in log] == [s.tolist() for s in sent]  # what the arm got is what it said
    assert max(_steps(log, SAFETY, PERIOD)) <= 1 + 1e-9
    guard.stop()
    again = guard.command(want, "base")  # after a stop: from zero again
    assert np.linalg.norm(again[:3]) == pytest.approx(step_lin)


def test_the_previous_twist_is_compared_in_the_new_frame() -> None:
    """Switching between base and ee frames, the ramp compares the same motion (rotated by the flange)."""
    guard = _sim_guard(SAFETY.model_copy(update={"max_linear_m_s": 0.1}), start_deg=(0.0, 30.0, 0.0))
    R = guard.pose()[:3, :3]
    step = SAFETY.max_linear_acc_m_s2 * PERIOD
    first = guard.command(np.array([step, 0, 0, 0, 0, 0]), "base")
    np.testing.assert_allclose(first, [step, 0, 0, 0, 0, 0])
    want_ee = np.concatenate([R.T @ [2 * step, 0.0, 0.0], np.zeros(3)])  # one more step along base x
    np.testing.assert_allclose(guard.command(want_ee, "ee"), want_ee, atol=1e-15)  # exactly one step: not cut


def test_bad_twists_are_refused_before_anything_moves() -> None:
    guard = _sim_guard()
    for twist, frame in ((np.array([np.nan, 0, 0, 0, 0, 0]), "ee"), (np.zeros(6), "tool")):
        with pytest.raises(ValueError):
            guard.command(twist, frame)
    assert not guard.driver.command_log


def test_a_released_switch_refuses_the_command() -> None:
    ctx = DriverContext(clock=SimClock())
    switch = SimEnableSwitch(SimSwitchOptions(), ctx)
    switch.open()
    guard = _sim_guard(switch=switch)
    guard.command(np.array([0.001, 0, 0, 0, 0, 0]), "ee")
    switch.release()
    with pytest.raises(SwitchReleased):
        guard.command(np.array([0.001, 0, 0, 0, 0, 0]), "ee")
    assert len(guard.driver.command_log) == 1


@pytest.mark.parametrize(
    ("safety", "offset_m", "tilt_deg", "message"),
    [
        (SafetyConfig(**{**SAFETY.model_dump(), "workspace": {"min_m": [0.0, -1.0, -1.0], "max_m": [0.49, 1.0, 1.0]}}),
         (0.03, 0.0, 0.0), 0.0, "left the workspace box"),
        (SAFETY, (0.0, 0.09, 0.0), 0.0, "mm from its start, limit 80.0 mm"),
        (SAFETY, (0.0, 0.0, 0.0), 46.0, "tilt 46.0 deg from the start, limit 45 deg"),
    ],
    ids=["box", "sphere", "tilt"],
)  # fmt: skip
def test_leaving_the_envelope_stops_and_sends_nothing(safety, offset_m, tilt_deg, message) -> None:
    guard = _sim_guard(safety)
    T0 = guard.pose()
    guard.set_reference(T0)
    guard.command(np.array([0.01, 0, 0, 0, 0, 0]), "base")  # inside: sent
    world = guard.driver.world
    T = _about_probe(T0, tilt_deg, offset_m)
    guard.driver._T[:] = T  # the arm is (somehow) there now
    world.set_true_pose(T)
    guard.pose()
    n = len(guard.driver.command_log)
    with pytest.raises(SafetyViolation, match=message):
        guard.command(np.array([0.01, 0, 0, 0, 0, 0]), "base")
    log = list(guard.driver.command_log)
    assert len(log) == n + 1 and not np.any(log[-1][1])  # only the stop was sent
    assert guard.driver.stop_times[-1] == guard.clock.now()


def test_a_transfer_is_checked_around_its_segment() -> None:
    """The sphere around a point refuses a 12 cm transfer; declared as a transfer (both ends), the capsule
    around the segment allows it, and still refuses a point 9 cm off the segment."""
    A = geo.make_T(np.eye(3), [0.3, 0.0, 0.2])
    B = geo.make_T(np.eye(3), [0.3, 0.12, 0.2])
    mid = geo.make_T(np.eye(3), [0.3, 0.06, 0.2])
    env = Envelope(SAFETY, PAPER_ROUGH)
    env.set_reference(A)
    with pytest.raises(SafetyViolation):
        env.check(B)
    env.set_reference(B, path_from=A)
    env.check(A), env.check(mid), env.check(B)
    with pytest.raises(SafetyViolation, match="mm from its start"):
        env.check(geo.make_T(np.eye(3), [0.3, 0.06, 0.29]))
    # tilt: from the nearer end
    env.set_reference(_about_probe(A, 40.0), path_from=A)
    env.check(_about_probe(A, 20.0))
    env.check(_about_probe(A, 80.0))  # 40 deg from the far end
    with pytest.raises(SafetyViolation, match=r"tilt 50\.0 deg"):
        env.check(_about_probe(A, -50.0))


def test_each_violation_names_the_key_it_broke() -> None:
    """A ``SafetyViolation`` carries the ``safety:`` key of its limit (the campaign's advice names it), whatever
    its message says."""
    A = geo.make_T(np.eye(3), [0.3, 0.0, 0.2])
    p0 = (A @ PAPER_ROUGH.ee_T_probe())[:3, 3]
    box = {"min_m": (p0 - 0.01).tolist(), "max_m": (p0 + 0.01).tolist()}
    env = Envelope(SafetyConfig(workspace=box, max_workspace_radius_m=0.05, max_tilt_deg=30.0), PAPER_ROUGH)
    env.set_reference(A)
    cases = [
        (geo.make_T(np.eye(3), [0.3, 0.0, 0.3]), "safety.workspace"),
        (_about_probe(A, 40.0), "safety.max_tilt_deg"),
    ]
    for T, key in cases:
        with pytest.raises(SafetyViolation) as info:
            env.check(T)
        assert info.value.config_key == key
    env = Envelope(SafetyConfig(max_workspace_radius_m=0.05), PAPER_ROUGH)
    env.set_reference(A)
    with pytest.raises(SafetyViolation) as info:
        env.check(geo.make_T(np.eye(3), [0.3, 0.0, 0.3]))
    assert info.value.config_key == "safety.max_workspace_radius_m"
    assert SafetyViolation("tilt 50 deg").config_key == "safety:"  # raised elsewhere: the block, not a key


def test_envelope_stays_on_the_configured_calibration():
    """The guard checks the workspace on the envelope calibration's probe origin (the configured one, whatever
    calibration a task servos with), not on an estimate's."""
    base_T_ee = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([0.0, 0.0, 0.0])), [0.3, 0.0, 0.2])
    p_rough = (base_T_ee @ PAPER_ROUGH.ee_T_probe())[:3, 3]
    p_true = (base_T_ee @ PAPER_TRUE.ee_T_probe())[:3, 3]
    assert np.linalg.norm(p_rough - p_true) > 0.03  # 37 mm apart: the box below tells them apart
    box = {"min_m": (p_rough - 0.01).tolist(), "max_m": (p_rough + 0.01).tolist()}
    safety = SafetyConfig(workspace=box, max_workspace_radius_m=None)

    def envelope(calibration):
        env = Envelope(safety, calibration)
        env.set_reference(base_T_ee)
        return env

    envelope(PAPER_ROUGH).check(base_T_ee)  # inside: no error
    with pytest.raises(SafetyViolation, match="left the workspace box"):
        envelope(PAPER_TRUE).check(base_T_ee)


def test_devices_put_the_guard_on_the_configured_calibration() -> None:
    """``open_devices`` wraps the robot once; its envelope is on ``probe.initial_calibration`` (not the truth)."""
    cfg = _cfg()
    with open_devices(cfg) as dev:
        assert isinstance(dev.robot, SafetyGuard) and isinstance(dev.robot.driver, SimRobot)
        T = dev.robot.pose()
        np.testing.assert_allclose(
            dev.robot.envelope.probe_origin(T), (T @ cfg.probe.initial_calibration.ee_T_probe())[:3, 3]
        )
        assert not np.allclose(dev.robot.envelope.probe_origin(T), (T @ PAPER_TRUE.ee_T_probe())[:3, 3])
        assert dev.robot.command_period_s == dev.source.frame_period_s


TWISTS = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(np.array)


@settings(max_examples=60, deadline=None)
@given(TWISTS, TWISTS, st.floats(1e-3, 0.1), st.floats(0.01, 5.0), st.floats(0.01, 10.0))
def test_property_acceleration_limiter(cmd, prev, dt, lin_acc, ang_acc) -> None:
    """Each part moves from ``prev`` towards ``cmd`` by at most acc x dt, along the requested change."""
    out = limit_acceleration(cmd, prev, dt, lin_acc, ang_acc)
    for sl, a in ((slice(0, 3), lin_acc), (slice(3, 6), ang_acc)):
        step, want = out[sl] - prev[sl], cmd[sl] - prev[sl]
        assert np.linalg.norm(step) <= a * dt * (1 + 1e-9)
        if np.linalg.norm(want) <= a * dt:
            np.testing.assert_allclose(out[sl], cmd[sl])
        else:
            np.testing.assert_allclose(step, want * (a * dt / np.linalg.norm(want)), atol=1e-12)


# -- the watchdog ------------------------------------------------------------------------------------------
class _ArmDouble(Robot):
    """A wall-clock arm as the guard sees a real one: refuses bad twists, a pose call can hang (a stalled link)."""

    description = "test double"

    def __init__(self) -> None:
        super().__init__(DriverOptions(), DriverContext(clock=WallClock()))
        self.sent: list[tuple[float, np.ndarray]] = []
        self.stops: list[tuple[float, str]] = []
        self.unhang = threading.Event()
        self.unhang.set()

    def _open(self) -> None: ...

    def _close(self) -> None: ...

    def pose(self) -> np.ndarray:
        self.unhang.wait(5.0)
        return geo.make_T(np.eye(3), [0.3, 0.0, 0.2])

    def send_velocity(self, twist: np.ndarray, frame: str = "ee") -> None:
        self.sent.append((time.monotonic(), checked_twist(twist, frame)))

    def stop(self) -> None:
        self.stops.append((time.monotonic(), threading.current_thread().name))

    def fault(self) -> str | None:
        return None

    @property
    def control_period_s(self) -> float:
        return 0.002


@pytest.mark.parametrize("hang", [False, True], ids=["stream-stalls", "driver-call-hangs"])
def test_watchdog_stops_a_stalled_command_stream_on_the_wall_clock(hang: bool) -> None:
    arm = _ArmDouble()
    period = 0.02
    guard = SafetyGuard(arm, SAFETY, PAPER_ROUGH, WallClock(), period)
    try:
        guard.pose()
        t0 = time.monotonic()
        guard.command(np.array([0.005, 0, 0, 0, 0, 0]), "ee")
        if hang:  # the motion path is stuck inside a driver call, holding the guard
            arm.unhang.clear()
            threading.Thread(target=guard.pose, daemon=True).start()
        deadline = time.monotonic() + 2.0
        while not arm.stops and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        arm.unhang.set()
        guard.close()
    assert arm.stops, "the watchdog never stopped the arm"
    t_stop, thread = arm.stops[0]
    assert thread == "usrobot-watchdog"
    # no sooner than N periods after the last twist; late by at most a poll (+ the lock wait) and scheduling
    assert guard.watchdog_timeout_s <= t_stop - t0 <= guard.watchdog_timeout_s + 2 * period + 0.2
    assert not guard.moving and len(guard.watchdog_stops) == 1


@WALL_CLOCK
def test_watchdog_stays_quiet_while_twists_keep_coming_and_after_a_stop() -> None:
    """At the video rate (25 Hz: the watchdog fires after 120 ms without a twist) a twist every half period:
    the loop here may be late by 100 ms (a loaded machine) before the watchdog rightly fires. At 50 Hz it fired
    once in a quick loop at load 7 on 2 cores: this loop had really stalled for more than 50 ms."""
    arm = _ArmDouble()
    period = 0.04
    guard = SafetyGuard(arm, SAFETY, PAPER_ROUGH, WallClock(), period)
    try:
        for _ in range(15):
            guard.pose()
            guard.command(np.array([0.005, 0, 0, 0, 0, 0]), "ee")
            time.sleep(period / 2)
        guard.stop()
        time.sleep(guard.watchdog_timeout_s + 3 * period)
    finally:
        guard.close()
    assert len(arm.stops) == 1 and arm.stops[0][1] != "usrobot-watchdog"  # only our own stop
    assert guard.watchdog_stops == []


def test_watchdog_on_a_simulated_clock_fires_at_the_next_call() -> None:
    guard = _sim_guard()
    guard.pose()
    guard.command(np.array([0.005, 0, 0, 0, 0, 0]), "ee")
    guard.clock.advance(2 * PERIOD)
    guard.pose()
    assert guard.watchdog_stops == [] and guard.moving
    guard.command(np.array([0.005, 0, 0, 0, 0, 0]), "ee")
    guard.clock.advance(guard.watchdog_timeout_s + PERIOD)
    guard.pose()
    assert guard.watchdog_stops == [guard.clock.now()] and not guard.moving
    assert guard.driver.stop_times == [guard.clock.now()]


# -- every motion path -------------------------------------------------------------------------------------
def test_move_to_is_ramped_and_stops_at_the_box(tmp_path: Path) -> None:
    cfg = _cfg()
    with open_devices(cfg) as dev:
        T0 = dev.robot.pose()
        target = T0.copy()
        target[:3, 3] += [0.0, 0.03, 0.01]
        target[:3, :3] = geo.rotation_from_theta_u(np.deg2rad([3.0, 0.0, 0.0])) @ T0[:3, :3]
        move_to(dev, target)
        np.testing.assert_allclose(dev.robot.pose()[:3, 3], target[:3, 3], atol=1e-4)
        log = list(dev.robot.driver.command_log)
    lin, ang = _steps(log, cfg.safety, PERIOD)
    assert lin <= 1 + 1e-9 and ang <= 1 + 1e-9
    assert lin > 0.99  # it did accelerate as fast as allowed: the limit is what shaped it
    first = next(tw for _, tw, _ in log if np.any(tw))
    assert np.linalg.norm(first[:3]) <= cfg.safety.max_linear_acc_m_s2 * PERIOD * (1 + 1e-9)

    p0 = (T0 @ cfg.probe.initial_calibration.ee_T_probe())[:3, 3]
    box = {"min_m": (p0 - 1.0).tolist(), "max_m": np.add(p0, [1.0, 0.01, 1.0]).tolist()}
    with open_devices(_cfg(**{"safety.workspace": box})) as dev:
        with pytest.raises(SafetyViolation, match="left the workspace box"):
            move_to(dev, target)
        env, log = dev.robot.envelope, list(dev.robot.driver.command_log)
        y = env.probe_origin(dev.robot.driver.pose())[1]
    assert not np.any(log[-1][1])  # stopped
    assert p0[1] + 0.01 < y <= p0[1] + 0.01 + cfg.safety.max_linear_m_s * PERIOD * 3  # at the wall, not beyond


@pytest.mark.slow  # a move and a 2 s sweep on the simulated world
def test_the_validation_sweep_is_ramped_and_saturated(tmp_path: Path) -> None:
    edits = {"campaign.validation": {"enabled": True, "duration_s": 2.0, "period_s": 1.0, "lateral_amplitude_m": 0.01,
                                     "start_offset_m": [0.0, 0.12, 0.0]}}  # fmt: skip
    cfg = _cfg(**edits)
    with open_devices(cfg) as dev:
        start = dev.robot.pose()
        result = run_validation_sweep(cfg, dev, tmp_path, start, PAPER_TRUE)
        log = list(dev.robot.driver.command_log)
    assert result["n_frames"] >= 10
    sweep = [entry for entry in log if entry[2] == "ee"]
    lin, ang = _steps(sweep, cfg.safety, PERIOD)
    assert lin <= 1 + 1e-9 and ang <= 1 + 1e-9
    first = next(tw for _, tw, _ in sweep if np.any(tw))  # the sweep's full speed at t = 0, ramped
    assert np.linalg.norm(first[:3]) <= cfg.safety.max_linear_acc_m_s2 * PERIOD * (1 + 1e-9)
    speeds = [float(np.linalg.norm(tw[:3])) for _, tw, _ in sweep]
    assert max(speeds) <= cfg.safety.max_linear_m_s * (1 + 1e-12)
    assert max(speeds) > 0.99 * cfg.safety.max_linear_m_s  # 2 pi 10 mm / 1 s asked: saturated


# -- nothing else commands a driver --------------------------------------------------------------------------
#: where motion code lives: the installed package, the drivers, and the tools and test infrastructure
#: that run it (driver tests in tests/ command their driver on purpose)
SCANNED = ("usrobot", "drivers", "benchmarks", "tools", "tests/faults")
GUARD = Path("usrobot/safety.py")


def _send_velocity_uses(path: Path) -> list[tuple[int, str]]:
    """Every use of ``X.send_velocity`` (or ``getattr(X, "send_velocity")``) outside a method that is itself
    named ``send_velocity`` (a driver wrapper forwarding the call one layer down, under the guard)."""
    tree = parsed_source(path)
    hits: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_forwarder: bool) -> None:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            in_forwarder = node.name == "send_velocity"
        if not in_forwarder:
            if isinstance(node, ast.Attribute) and node.attr == "send_velocity":
                hits.append((node.lineno, ast.unparse(node)))
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("getattr", "setattr")
                and any(isinstance(a, ast.Constant) and a.value == "send_velocity" for a in node.args)
            ):
                hits.append((node.lineno, ast.unparse(node)))
        for child in ast.iter_child_nodes(node):
            visit(child, in_forwarder)

    visit(tree, False)
    return hits


def test_only_the_guard_calls_send_velocity() -> None:
    found = {}
    scanned = 0
    for top in SCANNED:
        for path in sorted((REPO / top).rglob("*.py")):
            rel = path.relative_to(REPO)
            scanned += 1
            if rel != GUARD and (hits := _send_velocity_uses(path)):
                found[str(rel)] = hits
    assert scanned > 40
    assert not found, f"send_velocity used outside the safety guard: {found}"


def test_the_source_check_catches_a_direct_call(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(
        "def sweep(dev):\n    dev.robot.driver.send_velocity([0] * 6)\n    f = dev.robot.driver.send_velocity\n"
        "    getattr(dev.source, 'send_velocity')\n\n"
        "class Spy:\n    def send_velocity(self, tw, frame='ee'):\n        self.inner.send_velocity(tw, frame)\n"
    )
    assert [line for line, _ in _send_velocity_uses(bad)] == [2, 3, 4]
