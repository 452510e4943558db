"""Solving the calibration from journal records, whether it is trusted, and its accuracy.

After the poses, offline (``usrobot solve``), and for the servo model the campaign refines from the samples so
far; the accuracy from the validation poses (PRA) and re-solves (CR)."""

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
from usrobot.calibration import (
    MIN_SAMPLES,
    CalibrationError,
    CalibrationWarning,
    Outlier,
    OutlierSolve,
    PointPhantomResult,
    PointReconstruction,
    Reproducibility,
    accuracy_summary,
    calibration_reproducibility,
    drop_outliers,
    point_reconstruction_accuracy,
    reconstruct_points,
    solve_point_phantom,
)
from usrobot.calibration.solver import MIN_SAMPLES_ANISOTROPIC
from usrobot.campaign.results import result_text
from usrobot.campaign.state import FAILURES, HOLDOUT, SAMPLES, active_samples, reservo_actions
from usrobot.config import RunConfig, parse_config, read_yaml
from usrobot.formats.export import probe_record
from usrobot.interfaces import ConfigError
from usrobot.journal import read_journal
from usrobot.spatial import SpatialCalibration

log = logging.getLogger(__name__)

#: Largest rigidity error (``geometry.rigidity_error``) of a recorded rotation that ``solve`` accepts: real
#: trackers are orthonormal to about 1e-3 (error up to ~2.5e-3); a matrix beyond this is refused.
RIGIDITY_TOL = 5e-3
#: A recorded pose's bottom row must be (0, 0, 0, 1) to this absolute tolerance.
BOTTOM_ROW_TOL = 1e-9


def solve_samples(samples: list[dict[str, Any]], cfg: RunConfig, where: str = SAMPLES):
    """Solve eq. (2) on journal records (poses, pixels), from the config's initial calibration."""
    samples = active_samples(samples)
    if not samples:
        raise ConfigError(where, "no samples recorded", where)
    T, px = _arrays(samples)
    return solve_point_phantom(
        T,
        px,
        np.asarray(cfg.probe.center_rc()),
        cfg.probe.initial_calibration,
        loss=cfg.campaign.robust_loss,
        rigidity_tol=RIGIDITY_TOL,
    )


