"""Detmer point-phantom solver on synthetic data built here, independently of the simulator."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.calibration import (
    MIN_SAMPLES,
    STD_NAMES,
    CalibrationError,
    CalibrationWarning,
    solve_point_phantom,
)
from usrobot.calibration import solver as solver_mod
from usrobot.interfaces import UsrobotError
from usrobot.spatial import PAPER_ROUGH, PixelRC, SpatialCalibration

CENTER = (240.0, 320.0)


def random_calibration(rng: np.random.Generator) -> SpatialCalibration:
    """Any orientation, any translation within 25 cm, scales 0.05-0.3 mm/px."""
    return SpatialCalibration(
        sx_m_per_px=rng.uniform(5e-5, 3e-4),
        sy_m_per_px=rng.uniform(5e-5, 3e-4),
        translation_m=tuple(rng.uniform(-0.25, 0.25, 3)),
        euler_xyz_deg=tuple(Rotation.random(random_state=rng).as_euler("XYZ", degrees=True)),
    )


def make_poses(
    rng: np.random.Generator,
    cal: SpatialCalibration,
    n: int,
    tilt_deg: float = 35.0,
    axis: np.ndarray | None = None,
    center: tuple[float, float] = CENTER,
    pixels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(base_T_ee, pixels, point): random probe orientations within ``tilt_deg`` of a random one (about one
    ``axis`` only if given), random (or given) target pixels, and the flange pose putting the point there."""
    point = np.array([0.6, 0.0, 0.2]) + rng.uniform(-0.3, 0.3, 3)
    if axis is None:
        rv = Rotation.random(n, random_state=rng).as_rotvec()
        rv /= np.linalg.norm(rv, axis=1, keepdims=True)
    else:
        rv = np.tile(np.asarray(axis, dtype=float), (n, 1))
    rv *= np.deg2rad(rng.uniform(-tilt_deg, tilt_deg, n))[:, None]
    base_R_probe = (Rotation.random(random_state=rng) * Rotation.from_rotvec(rv)).as_matrix()
    if pixels is None:
        pixels = np.column_stack([rng.uniform(0, 480, n), rng.uniform(0, 640, n)])
    xy = cal.pixels_to_probe(pixels, np.array(center))
    in_probe = np.column_stack([xy, np.zeros(n)])
    base_T_probe = np.zeros((n, 4, 4))
    base_T_probe[:, :3, :3] = base_R_probe
    base_T_probe[:, :3, 3] = point - np.einsum("nij,nj->ni", base_R_probe, in_probe)
    base_T_probe[:, 3, 3] = 1.0
    base_T_ee = base_T_probe @ geo.inv(cal.ee_T_probe())
    # Project the point back through the model inverse: the pixel the probe actually sees.
    probe_pts = np.einsum("nij,j->ni", geo.inv(base_T_probe), np.append(point, 1.0))
    assert np.allclose(probe_pts[:, 2], 0.0, atol=1e-12)
    seen = cal.probe_to_pixels(probe_pts[:, :2], np.array(center))
    return base_T_ee, seen, point


def param_vector(cal: SpatialCalibration, point: np.ndarray) -> np.ndarray:
    """Parameters in STD_NAMES order."""
    return np.r_[cal.sx_m_per_px, cal.sy_m_per_px, cal.translation_m, cal.euler_xyz_deg, point]


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def assert_exact(result, cal: SpatialCalibration, point: np.ndarray) -> None:
    assert np.allclose(result.calibration.scales, cal.scales, rtol=1e-9, atol=0)
    assert np.allclose(result.calibration.translation_m, cal.translation_m, rtol=0, atol=1e-10)
    assert rotation_error_deg(result.ee_T_probe[:3, :3], cal.ee_T_probe()[:3, :3]) < 1e-8
    assert np.allclose(result.point_base_m, point, rtol=0, atol=1e-10)
    assert result.rms_residual_m < 1e-12


def test_exact_recovery_without_noise() -> None:
    rng = np.random.default_rng(10)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, 20)
    result = solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
    assert_exact(result, cal, point)
    assert result.n_samples == 20
    assert result.residuals_m.shape == (20, 3)
    assert result.distances_m.shape == (20,)
    assert result.warnings == []
    assert result.condition_number < 100
    assert np.allclose(result.ee_T_probe, result.calibration.ee_T_probe(), atol=1e-12)


