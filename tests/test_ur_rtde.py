"""ur_rtde robot driver, through the ur-rtde 1.6.5 double of ``tests/doubles/ur_rtde.py`` (a live test on request).

The double follows the library's run-time behaviour (script start delay, refusals while the program is stopped,
the watchdog, the persistent speed thread, ur_rtde's own reconnects); the first tests check it against the
installed ``rtde_control`` / ``rtde_receive`` classes.
"""

from __future__ import annotations

import inspect
import logging
import math
import os
import re
import statistics
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from conftest import WALL_CLOCK
from doubles.ur_rtde import FAST, URController, URTiming, connector
from doubles.ur_rtde import RTDEControlInterface as ControlDouble
from doubles.ur_rtde import RTDEReceiveInterface as ReceiveDouble
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.interfaces import DriverContext, DriverError, RobotFault, WallClock

pytestmark = WALL_CLOCK  # the double keeps the controller's time on the wall clock
rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
ur = pytest.importorskip("usrobot.drivers.ur_rtde")

POSE = [0.40, -0.15, 0.30, 0.3, -2.2, 0.5]  # a generic orientation, not axis-aligned
HOST = "192.0.2.10"
#: the tests' watchdog unless a test is about it: 0.5 s, above the scheduling stalls of a loaded CI machine
#: (a real 10 Hz watchdog needs a keep-alive thread never starved for 75 ms: docs/drivers_io.md)
WATCHDOG_HZ = 2.0


def make_robot(
    timing: URTiming = FAST, installation_tcp: list[float] | None = None, **opts: object
) -> tuple[ur.URRobot, URController]:
    controller = URController(POSE, installation_tcp=installation_tcp, timing=timing)
    opts.setdefault("watchdog_min_hz", WATCHDOG_HZ)

    class Doubled(ur.URRobot):
        connector = staticmethod(connector(controller))

    options = ur.URRobot.Options(host=HOST, **opts)
    return Doubled(options, DriverContext(clock=WallClock())), controller


@pytest.fixture
def made():
    """``make(**opts)`` -> (robot, controller); every robot is closed afterwards and no two threads were ever
    inside the (not thread-safe) control interface at once."""
    built: list[tuple[ur.URRobot, URController]] = []

    def make(**kw: object) -> tuple[ur.URRobot, URController]:
        built.append(make_robot(**kw))
        return built[-1]

    yield make
    for r, c in built:
        r.close()
        c.release.set()
        assert c.concurrent_control_calls == 0


@pytest.fixture
def robot(made):
    r, c = made()
    r.open()
    return r, c


