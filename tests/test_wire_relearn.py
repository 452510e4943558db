"""The wire estimates follow the servo's model: learnt through the rough guess they point tens of degrees off the
wires; once the campaign replaces that guess by a solved calibration they are learnt again from the crossing
checks' chords, seen through the new model (``CrossingChecker.relearn``, ``PoseStage.refine``). Found in the late
worlds benchmark: four labs whose estimates had drifted 45-85 deg off failed in the servo through the delay."""

from __future__ import annotations

from typing import Any

import numpy as np
from conftest import REPO
from margins import within

from usrobot import geometry as geo
from usrobot.campaign.context import CampaignContext
from usrobot.campaign.crossing import CrossingChecker
from usrobot.campaign.poses import PoseStage
from usrobot.campaign.solve import ServoModel
from usrobot.campaign.state import CampaignState
from usrobot.config import RunConfig, parse_config, read_yaml
from usrobot.observer import NULL_OBSERVER
from usrobot.servo.estimator import points_to_base
from usrobot.servo.task import make_estimators
from usrobot.sim.world import SimWorldOptions, World
from usrobot.spatial import SpatialCalibration

#: Each chord end's step along the image normal (m), as the check's default step
STEP_M = 2e-3
#: A relearnt estimate's bound (deg): the servo works with estimates 10-20 deg off (the default campaign's)
RELEARNT_DEG = 1.0
#: Probe orientations of the chords (theta-u about the probe axes, deg): the campaign's first poses
TILTS_DEG = [(0, 0, 0), (0, 5, 15), (8, -6, 0), (-5, 0, -12), (4, 9, 6), (-7, -4, 9)]


def _setup() -> tuple[RunConfig, World]:
    data = read_yaml(REPO / "configs" / "sim.yaml")
    cfg = parse_config(data, str(REPO / "configs" / "sim.yaml"))
    return cfg, World(SimWorldOptions(**data["sim"]), (576, 768), cfg.probe.center_rc())


def _chords(world: World) -> list[tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]]:
    """Checks as the campaign keeps them: at each tilt, the plane through the crossing moved +-STEP_M along its
    normal; each end's flange pose and the wires' true section pixels there."""
    T0 = world.true_base_T_ee()
    out = []
    for tilt in TILTS_DEG:
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ geo.rotation_from_theta_u(np.radians(tilt))
        base_T_probe = T @ world.ee_T_probe
        q = geo.transform_points(geo.inv(base_T_probe), world.crossing_base_m)
        T[:3, 3] += q[2] * base_T_probe[:3, 2]  # the plane through the crossing
        ends = []
        for sign in (1.0, -1.0):
            Te = T.copy()
            Te[:3, 3] += sign * STEP_M * (T @ world.ee_T_probe)[:3, 2]
            ends.append((Te, world.line_pixels(Te @ world.ee_T_probe)[:2]))
        out.append((ends[0], ends[1]))
    return out


def _angles_deg(estimators, world: World) -> list[float]:
    """Each estimate's angle to its wire (deg; a line has no sense)."""
    return [
        float(np.degrees(np.arccos(min(1.0, abs(e.direction_base() @ w / np.linalg.norm(w))))))
        for e, w in zip(estimators, world.line_dirs[:2], strict=True)
    ]


def _learn_through(estimators, chords, calibration: SpatialCalibration, center: np.ndarray) -> None:
    """Feed the chords' points as made through ``calibration`` (what the servo does with its model)."""
    for ends in chords:
        for T, px in ends:
            pts = points_to_base(calibration.pixels_to_probe(px, center), T @ calibration.ee_T_probe())
            for est, p in zip(estimators, pts, strict=True):
                est.update(p)


def test_estimates_learnt_through_the_rough_guess_are_learnt_again_through_the_solved_model() -> None:
    cfg, world = _setup()
    center = np.asarray(cfg.probe.center_rc())
    chords = _chords(world)
    estimators = make_estimators(cfg.campaign.servo_for_poses(cfg.servo))
    _learn_through(estimators, chords, cfg.probe.initial_calibration, center)
    rough = _angles_deg(estimators, world)
    assert max(rough) > 30.0, rough  # the rough guess's points are centimetres off the wires: so is their line
    checker = CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc())
    checker.measured = chords
    assert checker.relearn(estimators, world.truth) == len(TILTS_DEG)
    # true pixels through the true model: the points are on the wires, +-2 mm of them; what is left is the prior's
    # pull (f0 = 1e6 against chords 4 mm long: 0.07 and 0.22 deg here), well within what the servo tolerates
    for angle in _angles_deg(estimators, world):
        within("relearnt wire direction error (deg)", angle, RELEARNT_DEG)
    assert all(e.n_updates == 2 * len(TILTS_DEG) for e in estimators)  # the prior, then the chords alone


def test_nothing_kept_leaves_the_estimates_as_they_are() -> None:
    cfg, world = _setup()
    estimators = make_estimators(cfg.campaign.servo_for_poses(cfg.servo))
    estimators[0].update(world.crossing_base_m)
    checker = CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc())
    assert checker.relearn(estimators, world.truth) == 0
    assert [e.n_updates for e in estimators] == [1, 0]


class _Solves(ServoModel):
    """A servo model whose solves return the calibrations given, one per call (as trusted solves)."""

    def __init__(self, initial: SpatialCalibration, solves: list[SpatialCalibration]) -> None:
        super().__init__(initial)
        self._solves = list(solves)

    def update(self, cfg: RunConfig, samples: list[dict[str, Any]]) -> dict[str, Any] | None:
        self.calibration = self._solves.pop(0)
        self.n_samples = len(samples)
        entry = {"n_samples": len(samples), "used": True, "rms_residual_mm": 0.02}
        self.history.append(entry)
        return entry


def test_the_pose_stage_relearns_when_the_model_is_replaced_not_when_it_is_refined(tmp_path) -> None:
    cfg, world = _setup()
    center = np.asarray(cfg.probe.center_rc())
    chords = _chords(world)
    truth = world.truth
    refined = truth.model_copy(update={"sx_m_per_px": truth.sx_m_per_px * 1.01})  # one more sample's refinement
    ctx = CampaignContext.new(cfg, tmp_path, CampaignState(), False, NULL_OBSERVER)
    ctx.model = _Solves(cfg.probe.initial_calibration, [truth, refined])
    ctx.checker.measured = chords
    _learn_through(ctx.estimators, chords, cfg.probe.initial_calibration, center)
    stage = PoseStage(ctx)
    stage.refine()  # the rough guess replaced: learnt again
    assert max(_angles_deg(ctx.estimators, world)) <= RELEARNT_DEG
    n = [e.n_updates for e in ctx.estimators]
    ctx.estimators[0].update(world.crossing_base_m)  # the servo's own points go on from there
    stage.refine()  # refined by 1 %: what was learnt stands
    assert [e.n_updates for e in ctx.estimators] == [n[0] + 1, n[1]]
