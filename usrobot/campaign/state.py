"""What a campaign folder holds: the journals read back (resume), the records written to them, the start pose."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.campaign.crossing import CrossingCheck
from usrobot.campaign.plan import PlannedPose
from usrobot.journal import cut_torn_tail, read_journal
from usrobot.servo.result import ServoResult

SAMPLES = "samples.jsonl"
FAILURES = "failures.jsonl"
#: the validation poses' samples (held out of the solve: PRA)
HOLDOUT = "holdout.jsonl"
START = "start.json"
#: the temporal calibration's journal: the offset measured as the campaign's first phase (``campaign.temporal``)
TEMPORAL = "temporal.jsonl"
#: decimals of the recorded poses (1e-12 m, 1e-12 of a rotation matrix: far below any arm's repeatability)
POSE_DECIMALS = 12


@dataclass
class CampaignState:
    """What is on disk for a campaign folder."""

    samples: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    holdout: list[dict[str, Any]] = field(default_factory=list)
    torn: list[str] = field(default_factory=list)
    #: the offset the campaign measured (the journal's last record), None when it measured none
    temporal: dict[str, Any] | None = None

    def done(self) -> set[int]:
        return {int(r["pose_index"]) for r in (*self.samples, *self.failures, *self.holdout)}


def load_state(out: Path) -> CampaignState:
    """Read the journals, cutting (and reporting) a torn last line left by a crash."""
    st = CampaignState()
    for name, target in ((SAMPLES, st.samples), (FAILURES, st.failures), (HOLDOUT, st.holdout)):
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
    p = out / TEMPORAL
    torn = cut_torn_tail(p) if p.exists() else None
    if torn is not None:
        st.torn.append(f"{TEMPORAL}: torn last line ({len(torn)} bytes) from an interrupted write, not used")
    recs = read_journal(p)[0]
    st.temporal = recs[-1] if recs else None
    return st


def _pixel(px: np.ndarray) -> dict[str, float]:
    return {"row": float(px[0]), "col": float(px[1])}


def sample_record(
    pose: PlannedPose,
    res: ServoResult,
    t_s: float,
    model_samples: int,
    check: CrossingCheck | None = None,
    redo_of: int | None = None,
) -> dict[str, Any]:
    """The ``samples.jsonl`` (or ``holdout.jsonl``) line of a converged, held pose.

    ``base_T_ee`` and ``pixel`` are what the solve uses (the crossing the check measured, when it corrected the
    sample; the held pose and pixel are then under ``held``), ``crossing_check`` what the check measured."""
    T, px = res.held_base_T_ee, res.held_pixel_rc
    extra: dict[str, Any] = {}
    if check is not None:
        extra["crossing_check"] = check.record
        if check.record.get("corrected"):
            extra["held"] = {"base_T_ee": np.round(T, POSE_DECIMALS).tolist(), "pixel": _pixel(px)}
            T, px = check.base_T_ee, check.pixel_rc
    if redo_of is not None:
        extra["redo_of"] = redo_of  # this pose re-servoed: the record replaces that pose's sample
    return {
        "pose_index": pose.index,
        "base_T_ee": np.round(T, POSE_DECIMALS).tolist(),
        "pixel": _pixel(px),
        "t_s": t_s,
        "target_px": {"row": float(pose.target_px[0]), "col": float(pose.target_px[1])},
        "theta_u_deg": pose.theta_u_deg.tolist(),
        "time_to_converge_s": res.time_to_converge_s,
        "final_error_px": res.final_error_px,
        "final_theta_u_deg": res.final_theta_u_deg,
        "hold_spread_px": res.held_spread_px,
        "iterations": res.iterations,
        "servo_model_samples": model_samples,  # samples the servo's calibration came from (0: the initial)
        **({"holdout": True} if pose.holdout else {}),
        **extra,
    }


def failure_record(
    pose: PlannedPose, res: ServoResult, t_s: float, check: CrossingCheck | None = None, redo_of: int | None = None
) -> dict[str, Any]:
    """The ``failures.jsonl`` line of a pose that did not give a sample (a failed crossing check: its figures)."""
    rec: dict[str, Any] = {"pose_index": pose.index, "reason": res.reason, "message": res.message, "t_s": t_s}
    if pose.holdout:
        rec["holdout"] = True
    if check is not None and check.record:
        rec["crossing_check"] = check.record
    if redo_of is not None:
        rec["redo_of"] = redo_of
    return rec


def active_samples(samples: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The samples a solve uses: those of a pose re-servoed (``redo_of``) are replaced by the re-servo's."""
    replaced = {int(s["redo_of"]) for s in samples if s.get("redo_of") is not None}
    return [s for s in samples if int(s["pose_index"]) not in replaced]


def records_on_disk(path: Path, default: int) -> int:
    """Whole records in a journal as it is on disk (a signal may land between a write and its bookkeeping)."""
    try:
        return len(read_journal(path)[0])
    except (OSError, ValueError):
        return default


def start_pose(out: Path, measure: Any) -> np.ndarray:
    """Reference flange pose of the campaign (orientations are relative to it).

    ``start.json`` if there (resume), else ``measure()`` (the pose now), persisted."""
    p = out / START
    if p.exists():
        return np.asarray(json.loads(p.read_text())["base_T_ee"], dtype=float)
    T = measure()
    p.write_text(json.dumps({"base_T_ee": T.tolist()}) + "\n")
    return T


def reservo_actions(samples: list[dict[str, Any]], failures: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The poses re-servoed because the solve flagged their sample (journal records with ``redo_of``)."""
    tagged = [(r, "sample") for r in samples] + [(r, "failed") for r in failures]
    return [
        {
            "action": "re-servoed",
            "pose_index": int(r["redo_of"]),
            "new_pose_index": int(r["pose_index"]),
            "result": result,
            **({"message": r.get("message", "")} if result == "failed" else {}),
        }
        for r, result in tagged
        if r.get("redo_of") is not None
    ]
