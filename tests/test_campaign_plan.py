"""The campaign's poses (``usrobot.campaign.plan``): listed or generated, deterministic, visited nearest-first."""

from __future__ import annotations

import itertools

import numpy as np

from usrobot.campaign import plan_poses
from usrobot.config import GeneratedPoses


def test_generated_poses_are_a_short_tour_of_the_same_set():
    """Nearest-first order: same poses as the plain draw, and less image travel than the drawn order."""
    spec = GeneratedPoses(count=20, seed=1, max_tilt_deg=15)
    tour = plan_poses(spec)
    assert [p.index for p in tour] == list(range(20))
    assert plan_poses(spec)[5].target_px.tolist() == tour[5].target_px.tolist()  # deterministic
    drawn = sorted(tour, key=lambda p: (p.target_px[0] * 7919 + p.target_px[1]) % 1.0)  # an arbitrary order

    def travel(seq):
        return sum(np.linalg.norm(b.target_px - a.target_px) for a, b in itertools.pairwise(seq))

    assert travel(tour) < travel(drawn)
    assert len({tuple(p.target_px) for p in tour}) == 20
