"""The spatial calibration of a probe: pixel scales and the flange-to-image-plane transform (paper sec. II).

One shape everywhere: initial guess, simulator truth and result.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from usrobot import geometry as geo


class PixelRC(BaseModel):
    """A pixel position ``{row, col}`` (the paper's (u, v))."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    row: float
    col: float

    @field_validator("row", "col")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    def as_array(self) -> np.ndarray:
        return np.array([self.row, self.col], dtype=float)


class PoseModel(BaseModel):
    """A pose in a config: translation (m) and X-Y-Z Euler angles (deg), R = Rx(a) Ry(b) Rz(c)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    translation_m: tuple[float, float, float]
    euler_xyz_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The 4x4 transform."""
        return geo.make_T(geo.euler_xyz_to_matrix(np.deg2rad(self.euler_xyz_deg)), self.translation_m)


class SpatialCalibration(BaseModel):
    """Sx, Sy (m/px) and ``ee_T_probe`` as a translation (m) and X-Y-Z Euler angles (deg)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sx_m_per_px: float = Field(gt=0, lt=0.01, description="height of a pixel (along rows, depth), m")
    sy_m_per_px: float = Field(gt=0, lt=0.01, description="width of a pixel (along columns), m")
    translation_m: tuple[float, float, float] = Field(description="ee -> probe translation, m")
    euler_xyz_deg: tuple[float, float, float] = Field(
        description="ee -> probe rotation, Rx(a) Ry(b) Rz(c), deg"
    )

    @field_validator("translation_m", "euler_xyz_deg")
    @classmethod
    def _finite3(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("all three values must be finite numbers")
        return v

    @field_validator("sx_m_per_px", "sy_m_per_px")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    @property
    def scales(self) -> np.ndarray:
        """``(Sx, Sy)`` in m/px."""
        return np.array([self.sx_m_per_px, self.sy_m_per_px])

    def ee_T_probe(self) -> np.ndarray:
        """4x4 transform from the probe (image plane) frame to the end-effector frame."""
        R = geo.euler_xyz_to_matrix(np.deg2rad(self.euler_xyz_deg))
        return geo.make_T(R, np.asarray(self.translation_m, dtype=float))

    @classmethod
    def from_transform(cls, ee_T_probe: np.ndarray, sx: float, sy: float) -> SpatialCalibration:
        """Build from a 4x4 ``ee_T_probe`` and the two scales."""
        eul = np.rad2deg(geo.matrix_to_euler_xyz(ee_T_probe[:3, :3]))
        return cls(
            sx_m_per_px=float(sx),
            sy_m_per_px=float(sy),
            translation_m=tuple(float(x) for x in ee_T_probe[:3, 3]),
            euler_xyz_deg=tuple(float(x) for x in eul),
        )

    def pixels_to_probe(self, pixels_rc: np.ndarray, center_rc: np.ndarray) -> np.ndarray:
        """(N, 2) pixels ``(row, col)`` -> (N, 2) probe-frame ``(x, y)`` in m: ``x = (u-u0) Sx``."""
        return (np.asarray(pixels_rc, dtype=float) - np.asarray(center_rc, dtype=float)) * self.scales

    def probe_to_pixels(self, xy_m: np.ndarray, center_rc: np.ndarray) -> np.ndarray:
        """Inverse of ``pixels_to_probe``."""
        return np.asarray(xy_m, dtype=float) / self.scales + np.asarray(center_rc, dtype=float)


#: The calibration the paper found (sec. V.B): the simulator's default truth.
PAPER_TRUE = SpatialCalibration(
    sx_m_per_px=1.22e-4,
    sy_m_per_px=1.27e-4,
    translation_m=(0.206, -0.007, 0.001),
    euler_xyz_deg=(1.7, -2.5, -3.7),
)

#: The paper's rough initial guess (sec. V.B).
PAPER_ROUGH = SpatialCalibration(
    sx_m_per_px=2e-4,
    sy_m_per_px=2e-4,
    translation_m=(0.17, 0.0, 0.0),
    euler_xyz_deg=(0.0, 0.0, 0.0),
)
