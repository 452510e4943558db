"""Probe trajectories for sweeps and the guarded loop that drives them, frame by frame.

Two users: ``usrobot sweep`` (the ``sweep:`` block: a linear scan, a tilt (fan) sweep, the paper's sec. V.C
motion) and the campaign's validation sweep (``campaign.validation``: the V.C motion over the string). A
trajectory is a twist of the probe (image-plane) frame as a function of the time since the sweep started;
``run_motion`` sends it through the safety guard once per frame, reads the pose after each grab and hands
each frame over with the flange pose at the frame's content time (its stamp plus the image source's
``time_offset_s``, interpolated between the pose readings around it, see ``usrobot.frames.PoseHistory``), and
stops the arm on every way out.

This module reads no config file and opens no device: ``usrobot.config`` imports its models.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from usrobot import geometry as geo
from usrobot.frames import POSE_HISTORY as POSE_HISTORY  # re-exported: where the pose interpolation was
from usrobot.frames import FrameReader
from usrobot.frames import PoseHistory as PoseHistory
from usrobot.frames import interpolate_pose as interpolate_pose
from usrobot.interfaces import Frame, RobotFault
from usrobot.spatial import PixelRC, SpatialCalibration

if TYPE_CHECKING:
    from usrobot.runtime import Devices

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
Vec3 = tuple[float, float, float]


class StringMotion(BaseModel):
    """The paper's sec. V.C motion (keys shared by ``campaign.validation`` and ``sweep:``).

    Constant speed along the probe's z (the image normal), sinusoidal lateral translations and rotations about all
    three axes."""

    model_config = _STRICT
    duration_s: float = Field(default=16.0, gt=0, le=600)
    forward_speed_m_s: float = Field(default=0.002, gt=0, le=0.05)
    lateral_amplitude_m: float = Field(default=0.003, ge=0, le=0.05)
    rotation_amplitude_deg: float = Field(default=4.0, ge=0, le=30)
    period_s: float = Field(default=8.0, gt=0, le=600)

    def twist_probe(self, t: float) -> np.ndarray:
        """Probe-frame twist ``(v, w)`` at ``t`` s into the sweep."""
        w = 2 * math.pi / self.period_s
        amp_rot = math.radians(self.rotation_amplitude_deg)
        c = math.cos(w * t)
        return np.array(
            [
                self.lateral_amplitude_m * w * c,
                self.lateral_amplitude_m * w * math.cos(w * t + 1.0),
                self.forward_speed_m_s,
                amp_rot * w * c,
                amp_rot * w * math.cos(w * t + 2.0),
                amp_rot * w * math.cos(w * t + 0.5),
            ]
        )


@dataclass(frozen=True)
class Trajectory:
    """What ``run_motion`` drives: a probe-frame twist (at the probe origin) over ``duration_s``.

    ``lead_in``, if any, is driven first without recording (a tilt sweep tilting to its first angle)."""

    duration_s: float
    twist_probe: Callable[[float], np.ndarray]
    description: str
    lead_in: Trajectory | None = None


def trapezoid(t: float, duration_s: float, ramp_s: float) -> float:
    """Speed profile in [0, 1]: up over ``ramp_s``, flat, down over the last ``ramp_s``.

    1 throughout when ``ramp_s`` is 0. Its integral over ``duration_s`` is ``duration_s - ramp_s``."""
    if not 0.0 <= t <= duration_s:
        return 0.0
    if ramp_s <= 0.0:
        return 1.0
    return min(1.0, t / ramp_s, (duration_s - t) / ramp_s)


class _SweepBase(BaseModel):
    model_config = _STRICT
    start_offset_m: Vec3 = Field(
        default=(0.0, 0.0, 0.0),
        description="base-frame offset of the sweep's start from where the probe is when the command starts",
    )


class LinearSweep(_SweepBase):
    """A straight scan of ``length_m`` at ``speed_m_s`` along ``direction_probe``, ramped over ``ramp_s``.

    ``direction_probe`` is in the probe frame; default z, the image plane's normal (the elevation direction)."""

    kind: Literal["linear"]
    length_m: float = Field(gt=0, le=0.5)
    speed_m_s: float = Field(gt=0, le=0.5)
    direction_probe: Vec3 = (0.0, 0.0, 1.0)
    ramp_s: float = Field(default=0.5, ge=0, le=30)

    @field_validator("direction_probe")
    @classmethod
    def _nonzero(cls, v: Vec3) -> Vec3:
        if math.hypot(*v) < 1e-9:
            raise ValueError("direction_probe must be a non-zero vector")
        return v

    def trajectory(self, calib: SpatialCalibration, center_rc: tuple[float, float]) -> Trajectory:
        d = np.asarray(self.direction_probe, float) / math.hypot(*self.direction_probe)
        ramp = min(self.ramp_s, self.length_m / self.speed_m_s)
        duration = self.length_m / self.speed_m_s + ramp

        def twist(t: float) -> np.ndarray:
            return np.concatenate([d * (self.speed_m_s * trapezoid(t, duration, ramp)), np.zeros(3)])

        text = f"linear scan of {self.length_m * 1e3:g} mm at {self.speed_m_s * 1e3:g} mm/s along {d.round(3).tolist()}"
        return Trajectory(duration, twist, text)


