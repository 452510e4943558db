"""Solver noise models, honest 1-sigma values and outliers the campaign can act on (issue 13 points 3, 6).

The data mimic what the servo records: each sample's point is off the phantom point along one base-frame
direction (the plane rests a few tens of micrometres off the crossing, the sections' midpoint then moves along
the wires' mean direction), plus a small in-plane extractor error.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from test_solver import CENTER, make_poses, param_vector, random_calibration

from usrobot.calibration import (
    MIN_SAMPLES,
    STD_NAMES,
    CalibrationError,
    CalibrationWarning,
    drop_outliers,
    solve_point_phantom,
)
from usrobot.calibration import solver as solver_mod
from usrobot.spatial import PAPER_ROUGH, SpatialCalibration

#: Spread along the fixed direction (plane off the crossing) and the in-plane extractor error, metres.
ALONG_M, IN_PLANE_M = 40e-6, 3e-6


def displace(
    T: np.ndarray, px: np.ndarray, cal: SpatialCalibration, errors_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses and pixels whose sample points are the exact ones plus ``errors_m`` (N, 3), base frame: the pose
    moves along the image normal by the normal part, the pixel by the in-plane part."""
    T2, px2 = T.copy(), px.copy()
    base_T_probe = T @ cal.ee_T_probe()
    for i, e in enumerate(errors_m):
        R = base_T_probe[i, :3, :3]
        local = R.T @ e
        T2[i, :3, 3] += R[:, 2] * local[2]
        px2[i] += local[:2] / cal.scales
    return T2, px2


