"""The campaign's per-pose stage: servo, crossing check, record.

Each sample is journaled and fsync'ed as its pose ends, and the servo model refined on the samples so far."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from usrobot import geometry as geo
from usrobot.calibration import reconstruct_points
from usrobot.campaign.context import CampaignContext, CampaignFailed, CampaignStop
from usrobot.campaign.crossing import CrossingCheck
from usrobot.campaign.plan import PlannedPose
from usrobot.campaign.state import FAILURES, failure_record, sample_record
from usrobot.journal import JournalError
from usrobot.outcome import Outcome, reason_of
from usrobot.servo.delay import same_model
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask
from usrobot.servo.telemetry import Telemetry
from usrobot.spatial import SpatialCalibration

log = logging.getLogger(__name__)

#: A pose whose servoed end would put the probe origin farther than this fraction of the envelope's sphere from
#: the start is not servoed: the servo's path to it may overshoot the end, and the envelope would end the
#: campaign there.
REACH_FRACTION = 0.95


@dataclass
class PoseAttempt:
    """One pose's way through the stage.

    The pose (``redo_of``: the pose it re-servoes), the servo task's result (made a failure by a failed check) and
    its crossing check."""

    pose: PlannedPose
    redo_of: int | None = None
    res: ServoResult | None = None
    check: CrossingCheck | None = None

    @property
    def result(self) -> ServoResult:
        assert self.res is not None, "the pose was not servoed yet"
        return self.res


class PoseStage:
    """Servo, check and record the poses of a campaign, one ``run`` each."""

    def __init__(self, ctx: CampaignContext) -> None:
        self.ctx = ctx

    def run(self, pose: PlannedPose, redo_of: int | None = None) -> None:
        """One pose: servoed (unless out of reach), checked, journaled.

        Raises ``CampaignStop`` when the campaign ends there."""
        attempt = PoseAttempt(pose, redo_of)
        far = self.out_of_reach(pose)
        if far is not None:
            attempt.res = _not_servoed(far)
        else:
            attempt.res = self.servo(pose)  # the tracker left where the task ends
            self.check(attempt)
        self.record(attempt)

    def refine(self) -> None:
        """The servo model solved again on the samples so far (when due), the observer told."""
        ctx, model = self.ctx, self.ctx.model
        before = model.calibration
        entry = model.update(ctx.cfg, ctx.samples)
        if entry is not None and not same_model(_servo_model(before), _servo_model(model.calibration)):
            n = ctx.checker.relearn(ctx.estimators, model.calibration)
            log.info("servo model replaced: the wire estimates learnt again from %d checks' chords", n)
        if entry is not None:
            rms = entry.get("rms_residual_mm") if entry["used"] else None
            ctx.observer.campaign("model", {"n_samples": model.n_samples, "rms_residual_mm": rms, "solve": entry,
                                            "calibration": model.calibration.model_dump()})  # fmt: skip

    # -- servo --------------------------------------------------------------------------------------------
    def out_of_reach(self, pose: PlannedPose) -> str | None:
        """Why the pose is not to be servoed, or None.

        With the crossing where the last sample puts it (through the servo's calibration, once it is a solved
        one), the pose's target pixel and orientation put the probe origin the envelope checks farther than
        ``REACH_FRACTION`` of ``safety.max_workspace_radius_m`` from the campaign's start. Servoing it would end
        the campaign at the envelope (exit 5); skipped, it is one failed pose."""
        ctx, model, start = self.ctx, self.ctx.model, self.ctx.start_pose
        radius = ctx.cfg.safety.max_workspace_radius_m
        if radius is None or not ctx.samples or model.n_samples == 0:
            return None  # on the configured (rough) calibration the prediction is off by up to 25 mm
        cal, center = model.calibration, np.asarray(ctx.cfg.probe.center_rc())
        last = ctx.samples[-1]
        px = np.array([[last["pixel"]["row"], last["pixel"]["col"]]])
        crossing = reconstruct_points(cal, np.asarray(last["base_T_ee"]), px, center)[0]
        ee_T_probe = cal.ee_T_probe()
        R = start[:3, :3] @ ee_T_probe[:3, :3] @ geo.rotation_from_theta_u(np.deg2rad(pose.theta_u_deg)).T
        xy = cal.pixels_to_probe(pose.target_px[None, :], center)[0]
        base_T_ee = geo.make_T(R, crossing - R @ np.array([xy[0], xy[1], 0.0])) @ geo.inv(ee_T_probe)
        envelope = ctx.cfg.probe.initial_calibration.ee_T_probe()
        d = float(np.linalg.norm((base_T_ee @ envelope)[:3, 3] - (start @ envelope)[:3, 3]))
        if d <= REACH_FRACTION * radius:
            return None
        return (
            f"out of reach: at its target (row {pose.target_px[0]:.0f}, col {pose.target_px[1]:.0f}) and tilt the "
            f"probe would be {d * 1e3:.0f} mm from the campaign's start, over {REACH_FRACTION:.0%} of "
            f"safety.max_workspace_radius_m ({radius * 1e3:.0f} mm); not servoed (start with the crossing nearer "
            "the middle of the image to reach every pose)"
        )

    def servo(self, pose: PlannedPose) -> ServoResult:
        """One pose's servo task (its telemetry in ``poses/NNN_telemetry.csv``)."""
        ctx = self.ctx
        ctx.bar.show(
            f"pose {pose.index + 1}/{len(ctx.poses)}: servo to ({pose.target_px[0]:.0f}, "
            f"{pose.target_px[1]:.0f}) px, theta-u {np.round(pose.theta_u_deg, 1).tolist()} deg"
        )
        tel = Telemetry(ctx.out / "poses" / f"{pose.index:03d}_telemetry.csv")
        try:
            task = ServoTask.from_config(
                ctx.cfg,
                ctx.devices,
                servo=ctx.servo,
                calibration=ctx.model.calibration,
                target_px=pose.target_px,
                theta_u_deg=pose.theta_u_deg,
                reference_base_R_ee=ctx.start_pose[:3, :3],
                estimators=ctx.estimators,
                telemetry=tel,
                hold_frames=ctx.cfg.campaign.hold_frames,
                observer=ctx.observer,
                tracker=ctx.tracker,
                mismatch=ctx.mismatch,
                info={
                    "kind": "pose",
                    "pose_index": pose.index,
                    "n_poses": len(ctx.poses),
                    "servo_model": ctx.model.n_samples,
                },
            )
            return task.run()
        finally:
            tel.close()

    def check(self, attempt: PoseAttempt) -> None:
        """The converged pose's crossing check.

        A failed check makes the result a ``sample_rejected`` failure; a stop cause during the check ends it with
        that cause."""
        ctx, res = self.ctx, attempt.result
        dev = ctx.devices
        if not (res.converged and res.held_pixel_rc is not None and ctx.cfg.campaign.crossing_check.enabled):
            return
        t0 = dev.clock.now()
        try:
            check = ctx.checker.check(dev, ctx.model.calibration, ctx.estimators, res, ctx.servo)
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            outcome, msg = reason_of(exc)
            if outcome is Outcome.EXCEPTION:
                log.debug("crossing check exception", exc_info=True)
            ctx.tracker.reset()
            attempt.res = replace(res, reason=outcome, message=f"crossing check: {msg}", converged=False,
                                  config_key=getattr(exc, "config_key", None))  # fmt: skip
            return
        finally:
            ctx.check_time_s += dev.clock.now() - t0
        # the check ends where the task left the sections (or on the crossing): the tracker is still right
        attempt.check = check
        if not check.ok:
            attempt.res = replace(res, reason=Outcome.SAMPLE_REJECTED, message=check.message, converged=False)

    # -- record -------------------------------------------------------------------------------------------
    def record(self, attempt: PoseAttempt) -> None:
        """Journal a pose's sample or its failure; raises ``CampaignStop`` when the campaign ends.

        A validation pose's sample goes to ``holdout.jsonl``; a solve pose's refines the servo model."""
        ctx, pose, res = self.ctx, attempt.pose, attempt.result
        try:
            sample = self._journal(attempt)
        except JournalError as exc:
            ctx.devices.robot.stop()
            raise CampaignStop.caused_by(exc) from None
        ctx.observer.campaign("pose_done", {
            "pose_index": pose.index, "outcome": "sample" if sample is not None else "failed", "holdout": pose.holdout,
            "time_s": res.time_to_converge_s, "reason": res.reason, "message": res.message, "sample": sample,
        })  # fmt: skip
        if res.converged:
            return
        if not res.reason.recoverable:
            raise CampaignStop(res.reason, self._stop_message(pose, res))
        c = ctx.cfg.campaign
        if attempt.redo_of is None and (c.on_failure == "abort" or ctx.failures > c.max_failures):
            why = "campaign.on_failure is abort" if c.on_failure == "abort" else (
                f"{ctx.failures} poses failed, campaign.max_failures is {c.max_failures}"
            )
            why += f"; each failure's reason: {FAILURES}"
            raise CampaignFailed(f"pose {pose.index}: {res.message}; aborting ({why})")

    def _journal(self, attempt: PoseAttempt) -> dict | None:
        """The pose's sample journaled (returned), or its failure (None)."""
        ctx, pose, res, redo_of = self.ctx, attempt.pose, attempt.result, attempt.redo_of
        now = ctx.devices.clock.now()
        if not (res.converged and res.held_pixel_rc is not None):
            rec = failure_record(pose, res, now, attempt.check, redo_of)
            ctx.journals["failures"].append(rec)
            ctx.failure_records.append(rec)
            ctx.failures += redo_of is None
            log.warning("pose %d failed: %s", pose.index, res.message)
            return None
        sample = sample_record(pose, res, now, ctx.model.n_samples, attempt.check, redo_of)
        if pose.holdout:
            ctx.journals["holdout"].append(sample)
            ctx.holdout.append(sample)
        else:
            ctx.journals["samples"].append(sample)
            ctx.samples.append(sample)
            if redo_of is None:
                self.refine()
        ctx.bar.show(
            f"pose {pose.index + 1}/{len(ctx.poses)}: converged in {res.time_to_converge_s:.2f} s, "
            f"error {res.final_error_px:.2f} px"
        )
        return sample

    def _stop_message(self, pose: PlannedPose, res: ServoResult) -> str:
        """The campaign's last line for a stop cause during a pose; for the envelope: what to do."""
        ctx = self.ctx
        msg = f"pose {pose.index}: {res.message}"
        if res.reason is not Outcome.SAFETY:
            return msg
        key = res.config_key or "safety:"
        tilt = float(np.linalg.norm(pose.theta_u_deg))
        msg += (
            f": bringing the crossing to the target (row {pose.target_px[0]:.0f}, col {pose.target_px[1]:.0f}) at "
            f"{tilt:.0f} deg of tilt needed the probe beyond {key}"
        )
        if ctx.start_px is not None:
            r, c = ctx.start_px.mean(axis=0).tolist()
            cr, cc = ctx.cfg.probe.center_rc()
            far = math.hypot(r - cr, c - cc)
            msg += f"; at the start the crossing was imaged at (row {r:.0f}, col {c:.0f}), {far:.0f} px from the centre"
        return msg + (
            f": start with the crossing near the middle of the image and close to the image plane, or (if the "
            f"workspace is clear) raise {key}; {len(ctx.samples)} samples are kept, 'usrobot resume' goes on"
        )


def _not_servoed(message: str) -> ServoResult:
    """The result of a pose skipped before any motion."""
    return ServoResult(Outcome.NOT_CONVERGED, message, False, None, math.inf, math.inf, 0, 0, 0, np.zeros(0),
                       None, None)  # fmt: skip


def _servo_model(calibration: SpatialCalibration) -> tuple[np.ndarray, np.ndarray]:
    """A calibration as the servo uses it: pixel scales and ee_T_probe (``same_model``)."""
    return np.asarray(calibration.scales, dtype=float), calibration.ee_T_probe()