class TiltSweep(_SweepBase):
    """A fan sweep: the probe rotates about its lateral axis through a pivot pixel.

    The axis is y (along the image columns), through the pivot pixel (default: the first row of the centre column,
    where the transducer meets the skin), from ``from_deg`` to ``to_deg`` (relative to where it starts; it tilts to
    ``from_deg`` first, unrecorded) at ``speed_deg_s``, ramped over ``ramp_s``."""

    kind: Literal["tilt"]
    from_deg: float = Field(default=-10.0, ge=-60, le=60)
    to_deg: float = Field(default=10.0, ge=-60, le=60)
    speed_deg_s: float = Field(default=2.0, gt=0, le=90)
    pivot_px: PixelRC | None = None
    ramp_s: float = Field(default=0.5, ge=0, le=30)

    @model_validator(mode="after")
    def _range(self) -> TiltSweep:
        if self.from_deg == self.to_deg:
            raise ValueError("from_deg and to_deg must differ")
        return self

    def trajectory(self, calib: SpatialCalibration, center_rc: tuple[float, float]) -> Trajectory:
        pivot_rc = (0.0, center_rc[1]) if self.pivot_px is None else (self.pivot_px.row, self.pivot_px.col)
        xy = calib.pixels_to_probe(np.array([pivot_rc]), np.asarray(center_rc))[0]
        pivot = np.array([xy[0], xy[1], 0.0])
        where = f"about the lateral axis through pixel ({pivot_rc[0]:g}, {pivot_rc[1]:g})"
        main = self._about(pivot, self.from_deg, self.to_deg, f"tilt sweep {self.from_deg:g} -> {self.to_deg:g} "
                           f"deg at {self.speed_deg_s:g} deg/s {where}")
        if not self.from_deg:
            return main
        lead = self._about(pivot, 0.0, self.from_deg, f"tilt to {self.from_deg:g} deg {where}")
        return Trajectory(main.duration_s, main.twist_probe, main.description, lead)

    def _about(self, pivot: np.ndarray, a_deg: float, b_deg: float, text: str) -> Trajectory:
        """From ``a_deg`` to ``b_deg`` about the probe's y axis through ``pivot`` (probe frame, m)."""
        span = math.radians(b_deg - a_deg)
        speed = math.radians(self.speed_deg_s)
        ramp = min(self.ramp_s, abs(span) / speed)
        duration = abs(span) / speed + ramp
        axis = np.array([0.0, math.copysign(1.0, span), 0.0])

        def twist(t: float) -> np.ndarray:
            w = axis * (speed * trapezoid(t, duration, ramp))
            return np.concatenate([np.cross(w, -pivot), w])  # the pivot stays still: v(origin) = w x (0 - p)

        return Trajectory(duration, twist, text)


