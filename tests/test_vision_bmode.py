"""Fused B-mode sections (issue 18) and no false crossing without history (issue 13), on rendered frames.

The Fig. 3b sweep (two sections approaching to full overlap) in the calibrated B-mode look at several
approach directions; crossings and bounces with and without the servo's prediction; the prediction input;
one blob without history is one section; real PLUS sections composed into fused frames.
"""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest
from conftest import REPO
from margins import assert_calibration_honest, within

from usrobot.sim.render import Renderer, RenderParams
from usrobot.spatial import SpatialCalibration
from usrobot.vision import (
    SectionPrediction,
    SectionTracker,
    TrackState,
    VisionParams,
    extract_points,
    separation_direction,
)

pytestmark = pytest.mark.closed_loop  # the Fig. 3b sweeps, the servo task and the campaign on B-mode frames


@pytest.fixture(scope="module")
def fig3b():
    """``tools/fig3b.py``: the sweeps the figures are made of."""
    spec = importlib.util.spec_from_file_location("fig3b", REPO / "tools" / "fig3b.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------- Fig. 3b in B-mode


#: Each fused section's error bound over a Fig. 3b sweep, by look: the calibrated look (speckle 0 and 12) within
#: 1 px; the worlds' hardest look (speckle 30 at gain 0.8 or 1.2: the speckle raises the blob's level unevenly)
#: within 2 px (measured 1.52-1.79 px at 0 and 90 deg; 95 % of the fused frames within 1.24 px)
FUSED_ERROR_PX = {0.0: 1.0, 12.0: 1.0, 30.0: 2.0}
#: The worlds benchmark's hardest look: speckle mean and gain (benchmarks/worlds.py SPECKLE_MEAN, GAIN)
HARDEST_LOOK = (30.0, 0.8)


@pytest.mark.parametrize(
    ("speckle", "gain"), [(0.0, 1.0), (12.0, 1.0), pytest.param(*HARDEST_LOOK, marks=pytest.mark.slow)]
)
# slow: the other angles (a sweep each)
@pytest.mark.parametrize("angle", [0.0, *(pytest.param(a, marks=pytest.mark.slow) for a in (45.0, 90.0, 135.0))])
def test_fig3b_bmode_sweep_fused_within_one_pixel(fig3b, angle: float, speckle: float, gain: float) -> None:
    """Each section within its look's bound (``FUSED_ERROR_PX``) over the whole fused regime, no label flip, the
    distance following the truth down to full overlap (calibrated look: black background as the real crops, and on
    speckle; and the worlds' hardest look). An open loop: the same values under every BLAS kernel and OpenCV path."""
    render = RenderParams(style="bmode", speckle_mean=speckle, gain=gain, seed=int(angle) + 1)
    s = fig3b.run_sweep(*fig3b.render_approach(render, angle, step_px=0.5), VisionParams())
    f = s.fused
    # a long fused regime, down to d = 0 (at the hardest look the wider sections part sooner: 24 fused frames at 90 deg)
    assert f.sum() >= (20 if speckle == HARDEST_LOOK[0] else 25) and f[-1] and s.true_d[f].max() > 12.0
    bound = FUSED_ERROR_PX[speckle]
    within("fused section error (px)", s.errors[f].max(), bound, s.summary())
    assert s.flipped.sum() == 0
    # the distance: the two sections' errors, partly opposed (the fit moves them apart or together)
    within("fused distance error (px)", np.abs(s.measured[f] - s.true_d[f]).max(), 1.2 * bound)
    within("distance at full overlap (px)", s.measured[-1], bound)
    smooth = np.convolve(s.measured[f], np.ones(5) / 5, mode="valid")  # the separation shrinks steadily
    within("smoothed distance increase (px)", np.diff(smooth).max(), 0.3 * bound)


def test_fig3b_bmode_sweep_fails_as_the_loop_chained_it(fig3b) -> None:
    """The sweep can fail: chained by points only (what the servo loop passes today), nothing learnt while
    apart reaches the fused frames, and the elongated sections are split as disks."""
    s = fig3b.run_sweep(*fig3b.render_approach(RenderParams(style="bmode"), 0.0, step_px=0.5), VisionParams(), "points")
    assert s.errors[s.fused].max() > 3.0 and s.measured[-1] > 5.0


def _separated_errors(render: RenderParams, frames: int, apart_px: tuple[float, float]) -> np.ndarray:
    """(2 x frames, 2) errors of two separated sections (random place, direction and distance ``apart_px``),
    each frame's points matched to the truth in the better order."""
    renderer = Renderer(params=render)
    rng = np.random.default_rng(2)
    errors = []
    for k in range(frames):
        c, a, d = rng.uniform([60.0, 80.0], [516.0, 688.0]), rng.uniform(0, math.pi), rng.uniform(*apart_px)
        u = np.array([math.sin(a), math.cos(a)])
        truth = np.stack([c - 0.5 * d * u, c + 0.5 * d * u])
        res = extract_points(renderer.render(truth, frame=k))
        assert res.n_found == 2 and not res.fused
        direct, flipped = res.points_px - truth, res.points_px[::-1] - truth
        errors.append(direct if np.hypot(*direct.T).sum() < np.hypot(*flipped.T).sum() else flipped)
    return np.concatenate(errors)


@pytest.mark.parametrize("speckle", [0.0, 12.0])
def test_separated_bmode_sections_statistics(speckle: float) -> None:
    """The full calibrated look (texture, an echo at the threshold level): small bias, bounded spread."""
    errors = _separated_errors(RenderParams(style="bmode", speckle_mean=speckle, seed=5), 40, (40.0, 90.0))
    assert np.abs(errors.mean(axis=0)).max() < 0.1
    norms = np.hypot(*errors.T)
    assert np.percentile(norms, 95) < 0.7 and norms.max() < 1.0


@pytest.mark.parametrize("speckle", [20.0, pytest.param(30.0, marks=pytest.mark.slow)])  # slow: the second sweep
def test_separated_sections_depth_does_not_follow_the_speckle(speckle: float) -> None:
    """Above speckle ~15 the speckle term of the auto threshold sets the detection level (0.4 of the peak at
    speckle 30 instead of 0.2); centred at that level, the sections rose with the speckle (the echo decays
    slower below the peak than above): -0.36 px in depth at speckle 30, which the worlds labs' calibrations
    took as a depth offset growing with their speckle. Measured at the peak-fraction level, the depth's mean
    error stays that of a clean frame."""
    errors = _separated_errors(RenderParams(style="bmode", speckle_mean=speckle, gain=0.9, seed=5), 60, (25.0, 60.0))
    assert abs(errors[:, 0].mean()) < 0.1 and abs(errors[:, 1].mean()) < 0.05
    assert np.percentile(np.hypot(*errors.T), 95) < 1.0


# ---------------------------------------------------------------- labels through crossings and bounces


def pass_by(kind: str, angle: float, seed: int, prediction_rate: float | None) -> tuple[int, float]:
    """Two sections along ``angle``: "cross" (through each other at constant speed) or "touch" (down to
    exactly 0 and back, as a servo reversing). With ``prediction_rate`` the caller predicts the points'
    motion (scaled by that factor, direction 5 deg off). Returns label flips (|s| > 1 px), worst error."""
    renderer = Renderer(params=RenderParams(style="bmode", seed=seed))
    mid = np.array([288.37, 384.21])
    a = math.radians(angle)
    u = np.array([math.sin(a), math.cos(a)])
    t = np.arange(120)
    ds = np.linspace(28.0, -28.0, 120) if kind == "cross" else 28.0 * (0.5 + 0.5 * np.cos(2 * np.pi * t / 120))
    first = extract_points(renderer.render(np.stack([mid - 14 * u, mid + 14 * u]), frame=0))
    if first.points_px[0] @ u > first.points_px[1] @ u:
        u = -u  # follow the extractor's own first labels (P1 left-most)
    rot = math.radians(5.0)
    off = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]]) @ u
    res, flips, worst = None, 0, 0.0
    for k, d in enumerate(ds):
        truth = np.stack([mid - 0.5 * d * u, mid + 0.5 * d * u])
        prediction = None
        if prediction_rate is not None and res is not None:
            step = 0.5 * (ds[k] - ds[k - 1]) * np.stack([-u, u])
            prediction = SectionPrediction(res.points_px + prediction_rate * step, off)
        res = extract_points(renderer.render(truth, frame=k), previous=res, prediction=prediction)
        err = np.hypot(*(res.points_px - truth).T).max()
        swapped = np.hypot(*(res.points_px[::-1] - truth).T).max()
        flips += int(abs(d) > 1.0 and swapped < err)
        worst = max(worst, err if abs(d) > 1.0 else min(err, swapped))
    return flips, worst


