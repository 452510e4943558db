"""On-line estimation of a wire's direction by recursive least squares in the robot base frame (eqs. 10-15).

The wire is ``x = a z + c``, ``y = b z + d`` in base coordinates, ``theta = (a, b, c, d)``; each measured
intersection point ``(x, y, z)`` gives ``Y = (x, y) = Phi^T theta``, ``Phi^T = [[z, 0, 1, 0], [0, z, 0, 1]]``.
"""

from __future__ import annotations

import logging
import math

import numpy as np

log = logging.getLogger(__name__)

#: Smallest angle (deg) between an estimated wire and the image plane that ``direction_probe`` accepts. A
#: wire must cross the image plane to be seen, and a phantom is set up so that it crosses it steeply; an
#: estimate this flat comes from points that move sideways more than in depth (the probe slides with a
#: wrong pixel scale: the apparent point follows it), and at 0 deg eq. (3) is undefined. Below it the
#: estimator goes back to its prior and learns again. 5, not 10: flat but usable estimates (9-10 deg) were
#: seen to converge in the worlds benchmark, and a reset there cost one lab its campaign; the degenerate
#: ones run on down to 0 within a few frames.
MIN_ELEVATION_DEG = 5.0


def points_to_base(xy_probe_m: np.ndarray, base_T_probe: np.ndarray) -> np.ndarray:
    """Probe-frame image points ``(x, y)`` (m) to base-frame 3-D points (eq. (1) with ``z = 0``).

    Shape (N, 2) or (2,) to (N, 3) or (3,). ``base_T_probe = base_T_ee @ ee_T_probe`` from the measured pose and the
    current spatial parameters."""
    xy = np.asarray(xy_probe_m, dtype=float)
    return xy @ base_T_probe[:3, :2].T + base_T_probe[:3, 3]


