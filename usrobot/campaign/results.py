"""What a campaign gives back: its outcome (for the command line to print) and the result lines of a solve."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.outcome import Outcome


@dataclass
class CampaignOutcome:
    """How a campaign ended: ``outcome``, its one-line ``message``, the samples on disk; when completed, the
    result lines (``text``) and ``campaign_summary.json``'s figures (``summary``)."""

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
                         f"{_mm(vi)}, calibrated {_mm(vc)}")
    return "\n".join(lines)


def _mm(fit: dict[str, Any]) -> str:
    """A volume fit's RMS, or why there is none."""
    return f"{fit['rms_mm']:.3f} mm" if "rms_mm" in fit else f"no string found ({fit.get('error')})"
