"""Tests of the section IV extractor on rendered frames with known truth, and of its fused-disk solver."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from usrobot.sim.render import Renderer, RenderParams
from usrobot.vision import PointExtractor, PointsResult, VisionParams, extract_points, solve_fused, truncated_disks
from usrobot.vision.fusion import H_OVERLAPPED, H_TOUCHING, residuals


def pair(mid: np.ndarray, d: float, angle: float) -> np.ndarray:
    """Two centers ``d`` apart around ``mid``, wire 1 first, along direction ``angle`` (rad from +col)."""
    u = np.array([math.sin(angle), math.cos(angle)])
    return np.stack([mid - 0.5 * d * u, mid + 0.5 * d * u])


def approach(renderer: Renderer, mid: np.ndarray, angle: float, d_values: np.ndarray, params=None):
    """Chain the extractor over frames of two sections at the given distances; return truths and results."""
    res, out = None, []
    for k, d in enumerate(d_values):
        truth = pair(mid, d, angle)
        res = extract_points(renderer.render(truth, frame=k), previous=res, params=params)
        out.append((truth, res))
    return out


def point_errors(truth: np.ndarray, res: PointsResult) -> np.ndarray:
    return np.hypot(*(res.points_px - truth).T)


# ---------------------------------------------------------------- fused-disk model (paper's f, g)


@pytest.mark.parametrize("r", [3.0, 5.0, 11.0])
def test_solver_inverts_the_truncated_disk_model(r: float) -> None:
    for t in np.linspace(0.0, 1.0, 41):
        area, d_m = truncated_disks(r, t * r)
        sol = solve_fused(area, d_m)
        assert sol.r_px == pytest.approx(r, abs=1e-6)
        assert sol.d_c_px == pytest.approx(t * r, abs=1e-6)
        f, g = residuals(sol.r_px, sol.d_c_px, area, d_m)
        assert abs(f) < 1e-6 * r * r and abs(g) < 1e-6 * r


def test_solver_limits_are_finite_and_continuous() -> None:
    area = 50.0
    rhos = np.linspace(H_OVERLAPPED - 0.05, H_TOUCHING + 0.05, 2001)
    d_c = np.array([solve_fused(area, rho * math.sqrt(area)).d_c_px for rho in rhos])
    assert np.isfinite(d_c).all()
    assert np.all(np.diff(d_c) >= -1e-9)  # monotonic in d_m, no jump at either end
    assert np.abs(np.diff(d_c)).max() < 0.02
    assert solve_fused(area, 0.0).d_c_px == 0.0 and solve_fused(area, 0.0).status == "overlapped"
    touching = solve_fused(area, 1.2 * H_TOUCHING * math.sqrt(area))
    assert touching.status == "touching" and touching.d_c_px == pytest.approx(1.2 * H_TOUCHING * math.sqrt(area))
    for bad in [(0.0, 1.0), (-1.0, 1.0), (math.nan, 1.0), (10.0, math.inf)]:
        with pytest.raises(ValueError):
            solve_fused(*bad)


# ---------------------------------------------------------------- accuracy on rendered frames


@pytest.mark.parametrize("gain", [0.6, *(pytest.param(g, marks=pytest.mark.slow) for g in (1.0, 1.4))])  # slow: the
# other gains (a sweep of rendered frames each)
def test_separated_sections_within_half_pixel(gain: float) -> None:
    renderer = Renderer(params=RenderParams(gain=gain, seed=11))
    rng = np.random.default_rng(1)
    for k in range(25):
        truth = pair(rng.uniform([60.0, 60.0], [516.0, 708.0]), rng.uniform(14.0, 80.0), rng.uniform(0, math.pi))
        res = extract_points(renderer.render(truth, frame=k))
        assert res.n_found == 2 and not res.fused and res.method == "components"
        err = np.minimum(point_errors(truth, res).max(), point_errors(truth[::-1], res).max())
        assert err < 0.5, (k, err, res)


def test_separated_bmode_sections_within_half_pixel() -> None:
    """The calibrated B-mode shape (skewed, flat-topped) without texture and echo; the full look (whose echo at
    the threshold level and texture add noise) is measured statistically in test_vision_bmode.py."""
    renderer = Renderer(params=RenderParams(style="bmode", texture_cv=0.0, tail_count=0, seed=5))
    rng = np.random.default_rng(2)
    for k in range(20):
        truth = pair(rng.uniform([60.0, 80.0], [516.0, 688.0]), rng.uniform(28.0, 90.0), rng.uniform(0, math.pi))
        res = extract_points(renderer.render(truth, frame=k))
        assert res.n_found == 2 and not res.fused
        err = np.minimum(point_errors(truth, res).max(), point_errors(truth[::-1], res).max())
        assert err < 0.5, (k, err)


@pytest.mark.parametrize(
    ("seed", "angle"), [(0, 0.0), *(pytest.param(*c, marks=pytest.mark.slow) for c in ((1, 0.7), (2, 2.0)))]
)  # slow: the other labs (a sweep each)
def test_fused_sections_accurate_and_continuous(seed: int, angle: float) -> None:
    r = 5.0
    renderer = Renderer(params=RenderParams(radius_px=r, seed=seed))
    d_values = np.arange(4 * r, -1e-9, -0.25)
    mid = np.array([250.0, 400.0]) + np.random.default_rng(seed).uniform(0, 1, 2)
    runs = approach(renderer, mid, angle, d_values)
    first_truth, first = runs[0]
    flip = point_errors(first_truth[::-1], first).sum() < point_errors(first_truth, first).sum()
    errors = np.array([point_errors(t[::-1] if flip else t, res).max() for t, res in runs])
    measured = np.array([res.distance_px for _, res in runs])
    fused = np.array([res.fused for _, res in runs])
    assert fused.sum() > 40 and fused[-1]  # the whole overlap range is covered by the fused path
    assert (np.array([res.n_found for _, res in runs]) == 2).all()
    assert errors.max() < 1.0
    assert np.abs(np.diff(measured)).max() < 1.0
    assert measured[-1] < 0.5


@pytest.mark.parametrize("model", ["template", "kmeans_dc"])
def test_full_overlap_distance_below_half_pixel(model: str) -> None:
    """Sections seen apart and tracked into full overlap: fused, both points on the common center."""
    renderer = Renderer(params=RenderParams(seed=9))
    rng = np.random.default_rng(3)
    params = VisionParams(fused_model=model)
    for _ in range(8):
        center = rng.uniform([60.0, 60.0], [516.0, 708.0])
        angle = rng.uniform(0, math.pi)
        runs = approach(renderer, center, angle, np.concatenate([np.arange(24.0, 0.0, -2.0), [0.0]]), params)
        truth, res = runs[-1]
        assert res.n_found == 2 and res.fused and res.method == model
        assert res.distance_px < 0.5
        assert np.isfinite(res.points_px).all() and point_errors(truth, res).max() < 0.5


def test_kmeans_dc_beats_kmeans_and_centroid_when_fused() -> None:
    renderer = Renderer(params=RenderParams(seed=4))
    truth = pair(np.array([300.2, 350.7]), 6.0, 0.3)
    img = renderer.render(truth, frame=0)
    history = pair(np.array([300.0, 350.5]), 7.0, 0.3)  # two sections tracked up to the last frame
    dist = {
        m: extract_points(img, history, VisionParams(fused_model=m)).distance_px for m in ("centroid", "kmeans")
    }
    res = extract_points(img, history, VisionParams(fused_model="kmeans_dc"))
    assert dist["centroid"] == pytest.approx(0.0)
    assert abs(res.distance_px - 6.0) < 0.5 < abs(dist["kmeans"] - 6.0)  # 2 d_m overestimates
    assert res.diagnostics.d_m_px > res.diagnostics.d_c_px > 0
    assert res.diagnostics.r_px == pytest.approx(5.0, abs=1.0) and len(res.diagnostics.areas_px) == 2


@pytest.mark.slow  # a sweep of rendered frames
def test_fused_elliptic_sections_use_the_learnt_aspect() -> None:
    """The paper's k-means + d_c with the aspect learnt while apart, on elliptic sections."""
    elliptic = dict(bmode_aspect=2.0, bmode_axial_skew=1.0, bmode_power=3.0, texture_cv=0.0, tail_count=0)
    renderer = Renderer(params=RenderParams(style="bmode", seed=6, **elliptic))
    kdc = VisionParams(fused_model="kmeans_dc")
    runs = approach(renderer, np.array([260.4, 380.3]), 0.4, np.arange(40.0, -1e-9, -0.5), kdc)
    errors = np.array([point_errors(t, res).max() for t, res in runs])
    assert runs[-1][1].diagnostics.aspect == pytest.approx(2.0, abs=0.15)
    assert errors.max() < 1.0
    disks = kdc.model_copy(update={"section_aspect": 1.0})
    fixed = approach(renderer, np.array([260.4, 380.3]), 0.4, [40.0, 4.0], disks)
    assert point_errors(*fixed[-1]).max() > 1.0  # treating ellipses as disks is wrong: the aspect matters


