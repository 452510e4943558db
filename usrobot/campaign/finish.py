"""The campaign's finish stage, once every pose is done.

Solve (outliers re-servoed once, then dropped), trust, verification run, straightness sweep, report, export,
``campaign_summary.json``."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.calibration import CalibrationError
from usrobot.campaign.context import CampaignContext, CampaignFailed, CampaignStop
from usrobot.campaign.plan import PlannedPose
from usrobot.campaign.poses import PoseStage
from usrobot.campaign.results import result_text
from usrobot.campaign.solve import CampaignSolve, calibration_error, calibration_json, solve_campaign
from usrobot.campaign.state import active_samples, reservo_actions
from usrobot.campaign.temporal import offset_record
from usrobot.config import RunConfig
from usrobot.formats.export import export_calibration, probe_record
from usrobot.interfaces import ConfigError
from usrobot.journal import JournalError
from usrobot.outcome import Outcome, reason_of

log = logging.getLogger(__name__)


class FinishStage:
    """Solve, trust, report and export a campaign whose poses are all done.

    ``text`` and ``summary`` are what the command line prints of it."""

    def __init__(self, ctx: CampaignContext, poses: PoseStage) -> None:
        self.ctx, self.poses = ctx, poses
        self.text = ""
        self.summary: dict[str, Any] = {}

    def run(self, timing: dict[str, Any]) -> None:
        """Solve, verify, validate, report, write ``campaign_summary.json`` (``timing``: the poses' figures).

        Raises ``CampaignStop`` on a stop cause, and ``CampaignFailed`` for a calibration not trusted (after every
        file is written)."""
        ctx = self.ctx
        dev = ctx.devices
        try:
            t0 = dev.clock.now()
            cs = self.solve()
            timing["outlier_reservo_time_s"] = dev.clock.now() - t0
            timing["crossing_check_time_s"] = ctx.check_time_s
            extras, self.text, untrusted = self.write_results(cs, timing)
        except (ConfigError, CampaignStop):
            raise
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            raise _finish_failure(exc, len(ctx.samples)) from None
        # after the poses' figures (in timing): the whole run with verification, sweep, solve, report
        clock = dev.clock
        extras["total_simulated_time_s"] = clock.now() if clock.simulated else None
        extras["total_wall_time_s"] = time.monotonic() - ctx.wall0
        (ctx.out / "campaign_summary.json").write_text(json.dumps(extras, indent=2, default=float) + "\n")
        self.summary = extras
        if untrusted is not None:
            raise CampaignFailed(
                f"calibration not trusted: {untrusted} (calibration.json and report.html are written, "
                '"trusted": false)'
            )

    def solve(self) -> CampaignSolve:
        """Solve, with the outliers re-servoed once.

        Each sample the solve flags (``CampaignSolve.suspects``, at most a quarter of them) is re-servoed once, its
        new sample replacing it; then solved again, the outliers still flagged dropped (``solve_campaign``). A stop
        cause while re-servoing raises ``CampaignStop``."""
        ctx = self.ctx
        cs = solve_campaign(ctx.samples, ctx.cfg)
        active = active_samples(ctx.samples)
        redone = {int(r["redo_of"]) for r in (*ctx.samples, *ctx.failure_records) if r.get("redo_of") is not None}
        flagged = [s for s in cs.suspects if s.get("redo_of") is None and int(s["pose_index"]) not in redone]
        by_index = {p.index: p for p in ctx.poses}
        for s in flagged[: max(1, len(active) // 4)]:
            orig = by_index[int(s["pose_index"])]
            n_redo = sum(r.get("redo_of") is not None for r in (*ctx.samples, *ctx.failure_records))
            again = PlannedPose(len(ctx.poses) + n_redo, orig.target_px, orig.theta_u_deg)
            log.warning("pose %d: its sample is an outlier of the solve; re-servoing it as pose %d", orig.index,
                        again.index)  # fmt: skip
            self.poses.run(again, redo_of=orig.index)
        return solve_campaign(ctx.samples, ctx.cfg) if flagged else cs

    def write_results(self, cs: CampaignSolve, timing: dict[str, Any]) -> tuple[dict[str, Any], str, str | None]:
        """``calibration.json``, verification, validation sweep, report, export.

        Returns the summary figures, the result lines, and why the calibration is not trusted (None: trusted)."""
        from usrobot.report import write_report
        from usrobot.validation import run_validation_sweep, run_verification, straightness_record

        ctx = self.ctx
        cfg, out, result, dev, start = ctx.cfg, ctx.out, cs.result, ctx.devices, ctx.start_pose
        actions = reservo_actions(ctx.samples, ctx.failure_records)
        calib_json, untrusted = calibration_json(cs, cfg, ctx.holdout, actions)
        calib_json["probe"] = probe_record(cfg.probe)  # image centre and imaging settings, for the exports
        truth = dev.context.truth
        extras: dict[str, Any] = {"n_samples": result.n_samples, **timing, "time_offset": offset_record(cfg, out)}
        if truth is not None:
            extras["truth"] = truth.calibration.model_dump()
            extras["error_vs_truth"] = calibration_error(result.calibration, truth.calibration)
            calib_json["error_vs_truth"] = extras["error_vs_truth"]
        (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
        extras["calibration"] = {k: calib_json[k] for k in ("trusted", "trust_reason", "accuracy", "outlier_actions")}
        extras["crossing_check"] = crossing_summary(cfg, [*ctx.samples, *ctx.holdout], ctx.failure_records)
        verification = None
        if cfg.campaign.verification.enabled:
            verification = run_verification(cfg, dev, out, start, result.calibration, ctx.observer)
            extras["verification"] = verification
        validation = None
        if cfg.campaign.validation.enabled:
            validation = run_validation_sweep(cfg, dev, out, start, result.calibration, ctx.observer)
            extras["validation"] = {k: v for k, v in validation.items() if not k.startswith("_")}
            calib_json["straightness"] = straightness_record(validation)
            _replace_text(out / "calibration.json", json.dumps(calib_json, indent=2) + "\n")
        records = [*ctx.samples, *ctx.holdout, *ctx.failure_records]
        write_report(out, cfg, result, cs.used, verification, validation, extras, records)
        text = result_text(result, extras)
        if untrusted is not None:  # no PLUS / Slicer file carries a calibration the campaign does not trust
            return extras, text + "\nexport skipped: the calibration is not trusted", untrusted
        return extras, text + "\nexported: " + ", ".join(self.export(extras)), untrusted

    def export(self, extras: dict[str, Any]) -> list[str]:
        """The PLUS device set and Slicer transforms from ``calibration.json`` (their names, in ``extras``)."""
        out = self.ctx.out
        t0 = time.monotonic()
        try:
            exported = export_calibration(out)
        except ConfigError as exc:
            raise JournalError(f"export: {exc}") from None
        extras["export"] = [str(p.relative_to(out)) for p in exported]
        extras["export_wall_time_s"] = time.monotonic() - t0
        return extras["export"]


def crossing_summary(
    cfg: RunConfig, samples: list[dict[str, Any]], failures: list[dict[str, Any]]
) -> dict[str, Any] | None:
    """The crossing checks of a campaign in figures (None when disabled or none ran)."""
    checks = [s["crossing_check"] for s in samples if "crossing_check" in s]
    rejected = [f for f in failures if f.get("reason") == Outcome.SAMPLE_REJECTED]
    if not cfg.campaign.crossing_check.enabled or not (checks or rejected):
        return None
    offsets = np.abs([c["plane_offset_mm"] for c in checks]) * 1e3 if checks else np.array([math.nan])
    times = [c["time_s"] for c in checks] + [f["crossing_check"]["time_s"] for f in rejected if "crossing_check" in f]
    return {
        "converged": len(checks) + len(rejected),
        "verified": len(checks),
        "rejected": len(rejected),
        "corrected": cfg.campaign.crossing_check.correct,
        "plane_offset_um_median": float(np.median(offsets)),
        "plane_offset_um_max": float(np.max(offsets)),
        "robot_time_s": float(sum(times)),
        "robot_time_s_per_pose": float(np.mean(times)) if times else math.nan,
    }


def _finish_failure(exc: BaseException, n_samples: int) -> CampaignStop:
    """The stop when solving, verification or the validation sweep could not finish."""
    if isinstance(exc, CalibrationError):
        return CampaignFailed(f"no calibration from {n_samples} samples: {exc}")
    if reason_of(exc)[0] is Outcome.EXCEPTION:
        log.debug("campaign finish exception", exc_info=True)
    return CampaignStop.caused_by(exc)


def _replace_text(path: Path, text: str) -> None:
    """Write ``path`` anew without ever leaving it half-written (beside it, then renamed over it)."""
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    tmp.replace(path)
