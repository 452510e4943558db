"""Cross-wire feature extraction (paper section IV): P1, P2 image points from B-mode frames."""

from usrobot.vision.extract import (
    Diagnostics,
    PointExtractor,
    PointsResult,
    SectionTracker,
    TrackState,
    extract_points,
)
from usrobot.vision.fusion import FusedSolution, solve_fused, truncated_disks
from usrobot.vision.params import VisionParams
from usrobot.vision.shape import SectionTemplate
from usrobot.vision.tracking import SectionPrediction, separation_direction

__all__ = [
    "Diagnostics",
    "FusedSolution",
    "PointExtractor",
    "PointsResult",
    "SectionPrediction",
    "SectionTemplate",
    "SectionTracker",
    "TrackState",
    "VisionParams",
    "extract_points",
    "separation_direction",
    "solve_fused",
    "truncated_disks",
]