class StringSweep(_SweepBase, StringMotion):
    """The paper's sec. V.C motion (the campaign's validation sweep) as a recorded sweep."""

    kind: Literal["validation"]

    def trajectory(self, calib: SpatialCalibration, center_rc: tuple[float, float]) -> Trajectory:
        text = (f"sec. V.C sweep for {self.duration_s:g} s: {self.forward_speed_m_s * 1e3:g} mm/s forward, "
                f"+-{self.lateral_amplitude_m * 1e3:g} mm, +-{self.rotation_amplitude_deg:g} deg every "
                f"{self.period_s:g} s")
        return Trajectory(self.duration_s, self.twist_probe, text)


#: The ``sweep:`` block: one of the trajectories, chosen by ``kind``.
SweepConfig = Annotated[LinearSweep | TiltSweep | StringSweep, Field(discriminator="kind")]


@dataclass
class MotionStats:
    """What ``run_motion`` did: frames handed over, frames dropped as stale, when it started and ended."""

    frames: int = 0
    stale_frames: int = 0
    start_s: float = math.nan
    end_s: float = math.nan


def run_motion(
    dev: Devices,
    trajectory: Trajectory,
    ee_T_probe: np.ndarray,
    on_frame: Callable[[Frame, np.ndarray], None],
    stats: MotionStats | None = None,
) -> MotionStats:
    """Drive ``trajectory`` (probe frame on ``ee_T_probe``) through the guard, one twist per frame.

    From now for its duration; ``on_frame(frame, base_T_ee at the frame's content time)`` for every frame captured
    since the start (a frame stamped more than one period before it, left in a source's queue, is dropped and counted).
    The arm is stopped on every way out; ``stats`` (given or new) is filled as the sweep goes."""
    robot, clock = dev.robot, dev.clock
    W = geo.twist_transform(ee_T_probe)
    frames = FrameReader(dev, track_poses=True)
    period = dev.source.frame_period_s
    st = stats if stats is not None else MotionStats()
    t0 = st.start_s = clock.now()
    try:
        while clock.now() - t0 < trajectory.duration_s:
            robot.check_enabled()
            frame = frames.read()
            if frame.stamp_s < t0 - period:
                st.stale_frames += 1
                continue
            on_frame(frame, frames.pose(frame))
            st.frames += 1
            robot.command(W @ trajectory.twist_probe(clock.now() - t0), "ee")  # saturated and ramped by the guard
    finally:
        robot.stop()
        st.end_s = clock.now()
    return st


# -- to a pose ---------------------------------------------------------------------------------------------
#: ``move_to`` is there when the flange is this close to the target (m, deg)
MOVE_TOLERANCE_M = 5e-5
MOVE_TOLERANCE_DEG = 0.02
#: ``move_to``'s proportional gain (1/s) on the position and orientation errors
MOVE_GAIN_PER_S = 2.0


@dataclass(frozen=True)
class MoveLaw:
    """How a guarded move goes.

    Its proportional gain (1/s) on the position and orientation errors, when it is there (``tolerance_rad`` None:
    the position alone counts) and how long it may take."""

    gain_per_s: float
    tolerance_m: float
    tolerance_rad: float | None
    timeout_s: float


#: ``move_to``'s law: position and orientation, 30 s at most
MOVE_TO = MoveLaw(MOVE_GAIN_PER_S, MOVE_TOLERANCE_M, math.radians(MOVE_TOLERANCE_DEG), 30.0)


