"""Running a campaign, fresh or resumed: pose after pose through the servo task (each sample journaled and
fsync'ed as its pose ends), then solve, verification run, straightness sweep and report. The robot is stopped on
every way out; how the campaign ended is a ``CampaignOutcome`` the command line prints."""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from usrobot.calibration import CalibrationError
from usrobot.campaign.plan import PlannedPose, plan_poses
from usrobot.campaign.results import CampaignOutcome, result_text
from usrobot.campaign.solve import ServoModel, calibration_error, solve_samples
from usrobot.campaign.state import (
    FAILURES,
    SAMPLES,
    CampaignState,
    failure_record,
    load_state,
    records_on_disk,
    sample_record,
    start_pose,
)
from usrobot.config import RunConfig, ServoConfig, parse_config, read_yaml
from usrobot.formats.export import export_calibration, probe_record
from usrobot.interfaces import ConfigError, Interrupted
from usrobot.journal import Journal, JournalError
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.runtime import DeviceFactory, Devices, open_devices
from usrobot.servo.estimator import LineEstimator
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask, make_estimators
from usrobot.servo.telemetry import Telemetry

log = logging.getLogger(__name__)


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


class StopOnInterrupt:
    """SIGINT / SIGTERM outside a servo task (between poses, while journaling): stop the robot, end the run as
    interrupted (the journals and drivers then close normally)."""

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
    """One run of a campaign folder: the poses still to do, then (all done) solve, verify, sweep, report."""

    def __init__(self, cfg: RunConfig, out: Path, state: CampaignState, progress: bool, observer: Observer) -> None:
        self.cfg, self.out, self.observer = cfg, out, observer
        self.poses = plan_poses(cfg.campaign.pose_list())
        done = state.done()
        self.todo = [p for p in self.poses if p.index not in done]
        self.samples = list(state.samples)
        self.failures = len(state.failures)
        self.bar = Progress(progress)
        self.outcome, self.message = Outcome.COMPLETED, ""
        self.text = ""
        self.summary: dict[str, Any] = {}
        self.wall0 = time.monotonic()

    def execute(self, devices: DeviceFactory) -> CampaignOutcome:
        """Open the devices and journals, run what is left, and say how it ended."""
        (self.out / "poses").mkdir(exist_ok=True)
        self.observer.campaign("started", {"n_poses": len(self.poses), "todo": len(self.todo)})
        with (
            devices(self.cfg) as dev,
            Journal(self.out / SAMPLES) as jr,
            Journal(self.out / FAILURES) as jf,
            StopOnInterrupt(dev) as interrupt,
        ):
            start = start_pose(self.out, dev.robot.pose)
            dev.robot.set_reference(start)  # the safety envelope's sphere and tilt: around the campaign's start
            model = self.run_poses(dev, start, jr, jf)
            timing = {
                "campaign_simulated_time_s": dev.clock.now() if dev.clock.simulated else None,
                "campaign_wall_time_s": time.monotonic() - self.wall0,
                "servo_model_updates": model.history,
            }
            self.bar.done()
            if self.outcome is Outcome.COMPLETED:
                self.finish(dev, start, timing)
        if interrupt.by is not None:
            self.outcome, self.message = Outcome.INTERRUPTED, f"interrupted by {interrupt.by}"
        result = CampaignOutcome(
            self.outcome,
            self.message,
            self.out / SAMPLES,
            records_on_disk(self.out / SAMPLES, len(self.samples)),
            self.text,
            self.summary,
        )
        report = self.out / "report.html"
        self.observer.campaign(
            "finished",
            {"outcome": result.outcome, "message": result.message, "report": report if report.exists() else None},
        )
        return result

    # -- the poses --------------------------------------------------------------------------------------
    def run_poses(self, dev: Devices, start: np.ndarray, jr: Journal, jf: Journal) -> ServoModel:
        """Servo each pose still to do and journal it, until done or a stop cause; returns the servo model."""
        pose_servo = self.cfg.campaign.servo_for_poses(self.cfg.servo)
        estimators = make_estimators(pose_servo)
        model = ServoModel(self.cfg.probe.initial_calibration)
        self._refine(model)  # a resumed campaign servos with what its samples already tell
        for pose in self.todo:
            res = self.servo_pose(dev, pose, start, pose_servo, estimators, model)
            if not self.record(dev, pose, res, jr, jf, model):
                break
        return model

    def servo_pose(
        self,
        dev: Devices,
        pose: PlannedPose,
        start: np.ndarray,
        servo: ServoConfig,
        estimators: list[LineEstimator],
        model: ServoModel,
    ) -> ServoResult:
        """One pose's servo task (its telemetry in ``poses/NNN_telemetry.csv``)."""
        self.bar.show(
            f"pose {pose.index + 1}/{len(self.poses)}: servo to ({pose.target_px[0]:.0f}, "
            f"{pose.target_px[1]:.0f}) px, theta-u {np.round(pose.theta_u_deg, 1).tolist()} deg"
        )
        tel = Telemetry(self.out / "poses" / f"{pose.index:03d}_telemetry.csv")
        try:
            task = ServoTask.from_config(
                self.cfg,
                dev,
                servo=servo,
                calibration=model.calibration,
                target_px=pose.target_px,
                theta_u_deg=pose.theta_u_deg,
                reference_base_R_ee=start[:3, :3],
                estimators=estimators,
                telemetry=tel,
                hold_frames=self.cfg.campaign.hold_frames,
                observer=self.observer,
                info={
                    "kind": "pose",
                    "pose_index": pose.index,
                    "n_poses": len(self.poses),
                    "servo_model": model.n_samples,
                },
            )
            return task.run()
        finally:
            tel.close()

    def record(
        self, dev: Devices, pose: PlannedPose, res: ServoResult, jr: Journal, jf: Journal, model: ServoModel
    ) -> bool:
        """Journal a pose's sample (and refine the servo model) or its failure; False when the campaign ends."""
        sample = None
        try:
            if res.converged and res.held_pixel_rc is not None:
                sample = sample_record(pose, res, dev.clock.now(), model.n_samples)
                jr.append(sample)
                self.samples.append(sample)
                self._refine(model)
                self.bar.show(
                    f"pose {pose.index + 1}/{len(self.poses)}: converged in {res.time_to_converge_s:.2f} s, "
                    f"error {res.final_error_px:.2f} px"
                )
            else:
                jf.append(failure_record(pose, res, dev.clock.now()))
                self.failures += 1
                log.warning("pose %d failed: %s", pose.index, res.message)
        except JournalError as exc:
            dev.robot.stop()
            self.outcome, self.message = reason_of(exc)
            return False
        self.observer.campaign("pose_done", {
            "pose_index": pose.index, "outcome": "sample" if sample is not None else "failed",
            "time_s": res.time_to_converge_s, "reason": res.reason, "message": res.message, "sample": sample,
        })  # fmt: skip
        if res.converged:
            return True
        if not res.reason.recoverable:
            self.outcome, self.message = res.reason, f"pose {pose.index}: {res.message}"
            return False
        if self.cfg.campaign.on_failure == "abort" or self.failures > self.cfg.campaign.max_failures:
            self.outcome, self.message = Outcome.CAMPAIGN_FAILED, f"pose {pose.index}: {res.message}; aborting"
            return False
        return True

    def _refine(self, model: ServoModel) -> None:
        entry = model.update(self.cfg, self.samples)
        if entry is not None:
            rms = entry.get("rms_residual_mm") if entry["used"] else None
            self.observer.campaign("model", {"n_samples": model.n_samples, "rms_residual_mm": rms, "solve": entry,
                                             "calibration": model.calibration.model_dump()})  # fmt: skip

    # -- after the poses --------------------------------------------------------------------------------
    def finish(self, dev: Devices, start: np.ndarray, timing: dict[str, Any]) -> None:
        """Solve, verify, validate, report, write ``campaign_summary.json``; a stop cause ends the campaign."""
        try:
            extras, self.text = finish_campaign(self.cfg, dev, self.out, self.samples, start, timing, self.observer)
        except ConfigError:
            raise
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            self.outcome, self.message = _finish_failure(exc, len(self.samples))
            return
        # after the poses' figures (in timing): the whole run with verification, sweep, solve, report
        clock = dev.clock
        extras["total_simulated_time_s"] = clock.now() if clock.simulated else None
        extras["total_wall_time_s"] = time.monotonic() - self.wall0
        (self.out / "campaign_summary.json").write_text(json.dumps(extras, indent=2, default=float) + "\n")
        self.summary = extras


