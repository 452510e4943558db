"""Solving the calibration from journal records: after the poses, offline (``usrobot solve``), and for the servo
model the campaign refines from the samples so far."""

from __future__ import annotations

import json
import logging
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot import geometry as geo
from usrobot.calibration import CalibrationError, CalibrationWarning, solve_point_phantom
from usrobot.campaign.results import result_text
from usrobot.campaign.state import SAMPLES
from usrobot.config import RunConfig, parse_config, read_yaml
from usrobot.formats.export import probe_record
from usrobot.interfaces import ConfigError
from usrobot.spatial import SpatialCalibration

log = logging.getLogger(__name__)

#: Largest rigidity error (``geometry.rigidity_error``) of a recorded rotation that ``solve`` accepts: real
#: trackers are orthonormal to about 1e-3 (error up to ~2.5e-3); a matrix beyond this is refused.
RIGIDITY_TOL = 5e-3
#: A recorded pose's bottom row must be (0, 0, 0, 1) to this absolute tolerance.
BOTTOM_ROW_TOL = 1e-9


def solve_samples(samples: list[dict[str, Any]], cfg: RunConfig, where: str = SAMPLES):
    """Solve eq. (2) on journal records (poses, pixels), from the config's initial calibration."""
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


@dataclass
class ServoModel:
    """The calibration the campaign servos with: the configured one, then solves on the samples so far.

    A better L_s (eq. 3) and eq. (9) lever arm is what the measurements asked for: with the rough guess the
    rotation's predicted image motion is off, the sections drift and their labels flip; with a solved
    calibration they stay joined while the probe turns. A solve that fails, warns or fits badly is not used.
    """

    calibration: SpatialCalibration
    n_samples: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)

    def update(self, cfg: RunConfig, samples: list[dict[str, Any]]) -> dict[str, Any] | None:
        """Re-solve on ``samples`` (from ``refine_model.after_samples`` on) and adopt the result if trusted;
        returns the solve's entry of ``history``, None when no solve was due."""
        r = cfg.campaign.refine_model
        if not r.enabled or len(samples) < r.after_samples:
            return None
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
        return entry


@dataclass
class OfflineSolve:
    """What ``usrobot solve`` tells: the result lines (stdout) and the solver's warnings (stderr)."""

    text: str
    warnings: list[str]


def solve_offline(out: Path) -> OfflineSolve:
    """``usrobot solve DIR``: re-solve from ``samples.jsonl`` with the folder's ``campaign.yaml``."""
    cfg_path = out / "campaign.yaml"
    if not cfg_path.exists():
        raise ConfigError("", f"no campaign here (missing {cfg_path})", str(out))
    cfg = parse_config(read_yaml(cfg_path), str(cfg_path))
    path = out / SAMPLES
    samples = read_samples_strict(path)
    try:
        result = solve_samples(samples, cfg, str(path))
    except CalibrationError as exc:
        raise ConfigError("samples", str(exc), str(path)) from None
    calib_json = {**result.to_json_dict(), "probe": probe_record(cfg.probe)}
    (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
    return OfflineSolve(result_text(result, {}), list(result.warnings))


def read_samples_strict(path: Path) -> list[dict[str, Any]]:
    """Samples for ``solve``: every line must be a complete, well-formed sample (errors name the line)."""
    if not path.exists():
        raise ConfigError("", "missing samples.jsonl", str(path))
    return [
        _checked_sample(i, line, str(path))
        for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1)
        if line.strip()
    ]


def _checked_sample(i: int, line: str, where: str) -> dict[str, Any]:
    """Line ``i`` of a samples journal as a record, or a ``ConfigError`` naming the line and what is wrong."""
    try:
        rec = json.loads(line)
    except ValueError as exc:
        raise ConfigError(f"line {i}", f"torn or invalid JSON ({exc.msg})", where) from None
    try:
        T = np.asarray(rec["base_T_ee"], dtype=float)
        px = (float(rec["pixel"]["row"]), float(rec["pixel"]["col"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"line {i}", f"sample lacks a valid base_T_ee or pixel ({exc})", where) from None
    if T.shape != (4, 4):
        raise ConfigError(f"line {i}.base_T_ee", f"must be 4x4, got {T.shape}", where)
    if not (np.all(np.isfinite(T)) and all(math.isfinite(x) for x in px)):
        raise ConfigError(f"line {i}", "NaN or infinite value in pose or pixel", where)
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > BOTTOM_ROW_TOL:
        raise ConfigError(f"line {i}.base_T_ee", f"bottom row is {T[3].tolist()}, expected [0, 0, 0, 1]", where)
    rigid = geo.rigidity_error(T[:3, :3])
    if rigid > RIGIDITY_TOL:
        raise ConfigError(
            f"line {i}.base_T_ee",
            f"rotation is not rigid: error {rigid:.3g} > tolerance {RIGIDITY_TOL:g} (max |R^T R - I| + |det R - 1|)",
            where,
        )
    return rec
