"""Running a campaign, fresh or resumed: both wire sections checked in view at the start, then pose after pose
through the servo task and the crossing check (each sample journaled and fsync'ed as its pose ends), then solve
(outliers re-servoed once, then dropped), verification run, straightness sweep, accuracy (PRA, CR) and report. The
robot is stopped on every way out; how the campaign ended is a ``CampaignOutcome`` the command line prints: a
calibration that is not trusted (the solve warns, a residual too large) ends it with exit 1, files written."""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from usrobot import geometry as geo
from usrobot.calibration import CalibrationError, reconstruct_points
from usrobot.campaign.crossing import CrossingCheck, CrossingChecker
from usrobot.campaign.plan import PlannedPose, plan_poses
from usrobot.campaign.results import CampaignOutcome, result_text
from usrobot.campaign.solve import CampaignSolve, ServoModel, calibration_error, calibration_json, solve_campaign
from usrobot.campaign.state import (
    FAILURES,
    HOLDOUT,
    SAMPLES,
    CampaignState,
    active_samples,
    failure_record,
    load_state,
    records_on_disk,
    reservo_actions,
    sample_record,
    start_pose,
)
from usrobot.config import RunConfig, ServoConfig, parse_config, read_yaml
from usrobot.formats.export import export_calibration, probe_record
from usrobot.frames import FrameReader
from usrobot.interfaces import ConfigError, Interrupted
from usrobot.journal import Journal, JournalError
from usrobot.motion import move_to
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.runtime import DeviceFactory, Devices, open_devices
from usrobot.servo.estimator import LineEstimator
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask, make_estimators
from usrobot.servo.telemetry import Telemetry
from usrobot.vision.extract import PointsResult, extract_points

log = logging.getLogger(__name__)

