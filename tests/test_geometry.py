"""Geometry against independent numeric checks: round trips, Euler convention, eq. (9) by finite differences."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from usrobot import geometry as geo

angles = st.tuples(*[st.floats(-3.0, 3.0)] * 3)
vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_euler_xyz_is_rx_ry_rz():
    a, b, c = 0.3, -0.7, 1.1
    assert np.allclose(geo.euler_xyz_to_matrix([a, b, c]), _rx(a) @ _ry(b) @ _rz(c))


@settings(max_examples=40, deadline=None)
@given(angles, vec)
def test_inverse_and_euler_round_trip(eul, t):
    eul = np.array(eul) * np.array([1, 0.5, 1])  # keep away from the b = +-90 deg singularity
    T = geo.make_T(geo.euler_xyz_to_matrix(eul), t)
    assert np.allclose(geo.inv(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(geo.euler_xyz_to_matrix(geo.matrix_to_euler_xyz(T[:3, :3])), T[:3, :3], atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(vec)
def test_theta_u_round_trip(w):
    w = np.array(w) * 3.0
    if np.linalg.norm(w) >= np.pi:
        w *= 3.0 / np.linalg.norm(w)
    R = geo.rotation_from_theta_u(w)
    assert np.allclose(geo.theta_u(R), w, atol=1e-9)
    th = np.linalg.norm(w)
    assert np.isclose(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)), th, atol=1e-7)


def test_twist_transform_against_finite_differences():
    """Move frame b with a body twist; frame a rigidly attached (a_T_b fixed) must move with W @ twist."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        a_T_b = geo.make_T(geo.rotation_from_theta_u(rng.normal(size=3)), rng.normal(size=3))
        world_T_a = geo.make_T(geo.rotation_from_theta_u(rng.normal(size=3)), rng.normal(size=3))
        twist_b = rng.normal(size=6)
        dt = 1e-6
        world_T_b = world_T_a @ a_T_b
        world_T_b2 = geo.integrate_body_twist(world_T_b, twist_b, dt)
        world_T_a2 = world_T_b2 @ geo.inv(a_T_b)
        delta = geo.inv(world_T_a) @ world_T_a2  # body motion of a, in a
        fd = np.concatenate([delta[:3, 3], geo.theta_u(delta[:3, :3])]) / dt
        assert np.allclose(geo.twist_transform(a_T_b) @ twist_b, fd, atol=1e-4)


@settings(max_examples=30, deadline=None)
@given(vec, vec, vec, vec)
def test_twist_transform_composes(r1, t1, r2, t2):
    A = geo.make_T(geo.rotation_from_theta_u(r1), t1)
    B = geo.make_T(geo.rotation_from_theta_u(r2), t2)
    assert np.allclose(geo.twist_transform(A @ B), geo.twist_transform(A) @ geo.twist_transform(B), atol=1e-9)
    assert np.allclose(geo.twist_transform(geo.inv(A)), np.linalg.inv(geo.twist_transform(A)), atol=1e-9)


def test_se3_exp_matches_small_steps():
    xi = np.array([0.1, -0.2, 0.3, 0.5, -0.4, 0.2])
    T = np.eye(4)
    for _ in range(2000):
        T = T @ geo.make_T(geo.rotation_from_theta_u(xi[3:] / 2000), xi[:3] / 2000)
    assert np.allclose(geo.se3_exp(xi), T, atol=1e-4)


def test_rigidity_error():
    assert geo.rigidity_error(np.eye(3)) < 1e-15
    assert geo.rigidity_error(np.diag([1.0, 1.0, 1.01])) > 0.01
