"""Recursive least squares of the wire lines (eqs. (10)-(15))."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from usrobot import geometry as geo
from usrobot.servo import LineEstimator, points_to_base
from usrobot.servo.estimator import MIN_ELEVATION_DEG


def line_points(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Points of the line x = a z + c, y = b z + d at the given z (N, 3)."""
    a, b, c, d = theta
    return np.c_[a * z + c, b * z + d, z]


def batch_solution(theta0, f0, points, mu=1.0) -> tuple[np.ndarray, np.ndarray]:
    """argmin of mu^k |theta - theta0|^2 / f0 + sum_i mu^(k-i) |Y_i - Phi_i^T theta|^2 (eq. (12) with the
    F0 = f0 I prior; mu = 1 is the paper's) by stacked linear least squares; and the inverse normal matrix."""
    k = len(points)
    rows = [np.sqrt(mu**k / f0) * np.eye(4)]
    rhs = [np.sqrt(mu**k / f0) * np.asarray(theta0, dtype=float)]
    for i, (x, y, z) in enumerate(points, start=1):
        w = np.sqrt(mu ** (k - i))
        rows.append(w * np.array([[z, 0, 1, 0], [0, z, 0, 1]]))
        rhs.append(w * np.array([x, y]))
    A = np.vstack(rows)
    theta, *_ = np.linalg.lstsq(A, np.concatenate(rhs), rcond=None)
    return theta, np.linalg.inv(A.T @ A)


@pytest.mark.parametrize("mu", [1.0, 0.95])
def test_recursive_equals_batch_least_squares(mu: float) -> None:
    rng = np.random.default_rng(3)
    theta_true = np.array([0.4, -0.3, 0.05, -0.02])
    pts = line_points(theta_true, rng.uniform(0.1, 0.2, 40)) + rng.normal(0, 1e-3, (40, 3))
    theta0, f0 = np.array([0.2, 0.2, 0.0, 0.0]), 0.5
    est = LineEstimator(theta0, f0, forgetting=mu)
    for k, p in enumerate(pts, start=1):
        est.update(p)
        if k in (1, 2, 5, 40):
            theta_b, F_b = batch_solution(theta0, f0, pts[:k], mu)
            np.testing.assert_allclose(est.theta, theta_b, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(est.F, F_b, rtol=1e-7, atol=1e-12)
    assert est.n_updates == 40


def test_covariance_stays_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(4)
    est = LineEstimator(np.zeros(4), 1e6)
    for p in line_points(np.array([1.5, -0.7, 0.1, 0.3]), rng.uniform(-0.5, 0.5, 2000)):
        est.update(p + rng.normal(0, 1e-4, 3))
    F = est.F
    np.testing.assert_array_equal(F, F.T)
    assert np.all(np.linalg.eigvalsh(F) > 0)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@settings(max_examples=20, deadline=None)
@given(
    a=st.floats(-1.5, 1.5),
    b=st.floats(-1.5, 1.5),
    c=st.floats(-0.3, 0.3),
    d=st.floats(-0.3, 0.3),
    z0=st.floats(-0.3, 0.3),
    seed=st.integers(0, 2**31),
)
def test_recovers_random_line_from_noisy_points(a, b, c, d, z0, seed) -> None:
    rng = np.random.default_rng(seed)
    theta_true = np.array([a, b, c, d])
    pts = line_points(theta_true, z0 + rng.uniform(0.0, 0.05, 300)) + rng.normal(0, 1e-4, (300, 3))
    est = LineEstimator(np.array([0.2, 0.2, 0.0, 0.0]), f0=1e4)
    for p in pts:
        est.update(p)
    u_true = unit([a, b, 1.0])
    angle = np.arccos(np.clip(est.direction_base() @ u_true, -1, 1))
    assert angle < np.deg2rad(0.5)
    # the line passes through the measured region: compare positions at the middle z
    zm = z0 + 0.025
    np.testing.assert_allclose(
        line_points(est.theta, np.array([zm])), line_points(theta_true, np.array([zm])), atol=2e-4
    )


def test_direction_formula_eq15() -> None:
    est = LineEstimator(np.array([0.2, -0.4, 0.1, 0.0]), 1.0)
    u0 = est.direction_base()
    np.testing.assert_allclose(u0, np.array([0.2, -0.4, 1.0]) / np.sqrt(1.2))
    assert np.linalg.norm(u0) == pytest.approx(1.0)
    R = geo.euler_xyz_to_matrix(np.deg2rad([10.0, 70.0, -40.0]))  # base_R_probe
    us = est.direction_probe(R)
    np.testing.assert_allclose(R @ us, u0, atol=1e-15)
    np.testing.assert_allclose(us, np.linalg.inv(R) @ u0, atol=1e-15)


def test_reset_restores_initial_state() -> None:
    theta0 = np.array([0.2, 0.2, 0.0, 0.0])
    est = LineEstimator(theta0, 3.0)
    est.update([0.1, 0.2, 0.3])
    assert not np.allclose(est.theta, theta0)
    est.reset()
    np.testing.assert_array_equal(est.theta, theta0)
    np.testing.assert_array_equal(est.F, 3.0 * np.eye(4))
    assert est.n_updates == 0


def test_properties_are_copies() -> None:
    est = LineEstimator(np.zeros(4), 1.0)
    est.theta[0] = 5.0
    est.F[0, 0] = 5.0
    assert est.theta[0] == 0.0
    assert est.F[0, 0] == 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"theta0": np.zeros(3), "f0": 1.0}, "theta0"),
        ({"theta0": [0, 0, np.nan, 0], "f0": 1.0}, "theta0"),
        ({"theta0": np.zeros(4), "f0": 0.0}, "f0"),
        ({"theta0": np.zeros(4), "f0": np.inf}, "f0"),
        ({"theta0": np.zeros(4), "f0": 1.0, "forgetting": 0.0}, "forgetting"),
        ({"theta0": np.zeros(4), "f0": 1.0, "forgetting": 1.1}, "forgetting"),
    ],
)
def test_invalid_construction(kwargs, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LineEstimator(**kwargs)


def test_points_to_base_matches_transform_points() -> None:
    base_T_ee = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([180.0, 10.0, 30.0])), [0.5, 0.1, 0.4])
    ee_T_probe = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([1.7, -2.5, -3.7])), [0.206, -0.007, 0.001])
    base_T_probe = base_T_ee @ ee_T_probe
    xy = np.array([[0.01, -0.02], [0.03, 0.04], [0.0, 0.0]])
    expected = geo.transform_points(base_T_probe, np.c_[xy, np.zeros(3)])
    np.testing.assert_allclose(points_to_base(xy, base_T_probe), expected, atol=1e-15)
    np.testing.assert_allclose(points_to_base(xy[1], base_T_probe), expected[1], atol=1e-15)


