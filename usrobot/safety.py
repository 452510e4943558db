"""The safety guard: every motion of the arm goes through one ``SafetyGuard`` (as ViSP saturates at the robot).

``runtime.open_devices`` wraps the opened robot driver in a guard once; ``Devices.robot`` is that guard, and no
other module calls a driver's ``send_velocity`` (``tests/test_safety.py`` reads the sources to check it). A
motion path (the servo loop, ``motion.move_to``, the straightness sweep, any later sweep or search) measures
the pose with ``guard.pose()`` and sends one twist per command period with ``guard.command(twist, frame)``. For
each command the guard, in this order:

1. refuses motion unless the enable switch is held (``SwitchReleased``);
2. saturates the twist part by part (``safety.max_linear_m_s``, ``max_angular_deg_s``);
3. bounds its change from the previous command by the acceleration limits over one command period (after a
   stop, from zero);
4. checks the envelope on the pose measured last: workspace box, sphere around the reference, tilt from the
   reference orientation; outside it the robot is stopped and ``SafetyViolation`` raised;
5. sends it, and returns the twist it sent.

The envelope's reference (sphere centre, tilt origin) is the pose a motion path declares with
``set_reference`` (a campaign: its start pose), else the pose of the first command; a transfer between two
poses (``move_to``) declares both ends (``path_from``), and the sphere becomes the capsule around that segment.
The probe origin is taken on the envelope calibration (``probe.initial_calibration``: the one the lab set the
box for), whatever calibration a servo task uses.

A watchdog commands zero velocity when no new twist came for ``watchdog_periods`` command periods while the
last one was not zero: on the wall clock from its own thread (so ``Robot.stop`` of every driver must be safe to
call from another thread), on a simulated clock (where time only moves inside calls) at the guard's next call.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

from usrobot import geometry as geo
from usrobot.config import SafetyConfig
from usrobot.interfaces import Clock, EnableSwitch, Robot, TwistFrame, UsrobotError, checked_twist
from usrobot.outcome import Outcome
from usrobot.spatial import SpatialCalibration

log = logging.getLogger(__name__)

#: Command periods without a new twist after which the watchdog stops the arm: the servo loop itself stops at a
#: grab timeout of 2.5 periods, so in a healthy run the watchdog never has to.
WATCHDOG_PERIODS = 3
#: How often the wall-clock watchdog looks, in command periods.
WATCHDOG_POLL_PERIODS = 0.25
#: A twist part over its speed limit by at most this fraction is left as is: a norm computed again after a
#: saturation upstream (the control law's) can exceed the limit by a few units of the last place.
SATURATION_RTOL = 1e-12
#: A pose measured longer ago than this many command periods is measured again before a command is checked.
POSE_MAX_AGE_PERIODS = 1.0


class SafetyViolation(UsrobotError):
    """The safety envelope (workspace box, sphere, tilt) was left.

    ``config_key`` is the ``safety:`` key of the limit broken, for the messages that say which one to change.
    """

    outcome = Outcome.SAFETY
    prefix = "safety envelope: "

    def __init__(self, message: str, config_key: str = "safety:") -> None:
        super().__init__(message)
        self.config_key = config_key


def limit_acceleration(cmd: np.ndarray, prev: np.ndarray, dt: float, lin_acc: float, ang_acc: float) -> np.ndarray:
    """``cmd`` with the change of each part (linear, angular) from ``prev`` bounded by ``acc * dt``.

    Along the requested change."""
    out = cmd.copy()
    for sl, amax in ((slice(0, 3), lin_acc), (slice(3, 6), ang_acc)):
        dv = cmd[sl] - prev[sl]
        n = float(np.sqrt(dv @ dv))
        if n > amax * dt:
            out[sl] = prev[sl] + dv * (amax * dt / n)
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``p`` to the segment ``[a, b]`` (to the point ``a`` when ``a == b``)."""
    seg = b - a
    length2 = float(seg @ seg)
    t = 0.0 if length2 == 0.0 else min(max(float((p - a) @ seg) / length2, 0.0), 1.0)
    d = p - (a + t * seg)
    return math.sqrt(float(d @ d))


def _norm3(v: np.ndarray) -> float:
    x, y, z = v.tolist()
    return math.sqrt(x * x + y * y + z * z)


