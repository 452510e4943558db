"""Eq. (3) against finite differences of the true plane/wire geometry; pseudo-inverse and rank choice."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from usrobot import geometry as geo
from usrobot.servo import WireParallelToImageError, choose_rank, interaction_matrix, pseudo_inverse


def features(base_T_probe: np.ndarray, points_b: np.ndarray, dirs_b: np.ndarray) -> np.ndarray:
    """True s = (x1, y1, x2, y2): intersections of the base-frame lines with the probe plane z = 0."""
    probe_T_base = geo.inv(base_T_probe)
    p = geo.transform_points(probe_T_base, points_b)
    d = dirs_b @ probe_T_base[:3, :3].T
    t = -p[:, 2] / d[:, 2]
    q = p + t[:, None] * d
    assert np.allclose(q[:, 2], 0.0, atol=1e-12)
    return q[:, :2].reshape(4)


def scene(base_T_probe: np.ndarray, xy: np.ndarray, u_probe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame lines through the probe-frame points ``xy`` (2, 2), probe-frame directions ``u_probe``."""
    pts_probe = np.c_[xy, np.zeros(2)]
    return geo.transform_points(base_T_probe, pts_probe), u_probe @ base_T_probe[:3, :3].T


def fd_rate(base_T_probe, points_b, dirs_b, twist, dt=1e-5) -> np.ndarray:
    """Central difference of s along the probe body twist (integrate_body_twist = right multiplication)."""
    sp = features(geo.integrate_body_twist(base_T_probe, twist, dt), points_b, dirs_b)
    sm = features(geo.integrate_body_twist(base_T_probe, twist, -dt), points_b, dirs_b)
    return (sp - sm) / (2 * dt)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


BASE_T_PROBE = geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad([20.0, -35.0, 110.0])), [0.4, -0.2, 0.3])
XY = np.array([[0.03, -0.01], [0.045, 0.02]])
U = np.array([unit([0.3, -0.5, 1.0]), unit([-0.6, 0.2, -0.8])])


@pytest.mark.parametrize("axis", range(6))
def test_each_column_matches_finite_difference(axis: int) -> None:
    """Column by column: each twist component separately, so every sign of eq. (3) is checked."""
    twist = np.zeros(6)
    twist[axis] = 0.7
    pts, dirs = scene(BASE_T_PROBE, XY, U)
    L = interaction_matrix(XY[0], XY[1], U[0], U[1])
    np.testing.assert_allclose(L @ twist, fd_rate(BASE_T_PROBE, pts, dirs, twist), rtol=1e-7, atol=1e-9)


def test_pure_translation_signs() -> None:
    """Moving the probe along +x (depth) makes the points move towards -x in the image: row 1 is -1."""
    L = interaction_matrix(XY[0], XY[1], U[0], U[1])
    np.testing.assert_array_equal(L[:, 0], [-1, 0, -1, 0])
    np.testing.assert_array_equal(L[:, 1], [0, -1, 0, -1])


def test_base_frame_twist_is_not_the_convention() -> None:
    """The same 6-vector read as a twist in the base frame (left multiplication) does not match eq. (3)."""
    twist = np.array([0.01, -0.02, 0.03, 0.4, -0.3, 0.5])
    pts, dirs = scene(BASE_T_PROBE, XY, U)
    dt = 1e-5
    sp = features(geo.se3_exp(twist * dt) @ BASE_T_PROBE, pts, dirs)
    sm = features(geo.se3_exp(-twist * dt) @ BASE_T_PROBE, pts, dirs)
    L = interaction_matrix(XY[0], XY[1], U[0], U[1])
    assert np.linalg.norm(L @ twist - (sp - sm) / (2 * dt)) > 1e-2


def floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def vec(n: int, lo: float, hi: float) -> st.SearchStrategy[np.ndarray]:
    return st.lists(floats(lo, hi), min_size=n, max_size=n).map(np.array)


