"""Rigid-body geometry on scipy.spatial.transform: homogeneous transforms, theta-u, Euler X-Y-Z, eq. (9).

Transforms are 4x4 arrays named ``a_T_b``: they map points from frame b to frame a.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

#: ``theta_u_fast`` hands rotations within about 26 deg of a half turn (cos theta < -0.9) to scipy: there the
#: antisymmetric part of R, which the closed form reads, loses precision.
_NEAR_HALF_TURN_COS = -0.9


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a 3-vector translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse rigid transform ``b_T_a`` (exact, without a general matrix inverse)."""
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    out = np.zeros_like(a_T_b, dtype=float)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) or (3,) points from frame b to frame a."""
    p = np.asarray(points_b, dtype=float)
    return p @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` such that ``[v]x @ w == v x w``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def theta_u(R: np.ndarray) -> np.ndarray:
    """Theta-u (rotation vector, rad) of a rotation matrix: axis u times angle theta."""
    return Rotation.from_matrix(R).as_rotvec()


def theta_u_fast(R: np.ndarray) -> np.ndarray:
    """``theta_u`` in closed form, for per-frame paths (scipy's general conversion only near a half turn)."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    cos = 0.5 * (a + e + i - 1.0)
    if cos < _NEAR_HALF_TURN_COS:
        return theta_u(R)
    x, y, z = h - f, c - g, d - b  # 2 sin(theta) u
    s = 0.5 * math.sqrt(x * x + y * y + z * z)
    k = 0.5 * math.atan2(s, cos) / s if s > 1e-12 else 0.5
    return np.array([k * x, k * y, k * z])


def rotation_from_theta_u(thetau: np.ndarray) -> np.ndarray:
    """Rotation matrix of a theta-u vector (rad)."""
    return Rotation.from_rotvec(np.asarray(thetau, dtype=float)).as_matrix()


def euler_xyz_to_matrix(angles_rad: np.ndarray) -> np.ndarray:
    """``R = Rx(a) @ Ry(b) @ Rz(c)`` (intrinsic X-Y-Z, scipy ``'XYZ'``)."""
    return Rotation.from_euler("XYZ", np.asarray(angles_rad, dtype=float)).as_matrix()


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Angles ``(a, b, c)`` (rad) with ``R = Rx(a) @ Ry(b) @ Rz(c)``."""
    return Rotation.from_matrix(R).as_euler("XYZ")


def twist_transform(a_T_b: np.ndarray) -> np.ndarray:
    """6x6 matrix of eq. (9), ``[[R, [t]x R], [0, R]]``: a twist in frame b to the same motion in frame a.

    The twist (v, w) is expressed in frame b, at b's origin; the result in frame a at a's origin."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    W = np.zeros((6, 6))
    W[:3, :3] = R
    W[:3, 3:] = skew(t) @ R
    W[3:, 3:] = R
    return W


def integrate_body_twist(a_T_b: np.ndarray, twist_b: np.ndarray, dt_s: float) -> np.ndarray:
    """Pose after moving for ``dt_s`` with a constant twist expressed in the moving frame b (exact SE(3) exp)."""
    return a_T_b @ se3_exp(np.asarray(twist_b, dtype=float) * dt_s)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of a twist ``(v, w)`` (already multiplied by time) as a 4x4 transform."""
    v = xi[:3]
    w = xi[3:]
    th = float(np.linalg.norm(w))
    R = Rotation.from_rotvec(w).as_matrix()
    if th < 1e-9:
        V = np.eye(3) + 0.5 * skew(w)
    else:
        K = skew(w / th)
        V = np.eye(3) + (1 - np.cos(th)) / th * K + (th - np.sin(th)) / th * (K @ K)
    return make_T(R, V @ v)


def rigidity_error(R: np.ndarray) -> float:
    """Max abs entry of ``R^T R - I`` plus ``|det R - 1|``: how far a 3x3 matrix is from a rotation."""
    R = np.asarray(R, dtype=float)
    return float(np.max(np.abs(R.T @ R - np.eye(3))) + abs(np.linalg.det(R) - 1.0))
