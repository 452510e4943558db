"""Detmer point-phantom spatial calibration (paper sec. II, eq. (2)).

Every sample i is a flange pose ``base_T_ee_i`` and the pixel ``(u_i, v_i)`` where the fixed phantom point is
seen. Eq. (2) written in the base frame:

    p = R_i (R (x_i, y_i, 0) + t) + t_i,    x_i = (u_i - u0) Sx,  y_i = (v_i - v0) Sy

with ``(R_i, t_i)`` from ``base_T_ee_i``. The unknowns are Sx, Sy, ``ee_T_probe = (R, t)`` and the point p in
the base frame (11 in all). The solver initialises from the closed-form linear least-squares solution and
refines with ``scipy.optimize.least_squares``; residuals are the 3-D vectors from p to each sample's point.

Noise model. Cross-wire samples are not isotropic: the servo stops with the image plane a few tens of
micrometres off the crossing (inside the fusion deadband the sections' midpoint is steered, not their
separation), and the midpoint of the two sections is then off the crossing along the wires' mean direction,
a direction fixed in the base frame; across it the error is the extractor's (about 0.02 px). Least squares
with one isotropic scale lets that one direction leak into t and R and gives 1-sigma values 2-5 times too
small. With ``noise="anisotropic"`` (the default from ``MIN_SAMPLES_ANISOTROPIC`` samples on) the residual
covariance is a full 3x3 matrix in the base frame, estimated robustly from the residuals and iterated with the
fit (feasible generalised least squares). Whatever the model, the 1-sigma values are a sandwich covariance
(one cluster per sample, leverage-corrected), which stays honest when the weighting is not the noise's.

Outliers: a sample the fit does not explain is listed in ``PointPhantomResult.outliers`` (index, distance,
score); ``drop_outliers`` drops the worst one, re-solves, and repeats, recording what it dropped.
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
#: equals the RMS for Gaussian residuals) is reported as a possible outlier (isotropic model, on the
#: least-squares residuals).
OUTLIER_RMS_FACTOR = 5.0
#: The same for the anisotropic model, on the robust refit's studentized residuals, then on the Mahalanobis
#: distance over sqrt(3). 6, not 5: the robust refit fits the majority tighter than least squares, and the
#: servo's samples scatter mostly along one direction, where 5 RMS distances are only 3.8 sigma (measured: a
#: false alarm in 1 of 39 simulated 20-sample campaigns with 5, none with 6). 6 is 4.6 sigma there and 10
#: sigma for isotropic noise; the outliers to catch (a false crossing) are tens to thousands of times out.
OUTLIER_FACTOR_ANISOTROPIC = 6.0

#: Noise models (module docstring); "auto" is "anisotropic" from MIN_SAMPLES_ANISOTROPIC samples on.
NOISE_MODELS = ("auto", "isotropic", "anisotropic")
#: Fewest samples for the anisotropic model under "auto": its covariance has 6 more parameters; with fewer
#: samples the fit leans on their noisy estimate and the errors outgrow the 1-sigma values (measured on the
#: worlds benchmark's samples: error / sigma RMS up to 3.8 at 10 samples, 1.8 at 15).
MIN_SAMPLES_ANISOTROPIC = 15
#: Feasible GLS: at most this many fit / covariance rounds, stopped when the covariance moves less than the
#: tolerance (relative, largest eigenvalue).
FGLS_MAX_ROUNDS = 10
FGLS_TOL = 1e-3
#: Robust covariance: samples farther than this Mahalanobis distance (chi(3) 97.5 % point) are left out of the
#: estimate, which is corrected for the truncation (consistent for Gaussian residuals).
COV_CUT = 3.0575
#: Smallest eigenvalue of the residual covariance, relative to its largest: keeps the whitening finite.
COV_MIN_RATIO = 1e-6
#: Below this RMS residual (m) the residuals are rounding noise: the isotropic model is kept.
RESIDUAL_FLOOR_M = 1e-9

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
class Outlier:
    """A sample the solve does not fit: which, how far from the point, and by how much over the threshold."""

    index: int  # position of the sample in the solved arrays
    distance_m: float  # distance of its point from the solved phantom point
    score: float  # its robust RMS-distance multiple (the test statistic, see _scores and OUTLIER_RMS_FACTOR)

    def to_json_dict(self) -> dict[str, Any]:
        return {"index": self.index, "distance_mm": self.distance_m * 1e3, "score": self.score}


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
    noise_model: str = "isotropic"
    #: 3x3 residual covariance in the base frame (m^2) the fit was weighted with (isotropic: s^2 I)
    residual_covariance_m2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    outliers: tuple[Outlier, ...] = ()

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
            noise_model=self.noise_model,
            residual_axes_mm=(np.sqrt(np.maximum(np.linalg.eigvalsh(self.residual_covariance_m2), 0)) * 1e3).tolist(),
            outliers=[o.to_json_dict() for o in self.outliers],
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
    noise: str = "auto",
) -> PointPhantomResult:
    """Solve eq. (2) for Sx, Sy, ``ee_T_probe`` and the phantom point from (N, 4, 4) poses and (N, 2) pixels.

    All lengths in metres (convert tracker millimetres first). Pixels and the image center are ``(row, col)``.
    The start is the closed-form linear solution, so ``initial`` does not steer the result: it only breaks
    ties inside the null space when the linear system is rank deficient, and is the starting point when the
    linear solution is unusable (image axes vanish or come out parallel); both are reported in ``.warnings``.
    ``loss``/``f_scale_m`` select a robust loss on each residual component (``f_scale_m`` = inlier scale).
    ``noise``: ``isotropic`` (ordinary least squares), ``anisotropic`` (a full residual covariance estimated
    with the fit, module docstring) or ``auto`` (anisotropic from ``MIN_SAMPLES_ANISOTROPIC`` samples on).
    Samples the fit does not explain are listed in ``.outliers`` (and warned about); ``drop_outliers``
    re-solves without them.
    Raises ``CalibrationError`` on too few samples, non-finite or non-rigid poses (``rigidity_tol``, see
    ``geometry.rigidity_error``) and rank-deficient pose sets; weak pose sets give a ``CalibrationWarning``.
    """
    T, px, center = _validate(base_T_ee, pixels_px, image_center_px, loss, f_scale_m, rigidity_tol)
    if noise not in NOISE_MODELS:
        raise CalibrationError(f"unknown noise model {noise!r}; expected one of {', '.join(NOISE_MODELS)}")
    Ri = T[:, :3, :3]
    ti = T[:, :3, 3]
    d = px - center
    n = len(T)
    notes: list[str] = []

    x0, R0 = _linear_start(Ri, ti, d, initial, notes)
    fit, W, cov_res, aniso, nfev = _fit_noise_model(x0, (R0, Ri, ti, d), loss, f_scale_m, noise)
    model = "anisotropic" if aniso else "isotropic"
    if fit.status <= 0:
        notes.append(f"least squares stopped without converging: {fit.message}")

    sx, sy, t, R, p = _canonical(fit.x, R0)
    if sx <= 0.0 or sy <= 0.0 or not np.all(np.isfinite(fit.x)):
        raise CalibrationError(f"solver reached an invalid point (Sx={sx:.3g}, Sy={sy:.3g} m/px)")
    ee_T_probe, calibration = _solved_calibration(sx, sy, t, R)
    res, std, cond, cov_res = _statistics(np.concatenate([[sx, sy], t, np.zeros(3), p]), R, (Ri, ti, d), W,
                                          cov_res, loss, f_scale_m, notes)  # fmt: skip
    dist = np.linalg.norm(res, axis=1)
    rms = float(np.sqrt(np.mean(dist**2)))
    outliers = _find_outliers(res, dist, cov_res if aniso else None, loss, f_scale_m, notes, left_out=aniso)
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
        n_samples=n,
        loss=loss,
        nfev=nfev,
        warnings=notes,
        noise_model=model,
        residual_covariance_m2=cov_res,
        outliers=outliers,
    )


def _fit_noise_model(
    x0: np.ndarray, args: tuple, loss: str, f_scale_m: float, noise: str
) -> tuple[Any, np.ndarray, np.ndarray | None, bool, int]:
    """The fit from the linear start ``x0``: isotropic, then the anisotropic rounds where ``noise`` asks for them.

    Returns the fit, the per-sample whitening ``W`` (zero for a sample left out of the fit), the residual
    covariance (None when isotropic), whether the noise model is anisotropic, and the function evaluations."""
    n = len(args[1])
    fit = _fit(x0, args, np.tile(np.eye(3), (n, 1, 1)), loss, f_scale_m)
    nfev = int(fit.nfev)
    noisy = float(np.sqrt(np.mean(fit.fun**2))) > RESIDUAL_FLOOR_M  # else rounding noise: no covariance
    aniso = noisy and (noise == "anisotropic" or (noise == "auto" and n >= MIN_SAMPLES_ANISOTROPIC))
    W = np.tile(np.eye(3), (n, 1, 1))
    cov_res: np.ndarray | None = None
    if aniso:
        # from a robust refit: several outliers bend a least-squares fit until none stands out (with fewer
        # samples than MIN_SAMPLES_ANISOTROPIC a robust refit fits a majority exactly: sound samples stand out)
        x, screen = fit.x, None
        if loss == "linear":
            x, screen, k = _robust_refit(fit.x, args)
            nfev += k
        fit, W, cov_res, k = _fgls(x, args, loss, f_scale_m, screen)
        nfev += k
    return fit, W, cov_res, aniso, nfev


def _solved_calibration(sx: float, sy: float, t: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, SpatialCalibration]:
    """``ee_T_probe`` and the ``SpatialCalibration`` of a solution; ``CalibrationError`` for scales out of range."""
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
    return ee_T_probe, calibration


def _statistics(
    xs: np.ndarray, R: np.ndarray, data: tuple, W: np.ndarray, cov_res: np.ndarray | None, loss: str,
    f_scale_m: float, notes: list[str],
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Residuals, standard deviations, condition number and residual covariance at the canonical solution ``xs``.

    The rotation increment is re-centred there (delta = 0). Weak pose sets are added to ``notes``; without a
    covariance (isotropic noise) it is the weighted residual variance times the identity."""
    Ri, ti, d = data
    res = _fun(xs, R, Ri, ti, d).reshape(-1, 3)
    J = _jac(xs, R, Ri, ti, d)
    rw = np.einsum("nij,nj->ni", W, res)
    Jw = _whiten_jac(J, W)
    w = _loss_weights(rw.ravel(), loss, f_scale_m)
    J_geometry = J * np.sqrt(_loss_weights(res.ravel(), loss, f_scale_m))[:, None]
    cond, std, weak_msgs = _uncertainty(Jw, rw.ravel(), w, R, J_geometry)
    notes.extend(weak_msgs)
    if cov_res is None:
        cov_res = np.eye(3) * float(np.sum(w * rw.ravel() ** 2) / max(3 * len(res) - len(xs), 1))
    return res, std, cond, cov_res