def wait_for(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# -- contract with the real library ----------------------------------------------------------------------
def _public(cls: type) -> list[str]:
    return [n for n, v in vars(cls).items() if callable(v) and not n.startswith("_")]


_TYPE_NAMES = {bool: "bool", int: "int", float: "float", None: "None", list[float]: "list[float]"}


def _real_signature(real: type, name: str) -> tuple[list[str], str]:
    """Parameter names and return type from the pybind11 signature line of the real docstring."""
    sig_line = getattr(real, name).__doc__.splitlines()[0]
    m = re.match(rf"{name}\(self: [\w.]+(?P<params>.*)\) -> (?P<ret>.+)$", sig_line)
    assert m, sig_line
    return re.findall(r", (\w+):", m["params"]), m["ret"]


@pytest.mark.parametrize(
    ("double", "real"),
    [(ControlDouble, rtde_control.RTDEControlInterface), (ReceiveDouble, rtde_receive.RTDEReceiveInterface)],
)
def test_double_matches_real_classes(double: type, real: type) -> None:
    """Every method the double offers exists on the real ur_rtde class, with the same return type and
    parameter names (pybind gives argN when unnamed: then the same number)."""
    methods = _public(double)
    assert len(methods) >= 8
    for name in methods:
        assert hasattr(real, name), f"{real.__name__} has no {name}"
        real_params, ret = _real_signature(real, name)
        fake_sig = inspect.signature(getattr(double, name), eval_str=True)
        assert ret == _TYPE_NAMES[fake_sig.return_annotation], (name, ret)
        fake_params = [p for p in fake_sig.parameters if p != "self"]
        if not all(p.startswith("arg") for p in real_params):
            assert real_params == fake_params, (name, real_params)
        else:
            assert len(real_params) == len(fake_params), (name, real_params)


@pytest.mark.parametrize(
    ("calls", "double", "real"),
    [
        ("CONTROL_CALLS", ControlDouble, rtde_control.RTDEControlInterface),
        ("RECEIVE_CALLS", ReceiveDouble, rtde_receive.RTDEReceiveInterface),
    ],
)
def test_every_vendor_call_of_the_driver_exists_in_the_real_class_and_the_double(calls, double, real) -> None:
    """The driver calls ur_rtde only through ``_vendor``, which refuses names missing from these lists."""
    for name in getattr(ur, calls):
        assert hasattr(real, name) and hasattr(double, name), name
    assert ur.REALTIME_CALLS <= ur.CONTROL_CALLS and ur.STATE_READS <= ur.CONTROL_CALLS


def test_connect_passes_host_and_frequency_as_the_real_constructors_take_them() -> None:
    for real in (rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface):
        params, _ = _real_signature(real, "__init__")
        assert params[:2] == ["hostname", "frequency"], params


# -- conversions and units --------------------------------------------------------------------------------
def test_pose_is_rotation_vector_to_matrix(robot) -> None:
    r, _ = robot
    T = r.pose()
    assert np.allclose(T[:3, 3], POSE[:3])
    w = np.array(POSE[3:])  # independent: Rodrigues formula
    th = np.linalg.norm(w)
    K = geo.skew(w / th)
    R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    assert np.allclose(T[:3, :3], R, atol=1e-12)
    assert np.allclose(T[3], [0, 0, 0, 1])


def test_ee_twist_becomes_base_twist_numerically(robot) -> None:
    """speedL receives the TCP-origin velocity and angular velocity in base, checked against a finite
    difference of the pose moved by the body twist."""
    r, c = robot
    twist_ee = np.array([0.01, -0.02, 0.015, 0.1, 0.05, -0.2])
    T0 = r.pose()
    r.send_velocity(twist_ee, "ee")
    xd = c.speed_target
    dt = 1e-6
    T1 = geo.integrate_body_twist(T0, twist_ee, dt)
    v_fd = (T1[:3, 3] - T0[:3, 3]) / dt
    w_fd = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / dt
    assert np.allclose(xd[:3], v_fd, atol=1e-6)
    assert np.allclose(xd[3:], w_fd, atol=1e-6)
    assert c.speed_acc == 1.0  # min(1.0 m/s^2, 90 deg/s^2 = 1.57 rad/s^2)


def test_base_twist_passes_through(made) -> None:
    r, c = made()
    with r:
        tw = [0.01, 0.0, -0.02, 0.0, 0.1, 0.0]
        r.send_velocity(np.array(tw), "base")
        assert np.allclose(c.speed_target, tw)
    assert r.control_period_s == pytest.approx(0.002)


def test_velocity_saturated_at_limits_keeping_direction(made) -> None:
    r, c = made(max_linear_m_s=0.05, max_angular_deg_s=10.0)
    with r:
        r.send_velocity(np.array([0.3, 0.4, 0.0, 0.0, 0.0, 1.0]), "base")
        xd = c.speed_target.copy()
    assert np.allclose(xd[:3], [0.03, 0.04, 0.0])
    assert np.allclose(xd[3:], [0.0, 0.0, np.deg2rad(10.0)])


def test_bad_twist_refused_before_the_controller(robot) -> None:
    r, c = robot
    n = len(c.calls)
    with pytest.raises(ValueError, match="NaN"):
        r.send_velocity(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="frame"):
        r.send_velocity(np.zeros(6), "tool")
    assert "speedL" not in c.calls[n:]


# -- issue 14 point 5: one speedL acceleration for two limits ----------------------------------------------
@pytest.mark.parametrize(  # slow: the other two pairs (a motion on the controller's wall clock each)
    ("lin", "ang_deg"),
    [(1.0, 30.0), *(pytest.param(*c, marks=pytest.mark.slow) for c in ((0.2, 90.0), (0.5, 28.6479)))],
)
def test_speedl_acceleration_keeps_both_limits(made, lin: float, ang_deg: float) -> None:
    """The controller uses speedL's one acceleration in m/s^2 and in rad/s^2: the driver sends the smaller
    limit, and the arm (the double integrates the ramp) exceeds neither."""
    r, c = made(acceleration_m_s2=lin, angular_acceleration_deg_s2=ang_deg, command_timeout_s=1.0)
    with r:
        r.send_velocity(np.array([0.05, 0.0, 0.0, 0.0, 0.0, math.radians(10.0)]), "base")
        assert c.speed_acc == pytest.approx(min(lin, math.radians(ang_deg)))
        time.sleep(0.15)
        r.send_velocity(np.array([-0.05, 0.0, 0.0, 0.0, 0.0, -math.radians(10.0)]), "base")
        time.sleep(0.1)
    acc = c.max_acc  # under speedl (stops decelerate at stop_deceleration_m_s2)
    assert 0 < acc[0] <= lin + 1e-9
    assert 0 < acc[1] <= math.radians(ang_deg) + 1e-9


# -- open: watchdog and TCP -----------------------------------------------------------------------------
def test_open_arms_watchdog_and_sets_tcp(made) -> None:
    r, c = made(watchdog_min_hz=12.0, tcp_xyz_m=(0.0, 0.0, 0.12), tcp_rotvec_rad=(0.0, 0.0, 0.5))
    r.open()
    assert c.watchdog_hz == 12.0
    assert c.tcp == [0.0, 0.0, 0.12, 0.0, 0.0, 0.5]
    assert c.calls.index("setWatchdog") < c.calls.index("setTcp") < c.calls.index("getTCPOffset")
    r.close()
    assert c.calls[-3:] == ["stopScript", "disconnect", "disconnect"]
    assert c.runtime == 1  # the script ended


def test_tcp_check_mode_refuses_a_different_tcp(made) -> None:
    r, c = made(tcp_mode="check", tcp_xyz_m=(0.0, 0.0, 0.1), installation_tcp=[0.0, 0.0, 0.1003, 0.0, 0.0, 0.0])
    with pytest.raises(DriverError, match=r"TCP .* differs .* 0\.300 mm"):
        r.open()  # 0.3 mm off, tolerance 0.1 mm
    assert "setTcp" not in c.calls
    assert not r.is_open and "disconnect" in c.calls  # cleaned up after the failed open
    r2, _ = made(tcp_mode="check", tcp_xyz_m=(0.0, 0.0, 0.1), installation_tcp=[0.0, 0.0, 0.10005, 0.0, 0.0, 0.0005])
    r2.open()  # within 0.1 mm, 0.03 deg


def test_set_tcp_that_does_not_take_is_an_error(made) -> None:
    r, c = made(tcp_xyz_m=(0.0, 0.0, 0.1))
    c.tcp_locked = True
    with pytest.raises(DriverError, match="differs"):
        r.open()


def test_refused_watchdog_at_open_is_an_error(made) -> None:
    """The program stopped between the control interface's start and the setup: every command is refused."""
    r, c = made()
    build = type(r).connector

    def stopped_after_connect(options):
        pair = build(options)
        c.stop_program(why="stopped on the pendant")
        return pair

    type(r).connector = staticmethod(stopped_after_connect)
    with pytest.raises(RobotFault, match=r"setWatchdog\(\) refused"):
        r.open()
    assert not r.is_open


def test_connection_failure_is_a_driver_error() -> None:
    class Unreachable(ur.URRobot):
        @staticmethod
        def connector(options):
            raise RuntimeError("One of the RTDE input registers are already in use!")

    r = Unreachable(ur.URRobot.Options(host="192.0.2.1"), DriverContext(clock=WallClock()))
    with pytest.raises(DriverError, match=r"cannot connect to 192\.0\.2\.1: RuntimeError: One of"):
        r.open()


def test_open_refused_when_already_protective_stopped(made) -> None:
    r, c = made()
    c.protective = True
    with pytest.raises(RobotFault, match=r"protective stop.*at open"):
        r.open()


# -- faults ----------------------------------------------------------------------------------------------
def _program_stopped(c: URController) -> None:
    c.stop_program(why="stopped on the pendant")


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda c: c.protective_stop(), "protective stop"),
        (lambda c: setattr(c, "emergency", True), "emergency stop"),
        (lambda c: setattr(c, "safety_mode", 5), r"safety mode 5 \(safeguard stop\)"),
        (lambda c: setattr(c, "safety_mode", 9), r"safety mode 9 \(fault\)"),
        (_program_stopped, "control script not running"),
        (lambda c: setattr(c, "powered", False), "not powered on"),
        (lambda c: setattr(c, "receive_connected", False), r"connection to 192\.0\.2\.10 lost"),
        (lambda c: setattr(c, "control_connected", False), r"connection to 192\.0\.2\.10 lost"),
    ],
)
def test_controller_state_becomes_fault_with_stop(robot, setup, message) -> None:
    r, c = robot
    r.send_velocity(np.full(6, 0.01))
    setup(c)
    msg = r.fault()
    assert msg and re.search(message, msg)
    assert {"speedStop", "stopScript"} & set(c.calls[c.calls.index("speedL") :])
    n = len(c.calls)
    with pytest.raises(RobotFault, match=message):
        r.send_velocity(np.full(6, 0.01))
    with pytest.raises(RobotFault, match=message):
        r.pose()
    assert "speedL" not in c.calls[n:]
    assert not np.any(c.speed()) or wait_for(lambda: not np.any(c.speed()))


