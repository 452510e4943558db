"""ur_rtde robot driver, through a test double of the two ur_rtde classes (and a live test on request)."""

from __future__ import annotations

import inspect
import os
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.interfaces import DriverContext, DriverError, RobotFault, WallClock

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
ur = pytest.importorskip("usrobot.drivers.ur_rtde")


class _Recording:
    """Base of the doubles: records ``(name, args)`` of every call; methods listed in ``refuse`` return
    False, those in ``explode`` raise RuntimeError."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple]] = []
        self.refuse: set[str] = set()
        self.explode: set[str] = set()
        self.connected = True

    def _rec(self, name: str, *args: object) -> None:
        self.calls.append((name, args))
        if name in self.explode:
            raise RuntimeError(f"{name}: boom")

    def _ok(self, name: str) -> bool:
        return name not in self.refuse

    def names(self) -> list[str]:
        return [n for n, _ in self.calls]


class FakeControl(_Recording):
    """Test double of ``rtde_control.RTDEControlInterface`` (same names, argument order and return types)."""

    def __init__(self) -> None:
        super().__init__()
        self.tcp = [0.0] * 6
        self.status = 0b11  # powered on, program running
        self.tcp_locked = False  # a controller that ignores setTcp (check-mode tests)

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        self._rec("setWatchdog", min_frequency)
        return self._ok("setWatchdog")

    def kickWatchdog(self) -> bool:
        self._rec("kickWatchdog")
        return self._ok("kickWatchdog")

    def setTcp(self, tcp_offset: list[float]) -> bool:
        self._rec("setTcp", list(tcp_offset))
        if not self.tcp_locked:
            self.tcp = list(tcp_offset)
        return self._ok("setTcp")

    def getTCPOffset(self) -> list[float]:
        self._rec("getTCPOffset")
        return list(self.tcp)

    def speedL(self, xd: list[float], acceleration: float = 0.25, time: float = 0.0) -> bool:
        self._rec("speedL", list(xd), acceleration, time)
        return self._ok("speedL")

    def speedStop(self, a: float = 10.0) -> bool:
        self._rec("speedStop", a)
        return self._ok("speedStop")

    def stopScript(self) -> None:
        self._rec("stopScript")

    def isConnected(self) -> bool:
        self._rec("isConnected")
        return self.connected

    def getRobotStatus(self) -> int:
        self._rec("getRobotStatus")
        return self.status

    def reconnect(self) -> bool:
        self._rec("reconnect")
        self.connected = True
        return self._ok("reconnect")

    def reuploadScript(self) -> bool:
        self._rec("reuploadScript")
        self.status |= 0b10
        return self._ok("reuploadScript")

    def disconnect(self) -> None:
        self._rec("disconnect")
        self.connected = False


class FakeReceive(_Recording):
    """Test double of ``rtde_receive.RTDEReceiveInterface``."""

    def __init__(self, pose: list[float]) -> None:
        super().__init__()
        self.tcp_pose = list(pose)
        self.protective = False
        self.emergency = False
        self.safety_mode = 1

    def getActualTCPPose(self) -> list[float]:
        self._rec("getActualTCPPose")
        return list(self.tcp_pose)

    def isConnected(self) -> bool:
        self._rec("isConnected")
        return self.connected

    def isProtectiveStopped(self) -> bool:
        self._rec("isProtectiveStopped")
        return self.protective

    def isEmergencyStopped(self) -> bool:
        self._rec("isEmergencyStopped")
        return self.emergency

    def getSafetyMode(self) -> int:
        self._rec("getSafetyMode")
        return self.safety_mode

    def reconnect(self) -> bool:
        self._rec("reconnect")
        self.connected = True
        return self._ok("reconnect")

    def disconnect(self) -> None:
        self._rec("disconnect")
        self.connected = False


POSE = [0.40, -0.15, 0.30, 0.3, -2.2, 0.5]  # a generic orientation, not axis-aligned


def make_robot(**opts: object) -> tuple[ur.URRobot, FakeControl, FakeReceive]:
    control, receive = FakeControl(), FakeReceive(POSE)

    class Doubled(ur.URRobot):
        connector = staticmethod(lambda options: (control, receive))

    options = ur.URRobot.Options(host="192.0.2.10", **opts)
    return Doubled(options, DriverContext(clock=WallClock())), control, receive


@pytest.fixture
def robot():
    r, c, rc = make_robot()
    r.open()
    yield r, c, rc
    r.close()


# -- contract with the real library ----------------------------------------------------------------------
def _public(cls: type) -> list[str]:
    return [n for n, v in vars(cls).items() if callable(v) and not n.startswith("_") and n != "names"]


_TYPE_NAMES = {bool: "bool", int: "int", float: "float", None: "None", list[float]: "list[float]"}


@pytest.mark.parametrize(
    ("double", "real"),
    [(FakeControl, rtde_control.RTDEControlInterface), (FakeReceive, rtde_receive.RTDEReceiveInterface)],
)
def test_double_matches_real_classes(double: type, real: type) -> None:
    """Every method the double offers exists on the real ur_rtde class, with the same return type and
    parameter names (read from the pybind11 signature line of the real docstring)."""
    methods = _public(double)
    assert len(methods) >= 7
    for name in methods:
        assert hasattr(real, name), f"{real.__name__} has no {name}"
        sig_line = getattr(real, name).__doc__.splitlines()[0]
        m = re.match(rf"{name}\(self: [\w.]+(?P<params>.*)\) -> (?P<ret>.+)$", sig_line)
        assert m, sig_line
        fake_sig = inspect.signature(getattr(double, name), eval_str=True)
        assert m["ret"] == _TYPE_NAMES[fake_sig.return_annotation], (name, sig_line)
        real_params = re.findall(r", (\w+):", m["params"])
        fake_params = [p for p in fake_sig.parameters if p != "self"]
        if not all(p.startswith("arg") for p in real_params):  # pybind gives argN when unnamed
            assert real_params == fake_params, (name, sig_line)
        else:
            assert len(real_params) == len(fake_params), (name, sig_line)


# -- conversions and units --------------------------------------------------------------------------------
def test_pose_is_rotation_vector_to_matrix(robot) -> None:
    r, c, _ = robot
    T = r.pose()
    assert np.allclose(T[:3, 3], POSE[:3])
    # independent: Rodrigues formula
    w = np.array(POSE[3:])
    th = np.linalg.norm(w)
    K = geo.skew(w / th)
    R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    assert np.allclose(T[:3, :3], R, atol=1e-12)
    assert np.allclose(T[3], [0, 0, 0, 1])
    assert "kickWatchdog" in c.names()


def test_ee_twist_becomes_base_twist_numerically(robot) -> None:
    """speedL receives the TCP-origin velocity and angular velocity in base, checked against a finite
    difference of the pose moved by the body twist."""
    r, c, rc = robot
    twist_ee = np.array([0.01, -0.02, 0.015, 0.1, 0.05, -0.2])
    r.send_velocity(twist_ee, "ee")
    name, (xd, acc, t) = c.calls[-1]
    assert name == "speedL"
    T0 = ur.pose_to_matrix(rc.tcp_pose)
    dt = 1e-6
    T1 = geo.integrate_body_twist(T0, twist_ee, dt)
    v_fd = (T1[:3, 3] - T0[:3, 3]) / dt
    w_fd = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / dt
    assert np.allclose(xd[:3], v_fd, atol=1e-7)
    assert np.allclose(xd[3:], w_fd, atol=1e-7)
    assert acc == 1.0 and t == 0.0


def test_base_twist_passes_through_with_configured_acceleration() -> None:
    r, c, _ = make_robot(acceleration_m_s2=1.7, speedl_time_s=0.02)
    with r:
        tw = [0.01, 0.0, -0.02, 0.0, 0.1, 0.0]
        r.send_velocity(np.array(tw), "base")
        assert c.calls[-1] == ("speedL", (tw, 1.7, 0.02))
    assert r.control_period_s == pytest.approx(0.002)


def test_velocity_saturated_at_limits_keeping_direction() -> None:
    r, c, _ = make_robot(max_linear_m_s=0.05, max_angular_deg_s=10.0)
    with r:
        r.send_velocity(np.array([0.3, 0.4, 0.0, 0.0, 0.0, 1.0]), "base")
        xd = np.array(c.calls[-1][1][0])
    assert np.allclose(xd[:3], [0.03, 0.04, 0.0])
    assert np.allclose(xd[3:], [0.0, 0.0, np.deg2rad(10.0)])


def test_bad_twist_refused_before_the_controller(robot) -> None:
    r, c, _ = robot
    n = len(c.calls)
    with pytest.raises(ValueError, match="NaN"):
        r.send_velocity(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="frame"):
        r.send_velocity(np.zeros(6), "tool")
    assert "speedL" not in c.names()[n:]


# -- open: watchdog and TCP -----------------------------------------------------------------------------
def test_open_arms_watchdog_and_sets_tcp() -> None:
    r, c, _ = make_robot(watchdog_min_hz=20.0, tcp_xyz_m=(0.0, 0.0, 0.12), tcp_rotvec_rad=(0.0, 0.0, 0.5))
    r.open()
    assert ("setWatchdog", (20.0,)) in c.calls
    assert ("setTcp", ([0.0, 0.0, 0.12, 0.0, 0.0, 0.5],)) in c.calls
    assert c.names().index("setWatchdog") < c.names().index("setTcp") < c.names().index("getTCPOffset")
    r.close()
    assert c.names()[-3:] == ["speedStop", "stopScript", "disconnect"]


def test_tcp_check_mode_refuses_a_different_tcp() -> None:
    r, c, _ = make_robot(tcp_mode="check", tcp_xyz_m=(0.0, 0.0, 0.1))
    c.tcp = [0.0, 0.0, 0.1003, 0.0, 0.0, 0.0]  # 0.3 mm off, tolerance 0.1 mm
    with pytest.raises(DriverError, match=r"TCP .* differs .* 0\.300 mm"):
        r.open()
    assert "setTcp" not in c.names()
    assert not r.is_open and "disconnect" in c.names()  # cleaned up after the failed open
    c.tcp = [0.0, 0.0, 0.10005, 0.0, 0.0, 0.0005]  # within 0.1 mm, 0.03 deg
    r2, c2, _ = make_robot(tcp_mode="check", tcp_xyz_m=(0.0, 0.0, 0.1))
    c2.tcp = c.tcp
    r2.open()
    r2.close()


def test_set_tcp_that_does_not_take_is_an_error() -> None:
    r, c, _ = make_robot(tcp_xyz_m=(0.0, 0.0, 0.1))
    c.tcp_locked = True
    with pytest.raises(DriverError, match="differs"):
        r.open()


def test_refused_watchdog_at_open_is_an_error() -> None:
    r, c, _ = make_robot()
    c.refuse.add("setWatchdog")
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


def test_open_refused_when_already_protective_stopped() -> None:
    r, _, rc = make_robot()
    rc.protective = True
    with pytest.raises(RobotFault, match=r"protective stop.*at open"):
        r.open()


# -- faults ----------------------------------------------------------------------------------------------
def test_refused_command_becomes_fault_and_stop(robot) -> None:
    r, c, _ = robot
    c.refuse.add("speedL")
    with pytest.raises(RobotFault, match=r"speedL\(\) refused"):
        r.send_velocity(np.zeros(6))
    assert c.names()[-1] == "speedStop"
    assert "speedL" in (r.fault() or "")
    # latched: even once the controller would accept again, nothing moves until reconnect()
    c.refuse.clear()
    n = len(c.calls)
    with pytest.raises(RobotFault):
        r.send_velocity(np.zeros(6))
    assert "speedL" not in c.names()[n:]
    r.reconnect()
    assert r.fault() is None
    r.send_velocity(np.zeros(6))
    assert c.names()[-1] == "speedL"


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda c, rc: setattr(rc, "protective", True), "protective stop"),
        (lambda c, rc: setattr(rc, "emergency", True), "emergency stop"),
        (lambda c, rc: setattr(rc, "safety_mode", 5), r"safety mode 5 \(safeguard stop\)"),
        (lambda c, rc: setattr(rc, "safety_mode", 9), r"safety mode 9 \(fault\)"),
        (lambda c, rc: setattr(c, "status", 0b01), "control script not running"),
        (lambda c, rc: setattr(c, "status", 0b00), "not powered on"),
        (lambda c, rc: setattr(rc, "connected", False), r"connection to 192\.0\.2\.10 lost"),
        (lambda c, rc: setattr(c, "connected", False), r"connection to 192\.0\.2\.10 lost"),
    ],
)
def test_controller_state_becomes_fault_with_stop(robot, setup, message) -> None:
    r, c, rc = robot
    r.send_velocity(np.full(6, 0.01))
    setup(c, rc)
    msg = r.fault()
    assert msg and re.search(message, msg)
    assert c.names()[-1] in ("speedStop", "stopScript")
    assert "speedStop" in c.names()
    n = len(c.calls)
    with pytest.raises(RobotFault, match=message):
        r.send_velocity(np.full(6, 0.01))
    with pytest.raises(RobotFault, match=message):
        r.pose()
    assert "speedL" not in c.names()[n:]
    assert "speedStop" in c.names()[n:]


def test_reduced_mode_may_move(robot) -> None:
    r, _, rc = robot
    rc.safety_mode = 2
    assert r.fault() is None


def test_lost_connection_needs_explicit_reconnect(robot) -> None:
    r, c, rc = robot
    rc.connected = False
    assert "lost" in (r.fault() or "")
    rc.connected = True  # link back by itself: still faulted
    assert "lost" in (r.fault() or "")
    assert "reconnect" not in c.names() + rc.names()
    rc.connected = False
    r.reconnect()
    assert "reconnect" in rc.names() and "reuploadScript" in c.names()
    assert c.names().count("setWatchdog") == 2  # watchdog re-armed after the reconnect
    assert r.fault() is None


def test_failed_reconnect_stays_faulted(robot) -> None:
    r, c, _ = robot
    c.connected = False
    r.fault()
    c.refuse.add("reconnect")
    with pytest.raises(RobotFault, match=r"reconnect\(\) refused"):
        r.reconnect()
    assert "refused" in (r.fault() or "")


def test_exception_in_vendor_call_stops_and_is_clean_fault(robot) -> None:
    r, c, rc = robot
    rc.explode.add("getActualTCPPose")
    with pytest.raises(RobotFault, match=r"getActualTCPPose\(\) raised RuntimeError: getActualTCPPose: boom"):
        r.send_velocity(np.zeros(6), "ee")
    assert c.names()[-1] == "speedStop"
    assert "speedL" not in c.names()
    assert "raised RuntimeError" in (r.fault() or "")


def test_exception_in_state_query_is_a_fault(robot) -> None:
    r, c, rc = robot
    rc.explode.add("getSafetyMode")
    assert "getSafetyMode: boom" in (r.fault() or "")
    assert c.names()[-1] == "speedStop"


def test_bad_pose_from_controller_is_a_fault(robot) -> None:
    r, _, rc = robot
    rc.tcp_pose = [0.0, 0.0, 0.0]
    with pytest.raises(RobotFault, match="not a pose"):
        r.pose()


def test_stop_never_raises_and_falls_back_to_stop_script(robot) -> None:
    r, c, _ = robot
    c.explode.add("speedStop")
    r.stop()
    assert c.names()[-2:] == ["speedStop", "stopScript"]
    c.explode = {"speedStop", "stopScript"}
    r.stop()
    c.explode.clear()
    c.refuse.add("speedStop")
    r.stop()
    assert c.names()[-1] == "stopScript"
    assert ("speedStop", (10.0,)) in c.calls


def test_close_is_idempotent_and_survives_broken_links(robot) -> None:
    r, c, rc = robot
    c.explode = {"speedStop", "stopScript", "disconnect"}
    rc.explode = {"disconnect"}
    r.close()
    r.close()
    assert not r.is_open


def test_options_refuse_unknown_keys_and_nan() -> None:
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", acceleration=1.0)
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", acceleration_m_s2=float("nan"))
    with pytest.raises(ValueError):
        ur.URRobot.Options(host="h", frequency_hz=1000)


# -- live ------------------------------------------------------------------------------------------------
@pytest.mark.live
@pytest.mark.skipif(not os.environ.get("USROBOT_UR_HOST"), reason="set USROBOT_UR_HOST (real arm or URSim)")
def test_live_connect_pose_zero_velocity_stop() -> None:
    host = os.environ["USROBOT_UR_HOST"]
    freq = float(os.environ.get("USROBOT_UR_FREQUENCY_HZ", "500"))
    r = ur.URRobot(ur.URRobot.Options(host=host, frequency_hz=freq), DriverContext(clock=WallClock()))
    with r:
        assert r.fault() is None
        T = r.pose()
        assert geo.rigidity_error(T[:3, :3]) < 1e-6
        r.send_velocity(np.zeros(6), "ee")
        r.stop()
        assert np.allclose(r.pose()[:3, 3], T[:3, 3], atol=1e-3)