@settings(max_examples=30, deadline=None)
@given(
    rotvec=vec(3, -3.0, 3.0),
    t=vec(3, -0.5, 0.5),
    xy=vec(4, -0.08, 0.08),
    u_lat=vec(4, -2.2, 2.2),
    u_up=st.lists(st.sampled_from([-1.0, 1.0]), min_size=2, max_size=2),
    twist=vec(6, -1.0, 1.0),
)
def test_matches_finite_difference_random_geometry(rotvec, t, xy, u_lat, u_up, twist) -> None:
    # wire directions (a, b, +-1) normalized: |u_z| >= 1 / sqrt(2 * 2.2^2 + 1) = 0.306 by construction (it was
    # drawn in a cube and filtered: hypothesis' health check once failed the test for filtering too much)
    u = np.column_stack([u_lat.reshape(2, 2), u_up])
    u = u / np.linalg.norm(u, axis=1)[:, None]
    base_T_probe = geo.make_T(geo.rotation_from_theta_u(rotvec), t)
    xy = xy.reshape(2, 2)
    pts, dirs = scene(base_T_probe, xy, u)
    L = interaction_matrix(xy[0], xy[1], u[0], u[1])
    # the line's base-frame anchor points are moved along the line: eq. (3) must not depend on them
    pts = pts + np.array([[0.05], [-0.07]]) * dirs
    np.testing.assert_allclose(L @ twist, fd_rate(base_T_probe, pts, dirs, twist), rtol=1e-6, atol=1e-8)


def test_direction_sign_does_not_matter() -> None:
    np.testing.assert_array_equal(
        interaction_matrix(XY[0], XY[1], U[0], U[1]), interaction_matrix(XY[0], XY[1], -U[0], U[1])
    )


@pytest.mark.parametrize("wire", [1, 2])
def test_wire_parallel_to_plane_raises(wire: int) -> None:
    u = U.copy()
    u[wire - 1] = unit([0.6, 0.8, 0.0])
    with pytest.raises(WireParallelToImageError, match=f"wire {wire} is parallel") as info:
        interaction_matrix(XY[0], XY[1], u[0], u[1])
    assert info.value.wire == wire
    assert isinstance(info.value, ValueError)


def test_rank_drops_to_three_when_points_join() -> None:
    """Paper sec. III: rank 4 in general, 3 when P1 = P2."""
    assert np.linalg.matrix_rank(interaction_matrix(XY[0], XY[1], U[0], U[1])) == 4
    assert np.linalg.matrix_rank(interaction_matrix(XY[0], XY[0], U[0], U[1])) == 3


def test_pseudo_inverse_rank4_is_moore_penrose() -> None:
    L = interaction_matrix(XY[0], XY[1], U[0], U[1])
    Lp = pseudo_inverse(L, 4)
    assert Lp.shape == (6, 4)
    np.testing.assert_allclose(Lp, np.linalg.pinv(L), atol=1e-12)
    np.testing.assert_allclose(L @ Lp, np.eye(4), atol=1e-12)


def test_pseudo_inverse_rank3_is_truncated_svd() -> None:
    L = interaction_matrix(XY[0], XY[1], U[0], U[1])
    U_, s, Vt = np.linalg.svd(L, full_matrices=False)
    L3 = (U_[:, :3] * s[:3]) @ Vt[:3]
    Lp = pseudo_inverse(L, 3)
    assert np.linalg.matrix_rank(Lp) == 3
    np.testing.assert_allclose(Lp, np.linalg.pinv(L3), atol=1e-10)
    P = Lp @ L  # orthogonal projector onto the 3 retained right singular vectors
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    np.testing.assert_allclose(P @ P, P, atol=1e-12)
    assert np.trace(P) == pytest.approx(3.0)


def test_pseudo_inverse_of_joined_points_is_finite() -> None:
    """At rank 4 a rank-3 L would divide by ~0; the rcond guard drops the null singular value."""
    L = interaction_matrix(XY[0], XY[0], U[0], U[1])
    np.testing.assert_allclose(pseudo_inverse(L, 4), np.linalg.pinv(L), atol=1e-9)


@pytest.mark.parametrize("rank", [2, 5, 3.5])
def test_pseudo_inverse_bad_rank(rank) -> None:
    with pytest.raises(ValueError, match="rank must be 3 or 4"):
        pseudo_inverse(np.eye(4, 6), rank)


@pytest.mark.parametrize(
    ("d_px", "threshold", "rank"),
    [(0.0, 5.0, 3), (5.0, 5.0, 3), (5.01, 5.0, 4), (40.0, 5.0, 4), (8.0, 10.0, 3)],
)
def test_choose_rank(d_px: float, threshold: float, rank: int) -> None:
    direction = unit([3.0, 4.0])
    pts = np.array([[144.0, 384.0], [144.0, 384.0] + d_px * direction])
    assert choose_rank(pts, threshold_px=threshold) == rank
