"""Volume reconstruction options: PLUS's ``<VolumeReconstruction>`` attributes.

Read from a PLUS device-set XML or from the same keys in YAML.

Key names are PLUS's (``OutputSpacing``, ``CompoundingMode``, ...; lengths in mm, pixel positions in pixels of
PLUS's Image frame, x along the columns, y down the rows), so a lab's PLUS configuration works unchanged. YAML::

    VolumeReconstruction:
      OutputSpacing: [0.5, 0.5, 0.5]
      Interpolation: NEAREST_NEIGHBOR
      CompoundingMode: MEAN
      FillHoles: ON
      HoleFilling: [{Type: STICK, StickLengthLimit: 9, NumberOfSticksToUse: 1}]
    CoordinateDefinitions:                      # optional, as in the XML
      - {From: Image, To: Probe, Matrix: [16 numbers, row-major, mm]}"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, populate_by_name=True)


class HoleFillingElement(BaseModel):
    """One ``<HoleFillingElement>``: tried in order until one fills the hole (PLUS ``vtkIGSIOFillHolesInVolume``)."""

    model_config = _STRICT
    type: Literal["STICK", "GAUSSIAN", "GAUSSIAN_ACCUMULATION", "NEAREST_NEIGHBOR", "DISTANCE_WEIGHT_INVERSE"] = Field(
        alias="Type"
    )
    size: int | None = Field(default=None, alias="Size", ge=1, le=99, description="kernel width, voxels (odd)")
    stdev: float | None = Field(default=None, alias="Stdev", gt=0, le=100)
    minimum_known_voxels_ratio: float | None = Field(default=None, alias="MinimumKnownVoxelsRatio", ge=0, le=1)
    stick_length_limit: int | None = Field(default=None, alias="StickLengthLimit", ge=1, le=1000)
    number_of_sticks_to_use: int | None = Field(default=None, alias="NumberOfSticksToUse", ge=1, le=13)

    @model_validator(mode="after")
    def _needs(self) -> HoleFillingElement:
        need = {
            "STICK": ("stick_length_limit", "number_of_sticks_to_use"),
            "GAUSSIAN": ("size", "stdev", "minimum_known_voxels_ratio"),
            "GAUSSIAN_ACCUMULATION": ("size", "stdev", "minimum_known_voxels_ratio"),
            "NEAREST_NEIGHBOR": ("size", "minimum_known_voxels_ratio"),
            "DISTANCE_WEIGHT_INVERSE": ("size", "minimum_known_voxels_ratio"),
        }[self.type]
        aliases = {n: f.alias for n, f in type(self).model_fields.items()}
        missing = [aliases[n] for n in need if getattr(self, n) is None]
        if missing:
            raise ValueError(f"a {self.type} hole-filling element needs {', '.join(missing)}")
        return self


class ReconstructionOptions(BaseModel):
    """PLUS's volume reconstruction options (defaults are PLUS's)."""

    model_config = _STRICT
    image_coordinate_frame: str = Field(default="Image", alias="ImageCoordinateFrame", min_length=1)
    reference_coordinate_frame: str = Field(default="Reference", alias="ReferenceCoordinateFrame", min_length=1)
    output_spacing: tuple[float, float, float] = Field(alias="OutputSpacing", description="voxel size, mm")
    output_origin: tuple[float, float, float] | None = Field(default=None, alias="OutputOrigin", description="mm")
    output_extent: tuple[int, int, int, int, int, int] | None = Field(
        default=None, alias="OutputExtent", description="voxel index range x0 x1 y0 y1 z0 z1"
    )
    clip_rectangle_origin: tuple[int, int] = Field(default=(0, 0), alias="ClipRectangleOrigin")
    clip_rectangle_size: tuple[int, int] = Field(default=(0, 0), alias="ClipRectangleSize")
    fan_angles_deg: tuple[float, float] = Field(default=(0.0, 0.0), alias="FanAnglesDeg")
    fan_origin_pixel: tuple[float, float] = Field(default=(0.0, 0.0), alias="FanOriginPixel")
    fan_radius_start_pixel: float = Field(default=0.0, alias="FanRadiusStartPixel", ge=0)
    fan_radius_stop_pixel: float = Field(default=500.0, alias="FanRadiusStopPixel", ge=0)
    interpolation: Literal["NEAREST_NEIGHBOR", "LINEAR"] = Field(default="NEAREST_NEIGHBOR", alias="Interpolation")
    optimization: Literal["FULL", "PARTIAL", "NONE"] = Field(default="FULL", alias="Optimization")
    compounding_mode: Literal["MEAN", "MAXIMUM", "LATEST"] = Field(default="MEAN", alias="CompoundingMode")
    fill_holes: bool = Field(default=False, alias="FillHoles")
    hole_filling: tuple[HoleFillingElement, ...] = Field(default=(), alias="HoleFilling")
    skip_interval: int = Field(default=1, alias="SkipInterval", ge=1, le=100000)
    pixel_rejection_threshold: float | None = Field(default=None, alias="PixelRejectionThreshold")
    number_of_threads: int | None = Field(
        default=None, alias="NumberOfThreads", ge=0, description="accepted for PLUS files; pasting is sequential"
    )

    @field_validator("output_spacing")
    @classmethod
    def _positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(x > 0 for x in v):
            raise ValueError("every spacing must be > 0 mm")
        return v

    @field_validator("fill_holes", mode="before")
    @classmethod
    def _on_off(cls, v: Any) -> Any:
        if isinstance(v, str) and v.upper() in ("ON", "OFF"):
            return v.upper() == "ON"
        return v

    @field_validator("fan_angles_deg")
    @classmethod
    def _angles(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not all(-89.9 <= a <= 89.9 for a in v):
            raise ValueError("fan angles must be within +-89.9 deg")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> ReconstructionOptions:
        if self.fill_holes and not self.hole_filling:
            raise ValueError("FillHoles ON needs at least one HoleFilling element (as in PLUS)")
        if self.output_extent is not None:
            e = self.output_extent
            if any(e[2 * i] > e[2 * i + 1] for i in range(3)):
                raise ValueError("OutputExtent: each minimum must not exceed its maximum")
            if self.output_origin is None:
                raise ValueError("OutputExtent needs OutputOrigin")
        if self.pixel_rejection_threshold is not None and not math.isfinite(self.pixel_rejection_threshold):
            raise ValueError("PixelRejectionThreshold must be finite")
        return self

    @property
    def fan_clipping(self) -> bool:
        """PLUS ``FanClippingApplied``: a fan angle is not zero."""
        return self.fan_angles_deg != (0.0, 0.0)