def test_reduced_mode_may_move(robot) -> None:
    r, c = robot
    c.safety_mode = 2
    assert r.fault() is None


def test_lost_connection_needs_explicit_reconnect(robot) -> None:
    r, c = robot
    c.receive_connected = False
    assert "lost" in (r.fault() or "")
    c.receive_connected = True  # link back by itself: still faulted
    assert "lost" in (r.fault() or "")
    c.receive_connected = False
    starts = c.script_starts
    r.reconnect()
    assert "reconnect" in c.calls and c.script_starts == starts + 1
    assert c.watchdog_hz == WATCHDOG_HZ  # re-armed on the new script
    assert r.fault() is None


def test_failed_reconnect_stays_faulted(robot) -> None:
    r, c = robot
    c.control_connected = False
    c.reachable = False
    assert "lost" in (r.fault() or "")
    with pytest.raises(RobotFault, match=r"reconnect\(\) raised RuntimeError: Connection refused"):
        r.reconnect()
    assert "Connection refused" in (r.fault() or "")


def test_exception_in_vendor_call_stops_and_is_clean_fault(robot) -> None:
    r, c = robot
    r.send_velocity(np.zeros(6), "base")
    c.break_control_link()
    c.reachable = False  # ur_rtde's own reconnect inside speedL fails
    with pytest.raises(RobotFault, match=r"speedL\(\) raised RuntimeError: Connection refused"):
        r.send_velocity(np.zeros(6), "base")
    assert "raised RuntimeError" in (r.fault() or "")