# ---------------------------------------------------------------- identity across frames


@pytest.mark.parametrize("offset_px", [0.0, pytest.param(3.0, marks=pytest.mark.slow)])  # slow: the second sweep
def test_no_swap_when_sections_cross(offset_px: float) -> None:
    renderer = Renderer(params=RenderParams(seed=8))
    res, worst = None, 0.0
    for k, x in enumerate(np.arange(-15.0, 15.01, 0.5)):
        w1 = np.array([300.0 - 0.5 * offset_px, 400.0 + x])  # wire 1 moves right, wire 2 left
        w2 = np.array([300.0 + 0.5 * offset_px, 400.0 - x])
        res = extract_points(renderer.render(np.stack([w1, w2]), frame=k), previous=res)
        assert res.n_found == 2
        p1, p2 = res.points_px
        worst = max(worst, np.hypot(*(p1 - w1)), np.hypot(*(p2 - w2)))
        if abs(x) > 1.5:
            assert np.hypot(*(p1 - w1)) < np.hypot(*(p1 - w2)), (k, x, res.points_px)
    assert worst < 1.0


def test_identity_kept_through_fusion_and_separation_back() -> None:
    renderer = Renderer(params=RenderParams(seed=12))
    d_values = np.concatenate([np.arange(20.0, 3.0, -0.5), np.arange(3.0, 20.01, 0.5)])
    runs = approach(renderer, np.array([200.0, 500.0]), 2.5, d_values)  # wire 1 starts on the right
    assert runs[0][1].points_px[0, 1] < runs[0][1].points_px[1, 1]  # no history: P1 is the left one
    for truth, res in runs:
        assert point_errors(truth[::-1], res).max() < 1.0