def _fit(x0: np.ndarray, args: tuple, W: np.ndarray, loss: str, f_scale_m: float, tol: float = 1e-14):
    """``least_squares`` on the residuals whitened sample by sample with ``W`` (N, 3, 3).

    Trust-region reflective, or MINPACK's Levenberg-Marquardt (several times faster) for the anisotropic rounds' linear
    loss, which start next to the solution."""
    n = len(args[1])

    def fun(x: np.ndarray) -> np.ndarray:
        return np.einsum("nij,nj->ni", W, _fun(x, *args).reshape(n, 3)).ravel()

    def jac(x: np.ndarray) -> np.ndarray:
        return _whiten_jac(_jac(x, *args), W)

    if loss == "linear" and tol > 1e-14:
        return least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", ftol=tol, xtol=tol, gtol=tol)
    return least_squares(
        fun, x0, jac=jac, method="trf", x_scale="jac", loss=loss, f_scale=f_scale_m, ftol=tol, xtol=tol, gtol=tol
    )


def _robust_refit(x0: np.ndarray, args: tuple) -> tuple[np.ndarray, np.ndarray, int]:
    """A Cauchy-loss refit (isotropic) whose scale follows its own residuals, three rounds.

    The scale is 2.385 robust sigma per component (95 % efficiency on Gaussian data). Returns the parameters, the
    residuals studentized by their leverage (a sample the fit leans on has a small residual: divided by sqrt(1 - h)) and
    the function evaluations."""
    n = len(args[1])
    W = np.tile(np.eye(3), (n, 1, 1))
    x, nfev, f_scale = x0, 0, 0.0
    for _ in range(3):
        dist = np.linalg.norm(_fun(x, *args).reshape(n, 3), axis=1)
        sigma = 1.126 * float(np.median(dist)) / math.sqrt(3.0)
        if sigma <= RESIDUAL_FLOOR_M:
            break
        f_scale = 2.385 * sigma
        fit = _fit(x, args, W, "cauchy", f_scale, tol=1e-8)  # a screen: residuals to 1e-8 relative suffice
        x, nfev = fit.x, nfev + int(fit.nfev)
    res = _fun(x, *args)
    J = _jac(x, *args) * (np.sqrt(_loss_weights(res, "cauchy", f_scale)) if f_scale > 0 else 1.0)[:, None]
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    U = J @ (Vt.T / np.where(s > s[0] * 1e-12, s, np.inf))
    h = np.sum(U.reshape(n, 3, -1) ** 2, axis=(1, 2)) / 3.0  # mean leverage of the sample's three equations
    return x, res.reshape(n, 3) / np.sqrt(np.maximum(1.0 - h, 1e-3))[:, None], nfev


