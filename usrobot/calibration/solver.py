"""Detmer point-phantom spatial calibration (paper sec. II, eq. (2)).

Every sample i is a flange pose ``base_T_ee_i`` and the pixel ``(u_i, v_i)`` where the fixed phantom point is
seen. Eq. (2) written in the base frame:

    p = R_i (R (x_i, y_i, 0) + t) + t_i,    x_i = (u_i - u0) Sx,  y_i = (v_i - v0) Sy

with ``(R_i, t_i)`` from ``base_T_ee_i``. The unknowns are Sx, Sy, ``ee_T_probe = (R, t)`` and the point p in
the base frame (11 in all). The solver initialises from the closed-form linear least-squares solution and
refines with ``scipy.optimize.least_squares``; residuals are the 3-D vectors from p to each sample's point.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from usrobot.interfaces import UsrobotError
from usrobot.spatial import PixelRC, SpatialCalibration

#: Fewest samples accepted. Each sample gives 3 equations; the linear initialisation has 12 unknowns and the
#: refinement 11, so 4 samples would fit any data exactly. 6 samples (18 equations) leave 7 redundant
#: equations, so that the residual and the parameter standard deviations mean something.
MIN_SAMPLES = 6

#: Smallest peak-to-peak spread of the target pixels along each image axis: below it the scale of that axis
#: is determined by rounding noise only (a spread just above it gives a weak-pose-set warning).
MIN_PIXEL_SPREAD_PX = 1.0

#: Robust losses accepted (those of ``scipy.optimize.least_squares``), applied to each residual component.
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

#: Condition number (column-normalised Jacobian) above which the pose set is reported as weak. Well spread
#: pose sets give 10-30 (the real cross-wire data: 10; random tilts up to 15 deg: ~25); tilts of only
#: about 3 deg, or rotations about a single axis plus tracker noise, go above 100.
COND_WARN = 100.0
#: Above this condition number the problem is treated as rank deficient: an error, not an answer.
COND_RANK_DEFICIENT = 1e8
#: A sample farther from the point than this many robust RMS distances (1.126 x the median distance, which
#: equals the RMS for Gaussian residuals) is reported as a possible outlier.
OUTLIER_RMS_FACTOR = 5.0

#: Internal parameter order; ``rot_probe_*`` is a rotation increment about the probe frame's axes.
_PARAM_NAMES = (
    "sx_m_per_px",
    "sy_m_per_px",
    "tx_m",
    "ty_m",
    "tz_m",
    "rot_probe_x",
    "rot_probe_y",
    "rot_probe_z",
    "px_m",
    "py_m",
    "pz_m",
)
#: Names of the reported standard deviations (Euler angles instead of the rotation increment).
STD_NAMES = (
    "sx_m_per_px",
    "sy_m_per_px",
    "tx_m",
    "ty_m",
    "tz_m",
    "euler_a_deg",
    "euler_b_deg",
    "euler_c_deg",
    "px_m",
    "py_m",
    "pz_m",
)


class CalibrationError(UsrobotError):
    """The calibration data cannot give a trustworthy answer (too few, malformed or degenerate samples)."""


class CalibrationWarning(UserWarning):
    """The calibration was computed but some parameters are poorly determined or samples look wrong."""


@dataclass(frozen=True)
class PointPhantomResult:
    """Result of ``solve_point_phantom``: the calibration, the phantom point, residuals and uncertainties."""

    calibration: SpatialCalibration
    ee_T_probe: np.ndarray
    point_base_m: np.ndarray
    residuals_m: np.ndarray
    distances_m: np.ndarray
    rms_residual_m: float
    std: dict[str, float]
    condition_number: float
    n_samples: int
    loss: str
    nfev: int
    warnings: list[str] = field(default_factory=list)

    def to_json_dict(self) -> dict[str, Any]:
        """The ``calibration.json`` fields (plain JSON types); SpatialCalibration fields at the top level."""
        out: dict[str, Any] = self.calibration.model_dump(mode="json")
        out.update(
            ee_T_probe=self.ee_T_probe.tolist(),
            point_base_m=self.point_base_m.tolist(),
            rms_residual_mm=self.rms_residual_m * 1e3,
            distances_mm=(self.distances_m * 1e3).tolist(),
            std=dict(self.std),
            n_samples=self.n_samples,
            condition_number=self.condition_number,
            loss=self.loss,
            warnings=list(self.warnings),
        )
        return out


def solve_point_phantom(
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
    initial: SpatialCalibration,
    *,
    loss: str = "linear",
    f_scale_m: float = 1e-3,
    rigidity_tol: float = 5e-3,
) -> PointPhantomResult:
    """Solve eq. (2) for Sx, Sy, ``ee_T_probe`` and the phantom point from (N, 4, 4) poses and (N, 2) pixels.

    All lengths in metres (convert tracker millimetres first). Pixels and the image center are ``(row, col)``.
    The start is the closed-form linear solution, so ``initial`` does not steer the result: it only breaks
    ties inside the null space when the linear system is rank deficient, and is the starting point when the
    linear solution is unusable (image axes vanish or come out parallel); both are reported in ``.warnings``.
    ``loss``/``f_scale_m`` select a robust loss on each residual component (``f_scale_m`` = inlier scale).
    Raises ``CalibrationError`` on too few samples, non-finite or non-rigid poses (``rigidity_tol``, see
    ``geometry.rigidity_error``) and rank-deficient pose sets; weak pose sets give a ``CalibrationWarning``.
    """
    T, px, center = _validate(base_T_ee, pixels_px, image_center_px, loss, f_scale_m, rigidity_tol)
    Ri = T[:, :3, :3]
    ti = T[:, :3, 3]
    d = px - center
    notes: list[str] = []

    x0, R0 = _linear_start(Ri, ti, d, initial, notes)
    fit = least_squares(
        _fun,
        x0,
        jac=_jac,
        args=(R0, Ri, ti, d),
        method="trf",
        x_scale="jac",
        loss=loss,
        f_scale=f_scale_m,
        ftol=1e-14,
        xtol=1e-14,
        gtol=1e-14,
    )
    if fit.status <= 0:
        notes.append(f"least squares stopped without converging: {fit.message}")

    sx, sy, t, R, p = _canonical(fit.x, R0)
    if sx <= 0.0 or sy <= 0.0 or not np.all(np.isfinite(fit.x)):
        raise CalibrationError(f"solver reached an invalid point (Sx={sx:.3g}, Sy={sy:.3g} m/px)")
    ee_T_probe = np.eye(4)
    ee_T_probe[:3, :3] = R
    ee_T_probe[:3, 3] = t
    try:
        calibration = SpatialCalibration.from_transform(ee_T_probe, sx, sy)
    except ValidationError as exc:
        raise CalibrationError(
            f"solved scales Sx={sx:.4g}, Sy={sy:.4g} m/px are outside (0, 0.01): are the poses in metres "
            f"(a tracker in mm must be converted)? ({exc.errors()[0]['msg']})"
        ) from exc

    # Statistics at the canonical solution, with the rotation increment re-centred there (delta = 0).
    xs = np.concatenate([[sx, sy], t, np.zeros(3), p])
    res = _fun(xs, R, Ri, ti, d).reshape(-1, 3)
    J = _jac(xs, R, Ri, ti, d)
    w = _loss_weights(res.ravel(), loss, f_scale_m)
    cond, std, weak_msgs = _uncertainty(J, res.ravel(), w, R)
    notes.extend(weak_msgs)

    dist = np.linalg.norm(res, axis=1)
    rms = float(np.sqrt(np.mean(dist**2)))
    _outlier_notes(dist, loss, f_scale_m, notes)
    for msg in notes:
        warnings.warn(msg, CalibrationWarning, stacklevel=2)
    return PointPhantomResult(
        calibration=calibration,
        ee_T_probe=ee_T_probe,
        point_base_m=p,
        residuals_m=res,
        distances_m=dist,
        rms_residual_m=rms,
        std=std,
        condition_number=cond,
        n_samples=len(T),
        loss=loss,
        nfev=int(fit.nfev),
        warnings=notes,
    )


def _validate(
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
    loss: str,
    f_scale_m: float,
    rigidity_tol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check shapes, finiteness and rigidity; return float arrays (poses, pixels, center)."""
    if loss not in LOSSES:
        raise CalibrationError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    if not (math.isfinite(f_scale_m) and f_scale_m > 0):
        raise CalibrationError(f"f_scale_m must be a positive finite number, got {f_scale_m!r}")
    if not (math.isfinite(rigidity_tol) and rigidity_tol > 0):
        raise CalibrationError(f"rigidity_tol must be a positive finite number, got {rigidity_tol!r}")
    T = np.asarray(base_T_ee, dtype=float)
    px = np.asarray(pixels_px, dtype=float)
    c = image_center_px.as_array() if isinstance(image_center_px, PixelRC) else image_center_px
    center = np.asarray(c, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"base_T_ee must have shape (N, 4, 4), got {T.shape}")
    if px.ndim != 2 or px.shape[1] != 2:
        raise CalibrationError(f"pixels_px must have shape (N, 2) as (row, col), got {px.shape}")
    if len(T) != len(px):
        raise CalibrationError(f"{len(T)} poses but {len(px)} pixels")
    if center.shape != (2,) or not np.all(np.isfinite(center)):
        raise CalibrationError(f"image_center_px must be a finite (row, col) pair, got {center.tolist()}")
    if len(T) < MIN_SAMPLES:
        raise CalibrationError(
            f"{len(T)} samples, at least {MIN_SAMPLES} needed: each gives 3 equations for 11 unknowns, "
            f"and redundancy is needed to estimate the residual and the uncertainties (the paper used 20)"
        )
    bad_T = np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))
    if bad_T.size:
        raise CalibrationError(f"sample {bad_T[0]}: base_T_ee has non-finite entries (NaN or inf)")
    bad_px = np.flatnonzero(~np.all(np.isfinite(px), axis=1))
    if bad_px.size:
        raise CalibrationError(f"sample {bad_px[0]}: pixel has non-finite entries {px[bad_px[0]].tolist()}")
    bottom = np.max(np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])), axis=1)
    bad_b = np.flatnonzero(bottom > 1e-9)
    if bad_b.size:
        raise CalibrationError(
            f"sample {bad_b[0]}: base_T_ee bottom row is {T[bad_b[0], 3].tolist()}, expected [0, 0, 0, 1]"
        )
    spread = np.ptp(px, axis=0)
    for k, (axis, scale) in enumerate((("row", "Sx"), ("column", "Sy"))):
        if spread[k] < MIN_PIXEL_SPREAD_PX:
            raise CalibrationError(
                f"all samples on the same image {axis} (spread {spread[k]:.3g} px < "
                f"{MIN_PIXEL_SPREAD_PX:g} px): {scale} is not determined; spread the targets over the image"
            )
    err = rigidity_errors(T[:, :3, :3])
    worst = int(np.argmax(err))
    if err[worst] > rigidity_tol:
        n_bad = int(np.count_nonzero(err > rigidity_tol))
        raise CalibrationError(
            f"sample {worst}: rotation of base_T_ee is not rigid: rigidity error {err[worst]:.3g} > "
            f"tolerance {rigidity_tol:.3g} (max |R^T R - I| + |det R - 1|; {n_bad} sample(s) over)"
        )
    return T, px, center


