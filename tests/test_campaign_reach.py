"""A pose the envelope would stop is not servoed (``PoseStage.out_of_reach``): the crossing where the last
sample puts it, seen at the pose's target and orientation, gives the probe origin the guard will check."""

from __future__ import annotations

import numpy as np
from conftest import REPO, apply_edits

from usrobot import geometry as geo
from usrobot.campaign.context import CampaignContext
from usrobot.campaign.plan import PlannedPose
from usrobot.campaign.poses import REACH_FRACTION, PoseStage
from usrobot.campaign.solve import ServoModel
from usrobot.campaign.state import CampaignState
from usrobot.config import parse_config, read_yaml
from usrobot.observer import NULL_OBSERVER
from usrobot.sim.world import SimWorldOptions, World


def _run(tmp_path, radius_m: float):
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), {"safety.max_workspace_radius_m": radius_m})
    cfg = parse_config(data, "lab.yaml")
    world = World(SimWorldOptions(**data["sim"]), (576, 768), cfg.probe.center_rc())
    run = CampaignContext.new(cfg, tmp_path, CampaignState(), False, NULL_OBSERVER)
    start = world.true_base_T_ee()
    # one sample on the crossing: the plane moved onto it along the true normal, its true pixel
    T = start.copy()
    q = geo.transform_points(geo.inv(world.true_base_T_probe()), world.crossing_base_m)
    T[:3, 3] += q[2] * world.true_base_T_probe()[:3, 2]
    px = world.truth.probe_to_pixels(q[None, :2], world.image_center_rc)[0]
    run.samples = [{"pose_index": 0, "base_T_ee": T.tolist(), "pixel": {"row": px[0], "col": px[1]}}]
    return run, start, ServoModel(cfg.world.options.truth, n_samples=6), T  # as if solved on 6 samples


def _out_of_reach(ctx: CampaignContext, pose: PlannedPose, start: np.ndarray, model: ServoModel) -> str | None:
    """``PoseStage.out_of_reach`` of ``pose`` with this start pose and servo model."""
    ctx.start, ctx.model = start, model
    return PoseStage(ctx).out_of_reach(pose)


def test_a_pose_within_reach_is_servoed_one_beyond_is_not(tmp_path) -> None:
    run, start, model, T = _run(tmp_path, 0.08)
    here = PlannedPose(1, np.array([run.samples[0]["pixel"]["row"], run.samples[0]["pixel"]["col"]]), np.zeros(3))
    assert _out_of_reach(run, here, start, model) is None  # the sample's own pose: 8 mm from the start
    far = PlannedPose(2, np.array([130.0, 170.0]), np.array([0.0, 15.0, 0.0]))
    assert _out_of_reach(run, far, start, model) is None  # the default world reaches every generated pose
    run, start, model, T = _run(tmp_path, 0.005)
    envelope = run.cfg.probe.initial_calibration.ee_T_probe()
    d = np.linalg.norm((T @ envelope)[:3, 3] - (start @ envelope)[:3, 3])
    assert d > REACH_FRACTION * 0.005
    why = _out_of_reach(run, here, start, model)
    assert why is not None and why.startswith("out of reach: at its target (row ")
    assert f"probe would be {d * 1e3:.0f} mm from the campaign's start" in why
    assert "safety.max_workspace_radius_m (5 mm)" in why
    # on the configured calibration (no solve yet) nothing is predicted: the rough guess is 25 mm off there
    assert _out_of_reach(run, here, start, ServoModel(run.cfg.probe.initial_calibration)) is None
