"""Spatial calibration: the Detmer point-phantom solver (paper sec. II, eq. (2))."""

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
    "drop_outliers",
    "rigidity_errors",
    "solve_point_phantom",
]
