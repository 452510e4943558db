"""One visual-servo task, one iteration per frame, in steps.

The steps: acquire -> measure -> command -> statistics -> convergence / hold.

Works with any ``ImageSource`` and the safety guard around any ``Robot`` (``Devices``). Every way out
(convergence, timeout, lost features, robot fault, safety violation, exception, Ctrl-C) goes through
``robot.stop()``; how it ended is an ``Outcome`` (``usrobot.outcome.reason_of`` for the exceptions).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from usrobot import geometry as geo
from usrobot.config import SafetyConfig, ServoConfig
from usrobot.frames import FrameReader
from usrobot.interfaces import Frame, UsrobotError
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.servo.control import ServoOutput, make_schedule
from usrobot.servo.delay import PredictionMismatch, late_image, loop_delay_s, max_gain
from usrobot.servo.estimator import LineEstimator, points_to_base
from usrobot.servo.identity import MIN_LINE_UPDATES, SectionIdentity, wire_labels
from usrobot.servo.interaction import choose_rank, interaction_matrix
from usrobot.servo.result import ConvergenceHold, IterationStats, ServoResult
from usrobot.servo.telemetry import INDEX, Telemetry
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import PointsResult, SectionTracker
from usrobot.vision.params import VisionParams
from usrobot.vision.tracking import SectionPrediction, separation_direction

if TYPE_CHECKING:
    from usrobot.config import RunConfig
    from usrobot.runtime import Devices

log = logging.getLogger(__name__)

#: The wire estimators learn only from frames whose sections are at least this far apart (px): closer, which
#: section is which is uncertain.
ESTIMATE_MIN_SEP_PX = 8.0
#: One section found where the two were within this many rank-3 thresholds last frame: they joined (P1 = P2).
JOINED_THRESHOLDS = 2.0


class FeaturesLost(UsrobotError):
    """The wire sections were not found for more than ``servo.max_lost_frames`` frames."""

    outcome = Outcome.FEATURES_LOST


class NumericalFailure(UsrobotError):
    """The wire estimate or the interaction matrix failed numerically: the task gives up (its pose fails)."""

    outcome = Outcome.NOT_CONVERGED
    prefix = "numerical failure: "


@dataclass(frozen=True)
class TaskSetup:
    """What one servo task is: the configured law and limits, the calibration it servos with, and its goal.

    ``reference_base_R_ee``: the flange orientation the desired rotation is relative to (default: the one at
    the start of the task); ``hold_frames``: frames held after convergence, averaged into the task's sample;
    ``info``: what the observer is told the task is (``kind``, ``pose_index``, ``n_poses``, ``servo_model``).
    """

    servo: ServoConfig
    safety: SafetyConfig
    vision: VisionParams
    calibration: SpatialCalibration
    image_center_rc: tuple[float, float]
    target_px: np.ndarray
    theta_u_deg: np.ndarray
    reference_base_R_ee: np.ndarray | None = None
    hold_frames: int = 0
    info: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class Goal:
    """Where the task servos to, fixed at its start: the desired probe orientation (sec. V.B) and points."""

    desired_R: np.ndarray  #: base_R_probe the orientation task drives to
    desired_m: np.ndarray  #: (2, 2) desired (x, y) of P1 = P2 in the probe frame


@dataclass
class Measurement:
    """One frame's features and pose, as the command and convergence steps use them."""

    res: PointsResult
    state: str  #: "separated", "fused" or "joined"
    pts_px: np.ndarray  #: (2, 2) P1, P2 (row, col), labels checked by the identity tracker
    pts_m: np.ndarray  #: (2, 2) the same in the probe frame (m), through the task's calibration
    base_T_ee: np.ndarray
    u_probe: np.ndarray  #: (2, 3) estimated wire directions in the probe frame
    tu: np.ndarray  #: theta-u of desired_R^T base_R_probe (rad)
    rank: int
    d: np.ndarray  #: (2, 2) pts_px - target_px
    err_px: float  #: max over P1, P2 of |d|
    sep_px: float  #: |P1 - P2|
    L: np.ndarray | None = None  #: (4, 6) eq. (3) interaction matrix of the frame, once the command is computed


