"""Control law pieces (eqs. (5)-(9)), gains, saturation; closed loops of the kinematic model, true L."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from usrobot import geometry as geo
from usrobot.servo import (
    AdaptiveGain,
    ConstantGain,
    DecoupledLaw,
    ServoLaw,
    interaction_matrix,
    probe_twist_to_ee,
    pseudo_inverse,
    saturate,
    secondary_task_gradient,
    task_function,
    velocity,
)
from usrobot.spatial import PAPER_TRUE


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def observe(base_T_probe: np.ndarray, points_b: np.ndarray, dirs_b: np.ndarray):
    """True image points (2, 2) and probe-frame unit directions (2, 3) of two base-frame lines."""
    probe_T_base = geo.inv(base_T_probe)
    p = geo.transform_points(probe_T_base, points_b)
    d = dirs_b @ probe_T_base[:3, :3].T
    q = p - (p[:, 2] / d[:, 2])[:, None] * d
    return q[:, :2], d / np.linalg.norm(d, axis=1)[:, None]


# The phantom: two wires crossing at X, which the target probe pose sees at (x, y) = (0.03, 0) m.
BASE_T_PROBE_STAR = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([180.0, 0.0, 0.0])), [0.5, 0.0, 0.1])
X = geo.transform_points(BASE_T_PROBE_STAR, np.array([0.03, 0.0, 0.0]))
WIRES_B = np.array([X, X])
DIRS_B = np.array([unit([0.4, 0.3, 1.0]), unit([-0.3, 0.5, 1.0])]) @ BASE_T_PROBE_STAR[:3, :3].T
EE_T_PROBE = PAPER_TRUE.ee_T_probe()


def simulate(base_T_probe0, desired, base_R_desired, rank, lam=1.0, dt=2e-3, t_end=2.5):
    """Pure kinematic closed loop: ServoLaw's ee twist integrated on base_T_ee (so eq. (9) is in the loop).

    Returns rows (t, ||e1||, ||theta-u||) and the e1 history.
    """
    law = ServoLaw(ConstantGain(lam), EE_T_PROBE, max_linear_m_s=10.0, max_angular_rad_s=10.0)
    base_T_ee = base_T_probe0 @ geo.inv(EE_T_PROBE)
    rows, e1s = [], []
    for k in range(round(t_end / dt) + 1):
        base_T_probe = base_T_ee @ EE_T_PROBE
        p, u = observe(base_T_probe, WIRES_B, DIRS_B)
        thetau = geo.theta_u(base_R_desired.T @ base_T_probe[:3, :3])
        out = law.step(p, desired, u, thetau, rank)
        rows.append((k * dt, np.linalg.norm(out.e1), np.linalg.norm(thetau)))
        e1s.append(out.e1)
        base_T_ee = geo.integrate_body_twist(base_T_ee, out.twist_ee, dt)
    return np.array(rows), np.array(e1s)


@pytest.mark.slow  # a 2.5 s simulation of the law at 500 Hz
def test_visual_error_decreases_exponentially_at_rank4() -> None:
    """With the true L, L L+ = I and L (I - L+ L) = 0: de1/dt = -lambda e1 even with the secondary task on."""
    start = BASE_T_PROBE_STAR @ geo.make_T(
        geo.rotation_from_theta_u([-0.06, 0.05, 0.1]), [-0.006, 0.008, 0.01]
    )
    target = BASE_T_PROBE_STAR @ geo.make_T(
        geo.rotation_from_theta_u([0.05, -0.04, 0.03]), [0.004, -0.003, 0.02]
    )
    desired, _ = observe(target, WIRES_B, DIRS_B)
    s0, _ = observe(start, WIRES_B, DIRS_B)
    assert (s0[0] - s0[1]) @ (desired[0] - desired[1]) > 0  # the points never join on the way
    base_R_desired = BASE_T_PROBE_STAR[:3, :3] @ geo.rotation_from_theta_u(np.deg2rad([0, 5, 15])).T
    lam, dt = 1.0, 2e-3
    rows, e1s = simulate(start, desired, base_R_desired, rank=4, lam=lam, dt=dt)
    t, n = rows[:, 0], rows[:, 1]
    assert n[0] > 5e-3
    # discrete steps give (1 - lambda dt)^k = exp(-lambda t)(1 - O(dt)): within 0.5 % over 2.5 s
    np.testing.assert_allclose(n / n[0], np.exp(-lam * t), rtol=5e-3)
    # a decoupled first-order system: e1 keeps its direction (straight line in feature space)
    cos = e1s @ e1s[0] / (np.linalg.norm(e1s, axis=1) * n[0])
    assert cos.min() > 1 - 1e-5


@pytest.mark.slow  # a simulation of the law at 500 Hz
def test_secondary_task_reduces_theta_u_at_rank3_without_moving_points() -> None:
    """Points joined on the target: rank 3, the 3 free DOF (rotations about the crossing) cancel theta-u."""
    thetau0 = np.deg2rad([0.0, 5.0, 15.0])
    base_R_desired = BASE_T_PROBE_STAR[:3, :3] @ geo.rotation_from_theta_u(thetau0).T
    desired = np.array([[0.03, 0.0], [0.03, 0.0]])
    lam = 1.0
    rows, _ = simulate(BASE_T_PROBE_STAR, desired, base_R_desired, rank=3, lam=lam)
    t, e1n, tun = rows.T
    assert tun[0] == pytest.approx(np.linalg.norm(thetau0))
    assert np.all(np.diff(tun) < 0)
    np.testing.assert_allclose(tun / tun[0], np.exp(-lam * t), rtol=0.02)
    assert e1n.max() < 1e-9  # m: the points stay on the target (to first order, here exactly)


def test_secondary_task_does_not_disturb_e1_to_first_order() -> None:
    """At the joined points, with e1 = 0, the commanded twist gives ds/dt = L v = 0 (true L, rank 3)."""
    p, u = observe(BASE_T_PROBE_STAR, WIRES_B, DIRS_B)
    L = interaction_matrix(p[0], p[1], u[0], u[1])
    law = ServoLaw(ConstantGain(0.7), EE_T_PROBE, 1.0, 1.0)
    out = law.step(p, p, u, np.deg2rad([3.0, -5.0, 15.0]), 3)
    assert np.linalg.norm(out.twist_probe[3:]) > 0.05
    np.testing.assert_allclose(L @ out.twist_probe, 0.0, atol=1e-14)


def test_secondary_task_gradient() -> None:
    np.testing.assert_array_equal(
        secondary_task_gradient(np.array([0.1, -0.2, 0.3])), [0, 0, 0, 0.1, -0.2, 0.3]
    )


P_SEP = np.array([[0.03, -0.01], [0.045, 0.02]])
U_PROBE = np.array([unit([0.3, -0.5, 1.0]), unit([-0.6, 0.2, -0.8])])
G = secondary_task_gradient(np.array([0.1, -0.2, 0.3]))
E1 = np.array([0.002, -0.001, 0.003, 0.0005])


def test_task_function_rank4_projector() -> None:
    L = interaction_matrix(P_SEP[0], P_SEP[1], U_PROBE[0], U_PROBE[1])
    Lp = pseudo_inverse(L, 4)
    P = np.eye(6) - Lp @ L
    np.testing.assert_allclose(L @ P, 0.0, atol=1e-14)
    e = task_function(Lp, L, E1, G)
    np.testing.assert_allclose(e, Lp @ E1 + P @ G, atol=1e-15)
    np.testing.assert_allclose(L @ e, E1, atol=1e-15)  # the secondary term is invisible to the visual task
    assert np.linalg.norm(P @ G) > 0.01  # and not trivially zero


def test_task_function_rank3_acts_in_truncated_null_space() -> None:
    L = interaction_matrix(P_SEP[0], P_SEP[1], U_PROBE[0], U_PROBE[1])
    _, s, Vt = np.linalg.svd(L)
    Lp = pseudo_inverse(L, 3)
    sec = task_function(Lp, L, np.zeros(4), G)  # = (I - L+ L) g
    np.testing.assert_allclose(Vt[:3] @ sec, 0.0, atol=1e-14)  # orthogonal to the 3 retained directions
    np.testing.assert_allclose(sec, Vt[3:].T @ (Vt[3:] @ G), atol=1e-14)  # the projection of g on the rest
    # the dropped direction is disturbed, by at most s4 |g|
    assert 0 < np.linalg.norm(L @ sec) <= s[3] * np.linalg.norm(G) + 1e-15


def test_velocity_is_minus_lambda_e() -> None:
    e = np.arange(6.0)
    np.testing.assert_array_equal(velocity(e, 0.2), -0.2 * e)


def test_adaptive_gain_values_and_slope() -> None:
    g = AdaptiveGain(gain_at_zero=4.0, gain_at_infinity=0.4, slope_at_zero=30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e3) == pytest.approx(0.4)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-5)
    xs = np.linspace(0, 1, 50)
    vals = np.array([g(x) for x in xs])
    assert np.all(np.diff(vals) < 0)
    assert math.isclose(g(0.1), 3.6 * math.exp(-30.0 * 0.1 / 3.6) + 0.4)


@pytest.mark.parametrize(
    "args",
    [
        (0.4, 4.0, 30.0),
        (4.0, 4.0, 30.0),
        (4.0, 0.0, 30.0),
        (4.0, 0.4, 0.0),
        (4.0, 0.4, -1.0),
        (np.inf, 0.4, 1.0),
    ],
)
def test_adaptive_gain_validation(args) -> None:
    with pytest.raises(ValueError):
        AdaptiveGain(*args)


def test_constant_gain() -> None:
    g = ConstantGain(0.2)
    assert g(0.0) == g(10.0) == 0.2
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError):
            ConstantGain(bad)


def test_saturation_keeps_direction() -> None:
    tw = np.array([0.3, -0.4, 0.0, 0.0, 2.0, 0.0])
    out = saturate(tw, max_linear_m_s=0.1, max_angular_rad_s=0.5)
    assert np.linalg.norm(out[:3]) == pytest.approx(0.1)
    assert np.linalg.norm(out[3:]) == pytest.approx(0.5)
    np.testing.assert_allclose(out[:3], tw[:3] / 5.0)
    np.testing.assert_allclose(out[3:], tw[3:] / 4.0)
    np.testing.assert_array_equal(tw, [0.3, -0.4, 0.0, 0.0, 2.0, 0.0])  # input untouched


def test_saturation_parts_independent_and_noop_below() -> None:
    tw = np.array([0.01, 0.02, -0.02, 3.0, 0.0, -4.0])
    out = saturate(tw, 0.1, 1.0)
    np.testing.assert_array_equal(out[:3], tw[:3])
    np.testing.assert_allclose(out[3:], [0.6, 0.0, -0.8])
    np.testing.assert_array_equal(saturate(np.zeros(6), 0.1, 0.1), np.zeros(6))
    with pytest.raises(ValueError):
        saturate(tw, 0.0, 1.0)


def test_saturation_keep_direction_uses_one_factor() -> None:
    """``keep_direction``: the binding limit is met exactly and the other part shrinks by the same factor."""
    tw = np.array([0.3, -0.4, 0.0, 0.0, 2.0, 0.0])  # linear 0.5 m/s (needs /5), angular 2 rad/s (needs /4)
    out = saturate(tw, max_linear_m_s=0.1, max_angular_rad_s=0.5, keep_direction=True)
    np.testing.assert_allclose(out, tw / 5.0)
    assert np.linalg.norm(out[3:]) == pytest.approx(0.4)
    tw2 = np.array([0.01, 0.0, 0.0, 3.0, 0.0, -4.0])  # angular 5 rad/s binds
    np.testing.assert_allclose(saturate(tw2, 0.1, 1.0, keep_direction=True), tw2 / 5.0)
    below = np.array([0.01, 0.02, -0.02, 0.3, 0.0, -0.4])
    np.testing.assert_array_equal(saturate(below, 0.1, 1.0, keep_direction=True), below)


@given(
    tw=arrays(np.float64, 6, elements=st.floats(-10, 10)),
    lin=st.floats(1e-3, 1.0),
    ang=st.floats(1e-3, 5.0),
)
def test_saturation_keep_direction_property(tw: np.ndarray, lin: float, ang: float) -> None:
    """Within both limits, a non-negative multiple (<= 1) of the input, and unchanged when already within."""
    out = saturate(tw, lin, ang, keep_direction=True)
    assert np.linalg.norm(out[:3]) <= lin * (1 + 1e-12)
    assert np.linalg.norm(out[3:]) <= ang * (1 + 1e-12)
    k = np.linalg.norm(out) / max(np.linalg.norm(tw), 1e-300)
    assert k <= 1.0 + 1e-12
    np.testing.assert_allclose(out, k * tw, atol=1e-12)
    if np.linalg.norm(tw[:3]) <= lin and np.linalg.norm(tw[3:]) <= ang:
        np.testing.assert_array_equal(out, tw)


def test_probe_twist_to_ee_matches_rigidly_attached_frame() -> None:
    """Independent of eq. (9): move the probe by its body twist, carry the ee frame rigidly along, and
    differentiate the ee pose (velocity of the ee origin and angular velocity, in the ee frame)."""
    base_T_ee = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([170.0, 20.0, -30.0])), [0.5, 0.2, 0.3])
    ee_T_probe = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([10.0, -25.0, 40.0])), [0.206, -0.03, 0.05])
    twist_probe = np.array([0.02, -0.01, 0.03, 0.3, -0.5, 0.2])
    base_T_probe = base_T_ee @ ee_T_probe
    dt = 1e-6
    ee_poses = [
        geo.integrate_body_twist(base_T_probe, twist_probe, h) @ geo.inv(ee_T_probe) for h in (-dt, dt)
    ]
    R = base_T_ee[:3, :3]
    v_ee = R.T @ (ee_poses[1][:3, 3] - ee_poses[0][:3, 3]) / (2 * dt)
    w_ee = geo.theta_u(ee_poses[0][:3, :3].T @ ee_poses[1][:3, :3]) / (2 * dt)
    np.testing.assert_allclose(probe_twist_to_ee(twist_probe, ee_T_probe), np.r_[v_ee, w_ee], atol=1e-8)


def test_servo_law_step_composes_the_pieces() -> None:
    gain = AdaptiveGain(2.0, 0.2, 5.0)
    law = ServoLaw(gain, EE_T_PROBE, max_linear_m_s=0.005, max_angular_rad_s=np.deg2rad(5.0))
    desired = np.array([[0.03, 0.0], [0.03, 0.0]])
    thetau = np.deg2rad([0.0, 5.0, 15.0])
    out = law.step(P_SEP, desired, U_PROBE, thetau, 4)
    L = interaction_matrix(P_SEP[0], P_SEP[1], U_PROBE[0], U_PROBE[1])
    e1 = P_SEP.ravel() - desired.ravel()
    e = task_function(pseudo_inverse(L, 4), L, e1, secondary_task_gradient(thetau))
    np.testing.assert_array_equal(out.e1, e1)
    assert out.rank == 4
    assert out.task_norm == pytest.approx(np.linalg.norm(e))
    assert out.gain == pytest.approx(gain(np.linalg.norm(e)))
    np.testing.assert_allclose(out.twist_probe, -out.gain * e)
    raw = probe_twist_to_ee(out.twist_probe, EE_T_PROBE)
    assert out.saturated
    np.testing.assert_allclose(out.twist_ee, saturate(raw, 0.005, np.deg2rad(5.0)))
    assert np.linalg.norm(out.twist_ee[:3]) <= 0.005 + 1e-15
    out3 = law.step(P_SEP, desired, U_PROBE, thetau, 3)
    assert out3.rank == 3
    assert not np.allclose(out3.twist_probe, out.twist_probe)


def test_decoupled_law_rotation_from_orientation_task_alone() -> None:
    """Decoupled law: w = -lambda_s theta-u; the translations regulate e1 and cancel the image motion that w
    is predicted (eq. 3) to cause, so L v = -lambda e1 (the features move as a pure first-order system);
    saturated with one factor so that the cancellation survives the limit."""
    gain = AdaptiveGain(5.0, 2.0, 2000.0)
    thetau = np.deg2rad([4.0, -6.0, 10.0])
    desired = np.array([[0.03, 0.0], [0.03, 0.0]])
    e1 = P_SEP.ravel() - desired.ravel()
    L = interaction_matrix(P_SEP[0], P_SEP[1], U_PROBE[0], U_PROBE[1])
    free = DecoupledLaw(gain, EE_T_PROBE, 10.0, 10.0, secondary_gain=2.0)
    out = free.step(P_SEP, desired, U_PROBE, thetau, 4)
    np.testing.assert_allclose(out.twist_probe[3:], -2.0 * thetau)
    # the rank-3 least-squares residual of the 4x3 translation block aside, L v = -lambda e1
    Lt = L[:, :3]
    proj = Lt @ np.linalg.pinv(Lt)
    np.testing.assert_allclose(proj @ (L @ out.twist_probe), -out.gain * (proj @ e1), atol=1e-12)
    assert out.gain == pytest.approx(gain(np.linalg.norm(np.linalg.pinv(Lt) @ e1)))
    assert not out.saturated
    tight = DecoupledLaw(gain, EE_T_PROBE, 0.002, np.deg2rad(2.0), secondary_gain=2.0)
    sat = tight.step(P_SEP, desired, U_PROBE, thetau, 4)
    assert sat.saturated
    raw = probe_twist_to_ee(sat.twist_probe, EE_T_PROBE)
    k = np.linalg.norm(sat.twist_ee) / np.linalg.norm(raw)
    assert 0 < k < 1
    np.testing.assert_allclose(sat.twist_ee, k * raw, atol=1e-15)  # one factor: the same motion, slower


def test_servo_law_ee_T_probe_is_updatable() -> None:
    law = ServoLaw(ConstantGain(1.0), np.eye(4), 10.0, 10.0)
    args = (P_SEP, P_SEP * 0.5, U_PROBE, np.zeros(3), 4)
    np.testing.assert_allclose(law.step(*args).twist_ee, law.step(*args).twist_probe)
    law.ee_T_probe = EE_T_PROBE
    out = law.step(*args)
    np.testing.assert_allclose(out.twist_ee, probe_twist_to_ee(out.twist_probe, EE_T_PROBE))
    with pytest.raises(ValueError):
        ServoLaw(ConstantGain(1.0), np.eye(4), -1.0, 1.0)