def test_bad_pose_from_controller_is_a_fault(robot) -> None:
    r, _ = robot
    r._receive.getActualTCPPose = lambda: [0.0, 0.0, 0.0]
    with pytest.raises(RobotFault, match="not a pose"):
        r.pose()


def test_stop_never_raises_and_falls_back_to_stop_script(robot) -> None:
    r, c = robot
    c.stop_program(why="stopped on the pendant")  # speedStop refused -> stopScript
    n = len(c.calls)
    r.stop()
    assert c.calls.index("speedStop", n) < c.calls.index("stopScript", n)
    c.control_connected = False
    c.reachable = False  # every command raises inside ur_rtde's own reconnect
    r.stop()


def test_close_is_idempotent_and_survives_broken_links(robot) -> None:
    r, c = robot
    c.control_connected = False
    c.reachable = False
    r.close()
    r.close()
    assert not r.is_open


def test_options_refuse_unknown_keys_nan_and_a_stop_longer_than_the_watchdog() -> None:
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", acceleration=1.0)
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", acceleration_m_s2=float("nan"))
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", frequency_hz=1000)
    # 90 deg/s = 1.57 rad/s at 10 rad/s^2 takes 0.157 s: the 10 Hz watchdog would kill the script mid-stop
    with pytest.raises(ValueError, match=r"takes 0\.157 s, longer than the watchdog period"):
        ur.URRobot.Options(host="h", max_angular_deg_s=90.0)
    ur.URRobot.Options(host="h", max_angular_deg_s=90.0, watchdog_min_hz=5.0)


