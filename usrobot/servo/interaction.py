"""Interaction matrix of the cross-wire visual features (paper eq. (3)), its pseudo-inverse and rank choice.

Convention (checked against finite differences of the true geometry in tests/test_interaction.py): the
twist ``(v, w)`` multiplying ``L`` is the velocity of the probe frame with respect to the (fixed) robot base,
expressed in the probe frame, with ``v`` the velocity of the probe origin: the body twist ``xi`` such that
``d/dt base_T_probe = base_T_probe @ hat(xi)`` (``geometry.integrate_body_twist``). With this convention the
matrix printed in the paper is exact; no sign change is needed.
"""

from __future__ import annotations

import math

import numpy as np

#: Smallest ``|u_z| / ||u||`` accepted: below it the wire is treated as lying in the image plane.
MIN_UZ = 1e-6


class WireParallelToImageError(ValueError):
    """A wire has no component along the probe z axis: its intersection with the image plane is undefined."""

    def __init__(self, wire: int, u: np.ndarray) -> None:
        self.wire = wire
        super().__init__(
            f"wire {wire} is parallel to the image plane (u = {np.array2string(np.asarray(u), precision=4)}, "
            f"|u_z|/|u| < {MIN_UZ:g}): interaction matrix (eq. 3) undefined"
        )


def interaction_matrix(p1: np.ndarray, p2: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Eq. (3): (4, 6) matrix ``L`` with ``ds/dt = L @ (v, w)``, ``s = (x1, y1, x2, y2)``.

    ``p1, p2``: ``(x, y)`` of the points in the probe frame (m); ``u1, u2``: the wires' directions in the
    probe frame (only the ratios ``u_x/u_z``, ``u_y/u_z`` enter: the sign of ``u`` is free). The twist
    is the probe's body twist (module docstring). Raises ``WireParallelToImageError`` (a ``ValueError``) when
    a wire lies in the image plane.
    """
    L = np.empty((4, 6))
    for i, (p, u) in enumerate(((p1, u1), (p2, u2))):
        x, y = float(p[0]), float(p[1])
        ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
        if not abs(uz) > MIN_UZ * math.sqrt(ux * ux + uy * uy + uz * uz):
            raise WireParallelToImageError(i + 1, u)
        a = ux / uz
        b = uy / uz
        L[2 * i] = (-1.0, 0.0, a, a * y, -a * x, y)
        L[2 * i + 1] = (0.0, -1.0, b, b * y, -b * x, -x)
    return L


def pseudo_inverse(L: np.ndarray, rank: int, rcond: float = 1e-12) -> np.ndarray:
    """(6, 4) Moore-Penrose pseudo-inverse of ``L`` by SVD truncated to ``rank`` (3 or 4) singular values.

    Singular values below ``rcond * s_max`` are dropped too, so a degenerate ``L`` never divides by ~0.
    """
    if rank not in (3, 4):
        raise ValueError(f"rank must be 3 or 4, got {rank!r}")
    U, s, Vt = np.linalg.svd(L, full_matrices=False)
    r = min(rank, int(np.count_nonzero(s > rcond * s[0])))
    return (Vt[:r].T / s[:r]) @ U[:, :r].T


def choose_rank(points_px: np.ndarray, threshold_px: float = 5.0) -> int:
    """Rank used for ``L+`` (paper sec. V.B): 3 when the two image points are close, else 4.

    Close: the two image points ``(2, 2)`` (pixels) within ``threshold_px`` of each other (distance <=
    threshold)."""
    p = np.asarray(points_px, dtype=float)
    d = math.hypot(p[0, 0] - p[1, 0], p[0, 1] - p[1, 1])
    return 3 if d <= threshold_px else 4
