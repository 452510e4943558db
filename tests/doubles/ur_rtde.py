"""Test double of ur-rtde 1.6.5 and of the UR controller it talks to.

``RTDEControlInterface`` and ``RTDEReceiveInterface`` here have the real classes' method names, parameters and
return types (``tests/test_ur_rtde.py`` checks them against the installed ``rtde_control`` / ``rtde_receive``);
their behaviour follows ur_rtde's source (``src/rtde_control_interface.cpp``, ``scripts/rtde_control.script``,
``src/rtde_receive_interface.cpp``), not its documentation:

- ``sendCommand`` refuses every command (returns False) while the control program is not running; real-time
  commands (``speedL``, ``kickWatchdog``) return at once, the others wait for the script: a few control cycles,
  and ``speedStop`` until the arm stands (the script runs ``stopl``). Only sends feed the watchdog.
- ``setWatchdog`` arms ``rtde_set_watchdog(..., "stop")``: with no RTDE input for 1/f the controller stops the
  program. The watchdog and the TCP set by ``setTcp`` belong to one run of the script: a new script starts
  without watchdog and with the installation's TCP.
- the script's speed thread repeats the last ``speedl`` until ``speedStop`` (or the program stops); the one
  acceleration is used in m/s^2 for the linear part and in rad/s^2 for the angular part (URScript ``aRot = a``).
- ``reuploadScript`` kills a running script, waits 100 ms, sends the script and returns before it runs (it runs
  ``script_start_s`` later). ``reconnect`` does the same and waits for the program (5 s, then an error).
- a send error makes ur_rtde reconnect by itself inside the failing call (``sendCommand``'s catch) and retry the
  command, or from the control interface's receive thread; both re-upload the script.
- ``RTDEReceiveInterface.reconnect`` waits for a first state with no timeout; its getters return the last state
  received, stale once the link is down.
- the control interface is not thread-safe: two threads inside it at once are counted in
  ``URController.concurrent_control_calls`` (a test asserts there are none).

Timing is ``URTiming``: the library's own constants where it has them, shortened for tests by ``FAST``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

STOPPED, PLAYING = 1, 2  #: ur_rtde's RuntimeState values used here


@dataclass(frozen=True)
class URTiming:
    """Timing of the double (seconds)."""

    period_s: float = 0.002  #: control cycle (e-Series 500 Hz)
    script_start_s: float = 0.3  #: from sending the script to the program running (controller compiles it)
    kill_wait_s: float = 0.1  #: ur_rtde sleeps 100 ms after stopping a running script before re-sending one
    command_cycles: int = 2  #: a non-real-time command: the script takes it at its next sync(), done one cycle later
    program_wait_s: float = 5.0  #: ur_rtde's waitForProgramRunning timeout
    disconnect_wait_s: float = 0.5  #: ur_rtde sleeps 500 ms in disconnect()
    program_stop_decel: float = 3.0  #: deceleration (m/s^2, rad/s^2) when the program stops; assumed, not measured


#: shortened timing for unit tests: the script still starts a few control cycles after the upload (5 cycles, more
#: than a non-real-time command's 2), so the order of events is the real one; a test about the gap between a kill
#: or an upload and the running script (which the driver must notice) sets its own, longer ``script_start_s``
FAST = URTiming(script_start_s=0.01, kill_wait_s=0.01, disconnect_wait_s=0.0)


def _pose_matrix(pose: list[float] | np.ndarray) -> np.ndarray:
    p = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def _pose_vector(T: np.ndarray) -> list[float]:
    return [*T[:3, 3].tolist(), *Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist()]


class URController:
    """The simulated controller both interfaces talk to: program state, watchdog, TCP, the speed thread, the
    arm's motion (integrated on the control cycle, lazily on each call), safety flags and the network link."""

    def __init__(
        self,
        tcp_pose: list[float],
        installation_tcp: list[float] | None = None,
        timing: URTiming = FAST,
        running: bool = False,
    ) -> None:
        self.lock = threading.RLock()
        self.timing = timing
        self.t = time.monotonic()
        self.runtime = STOPPED
        self.start_at: float | None = None
        self.script_starts = 0
        self.watchdog_hz: float | None = None
        self.last_input = self.t
        self.installation_tcp = list(installation_tcp or [0.0] * 6)
        self.tcp = list(self.installation_tcp)
        self.tcp_locked = False  #: a controller that ignores setTcp
        self.flange = _pose_matrix(tcp_pose) @ np.linalg.inv(_pose_matrix(self.tcp))
        self.v = np.zeros(6)
        self.speeding = False
        self.speed_target = np.zeros(6)
        self.speed_acc = 0.25
        self.stop_decel: float | None = None
        self.max_acc = np.zeros(2)  #: largest linear (m/s^2), angular (rad/s^2) acceleration under speedl so far
        self.trace: list[tuple[float, float, float]] = []  #: (t, |v|, |w|) at each cycle while moving
        self.events: list[tuple[float, str]] = []
        self.powered = True
        self.protective = False
        self.emergency = False
        self.safety_mode = 1
        self.control_connected = True
        self.receive_connected = True
        self.reachable = True
        self.link_broken = False  #: the next control send fails (ur_rtde then reconnects by itself)
        self.silent = False  #: the controller sends no state (a receive reconnect waits for ever)
        self.release = threading.Event()  #: ends a receive reconnect waiting on a silent controller
        self.concurrent_control_calls = 0
        self.reconnecting = False
        self.calls: list[str] = []  #: names of the interface methods called, in order (both interfaces)
        if running:
            self._start_program(self.t)

    # -- time ------------------------------------------------------------------------------------------
    def advance(self) -> float:
        """Bring the controller to now: program start, watchdog, motion on the control cycle."""
        now = time.monotonic()
        with self.lock:
            while True:
                self._events_at(self.t)
                if self.t >= now:
                    return now
                if self._at_rest():
                    nxt = [x for x in (self.start_at, self._watchdog_deadline()) if x is not None and x > self.t]
                    self.t = min([now, *nxt])
                    continue
                dt = min(self.timing.period_s, now - self.t)
                self._step(dt)
                self.t += dt

    def _watchdog_deadline(self) -> float | None:
        if self.runtime == PLAYING and self.watchdog_hz:
            return self.last_input + 1.0 / self.watchdog_hz
        return None

    def _events_at(self, t: float) -> None:
        if self.start_at is not None and t >= self.start_at:
            self._start_program(t)
        deadline = self._watchdog_deadline()
        if deadline is not None and t >= deadline:
            self.stop_program(t, "watchdog")

    def _at_rest(self) -> bool:
        return not self.speeding and not np.any(self.v)

    def _step(self, dt: float) -> None:
        driven = self.runtime == PLAYING and self.speeding and not (self.protective or self.emergency)
        if driven:
            target, acc = self.speed_target, self.speed_acc
        else:
            target = np.zeros(6)
            acc = self.stop_decel if self.stop_decel is not None else self.timing.program_stop_decel
            if self.protective or self.emergency:
                acc = max(acc, 10.0)
        for k, sl in enumerate((slice(0, 3), slice(3, 6))):
            dv = target[sl] - self.v[sl]
            n = float(np.linalg.norm(dv))
            if n > acc * dt:
                dv *= acc * dt / n
            self.v[sl] += dv
            if driven:
                self.max_acc[k] = max(self.max_acc[k], float(np.linalg.norm(dv)) / dt)
        self.v[np.abs(self.v) < 1e-12] = 0.0
        tcp_T = self.flange @ _pose_matrix(self.tcp)
        tcp_T[:3, 3] += self.v[:3] * dt
        tcp_T[:3, :3] = Rotation.from_rotvec(self.v[3:] * dt).as_matrix() @ tcp_T[:3, :3]
        self.flange = tcp_T @ np.linalg.inv(_pose_matrix(self.tcp))
        self.trace.append((self.t + dt, float(np.linalg.norm(self.v[:3])), float(np.linalg.norm(self.v[3:]))))

    # -- program ---------------------------------------------------------------------------------------
    def _start_program(self, t: float) -> None:
        self.start_at = None
        self.runtime = PLAYING
        self.watchdog_hz = None
        self.tcp = list(self.installation_tcp)
        self.speeding = False
        self.stop_decel = None
        self.last_input = t
        self.script_starts += 1
        self.events.append((t, "script started"))

    def stop_program(self, t: float | None = None, why: str = "stopped") -> None:
        """The program ends (watchdog, pendant, stopScript): the speed thread dies, the arm stops."""
        with self.lock:
            if self.runtime == PLAYING:
                self.runtime = STOPPED
                self.speeding = False
                self.stop_decel = None
                self.events.append((self.t if t is None else t, f"program stopped: {why}"))

    def send_script(self) -> None:
        """The script is on its way: it runs ``script_start_s`` from now."""
        with self.lock:
            self.start_at = time.monotonic() + self.timing.script_start_s

    def input(self) -> None:
        """An RTDE input package arrived (any command, or the clear command after one): feeds the watchdog."""
        with self.lock:
            self.last_input = time.monotonic()

    def tcp_pose(self) -> list[float]:
        with self.lock:
            return _pose_vector(self.flange @ _pose_matrix(self.tcp))

    def speed(self) -> np.ndarray:
        with self.lock:
            self.advance()
            return self.v.copy()

    # -- what a test does to it --------------------------------------------------------------------------
    def start_now(self) -> None:
        """The program runs (as after RTDEControlInterface's constructor)."""
        with self.lock:
            self.advance()
            self._start_program(time.monotonic())

    def protective_stop(self) -> None:
        with self.lock:
            self.advance()
            self.protective = True
            self.safety_mode = 3
            self.stop_program(why="protective stop")

    def break_control_link(self) -> None:
        """The control connection's next send fails: ur_rtde reconnects inside that call."""
        with self.lock:
            self.link_broken = True

    def drop_control_link_async(self, control: RTDEControlInterface) -> threading.Thread:
        """The control interface's receive thread loses the link and reconnects by itself (in its own thread)."""
        self.control_connected = False
        th = threading.Thread(target=control._auto_reconnect, name="ur_rtde double receiveCallback", daemon=True)
        th.start()
        return th

    def stopped_after(self, t0: float) -> float | None:
        """First time after ``t0`` at which the arm stood (both speeds zero), from the motion trace."""
        with self.lock:
            self.advance()
            for t, v, w in self.trace:
                if t > t0 and v == 0.0 and w == 0.0:
                    return t
        return None


