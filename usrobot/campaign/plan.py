"""The campaign's poses: as listed in the config, or generated.

Generated poses are deterministic from the seed and visited nearest-first; validation poses (held out of the
solve) are generated like the others and visited after them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from usrobot.config import GeneratedPoses, PixelRegion, PoseTarget

#: Generated tilt magnitudes run from ``MIN_TILT_FRACTION`` of ``max_tilt_deg`` up to all of it (plus
#: ``TILT_RANGE_FRACTION``), along the low-discrepancy sequence ``i * GOLDEN_FRACTION mod 1``.
MIN_TILT_FRACTION = 0.45
TILT_RANGE_FRACTION = 0.55
GOLDEN_FRACTION = 0.618034
#: Each generated target is drawn in the middle part of its grid cell (fractions of the cell), and each tilt axis
#: within this many radians of its golden-angle place.
CELL_SPAN = (0.2, 0.8)
TILT_AXIS_JITTER_RAD = 0.2
#: Generated rotations about the beam axis: up to this fraction of ``max_tilt_deg`` either way.
SPIN_FRACTION = 0.6
#: No generated orientation is more than this many times ``max_tilt_deg`` from the start orientation.
MAX_ROTATION_FRACTION = 1.2
#: The short tour weighs one region size of image distance like this many degrees of rotation.
TOUR_DEG_PER_REGION = 15.0
#: The generator's second stream (seeded with ``(seed, HOLDOUT_STREAM)``) draws the validation poses, so the
#: solve poses are the same with or without them.
HOLDOUT_STREAM = 1


@dataclass
class PlannedPose:
    """One pose of the campaign."""

    index: int
    target_px: np.ndarray
    theta_u_deg: np.ndarray
    holdout: bool = False  #: a validation pose: recorded, not used in the solve


def plan_poses(spec: GeneratedPoses | list[PoseTarget], holdout: int = 0) -> list[PlannedPose]:
    """The campaign's poses: as listed (``holdout: true`` marks the validation poses), or generated.

    Generated: deterministic from the seed, visited nearest-first, followed by ``holdout`` validation poses drawn
    the same way from the generator's second stream and visited nearest-first after them.

    Generated orientations spread the tilt axis over a full turn (golden angle) with magnitudes from a
    fraction of ``max_tilt_deg`` up to it, plus a rotation about the beam axis, so rotations about at least
    two independent axes are present and every calibration parameter is observable (Detmer).
    """
    if isinstance(spec, list):
        return [
            PlannedPose(i, p.target_px.as_array(), np.asarray(p.theta_u_deg, dtype=float), p.holdout)
            for i, p in enumerate(spec)
        ]
    tour = _short_tour(_draw(spec, spec.count, np.random.default_rng(spec.seed)), spec.region_px)
    if holdout <= 0:
        return tour
    extra = _draw(spec, holdout, np.random.default_rng((spec.seed, HOLDOUT_STREAM)))
    last = tour[-1]
    more = _short_tour(extra, spec.region_px, (last.target_px, last.theta_u_deg))
    return tour + [PlannedPose(len(tour) + p.index, p.target_px, p.theta_u_deg, True) for p in more]


def _draw(spec: GeneratedPoses, n: int, rng: np.random.Generator) -> list[PlannedPose]:
    """``n`` poses of the generator (cells of a grid over the region, golden-angle tilt axes)."""
    r = spec.region_px
    side = math.ceil(math.sqrt(n))
    cells = rng.permutation(side * side)[:n]
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    for i in range(n):
        cr, cc = divmod(int(cells[i]), side)
        row = r.row_min + (cr + rng.uniform(*CELL_SPAN)) / side * (r.row_max - r.row_min)
        col = r.col_min + (cc + rng.uniform(*CELL_SPAN)) / side * (r.col_max - r.col_min)
        phi = i * golden + rng.uniform(-TILT_AXIS_JITTER_RAD, TILT_AXIS_JITTER_RAD)
        mag = spec.max_tilt_deg * (MIN_TILT_FRACTION + TILT_RANGE_FRACTION * ((i * GOLDEN_FRACTION) % 1.0))
        spin = rng.uniform(-SPIN_FRACTION, SPIN_FRACTION) * spec.max_tilt_deg
        tu = np.array([mag * math.cos(phi), mag * math.sin(phi), spin])
        norm = float(np.linalg.norm(tu))
        limit = spec.max_tilt_deg * MAX_ROTATION_FRACTION
        if norm > limit:
            tu *= limit / norm
        poses.append(PlannedPose(i, np.array([row, col]), tu))
    return poses


def _short_tour(
    poses: list[PlannedPose], region: PixelRegion, start: tuple[np.ndarray, np.ndarray] | None = None
) -> list[PlannedPose]:
    """Visit generated poses nearest-first: less robot travel between poses.

    Nearest by image distance over the region's size plus rotation over 15 deg, starting from ``start`` (target
    pixel, theta-u), by default the unrotated pose at the region's middle."""
    size = max(region.row_max - region.row_min, region.col_max - region.col_min)

    def cost(a_px: np.ndarray, a_tu: np.ndarray, b: PlannedPose) -> float:
        return float(
            np.linalg.norm(b.target_px - a_px) / size + np.linalg.norm(b.theta_u_deg - a_tu) / TOUR_DEG_PER_REGION
        )

    here_px = np.array([(region.row_min + region.row_max) / 2, (region.col_min + region.col_max) / 2])
    here_tu = np.zeros(3)
    if start is not None:
        here_px, here_tu = start
    left = list(poses)
    tour = []
    while left:
        nxt = min(left, key=lambda p: cost(here_px, here_tu, p))
        left.remove(nxt)
        tour.append(PlannedPose(len(tour), nxt.target_px, nxt.theta_u_deg))
        here_px, here_tu = nxt.target_px, nxt.theta_u_deg
    return tour
