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
        """A servo task starts: ``kind`` ("servo", "pose", "verification"), ``target_px`` [row, col],
        ``theta_u_deg`` [3], ``pose_index`` / ``n_poses`` (campaign poses, else None), ``servo_model``."""

    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        """One servo iteration: the grabbed frame, its telemetry row (names in ``servo.telemetry.COLUMNS``), and
        ``features``: ``points_px`` (2, 2) (row, col), ``n_found``, ``fused``, ``target_px`` (2,), ``roi``
        (row0, row1, col0, col1) and ``state`` ("separated", "fused", "joined", "lost")."""

    def task_ended(self, info: Mapping[str, Any]) -> None:
        """The task ended: ``reason``, ``message``, ``converged`` and the summary figures (``ServoResult.summary``,
        plus ``stop_time_s``)."""

    def campaign(self, event: str, info: Mapping[str, Any]) -> None:
        """Campaign progress: ``started`` (n_poses, todo), ``pose_done`` (pose_index, outcome "sample" / "failed",
        time_s, reason, message, sample: the record journaled or None), ``model`` (the servo model in use:
        n_samples, rms_residual_mm; solve: the solve's entry), ``finished`` (outcome, message, report: the path of
        report.html or None)."""


NULL_OBSERVER = Observer()
