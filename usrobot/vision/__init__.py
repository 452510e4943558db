"""Cross-wire feature extraction (paper section IV): P1, P2 image points from B-mode frames."""

from usrobot.vision.extract import Diagnostics, PointExtractor, PointsResult, extract_points
from usrobot.vision.fusion import FusedSolution, solve_fused, truncated_disks
from usrobot.vision.params import VisionParams

__all__ = [
    "Diagnostics",
    "FusedSolution",
    "PointExtractor",
    "PointsResult",
    "VisionParams",
    "extract_points",
    "solve_fused",
    "truncated_disks",
]
