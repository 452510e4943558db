"""What a campaign folder holds: the journals read back (resume), the records written to them, the start pose."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.campaign.plan import PlannedPose
from usrobot.journal import cut_torn_tail, read_journal
from usrobot.servo.result import ServoResult

SAMPLES = "samples.jsonl"
FAILURES = "failures.jsonl"
START = "start.json"
#: decimals of the recorded poses (1e-12 m, 1e-12 of a rotation matrix: far below any arm's repeatability)
POSE_DECIMALS = 12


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
    for name, target in ((SAMPLES, st.samples), (FAILURES, st.failures)):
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


def sample_record(pose: PlannedPose, res: ServoResult, t_s: float, model_samples: int) -> dict[str, Any]:
    """The ``samples.jsonl`` line of a converged, held pose."""
    return {
        "pose_index": pose.index,
        "base_T_ee": np.round(res.held_base_T_ee, POSE_DECIMALS).tolist(),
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


def failure_record(pose: PlannedPose, res: ServoResult, t_s: float) -> dict[str, Any]:
    """The ``failures.jsonl`` line of a pose that did not give a sample."""
    return {"pose_index": pose.index, "reason": res.reason, "message": res.message, "t_s": t_s}


def records_on_disk(path: Path, default: int) -> int:
    """Whole records in a journal as it is on disk (a signal may land between a write and its bookkeeping)."""
    try:
        return len(read_journal(path)[0])
    except (OSError, ValueError):
        return default


def start_pose(out: Path, measure: Any) -> np.ndarray:
    """Reference flange pose of the campaign (orientations are relative to it): ``start.json`` if there (resume),
    else ``measure()`` (the pose now), persisted."""
    p = out / START
    if p.exists():
        return np.asarray(json.loads(p.read_text())["base_T_ee"], dtype=float)
    T = measure()
    p.write_text(json.dumps({"base_T_ee": T.tolist()}) + "\n")
    return T