def _fgls(x: np.ndarray, args: tuple, loss: str, f_scale_m: float, screen: np.ndarray | None = None):
    """Anisotropic rounds from the isotropic solution ``x``, until the covariance and the outlier set settle.

    Each round flags outliers, estimates the residual covariance on the others and refits whitened with the outliers
    left out.

    Returns the fit, the per-sample whitening (N, 3, 3), the covariance and the function evaluations. The
    first round screens with the isotropic rule on ``screen`` (the robust refit's studentized residuals, ``x``
    its parameters: a fit that outliers have bent is not trusted, a covariance estimated on it less so); the
    later ones score under the covariance the fit was weighted with; with a robust loss nothing is left out."""
    n = len(args[1])
    cov: np.ndarray | None = None
    inliers: np.ndarray | None = None
    nfev = 0
    W = np.tile(np.eye(3), (n, 1, 1))
    fit = None
    for _ in range(FGLS_MAX_ROUNDS):
        res = _fun(x, *args).reshape(n, 3)
        scored = screen if cov is None and screen is not None else res
        score = _scores(scored, np.linalg.norm(scored, axis=1), cov)
        inside = score <= OUTLIER_FACTOR_ANISOTROPIC if loss == "linear" else np.ones(n, bool)
        if np.count_nonzero(inside) < MIN_SAMPLES:
            inside = np.ones(n, bool)  # too many suspects to leave out: fit them all, report them
        cov_new = robust_covariance(res[inside], n_params=len(x))
        settled = (
            cov is not None
            and inliers is not None
            and np.array_equal(inside, inliers)
            and float(np.max(np.abs(cov_new - cov))) <= FGLS_TOL * float(np.max(np.linalg.eigvalsh(cov)))
        )
        cov, inliers = cov_new, inside
        if settled:
            break
        W = _whitener(cov)[None] * inside[:, None, None]
        fit = _fit(x, args, W, loss, f_scale_m, tol=1e-12)
        x, nfev = fit.x, nfev + int(fit.nfev)
    return fit, W, cov, nfev