def _finish_failure(exc: BaseException, n_samples: int) -> tuple[Outcome, str]:
    """Outcome and message when solving, verification or the validation sweep could not finish."""
    if isinstance(exc, CalibrationError):
        return Outcome.CAMPAIGN_FAILED, f"no calibration from {n_samples} samples: {exc}"
    if reason_of(exc)[0] is Outcome.EXCEPTION:
        log.debug("campaign finish exception", exc_info=True)
    return reason_of(exc)


def finish_campaign(
    cfg: RunConfig,
    dev: Devices,
    out: Path,
    samples: list[dict[str, Any]],
    start: np.ndarray,
    timing: dict[str, Any],
    observer: Observer = NULL_OBSERVER,
) -> tuple[dict[str, Any], str]:
    """Solve, verify, validate, report: the summary figures and the result lines."""
    from usrobot.report import write_report
    from usrobot.validation import run_validation_sweep, run_verification, straightness_record

    result = solve_samples(samples, cfg)
    calib_json = result.to_json_dict()
    calib_json["probe"] = probe_record(cfg.probe)  # image centre and imaging settings, for the exports
    truth = dev.context.truth
    extras: dict[str, Any] = {"n_samples": len(samples), **timing}
    if truth is not None:
        extras["truth"] = truth.calibration.model_dump()
        extras["error_vs_truth"] = calibration_error(result.calibration, truth.calibration)
        calib_json["error_vs_truth"] = extras["error_vs_truth"]
    (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
    verification = None
    if cfg.campaign.verification.enabled:
        verification = run_verification(cfg, dev, out, start, result.calibration, observer)
        extras["verification"] = verification
    validation = None
    if cfg.campaign.validation.enabled:
        validation = run_validation_sweep(cfg, dev, out, start, result.calibration, observer)
        extras["validation"] = {k: v for k, v in validation.items() if not k.startswith("_")}
        calib_json["straightness"] = straightness_record(validation)
        _replace_text(out / "calibration.json", json.dumps(calib_json, indent=2) + "\n")
    write_report(out, cfg, result, samples, verification, validation, extras)
    t0 = time.monotonic()
    try:
        exported = export_calibration(out)  # PLUS device set and Slicer transforms, from calibration.json
    except ConfigError as exc:
        raise JournalError(f"export: {exc}") from None
    extras["export"] = [str(p.relative_to(out)) for p in exported]
    extras["export_wall_time_s"] = time.monotonic() - t0
    return extras, result_text(result, extras) + "\nexported: " + ", ".join(extras["export"])


def _replace_text(path: Path, text: str) -> None:
    """Write ``path`` anew without ever leaving it half-written (beside it, then renamed over it)."""
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    tmp.replace(path)