def servo_like_data(seed: int, n: int = 20) -> tuple[SpatialCalibration, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, n, tilt_deg=15.0)
    w = rng.normal(0, 0.3, 3) + np.array([0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)
    err = np.outer(rng.normal(0, ALONG_M, n), w) + rng.normal(0, IN_PLANE_M, (n, 3))
    T2, px2 = displace(T, px, cal, err)
    return cal, T2, px2, point


def z_scores(result, cal: SpatialCalibration, point: np.ndarray) -> np.ndarray:
    est = param_vector(result.calibration, result.point_base_m)
    sigma = np.array([result.std[k] for k in STD_NAMES])
    return (est - param_vector(cal, point)) / sigma


@pytest.mark.slow  # statistics: 32 solves over 16 labs
def test_anisotropic_model_is_more_accurate_and_its_sigma_honest() -> None:
    z_iso, z_aniso, t_iso, t_aniso, axes = [], [], [], [], []
    for seed in range(16):
        cal, T, px, point = servo_like_data(100 + seed)
        with warnings.catch_warnings():
            warnings.simplefilter("error", CalibrationWarning)  # no false outlier on clean data
            iso = solve_point_phantom(T, px, CENTER, PAPER_ROUGH, noise="isotropic")
            aniso = solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
        assert aniso.noise_model == "anisotropic" and iso.noise_model == "isotropic"
        z_iso.append(z_scores(iso, cal, point))
        z_aniso.append(z_scores(aniso, cal, point))
        t_iso.append(np.linalg.norm(np.subtract(iso.calibration.translation_m, cal.translation_m)))
        t_aniso.append(np.linalg.norm(np.subtract(aniso.calibration.translation_m, cal.translation_m)))
        axes.append(np.sqrt(np.linalg.eigvalsh(aniso.residual_covariance_m2)))
    # the covariance found the direction: one axis about ALONG_M, the two others about the in-plane noise
    axes = np.array(axes)
    assert np.all(axes[:, 2] > 4 * axes[:, 1])
    assert 0.7 * ALONG_M < np.median(axes[:, 2]) < 1.3 * ALONG_M
    assert 0.5 * IN_PLANE_M < np.median(axes[:, :2]) < 2 * IN_PLANE_M
    assert np.median(t_aniso) < 0.5 * np.median(t_iso)
    for z in (np.array(z_iso), np.array(z_aniso)):  # both 1-sigma values are honest (sandwich)
        rms = np.sqrt(np.mean(z**2, axis=0))
        assert np.all(rms < 2.0), dict(zip(STD_NAMES, rms.round(2), strict=True))
        assert np.all(np.abs(z.mean(axis=0)) < 1.0)


def test_small_sample_sets_stay_isotropic_with_honest_sigma() -> None:
    n = solver_mod.MIN_SAMPLES_ANISOTROPIC - 1
    zs = []
    for seed in range(16):
        cal, T, px, point = servo_like_data(200 + seed, n=n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            r = solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
        assert r.noise_model == "isotropic"
        zs.append(z_scores(r, cal, point))
    rms = np.sqrt(np.mean(np.array(zs) ** 2, axis=0))
    assert np.all(rms < 2.0), dict(zip(STD_NAMES, rms.round(2), strict=True))


def test_gross_outlier_is_left_out_of_the_anisotropic_fit_and_reported() -> None:
    cal, T, px, _ = servo_like_data(300)
    T[4, :3, 3] += np.array([0.004, -0.006, 0.009])  # a false crossing: the plane 11 mm off
    with pytest.warns(CalibrationWarning, match=r"possible outliers: sample\(s\) \[4\]"):
        r = solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
    assert [o.index for o in r.outliers] == [4]
    assert r.outliers[0].distance_m > 5e-3 and r.outliers[0].score > 100
    assert np.linalg.norm(np.subtract(r.calibration.translation_m, cal.translation_m)) < 1e-4
    assert r.rms_residual_m > 1e-3  # the RMS still counts every sample: the outlier is not hidden
    d = json.loads(json.dumps(r.to_json_dict()))
    assert d["outliers"][0]["index"] == 4 and d["outliers"][0]["distance_mm"] > 5
    assert d["noise_model"] == "anisotropic" and len(d["residual_axes_mm"]) == 3


@pytest.mark.parametrize("noise", ["auto", "isotropic"])
def test_drop_outliers_removes_them_one_by_one_and_reports_what_it_did(noise: str) -> None:
    cal, T, px, _ = servo_like_data(301)
    bad = [2, 11]
    T[2, :3, 3] += np.array([0.0, 0.0, 0.006])
    px[11] += np.array([40.0, -25.0])
    out = drop_outliers(T, px, CENTER, PAPER_ROUGH, noise=noise)
    assert sorted(o.index for o in out.dropped) == bad  # indices into the input
    assert out.clean and out.result.outliers == ()
    assert sorted(set(range(20)) - set(out.kept.tolist())) == bad
    assert all(h > 2e-3 for h in out.held_out_distance_m)  # still far under the clean calibration
    assert out.result.n_samples == 18
    assert np.linalg.norm(np.subtract(out.result.calibration.translation_m, cal.translation_m)) < 1e-4
    assert {d["index"] for d in out.to_json_dict()["dropped"]} == set(bad)
    if noise == "isotropic":
        assert np.linalg.norm(np.subtract(out.first.calibration.translation_m, cal.translation_m)) > 1e-3


def test_drop_outliers_stops_at_its_limits() -> None:
    _, T, px, _ = servo_like_data(302, n=MIN_SAMPLES + 1)
    T[[0, 3], :3, 3] += np.array([[0.0, 0.0, 0.01], [0.01, 0.0, 0.0]])
    out = drop_outliers(T, px, CENTER, PAPER_ROUGH)
    assert len(out.kept) >= MIN_SAMPLES and len(out.dropped) <= 1
    _, T, px, _ = servo_like_data(303)
    T[[0, 3, 7], :3, 3] += 0.01
    with pytest.warns(CalibrationWarning, match="possible outliers"):  # the final solve's warning is re-emitted
        once = drop_outliers(T, px, CENTER, PAPER_ROUGH, max_drop=1)
    assert len(once.dropped) == 1 and not once.clean  # the others are still flagged: the caller sees it


def test_unknown_noise_model_is_refused() -> None:
    _, T, px, _ = servo_like_data(304)
    with pytest.raises(CalibrationError, match="unknown noise model 'gaussian'"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH, noise="gaussian")