def test_lone_section_is_reported_with_its_identity() -> None:
    renderer = Renderer(params=RenderParams(seed=13))
    truth = np.array([[200.0, 300.0], [260.0, 420.0]])
    res = extract_points(renderer.render(truth, frame=0))
    res = extract_points(renderer.render(np.stack([truth[0], [np.nan, np.nan]]), frame=1), previous=res)
    assert res.n_found == 1 and not res.fused and res.method == "single"
    assert np.hypot(*(res.points_px[0] - truth[0])) < 0.5 and np.isnan(res.points_px[1]).all()
    res = extract_points(renderer.render(truth, frame=2), previous=res)
    assert res.n_found == 2 and point_errors(truth, res).max() < 0.5


# ---------------------------------------------------------------- ROI, blobs, determinism


def test_roi_follows_points_and_falls_back_to_full_frame() -> None:
    renderer = Renderer(params=RenderParams(seed=14))
    truth = np.array([[300.0, 300.0], [310.0, 330.0]])
    img = renderer.render(truth, frame=0)
    full = extract_points(img)
    tracked = extract_points(img, previous=full)
    r0, r1, c0, c1 = tracked.diagnostics.roi
    assert (r1 - r0) * (c1 - c0) < img.size / 10 and not tracked.diagnostics.full_frame_retry
    assert np.abs(tracked.points_px - full.points_px).max() < 0.1
    stale = np.array([[100.0, 600.0], [110.0, 630.0]])  # points elsewhere: nothing in that ROI
    lost = extract_points(img, previous=stale)
    assert lost.diagnostics.full_frame_retry and lost.diagnostics.roi == (0, 576, 0, 768)
    assert lost.n_found == 2 and point_errors(truth, lost).max() < 0.5