def _whiten_jac(J: np.ndarray, W: np.ndarray) -> np.ndarray:
    """(3N, k) Jacobian of the residuals whitened sample by sample with ``W`` (N, 3, 3)."""
    n = J.shape[0] // 3
    return np.einsum("nij,njk->nik", W, J.reshape(n, 3, -1)).reshape(J.shape)


def _whitener(cov: np.ndarray) -> np.ndarray:
    """``W`` with ``W cov W^T = g^2 I``, g the geometric-mean standard deviation.

    Whitened residuals stay in metres (a robust loss's ``f_scale_m`` keeps its meaning) and every direction weighs by
    its own noise."""
    ev, V = np.linalg.eigh(cov)
    ev = np.maximum(ev, ev[-1] * COV_MIN_RATIO)
    g = float(np.exp(np.mean(np.log(ev)) / 2))
    return (V / np.sqrt(ev)).T * g


def robust_covariance(res: np.ndarray, n_params: int = 11) -> np.ndarray:
    """Robust 3x3 covariance of (N, 3) residuals of a fit with ``n_params`` unknowns.

    From an isotropic start (the median distance), samples beyond ``COV_CUT`` (Mahalanobis) are left out and
    the estimate is corrected for the truncation and for the degrees of freedom the fit took (3N residuals,
    ``n_params`` parameters).
    """
    from scipy.stats import chi2

    n = len(res)
    dof = n / max(n - n_params / 3.0, 1.0)
    shrink = chi2.cdf(COV_CUT**2, 5) / chi2.cdf(COV_CUT**2, 3)  # E[x x^T | inside] = shrink * cov (Gaussian)
    # start isotropic from the median distance: a start from all residuals would let an outlier shape it
    cov = np.eye(3) * (1.126 * float(np.median(np.linalg.norm(res, axis=1)))) ** 2 / 3.0 * dof
    keep: np.ndarray | None = None
    for _ in range(10):
        ev, V = np.linalg.eigh(cov)
        ev = np.maximum(ev, max(ev[-1], 1e-300) * COV_MIN_RATIO)
        inside = np.sum((res @ V) ** 2 / ev, axis=1) <= COV_CUT**2
        if np.count_nonzero(inside) < max(n // 2, 4) or (keep is not None and np.array_equal(inside, keep)):
            break
        keep = inside
        r = res[keep]
        cov = r.T @ r / len(r) / shrink * dof
    return cov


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
    J: np.ndarray, r: np.ndarray, w: np.ndarray, R: np.ndarray, J_geometry: np.ndarray
) -> tuple[float, dict[str, float], list[str]]:
    """Condition number, 1-sigma std per parameter (sandwich covariance) and weak-parameter warnings.

    ``J``, ``r``: the (whitened) problem the fit solved, ``w`` its robust-loss weights; the condition number
    and the weak-set warnings come from ``J_geometry`` (unwhitened, loss-weighted): they judge the pose set.
    """
    cond, s_g, Vt_g = _singular(J_geometry)
    if cond > COND_RANK_DEFICIENT:
        combos = [_combination(Vt_g[k]) for k in np.flatnonzero(s_g < s_g[0] / COND_RANK_DEFICIENT)]
        raise CalibrationError(
            f"rank-deficient pose set (condition number {cond:.3g}): these combinations are not "
            f"determined: {'; '.join(combos)}. Rotate the probe about at least two different axes and spread "
            "the target pixels over the image"
        )
    sw = np.sqrt(w)
    Jw = J * sw[:, None]
    col = np.linalg.norm(Jw, axis=0)
    col[col == 0] = 1.0
    _, s, Vt = np.linalg.svd(Jw / col, full_matrices=False)
    m, n = J.shape
    cov_s = (Vt.T / s**2) @ Vt
    # Sandwich (cluster-robust, one cluster per sample, each residual inflated by its leverage as in HC3): the
    # model covariance s^2 (J^T J)^-1 assumes the weighting is the noise's; this one holds whatever the noise
    # (anisotropic, an estimated covariance, a misweighted loss) and is honest down to MIN_SAMPLES.
    Js = (Jw / col).reshape(m // 3, 3, n)
    e = (sw * r).reshape(m // 3, 3)
    ev, V = np.linalg.eigh(np.eye(3) - np.einsum("nik,kl,njl->nij", Js, cov_s, Js))
    inv = np.einsum("nij,nj,nkj->nik", V, 1.0 / np.maximum(ev, 1e-3), V)  # (I - H_ii)^-1, leverage <= 0.999
    lever = np.einsum("nij,nj->ni", inv, e)
    g = np.einsum("nik,ni->nk", Js, lever)
    cov = cov_s @ (g.T @ g) @ cov_s / np.outer(col, col)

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
        combos = [_combination(Vt_g[k]) for k in np.flatnonzero(s_g < s_g[0] / COND_WARN)]
        notes.append(
            f"weak pose set (condition number {cond:.3g} > {COND_WARN:.0g}): poorly determined "
            f"{'; '.join(combos)}. Add poses with more rotation about two different axes"
        )
    return cond, std, notes


def _singular(J: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Condition number, singular values and right singular vectors of the column-normalised ``J``."""
    col = np.linalg.norm(J, axis=0)
    col[col == 0] = 1.0  # an all-zero column stays zero: the rank test reports it
    _, s, Vt = np.linalg.svd(J / col, full_matrices=False)
    return (float(s[0] / s[-1]) if s[-1] > 0 else math.inf), s, Vt


def _combination(v: np.ndarray) -> str:
    """A right singular vector as a readable combination of the parameters it mixes."""
    terms = [f"{v[i]:+.2f} {_PARAM_NAMES[i]}" for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.2]
    return " ".join(terms)


def _scores(res: np.ndarray, dist: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
    """Each sample's outlier score, a multiple of the RMS distance.

    Without ``cov``: the distance over the robust RMS distance (1.126 x the median, floored at 1 nm: below it the
    residuals are rounding noise); with it, the Mahalanobis distance under ``cov`` over sqrt(3) (the same for isotropic
    noise)."""
    if cov is None:
        return dist / max(1.126 * float(np.median(dist)), 1e-9)
    ev, V = np.linalg.eigh(cov)
    ev = np.maximum(ev, max(ev[-1], 1e-18) * COV_MIN_RATIO)
    return np.where(dist > 1e-9, np.sqrt(np.sum((res @ V) ** 2 / ev, axis=1) / 3.0), 0.0)


def _find_outliers(
    res: np.ndarray,
    dist: np.ndarray,
    cov: np.ndarray | None,
    loss: str,
    f_scale: float,
    notes: list[str],
    left_out: bool = False,
) -> tuple[Outlier, ...]:
    """Samples far from the point: suspects (linear loss) or down-weighted ones (robust loss), with a note.

    Linear loss: ``res`` are the residuals of the anisotropic fit with ``cov`` its covariance (``left_out``:
    the suspects were left out of it), or of the least-squares fit (isotropic, ``cov`` None); a sample whose
    score (``_scores``) is over ``OUTLIER_RMS_FACTOR`` (``OUTLIER_FACTOR_ANISOTROPIC``) is a suspect. Robust
    loss: distance over ``f_scale``, above 3.
    """
    if loss != "linear":
        score = dist / f_scale
        far = np.flatnonzero(score > 3.0)
        if far.size:
            notes.append(
                f"robust loss {loss!r} down-weighted {far.size} sample(s) farther than 3 f_scale "
                f"({3e3 * f_scale:.3g} mm): {far.tolist()}"
            )
        return tuple(Outlier(int(i), float(dist[i]), float(score[i])) for i in far)
    score = _scores(res, dist, cov)
    factor = OUTLIER_RMS_FACTOR if cov is None else OUTLIER_FACTOR_ANISOTROPIC
    far = np.flatnonzero(score > factor)
    order = far[np.argsort(-score[far])]
    if far.size:
        what = (
            f"robust RMS distance ({1.126 * float(np.median(dist)) * 1e3:.3g} mm)"
            if cov is None
            else f"RMS residual (Mahalanobis; {float(np.sqrt(np.trace(cov))) * 1e3:.3g} mm)"
        )
        notes.append(
            f"possible outliers: sample(s) {far.tolist()} lie more than {factor:g}x the {what} "
            f"from the point (worst: sample {int(order[0])}, "
            f"{dist[order[0]] * 1e3:.3g} mm, {score[order[0]]:.3g}x){'; left out of the fit' if left_out else ''}; "
            "re-measure or drop them"
        )
    return tuple(Outlier(int(i), float(dist[i]), float(score[i])) for i in order)


@dataclass(frozen=True)
class OutlierSolve:
    """``drop_outliers``: the solve with every sample, the final one, and what was dropped on the way."""

    first: PointPhantomResult
    result: PointPhantomResult
    kept: np.ndarray  # indices into the input of the samples ``result`` was solved on
    #: dropped samples in order, indices into the input; distance and score from the solve that flagged them
    dropped: tuple[Outlier, ...]
    #: distance (m) of each dropped sample's point from the final point, through the final calibration
    held_out_distance_m: tuple[float, ...]

    @property
    def clean(self) -> bool:
        """The final solve flags no outlier."""
        return not self.result.outliers

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "dropped": [
                {**o.to_json_dict(), "held_out_distance_mm": h * 1e3}
                for o, h in zip(self.dropped, self.held_out_distance_m, strict=True)
            ],
            "kept": self.kept.tolist(),
            "clean": self.clean,
        }


def drop_outliers(
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
    initial: SpatialCalibration,
    *,
    max_drop: int | None = None,
    **solve_kw: Any,
) -> OutlierSolve:
    """Solve; while the solve flags outliers, drop the worst one and re-solve.

    One at a time: the worst can hide others. Stops when none is flagged, after ``max_drop`` drops (default: a quarter
    of the samples) or when another drop would leave fewer than ``MIN_SAMPLES``; ``OutlierSolve.clean`` then says
    whether the final solve is free of outliers. Warnings of the intermediate solves are not re-emitted (they are in
    each result); the final solve's are."""
    T = np.asarray(base_T_ee, dtype=float)
    px = np.asarray(pixels_px, dtype=float)
    limit = len(T) // 4 if max_drop is None else max_drop
    kept = np.arange(len(T))
    dropped: list[Outlier] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        first = result = solve_point_phantom(T, px, image_center_px, initial, **solve_kw)
        while result.outliers and len(dropped) < limit and len(kept) - 1 >= MIN_SAMPLES:
            worst = result.outliers[0]  # sorted worst first
            dropped.append(Outlier(int(kept[worst.index]), worst.distance_m, worst.score))
            kept = np.delete(kept, worst.index)
            result = solve_point_phantom(T[kept], px[kept], image_center_px, initial, **solve_kw)
    for msg in result.warnings:
        warnings.warn(msg, CalibrationWarning, stacklevel=2)
    held = [_sample_distance(result, T[o.index], px[o.index], image_center_px) for o in dropped]
    return OutlierSolve(first, result, kept, tuple(dropped), tuple(held))


def _sample_distance(
    result: PointPhantomResult, T: np.ndarray, px: np.ndarray, center: Sequence[float] | np.ndarray | PixelRC
) -> float:
    """Distance of one sample's point (through ``result``'s calibration) from ``result``'s phantom point."""
    c = center.as_array() if isinstance(center, PixelRC) else np.asarray(center, dtype=float)
    xy = result.calibration.pixels_to_probe(px[None, :], c)[0]
    q = T @ result.ee_T_probe @ np.array([xy[0], xy[1], 0.0, 1.0])
    return float(np.linalg.norm(q[:3] - result.point_base_m))