@pytest.mark.slow  # crossing sweeps of rendered B-mode frames
@pytest.mark.parametrize(("angle", "seed"), [(0.0, 1), (135.0, 3)])
def test_crossing_keeps_the_labels_without_and_with_a_prediction(angle: float, seed: int) -> None:
    for rate in (None, 1.0, 0.5):  # no prediction, an exact one, one that is half the truth
        flips, worst = pass_by("cross", angle, seed, rate)
        assert flips == 0 and worst < 1.5, (rate, flips, worst)


@pytest.mark.slow  # a sweep of rendered B-mode frames
def test_a_touch_and_back_needs_the_prediction() -> None:
    """Down to exactly 0 and back is, in the image, a crossing: only the predicted motion tells them apart."""
    assert pass_by("touch", 45.0, 4, 1.0)[0] == 0
    assert pass_by("touch", 45.0, 4, 0.8)[0] == 0
    assert pass_by("touch", 45.0, 4, None)[0] > 30  # the extractor alone goes through: labels swapped after


# ---------------------------------------------------------------- the prediction input


def test_separation_direction_is_that_of_a_plane_cutting_the_wires() -> None:
    rng = np.random.default_rng(0)
    scales = np.array([1.22e-4, 1.27e-4])
    for _ in range(20):
        u1, u2 = rng.normal(size=3), rng.normal(size=3)
        u1[2], u2[2] = abs(u1[2]) + 0.3, -(abs(u2[2]) + 0.3)
        e = separation_direction(u1, u2, scales)
        for depth in (-3e-3, 2e-3):  # the plane z = depth cuts wire i (through the origin) at depth / u_iz * u_i
            p1, p2 = depth / u1[2] * u1[:2], depth / u2[2] * u2[:2]
            s = (p2 - p1) / scales
            assert abs(float(e @ s)) == pytest.approx(np.hypot(*s), rel=1e-9)
        assert np.hypot(*e) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="separation direction"):
        separation_direction(np.array([0.1, 0.2, 1.0]), np.array([0.2, 0.4, 2.0]), scales)  # parallel wires


