"""Spatial calibration: the Detmer point-phantom solver (paper sec. II, eq. (2)) and its accuracy figures."""

from usrobot.calibration.accuracy import (
    PointReconstruction,
    Reproducibility,
    accuracy_summary,
    calibration_reproducibility,
    corners_in_flange,
    point_reconstruction_accuracy,
    reconstruct_points,
)
from usrobot.calibration.solver import (
    MIN_SAMPLES,
    STD_NAMES,
    CalibrationError,
    CalibrationWarning,
    Outlier,
    OutlierSolve,
    PointPhantomResult,
    drop_outliers,
    rigidity_errors,
    solve_point_phantom,
)

__all__ = [
    "MIN_SAMPLES",
    "STD_NAMES",
    "CalibrationError",
    "CalibrationWarning",
    "Outlier",
    "OutlierSolve",
    "PointPhantomResult",
    "PointReconstruction",
    "Reproducibility",
    "accuracy_summary",
    "calibration_reproducibility",
    "corners_in_flange",
    "drop_outliers",
    "point_reconstruction_accuracy",
    "reconstruct_points",
    "rigidity_errors",
    "solve_point_phantom",
]
