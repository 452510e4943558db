"""The extractor with its DEFAULT parameters on 239 real B-mode crops (PLUS toolkit data, ../shared)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from usrobot.vision import VisionParams, extract_points

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus-nwire-pairs"


@pytest.fixture(scope="module")
def crops() -> list[tuple[str, np.ndarray, np.ndarray]]:
    truth_file = DATA / "truth.json"
    if not truth_file.is_file():
        pytest.skip(f"../shared not found: {truth_file}")
    out = []
    for rec in json.loads(truth_file.read_text()):
        img = cv2.imread(str(DATA / rec["file"]), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.dtype == np.uint8 and img.ndim == 2, rec["file"]
        out.append((rec["file"], img, np.array([[p["row"], p["col"]] for p in rec["points"]])))
    return out


def errors_px(img: np.ndarray, truth: np.ndarray, params: VisionParams) -> np.ndarray:
    """Per-truth-point error (best pairing); inf for a point not found or a fused answer."""
    res = extract_points(img, params=params)
    if res.n_found != 2 or res.fused:
        return np.full(2, np.inf)
    direct = np.hypot(*(res.points_px - truth).T)
    swapped = np.hypot(*(res.points_px[::-1] - truth).T)
    return direct if direct.sum() <= swapped.sum() else swapped


def success_and_median(crops, params: VisionParams, gain: float = 1.0) -> tuple[float, float]:
    """Share of crops with both sections within 3 px, and the median point error."""
    errs = np.array([errors_px(np.clip(img * gain, 0, 255).astype(np.uint8), truth, params) for _, img, truth in crops])
    return float((errs.max(axis=1) <= 3.0).mean()), float(np.median(errs))


def test_real_crops_with_default_parameters(crops) -> None:
    assert len(crops) == 239
    success, median = success_and_median(crops, VisionParams())
    assert success >= 0.95, f"both sections within 3 px in only {success:.1%} of the crops"
    assert median <= 1.0


@pytest.mark.parametrize("gain", [0.4, 1.5])
def test_real_crops_at_other_gains(crops, gain: float) -> None:
    """The default threshold follows the gain; a fixed level that is fine at gain 1 is not."""
    success, median = success_and_median(crops, VisionParams(), gain)
    assert success >= 0.95 and median <= 1.0
    if gain < 1.0:
        fixed = VisionParams(threshold_mode="fixed", threshold_level=60)
        assert success_and_median(crops, fixed)[0] >= 0.95  # this level is fine at the recorded gain...
        assert success_and_median(crops, fixed, gain)[0] < 0.9  # ...and misses faint crops at a lower one