# -- issue 14 point 1: gaps between commands never stop the script -----------------------------------------
@pytest.mark.slow  # 1.2 s of the controller's wall-clock watchdog
def test_a_gap_longer_than_the_watchdog_period_keeps_the_script_running(made) -> None:
    """Work between poses (solve, journal, a slow grab): no call for 2.4 watchdog periods, then commands work."""
    r, c = made(watchdog_min_hz=2.0)
    r.open()
    r.send_velocity(np.array([0.01, 0, 0, 0, 0, 0]), "base")
    r.stop()
    time.sleep(1.2)
    assert r.fault() is None
    r.send_velocity(np.zeros(6), "base")
    assert c.script_starts == 1 and not [e for e in c.events if "watchdog" in e[1]]


def test_a_frozen_process_still_trips_the_watchdog(made) -> None:
    """The watchdog keeps its purpose: when the driver's thread stops running (a dead or frozen process), the
    controller stops the program within its period."""
    r, c = made(watchdog_min_hz=10.0)
    r.open()
    r._closing.set()  # the keep-alive thread ends, as in a process that froze
    r._keepalive.join()
    t0 = time.monotonic()
    assert wait_for(lambda: c.advance() > 0 and c.runtime == 1, 1.0)
    stopped = [t for t, e in c.events if e == "program stopped: watchdog"]
    assert stopped and stopped[0] - t0 <= 0.1 + 0.03


# -- issue 14 point 3: the twist dies without send_velocity, whatever is read ------------------------------
def test_reading_poses_does_not_keep_a_twist_alive(made) -> None:
    r, c = made()  # command_timeout_s = 0.2
    r.open()
    r.send_velocity(np.array([0.02, 0, 0, 0, 0, math.radians(5.0)]), "base")
    t_cmd = time.monotonic()
    while time.monotonic() - t_cmd < 0.6:
        r.pose()
        time.sleep(0.01)
    t_stop = c.stopped_after(t_cmd)
    assert t_stop is not None, "the arm kept moving while poses were read"
    # deadline + keep-alive tick + speedStop (2 cycles + 0.02 m/s at 10 m/s^2) + scheduling slack
    assert t_stop - t_cmd < 0.2 + 0.02 + 0.01 + 0.2  # generous: figures in docs/drivers_io.md
    assert r.fault() is None and c.runtime == 2  # stopped by the driver, not by the watchdog


def test_a_stalled_command_stream_stops_the_arm_and_keeps_the_script(made) -> None:
    r, c = made()  # command_timeout_s = 0.2, watchdog 0.5 s
    r.open()
    for _ in range(3):
        r.send_velocity(np.array([0.0, 0.02, 0, 0, 0, 0]), "base")
    t_cmd = time.monotonic()
    time.sleep(0.8)  # the stream stalls
    c.advance()
    assert c.runtime == 2 and r.fault() is None  # the script still runs
    t_stop = c.stopped_after(t_cmd)
    assert t_stop is not None and t_stop - t_cmd < 0.2 + 0.02 + 0.01 + 0.2
    assert len(r.deadline_stops) == 1 and r.deadline_stops[0] >= t_cmd + 0.2 - 0.01
    r.send_velocity(np.array([0.0, 0.02, 0, 0, 0, 0]), "base")  # and motion resumes on the next twist
    assert c.speeding


def test_through_the_guard_a_stalled_loop_stops_the_arm_before_the_drivers_deadline(made) -> None:
    """The chain a campaign runs: the safety guard around the UR driver at 25 fps. The loop stalls mid-motion:
    the guard's watchdog thread stops the arm 3 command periods after the last twist (2 periods after the first
    one that did not come), well before the driver's own deadline (here 0.6 s, so that scheduling noise on a
    loaded machine cannot decide which comes first); the script keeps running."""
    from usrobot.config import SafetyConfig
    from usrobot.safety import SafetyGuard
    from usrobot.spatial import PAPER_ROUGH

    r, c = made(command_timeout_s=0.6, watchdog_min_hz=1.0)
    r.open()
    period = 0.04
    safety = SafetyConfig(max_linear_m_s=0.05, max_angular_deg_s=10.0, max_linear_acc_m_s2=2.0,
                          max_angular_acc_deg_s2=200.0, max_workspace_radius_m=0.08, max_tilt_deg=45.0)  # fmt: skip
    guard = SafetyGuard(r, safety, PAPER_ROUGH, WallClock(), period)
    try:
        for _ in range(5):
            guard.pose()
            guard.command(np.array([0.0, 0.02, 0, 0, 0, 0]), "base")
            t_cmd = time.monotonic()
            time.sleep(period)
        assert c.speeding
        assert wait_for(lambda: c.stopped_after(t_cmd) is not None, 1.0)  # the loop has stalled
    finally:
        guard.close()
    t_stop = c.stopped_after(t_cmd)
    assert guard.watchdog_stops and r.deadline_stops == []  # the guard stopped it, not the driver's deadline
    # 3 periods, then a watchdog poll (0.25 period), the stop call and the double's 500 Hz cycle (measured
    # median 0.133 s, max 0.285 s over 10 runs at load average 3); the margin is for scheduling on a loaded machine
    assert 3 * period - 0.005 <= t_stop - t_cmd < 3 * period + 0.25, t_stop - t_cmd
    c.advance()
    assert c.runtime == 2 and r.fault() is None