def test_bad_predictions_are_refused_clearly() -> None:
    img = np.zeros((50, 60), np.uint8)
    for bad, match in [
        (SectionPrediction(points_px=np.zeros(3)), "points_px"),
        (SectionPrediction(separation_dir_px=np.zeros(2)), "separation_dir_px"),
        (SectionPrediction(separation_dir_px=np.array([np.nan, 1.0])), "separation_dir_px"),
    ]:
        with pytest.raises(ValueError, match=match):
            extract_points(img, prediction=bad)


def test_the_prediction_places_the_labels_and_never_replaces_the_history() -> None:
    renderer = Renderer(params=RenderParams(style="bmode", seed=7))
    mid, u = np.array([300.0, 383.0]), np.array([0.3, 0.95])
    res = None
    for k, d in enumerate(np.arange(40.0, 3.0, -1.5)):  # seen apart, tracked into fusion
        res = extract_points(renderer.render(np.stack([mid - d / 2 * u, mid + d / 2 * u]), frame=k), res)
    assert res.fused and all(t is not None for t in res.state.templates)
    truth = np.stack([mid - 1.5 * u, mid + 1.5 * u])
    img = renderer.render(truth, frame=99)
    # the caller predicts the sections crossed within this frame (P2 - P1 reversed): the labels follow it
    crossed = extract_points(img, res, prediction=SectionPrediction(truth[::-1], u))
    stayed = extract_points(img, res, prediction=SectionPrediction(truth, u))
    assert np.hypot(*(crossed.points_px - truth[::-1]).T).max() < 1.0
    assert np.hypot(*(stayed.points_px - truth).T).max() < 1.0
    alone = extract_points(img, prediction=SectionPrediction(truth, u))
    assert alone.n_found == 1 and not alone.fused  # no history: one section, whatever the caller predicts


def test_swapped_state_exchanges_points_and_tracking_state() -> None:
    renderer = Renderer(params=RenderParams(style="bmode", seed=8))
    res = None
    for k, d in enumerate(np.arange(40.0, 30.0, -1.0)):
        res = extract_points(renderer.render(np.array([[300.0, 380.0 - d / 2], [300.0, 380.0 + d / 2]]), frame=k), res)
    state = res.state
    assert all(t is not None and t.frames >= 5 for t in state.templates)
    s = state.swapped()
    assert np.array_equal(s.points_px, res.points_px[::-1]) and np.array_equal(s.track, -state.track)
    assert s.templates[0] is state.templates[1] and s.swapped().templates == state.templates
    assert np.array_equal(s.swapped().points_px, res.points_px) and isinstance(s, TrackState)