class Envelope:
    """Workspace box, sphere (capsule) around the reference probe origin, tilt from the reference orientation."""

    def __init__(self, safety: SafetyConfig, calibration: SpatialCalibration) -> None:
        self.safety = safety
        self.ee_T_probe = calibration.ee_T_probe()
        self.max_tilt_rad = math.radians(safety.max_tilt_deg)
        #: reference poses (base_T_ee): one, or the two ends of a transfer
        self.reference: tuple[np.ndarray, ...] | None = None
        self._origins: tuple[np.ndarray, np.ndarray] | None = None

    def set_calibration(self, calibration: SpatialCalibration) -> None:
        """Take the probe origin on ``calibration`` from now on (the sphere's centre moves with it)."""
        self.ee_T_probe = calibration.ee_T_probe()
        if self.reference is not None:
            self.set_reference(*self.reference)

    def set_reference(self, base_T_ee: np.ndarray, path_from: np.ndarray | None = None) -> None:
        ends = (np.array(base_T_ee, dtype=float),) + (() if path_from is None else (np.array(path_from, float),))
        self.reference = ends
        origins = [(T @ self.ee_T_probe)[:3, 3] for T in ends]
        self._origins = (origins[0], origins[-1])

    def probe_origin(self, base_T_ee: np.ndarray) -> np.ndarray:
        return (base_T_ee @ self.ee_T_probe)[:3, 3]

    def check(self, base_T_ee: np.ndarray) -> None:
        """Raise ``SafetyViolation`` if the probe at ``base_T_ee`` is outside the envelope."""
        s = self.safety
        p = self.probe_origin(base_T_ee)
        if s.workspace is not None:
            lo, hi = s.workspace.min_m, s.workspace.max_m
            if not all(a <= x <= b for a, x, b in zip(lo, p.tolist(), hi, strict=True)):
                raise SafetyViolation(
                    f"probe origin {np.round(p, 4).tolist()} m left the workspace box", "safety.workspace"
                )
        if self.reference is None or self._origins is None:
            return
        if s.max_workspace_radius_m is not None:
            r = _segment_distance(p, *self._origins)
            if r > s.max_workspace_radius_m:
                raise SafetyViolation(
                    f"probe origin {r * 1e3:.1f} mm from its start, limit {s.max_workspace_radius_m * 1e3:.1f} mm",
                    "safety.max_workspace_radius_m",
                )
        R = base_T_ee[:3, :3]
        tilt = min(_norm3(geo.theta_u_fast(T[:3, :3].T @ R)) for T in self.reference)
        if tilt > self.max_tilt_rad:
            raise SafetyViolation(
                f"tilt {math.degrees(tilt):.1f} deg from the start, limit {s.max_tilt_deg:g} deg", "safety.max_tilt_deg"
            )


