"""Paper section IV model of two fused wire sections: equal disks of radius r, centers 2 d_c apart.

The k-means split of the fused blob gives two truncated disks of area A whose centroids are d_m from the
midpoint. With t = d_c / r:  f(r, d_c) = d_c sqrt(r^2 - d_c^2) + r^2 arctan(d_c / sqrt(r^2 - d_c^2))
+ pi r^2 / 2 - A = 0  and  g(r, d_c) = 2 (r^2 - d_c^2)^(3/2) / (3 A) + d_c - d_m = 0.
f gives r^2 = A / a(t) in closed form, which turns g into one equation in t solved by Newton-Raphson.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

_T_TABLE = np.linspace(0.0, 1.0, 1025)


def _a(t: float | np.ndarray) -> float | np.ndarray:
    """Truncated-disk area over r^2: pi/2 + t sqrt(1-t^2) + arcsin t."""
    s = np.sqrt(np.maximum(1.0 - t * t, 0.0))
    return np.pi / 2 + t * s + np.arcsin(np.clip(t, -1.0, 1.0))


def _h(t: float | np.ndarray) -> float | np.ndarray:
    """d_m / sqrt(A) as a function of t = d_c / r: increasing from 4/(3 pi sqrt(pi/2)) to 1/sqrt(pi)."""
    s2 = np.maximum(1.0 - t * t, 0.0)
    a = _a(t)
    return (t + (2.0 / 3.0) * s2**1.5 / a) / np.sqrt(a)


def _h1(t: float) -> float:
    """Scalar ``_h`` with ``math`` (the Newton iterations' hot path)."""
    s = math.sqrt(max(1.0 - t * t, 0.0))
    a = math.pi / 2 + t * s + math.asin(min(max(t, -1.0), 1.0))
    return (t + (2.0 / 3.0) * s**3 / a) / math.sqrt(a)


def _dh(t: float) -> float:
    """Derivative of ``_h``, using a'(t) = 2 sqrt(1 - t^2) (finite on the whole of [0, 1])."""
    s = math.sqrt(max(1.0 - t * t, 0.0))
    a = math.pi / 2 + t * s + math.asin(min(max(t, -1.0), 1.0))
    m = t + (2.0 / 3.0) * s**3 / a
    dm = 1.0 - 2.0 * t * s / a - (4.0 / 3.0) * s**4 / (a * a)
    return dm / math.sqrt(a) - m * s / a**1.5


_H_TABLE = _h(_T_TABLE)
H_OVERLAPPED = float(_H_TABLE[0])  # d_m / sqrt(A) of one disk cut in two halves (d_c = 0)
H_TOUCHING = float(_H_TABLE[-1])  # d_m / sqrt(A) of two full disks just touching (d_c = r)


def truncated_disks(r: float, d_c: float) -> tuple[float, float]:
    """Forward model: k-means half area A and half-distance d_m for two disks of radius r, 2 d_c apart."""
    t = min(max(d_c / r, 0.0), 1.0)
    area = r * r * float(_a(t))
    return area, r * float(_h(t)) * math.sqrt(float(_a(t)))


def residuals(r: float, d_c: float, area: float, d_m: float) -> tuple[float, float]:
    """The paper's f(r, d_c) and g(r, d_c) (zero at the solution); valid for 0 <= d_c <= r."""
    s = math.sqrt(max(r * r - d_c * d_c, 0.0))
    f = d_c * s + r * r * math.atan2(d_c, s) + r * r * math.pi / 2 - area
    g = 2.0 * s**3 / (3.0 * area) + d_c - d_m
    return f, g


@dataclass(frozen=True, slots=True)
class FusedSolution:
    """Radius and center half-distance of two fused equal disks, and how they were obtained."""

    r_px: float
    d_c_px: float
    status: str  # "newton", "bracketed", "overlapped" (d_c clamped to 0) or "touching" (d_c = d_m)


def solve_fused(area_px: float, d_m_px: float, tol: float = 1e-10) -> FusedSolution:
    """Solve f = g = 0 for (r, d_c) from the half-blob area A and centroid half-distance d_m; never NaN.

    Below the fully overlapped ratio d_c is 0; above the just-touching ratio the halves are whole disks
    and their centroids are the centers (d_c = d_m), which keeps the estimate continuous at both ends.
    """
    if not (area_px > 0.0 and math.isfinite(area_px) and math.isfinite(d_m_px)):
        raise ValueError(f"need a positive finite area and a finite d_m, got A={area_px!r}, d_m={d_m_px!r}")
    d_m = max(d_m_px, 0.0)
    rho = d_m / math.sqrt(area_px)
    if rho <= H_OVERLAPPED:
        return FusedSolution(math.sqrt(area_px / (math.pi / 2)), 0.0, "overlapped")
    if rho >= H_TOUCHING:
        return FusedSolution(math.sqrt(area_px / math.pi), d_m, "touching")
    t = float(np.interp(rho, _H_TABLE, _T_TABLE))  # within ~1e-6 of the root: Newton needs 1-2 steps
    status = "newton"
    for _ in range(20):  # Newton-Raphson on the scalar (math) h and h': no numpy call per step
        step = (_h1(t) - rho) / _dh(t)
        t -= step
        if abs(step) < tol:
            break
    else:
        t = math.nan
    if not 0.0 <= t <= 1.0:
        t = brentq(lambda t: _h1(t) - rho, 0.0, 1.0, xtol=tol)
        status = "bracketed"
    s = math.sqrt(max(1.0 - t * t, 0.0))
    r = math.sqrt(area_px / (math.pi / 2 + t * s + math.asin(min(t, 1.0))))
    return FusedSolution(r, t * r, status)