def test_a_tracker_follows_the_sections_as_chained_results_do() -> None:
    """``SectionTracker``: what its owner keeps is what the next frame starts from (the same points as chaining
    the results by hand); relabelled, at rest and reset on request."""
    renderer = Renderer(params=RenderParams(style="bmode", seed=8))
    tracker, chained = SectionTracker(), None
    assert not tracker.tracking
    for k, d in enumerate(np.arange(40.0, 20.0, -1.0)):
        img = renderer.render(np.array([[300.0, 380.0 - d / 2], [300.0, 380.0 + d / 2]]), frame=k)
        res = tracker.extract(img)
        tracker.keep(res)
        chained = extract_points(img, chained)
        assert np.array_equal(res.points_px, chained.points_px)
    assert tracker.tracking and all(t is not None for t in tracker.state.templates)
    assert np.any(tracker.state.velocity_px)
    tracker.at_rest()
    assert not np.any(tracker.state.velocity_px) and not np.any(tracker.state.track[1])
    tracker.keep(res, swapped=True)
    assert np.array_equal(tracker.state.points_px, res.points_px[::-1])
    tracker.reset()
    assert res.fused and not tracker.tracking  # tracked into fusion; after the reset, no history again:
    assert np.array_equal(tracker.extract(img).points_px, extract_points(img).points_px, equal_nan=True)
    with pytest.raises(AssertionError):
        tracker.keep(extract_points(np.zeros_like(img)))  # nothing found: nothing to follow


# ---------------------------------------------------------------- no false crossing (issue 13)


@pytest.mark.parametrize("style", ["disk", "bmode"])
def test_one_blob_without_history_is_one_section(style: str) -> None:
    renderer = Renderer(params=RenderParams(style=style, seed=9))
    one = np.array([[296.0, 397.0], [np.nan, np.nan]])  # the other section is out of view
    overlapped = np.array([[296.0, 397.0], [296.3, 397.4]])  # or both are there, fully overlapped
    for k, truth in enumerate((one, overlapped)):
        res = extract_points(renderer.render(truth, frame=k))
        assert res.n_found == 1 and not res.fused and res.method == "single"
        assert "no history" in res.diagnostics.note
        assert np.hypot(*(res.points_px[0] - truth[0])) < 1.0 and np.isnan(res.points_px[1]).all()
    # the same overlapped blob after the two were seen apart and tracked into it: two fused sections
    res = None
    for k, d in enumerate([*np.arange(30.0, 0.0, -2.0), 0.0]):
        res = extract_points(renderer.render(np.array([[296.0, 397.0 - d / 2], [296.0, 397.0 + d / 2]]), frame=k), res)
    assert res.n_found == 2 and res.fused


# ---------------------------------------------------------------- real sections


@pytest.mark.slow  # every pair of real sections composed at many offsets
def test_real_sections_composed_into_fused_frames(fig3b) -> None:
    """Two real sections of PLUS crops (various sizes, wings, tails), max-composited at known offsets: the
    error the fusion adds to where each section is found alone (every 60th crop, 2 directions)."""
    truth_file = fig3b.DATA / "truth.json"
    if not truth_file.is_file():
        pytest.skip(f"../shared not found: {truth_file}")
    recs = json.loads(truth_file.read_text())[::60]
    errors, flips = [], 0
    for rec in recs:
        for angle in (0.0, 90.0):
            s = fig3b.real_composite_sweep(rec, angle, VisionParams(), step_px=1.0)
            assert s.fused.sum() > 10
            errors.append(s.errors[s.fused])
            flips += int(s.flipped.sum())
    errors = np.concatenate(errors)
    assert flips == 0
    assert np.median(errors) < 0.3 and np.percentile(errors, 95) < 1.0 and errors.max() < 3.0


# ---------------------------------------------------------------- end to end on B-mode frames