@pytest.mark.parametrize("forgetting", [0.9, pytest.param(0.99, marks=pytest.mark.slow)])  # 0.99: 83k updates
def test_forgetting_does_not_wind_up_when_the_probe_is_held_still(forgetting: float) -> None:
    """Under forgetting, a point seen again and again must not blow F (and u) up: bounded over a hold longer than
    the one after which F, growing by 1/mu per update, would overflow without the bound (at mu = 0.99 and 25 Hz
    about 46 min; the faster forgetting of mu = 0.9 takes the same path in 4.4 min)."""
    f0 = 1e6
    est = LineEstimator(np.array([0.2, 0.2, 0.0, 0.0]), f0, forgetting=forgetting)
    overflow_after = math.log(sys.float_info.max / f0) / math.log(1.0 / forgetting)
    p = np.array([0.3, 0.1, 0.2])
    for _ in range(int(1.2 * overflow_after)):
        est.update(p)
    assert np.all(np.isfinite(est.F)) and np.trace(est.F) <= 4e3 * f0 * (1 + 1e-9)
    assert np.all(np.isfinite(est.direction_base()))


# ----- degenerate estimates (issue 13 point 4) ------------------------------------------------------------


def sideways_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """What the estimator gets when the probe slides sideways with a wrong pixel scale (lab 48: the estimate
    went through b = -17 on its way to a wire in the image plane): the section's apparent base-frame point
    moves along y 40 times more than along z."""
    z = np.linspace(0.2, 0.2015, n)
    return line_points(np.array([0.0, -40.0, 0.5, 8.0]), z) + rng.normal(0, 1e-5, (n, 3))


