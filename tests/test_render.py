"""Tests of the simulated B-mode renderer: reproducibility, sub-pixel accuracy, robustness to odd centers."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from usrobot.sim import render as render_mod
from usrobot.sim.render import Renderer, RenderParams


def intensity_centroid(img: np.ndarray, center: np.ndarray, half: int) -> np.ndarray:
    """Intensity-weighted centroid (row, col) of a window around ``center``."""
    r0, c0 = int(center[0]) - half, int(center[1]) - half
    win = img[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(float)
    rr, cc = np.mgrid[r0 : r0 + win.shape[0], c0 : c0 + win.shape[1]]
    return np.array([(win * rr).sum(), (win * cc).sum()]) / win.sum()


def threshold_centroid(img: np.ndarray, center: np.ndarray, half: int, share: float) -> np.ndarray:
    """Centroid (row, col) of the part above ``share`` of the peak in a window around ``center``, with
    sub-pixel edges (pixels weighted by a ramp of +-5 % of the peak around the level)."""
    r0, c0 = int(center[0]) - half, int(center[1]) - half
    win = img[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(float)
    rr, cc = np.mgrid[r0 : r0 + win.shape[0], c0 : c0 + win.shape[1]]
    w = np.clip((win / win.max() - share) / 0.1 + 0.5, 0.0, 1.0)
    return np.array([(w * rr).sum(), (w * cc).sum()]) / w.sum()


@pytest.mark.parametrize("style", ["disk", "bmode"])
def test_section_position_is_subpixel_accurate(style: str) -> None:
    """Disks: the intensity centroid is the center. B-mode sections are skewed (slower decay below), so their
    center is defined where a thresholding extractor finds it: the centroid above 20 % of the peak (the
    profile is sampled at pixel centers, without the disks' pixel-footprint smoothing: 0.1 px)."""
    params = RenderParams(style=style, speckle_mean=0.0, tail_count=0, texture_cv=0.0, section_level=250.0)
    renderer = Renderer(params=params)
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(60):
        center = rng.uniform([40.0, 60.0], [530.0, 700.0])
        img = renderer.render(center[None])
        if style == "disk":
            errors.append(intensity_centroid(img, center, 24) - center)
        else:
            errors.append(threshold_centroid(img, center, 30, 0.2) - center)
            assert abs(intensity_centroid(img, center, 30)[0] - center[0]) > 0.1  # skewed: the two differ
    assert np.abs(errors).max() < (0.05 if style == "disk" else 0.1)


def test_disk_radius_and_level() -> None:
    params = RenderParams(radius_px=6.0, speckle_mean=0.0, blur_sigma_px=0.5)
    img = Renderer(params=params).render(np.array([[100.3, 200.6]]))
    assert img.dtype == np.uint8 and img.shape == (576, 768)
    assert img.max() == round(params.section_level)
    half_level_area = np.count_nonzero(img > params.section_level / 2)
    assert half_level_area == pytest.approx(np.pi * 6.0**2, rel=0.05)


def half_max_extent(profile: np.ndarray, i0: int) -> tuple[float, float]:
    """Distances from ``i0`` to the half-maximum crossings on both sides (linear interpolation)."""
    half = 0.5 * profile[i0]
    out = []
    for step in (-1, 1):
        i = i0
        while profile[i + step] > half:
            i += step
        j = i + step
        out.append(abs(i - i0) + (profile[i] - half) / (profile[i] - profile[j]))
    return out[0], out[1]


@pytest.mark.parametrize(("radius", "aspect", "skew"), [(5.0, 1.75, 2.2), (4.0, 2.5, 1.0), (7.0, 1.3, 3.0)])
def test_bmode_section_shape(radius: float, aspect: float, skew: float) -> None:
    """Lateral FWHM / axial FWHM = aspect, axial FWHM = 2 r, half-max below / above the peak = skew."""
    params = RenderParams(
        style="bmode", radius_px=radius, bmode_aspect=aspect, bmode_axial_skew=skew, speckle_mean=0.0,
        texture_cv=0.0, tail_count=0, section_level=200.0,
    )
    img = Renderer(params=params).render(np.array([[200.0, 300.0]])).astype(float)
    pc = 300  # the section's column; its peak is above the center (the section decays slowly below)
    pr = int(np.argmax(img[:, pc]))
    up, down = half_max_extent(img[:, pc], pr)
    left, right = half_max_extent(img[pr], pc)
    assert up + down == pytest.approx(2 * radius, rel=0.08)
    assert down / up == pytest.approx(skew, rel=0.12)
    assert (left + right) / (up + down) == pytest.approx(aspect, rel=0.08)
    assert left == pytest.approx(right, abs=0.3)


def test_bmode_echo_below_and_nothing_above() -> None:
    params = RenderParams(style="bmode", speckle_mean=0.0, texture_cv=0.0, tail_level=0.2, tail_spacing=2.6)
    img = Renderer(params=params).render(np.array([[200.0, 300.0]])).astype(float)
    pc = 300
    pr = int(np.argmax(img[:, pc]))
    column = img[:, pc]
    depth = 2.6 * params.radius_px
    echo_row = pr + round(depth)
    assert column[echo_row] == pytest.approx(0.2 * column[pr], rel=0.15)
    assert column[echo_row] > column[echo_row - 3] and column[echo_row] > column[echo_row + 3]  # a bump
    assert column[pr - round(depth)] < 0.01 * column[pr]  # nothing comparable above
    no_echo = Renderer(params=params.model_copy(update={"tail_count": 0})).render(np.array([[200.0, 300.0]]))
    assert no_echo[echo_row, pc] < 0.02 * column[pr]


def test_bmode_texture_spread_and_per_frame_draw() -> None:
    base = dict(style="bmode", speckle_mean=0.0, tail_count=0, section_level=100.0)
    plain = Renderer(params=RenderParams(**base, texture_cv=0.0)).render(np.array([[200.0, 300.0]])).astype(float)
    textured = Renderer(params=RenderParams(**base, texture_cv=0.2, seed=4))
    a = textured.render(np.array([[200.0, 300.0]]), frame=3).astype(float)
    b = textured.render(np.array([[200.0, 300.0]]), frame=4).astype(float)
    core = plain > 0.5 * plain.max()
    ratio = a[core] / plain[core]
    assert ratio.mean() == pytest.approx(1.0, abs=0.05)
    assert ratio.std() == pytest.approx(0.2, rel=0.25)
    assert not np.array_equal(a, b)  # a fresh texture each frame
    assert np.array_equal(a, textured.render(np.array([[200.0, 300.0]]), frame=3))  # and reproducible


def test_frames_are_reproducible_per_seed_and_index() -> None:
    centers = np.array([[200.0, 300.0], [220.5, 340.25]])
    a = Renderer(params=RenderParams(seed=3))
    render_mod._speckle_bank.cache_clear()  # b computes its bank anew (renderers otherwise share one, read-only)
    b = Renderer(params=RenderParams(seed=3))
    assert b._bank is not a._bank and not b._bank.flags.writeable
    assert Renderer(params=RenderParams(seed=3))._bank is b._bank
    seq_a = [a.render(centers) for _ in range(3)]
    assert np.array_equal(b.render(centers, frame=2), seq_a[2])
    assert np.array_equal(b.render(centers, frame=0), seq_a[0])
    assert not np.array_equal(seq_a[0], seq_a[1])  # the speckle changes from frame to frame
    other_seed = Renderer(params=RenderParams(seed=4)).render(centers, frame=0)
    assert not np.array_equal(other_seed, seq_a[0])


def test_speckle_level_and_gain() -> None:
    for gain in (1.0, 1.5):
        img = Renderer(params=RenderParams(speckle_mean=20.0, gain=gain)).render(np.empty((0, 2)))
        assert img.mean() == pytest.approx(20.0 * gain, rel=0.05)
        assert np.median(img) < img.mean() * 1.1  # Rayleigh-like: long bright tail


def test_nan_and_off_image_centers_are_skipped() -> None:
    renderer = Renderer(params=RenderParams(seed=1))
    empty = renderer.render(np.empty((0, 2)), frame=5)
    odd = np.array([[np.nan, 100.0], [50.0, np.inf], [-500.0, 10.0], [100.0, 5000.0], [1e300, 1e300]])
    assert np.array_equal(renderer.render(odd, frame=5), empty)
    corner = renderer.render(np.array([[-2.0, -2.0], [577.0, 769.0]]), frame=5)  # partly visible
    assert corner[0, 0] > empty[0, 0] and corner[-1, -1] > empty[-1, -1]


def test_out_buffer_is_filled_and_checked() -> None:
    renderer = Renderer(shape=(64, 80), params=RenderParams(seed=2))
    out = np.zeros((64, 80), np.uint8)
    res = renderer.render(np.array([[30.0, 40.0]]), out=out, frame=0)
    assert res is out and out.max() > 200
    with pytest.raises(ValueError, match="out must be uint8"):
        renderer.render(np.array([[30.0, 40.0]]), out=np.zeros((64, 81), np.uint8))


def test_params_reject_unknown_keys_and_bad_values() -> None:
    with pytest.raises(ValidationError):
        RenderParams(radius=5.0)
    with pytest.raises(ValidationError):
        RenderParams(radius_px=-1.0)
    with pytest.raises(ValueError, match="shape"):
        Renderer(shape=(0, 10))


@pytest.fixture(scope="module")
def calibration_tool():
    """``tools/bmode_calibration.py`` (the measurements the bmode style is calibrated with)."""
    path = Path(__file__).resolve().parents[1] / "tools" / "bmode_calibration.py"
    spec = importlib.util.spec_from_file_location("bmode_calibration", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not (module.DATA / "truth.json").is_file():
        pytest.skip(f"../shared not found: {module.DATA / 'truth.json'}")
    return module


def test_bmode_default_look_matches_the_real_crops(calibration_tool) -> None:
    """The bmode defaults (with the real crops' black background, speckle_mean 0) measured like the real
    PLUS crops, every 8th crop: section size, shape, texture and axial profile (echo region aside)."""
    tool = calibration_tool
    crops = tool.load_crops()[::8]
    real = tool.measure(crops)
    rendered = tool.measure(tool.render_like(crops, RenderParams(style="bmode", speckle_mean=0.0)))
    for key, rel in (("fwhm_lateral_px", 0.12), ("fwhm_axial_px", 0.12), ("elongation", 0.12), ("width_px", 0.15)):
        assert rendered[key][1] == pytest.approx(real[key][1], rel=rel), key
    assert rendered["core_cv"][1] == pytest.approx(real["core_cv"][1], abs=0.04)
    assert rendered["peak"][1] == pytest.approx(real["peak"][1], abs=15.0)
    rows = (tool.ROWS >= -10) & (tool.ROWS <= 8)  # the echo (rows 9-15) is drawn on every section, real: 28 %
    assert np.abs(np.subtract(rendered["axial_profile"], real["axial_profile"])[rows]).mean() < 0.06
    assert np.abs(np.subtract(rendered["lateral_profile"], real["lateral_profile"])).mean() < 0.06
    assert rendered["background"]["zero_share"] > 0.95 and real["background"]["zero_share"] > 0.95