def _arrays(samples: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    T = np.array([s["base_T_ee"] for s in samples], dtype=float).reshape(-1, 4, 4)
    px = np.array([[s["pixel"]["row"], s["pixel"]["col"]] for s in samples], dtype=float).reshape(-1, 2)
    return T, px


#: Below the anisotropic model's sample count the solver's outlier test is the isotropic one, and least squares
#: spreads one bad sample over the others until none stands out (8 samples, one 40 px off: none flagged, RMS
#: 1 mm). Leave-one-out finds it then: a sample whose leaving out divides the RMS residual by more than this,
#: while leaving out any other does not, is a suspect.
LOO_FACTOR = 3.0
#: ... when the RMS residual is over this (m): below it no single sample can move a calibration that matters.
LOO_MIN_RMS_M = 1e-5


@dataclass
class CampaignSolve:
    """The campaign's calibration, with the samples it used and dropped and those it suspects.

    Solved on the active samples (a re-servoed pose's newest), the outliers the solve still flagged dropped one at
    a time (``drop_outliers``), then a leave-one-out suspect (``LOO_FACTOR``); ``used`` / ``dropped``: the journal
    records; ``suspects``: the records the first solve flagged (or the leave-one-out suspect), which a live
    campaign re-servoes."""

    solve: OutlierSolve
    used: list[dict[str, Any]]
    dropped: list[dict[str, Any]]
    suspects: list[dict[str, Any]]

    @property
    def result(self) -> PointPhantomResult:
        return self.solve.result

    def dropped_json(self) -> list[dict[str, Any]]:
        """What was dropped: pose, distance and score when flagged, distance from the final solve's point."""
        return [
            {"pose_index": int(rec["pose_index"]), **o.to_json_dict(), "held_out_distance_mm": h * 1e3}
            for rec, o, h in zip(self.dropped, self.solve.dropped, self.solve.held_out_distance_m, strict=True)
        ]


def solve_campaign(samples: list[dict[str, Any]], cfg: RunConfig, where: str = SAMPLES) -> CampaignSolve:
    """The campaign's solve policy, the same live and offline: active samples, outliers dropped.

    The solver's warnings are in ``result.warnings`` (not re-emitted)."""
    active = active_samples(samples)
    if not active:
        raise ConfigError(where, "no samples recorded", where)
    T, px = _arrays(active)
    kw = {"loss": cfg.campaign.robust_loss, "rigidity_tol": RIGIDITY_TOL}
    center, initial = np.asarray(cfg.probe.center_rc()), cfg.probe.initial_calibration
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        solved = drop_outliers(T, px, center, initial, **kw)
        suspects = [active[o.index] for o in solved.first.outliers]
        if not solved.dropped and solved.result.n_samples < MIN_SAMPLES_ANISOTROPIC:
            k = _leave_one_out_suspect(T, px, solved.result, center, initial, kw)
            if k is not None:
                suspects = [active[k.index]]
                solved = _without(solved, k, T, px, center, initial, kw)
    return CampaignSolve(
        solved, [active[i] for i in solved.kept], [active[o.index] for o in solved.dropped], suspects
    )


def _leave_one_out_suspect(
    T: np.ndarray, px: np.ndarray, full: PointPhantomResult, center: np.ndarray, initial: SpatialCalibration,
    kw: dict[str, Any],
) -> Outlier | None:
    """The one sample whose leaving out divides the RMS residual by ``LOO_FACTOR`` while no other's does."""
    n = len(T)
    if n - 1 < MIN_SAMPLES or full.rms_residual_m <= LOO_MIN_RMS_M:
        return None
    rms = np.full(n, np.inf)
    for k in range(n):
        keep = np.delete(np.arange(n), k)
        try:
            rms[k] = solve_point_phantom(T[keep], px[keep], center, initial, **kw).rms_residual_m
        except CalibrationError:
            continue
    order = np.argsort(rms)
    best, second = float(rms[order[0]]), float(rms[order[1]])
    if not (best * LOO_FACTOR < full.rms_residual_m and best * LOO_FACTOR < second):
        return None
    k = int(order[0])
    return Outlier(k, float(full.distances_m[k]), full.rms_residual_m / max(best, 1e-12))


def _without(
    solved: OutlierSolve, o: Outlier, T: np.ndarray, px: np.ndarray, center: np.ndarray,
    initial: SpatialCalibration, kw: dict[str, Any],
) -> OutlierSolve:
    """``solved`` with one more sample (``o``, an index into the inputs) dropped and solved again."""
    kept = np.delete(np.arange(len(T)), o.index)
    result = solve_point_phantom(T[kept], px[kept], center, initial, **kw)
    point = reconstruct_points(result.calibration, T[o.index], px[o.index], center)[0]
    held = float(np.linalg.norm(point - result.point_base_m))
    return OutlierSolve(solved.first, result, kept, (o,), (held,))


def accuracy(
    cs: CampaignSolve, holdout: list[dict[str, Any]], cfg: RunConfig
) -> tuple[dict[str, Any], PointReconstruction | None]:
    """The ``calibration.json`` ``accuracy`` block.

    PRA of the validation poses (``holdout``) against the solved point, CR of the solve (delete-d jackknife
    re-solves); each None (with a note) where not measurable."""
    r = cs.result
    center = np.asarray(cfg.probe.center_rc())
    notes = []
    pra = None
    if holdout:
        T, px = _arrays(holdout)
        pra = point_reconstruction_accuracy(r.calibration, r.point_base_m, T, px, center)
    else:
        notes.append("no validation pose recorded: no PRA")
    cr: Reproducibility | None = None
    T, px = _arrays(cs.used)
    size = cfg.probe.image_size_px
    try:
        cr = calibration_reproducibility(
            T, px, center, cfg.probe.initial_calibration, (size.rows, size.cols),
            loss=cfg.campaign.robust_loss, rigidity_tol=RIGIDITY_TOL,
        )  # fmt: skip
    except CalibrationError as exc:
        notes.append(f"no CR: {exc}")
    block = accuracy_summary(pra, cr)
    if notes:
        block["notes"] = notes
    return block, pra


def trust(cs: CampaignSolve, pra: PointReconstruction | None, cfg: RunConfig) -> str | None:
    """Why the campaign's calibration is not to be trusted (None: trusted).

    The final solve warns (weak pose set, outliers left), or its RMS residual or the validation poses' PRA RMS is
    over ``campaign.max_residual_rms_m``."""
    r, limit = cs.result, cfg.campaign.max_residual_rms_m
    why = [f"the solve warns: {w}" for w in r.warnings]
    if r.rms_residual_m > limit:
        why.append(
            f"RMS residual {r.rms_residual_m * 1e3:.3f} mm over campaign.max_residual_rms_m ({limit * 1e3:.3g} mm)"
        )
    if pra is not None and pra.rms_m > limit:
        why.append(
            f"the {pra.n} validation poses reconstruct the point {pra.rms_m * 1e3:.3f} mm (RMS) from the solved one, "
            f"over campaign.max_residual_rms_m ({limit * 1e3:.3g} mm)"
        )
    return "; ".join(why) or None


def calibration_json(
    cs: CampaignSolve, cfg: RunConfig, holdout: list[dict[str, Any]], actions: list[dict[str, Any]] | None = None
) -> tuple[dict[str, Any], str | None]:
    """``calibration.json``, and the reason it is not trusted.

    The solve, ``trusted`` (and ``trust_reason``), ``accuracy``, what was done with outliers (``outlier_actions``:
    re-servoed poses, dropped samples), the image source's ``time_offset_s``."""
    out = cs.result.to_json_dict()
    out["probe"] = probe_record(cfg.probe)  # image centre and imaging settings, for the exports
    out["time_offset_s"] = cfg.image_source.time_offset_s  # the offset the samples were taken with: PLUS's too
    block, pra = accuracy(cs, holdout, cfg)
    reason = trust(cs, pra, cfg)
    out["trusted"] = reason is None
    out["trust_reason"] = reason
    out["accuracy"] = block
    out["outlier_actions"] = [*(actions or []), *({"action": "dropped", **d} for d in cs.dropped_json())]
    out["sample_poses"] = [int(s["pose_index"]) for s in cs.used]
    return out, reason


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
        """Re-solve on ``samples`` and adopt the result if trusted; the solve's entry of ``history``, or None.

        From ``refine_model.after_samples`` on; None when no solve was due."""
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
    untrusted: str | None = None  #: why the calibration is not trusted (None: trusted)


def solve_offline(out: Path) -> OfflineSolve:
    """``usrobot solve DIR``: re-solve from ``samples.jsonl`` with the folder's ``campaign.yaml``."""
    cfg_path = out / "campaign.yaml"
    if not cfg_path.exists():
        raise ConfigError("", f"no campaign here (missing {cfg_path})", str(out))
    cfg = parse_config(read_yaml(cfg_path), str(cfg_path))
    path = out / SAMPLES
    samples = read_samples_strict(path)
    holdout = read_samples_strict(out / HOLDOUT) if (out / HOLDOUT).exists() else []
    try:
        cs = solve_campaign(samples, cfg, str(path))
        calib_json, reason = calibration_json(cs, cfg, holdout, reservo_actions(samples, _failures(out)))
    except CalibrationError as exc:
        raise ConfigError("samples", str(exc), str(path)) from None
    (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
    return OfflineSolve(result_text(cs.result, {"calibration": calib_json}), list(cs.result.warnings), reason)


def _failures(out: Path) -> list[dict[str, Any]]:
    p = out / FAILURES
    return read_journal(p)[0] if p.exists() else []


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
