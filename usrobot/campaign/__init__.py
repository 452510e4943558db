"""Calibration campaign manager: YAML in, calibration + report out, crash-safe and resumable (sec. II, V).

Output folder: ``campaign.yaml`` (config as run), ``start.json`` (reference pose), ``samples.jsonl`` and
``failures.jsonl`` (journals, fsync'ed per pose), ``poses/NNN_telemetry.csv``, ``calibration.json``,
``campaign_summary.json``, ``report.html``.

One job per module: ``plan`` (the poses), ``state`` (what the folder holds, the journal records), ``solve``
(solving from the records; the servo model refined on the samples so far; ``usrobot solve``), ``runner`` (the
pose loop, then solve, verification, sweep, report), ``results`` (the outcome the command line prints).
"""

from usrobot.campaign.plan import PlannedPose, plan_poses
from usrobot.campaign.results import CampaignOutcome, result_text
from usrobot.campaign.runner import Resumption, prepare_resume, resume_campaign, run_campaign
from usrobot.campaign.solve import (
    RIGIDITY_TOL,
    OfflineSolve,
    ServoModel,
    calibration_error,
    solve_offline,
    solve_samples,
)
from usrobot.campaign.state import CampaignState, load_state

__all__ = [
    "RIGIDITY_TOL",
    "CampaignOutcome",
    "CampaignState",
    "OfflineSolve",
    "PlannedPose",
    "Resumption",
    "ServoModel",
    "calibration_error",
    "load_state",
    "plan_poses",
    "prepare_resume",
    "result_text",
    "resume_campaign",
    "run_campaign",
    "solve_offline",
    "solve_samples",
]