def guarded_move(
    dev: Devices,
    target_base_T_ee: np.ndarray | Callable[[], np.ndarray],
    law: MoveLaw,
    frames: FrameReader | None = None,
    transfer: bool = True,
    on_frame: Callable[[Frame], bool] | None = None,
) -> bool:
    """Closed-loop Cartesian move of the flange to a pose through the safety guard; False when not there in time.

    One command per frame period, within the law's timeout; the guard ramps and saturates the twists and checks
    the envelope. ``frames``: each step waits for a frame (a lost one skips the step; the reader stops the arm),
    else for the clock. ``transfer``: the move is declared to the guard (the envelope around the segment from here
    to the target, then the target as its reference); without it the envelope stays the one in force. The arm is
    stopped on every way out.

    For a move that goes on while what its frames show comes in: ``on_frame`` gets every frame read, before the step
    that uses it, and ends the move there when it returns True (False returned); the target may be a function,
    asked at every step (a goal refined on the way; a transfer declares the last one).
    """
    robot, clock = dev.robot, dev.clock
    period = dev.source.frame_period_s
    t_end = clock.now() + law.timeout_s
    declared = not transfer
    goal = target_base_T_ee if callable(target_base_T_ee) else None
    target = goal() if goal is not None else target_base_T_ee
    try:
        while True:
            if frames is not None:
                frame = frames.grab()
                if frame is None:
                    continue
                if on_frame is not None and on_frame(frame):
                    return False
            T = robot.pose()
            if goal is not None:
                target = goal()
            if not declared:  # the transfer's envelope: around the segment from here to the target
                robot.set_reference(target, path_from=T)
                declared = True
            dp = target[:3, 3] - T[:3, 3]
            dw = geo.theta_u(target[:3, :3] @ T[:3, :3].T)
            if float(np.linalg.norm(dp)) < law.tolerance_m and (
                law.tolerance_rad is None or float(np.linalg.norm(dw)) < law.tolerance_rad
            ):
                return True
            if clock.now() > t_end:
                return False
            robot.command(np.concatenate([dp, dw]) * law.gain_per_s, "base")  # saturated, ramped by the guard
            if frames is None:
                clock.sleep(period)
    finally:
        robot.stop()
        if transfer:
            robot.set_reference(target)


def move_to(dev: Devices, target_base_T_ee: np.ndarray, timeout_s: float = MOVE_TO.timeout_s) -> None:
    """``guarded_move`` of the flange to a pose as a declared transfer, at the clock's frame rate.

    Raises ``RobotFault`` when not there within ``timeout_s``."""
    law = MOVE_TO if timeout_s == MOVE_TO.timeout_s else replace(MOVE_TO, timeout_s=timeout_s)
    if not guarded_move(dev, target_base_T_ee, law):
        raise RobotFault(f"move to the start pose did not finish within {timeout_s:g} s")


# -- before anything moves ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannedPath:
    """The nominal motion of a trajectory (the guard's ramps aside), in the flange frame of the sweep's start."""

    peak_linear_m_s: float  #: flange origin speed
    peak_angular_rad_s: float
    max_distance_m: float  #: of the envelope's probe origin from where it starts
    max_tilt_rad: float  #: from the start orientation
    end_ee0_T_ee: np.ndarray  #: where the flange ends, in the start flange frame


def plan_path(trajectory: Trajectory, ee_T_probe: np.ndarray, envelope_ee_T_probe: np.ndarray,
              steps: int = 400) -> PlannedPath:
    """Integrate the trajectory's twist from the identity: its speeds, and how far the probe goes.

    Lead-in first; flange frame; midpoint rule. How far the envelope's probe origin (``envelope_ee_T_probe``:
    ``probe.initial_calibration``) and orientation go from the start."""
    W = geo.twist_transform(ee_T_probe)
    origin0 = envelope_ee_T_probe[:3, 3]
    T = np.eye(4)
    lin = ang = dist = tilt = 0.0
    for part in (trajectory.lead_in, trajectory):
        if part is None:
            continue
        dt = part.duration_s / steps
        for k in range(2 * steps + 1):  # the twist at every half step: peaks there, motion at the midpoints
            tw = W @ part.twist_probe(0.5 * k * dt)
            lin = max(lin, float(np.linalg.norm(tw[:3])))
            ang = max(ang, float(np.linalg.norm(tw[3:])))
            if k % 2:
                T = geo.integrate_body_twist(T, tw, dt)
                dist = max(dist, float(np.linalg.norm((T @ envelope_ee_T_probe)[:3, 3] - origin0)))
                tilt = max(tilt, float(np.linalg.norm(geo.theta_u_fast(T[:3, :3]))))
    return PlannedPath(lin, ang, dist, tilt, T)
