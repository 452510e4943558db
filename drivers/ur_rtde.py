"""``ur_rtde`` robot: a Universal Robots arm (e-Series at 500 Hz, CB3 at 125 Hz) over the ur_rtde library.

Pose from ``getActualTCPPose`` (rotation vector -> 4x4), velocity by ``speedL``, ``stop`` by ``speedStop``.
What ur-rtde 1.6.5 does at run time, and what this driver does about it (docs/drivers_io.md has the figures):

- The control script stops when its RTDE watchdog (``setWatchdog``, action "stop") sees no input for
  1/``watchdog_min_hz``. A keep-alive thread sends ``kickWatchdog`` whenever nothing else went to the controller
  for a quarter of that, so a gap of any length between commands never stops the script; only a dead or frozen
  process does (the watchdog's purpose).
- The script's speed thread repeats the last ``speedl`` until ``speedStop`` (``speedL``'s ``time`` bounds one
  repetition, not the motion). The same thread therefore stops the motion itself when ``send_velocity`` is not
  renewed within ``command_timeout_s``; ``pose()`` never renews it.
- The control interface is not thread-safe (its header says so): every control call holds one lock. ``stop()``
  may be called from any thread; it waits at most a few control periods for the lock, else the thread that holds
  it sends the stop the moment its call returns.
- ``reuploadScript`` returns before the program runs and every command is refused until it does: ``reconnect()``
  waits (bounded) for it, then re-arms the watchdog and sets or checks the TCP. ``RTDEReceiveInterface.reconnect``
  waits for a first state without a timeout: it runs in a helper thread with a bound.
- After a send error ur_rtde reconnects by itself and re-uploads a script with no watchdog and the installation's
  TCP. The driver notices it from the receive interface (the program seen not running: a fault), from a
  real-time call that took far longer than a control period (the arm is stopped, the watchdog re-armed and the
  TCP set or checked again at once), and re-arms the watchdog and re-checks the TCP at every motion start.

ur_rtde reports a refused command by returning False, so every result is checked; a refusal, a protective or
emergency stop, a safety fault, a stopped control script or a lost connection latches a robot fault until an
explicit ``reconnect()``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal

import numpy as np
import rtde_control
import rtde_receive
from pydantic import ConfigDict, Field, model_validator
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

log = logging.getLogger(__name__)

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
#: ``RTDEReceiveInterface.getRuntimeState()`` while a program runs (ur_rtde's RuntimeState::PLAYING)
RUNTIME_PLAYING = 2

#: every vendor method the driver calls (``_vendor`` refuses others; tests check these against ur_rtde's classes)
CONTROL_CALLS = frozenset(
    {
        "setWatchdog",
        "kickWatchdog",
        "setTcp",
        "getTCPOffset",
        "speedL",
        "speedStop",
        "stopScript",
        "isConnected",
        "isProgramRunning",
        "getRobotStatus",
        "reconnect",
        "reuploadScript",
        "disconnect",
    }
)
RECEIVE_CALLS = frozenset(
    {
        "getActualTCPPose",
        "getRuntimeState",
        "isConnected",
        "isProtectiveStopped",
        "isEmergencyStopped",
        "getSafetyMode",
        "reconnect",
        "disconnect",
    }
)
#: real-time commands: ur_rtde sends them without waiting for the script, so they return within a control period
REALTIME_CALLS = frozenset({"speedL", "kickWatchdog"})
#: control calls that only read ur_rtde's copy of the state: they send nothing, so they do not feed the watchdog
STATE_READS = frozenset({"isConnected", "isProgramRunning", "getRobotStatus", "disconnect"})
#: a real-time call slower than this (and 20 control periods) hid a reconnect: ur_rtde's own takes >= 0.1 s
RECONNECT_SUSPECT_S = 0.08
#: keep-alive thread: at most this period, and at least 4 ticks per watchdog period and per command timeout
KEEPALIVE_MAX_TICK_S = 0.02
#: ``stop()`` waits this many control periods for the link lock (else the lock holder sends the stop)
STOP_LOCK_PERIODS = 5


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
    angular_acceleration_deg_s2: float = Field(default=90.0, gt=0, le=1000.0)
    speedl_time_s: float = Field(default=0.0, ge=0, le=1.0)
    stop_deceleration_m_s2: float = Field(default=10.0, gt=0, le=40.0)
    watchdog_min_hz: float = Field(default=10.0, gt=0, le=500)
    command_timeout_s: float = Field(default=0.2, gt=0, le=1.0)
    reconnect_timeout_s: float = Field(default=10.0, gt=0, le=120.0)
    max_linear_m_s: float = Field(default=0.25, gt=0, le=1.0)
    max_angular_deg_s: float = Field(default=45.0, gt=0, le=360.0)

    @model_validator(mode="after")
    def _stop_within_watchdog(self) -> URRobotOptions:
        """Refuse a stop deceleration that cannot end a stop from top speed within a watchdog period.

        ``speedStop`` blocks until the arm stands and sends nothing meanwhile (no input reaches the watchdog); the
        deceleration is m/s^2 for the linear part and rad/s^2 for the angular part. A slower stop would have the
        watchdog kill the script in the middle of every fast stop."""
        stop_s = max(self.max_linear_m_s, math.radians(self.max_angular_deg_s)) / self.stop_deceleration_m_s2
        if stop_s > 1.0 / self.watchdog_min_hz:
            raise ValueError(
                f"a stop from max_linear_m_s / max_angular_deg_s at stop_deceleration_m_s2 takes {stop_s:.3f} s, "
                f"longer than the watchdog period 1/watchdog_min_hz = {1 / self.watchdog_min_hz:.3f} s: raise "
                "stop_deceleration_m_s2, lower max_angular_deg_s / max_linear_m_s or lower watchdog_min_hz"
            )
        return self

    @property
    def speedl_acceleration(self) -> float:
        """The one ``speedL`` acceleration: the smaller of the linear and angular limits.

        The controller uses it in m/s^2 for the linear part and in rad/s^2 for the angular part (URScript's ``aRot``
        defaults to ``a``)."""
        return min(self.acceleration_m_s2, math.radians(self.angular_acceleration_deg_s2))


def connect(options: URRobotOptions) -> tuple[Any, Any]:
    """Open the two vendor interfaces ``(control, receive)``, receive first (it only reads).

    The control interface's constructor uploads the control script and waits until it runs."""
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
    """Twist of the TCP expressed in the TCP frame -> the ``speedL`` twist, expressed in the base frame.

    TCP-origin velocity and angular velocity (same reference point, so only a rotation)."""
    tw = np.asarray(twist_ee, dtype=float).reshape(6)
    return np.concatenate([base_R_ee @ tw[:3], base_R_ee @ tw[3:]])