@dataclass
class LoopState:
    """What the task carries from frame to frame."""

    t_start: float
    last_pts: np.ndarray | None = None
    #: what the last command makes of the points in this frame (eq. (3)), for the extractor; None after a stop
    prediction: SectionPrediction | None = None
    err_px: float = math.inf
    tu_deg: float = math.inf
    outcome: Outcome | None = None
    message: str = ""
    fault_seen: float | None = None
    config_key: str | None = None  #: of the limit the stop cause broke (``ServoResult.config_key``)
    content_s: float = 0.0  #: the content time of the frame being served (``Frame.timestamp_s``)


def make_estimators(cfg: ServoConfig) -> list[LineEstimator]:
    """The two wire estimators with the config's initial values (sec. III-C)."""
    e = cfg.estimator
    return [LineEstimator(np.array(t), e.f0, e.forgetting) for t in (e.theta0_wire1, e.theta0_wire2)]


def task_info(setup: TaskSetup) -> dict[str, Any]:
    """What the observer is told a task is when it starts (``TaskSetup.info`` over the defaults, the goal)."""
    return {
        "kind": "servo",
        "pose_index": None,
        "n_poses": None,
        "servo_model": None,
        **setup.info,
        "target_px": np.asarray(setup.target_px, dtype=float).tolist(),
        "theta_u_deg": np.asarray(setup.theta_u_deg, dtype=float).tolist(),
    }


_SETUP_KEYS = {f.name for f in fields(TaskSetup)}
_TASK_KEYS = {"estimators", "tracker", "identity", "telemetry", "observer", "mismatch"}