def test_flat_estimate_is_reset_to_the_prior_before_it_reaches_the_servo() -> None:
    """The two labs of the worlds benchmark that ended with exit 7: points without depth change taught the RLS
    a wire parallel to the image plane. The estimator now goes back to its prior first."""
    rng = np.random.default_rng(5)
    theta0 = np.array([0.2, 0.2, 0.0, 0.0])
    est = LineEstimator(theta0, 1e6, forgetting=0.99)
    R = np.eye(3)  # probe z along base z: the image plane is the base x-y plane
    for p in line_points(np.array([0.35, 0.15, 0.43, -0.07]), np.linspace(0.19, 0.21, 30)):
        est.update(p)
    assert est.resets == 0 and abs(est.direction_probe(R)[2]) > 0.9
    flat = None
    for p in sideways_points(rng, 400):
        est.update(p)
        u = est.direction_probe(R)
        assert abs(u[2]) >= np.sin(np.deg2rad(MIN_ELEVATION_DEG)) - 1e-12  # never flatter than the limit
        if est.resets and flat is None:
            flat = est.last_reset
    assert est.resets >= 1 and "deg from the image plane" in flat
    # right after a reset the servo gets the prior's direction
    est.reset()
    np.testing.assert_allclose(est.direction_probe(R), est.direction_base(), atol=0)
    np.testing.assert_allclose(est.direction_base(), np.array([0.2, 0.2, 1.0]) / np.linalg.norm([0.2, 0.2, 1.0]))


def test_a_sound_estimate_is_never_reset() -> None:
    rng = np.random.default_rng(6)
    est = LineEstimator(np.array([0.2, 0.2, 0.0, 0.0]), 1e6, forgetting=0.99)
    theta = np.array([0.35, 0.15, 0.43, -0.07])
    R = geo.euler_xyz_to_matrix(np.deg2rad([12.0, -9.0, 5.0]))
    for p in line_points(theta, rng.uniform(0.19, 0.21, 500)) + rng.normal(0, 1e-4, (500, 3)):
        est.update(p)
        est.direction_probe(R)
    assert est.resets == 0 and est.last_reset is None


def test_non_finite_point_is_skipped_and_numerical_failure_resets() -> None:
    theta0 = np.array([0.2, 0.2, 0.0, 0.0])
    est = LineEstimator(theta0, 1e6)
    est.update([0.3, 0.1, 0.2])
    theta = est.theta
    est.update([np.nan, 0.1, 0.2])
    est.update([0.3, np.inf, 0.2])
    np.testing.assert_array_equal(est.theta, theta)
    assert est.n_updates == 1 and est.resets == 0
    with np.errstate(all="ignore"):
        est.update([1e300, 1e300, 1e300])  # overflows F: a numerical failure
    assert est.resets == 1 and "numerical failure" in est.last_reset
    np.testing.assert_array_equal(est.theta, theta0)
    assert np.all(np.isfinite(est.F)) and est.n_updates == 0


@pytest.mark.parametrize("value", [-1.0, 90.0, np.nan])
def test_invalid_min_elevation(value: float) -> None:
    with pytest.raises(ValueError, match="min_elevation_deg"):
        LineEstimator(np.zeros(4), 1.0, min_elevation_deg=value)


def test_plane_point_is_where_the_line_cuts_the_image_plane() -> None:
    """``plane_point``: the learnt line cut by the plane z = 0 of a tilted probe pose, in probe (x, y)."""
    a, b, c, d = 0.3, -0.2, 0.01, 0.02
    est = LineEstimator(np.array([a, b, c, d]), 1.0)  # before any update: the line theta0
    R = geo.euler_xyz_to_matrix(np.deg2rad([10.0, -20.0, 30.0]))
    base_T_probe = geo.make_T(R, np.array([0.02, 0.01, 0.05]))
    xy = est.plane_point(base_T_probe)
    assert xy is not None
    p = geo.transform_points(base_T_probe, np.r_[xy, 0.0][None, :])[0]
    np.testing.assert_allclose([p[0] - (a * p[2] + c), p[1] - (b * p[2] + d)], 0.0, atol=1e-12)
    # a plane that contains the line's direction has no single point of it
    u = np.array([a, b, 1.0]) / np.linalg.norm([a, b, 1.0])
    x_axis = np.cross(u, [0.0, 1.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    flat = geo.make_T(np.column_stack([x_axis, u, np.cross(x_axis, u)]), np.zeros(3))
    assert est.plane_point(flat) is None