def test_stop_from_another_thread_is_serialised_and_fast(made) -> None:
    """The safety guard's watchdog calls stop() from its own thread while the servo thread commands (a tight loop,
    holding the link as much as it can). Each of five stops returns fast: the median within 0.05 s (2x the
    unloaded maximum of docs/drivers_io.md), so stops that are slow every time fail here even when one of them
    meets a stall; the slowest within 0.3 s, which leaves room for one scheduling stall of a loaded test machine
    (0.11-0.13 s seen at load 3 on 2 cores)."""
    r, c = made()
    r.open()
    done = threading.Event()
    errors: list[BaseException] = []

    def servo() -> None:
        try:
            while not done.is_set():
                r.send_velocity(np.array([0.01, 0, 0, 0, 0, 0]), "base")
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=servo)
    th.start()
    time.sleep(0.1)
    latencies = []
    for _ in range(5):
        t0 = time.monotonic()
        r.stop()
        latencies.append(time.monotonic() - t0)
        time.sleep(0.02)
    done.set()
    th.join()
    r.stop()
    assert not errors
    assert c.concurrent_control_calls == 0
    assert statistics.median(latencies) < 0.05, latencies
    assert max(latencies) < 0.3, latencies
    assert wait_for(lambda: not np.any(c.speed()), 0.5)