def test_result_does_not_depend_on_initial_guess() -> None:
    rng = np.random.default_rng(11)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 25)
    px = px + rng.normal(0, 0.5, px.shape)
    absurd = [
        PAPER_ROUGH,
        SpatialCalibration(
            sx_m_per_px=9e-3, sy_m_per_px=1e-7, translation_m=(-5.0, 3.0, 2.0), euler_xyz_deg=(170, -80, 95)
        ),
        SpatialCalibration(
            sx_m_per_px=1e-6, sy_m_per_px=5e-3, translation_m=(0.0, 0.0, 0.0), euler_xyz_deg=(0, 0, 180)
        ),
    ]
    results = [solve_point_phantom(T, px, CENTER, guess) for guess in absurd]
    ref = results[0]
    for r in results[1:]:
        assert np.allclose(r.ee_T_probe, ref.ee_T_probe, atol=1e-12)
        assert np.allclose(r.calibration.scales, ref.calibration.scales, rtol=1e-12)
        assert np.allclose(r.point_base_m, ref.point_base_m, atol=1e-12)
    # and it is the right answer, within the noise
    assert rotation_error_deg(ref.ee_T_probe[:3, :3], cal.ee_T_probe()[:3, :3]) < 0.5


def test_noise_recovery_within_reported_std() -> None:
    rng = np.random.default_rng(12)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, 40)
    px_noisy = px + rng.normal(0, 0.5, px.shape)
    T_noisy = T.copy()
    T_noisy[:, :3, 3] += rng.normal(0, 2e-4, (40, 3))
    result = solve_point_phantom(T_noisy, px_noisy, CENTER, PAPER_ROUGH)
    assert set(result.std) == set(STD_NAMES)
    est = param_vector(result.calibration, result.point_base_m)
    truth = param_vector(cal, point)
    sigma = np.array([result.std[k] for k in STD_NAMES])
    assert np.all(sigma > 0)
    z = np.abs(est - truth) / sigma
    assert np.all(z < 4.0), dict(zip(STD_NAMES, z.round(2), strict=True))
    assert result.rms_residual_m > 0
    # the residual scale estimate sees the injected noise (pixel noise ~0.1 mm, pose noise 0.2 mm per axis)
    assert 1e-4 < result.rms_residual_m < 1e-3


@pytest.mark.slow  # statistics: a Monte-Carlo of 60 solves
def test_reported_std_matches_monte_carlo_spread() -> None:
    rng = np.random.default_rng(13)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, 30)
    errors, sigmas = [], []
    for _ in range(60):
        T_noisy = T.copy()
        T_noisy[:, :3, 3] += rng.normal(0, 3e-4, (30, 3))
        r = solve_point_phantom(T_noisy, px, CENTER, PAPER_ROUGH)
        errors.append(param_vector(r.calibration, r.point_base_m) - param_vector(cal, point))
        sigmas.append([r.std[k] for k in STD_NAMES])
    ratio = np.std(errors, axis=0) / np.mean(sigmas, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_outliers_with_robust_loss() -> None:
    rng = np.random.default_rng(14)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 40)
    px = px + rng.normal(0, 0.3, px.shape)
    bad = rng.choice(40, 6, replace=False)
    px[bad] += rng.uniform(40, 120, (6, 2)) * rng.choice([-1, 1], (6, 2))

    def errors(r) -> tuple[float, float, float]:
        dt = float(np.max(np.abs(np.subtract(r.calibration.translation_m, cal.translation_m))))
        dr = rotation_error_deg(r.ee_T_probe[:3, :3], cal.ee_T_probe()[:3, :3])
        ds = float(np.max(np.abs(r.calibration.scales / cal.scales - 1)))
        return dt, dr, ds

    with pytest.warns(CalibrationWarning, match="possible outliers"):
        plain = solve_point_phantom(T, px, CENTER, PAPER_ROUGH, noise="isotropic")  # ordinary least squares
    with pytest.warns(CalibrationWarning, match="down-weighted"):
        robust = solve_point_phantom(T, px, CENTER, PAPER_ROUGH, loss="soft_l1", f_scale_m=1e-3)
    with pytest.warns(CalibrationWarning):
        cauchy = solve_point_phantom(T, px, CENTER, PAPER_ROUGH, loss="cauchy", f_scale_m=5e-4)
    e_plain, e_robust, e_cauchy = errors(plain), errors(robust), errors(cauchy)
    assert e_plain[0] > 1e-3  # the outliers really hurt the plain fit
    for plain_e, robust_e in zip(e_plain, e_robust, strict=True):
        assert robust_e < 0.4 * plain_e
    assert e_cauchy[0] < 3e-4 and e_cauchy[1] < 0.3 and e_cauchy[2] < 3e-3
    flagged = {int(i) for i in np.flatnonzero(cauchy.distances_m > 3 * 5e-4)}
    assert flagged == {int(i) for i in bad}
    assert all(f"{int(i)}" in next(w for w in cauchy.warnings if "down-weighted" in w) for i in bad)


