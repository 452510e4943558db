"""Options of the cross-wire feature extractor: the YAML ``vision:`` block."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class VisionParams(BaseModel):
    """Every tunable of ``extract_points``; defaults work on real B-mode crops and on synthetic speckle frames.

    The ``auto`` threshold is ``max(bg + peak_fraction * (peak - bg), bg + noise_k * (p90 - bg), min_level)``
    with ``bg`` the median gray level of the searched region and ``peak`` its robust maximum: the peak term
    follows the gain of real images (where the background is black and Otsu or a fixed level misjudge it),
    the noise term keeps the level above the speckle of full synthetic frames (where Otsu cuts the speckle).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    threshold_mode: Literal["auto", "otsu", "fixed"] = "auto"
    threshold_level: int = Field(128, ge=0, le=254, description="fixed mode: pixels above this are on.")
    threshold_peak_fraction: float = Field(0.2, ge=0.0, le=1.0, description="auto: share of (peak - bg).")
    threshold_noise_k: float = Field(4.0, ge=0.0, description="auto: multiples of the (p90 - median) spread.")
    threshold_min_level: int = Field(20, ge=0, le=254, description="auto: lowest threshold ever used.")
    peak_rank_px: int = Field(5, ge=1, description="auto: peak = level reached by this many brightest pixels.")
    close_kernel_px: int = Field(3, ge=0, le=31, description="Binary closing kernel size; 0 or 1 disables.")
    connectivity: Literal[4, 8] = 8
    min_area_px: int = Field(10, ge=1, description="Blobs smaller than this are noise.")
    max_area_px: int = Field(5000, ge=1, description="Blobs larger than this are not wire sections.")
    min_area_ratio: float = Field(
        0.1, ge=0.0, le=1.0, description="A second blob below this share of the largest one is not a section."
    )
    max_foreground_fraction: float = Field(
        0.25, gt=0.0, le=1.0, description="More 'on' pixels than this share of the region: frame rejected."
    )
    fused_model: Literal["template", "kmeans_dc", "kmeans", "centroid"] = Field(
        "template",
        description="Fused sections: fit of the section templates learnt while apart (k-means + d_c until "
        "they are learnt), k-means + d_c (paper), k-means centroids only, or blob centroid.",
    )
    fused_direction_sigma_px: float = Field(
        0.5,
        gt=0.0,
        description="template fit: prior std (px) of the fused separation across its expected direction.",
    )
    subpixel_edge: float = Field(
        0.25,
        ge=0.0,
        le=1.0,
        description="Sub-pixel edge: pixels count by a ramp of this share of (blob peak - threshold); 0 = binary.",
    )
    section_aspect: float | Literal["auto"] = Field(
        "auto",
        description="Section width/height used to make fused sections round; auto = learnt while separated.",
    )
    kmeans_max_iter: int = Field(30, ge=1)
    kmeans_eps_px: float = Field(1e-3, gt=0.0)
    max_jump_px: float = Field(
        12.0, gt=0.0, description="A single blob farther than this from a previous point is one lone section."
    )
    identity_predict: bool = Field(True, description="Predict with constant velocity to keep P1/P2 identity.")
    roi_margin_px: int = Field(48, ge=0, description="ROI around the last points; 0 = always full frame.")