# -- issue 14 point 2: reconnect waits for the script ------------------------------------------------------
@pytest.mark.slow  # the controller's script start on the wall clock
def test_reconnect_waits_for_the_script_and_rearms_watchdog_and_tcp(made) -> None:
    timing = replace(FAST, script_start_s=0.15)
    r, c = made(timing=timing, tcp_xyz_m=(0.0, 0.0, 0.1), watchdog_min_hz=8.0)
    r.open()
    c.stop_program(why="stopped on the pendant")
    assert "not running" in (r.fault() or "")
    starts = c.script_starts
    r.reconnect()
    assert c.script_starts == starts + 1
    assert c.watchdog_hz == 8.0 and c.tcp == [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    assert r.fault() is None
    r.send_velocity(np.array([0.01, 0, 0, 0, 0, 0]), "base")


@pytest.mark.slow  # waits out reconnect_timeout_s
def test_reconnect_gives_up_when_the_script_never_runs(made) -> None:
    r, c = made(reconnect_timeout_s=0.3)
    r.open()
    c.timing = replace(FAST, script_start_s=30.0)  # the controller now takes 30 s to start a script
    c.stop_program(why="stopped on the pendant")
    t0 = time.monotonic()
    with pytest.raises(RobotFault, match=r"did not start within reconnect_timeout_s = 0\.3 s"):
        r.reconnect()
    assert time.monotonic() - t0 < 1.0
    assert "did not start" in (r.fault() or "")


# -- issue 14 point 4: ur_rtde's own reconnects are detected ------------------------------------------------
@pytest.mark.parametrize("moving", [True, pytest.param(False, marks=pytest.mark.slow)])  # slow: the kill wait again
def test_automatic_reconnect_inside_a_call_is_detected(made, caplog, moving: bool) -> None:
    """A send error makes ur_rtde reconnect inside the call (speedL, or the keep-alive's kickWatchdog) and
    re-upload a script with no watchdog and the installation's TCP: the driver stops the arm and re-arms both."""
    r, c = made(tcp_xyz_m=(0.0, 0.0, 0.1), timing=replace(FAST, script_start_s=0.1))
    r.open()
    twist = np.array([0.01, 0, 0, 0, 0, 0])
    if moving:
        r.send_velocity(twist, "base")
    c.break_control_link()
    with caplog.at_level(logging.WARNING, logger="usrobot.drivers.ur_rtde"):
        if moving:
            r.send_velocity(twist, "base")  # ur_rtde reconnects inside, then retries the speedL on the new script
        else:
            assert wait_for(lambda: c.script_starts == 2)
        assert wait_for(lambda: "ur_rtde's own reconnect" in caplog.text)
        assert wait_for(lambda: c.watchdog_hz == WATCHDOG_HZ and c.tcp == [0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    assert c.script_starts == 2
    assert wait_for(lambda: not c.speeding and not np.any(c.speed()))  # the retried speedL was stopped


@pytest.mark.slow  # the controller's wall-clock kill wait and script start
def test_automatic_reconnect_from_the_receive_thread_is_detected(made) -> None:
    """The control interface's receive thread loses the link and reconnects by itself: the program is seen not
    running (for the 100 ms kill wait plus the script start) and the fault stays after it runs again."""
    r, c = made(timing=replace(FAST, kill_wait_s=0.1, script_start_s=0.15))
    r.open()
    c.drop_control_link_async(r._control).join()
    assert c.script_starts == 2 and c.runtime == 2
    assert "not running" in (r.fault() or "")
    r.reconnect()
    assert r.fault() is None and c.watchdog_hz == WATCHDOG_HZ


def test_a_motion_start_rearms_watchdog_and_tcp(made) -> None:
    """A script re-uploaded with no visible gap (missed by every detector) still gets its watchdog and TCP
    before the first twist."""
    r, c = made(tcp_xyz_m=(0.0, 0.0, 0.1))
    r.open()
    with c.lock:  # an instant re-upload: new script, installation TCP, no watchdog
        c.stop_program(why="re-uploaded")
        c.start_now()
    assert c.watchdog_hz is None and c.tcp == [0.0] * 6
    r.send_velocity(np.array([0.01, 0, 0, 0, 0, 0]), "base")
    assert c.watchdog_hz == WATCHDOG_HZ and c.tcp == [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]


@pytest.mark.slow  # waits out reconnect_timeout_s
def test_receive_reconnect_that_never_gets_a_state_is_bounded(made) -> None:
    """``RTDEReceiveInterface.reconnect`` waits for a first state with no timeout."""
    r, c = made(reconnect_timeout_s=0.3)
    r.open()
    c.receive_connected = False
    c.silent = True
    assert "lost" in (r.fault() or "")
    out: list[BaseException | None] = []

    def call() -> None:
        try:
            r.reconnect()
            out.append(None)
        except BaseException as exc:
            out.append(exc)

    th = threading.Thread(target=call, daemon=True)
    t0 = time.monotonic()
    th.start()
    th.join(2.0)
    assert not th.is_alive(), "reconnect() blocked for ever"
    assert time.monotonic() - t0 < 1.0
    assert isinstance(out[0], RobotFault) and "did not return within reconnect_timeout_s = 0.3 s" in str(out[0])
    with pytest.raises(RobotFault, match=r"abandoned|never returned"):
        r.pose()


# -- live ------------------------------------------------------------------------------------------------
@pytest.mark.live
@pytest.mark.skipif(not os.environ.get("USROBOT_UR_HOST"), reason="set USROBOT_UR_HOST (real arm or URSim)")
def test_live_connect_pose_gap_zero_velocity_stop() -> None:
    host = os.environ["USROBOT_UR_HOST"]
    freq = float(os.environ.get("USROBOT_UR_FREQUENCY_HZ", "500"))
    r = ur.URRobot(ur.URRobot.Options(host=host, frequency_hz=freq), DriverContext(clock=WallClock()))
    with r:
        assert r.fault() is None
        T = r.pose()
        assert geo.rigidity_error(T[:3, :3]) < 1e-6
        time.sleep(1.0)  # ten watchdog periods without a command: the script must still run
        assert r.fault() is None
        r.send_velocity(np.zeros(6), "ee")
        time.sleep(0.5)  # past command_timeout_s: the driver stopped the (zero) twist itself
        assert r.deadline_stops
        r.stop()
        assert np.allclose(r.pose()[:3, 3], T[:3, 3], atol=1e-3)