def test_negative_scale_mirror_is_canonicalised() -> None:
    """Data made with the probe frame turned 180 deg and negated scales is the same data: Sx, Sy > 0."""
    rng = np.random.default_rng(15)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 20)
    flipped_px = 2 * np.array(CENTER) - px  # (u - u0) -> -(u - u0): same as Sx, Sy -> -Sx, -Sy
    result = solve_point_phantom(T, flipped_px, CENTER, PAPER_ROUGH)
    assert result.calibration.sx_m_per_px > 0 and result.calibration.sy_m_per_px > 0
    assert np.allclose(result.calibration.scales, cal.scales, rtol=1e-9)
    R_expected = cal.ee_T_probe()[:3, :3] @ np.diag([-1.0, -1.0, 1.0])
    assert rotation_error_deg(result.ee_T_probe[:3, :3], R_expected) < 1e-8


def test_canonical_form_flips_negative_scales_without_changing_residuals() -> None:
    rng = np.random.default_rng(18)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 10)
    args = (T[:, :3, :3], T[:, :3, 3], px - np.array(CENTER))
    R0 = Rotation.random(random_state=rng).as_matrix()
    for signs in ((-1, 1), (1, -1), (-1, -1)):
        x = np.r_[signs[0] * 1.5e-4, signs[1] * 2e-4, rng.normal(0, 0.1, 3), rng.normal(0, 0.3, 3), np.ones(3)]
        sx, sy, t, R, p = solver_mod._canonical(x, R0)
        assert sx == pytest.approx(1.5e-4) and sy == pytest.approx(2e-4)
        assert geo.rigidity_error(R) < 1e-12
        x_canon = np.r_[sx, sy, t, np.zeros(3), p]
        assert np.allclose(solver_mod._fun(x_canon, R, *args), solver_mod._fun(x, R0, *args), atol=1e-14)


def test_json_dict_round_trips_through_json() -> None:
    rng = np.random.default_rng(16)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 12)
    result = solve_point_phantom(T, px + rng.normal(0, 0.3, px.shape), PixelRC(row=240, col=320), PAPER_ROUGH)
    d = json.loads(json.dumps(result.to_json_dict()))
    fields = {k: d[k] for k in SpatialCalibration.model_fields}
    assert SpatialCalibration(**fields) == result.calibration
    assert np.allclose(d["ee_T_probe"], result.ee_T_probe)
    assert np.allclose(d["point_base_m"], result.point_base_m)
    assert d["rms_residual_mm"] == pytest.approx(result.rms_residual_m * 1e3)
    assert set(d["std"]) == set(STD_NAMES)
    assert d["n_samples"] == 12
    assert d["condition_number"] == pytest.approx(result.condition_number)
    assert d["warnings"] == result.warnings


def test_analytic_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(17)
    cal = random_calibration(rng)
    T, px, _ = make_poses(rng, cal, 10)
    d = px - np.array(CENTER)
    R0 = Rotation.random(random_state=rng).as_matrix()
    x = np.r_[1.3e-4, 2.1e-4, rng.normal(0, 0.1, 3), [0.7, -1.2, 0.4], rng.normal(0, 0.5, 3)]
    args = (R0, T[:, :3, :3], T[:, :3, 3], d)
    J = solver_mod._jac(x, *args)
    for k in range(11):
        h = 1e-6 * max(abs(x[k]), 1e-2)
        e = np.zeros(11)
        e[k] = h
        fd = (solver_mod._fun(x + e, *args) - solver_mod._fun(x - e, *args)) / (2 * h)
        assert np.allclose(J[:, k], fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max()), k


# ----- bad input -----------------------------------------------------------------------------------------


@pytest.fixture
def good_data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(20)
    T, px, _ = make_poses(rng, random_calibration(rng), 10)
    return T, px