def test_more_than_two_blobs_keeps_the_two_largest() -> None:
    img = Renderer(params=RenderParams(seed=15)).render(np.array([[200.0, 200.0], [220.0, 400.0]]), frame=0)
    small = Renderer(params=RenderParams(radius_px=3.0, seed=15)).render(np.array([[400.0, 600.0]]), frame=0)
    img = np.maximum(img, small)
    res = extract_points(img)
    assert res.n_found == 2 and res.diagnostics.n_blobs == 3 and res.diagnostics.dropped == 1
    assert "kept 2 largest of 3" in res.diagnostics.note
    assert point_errors(np.array([[200.0, 200.0], [220.0, 400.0]]), res).max() < 0.5


def test_component_statistics_match_opencv() -> None:
    img = Renderer(params=RenderParams(seed=16)).render(np.array([[100.0, 100.0], [300.0, 500.0]]), frame=0)
    params = VisionParams(subpixel_edge=0.0)
    res = extract_points(img, params=params)
    binary = cv2.morphologyEx(
        (img > res.diagnostics.threshold).astype(np.uint8),
        cv2.MORPH_CLOSE,
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)),
    )
    n, _, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= params.min_area_px]
    expected = sorted((cents[i, 1], cents[i, 0]) for i in big)
    assert np.allclose(sorted(map(tuple, res.points_px)), expected, atol=1e-9)
    assert sorted(res.diagnostics.areas_px) == sorted(float(stats[i, cv2.CC_STAT_AREA]) for i in big)


def test_labels_of_the_foreground_box_are_those_of_the_whole_mask() -> None:
    """The extractor closes and labels only the box of the foreground: the labels (their numbering decides
    between blobs of equal area), boxes and centres OpenCV gives on the whole mask, bitwise, wherever the box
    falls, and the label buffer all 0 again outside the box for the next frame."""
    rng = np.random.default_rng(0)
    variants = [{}, {"connectivity": 4, "close_kernel_px": 5}, {"close_kernel_px": 0}]
    extractors = [PointExtractor(VisionParams(min_area_px=1, **v)) for v in variants]
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(8, 90, 2))
        mask = (rng.random((h, w)) < 0.02).astype(np.uint8)
        for _ in range(int(rng.integers(1, 7))):  # equal blocks (ties in area) at odd and even offsets
            r, c = rng.integers(0, h), rng.integers(0, w)
            mask[r : r + 3, c : c + 4] = 1
        for e in extractors:
            whole = mask if e._kernel is None else cv2.morphologyEx(mask, cv2.MORPH_CLOSE, e._kernel)
            n, expected, stats, cents = cv2.connectedComponentsWithStats(
                whole, connectivity=e.params.connectivity, ltype=cv2.CV_32S
            )
            labels = e._labels_view(h, w)
            box, work = e._closed_box(mask)
            blobs, _, _ = e._components(work, labels, box, (0, 0))
            assert np.array_equal(labels, expected)
            assert [b.label for b in blobs] == sorted(range(1, n), key=lambda i: -stats[i, cv2.CC_STAT_AREA])[:2]
            for b in blobs:
                x, y, bw, bh, area = stats[b.label].tolist()
                assert b.area == area and b.box == (y, y + bh, x, x + bw)
                assert b.center.tolist() == [cents[b.label, 1], cents[b.label, 0]]


