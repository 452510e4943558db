"""Running a campaign, fresh or resumed, as stages sharing one ``CampaignContext``.

The stages: start (both wire sections in view, searched for: ``StartStage``), the temporal calibration when
enabled and no offset is set (``TemporalStage``), per pose (servo, crossing check,
record: ``PoseStage``), finish (solve with the outliers re-servoed, trust, verification, straightness sweep,
report, export: ``FinishStage``). The robot is stopped on every way out; a stage ends the campaign by raising a
``CampaignStop``, which ``CampaignRun.execute`` maps to the ``CampaignOutcome`` the command line prints: a
calibration that is not trusted ends it with exit 1, files written."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from usrobot.campaign.context import CampaignContext, CampaignStop, Progress
from usrobot.campaign.finish import FinishStage
from usrobot.campaign.poses import PoseStage
from usrobot.campaign.results import CampaignOutcome
from usrobot.campaign.start import StartStage
from usrobot.campaign.state import FAILURES, HOLDOUT, SAMPLES, CampaignState, load_state, records_on_disk, start_pose
from usrobot.campaign.temporal import TemporalStage, planned_motion, resumed_config, wanted
from usrobot.config import RunConfig, parse_config, read_yaml
from usrobot.interfaces import ConfigError, Interrupted
from usrobot.journal import Journal
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome
from usrobot.runtime import DeviceFactory, Devices, open_devices

__all__ = ["CampaignRun", "Progress", "Resumption", "prepare_resume", "resume_campaign", "run_campaign"]


class StopOnInterrupt:
    """SIGINT / SIGTERM outside a servo task: stop the robot, end the run as interrupted.

    Between poses or while journaling; the journals and drivers then close normally."""

    def __init__(self, dev: Devices) -> None:
        self.dev = dev
        self.by: str | None = None

    def __enter__(self) -> StopOnInterrupt:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: object) -> bool:
        if not isinstance(exc, KeyboardInterrupt | Interrupted):
            return False
        self.dev.robot.stop()
        self.by = exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"
        return True


@dataclass
class Resumption:
    """A campaign folder read back for ``usrobot resume``: its config, its journals, what to tell the user."""

    out: Path
    cfg: RunConfig
    state: CampaignState
    notes: list[str]


def run_campaign(
    cfg: RunConfig,
    out: Path,
    progress: bool = True,
    devices: DeviceFactory = open_devices,
    observer: Observer = NULL_OBSERVER,
) -> CampaignOutcome:
    """``usrobot run``: a fresh campaign into an empty (or new) folder."""
    if out.exists() and any((out / n).exists() for n in ("campaign.yaml", SAMPLES)):
        raise ConfigError("--out", f"{out} already holds a campaign; use 'usrobot resume {out}'", str(out))
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.yaml").write_text(yaml.safe_dump(cfg.data, sort_keys=False))
    return CampaignRun(cfg, out, CampaignState(), progress, observer).execute(devices)


def prepare_resume(out: Path) -> Resumption:
    """A campaign folder for ``usrobot resume``: the config as run, the journals (a torn tail cut and named)."""
    cfg_path = out / "campaign.yaml"
    if not cfg_path.exists():
        raise ConfigError("", f"no campaign here (missing {cfg_path})", str(out))
    cfg = parse_config(read_yaml(cfg_path), str(cfg_path))
    try:
        state = load_state(out)
    except ValueError as exc:
        raise ConfigError(SAMPLES, str(exc), str(out)) from None
    notes = [*state.torn, f"{len(state.samples)} samples and {len(state.failures)} failed poses already recorded"]
    if wanted(cfg) and state.temporal is not None:
        notes.append(f"time_offset_s {float(state.temporal['time_offset_s']):+.4f} s from the campaign's temporal "
                     "calibration (temporal.jsonl), not measured again")
    return Resumption(out, cfg, state, notes)


def resume_campaign(
    resumption: Resumption,
    progress: bool = True,
    devices: DeviceFactory = open_devices,
    observer: Observer = NULL_OBSERVER,
) -> CampaignOutcome:
    """``usrobot resume``: continue with the first pose not recorded; a torn journal tail is not used."""
    r = resumption
    return CampaignRun(r.cfg, r.out, r.state, progress, observer).execute(devices)


class CampaignRun:
    """One run of a campaign folder: the stages on its context, and how the run ended."""

    def __init__(self, cfg: RunConfig, out: Path, state: CampaignState, progress: bool, observer: Observer) -> None:
        cfg = resumed_config(cfg, state)  # a journaled offset: every frame at it, nothing measured again
        if wanted(cfg):
            planned_motion(cfg)  # a motion the guard would cut: a config error before anything opens
        self.ctx = CampaignContext.new(cfg, out, state, progress, observer)
        self.outcome, self.message = Outcome.COMPLETED, ""
        self.text = ""
        self.summary: dict[str, Any] = {}

    def execute(self, devices: DeviceFactory) -> CampaignOutcome:
        """Open the devices and journals, run the stages left, and say how it ended.

        A ``CampaignStop`` or an interrupt becomes the run's outcome here, and nowhere else."""
        ctx = self.ctx
        (ctx.out / "poses").mkdir(exist_ok=True)
        ctx.observer.campaign("started", {"n_poses": len(ctx.poses), "todo": len(ctx.todo)})
        stop: CampaignStop | None = None
        with (
            devices(ctx.cfg) as dev,
            Journal(ctx.out / SAMPLES) as jr,
            Journal(ctx.out / FAILURES) as jf,
            Journal(ctx.out / HOLDOUT) as jh,
            StopOnInterrupt(dev) as interrupt,
        ):
            ctx.dev, ctx.journals = dev, {"samples": jr, "failures": jf, "holdout": jh}
            try:
                self.stages()
            except CampaignStop as exc:
                stop = exc
        if interrupt.by is not None:  # a signal outside a servo task (one inside ends the task: a CampaignStop)
            stop = CampaignStop(Outcome.INTERRUPTED, f"interrupted by {interrupt.by}")
        if stop is not None:
            self.outcome, self.message = stop.outcome, stop.message
        samples = ctx.out / SAMPLES
        result = CampaignOutcome(
            self.outcome, self.message, samples, records_on_disk(samples, len(ctx.samples)), self.text, self.summary
        )
        report = ctx.out / "report.html"
        ctx.observer.campaign(
            "finished",
            {"outcome": result.outcome, "message": result.message, "report": report if report.exists() else None},
        )
        return result

    def stages(self) -> None:
        """Start (only with poses to do: a refused start leaves no ``start.json`` behind), the poses, the finish."""
        ctx = self.ctx
        dev = ctx.devices
        poses = PoseStage(ctx)
        poses.refine()  # a resumed campaign servos with what its samples already tell
        try:
            if ctx.todo:
                StartStage(ctx).run()
            ctx.start = start_pose(ctx.out, dev.robot.pose)
            dev.robot.set_reference(ctx.start)  # the safety envelope's sphere and tilt: around the campaign's start
            if ctx.todo:
                TemporalStage(ctx).run()  # when no offset is set: measured before the first pose, journaled
            for pose in ctx.todo:
                poses.run(pose)
        finally:
            ctx.bar.done()
        timing = {
            "campaign_simulated_time_s": dev.clock.now() if dev.clock.simulated else None,
            "campaign_wall_time_s": time.monotonic() - ctx.wall0,
            "crossing_check_time_s": ctx.check_time_s,
            "servo_model_updates": ctx.model.history,
        }
        finish = FinishStage(ctx, poses)
        try:
            finish.run(timing)
        finally:
            self.text, self.summary = finish.text, finish.summary
