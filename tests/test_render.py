"""Tests of the simulated B-mode renderer: reproducibility, sub-pixel accuracy, robustness to odd centers."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from usrobot.sim.render import Renderer, RenderParams


def intensity_centroid(img: np.ndarray, center: np.ndarray, half: int) -> np.ndarray:
    """Intensity-weighted centroid (row, col) of a window around ``center``."""
    r0, c0 = int(center[0]) - half, int(center[1]) - half
    win = img[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(float)
    rr, cc = np.mgrid[r0 : r0 + win.shape[0], c0 : c0 + win.shape[1]]
    return np.array([(win * rr).sum(), (win * cc).sum()]) / win.sum()


@pytest.mark.parametrize("style", ["disk", "bmode"])
def test_section_centroid_is_subpixel_accurate(style: str) -> None:
    renderer = Renderer(params=RenderParams(style=style, speckle_mean=0.0, tail_count=0))
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(60):
        center = rng.uniform([40.0, 60.0], [530.0, 700.0])
        img = renderer.render(center[None])
        errors.append(intensity_centroid(img, center, 24) - center)
    assert np.abs(errors).max() < 0.05


def test_disk_radius_and_level() -> None:
    params = RenderParams(radius_px=6.0, speckle_mean=0.0, blur_sigma_px=0.5)
    img = Renderer(params=params).render(np.array([[100.3, 200.6]]))
    assert img.dtype == np.uint8 and img.shape == (576, 768)
    assert img.max() == round(params.section_level)
    half_level_area = np.count_nonzero(img > params.section_level / 2)
    assert half_level_area == pytest.approx(np.pi * 6.0**2, rel=0.05)


def test_bmode_sections_are_wider_than_tall_with_tails_below() -> None:
    params = RenderParams(style="bmode", speckle_mean=0.0)
    img = Renderer(params=params).render(np.array([[100.0, 200.0]])).astype(float)
    core = img > params.section_level / 2
    rows, cols = np.nonzero(core)
    width, height = np.ptp(cols) + 1, np.ptp(rows) + 1
    assert 1.6 < width / height < 2.4
    below = img[int(rows.max()) + 3 : int(rows.max()) + 12, 195:206]  # past the section's own edge
    above = img[int(rows.min()) - 12 : int(rows.min()) - 2, 195:206]
    assert below.max() > 0.05 * params.section_level  # faint echo tail below...
    assert below.max() < 0.5 * params.section_level
    assert above.max() < below.max()  # ...and nothing comparable above


def test_frames_are_reproducible_per_seed_and_index() -> None:
    centers = np.array([[200.0, 300.0], [220.5, 340.25]])
    a, b = Renderer(params=RenderParams(seed=3)), Renderer(params=RenderParams(seed=3))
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