def rigidity_errors(R: np.ndarray) -> np.ndarray:
    """``geometry.rigidity_error`` of each of (N, 3, 3) matrices, vectorised."""
    RtR = np.einsum("nji,njk->nik", R, R)
    return np.max(np.abs(RtR - np.eye(3)), axis=(1, 2)) + np.abs(np.linalg.det(R) - 1.0)


def _linear_start(
    Ri: np.ndarray, ti: np.ndarray, d: np.ndarray, initial: SpatialCalibration, notes: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form start: eq. (2) is linear in (Sx r1, Sy r2, t, p); returns (x0 with zero increment, R0)."""
    n = len(Ri)
    A = np.empty((n, 3, 12))
    A[:, :, 0:3] = Ri * d[:, 0, None, None]
    A[:, :, 3:6] = Ri * d[:, 1, None, None]
    A[:, :, 6:9] = Ri
    A[:, :, 9:12] = -np.eye(3)
    A = A.reshape(3 * n, 12)
    b = -ti.reshape(-1)
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    As = A / scale
    U, s, Vt = np.linalg.svd(As, full_matrices=False)
    keep = s > s[0] * 1e-10
    z = Vt[keep].T @ ((U[:, keep].T @ b) / s[keep])

    R_init = initial.ee_T_probe()[:3, :3]
    t_init = np.asarray(initial.translation_m, dtype=float)
    w_init = np.column_stack([d[:, 0] * initial.sx_m_per_px, d[:, 1] * initial.sy_m_per_px, np.zeros(n)])
    p_init = np.mean(np.einsum("nij,nj->ni", Ri, w_init @ R_init.T + t_init) + ti, axis=0)
    if not np.all(keep):
        # Rank deficient: pick, among the exact least-squares solutions, the one closest to ``initial``.
        x_init = np.concatenate([initial.sx_m_per_px * R_init[:, 0], initial.sy_m_per_px * R_init[:, 1]])
        z_init = np.concatenate([x_init, t_init, p_init]) / scale
        null = Vt[~keep].T
        z = z + null @ (null.T @ (z_init - z))
        notes.append(
            f"linear initialisation rank deficient ({int(np.count_nonzero(~keep))} null direction(s)); "
            "tie broken with the initial guess"
        )
    x = z / scale
    m1, m2, t, p = x[0:3], x[3:6], x[6:9], x[9:12]
    sx, sy = float(np.linalg.norm(m1)), float(np.linalg.norm(m2))
    usable = sx > 0 and sy > 0 and np.linalg.norm(np.cross(m1 / sx, m2 / sy)) > 0.1
    if not usable:
        notes.append(
            "linear initialisation unusable (image axes vanish or come out parallel); "
            "started from the initial guess"
        )
        return np.concatenate([initial.scales, t_init, np.zeros(3), p_init]), R_init
    # Closest orthonormal pair to the two unit columns (polar decomposition), then r3 = r1 x r2.
    u, _, vt = np.linalg.svd(np.column_stack([m1 / sx, m2 / sy]), full_matrices=False)
    q = u @ vt
    R0 = np.column_stack([q[:, 0], q[:, 1], np.cross(q[:, 0], q[:, 1])])
    return np.concatenate([[sx, sy], t, np.zeros(3), p]), R0


def _rotation(R0: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``R0 exp([delta]x)``: the rotation after an increment about the probe axes."""
    return R0 @ Rotation.from_rotvec(delta).as_matrix()


def _skew_batch(w: np.ndarray) -> np.ndarray:
    """(N, 3) vectors -> (N, 3, 3) cross-product matrices."""
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def _right_jacobian(delta: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): ``exp(delta + e) ~ exp(delta) exp(Jr(delta) e)``."""
    th = float(np.linalg.norm(delta))
    K = _skew_batch(delta)
    if th < 1e-6:
        return np.eye(3) - 0.5 * K + (K @ K) / 6.0
    return np.eye(3) - (1 - math.cos(th)) / th**2 * K + (th - math.sin(th)) / th**3 * (K @ K)


def _fun(x: np.ndarray, R0: np.ndarray, Ri: np.ndarray, ti: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Residuals (3N,): each sample's point in the base frame minus the phantom point p."""
    R = _rotation(R0, x[5:8])
    q_ee = np.outer(d[:, 0] * x[0], R[:, 0]) + np.outer(d[:, 1] * x[1], R[:, 1]) + x[2:5]
    return (np.einsum("nij,nj->ni", Ri, q_ee) + ti - x[8:11]).ravel()


def _jac(x: np.ndarray, R0: np.ndarray, Ri: np.ndarray, ti: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Analytic Jacobian (3N, 11) of ``_fun``."""
    n = len(Ri)
    R = _rotation(R0, x[5:8])
    J = np.empty((n, 3, 11))
    J[:, :, 0] = (Ri @ R[:, 0]) * d[:, 0, None]
    J[:, :, 1] = (Ri @ R[:, 1]) * d[:, 1, None]
    J[:, :, 2:5] = Ri
    w = np.column_stack([d[:, 0] * x[0], d[:, 1] * x[1], np.zeros(n)])
    # d(R w)/d(delta) = -R [w]x Jr(delta)
    J[:, :, 5:8] = -Ri @ (R @ _skew_batch(w) @ _right_jacobian(x[5:8]))
    J[:, :, 8:11] = -np.eye(3)
    return J.reshape(3 * n, 11)


def _canonical(x: np.ndarray, R0: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """(Sx, Sy, t, R, p) with positive scales: a negative scale equals a 180 deg turn of the probe frame."""
    sx, sy = float(x[0]), float(x[1])
    R = _rotation(R0, x[5:8])
    if sx < 0:
        sx, R = -sx, R @ np.diag([-1.0, 1.0, -1.0])
    if sy < 0:
        sy, R = -sy, R @ np.diag([1.0, -1.0, -1.0])
    return sx, sy, x[2:5].copy(), R, x[8:11].copy()


def _loss_weights(r: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """IRLS weights rho'(z), z = (r / f_scale)^2, of scipy's robust losses (1 for the linear loss)."""
    z = (r / f_scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z**2)
    return np.ones_like(r)


def _uncertainty(
    J: np.ndarray, r: np.ndarray, w: np.ndarray, R: np.ndarray
) -> tuple[float, dict[str, float], list[str]]:
    """Condition number, 1-sigma std per parameter (cov = s^2 (J^T W J)^-1) and weak-parameter warnings."""
    sw = np.sqrt(w)
    Jw = J * sw[:, None]
    col = np.linalg.norm(Jw, axis=0)
    col[col == 0] = 1.0  # an all-zero column stays zero: the rank test below reports it
    Js = Jw / col
    _, s, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if cond > COND_RANK_DEFICIENT:
        combos = [_combination(Vt[k]) for k in np.flatnonzero(s < s[0] / COND_RANK_DEFICIENT)]
        raise CalibrationError(
            f"rank-deficient pose set (condition number {cond:.3g}): these combinations are not "
            f"determined: {'; '.join(combos)}. Rotate the probe about at least two different axes and spread "
            "the target pixels over the image"
        )
    m, n = J.shape
    s2 = float(np.sum(w * r**2) / (m - n))
    cov_s = (Vt.T / s**2) @ Vt
    cov = s2 * cov_s / np.outer(col, col)

    # Euler angle std: propagate the rotation-increment covariance through d(euler)/d(delta).
    h = 1e-6
    G = np.empty((3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        diff = Rotation.from_matrix(_rotation(R, e)).as_euler("XYZ") - Rotation.from_matrix(
            _rotation(R, -e)
        ).as_euler("XYZ")
        G[:, k] = (np.mod(diff + np.pi, 2 * np.pi) - np.pi) / (2 * h)
    var = np.diag(cov).copy()
    var[5:8] = np.diag(G @ cov[5:8, 5:8] @ G.T) * np.rad2deg(1.0) ** 2
    std = {name: float(np.sqrt(max(v, 0.0))) for name, v in zip(STD_NAMES, var, strict=True)}

    notes = []
    if cond > COND_WARN:
        combos = [_combination(Vt[k]) for k in np.flatnonzero(s < s[0] / COND_WARN)]
        notes.append(
            f"weak pose set (condition number {cond:.3g} > {COND_WARN:.0g}): poorly determined "
            f"{'; '.join(combos)}. Add poses with more rotation about two different axes"
        )
    return cond, std, notes


def _combination(v: np.ndarray) -> str:
    """A right singular vector as a readable combination of the parameters it mixes."""
    terms = [f"{v[i]:+.2f} {_PARAM_NAMES[i]}" for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.2]
    return " ".join(terms)


def _outlier_notes(dist: np.ndarray, loss: str, f_scale: float, notes: list[str]) -> None:
    """Report samples far from the point: down-weighted ones (robust loss) or suspects (linear loss)."""
    if loss == "linear":
        robust_rms = 1.126 * float(np.median(dist))
        # Below 1 nm the residuals are rounding noise, not a distribution to find outliers in.
        far = np.flatnonzero(dist > OUTLIER_RMS_FACTOR * max(robust_rms, 1e-9))
        if far.size:
            notes.append(
                f"possible outliers: sample(s) {far.tolist()} lie more than {OUTLIER_RMS_FACTOR:g}x the "
                f"robust RMS distance ({robust_rms * 1e3:.3g} mm) from the point; consider loss='soft_l1'"
            )
    else:
        far = np.flatnonzero(dist > 3.0 * f_scale)
        if far.size:
            notes.append(
                f"robust loss {loss!r} down-weighted {far.size} sample(s) farther than 3 f_scale "
                f"({3e3 * f_scale:.3g} mm): {far.tolist()}"
            )