class RTDEControlInterface:
    """Double of ``rtde_control.RTDEControlInterface``: the constructor uploads the script and waits for it."""

    def __init__(self, controller: URController) -> None:
        self._c = controller
        self._busy = threading.Lock()
        with self._enter():
            self._upload_and_wait()

    # -- the library's internals -------------------------------------------------------------------------
    def _enter(self) -> _Inside:
        return _Inside(self)

    def _upload_and_wait(self) -> None:
        """``if (isProgramRunning()) {stopScript(); db stop; sleep 100 ms}; sendScript(); waitForProgramRunning()``."""
        c = self._c
        c.advance()
        if c.runtime == PLAYING:
            c.stop_program(why="killed before re-upload")
            time.sleep(c.timing.kill_wait_s)
        c.send_script()
        deadline = time.monotonic() + c.timing.program_wait_s
        while c.advance() < deadline:
            if c.runtime == PLAYING:
                return
            time.sleep(c.timing.period_s)
        raise RuntimeError("ur_rtde: Failed to start control script, before timeout of 5 seconds")

    def _auto_reconnect(self) -> None:
        """``RTDEControlInterface::reconnect`` as run by the library itself after a send or receive error."""
        c = self._c
        with c.lock:
            c.events.append((time.monotonic(), "ur_rtde reconnects by itself"))
            c.reconnecting = True
            c.control_connected = False
        try:
            if not c.reachable:
                raise RuntimeError("Connection refused")
            c.control_connected = True
            c.link_broken = False
            self._upload_and_wait()
        finally:
            c.reconnecting = False

    def _send(self, apply: Callable[[], Any], realtime: bool) -> Any:
        """``sendCommand``: refused unless the program runs; a send error reconnects and retries."""
        c = self._c
        c.advance()
        if c.link_broken or not c.control_connected:
            if c.reconnecting:  # the receive thread's reconnect is under way: the command is lost
                return False
            self._auto_reconnect()
            return self._send(apply, realtime)
        c.input()
        if c.runtime != PLAYING:
            return False
        if realtime:
            with c.lock:
                return apply()
        time.sleep(c.timing.command_cycles * c.timing.period_s)
        c.advance()
        if c.runtime != PLAYING:
            return False
        with c.lock:
            result = apply()
        c.input()
        return result

    # -- the real methods -------------------------------------------------------------------------------
    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        self._c.calls.append("setWatchdog")

        def apply() -> bool:
            self._c.watchdog_hz = float(min_frequency)
            return True

        with self._enter():
            return self._send(apply, realtime=False)

    def kickWatchdog(self) -> bool:
        self._c.calls.append("kickWatchdog")
        with self._enter():
            return self._send(lambda: True, realtime=True)

    def setTcp(self, tcp_offset: list[float]) -> bool:
        self._c.calls.append("setTcp")

        def apply() -> bool:
            if not self._c.tcp_locked:
                self._c.tcp = [float(x) for x in tcp_offset]
            return True

        with self._enter():
            return self._send(apply, realtime=False)

    def getTCPOffset(self) -> list[float]:
        self._c.calls.append("getTCPOffset")
        with self._enter():
            tcp = self._send(lambda: list(self._c.tcp), realtime=False)
        if tcp is False:
            raise RuntimeError("getTCPOffset() function did not succeed!")
        return tcp

    def speedL(self, xd: list[float], acceleration: float = 0.25, time: float = 0.0) -> bool:
        self._c.calls.append("speedL")
        if not 0.0 <= acceleration <= 150.0:  # verifyValueIsWithin(acceleration, UR_TOOL_ACCELERATION_MIN/MAX)
            raise ValueError("The value is not within [0;150]")

        def apply() -> bool:
            c = self._c
            c.speed_target = np.asarray(xd, dtype=float).reshape(6).copy()
            c.speed_acc = float(acceleration)
            c.speeding = True
            c.stop_decel = None
            return True

        with self._enter():
            return self._send(apply, realtime=True)

    def speedStop(self, a: float = 10.0) -> bool:
        self._c.calls.append("speedStop")
        c = self._c

        def apply() -> bool:
            c.speeding = False
            c.stop_decel = float(a)
            return True

        with self._enter():
            if self._send(apply, realtime=False) is not True:
                return False
            while np.any(c.speed()):  # stopl(a) returns when the arm stands; nothing is sent meanwhile
                if c.runtime != PLAYING:
                    return False
                time.sleep(c.timing.period_s)
            c.input()
            return True

    def stopScript(self) -> None:
        self._c.calls.append("stopScript")
        with self._enter():
            self._send(lambda: self._c.stop_program(why="stopScript"), realtime=True)

    def isConnected(self) -> bool:
        self._c.calls.append("isConnected")
        return self._c.control_connected

    def isProgramRunning(self) -> bool:
        self._c.calls.append("isProgramRunning")
        self._c.advance()
        return self._c.runtime == PLAYING

    def getRobotStatus(self) -> int:
        self._c.calls.append("getRobotStatus")
        c = self._c
        c.advance()
        return (1 if c.powered else 0) | (2 if c.runtime == PLAYING else 0)

    def reconnect(self) -> bool:
        self._c.calls.append("reconnect")
        with self._enter():
            c = self._c
            if not c.reachable:
                raise RuntimeError("Connection refused")
            c.control_connected = True
            c.link_broken = False
            self._upload_and_wait()
            return True

    def reuploadScript(self) -> bool:
        self._c.calls.append("reuploadScript")
        with self._enter():
            c = self._c
            c.advance()
            if c.runtime == PLAYING:
                c.stop_program(why="killed by reuploadScript")
                time.sleep(c.timing.kill_wait_s)
            if not c.control_connected:
                return False
            c.send_script()
            return True

    def disconnect(self) -> None:
        self._c.calls.append("disconnect")
        self._c.control_connected = False
        time.sleep(self._c.timing.disconnect_wait_s)


