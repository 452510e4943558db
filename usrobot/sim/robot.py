"""``sim`` robot: integrates the commanded end-effector twist on the simulated clock, like a real arm.

Velocity and acceleration are saturated at the arm's own limits, commands may be delayed, and the
measured pose may be noisy. It writes the true pose into the shared world so the images follow it.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from usrobot.interfaces import DriverContext, DriverOptions, Robot, RobotFault, TwistFrame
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

    @field_validator("faults")
    @classmethod
    def _kinds(cls, v: list[FaultSpec]) -> list[FaultSpec]:
        return check_kinds(v, ROBOT_FAULTS, "the sim robot")


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a small rotation vector, cheap closed form (no scipy call in the inner loop)."""
    th = float(np.sqrt(w @ w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)


class SimRobot(Robot):
    """Simulated 6-DOF arm commanded by Cartesian velocity; shares the simulated world with the image source."""

    description = "simulated arm: integrates commanded twists on the simulated clock (latency, limits, noise)"
    Options = SimRobotOptions

    def __init__(self, options: SimRobotOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        world = context.shared.get("world")
        if not isinstance(world, World):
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
        #: every command the arm received: (time sent, twist, frame) — for tests and telemetry
        self.command_log: list[tuple[float, np.ndarray, str]] = []
        self.stop_times: list[float] = []

    def _open(self) -> None:
        self._t = self.clock.now()
        self._t_open = self._t
        self.world.attach_robot(self._sync)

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
        if frame not in ("ee", "base"):
            raise ValueError(f"frame must be 'ee' or 'base', not {frame!r}")
        tw = np.asarray(twist, dtype=float).reshape(6)
        if not np.all(np.isfinite(tw)):
            raise ValueError("twist contains NaN or inf")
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
    def _target_base(self) -> np.ndarray:
        tw, frame = self._cmd
        if frame == "base":
            return tw
        R = self._T[:3, :3]
        return np.concatenate([R @ tw[:3], R @ tw[3:]])

    def _sync(self) -> None:
        """Integrate the motion up to the clock's current time at the control period."""
        t_end = self.clock.now()
        if self._fault is not None and not np.any(self._v_base):
            self._t = t_end
            return
        while self._t < t_end - 1e-12:
            while self._queue and self._queue[0][0] <= self._t + 1e-12:
                _, tw, fr = self._queue.pop(0)
                self._cmd = (tw, fr)
            dt = min(self._dt, t_end - self._t)
            target = self._target_base() if self._fault is None else np.zeros(6)
            v = self._v_base
            for k, sl in enumerate((slice(0, 3), slice(3, 6))):
                tgt = target[sl]
                n = float(np.sqrt(tgt @ tgt))
                if n > self._vmax[k]:
                    tgt = tgt * (self._vmax[k] / n)
                dv = tgt - v[sl]
                nd = float(np.sqrt(dv @ dv))
                step = self._amax[k] * dt
                v[sl] = tgt if nd <= step else v[sl] + dv * (step / nd)
            if np.any(v):
                self._T[:3, 3] += v[:3] * dt
                self._T[:3, :3] = _rodrigues(v[3:] * dt) @ self._T[:3, :3]
            self._t += dt
            # once the velocity has reached a constant command and nothing is queued, jump to the end
            if (
                not self._queue
                and np.allclose(v, target, atol=1e-15)
                and not np.any(v[3:])
                and self._t < t_end
            ):
                self._T[:3, 3] += v[:3] * (t_end - self._t)
                self._t = t_end
        self.world.set_true_pose(self._T)
