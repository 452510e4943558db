"""DH forward kinematics, geometric Jacobian and damped-least-squares joint velocities (usrobot.kinematics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot import kinematics as km

UR = km.ArmKinematics(km.UR5E_DH)
#: a well-conditioned UR5e configuration, flange z along base +z (the canopen402 sim start, see docs)
Q_GOOD = np.deg2rad([26.381, -131.167, -125.762, 166.929, 90.0, 63.619])


def _poe_ur5e(q: np.ndarray) -> np.ndarray:
    """UR5e by product of exponentials (Lynch & Park, Modern Robotics, ex. 4.5, with UR5e lengths).

    That book's base frame is the DH base turned by 180 deg about z, hence the leading Rz(pi)."""
    W1, W2, L1, L2, H1, H2 = 0.1333, 0.0996, 0.425, 0.3922, 0.1625, 0.0997
    M = np.array([[-1, 0, 0, L1 + L2], [0, 0, 1, W1 + W2], [0, 1, 0, H1 - H2], [0, 0, 0, 1.0]])
    screws = [
        (0, 0, 1, 0, 0, 0),
        (0, 1, 0, -H1, 0, 0),
        (0, 1, 0, -H1, 0, L1),
        (0, 1, 0, -H1, 0, L1 + L2),
        (0, 0, -1, -W1, L1 + L2, 0),
        (0, 1, 0, H2 - H1, 0, L1 + L2),
    ]
    T = geo.make_T(geo.euler_xyz_to_matrix([0.0, 0.0, math.pi]), [0, 0, 0])
    for s, qi in zip(screws, q, strict=True):
        w, v = np.array(s[:3], float), np.array(s[3:], float)
        T = T @ geo.se3_exp(np.concatenate([v, w]) * qi)
    return T @ M


