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


def test_validation_poses_are_drawn_like_the_others_and_visited_after_them():
    """``campaign.holdout_poses``: the solve poses are those without holdout (same draw, same tour), then the
    validation poses, from the generator's second stream over the same region and tilts, marked ``holdout``."""
    spec = GeneratedPoses(count=20, seed=1, max_tilt_deg=15)
    plain = plan_poses(spec)
    poses = plan_poses(spec, holdout=5)
    assert [p.index for p in poses] == list(range(25))
    assert [p.holdout for p in poses] == [False] * 20 + [True] * 5
    for a, b in zip(plain, poses[:20], strict=True):
        assert a.target_px.tolist() == b.target_px.tolist() and a.theta_u_deg.tolist() == b.theta_u_deg.tolist()
    extra = poses[20:]
    r = spec.region_px
    assert all(r.row_min <= p.target_px[0] <= r.row_max and r.col_min <= p.target_px[1] <= r.col_max for p in extra)
    assert all(np.linalg.norm(p.theta_u_deg) <= 1.2 * spec.max_tilt_deg + 1e-9 for p in extra)
    assert {tuple(p.target_px) for p in extra}.isdisjoint({tuple(p.target_px) for p in plain})
    assert plan_poses(spec, holdout=5)[22].target_px.tolist() == extra[2].target_px.tolist()  # deterministic


def test_listed_poses_choose_their_validation_poses():
    from usrobot.config import PoseTarget

    listed = [PoseTarget(target_px={"row": 100 + 10 * i, "col": 200}, holdout=i in (2, 5)) for i in range(8)]
    poses = plan_poses(listed, holdout=5)  # holdout_poses counts for generated poses only
    assert [p.index for p in poses if p.holdout] == [2, 5]