class ServoTask:
    """One visual-servo task: bring both wire sections onto ``target_px`` at orientation ``theta_u_deg``.

    ``estimators`` may be carried over from a previous task (the wires do not move), and ``tracker`` (the
    sections where a previous task or the campaign's start check left them, the arm not moved since: without
    it a single blob at the start is one section, not two fused ones, and is not servoed on; the task leaves
    it where it ends, at rest). ``observer`` sees every iteration after its command is sent
    (``usrobot.observer``).
    """

    def __init__(
        self,
        devices: Devices,
        setup: TaskSetup,
        *,
        estimators: list[LineEstimator] | None = None,
        tracker: SectionTracker | None = None,
        identity: SectionIdentity | None = None,
        telemetry: Telemetry | None = None,
        observer: Observer = NULL_OBSERVER,
        mismatch: PredictionMismatch | None = None,
    ) -> None:
        self.devices = devices
        self.robot, self.source = devices.robot, devices.source
        self.clock = devices.clock
        self.truth = devices.context.truth
        self.setup = setup
        self.cfg = setup.servo
        self.calibration = setup.calibration
        self.center = np.asarray(setup.image_center_rc, dtype=float)
        self.target_px = np.asarray(setup.target_px, dtype=float)
        self.theta_u = np.deg2rad(np.asarray(setup.theta_u_deg))
        self.estimators = estimators if estimators is not None else make_estimators(self.cfg)
        #: the sections' tracking state: the last frame that held both, in the task's labels (kept through lost
        #: and joined frames). Only with it is one blob two fused sections (the extractor decides that)
        self.tracker = tracker if tracker is not None else SectionTracker(setup.vision)
        self.identity = identity if identity is not None else SectionIdentity(
            min_dwell_frames=self.cfg.identity_dwell_frames
        )
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.observer = observer
        self.period = self.source.frame_period_s
        self.ee_T_probe = self.calibration.ee_T_probe()
        self.scales = self.calibration.scales  #: (Sx, Sy) m/px, once: the identity tracker and the observer use it
        self._W_inv = np.linalg.inv(geo.twist_transform(self.ee_T_probe))
        offset = float(getattr(devices, "time_offset_s", 0.0))
        #: the Smith predictor of a late image (servo/delay.py); None: the images are taken as on time
        self.late = late_image(offset, self.period, self.cfg, mismatch, (self.scales, self.ee_T_probe))
        #: the delay the gains are kept stable for (a late image's: as its mismatch is measured), the cap it gives
        late = self.late
        self.delay_s = late.delay_s if late is not None else loop_delay_s(
            offset, self.period, self.cfg, False, known=getattr(devices, "time_offset_known", offset != 0.0))
        self.max_gain = late.max_gain if late is not None else max_gain(self.delay_s)
        self.schedule = make_schedule(
            self.cfg, self.ee_T_probe, setup.safety.max_linear_m_s, math.radians(setup.safety.max_angular_deg_s),
            self.max_gain,
        )
        self._new_run_state()

    def _new_run_state(self) -> None:
        self.stats = IterationStats(self.period)
        self._dropped0 = self.source.dropped_frames  # the source counts over its life; a task reports its own
        #: its ``lost``: frames in a row without an image or without both sections
        self.frames = FrameReader(self.devices, self.cfg.max_lost_frames, reset_on_frame=False)
        c = self.cfg.convergence
        self.hold = ConvergenceHold(
            c.tolerance_px, c.theta_u_tolerance_deg, c.hold_frames, self.setup.hold_frames, c.frame_tolerance_px
        )

    @classmethod
    def from_config(cls, cfg: RunConfig, devices: Devices, **overrides: Any) -> ServoTask:
        """The config's task on opened devices.

        ``overrides``: any ``TaskSetup`` field (``servo``, ``target_px``, ``calibration``, ...; target and
        orientation default to those of the ``servo`` used) and the keyword arguments of ``ServoTask``
        (``estimators``, ``tracker``, ``identity``, ``telemetry``, ``observer``)."""
        unknown = set(overrides) - _SETUP_KEYS - _TASK_KEYS
        if unknown:
            raise TypeError(f"ServoTask.from_config: unknown overrides {sorted(unknown)}")
        servo = overrides.get("servo", cfg.servo)
        setup = {
            "servo": servo,
            "safety": cfg.safety,
            "vision": cfg.vision,
            "calibration": cfg.probe.initial_calibration,
            "image_center_rc": cfg.probe.center_rc(),
            "target_px": servo.target_px.as_array(),
            "theta_u_deg": servo.theta_u_deg,
        }
        setup.update({k: v for k, v in overrides.items() if k in _SETUP_KEYS and v is not None})
        task = {k: v for k, v in overrides.items() if k in _TASK_KEYS}
        return cls(devices, TaskSetup(**setup), **task)

    # ------------------------------------------------------------------------------------------------
    def run(self) -> ServoResult:
        """Run until converged (and held), or until a stop cause; the robot is stopped on every exit."""
        st = LoopState(t_start=self.clock.now())
        if self.tracker.state is not None:
            st.last_pts = np.asarray(self.tracker.state.points_px, dtype=float)
        self._new_run_state()
        swaps0 = self.identity.swaps
        self.observer.task_started(task_info(self.setup))
        stop_time: float | None = None
        try:
            goal = self.goal(self.robot.pose())
            while st.outcome is None:
                frame = self.acquire(st)
                if frame is not None:
                    self.iterate(st, goal, frame)
                elif self.late is not None:
                    self.late.sent(self.clock.now(), np.zeros(6))  # a lost frame stopped the arm
        except (Exception, KeyboardInterrupt) as exc:
            st.fault_seen = self.clock.now()
            st.outcome, st.message = reason_of(exc)
            st.config_key = getattr(exc, "config_key", None)
            if st.outcome is Outcome.EXCEPTION:
                log.debug("servo loop exception", exc_info=True)
        finally:
            try:
                self.robot.stop()
            finally:
                stop_time = self.clock.now()
        self.tracker.at_rest()  # the arm is stopped: the next task starts with no motion memory
        result = self._result(st, stop_time, swaps0)
        self.observer.task_ended({**result.summary(), "stop_time_s": stop_time})
        return result

    def iterate(self, st: LoopState, goal: Goal, frame: Frame) -> None:
        """One frame: measure, command, statistics, telemetry, observer, convergence."""
        t0 = time.perf_counter()
        self.stats.frame_seen(frame.index)
        res = self.tracker.extract(frame.image, st.prediction)
        st.prediction = None  # a lost frame stops the arm: nothing moves until the next command
        row = self.telemetry.new_row()
        row[INDEX["t_s"]] = frame.timestamp_s - st.t_start
        row[INDEX["frame"]] = frame.index
        row[INDEX["n_found"]] = res.n_found
        st.content_s = frame.timestamp_s
        m = self.measure(st, res, goal)
        if m is None:
            self.observer.frame(frame.image, row, self._features(res, res.points_px, "lost", None))
            return
        # the law acts on the features now (a late frame: predicted), convergence and records on the measured ones
        mc = self.at_command_time(m, goal, frame.timestamp_s) if self.late is not None else m
        out, cmd = self.command(mc, goal, row, st.content_s)
        st.prediction = self.predict(mc, cmd, m.pts_px) if self.cfg.predict_features else None
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.iteration(ms)
        st.tu_deg = math.degrees(float(np.linalg.norm(m.tu)))
        self.stats.path(m.pts_px)
        self._fill_row(row, m, st, out, cmd, ms)
        self.observer.frame(frame.image, row, self._features(res, m.pts_px, m.state, m.u_probe))
        done = self.hold.update(frame.timestamp_s - st.t_start, m.err_px, st.tu_deg, m.pts_px, m.base_T_ee, m.d)
        if done is not None:
            st.outcome, st.message = Outcome.CONVERGED, done

    # -- steps ------------------------------------------------------------------------------------------
    def goal(self, base_T_ee0: np.ndarray) -> Goal:
        """The reference rotated so that the initial orientation error is theta_u (sec. V.B), and the target."""
        ref_R = self.setup.reference_base_R_ee if self.setup.reference_base_R_ee is not None else base_T_ee0[:3, :3]
        R_hat = self.ee_T_probe[:3, :3]
        desired_R = ref_R @ R_hat @ geo.rotation_from_theta_u(self.theta_u).T
        desired_m = np.tile(self.calibration.pixels_to_probe(self.target_px[None, :], self.center), (2, 1))
        return Goal(desired_R, desired_m)

    def acquire(self, st: LoopState) -> Frame | None:
        """The next frame; None for a lost one (the robot is then stopped).

        Ends the task at its timeout; raises ``SwitchReleased``, or ``ImageSourceError`` after more than
        ``max_lost_frames`` lost frames in a row."""
        cfg = self.cfg
        if self.clock.now() - st.t_start > cfg.timeout_s:
            st.outcome, st.message = Outcome.TIMEOUT, f"not converged within {cfg.timeout_s:g} s"
            return None
        self.robot.check_enabled()
        return self.frames.grab()

    def measure(self, st: LoopState, res: PointsResult, goal: Goal) -> Measurement | None:
        """Features and pose of a frame: section labels (identity), the wire estimators, the errors.

        None when the sections are lost (the robot is then stopped); ``FeaturesLost`` after too many such
        frames."""
        cfg = self.cfg
        pts_px = np.asarray(res.points_px, dtype=float)
        state = "fused" if res.fused else "separated"
        if res.n_found == 1:
            # one blob the extractor did not take for two fused sections: without a history of two sections it is
            # one section (the other out of the image or the plane) for all anyone knows: servoing on it makes a
            # false crossing. With one, and the two about to join: full overlap, P1 = P2 (the lone point is in
            # either row); else the other section was lost
            if not self.tracker.tracking:
                return self._lost(st, res, single=True)
            assert st.last_pts is not None
            if float(np.hypot(*(st.last_pts[0] - st.last_pts[1]))) > JOINED_THRESHOLDS * cfg.rank3_threshold_px:
                return self._lost(st, res)
            pts_px, state = np.tile(np.nanmean(pts_px, axis=0), (2, 1)), "joined"
        elif res.n_found < 2:
            return self._lost(st, res)
        self.frames.lost = 0
        base_T_ee = self.frames.pose()  # when the frame was imaged
        base_T_probe = base_T_ee @ self.ee_T_probe
        swaps = self.identity.swaps
        pts_m = self.calibration.pixels_to_probe(pts_px, self.center)
        lines = self._lines_verdict(pts_m, base_T_probe) if state != "joined" else None
        pts_px = self.identity.order(pts_px, fused=state != "separated", lines=lines)
        swapped = (self.identity.swaps - swaps) % 2 == 1
        if swapped:
            pts_m = pts_m[::-1].copy()
        sep_px = float(np.hypot(*(pts_px[0] - pts_px[1])))
        if state != "joined":  # a joined frame keeps the state of the two sections it joined
            self.tracker.keep(res, swapped)
        st.last_pts = pts_px  # nearest-previous matching (a bounce); crossings: the identity
        try:
            if sep_px >= ESTIMATE_MIN_SEP_PX:
                for est, p in zip(self.estimators, points_to_base(pts_m, base_T_probe), strict=True):
                    est.update(p)
            u_probe = np.stack([est.direction_probe(base_T_probe[:3, :3]) for est in self.estimators])
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise NumericalFailure(f"wire estimate: {exc}") from exc
        d = pts_px - self.target_px
        st.err_px = float(np.max(np.hypot(d[:, 0], d[:, 1])))
        return Measurement(
            res=res,
            state=state,
            pts_px=pts_px,
            pts_m=pts_m,
            base_T_ee=base_T_ee,
            u_probe=u_probe,
            tu=geo.theta_u_fast(goal.desired_R.T @ base_T_probe[:3, :3]),
            rank=choose_rank(pts_px, cfg.rank3_threshold_px),
            d=d,
            err_px=st.err_px,
            sep_px=sep_px,
        )

    def _lines_verdict(self, pts_m: np.ndarray, base_T_probe: np.ndarray) -> bool | None:
        """What the estimated wire lines, once learnt, say of the labels (``wire_labels``): swap, keep, nothing."""
        if min(est.n_updates for est in self.estimators) < MIN_LINE_UPDATES:
            return None
        q1, q2 = (est.plane_point(base_T_probe) for est in self.estimators)
        return wire_labels(pts_m, (q1, q2))

    def _lost(self, st: LoopState, res: PointsResult, single: bool = False) -> None:
        """A frame without both sections: the arm stopped, the frame counted.

        ``FeaturesLost`` after ``max_lost_frames`` of them in a row (``single``: one blob, the sections never seen
        apart)."""
        self.identity.reset()
        self.frames.lost += 1
        lost = self.frames.lost
        self.robot.stop()
        if self.late is not None:
            self.late.sent(self.clock.now(), np.zeros(6))
        if lost > self.cfg.max_lost_frames:
            if single:
                r, c = np.nanmean(np.asarray(res.points_px, dtype=float), axis=0).tolist()
                raise FeaturesLost(
                    f"only one wire section is visible (row {r:.0f}, col {c:.0f}) and the two were never seen "
                    f"apart in {lost} frames: not servoing on it; move the probe so that both wire sections "
                    "are in the image"
                )
            raise FeaturesLost(f"wire sections lost for {lost} frames (found {res.n_found})")
        return None

    def at_command_time(self, m: Measurement, goal: Goal, content_s: float) -> Measurement:
        """A late frame's features when the command acts (now): a Smith predictor.

        The measured points moved by eq. (3) (``L_s`` of the frame) for the twists sent since its content time
        (after the guard: what the arm did, saturated or stopped), times the predictor's measured mismatch ratio;
        the orientation and the wire directions at the pose read now. The frame first feeds that mismatch, and
        the visual gain is bounded for the delay it leaves (servo/delay.py)."""
        assert self.late is not None
        L = self._interaction(m)
        if m.state != "joined":
            self.late.observe(content_s, m.pts_px, m.pts_m, m.u_probe)
        self.delay_s = self.late.delay_s
        self.max_gain = self.schedule.cap_gain(self.late.max_gain_for(fused=m.state != "separated"))
        dm_px = self.late.shift_px(L, content_s, self.clock.now())
        pts_px = m.pts_px + dm_px
        dm = dm_px * self.scales
        base_T_ee = self.robot.pose()
        R = base_T_ee[:3, :3] @ self.ee_T_probe[:3, :3]
        u_probe = np.stack([est.direction_probe(R) for est in self.estimators])
        d = pts_px - self.target_px
        return replace(
            m, pts_px=pts_px, pts_m=m.pts_m + dm, base_T_ee=base_T_ee, u_probe=u_probe,
            tu=geo.theta_u_fast(goal.desired_R.T @ R), rank=choose_rank(pts_px, self.cfg.rank3_threshold_px),
            d=d, err_px=float(np.max(np.hypot(d[:, 0], d[:, 1]))),
        )  # fmt: skip

    def command(
        self, m: Measurement, goal: Goal, row: np.ndarray, content_s: float = 0.0
    ) -> tuple[ServoOutput, np.ndarray]:
        """The frame's law, its twist through the safety guard; the law's output and the twist sent.

        The law is the translation-only phase's or not; the identity tracker is told what the next frame will
        show of the twists sent (a late one: those from ``content_s`` on, the frame's content time)."""
        law = self.schedule.select(m.err_px)
        row[INDEX["translation_only"]] = float(self.schedule.translation_only)
        ctrl_m = m.pts_m
        if m.sep_px < self.cfg.fusion_deadband_px:
            # sections this close: which is which is a coin toss and the depth is within tolerance; steer their
            # midpoint only, so a wrong label cannot drive the plane off the crossing
            ctrl_m = np.tile(m.pts_m.mean(axis=0), (2, 1))
        try:
            out = law.step(ctrl_m, goal.desired_m, m.u_probe, m.tu, m.rank)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise NumericalFailure(f"control law: {exc}") from exc
        cmd = self.robot.command(out.twist_ee, "ee")
        m.L = self._interaction(m)
        self._shown = cmd  # the mean ee twist between this frame's content and the next one's
        if self.late is not None:
            self.late.sent(self.clock.now(), cmd)
            # times the measured mismatch: what eq. (3) of it is short of in the image (servo/delay.py)
            self._shown = self.late.mismatch.ratio * self.late.motion(content_s, content_s + self.period) / self.period
        self.identity.predict(m.L, self._W_inv @ self._shown, self.period, self.scales)
        return out, cmd

    @staticmethod
    def _interaction(m: Measurement) -> np.ndarray:
        """Eq. (3)'s interaction matrix at ``m``'s points and wire directions."""
        try:
            return interaction_matrix(m.pts_m[0], m.pts_m[1], m.u_probe[0], m.u_probe[1])
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise NumericalFailure(f"interaction matrix: {exc}") from exc

    def predict(self, m: Measurement, cmd: np.ndarray, pts_px: np.ndarray | None = None) -> SectionPrediction:
        """What the extractor is told of the next frame.

        The points (``pts_px``, default ``m``'s) moved by the twist the next frame shows, through eq. (3) (``L_s``
        of ``m``, one frame period), and the direction of P2 - P1 near the crossing from the wire estimates (none
        while they lie in the image plane)."""
        assert m.L is not None
        pts_px = m.pts_px if pts_px is None else pts_px
        shown = cmd if self.late is None else self._shown
        motion_px = (m.L @ (self._W_inv @ shown) * self.period).reshape(2, 2) / self.scales
        try:
            direction = separation_direction(m.u_probe[0], m.u_probe[1], self.scales)
        except ValueError:
            direction = None
        return SectionPrediction(pts_px + motion_px, direction)

    # -- records ----------------------------------------------------------------------------------------
    def _fill_row(
        self, row: np.ndarray, m: Measurement, st: LoopState, out: ServoOutput, cmd: np.ndarray, ms: float
    ) -> None:
        row[INDEX["u1"] : INDEX["v2"] + 1] = m.pts_px.reshape(4)
        row[INDEX["fused"]] = float(m.res.fused)
        row[INDEX["err_norm_px"]] = float(np.linalg.norm(m.d))
        row[INDEX["err_max_px"]] = m.err_px
        row[INDEX["theta_u_deg"]] = st.tu_deg
        row[INDEX["rank"]] = out.rank
        row[INDEX["gain"]] = out.gain
        row[INDEX["task_norm"]] = out.task_norm
        row[INDEX["vx"] : INDEX["wz"] + 1] = cmd
        row[INDEX["saturated"]] = float(out.saturated)
        row[INDEX["compute_ms"]] = ms
        row[INDEX["u1_base_x"] : INDEX["u1_base_z"] + 1] = self.estimators[0].direction_base()
        row[INDEX["u2_base_x"] : INDEX["u2_base_z"] + 1] = self.estimators[1].direction_base()
        if self.truth is not None:
            row[INDEX["true_u1"] : INDEX["true_v2"] + 1] = self.truth.section_pixels().reshape(4)

    def _features(
        self, res: PointsResult, pts_px: np.ndarray, state: str, u_probe: np.ndarray | None
    ) -> dict[str, Any]:
        """The observer's ``features`` of a frame: references to what the step computed anyway, no copies.

        ``u_probe`` and ``scales_m_per_px`` let a live view draw where each wire runs."""
        return {
            "points_px": pts_px,
            "n_found": res.n_found,
            "fused": res.fused,
            "target_px": self.target_px,
            "roi": res.diagnostics.roi,
            "state": state,
            "u_probe": u_probe,
            "scales_m_per_px": self.scales,
        }

    def _result(self, st: LoopState, stop_time: float | None, swaps0: int) -> ServoResult:
        outcome = st.outcome or Outcome.TIMEOUT
        result = ServoResult(
            reason=outcome,
            message=st.message,
            converged=outcome is Outcome.CONVERGED,
            time_to_converge_s=self.hold.converged_at,
            final_error_px=st.err_px,
            final_theta_u_deg=st.tu_deg,
            iterations=len(self.stats.compute_ms),
            late_iterations=self.stats.late,
            skipped_frames=max(self.stats.skipped, self.source.dropped_frames - self._dropped0),
            compute_ms=np.asarray(self.stats.compute_ms),
            stop_time_s=stop_time,
            fault_seen_time_s=st.fault_seen,
            path_ratio=self.stats.path_ratio(),
            extras={"identity_swaps": self.identity.swaps - swaps0},
            config_key=st.config_key,
        )
        self.hold.fill(result)
        return result
