"""``sim`` robot: integrates the commanded end-effector twist on the simulated clock, like a real arm.

Velocity and acceleration are saturated at the arm's own limits, commands may be delayed, and the
measured pose may be noisy. It writes the true pose into the shared world so the images follow it.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from pydantic import Field, field_validator

from usrobot.interfaces import DriverContext, DriverOptions, Robot, RobotFault, TwistFrame, checked_twist
from usrobot.sim.faults import ROBOT_FAULTS, FaultSpec, active_faults, check_kinds
from usrobot.sim.world import World


class SimRobotOptions(DriverOptions):
    """Options of the simulated arm."""

    control_rate_hz: float = Field(default=500.0, gt=0, le=10000)
    max_linear_m_s: float = Field(default=0.25, gt=0)
    max_angular_deg_s: float = Field(default=90.0, gt=0)
    max_linear_acc_m_s2: float = Field(default=1.0, gt=0)
    max_angular_acc_deg_s2: float = Field(default=360.0, gt=0)
    latency_s: float = Field(default=0.008, ge=0, le=1.0)
    pose_noise_m: float = Field(default=0.0, ge=0)
    pose_noise_deg: float = Field(default=0.0, ge=0)
    seed: int = 7
    faults: list[FaultSpec] = Field(default_factory=list)
    command_log_len: int | None = Field(
        default=None, ge=1, description="keep only the latest N commands in command_log (null: all of them)"
    )

    @field_validator("faults")
    @classmethod
    def _kinds(cls, v: list[FaultSpec]) -> list[FaultSpec]:
        return check_kinds(v, ROBOT_FAULTS, "the sim robot")


_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def _rotation(x: float, y: float, z: float) -> tuple[float, ...]:
    """Rotation matrix (9 floats, row-major) of the rotation vector ``(x, y, z)``: Rodrigues in scalar math."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-12:
        return _IDENTITY
    x, y, z = x / th, y / th, z / th
    s, c = math.sin(th), 1.0 - math.cos(th)  # R = I + s K + c K^2, K = [k]x
    return (
        1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y,
        c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x,
        c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y),
    )  # fmt: skip


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a small rotation vector, cheap closed form (no scipy call)."""
    return np.array(_rotation(float(w[0]), float(w[1]), float(w[2]))).reshape(3, 3)


def _mat_mul(a: tuple[float, ...] | list[float], b: tuple[float, ...] | list[float]) -> list[float]:
    """``a @ b`` for 3x3 matrices held as 9 row-major floats."""
    return [a[i] * b[j] + a[i + 1] * b[j + 3] + a[i + 2] * b[j + 6] for i in (0, 3, 6) for j in (0, 1, 2)]


def _mat_vec(a: list[float], x: list[float]) -> list[float]:
    """``a @ x`` for a 3x3 matrix held as 9 row-major floats."""
    return [a[i] * x[0] + a[i + 1] * x[1] + a[i + 2] * x[2] for i in (0, 3, 6)]


def _limit(target: list[float], v: list[float], vmax: float, step: float) -> list[float]:
    """One control period of a 3-vector: ``target`` clipped to norm ``vmax``, reached from ``v`` by at most ``step``.

    ``step`` is the acceleration limit times the period."""
    n = math.sqrt(target[0] * target[0] + target[1] * target[1] + target[2] * target[2])
    if n > vmax:
        target = [t * (vmax / n) for t in target]
    d = [t - u for t, u in zip(target, v, strict=True)]
    nd = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if nd <= step:
        return target
    return [u + e * (step / nd) for u, e in zip(v, d, strict=True)]


class SimRobot(Robot):
    """Simulated 6-DOF arm commanded by Cartesian velocity; shares the simulated world with the image source."""

    description = "simulated arm: integrates commanded twists on the simulated clock (latency, limits, noise)"
    Options = SimRobotOptions
    requires_world = "sim"

    def __init__(self, options: SimRobotOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        world = context.service(World)
        if world is None:
            raise RobotFault("sim robot: the config has no simulated world (add a 'sim:' block)")
        self.world: World = world
        self.clock = context.clock
        o = options
        self._dt = 1.0 / o.control_rate_hz
        self._vmax = np.array([o.max_linear_m_s, np.deg2rad(o.max_angular_deg_s)])
        self._amax = np.array([o.max_linear_acc_m_s2, np.deg2rad(o.max_angular_acc_deg_s2)])
        self._rng = np.random.default_rng(o.seed)
        self._T = world.true_base_T_ee().copy()
        self._v_base = np.zeros(6)  # current twist of the flange (v of its origin, w), base frame
        self._queue: list[tuple[float, np.ndarray, str]] = []  # (time applied, twist, frame)
        self._cmd: tuple[np.ndarray, str] = (np.zeros(6), "base")
        self._t = self.clock.now()
        self._t_open = self._t
        self._fault: str | None = None
        self._last_pose: np.ndarray | None = None
        #: every command the arm received (the latest ``command_log_len``): (time sent, twist, frame), for tests
        self.command_log: deque[tuple[float, np.ndarray, str]] = deque(maxlen=o.command_log_len)
        self.stop_times: list[float] = []

    def _open(self) -> None:
        self._t = self.clock.now()
        self._t_open = self._t
        self.world.attach_robot(self._sync)
        self.world.record_pose(self._t, self._T)

    def _close(self) -> None:
        self.stop()
        self._sync()

    @property
    def control_period_s(self) -> float:
        return self._dt

    def _faults_now(self) -> set[str]:
        return active_faults(self.options.faults, self.clock.now() - self._t_open)

    def fault(self) -> str | None:
        f = self._faults_now()
        if "disconnect" in f:
            self._fault = self._fault or "sim robot: connection lost (injected disconnect)"
        if "protective_stop" in f:
            self._fault = self._fault or "sim robot: protective stop (injected)"
        return self._fault

    def _raise_if(self, call: str) -> None:
        f = self._faults_now()
        if "exception" in f:
            raise RuntimeError(f"sim robot: injected exception in {call}()")
        msg = self.fault()
        if msg:
            raise RobotFault(msg)

    def pose(self) -> np.ndarray:
        self._raise_if("pose")
        self._sync()
        if "pose_dropout" in self._faults_now():
            raise RobotFault("sim robot: pose measurement dropout (injected)")
        T = self._T.copy()
        o = self.options
        if o.pose_noise_m > 0 or o.pose_noise_deg > 0:
            T[:3, 3] += self._rng.normal(0.0, o.pose_noise_m, 3)
            T[:3, :3] = _rodrigues(self._rng.normal(0.0, np.deg2rad(o.pose_noise_deg), 3)) @ T[:3, :3]
        return T

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        tw = checked_twist(twist, frame)
        self._raise_if("send_velocity")
        self._sync()
        now = self.clock.now()
        latency = self.options.latency_s
        for f in self.options.faults:
            if f.kind == "latency_spike" and f.active(now - self._t_open):
                latency += f.magnitude or 0.2
        self.command_log.append((now, tw.copy(), frame))
        self._queue.append((now + latency, tw.copy(), frame))

    def stop(self) -> None:
        """Zero velocity, applied at once (the arm's own stop does not wait behind queued commands)."""
        now = self.clock.now()
        try:
            self._sync()
        finally:
            self._queue.clear()
            self._cmd = (np.zeros(6), "base")
            self.command_log.append((now, np.zeros(6), "base"))
            self.stop_times.append(now)

    # -- physics --------------------------------------------------------------------------------------
    def _sync(self) -> None:
        """Integrate the motion up to the clock's current time at the control period (scalar math per step)."""
        t_end = self.clock.now()
        if self._fault is not None and not np.any(self._v_base):
            self._t = t_end
            return
        if self._t < t_end - 1e-12:
            self._integrate(t_end)
        self.world.set_true_pose(self._T)

    def _record(self, p: list[float], R: list[float]) -> None:
        """The true pose at the current step into the world's kept trajectory (for a late scanner)."""
        T = np.eye(4)
        T[:3, :3] = np.reshape(R, (3, 3))
        T[:3, 3] = p
        self.world.record_pose(self._t, T)

    def _integrate(self, t_end: float) -> None:
        """Step the arm at the control period up to ``t_end``.

        Commanded twist (base frame), velocity and acceleration limits, then the pose; in plain floats, written back to
        the arrays at the end."""
        R = self._T[:3, :3].ravel().tolist()
        p = self._T[:3, 3].tolist()
        v = self._v_base.tolist()
        (vmax_lin, vmax_ang), (amax_lin, amax_ang) = self._vmax.tolist(), self._amax.tolist()
        tw, in_ee = self._cmd[0].tolist(), self._cmd[1] == "ee"
        record = self._record if self.world.keeps_trajectory else None
        while self._t < t_end - 1e-12:
            while self._queue and self._queue[0][0] <= self._t + 1e-12:
                self._cmd = self._queue.pop(0)[1:]
                tw, in_ee = self._cmd[0].tolist(), self._cmd[1] == "ee"
            dt = min(self._dt, t_end - self._t)
            if self._fault is not None:
                target = [0.0] * 6
            elif in_ee:
                target = _mat_vec(R, tw[:3]) + _mat_vec(R, tw[3:])
            else:
                target = tw
            v = _limit(target[:3], v[:3], vmax_lin, amax_lin * dt) + _limit(target[3:], v[3:], vmax_ang, amax_ang * dt)
            if any(v):
                p = [p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt]
                R = _mat_mul(_rotation(v[3] * dt, v[4] * dt, v[5] * dt), R)
            self._t += dt
            if record is not None:
                record(p, R)
            # once the velocity has reached a constant command and nothing is queued, jump to the end
            # (np.allclose(v, target, atol=1e-15): |v - t| <= 1e-15 + 1e-5 |t|)
            if (
                not self._queue
                and not any(v[3:])
                and all(abs(a - b) <= 1e-15 + 1e-5 * abs(b) for a, b in zip(v, target, strict=True))
                and self._t < t_end
            ):
                rest = t_end - self._t
                p = [p[0] + v[0] * rest, p[1] + v[1] * rest, p[2] + v[2] * rest]
                self._t = t_end
                if record is not None:
                    record(p, R)
        self._T[:3, :3] = np.reshape(R, (3, 3))
        self._T[:3, 3] = p
        self._v_base[:] = v
