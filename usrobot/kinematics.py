"""Serial-arm kinematics from a standard DH table.

Forward kinematics, geometric Jacobian, and the damped-least-squares resolution of an end-effector twist into
joint velocities with joint limits enforced.

Hardware-free; used by joint-space robot drivers (``canopen402``) and their simulated drives.
Standard (distal) DH: ``i-1_T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from usrobot.interfaces import TwistFrame


@dataclass(frozen=True)
class DHLink:
    """One row of a standard DH table (m, rad); the joint is revolute about the z axis of the previous frame."""

    a_m: float
    d_m: float
    alpha_rad: float
    theta_offset_rad: float = 0.0

    def transform(self, q_rad: float) -> np.ndarray:
        """``i-1_T_i`` for joint angle ``q_rad``."""
        th = q_rad + self.theta_offset_rad
        ct, st = math.cos(th), math.sin(th)
        ca, sa = math.cos(self.alpha_rad), math.sin(self.alpha_rad)
        return np.array(  # from a flat tuple: a third of the cost of nested lists (run 250 times a second x 6)
            (ct, -st * ca, st * sa, self.a_m * ct, st, ct * ca, -ct * sa, self.a_m * st, 0.0, sa, ca, self.d_m,
             0.0, 0.0, 0.0, 1.0)
        ).reshape(4, 4)  # fmt: skip


#: Universal Robots UR5e, standard DH (Universal Robots' published DH parameters).
UR5E_DH: tuple[DHLink, ...] = (
    DHLink(0.0, 0.1625, math.pi / 2),
    DHLink(-0.425, 0.0, 0.0),
    DHLink(-0.3922, 0.0, 0.0),
    DHLink(0.0, 0.1333, math.pi / 2),
    DHLink(0.0, 0.0997, -math.pi / 2),
    DHLink(0.0, 0.0996, 0.0),
)


class ArmKinematics:
    """Forward kinematics and geometric Jacobian of a revolute serial arm.

    ``base_T_robot`` places the DH base frame in the run's base frame; ``flange_T_ee`` is the end-effector
    frame in the last DH frame (identity: the flange).
    """

    def __init__(
        self,
        links: Sequence[DHLink],
        base_T_robot: np.ndarray | None = None,
        flange_T_ee: np.ndarray | None = None,
    ) -> None:
        if not links:
            raise ValueError("a DH table needs at least one link")
        self.links = tuple(links)
        self.base_T_robot = np.eye(4) if base_T_robot is None else np.asarray(base_T_robot, dtype=float)
        self.flange_T_ee = np.eye(4) if flange_T_ee is None else np.asarray(flange_T_ee, dtype=float)

    @property
    def n_joints(self) -> int:
        return len(self.links)

    def _q(self, q_rad: np.ndarray) -> np.ndarray:
        q = np.asarray(q_rad, dtype=float).reshape(-1)
        if q.size != self.n_joints:
            raise ValueError(f"expected {self.n_joints} joint angles, got {q.size}")
        return q

    def link_frames(self, q_rad: np.ndarray) -> np.ndarray:
        """(n+1, 4, 4): ``base_T_i`` for i = 0 (DH base) .. n (flange)."""
        q = self._q(q_rad)
        out = np.empty((self.n_joints + 1, 4, 4))
        out[0] = self.base_T_robot
        for i, (link, qi) in enumerate(zip(self.links, q, strict=True)):
            out[i + 1] = out[i] @ link.transform(qi)
        return out

    def forward(self, q_rad: np.ndarray) -> np.ndarray:
        """``base_T_ee`` at joint angles ``q_rad``."""
        return self.link_frames(q_rad)[-1] @ self.flange_T_ee

    def jacobian(self, q_rad: np.ndarray, frame: TwistFrame = "base") -> np.ndarray:
        """(6, n) geometric Jacobian: joint velocities -> (velocity of the ee origin, angular velocity).

        ``frame="base"``: both expressed in the base frame; ``"ee"``: both expressed in the ee frame.
        """
        if frame not in ("base", "ee"):
            raise ValueError(f"frame must be 'ee' or 'base', not {frame!r}")
        frames = self.link_frames(q_rad)
        base_T_ee = frames[-1] @ self.flange_T_ee
        z = frames[:-1, :3, 2]
        d = base_T_ee[:3, 3] - frames[:-1, :3, 3]
        J = np.empty((6, self.n_joints))
        # z x d written out: np.cross's own formula, without its overhead on small arrays
        J[0] = z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1]
        J[1] = z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2]
        J[2] = z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]
        J[3:] = z.T
        if frame == "ee":
            Rt = base_T_ee[:3, :3].T
            J[:3], J[3:] = Rt @ J[:3], Rt @ J[3:]
        return J


def counts_per_rad(counts_per_rev: float, gear_ratio: float, direction: int) -> float:
    """Signed encoder counts per joint radian (encoder on the motor, ``gear_ratio`` motor turns per joint turn)."""
    return direction * counts_per_rev * gear_ratio / (2.0 * math.pi)


def dls_solve(J: np.ndarray, x: np.ndarray, damping: float, threshold: float) -> np.ndarray:
    """Damped least squares ``J^T (J J^T + l^2 I)^-1 x`` with damping only near singularities.

    ``l^2 = damping^2 (1 - (s_min / threshold)^2)`` when the smallest singular value ``s_min`` is below
    ``threshold``, else 0 (exact pseudo-inverse away from singularities).
    """
    if J.shape[1] == 0:
        return np.zeros(0)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s_min = float(s[-1])
    lam2 = damping**2 * (1.0 - (s_min / threshold) ** 2) if s_min < threshold else 0.0
    denom = s**2 + lam2
    gain = np.divide(s, denom, out=np.zeros_like(s), where=denom > 1e-24)
    return Vt.T @ (gain * (U.T @ x))


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position range (rad) and speed limit (rad/s)."""

    min_rad: np.ndarray
    max_rad: np.ndarray
    max_velocity_rad_s: np.ndarray