class SafetyGuard:
    """The robot as every motion path sees it: the limits of ``safety:`` applied to each command (module doc).

    ``robot``: the opened driver (or a wrapper of it); ``command_period_s``: the period motion paths command at
    (the image source's frame period); ``switch``: the enable switch, if any; ``calibration``: the envelope's.
    """

    def __init__(
        self,
        robot: Robot,
        safety: SafetyConfig,
        calibration: SpatialCalibration,
        clock: Clock,
        command_period_s: float,
        switch: EnableSwitch | None = None,
        watchdog_periods: float = WATCHDOG_PERIODS,
    ) -> None:
        if not (command_period_s > 0 and watchdog_periods > 0):
            raise ValueError(f"command period and watchdog periods must be > 0: {command_period_s}, {watchdog_periods}")
        self._robot = robot
        self.safety = safety
        self.switch = switch
        self.clock = clock
        self.command_period_s = float(command_period_s)
        self.max_linear_m_s = safety.max_linear_m_s
        self.max_angular_rad_s = math.radians(safety.max_angular_deg_s)
        self.max_linear_acc_m_s2 = safety.max_linear_acc_m_s2
        self.max_angular_acc_rad_s2 = math.radians(safety.max_angular_acc_deg_s2)
        self.envelope = Envelope(safety, calibration)
        self.watchdog_timeout_s = watchdog_periods * self.command_period_s
        #: times (clock) the watchdog stopped the arm
        self.watchdog_stops: list[float] = []
        self._lock = threading.RLock()
        self._prev = np.zeros(6)  # the last twist sent (zero after a stop)
        self._prev_frame: TwistFrame = "ee"
        self._last_command_t: float | None = None
        self._last_pose: np.ndarray | None = None
        self._last_pose_t = -math.inf
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        if not clock.simulated:
            self._thread = threading.Thread(target=self._watch, name="usrobot-watchdog", daemon=True)
            self._thread.start()

    # -- what a motion path calls ---------------------------------------------------------------------
    @property
    def driver(self) -> Robot:
        """The guarded driver, for its test aids (``command_log``, ``stop_times``); never to command it."""
        return self._robot

    @property
    def control_period_s(self) -> float:
        return self._robot.control_period_s

    @property
    def moving(self) -> bool:
        """Whether the last twist sent was not zero (and no stop came since)."""
        return any(self._prev.tolist())

    def set_reference(self, base_T_ee: np.ndarray, path_from: np.ndarray | None = None) -> None:
        """Centre the sphere and the tilt limit on ``base_T_ee`` (a campaign's start pose).

        With ``path_from``, a transfer from there to ``base_T_ee``: the sphere becomes the capsule around the segment
        between the two probe origins and the tilt is measured from the nearer of the two orientations."""
        with self._lock:
            self.envelope.set_reference(base_T_ee, path_from)

    def set_envelope_calibration(self, calibration: SpatialCalibration) -> None:
        """Check the envelope on the probe origin of ``calibration`` from now on."""
        with self._lock:
            self.envelope.set_calibration(calibration)

    def pose(self) -> np.ndarray:
        """The measured ``base_T_ee``; the envelope of the next command is checked on it."""
        with self._lock:
            self._lazy_watchdog()
            T = self._robot.pose()
            self._last_pose, self._last_pose_t = T, self.clock.now()
            return T

    def check_enabled(self) -> None:
        """Raise ``SwitchReleased`` unless the enable switch (if any) is held."""
        if self.switch is not None:
            self.switch.check()

    def command(self, twist: np.ndarray, frame: TwistFrame = "ee") -> np.ndarray:
        """Send ``twist`` within the limits (module doc) and return the twist sent."""
        tw = checked_twist(twist, frame)
        with self._lock:
            self._lazy_watchdog()
            self.check_enabled()
            tw = self._saturate(tw)
            prev = self._previous_in(frame)
            tw = limit_acceleration(
                tw, prev, self.command_period_s, self.max_linear_acc_m_s2, self.max_angular_acc_rad_s2
            )
            try:
                self.envelope.check(self._pose_for_check())
            except SafetyViolation:
                self.stop()
                raise
            self._robot.send_velocity(tw, frame)
            self._prev, self._prev_frame = tw, frame
            self._last_command_t = self.clock.now()
            return tw

    def stop(self) -> None:
        """Zero velocity now (the next command ramps up from zero). Never raises."""
        with self._lock:
            self._stop_driver()

    def fault(self) -> str | None:
        with self._lock:
            return self._robot.fault()

    def check(self) -> None:
        """Raise ``RobotFault`` if the robot reports a fault."""
        with self._lock:
            self._robot.check()

    def close(self) -> None:
        """End the watchdog thread (the driver itself is closed by its owner)."""
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    # -- internals -------------------------------------------------------------------------------------
    def _saturate(self, tw: np.ndarray) -> np.ndarray:
        """Each part scaled down to its speed limit (in place), as ``servo.control.saturate``.

        A part over its limit by no more than ``SATURATION_RTOL`` is rounding of a saturation upstream (the law's),
        kept as is."""
        for sl, lim in ((slice(0, 3), self.max_linear_m_s), (slice(3, 6), self.max_angular_rad_s)):
            part = tw[sl]
            n = math.sqrt(float(part @ part))
            if n > lim * (1.0 + SATURATION_RTOL):
                part *= lim / n
        return tw

    def _previous_in(self, frame: TwistFrame) -> np.ndarray:
        """The last twist sent, expressed in ``frame`` (both parts rotate with the flange orientation)."""
        if frame == self._prev_frame or not self.moving:
            return self._prev
        R = self._pose_for_check()[:3, :3]
        rot = R.T if frame == "ee" else R  # base -> ee, or ee -> base
        return np.concatenate([rot @ self._prev[:3], rot @ self._prev[3:]])

    def _pose_for_check(self) -> np.ndarray:
        max_age = POSE_MAX_AGE_PERIODS * self.command_period_s
        if self._last_pose is None or self.clock.now() - self._last_pose_t > max_age:
            self._last_pose, self._last_pose_t = self._robot.pose(), self.clock.now()
        if self.envelope.reference is None:
            self.envelope.set_reference(self._last_pose)  # the pose where motion started
        return self._last_pose

    def _stop_driver(self) -> None:
        try:
            self._robot.stop()
        except Exception:  # Robot.stop must not raise; if one does, say so and still forget the motion
            log.exception("robot.stop() raised")
        self._prev = np.zeros(6)

    def _stale(self) -> bool:
        t = self._last_command_t
        return t is not None and self.clock.now() - t > self.watchdog_timeout_s and self.moving

    def _lazy_watchdog(self) -> None:
        """On a simulated clock the watchdog looks at each call (time moves only inside calls)."""
        if self._thread is None and self._stale():
            self._fire()

    def _fire(self) -> None:
        log.warning("watchdog: no new twist for %.3f s: robot stopped", self.watchdog_timeout_s)
        self.watchdog_stops.append(self.clock.now())
        self._stop_driver()

    def _watch(self) -> None:
        """Watchdog thread (wall clock): stop the arm when the command stream stalls while it moves."""
        poll = WATCHDOG_POLL_PERIODS * self.command_period_s
        while not self._closing.wait(poll):
            if not self._stale():
                continue
            if self._lock.acquire(timeout=poll):  # the normal case: between two calls of the motion path
                try:
                    if self._stale():
                        self._fire()
                finally:
                    self._lock.release()
            else:  # a driver call hangs while the arm moves: stop it anyway (Robot.stop is thread-safe)
                self._fire()

