"""Solver on 54 real tracked cross-wire samples (LSQRRecipes), against the reference least-squares result."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.calibration import CalibrationError, solve_point_phantom
from usrobot.spatial import PAPER_ROUGH

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "crosswire-lsqrrecipes"

# Reference Levenberg-Marquardt result of LSQRRecipes on these samples (data README), in mm and degrees.
REF_SCALES_MM = (0.147821, 0.139810)
REF_T3_MM = (43.626, -31.030, 7.102)
REF_OMEGA_ZYX_DEG = (89.050, -5.386, -178.215)  # R3 = Rz(oz) Ry(oy) Rx(ox)
REF_T1_MM = (201.406, 14.329, 33.845)
REF_RMS_MM, REF_MEAN_MM, REF_MAX_MM = 0.9802, 0.8437, 2.972


@pytest.fixture(scope="module")
def samples() -> tuple[np.ndarray, np.ndarray]:
    """(base_T_ee in metres, pixels as our (row, col) = their (u, v))."""
    if not DATA.is_dir():
        pytest.skip(f"../shared not found: {DATA}")
    rows = np.loadtxt(DATA / "crossWirePhantomTransformations.txt").reshape(-1, 3, 4)
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :] = rows
    T[:, 3, 3] = 1.0
    T[:, :3, 3] *= 1e-3  # tracker mm -> m
    # their u multiplies the first image axis (m_x), as our row multiplies Sx: row := u, col := v
    pixels = np.loadtxt(DATA / "crossWirePhantom2DPoints.txt")
    assert T.shape == (54, 4, 4) and pixels.shape == (54, 2)
    return T, pixels


def test_reaches_reference_optimum_from_paper_rough_guess(samples) -> None:
    """The reference is ordinary least squares: the isotropic noise model must reach the same optimum."""
    T, pixels = samples
    result = solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH, noise="isotropic")
    cal = result.calibration
    assert result.n_samples == 54
    assert result.rms_residual_m * 1e3 == pytest.approx(REF_RMS_MM, rel=5e-3)
    assert result.distances_m.mean() * 1e3 == pytest.approx(REF_MEAN_MM, rel=5e-3)
    assert result.distances_m.max() * 1e3 == pytest.approx(REF_MAX_MM, rel=5e-3)
    assert cal.sx_m_per_px * 1e3 == pytest.approx(REF_SCALES_MM[0], rel=5e-3)
    assert cal.sy_m_per_px * 1e3 == pytest.approx(REF_SCALES_MM[1], rel=5e-3)
    assert np.allclose(result.point_base_m * 1e3, REF_T1_MM, atol=0.05)
    assert np.allclose(np.asarray(cal.translation_m) * 1e3, REF_T3_MM, atol=0.05)
    # their Euler convention differs: compare rotation matrices
    R_ref = Rotation.from_euler("ZYX", REF_OMEGA_ZYX_DEG, degrees=True).as_matrix()
    angle = np.rad2deg(Rotation.from_matrix(R_ref.T @ result.ee_T_probe[:3, :3]).magnitude())
    assert angle < 0.01
    # tracked real data: well conditioned, ~1 mm noise -> sub-mm, sub-degree uncertainties, no warnings
    assert result.warnings == []
    assert result.condition_number < 100
    assert 0 < result.std["tx_m"] < 1e-3 and 0 < result.std["euler_a_deg"] < 1.0


def test_anisotropic_model_stays_within_the_reference_uncertainty(samples) -> None:
    """The default (anisotropic, 54 samples) fit weights the tracker's noise by direction: same answer within
    2 sigma of the reference fit, no outliers on this clean data, and the noise axes are resolved."""
    T, pixels = samples
    ref = solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH, noise="isotropic")
    fgls = solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH)
    assert fgls.noise_model == "anisotropic" and ref.noise_model == "isotropic"
    vec = lambda r: np.r_[r.calibration.scales, r.calibration.translation_m, r.calibration.euler_xyz_deg]  # noqa: E731
    names = ("sx_m_per_px", "sy_m_per_px", "tx_m", "ty_m", "tz_m", "euler_a_deg", "euler_b_deg", "euler_c_deg")
    z = (vec(fgls) - vec(ref)) / np.array([ref.std[k] for k in names])
    assert np.all(np.abs(z) < 2.0), dict(zip(names, z.round(2), strict=True))
    assert fgls.outliers == () and fgls.warnings == []
    axes = np.sqrt(np.linalg.eigvalsh(fgls.residual_covariance_m2)) * 1e3
    assert 0.2 < axes[0] < axes[-1] < 1.5  # mm: the tracker's ~1 mm noise, not one isotropic value
    assert axes[-1] > 1.5 * axes[0]


def test_real_tracker_rigidity_passes_and_worse_is_refused(samples) -> None:
    T, pixels = samples
    measured = [geo.rigidity_error(R) for R in T[:, :3, :3]]
    assert 1e-3 < max(measured) < 5e-3  # the tracker's float32-ish rotations are off by ~1e-3...
    solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH)  # ...which the default tolerance accepts

    bad = T.copy()
    bad[17, :3, :3] = T[17, :3, :3] @ np.diag([1.0, 1.0, 1.004])  # |R^T R - I| ~ 8e-3, det off by 4e-3
    err = geo.rigidity_error(bad[17, :3, :3])
    assert err > 1e-2
    with pytest.raises(CalibrationError, match=rf"sample 17: .*rigidity error {err:.3g} > tolerance 0.005"):
        solve_point_phantom(bad, pixels, (0.0, 0.0), PAPER_ROUGH)


def test_unconverted_millimetres_are_refused(samples) -> None:
    T, pixels = samples
    T_mm = T.copy()
    T_mm[:, :3, 3] *= 1e3
    with pytest.raises(CalibrationError, match="are the poses in metres"):
        solve_point_phantom(T_mm, pixels, (0.0, 0.0), PAPER_ROUGH)


def test_robust_loss_stays_near_the_least_squares_optimum(samples) -> None:
    """No gross outliers in this data: a robust fit moves the scales by well under their 3 sigma."""
    T, pixels = samples
    plain = solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH)
    with pytest.warns(UserWarning, match="down-weighted"):
        robust = solve_point_phantom(T, pixels, (0.0, 0.0), PAPER_ROUGH, loss="soft_l1", f_scale_m=1e-3)
    for k, name in enumerate(("sx_m_per_px", "sy_m_per_px")):
        assert abs(robust.calibration.scales[k] - plain.calibration.scales[k]) < 3 * plain.std[name]