def _worlds():
    """``benchmarks/worlds.py``: its lab distribution (truths, placements, wires, seeds, B-mode looks)."""
    spec = importlib.util.spec_from_file_location("worlds_bench", REPO / "benchmarks" / "worlds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # one V.B task (about 500 frames); the default look runs in test_servo_run.py
def test_bmode_servo_task_ends_with_the_plane_on_the_crossing() -> None:
    """The sec. V.B task of configs/sim.yaml on B-mode frames at the worlds' hardest look, with the convergence rule
    the campaign poses use on such frames (each held frame within 1.5 px, their mean within 1 px: the shipped
    ``servo:`` rule, every frame within 1 px, makes the task wait 56-60 s for a run of quiet fits at this look, and a
    kernel's rounding decides whether it comes before the 60 s timeout): converged, and the true sections (not just
    the extracted blob) on the target, the plane through the crossing.

    The bound: on the last frame each extracted section is within ``final_error_px`` of the target, and each true
    section within the fused fit's error of the extracted one (``FUSED_ERROR_PX`` at this look, the Fig. 3b sweeps),
    so each true section within their sum of the target, and the two within twice that of each other (about 6 px:
    the plane within about 1 mm of the crossing, 0.62 px per 0.1 mm here; what the servo alone can promise at this
    look: the campaign's crossing check then measures the crossing itself)."""
    from usrobot.config import parse_config, read_yaml
    from usrobot.runtime import open_devices
    from usrobot.servo.task import ServoTask
    from usrobot.sim.world import World

    data = read_yaml(REPO / "configs" / "sim.yaml")
    speckle, gain = HARDEST_LOOK
    data["image_source"]["render"].update(style="bmode", speckle_mean=speckle, gain=gain)
    data["servo"]["convergence"] = data["campaign"]["servo"]["convergence"]
    cfg = parse_config(data, str(REPO / "configs" / "sim.yaml"))
    with open_devices(cfg) as dev:
        res = ServoTask.from_config(cfg, dev).run()
        true_px = dev.context.service(World).line_pixels()[:2]
    assert res.converged, res.message
    target = cfg.servo.target_px.as_array()
    each = res.final_error_px + FUSED_ERROR_PX[speckle]
    within("true sections off target (px)", np.max(np.linalg.norm(true_px - target, axis=1)), each)
    within("true separation (px)", np.hypot(*(true_px[1] - true_px[0])), 2 * each)


@pytest.mark.slow  # an 8-pose campaign (and its crossing checks) in a lab of the worlds benchmark
def test_short_bmode_campaign_in_an_unseen_lab_is_accurate_and_trusted(tmp_path) -> None:
    """Lab 3 of the worlds benchmark's draw (seed 1: another truth, phantom placement, wire directions, start
    pose, speckle and gain), 10 poses and 1 validation pose on B-mode frames: exit 0, trusted, as accurate as it says.

    A short campaign is not the 20-pose one: here its error is 0.09-0.15 mm over the BLAS kernels and OpenCV paths
    (the worlds' 0.1 mm is a full campaign's figure), so the test asks what the margins module asks of every
    campaign: within 5 stated sigmas, under the wrong line, a stated sigma under half of it. 10 poses, not 6 or 8:
    with 6 the isotropic model's 4 degrees of freedom leave the stated sigma itself uncertain by a factor 8 (chi2_4
    at 0.5-99.5 %; it was 0.07-0.37 mm over the kernels); with 8, 0.085-0.14 mm measured until the wire estimates
    were learnt again at the first solve (issue 27), then 0.28 mm on OpenCV's unoptimised path (samples within
    0.3 px of the optimised run's, stated ty 0.225 against 0.093 mm: the solve's per-axis noise from 8 samples);
    with 10, 0.10 mm at most over four settings (default, unoptimised OpenCV, Prescott, Sandybridge)."""
    import yaml

    from usrobot.cli import main

    worlds = _worlds()
    base = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    rng = np.random.default_rng(1)
    labs = [worlds.lab_config(base, worlds.draw_lab(rng, base)) for _ in range(4)]
    cfg = labs[3]
    assert cfg["image_source"]["render"]["style"] == "bmode" and worlds.start_view(cfg)["sections_in_view"] == 2
    cfg["campaign"]["generate"]["count"] = 10
    cfg["campaign"].update(holdout_poses=1, hold_frames=5, verification={"enabled": False},
                           validation={"enabled": False})  # fmt: skip
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    calib = json.loads((out / "calibration.json").read_text())
    assert calib["trusted"] and calib["n_samples"] == 10
    assert_calibration_honest(calib, SpatialCalibration(**cfg["sim"]["truth"]))
    # PRA: the validation pose's distance from the solved point, its own noise (the samples' residual RMS, inflated
    # by sqrt(3n / dof) for a pose the solve did not fit) and the calibration's error there; 4x that: a 3-D distance
    # of per-axis sigma s keeps 99.9 % of its draws within 4.0 s = 2.3x its RMS (chi, 3 dof)
    n = calib["n_samples"]
    inflated_mm = calib["rms_residual_mm"] * math.sqrt(3 * n / (3 * n - 14))
    within("PRA max (mm)", calib["accuracy"]["pra_max_mm"], 4.0 * inflated_mm)