class _Inside:
    """Marks a thread inside the (not thread-safe) control interface; a second one at once is counted."""

    def __init__(self, control: RTDEControlInterface) -> None:
        self._control = control

    def __enter__(self) -> None:
        busy = self._control._busy
        if not busy.acquire(blocking=False):
            self._control._c.concurrent_control_calls += 1
            busy.acquire()

    def __exit__(self, *exc: object) -> None:
        self._control._busy.release()


class RTDEReceiveInterface:
    """Double of ``rtde_receive.RTDEReceiveInterface``: thread-safe reads of the last state received."""

    def __init__(self, controller: URController) -> None:
        self._c = controller
        self._last_pose = controller.tcp_pose()
        self._last_runtime = controller.runtime
        self._last_speed = [0.0] * 6

    def _fresh(self) -> bool:
        c = self._c
        c.advance()
        if c.receive_connected and not c.silent:
            self._last_pose = c.tcp_pose()
            self._last_runtime = c.runtime
            self._last_speed = c.v.tolist()
            return True
        return False

    def getActualTCPPose(self) -> list[float]:
        self._c.calls.append("getActualTCPPose")
        self._fresh()
        return list(self._last_pose)

    def getActualTCPSpeed(self) -> list[float]:
        self._c.calls.append("getActualTCPSpeed")
        self._fresh()
        return list(self._last_speed)

    def getRuntimeState(self) -> int:
        self._c.calls.append("getRuntimeState")
        self._fresh()
        return self._last_runtime

    def isConnected(self) -> bool:
        self._c.calls.append("isConnected")
        return self._c.receive_connected

    def isProtectiveStopped(self) -> bool:
        self._c.calls.append("isProtectiveStopped")
        return self._c.protective

    def isEmergencyStopped(self) -> bool:
        self._c.calls.append("isEmergencyStopped")
        return self._c.emergency

    def getSafetyMode(self) -> int:
        self._c.calls.append("getSafetyMode")
        return self._c.safety_mode

    def reconnect(self) -> bool:
        self._c.calls.append("reconnect")
        c = self._c
        if not c.reachable:
            raise RuntimeError("Connection refused")
        c.receive_connected = True
        while c.silent:  # ``while (!robot_state_->getFirstStateReceived())``: no timeout
            c.release.wait(0.01)
            if c.release.is_set():
                break
        return c.receive_connected

    def disconnect(self) -> None:
        self._c.calls.append("disconnect")
        self._c.receive_connected = False
        time.sleep(self._c.timing.disconnect_wait_s)


def connector(controller: URController) -> Callable[[Any], tuple[RTDEControlInterface, RTDEReceiveInterface]]:
    """A ``URRobot.connector`` building the doubles on ``controller`` (receive first, as the driver does)."""

    def connect(options: Any) -> tuple[RTDEControlInterface, RTDEReceiveInterface]:
        receive = RTDEReceiveInterface(controller)
        return RTDEControlInterface(controller), receive

    return connect