def test_calibration_error_is_a_usrobot_error() -> None:
    assert issubclass(CalibrationError, UsrobotError)


def test_too_few_samples(good_data) -> None:
    T, px = good_data
    with pytest.raises(CalibrationError, match=rf"5 samples, at least {MIN_SAMPLES} needed"):
        solve_point_phantom(T[:5], px[:5], CENTER, PAPER_ROUGH)
    solve_point_phantom(T[:MIN_SAMPLES], px[:MIN_SAMPLES], CENTER, PAPER_ROUGH)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_pose_names_the_sample(good_data, value: float) -> None:
    T, px = good_data
    T = T.copy()
    T[7, 1, 3] = value
    with pytest.raises(CalibrationError, match=r"sample 7: base_T_ee has non-finite"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_non_finite_pixel_names_the_sample(good_data) -> None:
    T, px = good_data
    px = px.copy()
    px[3, 1] = np.nan
    with pytest.raises(CalibrationError, match=r"sample 3: pixel has non-finite"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_non_rigid_pose_names_sample_and_error(good_data) -> None:
    T, px = good_data
    T = T.copy()
    T[4, :3, :3] = T[4, :3, :3] @ (np.eye(3) + np.array([[0, 8e-3, 0], [0, 0, 0], [0, 0, 0]]))
    measured = geo.rigidity_error(T[4, :3, :3])
    assert measured > 5e-3
    with pytest.raises(CalibrationError, match=rf"sample 4: .*not rigid: rigidity error {measured:.3g} >"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
    # a looser tolerance accepts it
    solve_point_phantom(T, px, CENTER, PAPER_ROUGH, rigidity_tol=2 * measured)


def test_rigidity_errors_match_geometry(good_data) -> None:
    T, _ = good_data
    R = T[:, :3, :3] @ (np.eye(3) + np.random.default_rng(0).normal(0, 1e-3, (len(T), 3, 3)))
    expected = [geo.rigidity_error(r) for r in R]
    assert np.allclose(solver_mod.rigidity_errors(R), expected, rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda T, px: (T[:, :3, :], px), r"shape \(N, 4, 4\)"),
        (lambda T, px: (T, px[:, :1]), r"shape \(N, 2\)"),
        (lambda T, px: (T, px[:-1]), r"10 poses but 9 pixels"),
    ],
)
def test_bad_shapes(good_data, mutate, message: str) -> None:
    T, px = mutate(*good_data)
    with pytest.raises(CalibrationError, match=message):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_bad_bottom_row_center_and_options(good_data) -> None:
    T, px = good_data
    T2 = T.copy()
    T2[2, 3, 0] = 0.5
    with pytest.raises(CalibrationError, match=r"sample 2: base_T_ee bottom row"):
        solve_point_phantom(T2, px, CENTER, PAPER_ROUGH)
    with pytest.raises(CalibrationError, match="image_center_px"):
        solve_point_phantom(T, px, (np.nan, 3.0), PAPER_ROUGH)
    with pytest.raises(CalibrationError, match="unknown loss 'l3'"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH, loss="l3")
    with pytest.raises(CalibrationError, match="f_scale_m"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH, loss="huber", f_scale_m=0.0)


def test_millimetre_poses_are_refused_with_a_unit_hint(good_data) -> None:
    T, px = good_data
    T_mm = T.copy()
    T_mm[:, :3, 3] *= 1e3
    with pytest.raises(CalibrationError, match="are the poses in metres"):
        solve_point_phantom(T_mm, px, CENTER, PAPER_ROUGH)


# ----- degenerate pose sets ------------------------------------------------------------------------------


def test_pure_translations_are_rank_deficient() -> None:
    rng = np.random.default_rng(30)
    T, px, _ = make_poses(rng, random_calibration(rng), 20, tilt_deg=0.0)
    with pytest.raises(CalibrationError, match=r"rank-deficient pose set .*not determined: .*_m"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_rotation_about_one_axis_is_rank_deficient() -> None:
    rng = np.random.default_rng(31)
    T, px, _ = make_poses(rng, random_calibration(rng), 20, axis=np.array([0.0, 0.0, 1.0]))
    with pytest.raises(CalibrationError, match="rank-deficient pose set"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_one_axis_with_tracker_noise_warns_and_names_weak_parameters() -> None:
    def solve(axis: np.ndarray | None):
        rng = np.random.default_rng(32)
        cal = random_calibration(rng)
        T, px, _ = make_poses(rng, cal, 20, axis=axis)
        T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1e-3, (20, 3))).as_matrix() @ T[:, :3, :3]
        return solve_point_phantom(T, px, CENTER, PAPER_ROUGH)

    healthy = solve(None)
    assert healthy.warnings == []
    with pytest.warns(CalibrationWarning, match=r"weak pose set \(condition number") as record:
        weak_set = solve(np.array([0.0, 1.0, 0.0]))
    msg = next(w for w in weak_set.warnings if "weak pose set" in w)
    assert str(record[0].message) == msg
    assert weak_set.condition_number > solver_mod.COND_WARN > healthy.condition_number
    # the parameters named are those the covariance says are poorly determined (same noise, same truth)
    named = [name for name in STD_NAMES if name in msg]
    assert len(named) >= 2
    for name in named:
        assert weak_set.std[name] > 20 * healthy.std[name], name
    for name in ("sx_m_per_px", "sy_m_per_px"):
        assert name not in named
        assert weak_set.std[name] < 3 * healthy.std[name]


def test_small_tilts_warn() -> None:
    rng = np.random.default_rng(33)
    T, px, _ = make_poses(rng, random_calibration(rng), 20, tilt_deg=2.0)
    with pytest.warns(CalibrationWarning, match="weak pose set"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


def test_well_spread_poses_do_not_warn() -> None:
    rng = np.random.default_rng(34)
    T, px, _ = make_poses(rng, random_calibration(rng), 20, tilt_deg=15.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        result = solve_point_phantom(T, px + rng.normal(0, 0.5, px.shape), CENTER, PAPER_ROUGH)
    assert result.warnings == []


def test_constant_column_leaves_sy_undetermined() -> None:
    rng = np.random.default_rng(35)
    cal = random_calibration(rng)
    # every target on the center column: Sy multiplies zero in every sample
    targets = np.column_stack([rng.uniform(0, 480, 20), np.full(20, CENTER[1])])
    T_c, seen, _ = make_poses(rng, cal, 20, pixels=targets)
    with pytest.raises(CalibrationError, match=r"all samples on the same image column.*Sy"):
        solve_point_phantom(T_c, seen, CENTER, PAPER_ROUGH)


def test_parallel_image_axes_fall_back_to_initial_guess() -> None:
    """Data from a non-physical probe whose two image axes are parallel: the linear start is unusable."""
    rng = np.random.default_rng(36)
    cal = random_calibration(rng)
    T, px, point = make_poses(rng, cal, 20)
    R = cal.ee_T_probe()[:3, :3]
    d = px - np.array(CENTER)
    in_ee = np.outer(d[:, 0] * cal.sx_m_per_px + d[:, 1] * cal.sy_m_per_px, R[:, 0]) + cal.translation_m
    T = T.copy()
    T[:, :3, 3] = point - np.einsum("nij,nj->ni", T[:, :3, :3], in_ee)
    with pytest.warns(CalibrationWarning, match="linear initialisation unusable"):
        solve_point_phantom(T, px, CENTER, PAPER_ROUGH)


# ----- property-based ------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    sx=st.floats(3e-5, 5e-4),
    sy=st.floats(3e-5, 5e-4),
    translation=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    rotvec=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    n=st.integers(8, 60),
    tilt_deg=st.floats(15.0, 60.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_property_recovers_random_calibrations(
    sx: float,
    sy: float,
    translation: tuple[float, float, float],
    rotvec: tuple[float, float, float],
    n: int,
    tilt_deg: float,
    seed: int,
) -> None:
    euler = Rotation.from_rotvec(rotvec).as_euler("XYZ", degrees=True)
    cal = SpatialCalibration(sx_m_per_px=sx, sy_m_per_px=sy, translation_m=translation, euler_xyz_deg=tuple(euler))
    rng = np.random.default_rng(seed)
    T, px, point = make_poses(rng, cal, n, tilt_deg=tilt_deg)
    result = solve_point_phantom(T, px, CENTER, PAPER_ROUGH)
    assert_exact(result, cal, point)
    # noise-free samples: nothing to warn about but the pose set itself; 8 random poses tilted up to 15 deg are
    # weak now and then (condition > 100 in 1 of 300 draws), and then, only then, it says so
    weak = [w for w in result.warnings if w.startswith("weak pose set")]
    assert len(weak) == len(result.warnings)
    assert bool(weak) == (result.condition_number > solver_mod.COND_WARN)
