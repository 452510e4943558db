"""PRA and CR (issue 13 point 5): accuracy figures that do not come from the solve's own residuals."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from test_solver import CENTER, make_poses, random_calibration
from test_solver_noise import ALONG_M, displace

from usrobot import geometry as geo
from usrobot.calibration import (
    CalibrationError,
    CalibrationWarning,
    accuracy_summary,
    calibration_reproducibility,
    corners_in_flange,
    point_reconstruction_accuracy,
    reconstruct_points,
    solve_point_phantom,
)
from usrobot.calibration.accuracy import image_corners_px
from usrobot.spatial import PAPER_ROUGH, SpatialCalibration

IMAGE = (480, 640)


def noisy_set(rng: np.random.Generator, cal: SpatialCalibration, n: int, point: np.ndarray | None = None):
    """Poses and pixels of ``n`` samples of a point, each off it by ~ALONG_M along one direction (servo-like)."""
    T, px, p = make_poses(rng, cal, n, tilt_deg=15.0)
    if point is not None:  # the same phantom point: move the poses rigidly onto it
        T = T.copy()
        T[:, :3, 3] += point - p
        p = point
    w = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    err = np.outer(rng.normal(0, ALONG_M, n), w) + rng.normal(0, 3e-6, (n, 3))
    T2, px2 = displace(T, px, cal, err)
    return T2, px2, p


def test_reconstruct_points_is_eq2_and_exact_data_gives_zero_pra() -> None:
    rng = np.random.default_rng(40)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, 7)
    pts = reconstruct_points(cal, T, px, CENTER)
    np.testing.assert_allclose(pts, np.tile(point, (7, 1)), atol=1e-12)
    # eq. (2) by hand for one sample
    x, y = (px[3] - np.array(CENTER)) * cal.scales
    by_hand = geo.transform_points(T[3] @ cal.ee_T_probe(), np.array([x, y, 0.0]))
    np.testing.assert_allclose(pts[3], by_hand, atol=1e-14)
    pra = point_reconstruction_accuracy(cal, point, T, px, CENTER)
    assert pra.n == 7 and pra.max_m < 1e-12


def test_pra_sees_the_validation_noise_and_a_wrong_calibration() -> None:
    rng = np.random.default_rng(41)
    cal = random_calibration(rng)
    T, px, point = noisy_set(rng, cal, 25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res = solve_point_phantom(T[:20], px[:20], CENTER, PAPER_ROUGH)
    assert np.linalg.norm(res.point_base_m - point) < ALONG_M
    pra = point_reconstruction_accuracy(res.calibration, res.point_base_m, T[20:], px[20:], CENTER)
    assert pra.n == 5
    assert 0.1 * ALONG_M < pra.mean_m < 3 * ALONG_M  # held-out samples carry their own noise, nothing more
    assert pra.max_m >= pra.mean_m and pra.rms_m >= pra.mean_m
    wrong = SpatialCalibration(
        sx_m_per_px=res.calibration.sx_m_per_px * 1.01,
        sy_m_per_px=res.calibration.sy_m_per_px,
        translation_m=tuple(np.add(res.calibration.translation_m, [0.0, 1e-3, 0.0])),
        euler_xyz_deg=res.calibration.euler_xyz_deg,
    )
    bad = point_reconstruction_accuracy(wrong, res.point_base_m, T[20:], px[20:], CENTER)
    assert bad.mean_m > 10 * pra.mean_m and bad.mean_m > 5e-4
    d = json.loads(json.dumps(pra.to_json_dict()))
    assert d["n_validation_poses"] == 5 and d["pra_max_mm"] == pytest.approx(pra.max_m * 1e3)


def test_corners_in_flange() -> None:
    cal = SpatialCalibration(sx_m_per_px=1e-4, sy_m_per_px=2e-4, translation_m=(0.2, 0.0, 0.0),
                             euler_xyz_deg=(0.0, 0.0, 90.0))
    c = corners_in_flange(cal, (3, 5), (1.0, 2.0))
    np.testing.assert_array_equal(image_corners_px((3, 5)), [[0, 0], [0, 4], [2, 0], [2, 4]])
    # corner (2, 4): x = 1e-4, y = 4e-4 in the probe frame; Rz(90) maps (x, y) -> (-y, x)
    np.testing.assert_allclose(c[3], [0.2 - 4e-4, 1e-4, 0.0], atol=1e-15)
    with pytest.raises(CalibrationError, match="image size"):
        image_corners_px((0, 5))


@pytest.mark.slow  # statistics: 54 independent solves
def test_cr_is_the_spread_of_independent_calibrations() -> None:
    """CR from one data set estimates how far the corners of independent calibrations (fresh poses, fresh
    noise, same lab) scatter: measured directly, 1-2 times that scatter (on the safe side)."""
    rng = np.random.default_rng(42)
    cal = random_calibration(rng)
    point = np.array([0.6, 0.05, 0.25])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        corners = []
        for _ in range(24):
            T, px, _ = noisy_set(rng, cal, 20, point)
            solved = solve_point_phantom(T, px, CENTER, PAPER_ROUGH).calibration
            corners.append(corners_in_flange(solved, IMAGE, CENTER))
        q = np.asarray(corners)
        direct = np.sqrt(np.mean(np.sum((q - q.mean(axis=0)) ** 2, axis=2), axis=0))  # per corner
        T, px, _ = noisy_set(rng, cal, 20, point)
        cr = calibration_reproducibility(T, px, CENTER, PAPER_ROUGH, IMAGE)
    assert cr.n_failed == 0 and cr.n_resolves == 30 and cr.leave_out == 4
    ratio = cr.corner_spread_m / direct
    assert np.all((ratio > 0.7) & (ratio < 2.5)), ratio
    assert cr.cr_max_m >= cr.cr_m > 0
    summary = json.loads(json.dumps(accuracy_summary(None, cr)))
    assert summary["cr_mm"] == pytest.approx(cr.cr_m * 1e3) and summary["pra_mean_mm"] is None


def test_cr_of_exact_data_is_zero_and_bad_arguments_are_refused() -> None:
    rng = np.random.default_rng(43)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 9)
    cr = calibration_reproducibility(T, px, CENTER, PAPER_ROUGH, IMAGE)
    assert cr.cr_max_m < 1e-9
    with pytest.raises(CalibrationError, match="leave_out"):
        calibration_reproducibility(T[:6], px[:6], CENTER, PAPER_ROUGH, IMAGE)
    with pytest.raises(CalibrationError, match="leave_out"):
        calibration_reproducibility(T, px, CENTER, PAPER_ROUGH, IMAGE, leave_out=4)
    loo = calibration_reproducibility(T, px, CENTER, PAPER_ROUGH, IMAGE, leave_out=1)
    assert loo.n_resolves == 9 and loo.leave_out == 1  # every subset when there are few
    with pytest.raises(CalibrationError, match="validation poses"):
        point_reconstruction_accuracy(cal, np.zeros(3), T[:, :3], px, CENTER)
    with pytest.raises(CalibrationError, match="finite"):
        point_reconstruction_accuracy(cal, np.array([np.nan, 0, 0]), T, px, CENTER)