def test_deterministic_and_reusable_extractor() -> None:
    renderer = Renderer(params=RenderParams(seed=17))
    img = renderer.render(pair(np.array([300.0, 300.0]), 5.0, 0.9), frame=0)
    prev = np.array([[300.0, 297.0], [300.0, 303.0]])
    a, b = extract_points(img, previous=prev), PointExtractor()(img, previous=prev)
    assert np.array_equal(a.points_px, b.points_px) and a.diagnostics == b.diagnostics
    assert np.array_equal(extract_points(img, previous=prev).points_px, a.points_px)


# ---------------------------------------------------------------- bad and degenerate input


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((50, 60), np.float32), "uint8"),
        (np.zeros((50, 60), bool), "uint8"),
        (np.zeros((50, 60, 3), np.uint8), "2-D grayscale.*cvtColor"),
        (np.zeros((0, 60), np.uint8), "empty"),
        (np.zeros(60, np.uint8), "2-D"),
        ([[0, 1], [2, 3]], "numpy array"),
    ],
)
def test_bad_input_raises_clear_value_error(image: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        extract_points(image)


def test_bad_previous_raises_clear_value_error() -> None:
    with pytest.raises(ValueError, match="previous"):
        extract_points(np.zeros((50, 60), np.uint8), previous=np.zeros(3))


def degenerate_frames() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    one_pixel = np.zeros((576, 768), np.uint8)
    one_pixel[100, 200] = 255
    sparse = np.where(rng.random((576, 768)) < 0.01, 255, 0).astype(np.uint8)
    return {
        "blank": np.zeros((576, 768), np.uint8),
        "saturated": np.full((576, 768), 255, np.uint8),
        "one pixel": one_pixel,
        "salt noise": sparse,
        "uniform noise": rng.integers(0, 256, (576, 768), dtype=np.uint8),
        "gaussian noise": np.clip(rng.normal(128, 30, (576, 768)), 0, 255).astype(np.uint8),
        "tiny image": np.full((1, 1), 200, np.uint8),
    }


@pytest.mark.parametrize("name", list(degenerate_frames()))
def test_degenerate_frames_give_no_points(name: str) -> None:
    img = degenerate_frames()[name]
    for previous in (None, np.array([[100.0, 200.0], [110.0, 230.0]])):
        res = extract_points(img, previous=previous)
        assert res.n_found == 0 and not res.fused and np.isnan(res.points_px).all()
        assert res.method in ("none", "rejected") and res.diagnostics.note
        assert math.isnan(res.distance_px)


@pytest.mark.parametrize("mode", ["otsu", "fixed"])
def test_other_threshold_modes_run(mode: str) -> None:
    truth = np.array([[200.0, 200.0], [220.0, 400.0]])
    img = Renderer(params=RenderParams(speckle_mean=0.0)).render(truth)
    res = extract_points(img, params=VisionParams(threshold_mode=mode))
    assert res.n_found == 2 and point_errors(truth, res).max() < 0.5


def test_vision_params_are_a_strict_config_block() -> None:
    params = VisionParams.model_validate({"close_kernel_px": 5, "roi_margin_px": 0, "section_aspect": 1.8})
    assert params.close_kernel_px == 5 and params.section_aspect == 1.8
    with pytest.raises(ValidationError):
        VisionParams.model_validate({"threshold": 12})
    with pytest.raises(ValidationError):
        VisionParams(threshold_mode="adaptive")
