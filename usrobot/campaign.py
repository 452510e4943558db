"""Calibration campaign manager: YAML in, calibration + report out, crash-safe and resumable (sec. II, V).

Output folder: ``campaign.yaml`` (config as run), ``start.json`` (reference pose), ``samples.jsonl`` and
``failures.jsonl`` (journals, fsync'ed per pose), ``poses/NNN_telemetry.csv``, ``calibration.json``,
``report.html``.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from usrobot import geometry as geo
from usrobot.calibration.solver import CalibrationError, CalibrationWarning
from usrobot.config import GeneratedPoses, PoseTarget, RunConfig, parse_config, read_yaml
from usrobot.interfaces import ConfigError, DriverError, ImageSourceError, SwitchReleased
from usrobot.journal import Journal, JournalError, cut_torn_tail, read_journal
from usrobot.runtime import Devices, open_devices
from usrobot.servo.loop import EXIT_CODES, RECOVERABLE, Interrupted, ServoResult, ServoTask, make_estimators
from usrobot.servo.telemetry import Telemetry
from usrobot.spatial import SpatialCalibration
from usrobot.validation import TaskAborted

log = logging.getLogger(__name__)

#: Largest rigidity error (``geometry.rigidity_error``) of a recorded rotation that ``solve`` accepts: real
#: trackers are orthonormal to about 1e-3 (error up to ~2.5e-3); a matrix beyond this is refused.
RIGIDITY_TOL = 5e-3


@dataclass
class PlannedPose:
    """One pose of the campaign."""

    index: int
    target_px: np.ndarray
    theta_u_deg: np.ndarray


def plan_poses(spec: GeneratedPoses | list[PoseTarget]) -> list[PlannedPose]:
    """The campaign's poses: as listed, or generated (deterministic from the seed, visited nearest-first).

    Generated orientations spread the tilt axis over a full turn (golden angle) with magnitudes from a
    fraction of ``max_tilt_deg`` up to it, plus a rotation about the beam axis, so rotations about at least
    two independent axes are present and every calibration parameter is observable (Detmer).
    """
    if isinstance(spec, list):
        return [
            PlannedPose(i, p.target_px.as_array(), np.asarray(p.theta_u_deg, dtype=float))
            for i, p in enumerate(spec)
        ]
    rng = np.random.default_rng(spec.seed)
    n = spec.count
    r = spec.region_px
    side = math.ceil(math.sqrt(n))
    cells = rng.permutation(side * side)[:n]
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    for i in range(n):
        cr, cc = divmod(int(cells[i]), side)
        row = r.row_min + (cr + rng.uniform(0.2, 0.8)) / side * (r.row_max - r.row_min)
        col = r.col_min + (cc + rng.uniform(0.2, 0.8)) / side * (r.col_max - r.col_min)
        phi = i * golden + rng.uniform(-0.2, 0.2)
        mag = spec.max_tilt_deg * (0.45 + 0.55 * ((i * 0.618034) % 1.0))
        spin = rng.uniform(-0.6, 0.6) * spec.max_tilt_deg
        tu = np.array([mag * math.cos(phi), mag * math.sin(phi), spin])
        norm = float(np.linalg.norm(tu))
        limit = spec.max_tilt_deg * 1.2
        if norm > limit:
            tu *= limit / norm
        poses.append(PlannedPose(i, np.array([row, col]), tu))
    return _short_tour(poses, r)


def _short_tour(poses: list[PlannedPose], region) -> list[PlannedPose]:
    """Visit generated poses nearest-first (image distance over the region's size plus rotation over 15 deg),
    starting from the unrotated pose nearest the region's middle: less robot travel between poses."""
    size = max(region.row_max - region.row_min, region.col_max - region.col_min)

    def cost(a_px: np.ndarray, a_tu: np.ndarray, b: PlannedPose) -> float:
        return float(np.linalg.norm(b.target_px - a_px) / size + np.linalg.norm(b.theta_u_deg - a_tu) / 15.0)

    here_px = np.array([(region.row_min + region.row_max) / 2, (region.col_min + region.col_max) / 2])
    here_tu = np.zeros(3)
    left = list(poses)
    tour = []
    while left:
        nxt = min(left, key=lambda p: cost(here_px, here_tu, p))
        left.remove(nxt)
        tour.append(PlannedPose(len(tour), nxt.target_px, nxt.theta_u_deg))
        here_px, here_tu = nxt.target_px, nxt.theta_u_deg
    return tour


@dataclass
class CampaignState:
    """What is on disk for a campaign folder."""

    samples: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    torn: list[str] = field(default_factory=list)

    def done(self) -> set[int]:
        return {int(s["pose_index"]) for s in self.samples} | {int(f["pose_index"]) for f in self.failures}


def load_state(out: Path) -> CampaignState:
    """Read both journals, cutting (and reporting) a torn last line left by a crash."""
    st = CampaignState()
    for name, target in (("samples.jsonl", st.samples), ("failures.jsonl", st.failures)):
        p = out / name
        torn = cut_torn_tail(p) if p.exists() else None
        if torn is not None:
            st.torn.append(f"{name}: torn last line ({len(torn)} bytes) from an interrupted write, not used")
        recs, _, _ = read_journal(p)
        seen: set[int] = set()
        for r in recs:
            k = int(r["pose_index"])
            if k in seen:
                raise ValueError(f"{p}: pose {k} recorded twice")
            seen.add(k)
            target.append(r)
    return st


class _Progress:
    """A live one-line progress display on a terminal (nothing when not a TTY)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.monotonic()

    def show(self, text: str) -> None:
        if self.enabled:
            sys.stderr.write(f"\r\x1b[K{text}  [{time.monotonic() - self.t0:6.1f} s]")
            sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run_campaign(cfg: RunConfig, out: Path, progress: bool = True) -> int:
    """``usrobot run``: a fresh campaign into an empty (or new) folder."""
    if out.exists() and any((out / n).exists() for n in ("campaign.yaml", "samples.jsonl")):
        raise ConfigError("--out", f"{out} already holds a campaign; use 'usrobot resume {out}'", str(out))
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.yaml").write_text(yaml.safe_dump(cfg.data, sort_keys=False))
    return _execute(cfg, out, CampaignState(), progress)


def resume_campaign(out: Path, progress: bool = True) -> int:
    """``usrobot resume``: continue with the first pose not recorded; a torn journal tail is not used."""
    cfg_path = out / "campaign.yaml"
    if not cfg_path.exists():
        raise ConfigError("", f"no campaign here (missing {cfg_path})", str(out))
    cfg = parse_config(read_yaml(cfg_path), str(cfg_path))
    try:
        state = load_state(out)
    except ValueError as exc:
        raise ConfigError("samples.jsonl", str(exc), str(out)) from None
    for msg in state.torn:
        print(f"resume: {msg}", file=sys.stderr)
    print(
        f"resume: {len(state.samples)} samples and {len(state.failures)} failed poses already recorded",
        file=sys.stderr,
    )
    return _execute(cfg, out, state, progress)


def _sample_record(pose: PlannedPose, res: ServoResult, t_s: float, model_samples: int) -> dict[str, Any]:
    return {
        "pose_index": pose.index,
        "base_T_ee": np.round(res.held_base_T_ee, 12).tolist(),
        "pixel": {"row": float(res.held_pixel_rc[0]), "col": float(res.held_pixel_rc[1])},
        "t_s": t_s,
        "target_px": {"row": float(pose.target_px[0]), "col": float(pose.target_px[1])},
        "theta_u_deg": pose.theta_u_deg.tolist(),
        "time_to_converge_s": res.time_to_converge_s,
        "final_error_px": res.final_error_px,
        "final_theta_u_deg": res.final_theta_u_deg,
        "hold_spread_px": res.held_spread_px,
        "iterations": res.iterations,
        "servo_model_samples": model_samples,  # samples the servo's calibration came from (0: the initial)
    }


@dataclass
class _ServoModel:
    """The calibration the campaign servos with: the configured one, then solves on the samples so far.

    A better L_s (eq. 3) and eq. (9) lever arm is what the measurements asked for: with the rough guess the
    rotation's predicted image motion is off, the sections drift and their labels flip; with a solved
    calibration they stay joined while the probe turns. A solve that fails, warns or fits badly is not used.
    """

    calibration: SpatialCalibration
    n_samples: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)

    def update(self, cfg: RunConfig, samples: list[dict[str, Any]]) -> None:
        """Re-solve on ``samples`` (from ``refine_model.after_samples`` on) and adopt the result if trusted."""
        r = cfg.campaign.refine_model
        if not r.enabled or len(samples) < r.after_samples:
            return
        entry: dict[str, Any] = {"n_samples": len(samples)}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", CalibrationWarning)
                res = solve_samples(samples, cfg)
        except (CalibrationError, CalibrationWarning, ValueError, np.linalg.LinAlgError) as exc:
            entry.update(used=False, reason=f"{type(exc).__name__}: {exc}")
        else:
            entry.update(rms_residual_mm=res.rms_residual_m * 1e3, condition_number=res.condition_number)
            if res.rms_residual_m > r.max_residual_rms_m:
                entry.update(used=False, reason=f"RMS residual {res.rms_residual_m * 1e3:.3g} mm too large")
            else:
                entry["used"] = True
                self.calibration, self.n_samples = res.calibration, len(samples)
        log.info("servo model from %d samples: %s", len(samples), entry)
        self.history.append(entry)


def _execute(cfg: RunConfig, out: Path, state: CampaignState, progress: bool) -> int:
    poses = plan_poses(cfg.campaign.pose_list())
    done = state.done()
    todo = [p for p in poses if p.index not in done]
    (out / "poses").mkdir(exist_ok=True)
    bar = _Progress(progress)
    failures = len(state.failures)
    exit_reason = "completed"
    message = ""
    samples = list(state.samples)
    wall0 = time.monotonic()
    sim_time = 0.0
    with (
        open_devices(cfg) as dev,
        Journal(out / "samples.jsonl") as jr,
        Journal(out / "failures.jsonl") as jf,
        _StopOnInterrupt(dev) as interrupt,
    ):
        clock = dev.clock
        start = _start_pose(dev, out)
        pose_servo = cfg.campaign.servo_for_poses(cfg.servo)
        estimators = make_estimators(pose_servo)
        model = _ServoModel(cfg.probe.initial_calibration)
        model.update(cfg, samples)  # a resumed campaign servos with what its samples already tell
        features = None  # the extractor's history, handed from pose to pose (the probe stays where it converged)
        for pose in todo:
            bar.show(
                f"pose {pose.index + 1}/{len(poses)}: servo to ({pose.target_px[0]:.0f}, "
                f"{pose.target_px[1]:.0f}) px, theta-u {np.round(pose.theta_u_deg, 1).tolist()} deg"
            )
            tel = Telemetry(out / "poses" / f"{pose.index:03d}_telemetry.csv")
            try:
                task = ServoTask(
                    dev.robot,
                    dev.source,
                    pose_servo,
                    cfg.safety,
                    cfg.vision,
                    model.calibration,
                    cfg.probe.center_rc(),
                    switch=dev.switch,
                    target_px=pose.target_px,
                    theta_u_deg=pose.theta_u_deg,
                    reference_base_R_ee=start[:3, :3],
                    safety_origin_base_T_ee=start,
                    estimators=estimators,
                    telemetry=tel,
                    hold_frames=cfg.campaign.hold_frames,
                    world=dev.world,
                    envelope_calibration=cfg.probe.initial_calibration,
                    features=features,
                )
                res = task.run()
                features = res.features
            finally:
                tel.close()
            try:
                if res.converged and res.held_pixel_rc is not None:
                    rec = _sample_record(pose, res, clock.now(), model.n_samples)
                    jr.append(rec)
                    samples.append(rec)
                    model.update(cfg, samples)
                    bar.show(
                        f"pose {pose.index + 1}/{len(poses)}: converged in {res.time_to_converge_s:.2f} s, "
                        f"error {res.final_error_px:.2f} px"
                    )
                else:
                    jf.append(
                        {
                            "pose_index": pose.index,
                            "reason": res.reason,
                            "message": res.message,
                            "t_s": clock.now(),
                        }
                    )
                    failures += 1
                    log.warning("pose %d failed: %s", pose.index, res.message)
            except JournalError as exc:
                dev.robot.stop()
                exit_reason, message = "journal", str(exc)
                break
            if not res.converged:
                if res.reason not in RECOVERABLE:
                    exit_reason, message = res.reason, f"pose {pose.index}: {res.message}"
                    break
                if cfg.campaign.on_failure == "abort" or failures > cfg.campaign.max_failures:
                    exit_reason, message = "campaign_failed", f"pose {pose.index}: {res.message}; aborting"
                    break
        sim_time = clock.now()
        wall_poses = time.monotonic() - wall0
        bar.done()
        if exit_reason == "completed":
            try:
                timing = {
                    "campaign_simulated_time_s": sim_time if clock.simulated else None,
                    "campaign_wall_time_s": wall_poses,
                    "servo_model_updates": model.history,
                }
                extras = _finish(cfg, dev, out, samples, start, timing)
            except (KeyboardInterrupt, Interrupted, CalibrationError, DriverError, TaskAborted) as exc:
                dev.robot.stop()
                exit_reason, message = _finish_failure(exc, len(samples))
            else:
                # after the poses' figures (in timing): the whole run with verification, sweep, solve, report
                extras["total_simulated_time_s"] = clock.now() if clock.simulated else None
                extras["total_wall_time_s"] = time.monotonic() - wall0
                (out / "campaign_summary.json").write_text(json.dumps(extras, indent=2, default=float) + "\n")
    if interrupt.by is not None:
        exit_reason, message = "interrupted", f"interrupted by {interrupt.by}"
    if exit_reason != "completed":
        print(
            f"campaign stopped: {exit_reason}: {message}; robot stopped (samples kept: "
            f"{_records_on_disk(out / 'samples.jsonl', len(samples))} in {out / 'samples.jsonl'})",
            file=sys.stderr,
        )
        return EXIT_CODES.get(exit_reason, 7)
    return 0


def _records_on_disk(path: Path, default: int) -> int:
    """Whole records in a journal as it is on disk (a signal may land between a write and its bookkeeping)."""
    try:
        return len(read_journal(path)[0])
    except (OSError, ValueError):
        return default


class _StopOnInterrupt:
    """SIGINT / SIGTERM outside a servo task (between poses, while journaling): stop the robot, end the run as
    interrupted (the journals and drivers then close normally)."""

    def __init__(self, dev: Devices) -> None:
        self.dev = dev
        self.by: str | None = None

    def __enter__(self) -> _StopOnInterrupt:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: object) -> bool:
        if not isinstance(exc, KeyboardInterrupt | Interrupted):
            return False
        self.dev.robot.stop()
        self.by = exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"
        return True


def _finish_failure(exc: BaseException, n_samples: int) -> tuple[str, str]:
    """Exit reason and message when solving, verification or the validation sweep could not finish."""
    if isinstance(exc, KeyboardInterrupt | Interrupted):
        name = exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"
        return "interrupted", f"interrupted by {name}"
    if isinstance(exc, TaskAborted):
        return exc.reason, str(exc)
    if isinstance(exc, CalibrationError):
        return "campaign_failed", f"no calibration from {n_samples} samples: {exc}"
    if isinstance(exc, SwitchReleased):
        return "switch_released", str(exc)
    if isinstance(exc, ImageSourceError):
        return "image_source", f"image source: {exc}"
    return "robot_fault", f"robot fault: {exc}"


def _start_pose(dev: Devices, out: Path) -> np.ndarray:
    """Reference flange pose of the campaign (orientations are relative to it); persisted for resume."""
    p = out / "start.json"
    if p.exists():
        return np.asarray(json.loads(p.read_text())["base_T_ee"], dtype=float)
    T = dev.robot.pose()
    p.write_text(json.dumps({"base_T_ee": T.tolist()}) + "\n")
    return T


def solve_samples(samples: list[dict[str, Any]], cfg: RunConfig, where: str = "samples.jsonl"):
    """Solve eq. (2) on journal records (poses, pixels), from the config's initial calibration."""
    from usrobot.calibration import solve_point_phantom

    if not samples:
        raise ConfigError(where, "no samples recorded", where)
    T = np.array([s["base_T_ee"] for s in samples], dtype=float)
    px = np.array([[s["pixel"]["row"], s["pixel"]["col"]] for s in samples], dtype=float)
    return solve_point_phantom(
        T,
        px,
        np.asarray(cfg.probe.center_rc()),
        cfg.probe.initial_calibration,
        loss=cfg.campaign.robust_loss,
        rigidity_tol=RIGIDITY_TOL,
    )


def _finish(
    cfg: RunConfig, dev: Devices, out: Path, samples: list[dict[str, Any]], start: np.ndarray,
    timing: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Solve, verify, validate, report."""
    from usrobot.report import write_report
    from usrobot.validation import run_validation_sweep, run_verification

    result = solve_samples(samples, cfg)
    calib_json = result.to_json_dict()
    world = dev.world
    extras: dict[str, Any] = {"n_samples": len(samples), **(timing or {})}
    if world is not None:
        extras["truth"] = world.truth.model_dump()
        extras["error_vs_truth"] = calibration_error(result.calibration, world.truth)
        calib_json["error_vs_truth"] = extras["error_vs_truth"]
    (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
    verification = None
    if cfg.campaign.verification.enabled:
        verification = run_verification(cfg, dev, out, start, result.calibration)
        extras["verification"] = verification
    validation = None
    if cfg.campaign.validation.enabled:
        validation = run_validation_sweep(cfg, dev, out, start, result.calibration)
        extras["validation"] = {k: v for k, v in validation.items() if not k.startswith("_")}
    write_report(out, cfg, result, samples, verification, validation, extras)
    print(_result_text(result, extras))
    return extras


def calibration_error(est: SpatialCalibration, truth: SpatialCalibration) -> dict[str, float]:
    """Translation (mm), rotation (deg) and scale (%) errors of a calibration against the truth."""
    Te, Tt = est.ee_T_probe(), truth.ee_T_probe()
    rot = float(np.degrees(np.linalg.norm(geo.theta_u(Tt[:3, :3].T @ Te[:3, :3]))))
    return {
        "translation_mm": float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) * 1e3),
        "rotation_deg": rot,
        "sx_percent": float(abs(est.sx_m_per_px / truth.sx_m_per_px - 1) * 100),
        "sy_percent": float(abs(est.sy_m_per_px / truth.sy_m_per_px - 1) * 100),
    }


def _result_text(result, extras: dict[str, Any]) -> str:
    c = result.calibration
    lines = [
        f"calibration from {result.n_samples} samples: Sx = {c.sx_m_per_px:.6e} m/px, "
        f"Sy = {c.sy_m_per_px:.6e} m/px, t = {np.round(c.translation_m, 5).tolist()} m, "
        f"Euler XYZ = {np.round(c.euler_xyz_deg, 3).tolist()} deg, RMS residual "
        f"{result.rms_residual_m * 1e3:.3f} mm",
    ]
    if "error_vs_truth" in extras:
        e = extras["error_vs_truth"]
        lines.append(
            f"vs truth: translation {e['translation_mm']:.3f} mm, rotation {e['rotation_deg']:.3f} deg, "
            f"Sx {e['sx_percent']:.3f} %, Sy {e['sy_percent']:.3f} %"
        )
    v = extras.get("validation")
    if v:
        lines.append(
            f"straightness RMS: initial {v['rms_initial_mm']:.3f} mm, calibrated "
            f"{v['rms_calibrated_mm']:.3f} mm ({v['improvement']:.1f}x better)"
        )
    return "\n".join(lines)


def solve_offline(out: Path) -> int:
    """``usrobot solve DIR``: re-solve from ``samples.jsonl`` with the folder's ``campaign.yaml``."""
    from usrobot.calibration import CalibrationError

    cfg_path = out / "campaign.yaml"
    if not cfg_path.exists():
        raise ConfigError("", f"no campaign here (missing {cfg_path})", str(out))
    cfg = parse_config(read_yaml(cfg_path), str(cfg_path))
    path = out / "samples.jsonl"
    samples = _read_samples_strict(path)
    try:
        result = solve_samples(samples, cfg, str(path))
    except CalibrationError as exc:
        raise ConfigError("samples", str(exc), str(path)) from None
    (out / "calibration.json").write_text(json.dumps(result.to_json_dict(), indent=2) + "\n")
    print(_result_text(result, {}))
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return 0


def _read_samples_strict(path: Path) -> list[dict[str, Any]]:
    """Samples for ``solve``: every line must be a complete, well-formed sample (errors name the line)."""
    if not path.exists():
        raise ConfigError("", "missing samples.jsonl", str(path))
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError as exc:
            raise ConfigError(f"line {i}", f"torn or invalid JSON ({exc.msg})", str(path)) from None
        try:
            T = np.asarray(rec["base_T_ee"], dtype=float)
            px = (float(rec["pixel"]["row"]), float(rec["pixel"]["col"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(
                f"line {i}", f"sample lacks a valid base_T_ee or pixel ({exc})", str(path)
            ) from None
        if T.shape != (4, 4):
            raise ConfigError(f"line {i}.base_T_ee", f"must be 4x4, got {T.shape}", str(path))
        if not (np.all(np.isfinite(T)) and all(math.isfinite(x) for x in px)):
            raise ConfigError(f"line {i}", "NaN or infinite value in pose or pixel", str(path))
        if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
            raise ConfigError(
                f"line {i}.base_T_ee", f"bottom row is {T[3].tolist()}, expected [0, 0, 0, 1]", str(path)
            )
        rigid = geo.rigidity_error(T[:3, :3])
        if rigid > RIGIDITY_TOL:
            raise ConfigError(
                f"line {i}.base_T_ee",
                f"rotation is not rigid: error {rigid:.3g} > tolerance {RIGIDITY_TOL:g} "
                "(max |R^T R - I| + |det R - 1|)",
                str(path),
            )
        out.append(rec)
    return out
