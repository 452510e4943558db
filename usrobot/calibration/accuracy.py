"""Accuracy figures of a spatial calibration, the field's way (Mercier et al. 2005; Hsu et al. 2009).

- **PRA**, point reconstruction accuracy: poses held out of the solve (validation poses, recorded like the
  samples) each reconstruct the phantom point through the calibration; PRA is their distance to the point
  the solve found. Independent of the solve's own residuals, it sees a calibration that fits its samples but
  is wrong elsewhere.
- **CR**, calibration reproducibility: how far the image corners move in the flange frame from one
  calibration to another on the same kind of data: the delete-d jackknife standard error of the corners'
  positions over re-solves that each leave out a fifth of the samples. The corners are where a wrong rotation
  or scale shows most. Measured against the scatter of independent calibrations (fresh poses and noise, same
  lab; tests/test_accuracy.py): 1.0-1.9 times it, median 1.4 (on the safe side). Not leave-one-out: the
  solver is not smooth (its outlier set can switch when one sample goes) and one data set in ten came out 7
  times the scatter. Not the bootstrap: resamples repeat samples, which the anisotropic noise model reads as
  more, tighter data (3 times the scatter).

Lengths in metres, pixels ``(row, col)`` (the solver's conventions).
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from usrobot.calibration.solver import MIN_SAMPLES, CalibrationError, CalibrationWarning, solve_point_phantom
from usrobot.spatial import PixelRC, SpatialCalibration


def _center(image_center_px: Sequence[float] | np.ndarray | PixelRC) -> np.ndarray:
    c = image_center_px.as_array() if isinstance(image_center_px, PixelRC) else image_center_px
    return np.asarray(c, dtype=float).reshape(2)


def reconstruct_points(
    calibration: SpatialCalibration,
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
) -> np.ndarray:
    """(N, 3) base-frame points of (N, 2) pixels seen at (N, 4, 4) flange poses, through ``calibration``."""
    T = np.asarray(base_T_ee, dtype=float).reshape(-1, 4, 4)
    xy = calibration.pixels_to_probe(np.asarray(pixels_px, dtype=float).reshape(-1, 2), _center(image_center_px))
    p_probe = np.column_stack([xy, np.zeros(len(xy)), np.ones(len(xy))])
    return np.einsum("nij,jk,nk->ni", T, calibration.ee_T_probe(), p_probe)[:, :3]


@dataclass(frozen=True)
class PointReconstruction:
    """PRA: distance of each validation pose's reconstructed point from the reference point."""

    distances_m: np.ndarray
    points_base_m: np.ndarray

    @property
    def n(self) -> int:
        return len(self.distances_m)

    @property
    def mean_m(self) -> float:
        return float(np.mean(self.distances_m))

    @property
    def max_m(self) -> float:
        return float(np.max(self.distances_m))

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.distances_m**2)))

    def to_json_dict(self) -> dict[str, Any]:
        """The ``calibration.json`` ``accuracy`` fields of PRA (mm)."""
        return {
            "pra_mean_mm": self.mean_m * 1e3,
            "pra_max_mm": self.max_m * 1e3,
            "pra_rms_mm": self.rms_m * 1e3,
            "n_validation_poses": self.n,
            "pra_distances_mm": (self.distances_m * 1e3).tolist(),
        }


def point_reconstruction_accuracy(
    calibration: SpatialCalibration,
    point_base_m: np.ndarray,
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
) -> PointReconstruction:
    """PRA of ``calibration`` from validation poses (not used in its solve) and the point they must give.

    The point is the solved phantom point (``PointPhantomResult.point_base_m``) or a point known otherwise."""
    T = np.asarray(base_T_ee, dtype=float)
    px = np.asarray(pixels_px, dtype=float)
    point = np.asarray(point_base_m, dtype=float).reshape(3)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or px.shape != (len(T), 2) or len(T) == 0:
        raise CalibrationError(
            f"validation poses must be (N, 4, 4) and pixels (N, 2) with N >= 1, got {T.shape} and {px.shape}"
        )
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(px)) and np.all(np.isfinite(point))):
        raise CalibrationError("validation poses, pixels and the point must be finite")
    pts = reconstruct_points(calibration, T, px, image_center_px)
    return PointReconstruction(np.linalg.norm(pts - point, axis=1), pts)


def image_corners_px(image_size_rc: tuple[int, int]) -> np.ndarray:
    """(4, 2) centers of the image's corner pixels ``(row, col)``: top-left, top-right, bottom-left, bottom-right."""
    rows, cols = (int(v) for v in image_size_rc)
    if rows < 1 or cols < 1:
        raise CalibrationError(f"image size must be positive (rows, cols), got {image_size_rc}")
    return np.array([[0, 0], [0, cols - 1], [rows - 1, 0], [rows - 1, cols - 1]], dtype=float)


