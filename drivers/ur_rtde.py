"""``ur_rtde`` robot: a Universal Robots arm (e-Series at 500 Hz, CB3 at 125 Hz) over the ur_rtde library.

Pose from ``getActualTCPPose`` (rotation vector -> 4x4), velocity by ``speedL`` with the configured
acceleration, ``stop`` by ``speedStop``. The controller's RTDE watchdog is armed at open, so the arm stops
when our loop dies. ur_rtde reports a refused command by returning False (and printing to stderr), so every
result is checked; a refusal, a protective or emergency stop, a safety fault, a stopped control script or
a lost connection latches a robot fault until an explicit ``reconnect()``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, Literal

import numpy as np
import rtde_control
import rtde_receive
from pydantic import ConfigDict, Field
from scipy.spatial.transform import Rotation

from usrobot.interfaces import (
    DriverContext,
    DriverError,
    DriverOptions,
    Robot,
    RobotFault,
    TwistFrame,
    checked_twist,
)

#: UR safety modes (RTDE ``safety_mode``); only NORMAL and REDUCED allow motion.
SAFETY_MODES: dict[int, str] = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined safety mode",
    12: "automatic mode safeguard stop",
    13: "three-position enabling stop",
}
MOVING_SAFETY_MODES = frozenset({1, 2})
#: bits of ``RTDEControlInterface.getRobotStatus()``
STATUS_POWER_ON = 1 << 0
STATUS_PROGRAM_RUNNING = 1 << 1


class URRobotOptions(DriverOptions):
    """Options of the ur_rtde arm (keys of the ``robot:`` block)."""

    model_config = ConfigDict(allow_inf_nan=False)

    host: str = Field(min_length=1)
    frequency_hz: float = Field(default=500.0, gt=0, le=500)
    tcp_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_mode: Literal["set", "check"] = "set"
    tcp_tolerance_m: float = Field(default=1e-4, gt=0)
    tcp_tolerance_deg: float = Field(default=0.05, gt=0)
    acceleration_m_s2: float = Field(default=1.0, gt=0, le=10.0)
    speedl_time_s: float = Field(default=0.0, ge=0, le=1.0)
    stop_deceleration_m_s2: float = Field(default=10.0, gt=0, le=40.0)
    watchdog_min_hz: float = Field(default=10.0, gt=0, le=500)
    max_linear_m_s: float = Field(default=0.25, gt=0, le=1.0)
    max_angular_deg_s: float = Field(default=90.0, gt=0, le=360.0)


def connect(options: URRobotOptions) -> tuple[Any, Any]:
    """Open the two vendor interfaces ``(control, receive)``; receive first, it only reads."""
    receive = rtde_receive.RTDEReceiveInterface(options.host, options.frequency_hz)
    try:
        control = rtde_control.RTDEControlInterface(options.host, options.frequency_hz)
    except BaseException:
        receive.disconnect()
        raise
    return control, receive


def pose_to_matrix(pose: list[float] | np.ndarray) -> np.ndarray:
    """UR pose ``(x, y, z, rx, ry, rz)`` (m, rotation vector in rad) -> 4x4 transform."""
    p = np.asarray(pose, dtype=float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def ee_twist_to_base(base_R_ee: np.ndarray, twist_ee: np.ndarray) -> np.ndarray:
    """Twist of the TCP expressed in the TCP frame -> the ``speedL`` twist: TCP-origin velocity and angular
    velocity, both expressed in the base frame (same reference point, so only a rotation)."""
    tw = np.asarray(twist_ee, dtype=float).reshape(6)
    return np.concatenate([base_R_ee @ tw[:3], base_R_ee @ tw[3:]])


class URRobot(Robot):
    """Universal Robots arm over ur_rtde: ``speedL`` velocity control, armed watchdog, latched faults."""

    description = "Universal Robots arm over ur_rtde (speedL, watchdog, protective-stop and link checks)"
    Options = URRobotOptions
    #: builds ``(control, receive)``; tests replace it with a test double
    connector: ClassVar[Callable[[URRobotOptions], tuple[Any, Any]]] = staticmethod(connect)

    def __init__(self, options: URRobotOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: URRobotOptions = options
        self._control: Any = None
        self._receive: Any = None
        self._fault: str | None = None
        o = options
        self._tcp_pose = [*o.tcp_xyz_m, *o.tcp_rotvec_rad]
        self._vmax = (o.max_linear_m_s, np.deg2rad(o.max_angular_deg_s))

    # -- lifecycle ------------------------------------------------------------------------------------
    def _open(self) -> None:
        host = self.options.host
        try:
            self._control, self._receive = type(self).connector(self.options)
        except Exception as exc:
            raise DriverError(f"ur_rtde: cannot connect to {host}: {type(exc).__name__}: {exc}") from exc
        self._fault = None
        try:
            self._setup()
            msg = self._read_fault()
            if msg:
                raise RobotFault(f"{msg} (at open)")
        except Exception:
            self._disconnect()
            raise

    def _close(self) -> None:
        self.stop()
        self._disconnect()

    def _disconnect(self) -> None:
        """End the control script and drop both links; never raises (used on every exit path)."""
        c, r = self._control, self._receive
        for obj, name in ((c, "stopScript"), (c, "disconnect"), (r, "disconnect")):
            if obj is not None:
                try:
                    getattr(obj, name)()
                except Exception:
                    pass
        self._control = self._receive = None

    def _setup(self) -> None:
        """Arm the watchdog and set or check the TCP (at open and after a reconnect)."""
        self._checked(self._control, "setWatchdog", self.options.watchdog_min_hz)
        if self.options.tcp_mode == "set":
            self._checked(self._control, "setTcp", list(self._tcp_pose))
        self._check_tcp()

    def _check_tcp(self) -> None:
        """The controller's active TCP must be the configured one (within tolerance)."""
        actual = np.asarray(self._call(self._control, "getTCPOffset"), dtype=float).reshape(-1)
        want = np.asarray(self._tcp_pose)
        if actual.shape != (6,) or not np.all(np.isfinite(actual)):
            raise DriverError(f"ur_rtde: getTCPOffset returned {actual.tolist()}, not a pose")
        dpos = float(np.linalg.norm(actual[:3] - want[:3]))
        drot = np.rad2deg((Rotation.from_rotvec(actual[3:]).inv() * Rotation.from_rotvec(want[3:])).magnitude())
        o = self.options
        if dpos > o.tcp_tolerance_m or drot > o.tcp_tolerance_deg:
            raise DriverError(
                f"ur_rtde: the controller's TCP {np.round(actual, 6).tolist()} differs from the configured "
                f"tcp_xyz_m/tcp_rotvec_rad {want.tolist()} by {dpos * 1e3:.3f} mm, {drot:.3f} deg "
                f"(tolerance {o.tcp_tolerance_m * 1e3:.3f} mm, {o.tcp_tolerance_deg} deg)"
            )

    def reconnect(self) -> None:
        """Re-establish the links (re-uploading the control script), re-arm the watchdog, re-check the TCP
        and clear the latched fault. Only on explicit request: faults never clear by themselves."""
        if not self.is_open:
            raise DriverError("ur_rtde: reconnect() on a robot that is not open")
        self._fault = None
        try:
            if not self._call(self._receive, "isConnected"):
                self._checked(self._receive, "reconnect")
            if self._call(self._control, "isConnected"):
                self._checked(self._control, "reuploadScript")
            else:
                self._checked(self._control, "reconnect")
            self._setup()
        except DriverError as exc:
            self._latch(str(exc))
            raise RobotFault(str(exc)) from exc
        msg = self._read_fault()
        if msg:
            self._latch(msg)
            raise RobotFault(msg)

    # -- vendor calls ---------------------------------------------------------------------------------
    def _latch(self, msg: str) -> None:
        """Remember the first fault; it stays until ``reconnect()``."""
        if self._fault is None:
            self._fault = msg

    def _call(self, obj: Any, name: str, *args: Any) -> Any:
        """Call a vendor method; an exception latches a fault, commands a stop and becomes ``RobotFault``."""
        if obj is None:
            raise RobotFault(f"ur_rtde: {name}() while not connected")
        try:
            return getattr(obj, name)(*args)
        except Exception as exc:
            msg = f"ur_rtde: {name}() raised {type(exc).__name__}: {exc}"
            self._latch(msg)
            self.stop()
            raise RobotFault(msg) from exc

    def _checked(self, obj: Any, name: str, *args: Any) -> None:
        """Call a vendor command that returns a bool; False means the controller refused it."""
        if self._call(obj, name, *args) is not True:
            msg = f"ur_rtde: {name}() refused by the controller at {self.options.host} (returned False)"
            self._latch(msg)
            self.stop()
            raise RobotFault(msg)

    def _read_fault(self) -> str | None:
        """Query link, safety and program state; the first problem found, or None."""
        c, r = self._control, self._receive
        if c is None or r is None:
            return "ur_rtde: not connected"
        try:
            if not r.isConnected() or not c.isConnected():
                return f"ur_rtde: connection to {self.options.host} lost"
            if r.isEmergencyStopped():
                return "ur_rtde: emergency stop"
            if r.isProtectiveStopped():
                return "ur_rtde: protective stop"
            mode = int(r.getSafetyMode())
            if mode not in MOVING_SAFETY_MODES:
                return f"ur_rtde: safety mode {mode} ({SAFETY_MODES.get(mode, 'unknown')})"
            status = int(c.getRobotStatus())
            if not status & STATUS_POWER_ON:
                return "ur_rtde: robot not powered on"
            if not status & STATUS_PROGRAM_RUNNING:
                return "ur_rtde: control script not running (stopped on the pendant or by the watchdog)"
        except Exception as exc:
            return f"ur_rtde: state query raised {type(exc).__name__}: {exc}"
        return None

    # -- Robot ----------------------------------------------------------------------------------------
    @property
    def control_period_s(self) -> float:
        return 1.0 / self.options.frequency_hz

    def fault(self) -> str | None:
        if self._fault is None:
            msg = self._read_fault()
            if msg:
                self._latch(msg)
                self.stop()
        return self._fault

    def _require_ok(self) -> None:
        msg = self.fault()
        if msg:
            self.stop()
            raise RobotFault(msg)

    def _tcp_pose_now(self) -> np.ndarray:
        p = np.asarray(self._call(self._receive, "getActualTCPPose"), dtype=float).reshape(-1)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            msg = f"ur_rtde: getActualTCPPose returned {p.tolist()}, not a pose"
            self._latch(msg)
            self.stop()
            raise RobotFault(msg)
        return p

    def pose(self) -> np.ndarray:
        """``base_T_ee`` where ee is the controller's TCP (the flange unless tcp_* are set); kicks the
        watchdog, so a loop that only reads keeps the control script alive."""
        self._require_ok()
        T = pose_to_matrix(self._tcp_pose_now())
        self._checked(self._control, "kickWatchdog")
        return T

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        tw = checked_twist(twist, frame)
        self._require_ok()
        if frame == "ee":
            tw = ee_twist_to_base(pose_to_matrix(self._tcp_pose_now())[:3, :3], tw)
        for k, sl in enumerate((slice(0, 3), slice(3, 6))):
            n = float(np.linalg.norm(tw[sl]))
            if n > self._vmax[k]:
                tw[sl] *= self._vmax[k] / n
        o = self.options
        self._checked(self._control, "speedL", tw.tolist(), o.acceleration_m_s2, o.speedl_time_s)

    def stop(self) -> None:
        """``speedStop``; if that fails, end the control script as a last resort. Never raises."""
        c = self._control
        if c is None:
            return
        try:
            if c.speedStop(self.options.stop_deceleration_m_s2) is True:
                return
        except Exception:
            pass
        try:
            c.stopScript()
        except Exception:
            pass