#: Frames read at the start (no tracking history); most of them must show two separate sections.
START_FRAMES = 3
#: A pose whose servoed end would put the probe origin farther than this fraction of the envelope's sphere from
#: the start is not servoed (the servo's path to it may overshoot the end; measured on the worlds benchmark: the
#: poses that reached 72 mm of an 80 mm sphere got there, one predicted beyond it ended a campaign at exit 5).
REACH_FRACTION = 0.95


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
        self.poses = plan_poses(cfg.campaign.pose_list(), cfg.campaign.holdout_poses)
        done = state.done()
        self.todo = [p for p in self.poses if p.index not in done]
        self.samples = list(state.samples)
        self.holdout = list(state.holdout)
        self.failure_records = list(state.failures)
        self.failures = len(state.failures)
        self.bar = Progress(progress)
        self.outcome, self.message = Outcome.COMPLETED, ""
        self.text = ""
        self.summary: dict[str, Any] = {}
        self.wall0 = time.monotonic()
        #: the extractor's history where the last task or check left the two sections (the next task's start)
        self.tracked: PointsResult | None = None
        #: the sections at the start (row, col), for the messages
        self.start_px: np.ndarray | None = None
        self.check_time_s = 0.0
        self.checker = CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc())

    def execute(self, devices: DeviceFactory) -> CampaignOutcome:
        """Open the devices and journals, run what is left, and say how it ended."""
        (self.out / "poses").mkdir(exist_ok=True)
        self.observer.campaign("started", {"n_poses": len(self.poses), "todo": len(self.todo)})
        with (
            devices(self.cfg) as dev,
            Journal(self.out / SAMPLES) as jr,
            Journal(self.out / FAILURES) as jf,
            Journal(self.out / HOLDOUT) as jh,
            StopOnInterrupt(dev) as interrupt,
        ):
            self.journals = {"samples": jr, "failures": jf, "holdout": jh}
            pose_servo = self.cfg.campaign.servo_for_poses(self.cfg.servo)
            estimators = make_estimators(pose_servo)
            model = ServoModel(self.cfg.probe.initial_calibration)
            self._refine(model)  # a resumed campaign servos with what its samples already tell
            if self.todo:
                self.check_start(dev)  # before start.json: a refused start leaves no reference behind
            if self.outcome is Outcome.COMPLETED:
                start = start_pose(self.out, dev.robot.pose)
                dev.robot.set_reference(start)  # the safety envelope's sphere and tilt: around the campaign's start
                self.run_poses(dev, start, pose_servo, estimators, model)
            timing = {
                "campaign_simulated_time_s": dev.clock.now() if dev.clock.simulated else None,
                "campaign_wall_time_s": time.monotonic() - self.wall0,
                "crossing_check_time_s": self.check_time_s,
                "servo_model_updates": model.history,
            }
            self.bar.done()
            if self.outcome is Outcome.COMPLETED:
                self.finish(dev, start, timing, pose_servo, estimators, model)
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

    # -- the start --------------------------------------------------------------------------------------
    def check_start(self, dev: Devices) -> None:
        """Before any pose: both wire sections in the image, apart (read without tracking history: one blob is
        one section, or both fused, which nothing tells apart). With ``campaign.start_search_m``, one blob sends
        the probe along its normal, step by step each way (two touching sections part there, as the plane moves
        off the crossing), and back where it was when that finds nothing. Else the campaign stops."""
        where = "at the start pose" if not (self.samples or self.failure_records) else "where the campaign resumes"
        found = self._start_frames(dev, where)
        if found is None or self._apart(found):
            return
        searched = ""
        if any(r.n_found >= 1 for r in found) and self.cfg.campaign.start_search_m > 0.0 and not self.samples:
            found = self._search_start(dev, where, found)
            if found is None or self._apart(found):
                return
            searched = f", nor {self.cfg.campaign.start_search_m * 1e3:g} mm either way along the probe's normal"
        blobs = [r for r in found if r.n_found >= 1]
        self.outcome = Outcome.CAMPAIGN_FAILED
        if blobs:
            r, c = np.nanmean(np.asarray(blobs[-1].points_px, dtype=float), axis=0).tolist()
            self.message = (
                f"only one wire section is visible {where} (row {r:.0f}, col {c:.0f}; one blob: a single section, or "
                f"both fused at the crossing){searched}: move the probe so that both wire sections are in the image, "
                "apart"
            )
        else:
            self.message = (
                f"no wire section is visible {where}: move the probe over the phantom so that both wire sections "
                "are in the image (or check the imaging depth and gain)"
            )

    def _start_frames(self, dev: Devices, where: str) -> list[PointsResult] | None:
        """``START_FRAMES`` frames read without history; None (the campaign stopped) on a stop cause."""
        frames = FrameReader(dev)
        try:
            return [extract_points(frames.read().image, None, self.cfg.vision) for _ in range(START_FRAMES)]
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            self.outcome, self.message = reason_of(exc)
            self.message = f"{where}: {self.message}"
            return None

    @staticmethod
    def _separate(found: list[PointsResult]) -> list[PointsResult]:
        """The frames that show two separate sections, if they are most of ``found`` (else none)."""
        apart = [r for r in found if r.n_found >= 2 and not r.fused]
        return apart if 2 * len(apart) > len(found) else []

    def _apart(self, found: list[PointsResult]) -> bool:
        """Most frames show two separate sections: their points and look are kept for the first pose."""
        apart = self._separate(found)
        if not apart:
            return False
        self.start_px = np.mean([r.points_px for r in apart], axis=0)
        self.tracked = apart[-1]  # learnt apart: the sections' look, their separation's direction
        return True

    def _search_start(self, dev: Devices, where: str, found: list[PointsResult]) -> list[PointsResult] | None:
        """Step the probe along its normal (``+s, -s, +2s, -2s, ...`` up to ``start_search_m``, through the
        guard) until the sections are apart; back to where it was when they never are. Returns the last frames
        read (None: a stop cause ended the campaign)."""
        cc = self.cfg.campaign
        origin = dev.robot.pose()
        normal = origin[:3, :3] @ self.cfg.probe.initial_calibration.ee_T_probe()[:3, 2]
        n = round(cc.start_search_m / cc.start_search_step_m)
        for k in range(1, n + 1):
            for sign in (1.0, -1.0):
                target = origin.copy()
                target[:3, 3] += sign * k * cc.start_search_step_m * normal
                if not self._move(dev, target, f"searching for both wire sections {where}"):
                    return None
                found = self._start_frames(dev, where)
                if found is None:
                    return None
                if self._separate(found):
                    log.info("both wire sections apart %+.1f mm along the probe's normal from the start pose",
                             sign * k * cc.start_search_step_m * 1e3)
                    return found
        return found if self._move(dev, origin, "back to the start pose after the search") else None

    def _move(self, dev: Devices, target: np.ndarray, what: str) -> bool:
        """``move_to`` (through the guard; the arm stopped at its end); False, the campaign stopped, on a stop
        cause."""
        try:
            move_to(dev, target)
        except (Exception, KeyboardInterrupt) as exc:
            self.outcome, self.message = reason_of(exc)
            self.message = f"{what}: {self.message}"
            return False
        return True

    # -- the poses --------------------------------------------------------------------------------------
    def run_poses(
        self, dev: Devices, start: np.ndarray, servo: ServoConfig, estimators: list[LineEstimator], model: ServoModel
    ) -> None:
        """Servo, check and journal each pose still to do, until done or a stop cause."""
        for pose in self.todo:
            res, check = self.servo_and_check(dev, pose, start, servo, estimators, model)
            if not self.record(dev, pose, res, check, model):
                break

    def servo_and_check(
        self,
        dev: Devices,
        pose: PlannedPose,
        start: np.ndarray,
        servo: ServoConfig,
        estimators: list[LineEstimator],
        model: ServoModel,
    ) -> tuple[ServoResult, CrossingCheck | None]:
        """One pose's servo task, then (converged) its crossing check; a failed check makes the result a
        ``sample_rejected`` failure, a stop cause during the check ends it with that cause. A pose out of the
        envelope's reach (``out_of_reach``) is not servoed."""
        far = self.out_of_reach(pose, start, model)
        if far is not None:
            return _not_servoed(far), None
        res = self.servo_pose(dev, pose, start, servo, estimators, model)
        self.tracked = res.features
        cc = self.cfg.campaign.crossing_check
        if not (res.converged and res.held_pixel_rc is not None and cc.enabled):
            return res, None
        t0 = dev.clock.now()
        try:
            check = self.checker.check(dev, model.calibration, estimators, res, servo)
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            outcome, msg = reason_of(exc)
            if outcome is Outcome.EXCEPTION:
                log.debug("crossing check exception", exc_info=True)
            self.tracked = None
            res = replace(res, reason=outcome, message=f"crossing check: {msg}", converged=False,
                          config_key=getattr(exc, "config_key", None))  # fmt: skip
            return res, None
        finally:
            self.check_time_s += dev.clock.now() - t0
        self.tracked = res.features  # the check ends where the task left the sections (or on the crossing)
        if not check.ok:
            res = replace(res, reason=Outcome.SAMPLE_REJECTED, message=check.message, converged=False)
        return res, check

    def out_of_reach(self, pose: PlannedPose, start: np.ndarray, model: ServoModel) -> str | None:
        """Why the pose is not to be servoed, or None: with the crossing where the last sample puts it (through
        the servo's calibration, once it is a solved one), the pose's target pixel and orientation put the probe
        origin the envelope checks farther than ``REACH_FRACTION`` of ``safety.max_workspace_radius_m`` from the
        campaign's start. Servoing it would end the campaign at the envelope (exit 5); skipped, it is one failed
        pose."""
        radius = self.cfg.safety.max_workspace_radius_m
        if radius is None or not self.samples or model.n_samples == 0:
            return None  # on the configured (rough) calibration the prediction is off by up to 25 mm
        cal, center = model.calibration, np.asarray(self.cfg.probe.center_rc())
        last = self.samples[-1]
        px = np.array([[last["pixel"]["row"], last["pixel"]["col"]]])
        crossing = reconstruct_points(cal, np.asarray(last["base_T_ee"]), px, center)[0]
        ee_T_probe = cal.ee_T_probe()
        R = start[:3, :3] @ ee_T_probe[:3, :3] @ geo.rotation_from_theta_u(np.deg2rad(pose.theta_u_deg)).T
        xy = cal.pixels_to_probe(pose.target_px[None, :], center)[0]
        base_T_ee = geo.make_T(R, crossing - R @ np.array([xy[0], xy[1], 0.0])) @ geo.inv(ee_T_probe)
        envelope = self.cfg.probe.initial_calibration.ee_T_probe()
        d = float(np.linalg.norm((base_T_ee @ envelope)[:3, 3] - (start @ envelope)[:3, 3]))
        if d <= REACH_FRACTION * radius:
            return None
        return (
            f"out of reach: at its target (row {pose.target_px[0]:.0f}, col {pose.target_px[1]:.0f}) and tilt the "
            f"probe would be {d * 1e3:.0f} mm from the campaign's start, over {REACH_FRACTION:.0%} of "
            f"safety.max_workspace_radius_m ({radius * 1e3:.0f} mm); not servoed (start with the crossing nearer "
            "the middle of the image to reach every pose)"
        )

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
                features=self.tracked,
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
        self,
        dev: Devices,
        pose: PlannedPose,
        res: ServoResult,
        check: CrossingCheck | None,
        model: ServoModel,
        redo_of: int | None = None,
    ) -> bool:
        """Journal a pose's sample (a validation pose's in ``holdout.jsonl``; a solve pose's refines the servo
        model) or its failure; False when the campaign ends."""
        sample = None
        try:
            if res.converged and res.held_pixel_rc is not None:
                sample = sample_record(pose, res, dev.clock.now(), model.n_samples, check, redo_of)
                if pose.holdout:
                    self.journals["holdout"].append(sample)
                    self.holdout.append(sample)
                else:
                    self.journals["samples"].append(sample)
                    self.samples.append(sample)
                    if redo_of is None:
                        self._refine(model)
                self.bar.show(
                    f"pose {pose.index + 1}/{len(self.poses)}: converged in {res.time_to_converge_s:.2f} s, "
                    f"error {res.final_error_px:.2f} px"
                )
            else:
                rec = failure_record(pose, res, dev.clock.now(), check, redo_of)
                self.journals["failures"].append(rec)
                self.failure_records.append(rec)
                self.failures += redo_of is None
                log.warning("pose %d failed: %s", pose.index, res.message)
        except JournalError as exc:
            dev.robot.stop()
            self.outcome, self.message = reason_of(exc)
            return False
        self.observer.campaign("pose_done", {
            "pose_index": pose.index, "outcome": "sample" if sample is not None else "failed", "holdout": pose.holdout,
            "time_s": res.time_to_converge_s, "reason": res.reason, "message": res.message, "sample": sample,
        })  # fmt: skip
        if res.converged:
            return True
        if not res.reason.recoverable:
            self.outcome, self.message = res.reason, self._stop_message(pose, res)
            return False
        c = self.cfg.campaign
        if redo_of is None and (c.on_failure == "abort" or self.failures > c.max_failures):
            why = "campaign.on_failure is abort" if c.on_failure == "abort" else (
                f"{self.failures} poses failed, campaign.max_failures is {c.max_failures}"
            )
            self.outcome = Outcome.CAMPAIGN_FAILED
            self.message = f"pose {pose.index}: {res.message}; aborting ({why}; each failure's reason: {FAILURES})"
            return False
        return True

    def _stop_message(self, pose: PlannedPose, res: ServoResult) -> str:
        """The campaign's last line for a stop cause during a pose; for the envelope: what to do."""
        msg = f"pose {pose.index}: {res.message}"
        if res.reason is not Outcome.SAFETY:
            return msg
        key = res.config_key or "safety:"
        tilt = float(np.linalg.norm(pose.theta_u_deg))
        msg += (
            f": bringing the crossing to the target (row {pose.target_px[0]:.0f}, col {pose.target_px[1]:.0f}) at "
            f"{tilt:.0f} deg of tilt needed the probe beyond {key}"
        )
        if self.start_px is not None:
            r, c = self.start_px.mean(axis=0).tolist()
            cr, cc = self.cfg.probe.center_rc()
            far = math.hypot(r - cr, c - cc)
            msg += f"; at the start the crossing was imaged at (row {r:.0f}, col {c:.0f}), {far:.0f} px from the centre"
        return msg + (
            f": start with the crossing near the middle of the image and close to the image plane, or (if the "
            f"workspace is clear) raise {key}; {len(self.samples)} samples are kept, 'usrobot resume' goes on"
        )

    def _refine(self, model: ServoModel) -> None:
        entry = model.update(self.cfg, self.samples)
        if entry is not None:
            rms = entry.get("rms_residual_mm") if entry["used"] else None
            self.observer.campaign("model", {"n_samples": model.n_samples, "rms_residual_mm": rms, "solve": entry,
                                             "calibration": model.calibration.model_dump()})  # fmt: skip

    # -- after the poses --------------------------------------------------------------------------------
    def finish(
        self,
        dev: Devices,
        start: np.ndarray,
        timing: dict[str, Any],
        servo: ServoConfig,
        estimators: list[LineEstimator],
        model: ServoModel,
    ) -> None:
        """Solve (outliers re-servoed once, then dropped), verify, validate, report, write
        ``campaign_summary.json``; a stop cause ends the campaign; a calibration not trusted ends it as failed."""
        try:
            t0 = dev.clock.now()
            cs = self.solve_acting_on_outliers(dev, start, servo, estimators, model)
            if cs is None:
                return  # a stop cause while re-servoing (self.outcome says which)
            timing["outlier_reservo_time_s"] = dev.clock.now() - t0
            timing["crossing_check_time_s"] = self.check_time_s
            extras, self.text, untrusted = self.write_results(dev, cs, start, timing)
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
        if untrusted is not None:
            self.outcome = Outcome.CAMPAIGN_FAILED
            self.message = (
                f"calibration not trusted: {untrusted} (calibration.json and report.html are written, "
                '"trusted": false)'
            )

    def solve_acting_on_outliers(
        self, dev: Devices, start: np.ndarray, servo: ServoConfig, estimators: list[LineEstimator], model: ServoModel
    ) -> CampaignSolve | None:
        """Solve; each sample the solve flags (``CampaignSolve.suspects``, at most a quarter of them) is re-servoed
        once, its new sample replacing it; then solved again, the outliers still flagged dropped (``solve_campaign``).
        None when a stop cause ended the campaign during a re-servo."""
        cs = solve_campaign(self.samples, self.cfg)
        active = active_samples(self.samples)
        redone = {int(r["redo_of"]) for r in (*self.samples, *self.failure_records) if r.get("redo_of") is not None}
        flagged = [s for s in cs.suspects if s.get("redo_of") is None and int(s["pose_index"]) not in redone]
        by_index = {p.index: p for p in self.poses}
        for s in flagged[: max(1, len(active) // 4)]:
            orig = by_index[int(s["pose_index"])]
            n_redo = sum(r.get("redo_of") is not None for r in (*self.samples, *self.failure_records))
            again = PlannedPose(len(self.poses) + n_redo, orig.target_px, orig.theta_u_deg)
            log.warning("pose %d: its sample is an outlier of the solve; re-servoing it as pose %d", orig.index,
                        again.index)  # fmt: skip
            res, check = self.servo_and_check(dev, again, start, servo, estimators, model)
            if not self.record(dev, again, res, check, model, redo_of=orig.index):
                return None
        return solve_campaign(self.samples, self.cfg) if flagged else cs

    def write_results(
        self, dev: Devices, cs: CampaignSolve, start: np.ndarray, timing: dict[str, Any]
    ) -> tuple[dict[str, Any], str, str | None]:
        """``calibration.json`` (trusted or not, accuracy), verification, validation sweep, report: the summary
        figures, the result lines, and why the calibration is not trusted (None: trusted)."""
        from usrobot.report import write_report
        from usrobot.validation import run_validation_sweep, run_verification, straightness_record

        cfg, out, result = self.cfg, self.out, cs.result
        actions = reservo_actions(self.samples, self.failure_records)
        calib_json, untrusted = calibration_json(cs, cfg, self.holdout, actions)
        calib_json["probe"] = probe_record(cfg.probe)  # image centre and imaging settings, for the exports
        truth = dev.context.truth
        extras: dict[str, Any] = {"n_samples": result.n_samples, **timing}
        if truth is not None:
            extras["truth"] = truth.calibration.model_dump()
            extras["error_vs_truth"] = calibration_error(result.calibration, truth.calibration)
            calib_json["error_vs_truth"] = extras["error_vs_truth"]
        (out / "calibration.json").write_text(json.dumps(calib_json, indent=2) + "\n")
        extras["calibration"] = {k: calib_json[k] for k in ("trusted", "trust_reason", "accuracy", "outlier_actions")}
        extras["crossing_check"] = crossing_summary(cfg, [*self.samples, *self.holdout], self.failure_records)
        verification = None
        if cfg.campaign.verification.enabled:
            verification = run_verification(cfg, dev, out, start, result.calibration, self.observer)
            extras["verification"] = verification
        validation = None
        if cfg.campaign.validation.enabled:
            validation = run_validation_sweep(cfg, dev, out, start, result.calibration, self.observer)
            extras["validation"] = {k: v for k, v in validation.items() if not k.startswith("_")}
            calib_json["straightness"] = straightness_record(validation)
            _replace_text(out / "calibration.json", json.dumps(calib_json, indent=2) + "\n")
        records = [*self.samples, *self.holdout, *self.failure_records]
        write_report(out, cfg, result, cs.used, verification, validation, extras, records)
        text = result_text(result, extras)
        if untrusted is not None:  # no PLUS / Slicer file carries a calibration the campaign does not trust
            return extras, text + "\nexport skipped: the calibration is not trusted", untrusted
        t0 = time.monotonic()
        try:
            exported = export_calibration(out)  # PLUS device set and Slicer transforms, from calibration.json
        except ConfigError as exc:
            raise JournalError(f"export: {exc}") from None
        extras["export"] = [str(p.relative_to(out)) for p in exported]
        extras["export_wall_time_s"] = time.monotonic() - t0
        return extras, text + "\nexported: " + ", ".join(extras["export"]), untrusted


def _not_servoed(message: str) -> ServoResult:
    """The result of a pose skipped before any motion."""
    return ServoResult(Outcome.NOT_CONVERGED, message, False, None, math.inf, math.inf, 0, 0, 0, np.zeros(0),
                       None, None)  # fmt: skip


def crossing_summary(
    cfg: RunConfig, samples: list[dict[str, Any]], failures: list[dict[str, Any]]
) -> dict[str, Any] | None:
    """The crossing checks of a campaign in figures (None when disabled or none ran)."""
    checks = [s["crossing_check"] for s in samples if "crossing_check" in s]
    rejected = [f for f in failures if f.get("reason") == Outcome.SAMPLE_REJECTED]
    if not cfg.campaign.crossing_check.enabled or not (checks or rejected):
        return None
    offsets = np.abs([c["plane_offset_mm"] for c in checks]) * 1e3 if checks else np.array([math.nan])
    times = [c["time_s"] for c in checks] + [f["crossing_check"]["time_s"] for f in rejected if "crossing_check" in f]
    return {
        "converged": len(checks) + len(rejected),
        "verified": len(checks),
        "rejected": len(rejected),
        "corrected": cfg.campaign.crossing_check.correct,
        "plane_offset_um_median": float(np.median(offsets)),
        "plane_offset_um_max": float(np.max(offsets)),
        "robot_time_s": float(sum(times)),
        "robot_time_s_per_pose": float(np.mean(times)) if times else math.nan,
    }


def _finish_failure(exc: BaseException, n_samples: int) -> tuple[Outcome, str]:
    """Outcome and message when solving, verification or the validation sweep could not finish."""
    if isinstance(exc, CalibrationError):
        return Outcome.CAMPAIGN_FAILED, f"no calibration from {n_samples} samples: {exc}"
    if reason_of(exc)[0] is Outcome.EXCEPTION:
        log.debug("campaign finish exception", exc_info=True)
    return reason_of(exc)


def _replace_text(path: Path, text: str) -> None:
    """Write ``path`` anew without ever leaving it half-written (beside it, then renamed over it)."""
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    tmp.replace(path)