def corners_in_flange(
    calibration: SpatialCalibration,
    image_size_rc: tuple[int, int],
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
) -> np.ndarray:
    """(4, 3) positions of the image corners in the flange (ee) frame through ``calibration``."""
    xy = calibration.pixels_to_probe(image_corners_px(image_size_rc), _center(image_center_px))
    p = np.column_stack([xy, np.zeros(4), np.ones(4)])
    return (p @ calibration.ee_T_probe().T)[:, :3]


@dataclass(frozen=True)
class Reproducibility:
    """CR: delete-d jackknife standard error (3-D RMS) of each image corner's flange-frame position."""

    leave_out: int
    n_resolves: int
    n_failed: int
    corner_spread_m: np.ndarray  # (4,), corners in ``image_corners_px`` order

    @property
    def cr_m(self) -> float:
        """Mean over the four corners."""
        return float(np.mean(self.corner_spread_m))

    @property
    def cr_max_m(self) -> float:
        return float(np.max(self.corner_spread_m))

    def to_json_dict(self) -> dict[str, Any]:
        """The ``calibration.json`` ``accuracy`` fields of CR (mm)."""
        return {
            "cr_mm": self.cr_m * 1e3,
            "cr_max_mm": self.cr_max_m * 1e3,
            "cr_corner_mm": (self.corner_spread_m * 1e3).tolist(),
            "cr_method": f"delete-{self.leave_out} jackknife",
            "cr_resolves": self.n_resolves,
            "cr_failed": self.n_failed,
        }


def calibration_reproducibility(
    base_T_ee: np.ndarray,
    pixels_px: np.ndarray,
    image_center_px: Sequence[float] | np.ndarray | PixelRC,
    initial: SpatialCalibration,
    image_size_rc: tuple[int, int],
    *,
    leave_out: int | None = None,
    n_subsets: int = 30,
    seed: int = 0,
    **solve_kw: Any,
) -> Reproducibility:
    """CR of the calibration solved on these samples (``solve_kw`` go to ``solve_point_phantom``).

    ``n_subsets`` re-solves (all of them if there are fewer subsets), each without ``leave_out`` samples
    drawn at random (``seed``; default a fifth of N), with the noise model of the solve on all samples; per
    corner ``sqrt((N - d) / (d K) * sum_s |q_s - mean|^2)`` over the K that succeed (the delete-d jackknife
    standard error). Failed re-solves (a degenerate subset) are counted in ``n_failed``; fewer than 2 good
    ones is a ``CalibrationError``. Warnings of the re-solves are not re-emitted.
    """
    T = np.asarray(base_T_ee, dtype=float)
    px = np.asarray(pixels_px, dtype=float)
    n = len(T)
    d = max(1, round(n / 5)) if leave_out is None else int(leave_out)
    if not 1 <= d <= n - MIN_SAMPLES:
        raise CalibrationError(
            f"{n} samples, leaving out {d}: reproducibility needs 1 <= leave_out <= N - {MIN_SAMPLES}"
        )
    if n_subsets < 2:
        raise CalibrationError(f"n_subsets must be >= 2, got {n_subsets}")
    if math.comb(n, d) <= n_subsets:
        subsets = [np.array(c) for c in itertools.combinations(range(n), n - d)]
    else:
        rng = np.random.default_rng(seed)
        subsets = [np.sort(rng.choice(n, n - d, replace=False)) for _ in range(n_subsets)]
    corners, failed = [], 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        if "noise" not in solve_kw:
            solve_kw["noise"] = solve_point_phantom(T, px, image_center_px, initial, **solve_kw).noise_model
        for idx in subsets:
            try:
                r = solve_point_phantom(T[idx], px[idx], image_center_px, initial, **solve_kw)
            except CalibrationError:
                failed += 1
                continue
            corners.append(corners_in_flange(r.calibration, image_size_rc, image_center_px))
    if len(corners) < 2:
        raise CalibrationError(f"reproducibility: only {len(corners)} of {len(subsets)} re-solves succeeded")
    q = np.asarray(corners)  # (K, 4, 3)
    sq = np.sum((q - q.mean(axis=0)) ** 2, axis=2)  # (K, 4)
    k = len(q)
    return Reproducibility(d, k, failed, np.sqrt((n - d) / (d * k) * sq.sum(axis=0)))


def accuracy_summary(pra: PointReconstruction | None, cr: Reproducibility | None) -> dict[str, Any]:
    """The ``accuracy`` block of ``calibration.json``: PRA and CR fields (mm), None where not measured."""
    out: dict[str, Any] = {"pra_mean_mm": None, "pra_max_mm": None, "n_validation_poses": 0, "cr_mm": None}
    if pra is not None:
        out.update(pra.to_json_dict())
    if cr is not None:
        out.update(cr.to_json_dict())
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