class URRobot(Robot):
    """Universal Robots arm over ur_rtde: ``speedL`` velocity control with a command deadline.

    A watchdog fed by a keep-alive thread, a thread-safe ``stop``, detected automatic reconnects and latched faults."""

    description = "Universal Robots arm over ur_rtde (speedL with deadline, kept-alive watchdog, fault latching)"
    Options = URRobotOptions
    #: builds ``(control, receive)``; tests replace it with a test double
    connector: ClassVar[Callable[[URRobotOptions], tuple[Any, Any]]] = staticmethod(connect)

    def __init__(self, options: URRobotOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: URRobotOptions = options
        o = options
        self._control: Any = None
        self._receive: Any = None
        self._fault: str | None = None
        self._tcp_pose = [*o.tcp_xyz_m, *o.tcp_rotvec_rad]
        self._vmax = (o.max_linear_m_s, np.deg2rad(o.max_angular_deg_s))
        self._period = 1.0 / o.frequency_hz
        self._kick_period = 0.25 / o.watchdog_min_hz
        self._tick = min(KEEPALIVE_MAX_TICK_S, self._kick_period, o.command_timeout_s / 4)
        self._suspect_s = max(RECONNECT_SUSPECT_S, 20 * self._period)
        self._link = threading.RLock()  # every control call (ur_rtde's control interface is not thread-safe)
        self._moving = False  # a speedL is in force (its deadline runs)
        self._last_twist_t = 0.0  # time.monotonic of the last send_velocity
        self._last_sent_t = 0.0  # time.monotonic at which the last control call returned (it fed the watchdog)
        self._stop_pending = False  # stop() could not get the link: its holder sends the stop
        self._script_expected = False  # the control script should be running (the keep-alive checks it)
        self._hung: set[str] = set()  # "control" / "receive": an interface left inside a call that never returned
        self._keepalive: threading.Thread | None = None
        self._closing = threading.Event()
        #: time.monotonic of each stop the deadline sent (for tests and the stop-time measurements)
        self.deadline_stops: list[float] = []

    # -- lifecycle ------------------------------------------------------------------------------------
    def _open(self) -> None:
        host = self.options.host
        try:
            self._control, self._receive = type(self).connector(self.options)
        except Exception as exc:
            raise DriverError(f"ur_rtde: cannot connect to {host}: {type(exc).__name__}: {exc}") from exc
        self._fault = None
        self._hung.clear()
        try:
            with self._link:
                self._setup()
                msg = self._read_fault()
                if msg:
                    raise RobotFault(f"{msg} (at open)")
                self._script_expected = True
        except Exception:
            self._disconnect()
            raise
        self._closing.clear()
        self._keepalive = threading.Thread(target=self._keepalive_loop, name="ur_rtde keep-alive", daemon=True)
        self._keepalive.start()

    def _close(self) -> None:
        self._closing.set()
        if self._keepalive is not None:
            self._keepalive.join(timeout=1.0)
            self._keepalive = None
        self.stop()
        self._disconnect()

    def _disconnect(self) -> None:
        """End the control script and drop both links; never raises (used on every exit path)."""
        with self._link:
            self._script_expected = False
            for kind, name in (("control", "stopScript"), ("control", "disconnect"), ("receive", "disconnect")):
                try:
                    self._vendor(kind, name)
                except Exception:
                    pass
            self._control = self._receive = None

    def _setup(self) -> None:
        """Arm the watchdog and set or check the TCP: at open, after a reconnect and at every motion start.

        At every motion start because a script ur_rtde re-uploaded by itself has no watchdog and the installation's
        TCP."""
        self._checked("setWatchdog", self.options.watchdog_min_hz)
        if self.options.tcp_mode == "set":
            self._checked("setTcp", list(self._tcp_pose))
        self._check_tcp()

    def _check_tcp(self) -> None:
        """The controller's active TCP must be the configured one (within tolerance)."""
        actual = np.asarray(self._ctl("getTCPOffset"), dtype=float).reshape(-1)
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
        """Re-establish the links and clear the latched fault; only on explicit request.

        Re-uploads the control script and waits (bounded) until it runs, re-arms the watchdog, sets or checks the
        TCP."""
        if not self.is_open:
            raise DriverError("ur_rtde: reconnect() on a robot that is not open")
        with self._link:
            self._script_expected = False
            self._moving = False
            self._fault = None
            try:
                self._reconnect_links()
                self._setup()
            except DriverError as exc:
                self._latch(str(exc))
                raise RobotFault(str(exc)) from exc
            msg = self._read_fault()
            if msg:
                self._latch(msg)
                raise RobotFault(msg)
            self._script_expected = True

    def _reconnect_links(self) -> None:
        timeout = self.options.reconnect_timeout_s
        if not self._rcv("isConnected"):
            if self._bounded("receive", "reconnect", timeout) is not True:
                raise RobotFault(f"ur_rtde: receive reconnect() to {self.options.host} failed")
        if self._ctl("isConnected"):
            self._checked("reuploadScript")
        elif self._bounded("control", "reconnect", timeout) is not True:
            raise RobotFault(f"ur_rtde: control reconnect() to {self.options.host} failed")
        self._wait_program_running(timeout)

    def _wait_program_running(self, timeout_s: float) -> None:
        """Wait until the controller runs the re-uploaded script.

        ``reuploadScript`` returns before the controller runs the new script; every command is refused until then."""
        deadline = time.monotonic() + timeout_s
        while not self._ctl("isProgramRunning"):
            if time.monotonic() > deadline:
                raise RobotFault(
                    f"ur_rtde: the control script did not start within reconnect_timeout_s = {timeout_s:g} s "
                    "(robot in local mode, a program running on the pendant, or the controller busy?)"
                )
            time.sleep(max(self._period, 0.005))

    # -- vendor calls ---------------------------------------------------------------------------------
    def _latch(self, msg: str) -> None:
        """Remember the first fault; it stays until ``reconnect()``."""
        if self._fault is None:
            self._fault = msg
            log.warning("%s", msg)

    def _vendor(self, kind: str, name: str, *args: Any) -> Any:
        """Call ``name`` on the control or receive interface, nothing else (no fault handling)."""
        allowed = CONTROL_CALLS if kind == "control" else RECEIVE_CALLS
        if name not in allowed:
            raise AssertionError(f"ur_rtde driver calls {kind}.{name}, missing from its list of vendor calls")
        obj = self._control if kind == "control" else self._receive
        if obj is None:
            raise RobotFault(f"ur_rtde: {name}() while not connected")
        if kind in self._hung:
            raise RobotFault(f"ur_rtde: the {kind} interface is still inside a call that never returned: close()")
        return getattr(obj, name)(*args)

    def _fail(self, name: str, exc: Exception) -> RobotFault:
        msg = f"ur_rtde: {name}() raised {type(exc).__name__}: {exc}"
        self._latch(msg)
        self.stop()
        return RobotFault(msg)

    def _ctl(self, name: str, *args: Any) -> Any:
        """A control call under the link lock; an exception latches a fault, stops and becomes ``RobotFault``.

        A real-time call that took far too long hid one of ur_rtde's own reconnects."""
        with self._link:
            t0 = time.monotonic()
            try:
                return self._vendor("control", name, *args)
            except RobotFault:
                raise
            except Exception as exc:
                raise self._fail(name, exc) from exc
            finally:
                self._after_call(name, t0)

    def _after_call(self, name: str, t0: float) -> None:
        """After a control call (lock held): what fed the watchdog, a hidden reconnect, a stop asked for meanwhile.

        Notes what fed the watchdog, catches a reconnect ur_rtde hid inside a real-time call, sends a stop another
        thread asked for meanwhile."""
        t1 = time.monotonic()
        if name not in STATE_READS:
            self._last_sent_t = t1
        rearm = name in REALTIME_CALLS and t1 - t0 > self._suspect_s
        if rearm:
            log.warning(
                "ur_rtde: %s() took %.3f s, the sign of ur_rtde's own reconnect (its new control script has no "
                "watchdog and the installation's TCP): arm stopped, watchdog re-armed, TCP set or checked again",
                name,
                t1 - t0,
            )
            self._stop_pending = True
        if self._stop_pending:
            self._stop_locked()
        if rearm:
            try:
                self._setup()
            except Exception as exc:  # a refusal or a TCP that does not match: the fault stays
                self._latch(f"ur_rtde: re-arming after {name}() took {t1 - t0:.3f} s: {exc}")

    def _rcv(self, name: str, *args: Any) -> Any:
        """A receive call (its getters are thread-safe reads of the last state); errors as for ``_ctl``."""
        try:
            return self._vendor("receive", name, *args)
        except RobotFault:
            raise
        except Exception as exc:
            raise self._fail(name, exc) from exc

    def _checked(self, name: str, *args: Any) -> None:
        """A vendor command that returns a bool; False means the controller refused it."""
        if self._ctl(name, *args) is not True:
            msg = f"ur_rtde: {name}() refused by the controller at {self.options.host} (returned False)"
            self._latch(msg)
            self.stop()
            raise RobotFault(msg)

    def _bounded(self, kind: str, name: str, timeout_s: float) -> Any:
        """Run a vendor call that may block for ever (ur_rtde's ``reconnect``) for at most ``timeout_s``.

        It runs in a helper thread; if it does not return, that interface is abandoned (never called again)."""
        out: dict[str, Any] = {}

        def run() -> None:
            try:
                out["value"] = self._vendor(kind, name)
            except BaseException as exc:  # handed to the caller
                out["error"] = exc

        worker = threading.Thread(target=run, name=f"ur_rtde {kind}.{name}", daemon=True)
        worker.start()
        worker.join(timeout_s)
        if worker.is_alive():
            self._hung.add(kind)
            raise RobotFault(
                f"ur_rtde: {kind} {name}() did not return within reconnect_timeout_s = {timeout_s:g} s (no state "
                f"from {self.options.host}?); that interface is abandoned: close() and open() again"
            )
        if "error" in out:
            exc = out["error"]
            raise self._fail(name, exc) if isinstance(exc, Exception) else exc
        return out.get("value")

    def _read_fault(self) -> str | None:
        """Query link, safety and program state; the first problem found, or None."""
        try:
            with self._link:
                if not self._vendor("receive", "isConnected") or not self._vendor("control", "isConnected"):
                    return f"ur_rtde: connection to {self.options.host} lost"
                if self._vendor("receive", "isEmergencyStopped"):
                    return "ur_rtde: emergency stop"
                if self._vendor("receive", "isProtectiveStopped"):
                    return "ur_rtde: protective stop"
                mode = int(self._vendor("receive", "getSafetyMode"))
                if mode not in MOVING_SAFETY_MODES:
                    return f"ur_rtde: safety mode {mode} ({SAFETY_MODES.get(mode, 'unknown')})"
                status = int(self._vendor("control", "getRobotStatus"))
        except Exception as exc:
            return f"ur_rtde: state query raised {type(exc).__name__}: {exc}"
        if not status & STATUS_POWER_ON:
            return "ur_rtde: robot not powered on"
        if not status & STATUS_PROGRAM_RUNNING:
            return (
                "ur_rtde: control script not running (stopped on the pendant, by the watchdog, or by ur_rtde's own "
                "reconnect)"
            )
        return None

    # -- keep-alive thread: watchdog feed, command deadline, program state -----------------------------
    def _keepalive_loop(self) -> None:
        while not self._closing.wait(self._tick):
            try:
                self._keepalive_step()
            except Exception as exc:  # never dies silently: a fault, and the watchdog as the last resort
                self._latch(f"ur_rtde: keep-alive thread: {type(exc).__name__}: {exc}")
                self.stop()

    def _keepalive_step(self) -> None:
        if self._script_expected and "receive" not in self._hung:
            state = int(self._vendor("receive", "getRuntimeState"))
            if state != RUNTIME_PLAYING and self._script_expected:
                self._script_expected = False  # checked again after reconnect()
                self._latch(
                    f"ur_rtde: control script not running (runtime state {state}): stopped on the pendant, by the "
                    "watchdog, or by ur_rtde's own reconnect; motion stopped until reconnect()"
                )
                self.stop()
        now = time.monotonic()
        if self._moving and now - self._last_twist_t > self.options.command_timeout_s:
            self._deadline_stop()
        elif now - self._last_sent_t >= self._kick_period and self._link.acquire(blocking=False):
            try:  # the lock was free: nobody else is talking to the controller
                if self._control is not None and "control" not in self._hung:
                    t0 = time.monotonic()
                    try:
                        ok = self._vendor("control", "kickWatchdog")
                    finally:
                        self._after_call("kickWatchdog", t0)
                    if ok is not True and self._script_expected:
                        self._latch("ur_rtde: kickWatchdog() refused (control script not running)")
            finally:
                self._link.release()

    def _deadline_stop(self) -> None:
        """No ``send_velocity`` within ``command_timeout_s``: stop.

        Re-checked under the lock: a twist may just have come."""
        if not self._link.acquire(timeout=STOP_LOCK_PERIODS * self._period):
            return  # its holder is talking to the controller: next tick
        try:
            if self._moving and time.monotonic() - self._last_twist_t > self.options.command_timeout_s:
                self.deadline_stops.append(time.monotonic())
                self._stop_locked()
        finally:
            self._link.release()

    # -- Robot ----------------------------------------------------------------------------------------
    @property
    def control_period_s(self) -> float:
        return self._period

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
        p = np.asarray(self._rcv("getActualTCPPose"), dtype=float).reshape(-1)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            msg = f"ur_rtde: getActualTCPPose returned {p.tolist()}, not a pose"
            self._latch(msg)
            self.stop()
            raise RobotFault(msg)
        return p

    def pose(self) -> np.ndarray:
        """``base_T_ee`` where ee is the controller's TCP (the flange unless tcp_* are set).

        Reading never renews a twist: motion stops at ``command_timeout_s`` after the last ``send_velocity`` whatever is
        read."""
        self._require_ok()
        return pose_to_matrix(self._tcp_pose_now())

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        """``speedL`` of the (saturated) twist, valid for ``command_timeout_s``.

        At a motion start the watchdog is re-armed and the TCP set or checked first."""
        tw = checked_twist(twist, frame)
        self._require_ok()
        if frame == "ee":
            tw = ee_twist_to_base(pose_to_matrix(self._tcp_pose_now())[:3, :3], tw)
        for k, sl in enumerate((slice(0, 3), slice(3, 6))):
            n = float(np.linalg.norm(tw[sl]))
            if n > self._vmax[k]:
                tw[sl] *= self._vmax[k] / n
        o = self.options
        with self._link:
            if not self._moving:
                try:
                    self._setup()
                except DriverError as exc:
                    self._latch(str(exc))
                    raise RobotFault(str(exc)) from exc
            if self._stop_pending:  # a stop() asked for before this twist goes first
                self._stop_locked()
            self._moving = True
            self._last_twist_t = time.monotonic()
            try:
                self._checked("speedL", tw.tolist(), o.speedl_acceleration, o.speedl_time_s)
            except RobotFault:
                self._moving = False
                raise

    def stop(self) -> None:
        """``speedStop`` (blocks until the arm stands); if that fails, end the control script as a last resort.

        Safe from any thread and never raises; waits at most a few control periods for the link, else the thread holding
        it sends the stop as soon as its call returns."""
        self._moving = False
        self._stop_pending = True
        if self._link.acquire(timeout=STOP_LOCK_PERIODS * self._period):
            try:
                self._stop_locked()
            finally:
                self._link.release()

    def _stop_locked(self) -> None:
        self._moving = False
        self._stop_pending = False
        try:
            ok = self._vendor("control", "speedStop", self.options.stop_deceleration_m_s2)
            self._last_sent_t = time.monotonic()
            if ok is True:
                return
        except Exception:
            pass
        try:
            self._vendor("control", "stopScript")
            self._last_sent_t = time.monotonic()
        except Exception:
            pass