class LineEstimator:
    """Recursive least squares of eqs. (13)-(14) for one wire, ``F[0] = f0 I4``, ``theta[0] = theta0``.

    ``forgetting`` (mu in (0, 1]) generalises eq. (14) to ``F[k]^-1 = mu F[k-1]^-1 + Phi Phi^T``; the paper's
    estimator is ``mu = 1`` (the default). ``F`` is updated in covariance form (matrix inversion lemma, 2x2).

    A degenerate estimate never reaches the servo: an update that is not finite (a non-finite point, a
    numerical failure) is undone by a reset to the prior, and so is an estimate that ``direction_probe`` finds
    within ``min_elevation_deg`` of the image plane. ``resets`` counts them, ``last_reset`` says why.
    """

    def __init__(
        self, theta0: np.ndarray, f0: float, forgetting: float = 1.0, min_elevation_deg: float = MIN_ELEVATION_DEG
    ) -> None:
        theta0 = np.asarray(theta0, dtype=float)
        if theta0.shape != (4,) or not np.all(np.isfinite(theta0)):
            raise ValueError(f"theta0 must be 4 finite numbers (a, b, c, d), got {theta0!r}")
        if not (np.isfinite(f0) and f0 > 0):
            raise ValueError(f"f0 must be a finite number > 0, got {f0!r}")
        if not (0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        if not (0.0 <= min_elevation_deg < 90.0):
            raise ValueError(f"min_elevation_deg must be in [0, 90), got {min_elevation_deg!r}")
        self._min_uz = math.sin(math.radians(min_elevation_deg))
        self.resets = 0
        self.last_reset: str | None = None
        self._theta0 = theta0.copy()
        self._f0 = float(f0)
        self._mu = float(forgetting)
        self._phi = np.zeros((4, 2))
        self._phi[2, 0] = self._phi[3, 1] = 1.0
        self.reset()

    def reset(self) -> None:
        """Back to ``theta0`` and ``F = f0 I4``; the number of updates to 0."""
        self._theta = self._theta0.copy()
        self._F = self._f0 * np.eye(4)
        self.n_updates = 0

    @property
    def theta(self) -> np.ndarray:
        """Current estimate ``(a, b, c, d)`` (a copy)."""
        return self._theta.copy()

    @property
    def F(self) -> np.ndarray:
        """Current covariance matrix ``F[k]`` (4x4, symmetric positive definite; a copy)."""
        return self._F.copy()

    def _reset_after(self, why: str) -> None:
        """Back to the prior after a degenerate estimate, counted and logged (``resets``, ``last_reset``)."""
        self.resets += 1
        self.last_reset = why
        log.warning("wire estimate reset to its prior (%d so far): %s", self.resets, why)
        self.reset()

    def update(self, point_base_m: np.ndarray) -> None:
        """One step of eqs. (13)-(14) with a measured point ``(x, y, z)`` of the wire, base frame (m).

        A non-finite point is skipped; a step that leaves the estimate or ``F`` non-finite resets to the prior.
        """
        x, y, z = float(point_base_m[0]), float(point_base_m[1]), float(point_base_m[2])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return
        phi = self._phi
        phi[0, 0] = phi[1, 1] = z
        F = self._F
        Fphi = F @ phi  # (4, 2)
        S = phi.T @ Fphi  # (2, 2) = Phi^T F Phi
        s00 = S[0, 0] + self._mu
        s11 = S[1, 1] + self._mu
        s01 = 0.5 * (S[0, 1] + S[1, 0])
        det = s00 * s11 - s01 * s01
        Sinv = np.array([[s11, -s01], [-s01, s00]]) / det
        K = Fphi @ Sinv  # = F[k] Phi (eq. 13 gain)
        t = self._theta
        r0 = x - (z * t[0] + t[2])
        r1 = y - (z * t[1] + t[3])
        t += K[:, 0] * r0 + K[:, 1] * r1
        F -= K @ Fphi.T
        if self._mu != 1.0:
            F /= self._mu
            # with forgetting and no excitation (probe held still) F grows by 1/mu per update and would
            # overflow within the hour; bound its trace at 1000 times the prior's
            tr = F[0, 0] + F[1, 1] + F[2, 2] + F[3, 3]
            if tr > 4e3 * self._f0:
                F *= 4e3 * self._f0 / tr
        F += F.T
        F *= 0.5
        self.n_updates += 1
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(F))):
            self._reset_after(f"numerical failure at update {self.n_updates} (non-finite estimate)")

    def plane_point(self, base_T_probe: np.ndarray) -> np.ndarray | None:
        """Where the estimated line cuts the image plane ``z = 0`` of ``base_T_probe``, as probe-frame ``(x, y)``.

        In m; None for a line parallel to the plane."""
        a, b, c, d = self._theta.tolist()
        u = np.array([a, b, 1.0])
        n, o = base_T_probe[:3, 2], base_T_probe[:3, 3]
        den = float(n @ u)
        if abs(den) < 1e-9:
            return None
        p0 = np.array([c, d, 0.0])
        p = p0 + (float(n @ (o - p0)) / den) * u
        return base_T_probe[:3, :2].T @ (p - o)

    def direction_base(self) -> np.ndarray:
        """Eq. (15): unit direction ``(a, b, 1) / ||(a, b, 1)||`` of the wire in the base frame (+z sense)."""
        d = np.array([self._theta[0], self._theta[1], 1.0])
        return d / np.sqrt(d @ d)

    def direction_probe(self, base_R_probe: np.ndarray) -> np.ndarray:
        """Eq. (15): the unit direction in the probe frame, ``probe_R_base @ u0``.

        An estimate within ``min_elevation_deg`` of the image plane (``|u_z| < sin``) is degenerate: the
        estimator resets to its prior first and the prior's direction is returned (the servo goes on with it
        while the estimator learns again).
        """
        u = base_R_probe.T @ self.direction_base()
        if abs(u[2]) < self._min_uz:
            elevation = math.degrees(math.asin(min(abs(float(u[2])), 1.0)))
            self._reset_after(
                f"estimate {elevation:.2g} deg from the image plane (u_probe = {np.round(u, 4).tolist()}, "
                f"after {self.n_updates} updates)"
            )
            u = base_R_probe.T @ self.direction_base()
        return u