@dataclass(frozen=True)
class JointVelocityCommand:
    """Joint velocities solving a twist, with how they were limited.

    The uniform factor that kept them within speed limits (<= 1), and the joints held at zero because they would
    have passed a position limit."""

    qd_rad_s: np.ndarray
    scale: float
    blocked: np.ndarray


def twist_to_joint_velocities(
    kin: ArmKinematics,
    q_rad: np.ndarray,
    twist: np.ndarray,
    frame: TwistFrame,
    limits: JointLimits,
    dt_s: float,
    damping: float = 0.05,
    damping_threshold: float = 0.05,
) -> JointVelocityCommand:
    """Joint velocities realising ``twist`` (DLS), with position and speed limits enforced.

    A joint that would leave its range within ``dt_s`` while moving outwards is held at zero and the twist
    is re-solved with the others; then all velocities are scaled by one factor so each is within its
    speed limit (the direction of motion is kept, only slower).
    """
    q = kin._q(q_rad)
    x = np.asarray(twist, dtype=float).reshape(6)
    J = kin.jacobian(q, frame)
    n = kin.n_joints
    free = np.ones(n, dtype=bool)
    qd = np.zeros(n)
    for _ in range(n + 1):  # each pass blocks at least one more joint or ends
        qd = np.zeros(n)
        qd[free] = dls_solve(J[:, free], x, damping, damping_threshold)
        nxt = q + qd * dt_s
        out = free & (((nxt > limits.max_rad) & (qd > 0)) | ((nxt < limits.min_rad) & (qd < 0)))
        if not out.any():
            break
        free &= ~out
    speed = np.abs(qd)
    ratio = np.where(speed > 0, limits.max_velocity_rad_s / np.maximum(speed, 1e-300), np.inf)
    scale = float(min(1.0, ratio.min()))
    return JointVelocityCommand(qd * scale, scale, ~free)


def check_arm(dh: Sequence[object], node_ids: Sequence[int]) -> None:
    """An arm's description as the CANopen driver and the simulated drives take it, checked.

    One DH row per joint, distinct node ids (ValueError naming what is wrong, for the options' validators)."""
    n = len(node_ids)
    if len(dh) != n:
        raise ValueError(f"dh has {len(dh)} rows but there are {n} joints")
    if len(set(node_ids)) != n:
        raise ValueError(f"joint node ids must be distinct (got {node_ids})")