def test_fk_matches_independent_product_of_exponentials() -> None:
    rng = np.random.default_rng(3)
    for q in rng.uniform(-math.pi, math.pi, (20, 6)):
        np.testing.assert_allclose(UR.forward(q), _poe_ur5e(q), atol=1e-12)
    # the zero configuration of a UR5e: arm stretched along -x of the base
    np.testing.assert_allclose(UR.forward(np.zeros(6))[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-9)


def test_fk_with_base_and_tool_transforms() -> None:
    base_T_robot = geo.make_T(geo.euler_xyz_to_matrix([0.1, -0.2, 0.3]), [0.5, -0.1, 0.8])
    flange_T_ee = geo.make_T(geo.euler_xyz_to_matrix([0.0, 0.4, 0.0]), [0.0, 0.02, 0.1])
    kin = km.ArmKinematics(km.UR5E_DH, base_T_robot, flange_T_ee)
    np.testing.assert_allclose(kin.forward(Q_GOOD), base_T_robot @ UR.forward(Q_GOOD) @ flange_T_ee, atol=1e-12)


@pytest.mark.parametrize("frame", ["base", "ee"])
def test_jacobian_matches_finite_differences(frame: str) -> None:
    base_T_robot = geo.make_T(geo.euler_xyz_to_matrix([0.2, 0.1, -0.5]), [0.1, 0.2, 0.0])
    flange_T_ee = geo.make_T(geo.euler_xyz_to_matrix([0.3, 0.0, 0.2]), [0.01, -0.02, 0.12])
    kin = km.ArmKinematics(km.UR5E_DH, base_T_robot, flange_T_ee)
    rng = np.random.default_rng(5)
    h = 1e-6
    for q in rng.uniform(-math.pi, math.pi, (5, 6)):
        J = kin.jacobian(q, frame)  # type: ignore[arg-type]
        T = kin.forward(q)
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            Tp, Tm = kin.forward(q + dq), kin.forward(q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            w = geo.theta_u(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
            if frame == "ee":
                v, w = T[:3, :3].T @ v, T[:3, :3].T @ w
            np.testing.assert_allclose(J[:3, i], v, atol=1e-7)
            np.testing.assert_allclose(J[3:, i], w, atol=1e-7)


def _limits(lo_deg: float = -360.0, hi_deg: float = 360.0, vmax_deg_s: float = 90.0) -> km.JointLimits:
    return km.JointLimits(np.deg2rad([lo_deg] * 6), np.deg2rad([hi_deg] * 6), np.deg2rad([vmax_deg_s] * 6))


def test_dls_is_exact_away_from_singularities() -> None:
    twist = np.array([0.02, -0.01, 0.015, 0.05, -0.03, 0.08])
    for frame in ("ee", "base"):
        cmd = km.twist_to_joint_velocities(UR, Q_GOOD, twist, frame, _limits(), 0.004)  # type: ignore[arg-type]
        assert cmd.scale == 1.0 and not cmd.blocked.any()
        np.testing.assert_allclose(UR.jacobian(Q_GOOD, frame) @ cmd.qd_rad_s, twist, atol=1e-12)  # type: ignore[arg-type]


def test_dls_stays_bounded_at_a_wrist_singularity() -> None:
    q = Q_GOOD.copy()
    q[4] = 0.0  # wrist singularity: joints 4 and 6 aligned
    J = UR.jacobian(q)
    assert np.linalg.svd(J, compute_uv=False)[-1] < 1e-9
    twist = np.array([0.0, 0.0, 0.0, 0.1, 0.1, 0.0])
    qd = km.dls_solve(J, twist, damping=0.05, threshold=0.05)
    assert np.all(np.isfinite(qd)) and np.linalg.norm(qd) < 10.0
    # near it, along the weakest direction: undamped 1/s_min, damped far less; exact again once clear of it
    q[4] = 1e-4
    J = UR.jacobian(q)
    U, s, _ = np.linalg.svd(J)
    weak = U[:, -1]
    assert np.linalg.norm(km.dls_solve(J, weak, 0.0, 0.05)) == pytest.approx(1.0 / s[-1])
    assert np.linalg.norm(km.dls_solve(J, weak, 0.05, 0.05)) < 1e-3 / s[-1]
    J = UR.jacobian(Q_GOOD)
    np.testing.assert_allclose(J @ km.dls_solve(J, twist, 0.05, 0.05), twist, atol=1e-12)


def test_velocity_limit_scales_uniformly() -> None:
    twist = np.array([0.5, 0.2, -0.3, 1.0, 0.5, 2.0])  # far beyond 20 deg/s on some joint
    free = km.twist_to_joint_velocities(UR, Q_GOOD, twist, "ee", _limits(vmax_deg_s=1e6), 0.004)
    cmd = km.twist_to_joint_velocities(UR, Q_GOOD, twist, "ee", _limits(vmax_deg_s=20.0), 0.004)
    assert cmd.scale < 1.0
    assert np.max(np.abs(cmd.qd_rad_s)) == pytest.approx(np.deg2rad(20.0))
    np.testing.assert_allclose(cmd.qd_rad_s, cmd.scale * free.qd_rad_s, atol=1e-12)
    np.testing.assert_allclose(UR.jacobian(Q_GOOD, "ee") @ cmd.qd_rad_s, cmd.scale * twist, atol=1e-12)


def test_position_limits_block_outward_motion_only() -> None:
    twist = UR.jacobian(Q_GOOD, "base")[:, 0] * 0.2  # the motion of joint 1 alone at 0.2 rad/s
    free = km.twist_to_joint_velocities(UR, Q_GOOD, twist, "base", _limits(), 0.04)
    np.testing.assert_allclose(free.qd_rad_s, [0.2, 0, 0, 0, 0, 0], atol=1e-12)
    q_deg = np.rad2deg(Q_GOOD)
    lo, hi = np.deg2rad(q_deg - 30), np.deg2rad(q_deg + 30)
    hi[0] = Q_GOOD[0]  # joint 1 sits at its upper limit
    limits = km.JointLimits(lo, hi, np.deg2rad([90.0] * 6))
    cmd = km.twist_to_joint_velocities(UR, Q_GOOD, twist, "base", limits, 0.04)
    assert cmd.blocked.tolist() == [True, False, False, False, False, False]
    assert cmd.qd_rad_s[0] == 0.0 and np.any(cmd.qd_rad_s[1:] != 0.0)
    # the other joints do what they can: least-squares with joint 1 removed
    J = UR.jacobian(Q_GOOD, "base")
    expect = np.linalg.lstsq(J[:, 1:], twist, rcond=None)[0]
    np.testing.assert_allclose(cmd.qd_rad_s[1:], expect, atol=1e-9)
    # moving back inside the range is allowed
    back = km.twist_to_joint_velocities(UR, Q_GOOD, -twist, "base", limits, 0.04)
    assert not back.blocked.any() and back.qd_rad_s[0] < 0
    # a joint about to cross within dt is held too
    hi[0] = Q_GOOD[0] + 0.5 * free.qd_rad_s[0] * 0.04
    limits = km.JointLimits(lo, hi, np.deg2rad([90.0] * 6))
    assert km.twist_to_joint_velocities(UR, Q_GOOD, twist, "base", limits, 0.04).blocked[0]


def test_counts_per_rad() -> None:
    assert km.counts_per_rad(4096, 100, 1) == pytest.approx(4096 * 100 / (2 * math.pi))
    assert km.counts_per_rad(4096, 100, -1) == pytest.approx(-4096 * 100 / (2 * math.pi))
