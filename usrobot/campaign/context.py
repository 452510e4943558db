"""What the stages of a campaign run share (``CampaignContext``), and the typed causes that end a run.

A stage that must end the campaign raises a ``CampaignStop`` (its outcome and the campaign's last line);
``CampaignRun.execute`` maps it to how the campaign ended, in one place.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from usrobot.campaign.crossing import CrossingChecker
from usrobot.campaign.plan import PlannedPose, plan_poses
from usrobot.campaign.solve import ServoModel
from usrobot.campaign.state import CampaignState
from usrobot.config import RunConfig, ServoConfig
from usrobot.journal import Journal
from usrobot.observer import Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.servo.delay import PredictionMismatch
from usrobot.servo.estimator import LineEstimator
from usrobot.servo.task import make_estimators
from usrobot.vision.extract import SectionTracker

if TYPE_CHECKING:
    from usrobot.runtime import Devices


class Progress:
    """A live one-line progress display on a terminal (nothing when not a TTY)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.monotonic()

    def show(self, text: str) -> None:
        if self.enabled:
            sys.stderr.write(f"\r\x1b[K{text}  [{time.monotonic() - self.t0:6.1f} s]")
            sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


class CampaignStop(Exception):
    """A cause that ends the campaign: ``outcome`` and the campaign's last line (``message``)."""

    outcome: Outcome

    def __init__(self, outcome: Outcome, message: str) -> None:
        super().__init__(message)
        self.outcome, self.message = outcome, message

    @classmethod
    def caused_by(cls, exc: BaseException, what: str = "") -> CampaignStop:
        """The stop an exception (a device, the guard, a journal, Ctrl-C) makes, its message after ``what``."""
        outcome, message = reason_of(exc)
        return cls(outcome, f"{what}: {message}" if what else message)


class CampaignFailed(CampaignStop):
    """The campaign cannot give a calibration it trusts (``campaign_failed``).

    The start refused, too many poses failed, no calibration or an untrusted one."""

    default: ClassVar[Outcome] = Outcome.CAMPAIGN_FAILED

    def __init__(self, message: str) -> None:
        super().__init__(self.default, message)


@dataclass
class CampaignContext:
    """One run of a campaign folder as its stages see it.

    The config and folder, the poses and what the journals hold, the devices and journals once open, the
    servo's model and wire estimators, the reference pose, and where the last task left the two sections."""

    cfg: RunConfig
    out: Path
    observer: Observer
    bar: Progress
    poses: list[PlannedPose]
    todo: list[PlannedPose]
    samples: list[dict[str, Any]]
    holdout: list[dict[str, Any]]
    failure_records: list[dict[str, Any]]
    failures: int  #: poses failed (a re-servo's failure not counted)
    #: the pose servo (``campaign.servo_for_poses``), its wire estimators carried from pose to pose, the model
    servo: ServoConfig
    estimators: list[LineEstimator]
    model: ServoModel
    checker: CrossingChecker
    #: the two sections where the last task or check left them (the next task's start)
    tracker: SectionTracker
    #: a late image's predictor mismatch as the poses measured it (servo/delay.py), carried from pose to pose
    mismatch: PredictionMismatch = field(default_factory=PredictionMismatch)
    wall0: float = field(default_factory=time.monotonic)
    dev: Devices | None = None
    journals: dict[str, Journal] = field(default_factory=dict)
    #: the campaign's reference flange pose (``start.json``): orientations and the envelope are around it
    start: np.ndarray | None = None
    #: the sections at the start (row, col), for the messages
    start_px: np.ndarray | None = None
    check_time_s: float = 0.0

    @classmethod
    def new(
        cls, cfg: RunConfig, out: Path, state: CampaignState, progress: bool, observer: Observer
    ) -> CampaignContext:
        """The context of a run of ``out`` from what its journals hold (``state``)."""
        poses = plan_poses(cfg.campaign.pose_list(), cfg.campaign.holdout_poses)
        done = state.done()
        servo = cfg.campaign.servo_for_poses(cfg.servo)
        return cls(
            cfg=cfg,
            out=out,
            observer=observer,
            bar=Progress(progress),
            poses=poses,
            todo=[p for p in poses if p.index not in done],
            samples=list(state.samples),
            holdout=list(state.holdout),
            failure_records=list(state.failures),
            failures=len(state.failures),
            servo=servo,
            estimators=make_estimators(servo),
            model=ServoModel(cfg.probe.initial_calibration),
            checker=CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc()),
            tracker=SectionTracker(cfg.vision),
        )

    @property
    def devices(self) -> Devices:
        """The opened devices (a stage runs only inside ``CampaignRun.execute``)."""
        assert self.dev is not None, "the devices are not open"
        return self.dev

    @property
    def start_pose(self) -> np.ndarray:
        assert self.start is not None, "the campaign's start pose is not known yet"
        return self.start
