"""Run observers: what a live view (``usrobot.monitor``) or a test sees of a servo task and a campaign.

The servo loop and the campaign call these hooks; the default does nothing. An observer must return at once
and never raise into the loop: it runs on the control thread. It must not keep ``image`` or ``row`` beyond the
call without copying them (the source may reuse the image buffer; the row is a view into the telemetry).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


class Observer:
    """No-op base: subclass and override what you need."""

    def task_started(self, info: Mapping[str, Any]) -> None:
        """A task starts.

        ``kind`` ("servo", "pose", "verification", "validation sweep"), ``target_px`` [row, col],
        ``theta_u_deg`` [3] (None in the sweep), ``pose_index`` / ``n_poses`` (campaign poses, else None),
        ``servo_model`` (a pose: the samples its calibration was solved on, 0 for the initial one; verification:
        "rough" or "calibrated"; the sweep: "calibrated")."""

    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        """One iteration, after its command (the validation sweep: before it).

        The grabbed frame, its telemetry row (names in ``servo.telemetry.COLUMNS``), and ``features``: ``points_px``
        (2, 2) (row, col), ``n_found``, ``fused``, ``target_px`` (2,) or None, ``roi`` (row0, row1, col0, col1),
        ``state`` ("separated", "fused", "joined", "lost"; "" in the validation sweep), ``u_probe`` (2, 3) the
        estimated wire directions in the probe frame (None when lost) and ``scales_m_per_px`` (Sx, Sy) the servo uses
        (servo tasks only)."""

    def task_ended(self, info: Mapping[str, Any]) -> None:
        """The task ended: ``reason``, ``message``, and the task's figures.

        For a servo task, ``converged`` and the summary figures (``ServoResult.summary``, plus ``stop_time_s``);
        the sweep: ``iterations`` (frames that saw the string)."""

    def campaign(self, event: str, info: Mapping[str, Any]) -> None:
        """Campaign progress, by ``event``.

        ``started`` (n_poses, todo), ``pose_done`` (pose_index, outcome "sample" / "failed", time_s, reason, message,
        sample: the record journaled or None), ``model`` (after each solve of the samples so far: the servo model in
        use, n_samples (0: the initial calibration) and calibration (the ``SpatialCalibration`` fields);
        rms_residual_mm of this solve when it was adopted, else None; solve: the solve's entry, with used, reason,
        rms_residual_mm, condition_number), ``finished`` (outcome, message, report: the path of report.html or None)."""


NULL_OBSERVER = Observer()
