"""What a campaign gives back: its outcome (for the command line to print) and the result lines of a solve."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.outcome import Outcome


@dataclass
class CampaignOutcome:
    """How a campaign ended: ``outcome``, its one-line ``message``, the samples on disk.

    When completed, also the result lines (``text``) and ``campaign_summary.json``'s figures (``summary``)."""

    outcome: Outcome
    message: str
    samples_path: Path
    samples_kept: int
    text: str = ""
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.outcome is Outcome.COMPLETED

    def stop_line(self) -> str:
        """The line a stopped campaign ends with (the robot is stopped on every way out)."""
        return (
            f"campaign stopped: {self.outcome}: {self.message}; robot stopped (samples kept: "
            f"{self.samples_kept} in {self.samples_path})"
        )


def result_text(result: Any, extras: dict[str, Any]) -> str:
    """The calibration (and, when known, its error against the truth and the straightness) as text lines."""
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
        vi, vc = v.get("volume_initial"), v.get("volume_calibrated")
        if vi is not None and vc is not None:
            lines.append(f"straightness RMS from the volume ({v['volume_voxel_mm']:g} mm voxels): initial "
                         f"{_fit_mm(vi)}, calibrated {_fit_mm(vc)}")
    if extras.get("time_offset"):
        lines.append(_offset_line(extras["time_offset"]))
    lines += _trust_lines(extras.get("calibration"), extras.get("crossing_check"))
    return "\n".join(lines)


def _offset_line(rec: dict[str, Any]) -> str:
    """The scanner's time offset the frames were paired with poses at, and where it came from."""
    if rec["source"] == "measured":
        std = rec.get("std_s")
        spread = f", std {std * 1e3:.1f} ms" if isinstance(std, (int, float)) else ""
        return (f"scanner time offset: {rec['time_offset_s']:+.4f} s, measured by the campaign's temporal calibration "
                f"({rec.get('n_periods')} periods{spread}, correlation {rec.get('correlation', float('nan')):.4f})")
    if rec["source"] == "config":
        return f"scanner time offset: {rec['time_offset_s']:+.4f} s (image_source.time_offset_s)"
    return "scanner time offset: not set (each frame paired with the pose at its stamp)"


def _fit_mm(fit: dict[str, Any]) -> str:
    """A volume fit's RMS, or why there is none."""
    return f"{fit['rms_mm']:.3f} mm" if "rms_mm" in fit else f"no string found ({fit.get('error')})"


def _mm(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f} mm"


def _trust_lines(calib: dict[str, Any] | None, check: dict[str, Any] | None) -> list[str]:
    """Accuracy (PRA, CR), the crossing checks, what was done with outliers, and whether the result is trusted."""
    if not calib:
        return []
    lines = []
    if check:
        lines.append(
            f"crossing check: {check['verified']} of {check['converged']} converged poses verified, plane offset "
            f"from the crossing median {check['plane_offset_um_median']:.1f} um, max "
            f"{check['plane_offset_um_max']:.1f} um "
            f"({'samples corrected onto the crossing' if check['corrected'] else 'held samples recorded'}), "
            f"{check['robot_time_s']:.1f} s of robot time"
        )
    a = calib.get("accuracy") or {}
    lines.append(
        f"accuracy: PRA mean {_mm(a.get('pra_mean_mm'))}, max {_mm(a.get('pra_max_mm'))} over "
        f"{a.get('n_validation_poses', 0)} validation poses; CR {_mm(a.get('cr_mm'))}"
    )
    acts = calib.get("outlier_actions") or []
    if acts:
        lines.append("outliers: " + "; ".join(_action_text(x) for x in acts))
    if calib.get("trusted"):
        lines.append("calibration trusted")
    else:
        lines.append(f"calibration NOT TRUSTED: {calib.get('trust_reason')}")
    return lines


def _action_text(a: dict[str, Any]) -> str:
    if a.get("action") == "dropped":
        return f"pose {a['pose_index']} dropped ({a['distance_mm']:.3f} mm from the point, {a['score']:.1f}x)"
    if a.get("result") == "sample":
        return f"pose {a['pose_index']} re-servoed (new sample, pose {a['new_pose_index']})"
    return f"pose {a['pose_index']} re-servoed, failed ({a.get('message', '')})"
