"""The servo loop, one iteration per frame: grab -> extract -> estimate -> control -> ``send_velocity``.

Works with any ``ImageSource`` and ``Robot``. Every way out (convergence, timeout, lost features, robot
fault, safety violation, exception, Ctrl-C) goes through ``robot.stop()``.
"""

from __future__ import annotations

import logging
import math
import time
from array import array
from dataclasses import dataclass, field

import numpy as np

from usrobot import geometry as geo
from usrobot.config import SafetyConfig, ServoConfig
from usrobot.interfaces import (
    EnableSwitch,
    FrameTimeout,
    ImageSource,
    ImageSourceError,
    Robot,
    RobotFault,
    SwitchReleased,
    UsrobotError,
)
from usrobot.servo.control import AdaptiveGain, ConstantGain, ServoLaw
from usrobot.servo.estimator import LineEstimator, points_to_base
from usrobot.servo.identity import SectionIdentity
from usrobot.servo.interaction import choose_rank, interaction_matrix
from usrobot.servo.telemetry import INDEX, Telemetry
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import PointsResult, extract_points
from usrobot.vision.params import VisionParams

log = logging.getLogger(__name__)


class SafetyViolation(UsrobotError):
    """The controller's own envelope (workspace, tilt, timeout) was left."""


class Interrupted(UsrobotError):
    """The operator asked to stop (SIGINT / SIGTERM)."""

    def __init__(self, signal_name: str = "SIGINT") -> None:
        self.signal_name = signal_name
        super().__init__(f"interrupted by {signal_name}")


#: Servo outcomes after which a campaign may go on with the next pose; anything else ends it.
RECOVERABLE = ("timeout", "features_lost", "not_converged")

#: How a task ended -> process exit code (documented in README "Safety and faults").
EXIT_CODES = {
    "converged": 0,
    "completed": 0,
    "not_converged": 1,
    "timeout": 1,
    "campaign_failed": 1,
    "features_lost": 4,
    "image_source": 4,
    "robot_fault": 3,
    "switch_released": 3,
    "safety": 5,
    "journal": 6,
    "exception": 7,
    "interrupted": 130,
}


@dataclass
class ServoResult:
    """Outcome of one servo task."""

    reason: str
    message: str
    converged: bool
    time_to_converge_s: float | None
    final_error_px: float
    final_theta_u_deg: float
    iterations: int
    late_iterations: int
    skipped_frames: int
    compute_ms: np.ndarray
    stop_time_s: float | None
    fault_seen_time_s: float | None
    held_pixel_rc: np.ndarray | None = None
    held_base_T_ee: np.ndarray | None = None
    held_spread_px: float | None = None
    path_ratio: float | None = None
    extras: dict = field(default_factory=dict)
    features: PointsResult | np.ndarray | None = None  # the extractor's history at the end: next task's ``features``

    def summary(self) -> dict:
        """The ``summary.json`` fields."""
        cm = self.compute_ms
        return {
            "converged": self.converged,
            "reason": self.reason,
            "message": self.message,
            "time_to_converge_s": self.time_to_converge_s,
            "final_error_px": self.final_error_px,
            "final_theta_u_deg": self.final_theta_u_deg,
            "iterations": self.iterations,
            "late_iterations": self.late_iterations,
            "skipped_frames": self.skipped_frames,
            "compute_ms_median": float(np.median(cm)) if cm.size else None,
            "compute_ms_p99": float(np.percentile(cm, 99)) if cm.size else None,
            "compute_ms_max": float(np.max(cm)) if cm.size else None,
            "path_ratio": self.path_ratio,
            **self.extras,
        }


def make_gain(cfg: ServoConfig) -> ConstantGain | AdaptiveGain:
    """Constant lambda or adaptive gain from the config."""
    g = cfg.gain
    if g.kind == "adaptive":
        return AdaptiveGain(g.gain_at_zero, g.gain_at_infinity, g.slope_at_zero)
    return ConstantGain(g.lambda_)


def make_estimators(cfg: ServoConfig) -> list[LineEstimator]:
    """The two wire estimators with the config's initial values (sec. III-C)."""
    e = cfg.estimator
    return [LineEstimator(np.array(t), e.f0, e.forgetting) for t in (e.theta0_wire1, e.theta0_wire2)]


class ServoTask:
    """One visual-servo task: bring both wire sections onto ``target_px`` at orientation ``theta_u_deg``.

    ``reference_base_R_ee``: the flange orientation the desired rotation is relative to (start of task or
    campaign). ``estimators`` may be carried over from a previous task (the wires do not move).
    ``envelope_calibration``: where the workspace envelope checks the probe origin (default: ``calibration``);
    a campaign servoing with a refined estimate keeps its envelope on the configured calibration.
    ``features``: the extractor's history to start from (``ServoResult.features`` of the task before, when
    the probe has not moved since): without one, a single blob is one section, never two fused ones.
    """

    def __init__(
        self,
        robot: Robot,
        source: ImageSource,
        servo: ServoConfig,
        safety: SafetyConfig,
        vision: VisionParams,
        calibration: SpatialCalibration,
        image_center_rc: tuple[float, float],
        *,
        switch: EnableSwitch | None = None,
        target_px: np.ndarray | None = None,
        theta_u_deg: np.ndarray | None = None,
        reference_base_R_ee: np.ndarray | None = None,
        safety_origin_base_T_ee: np.ndarray | None = None,
        estimators: list[LineEstimator] | None = None,
        identity: SectionIdentity | None = None,
        telemetry: Telemetry | None = None,
        hold_frames: int = 0,
        world=None,
        envelope_calibration: SpatialCalibration | None = None,
        features: PointsResult | np.ndarray | None = None,
    ) -> None:
        self.robot, self.source, self.switch = robot, source, switch
        self.cfg, self.safety, self.vision = servo, safety, vision
        self.calibration = calibration
        self.center = np.asarray(image_center_rc, dtype=float)
        self.target_px = np.asarray(
            target_px if target_px is not None else servo.target_px.as_array(), dtype=float
        )
        self.theta_u = np.deg2rad(np.asarray(theta_u_deg if theta_u_deg is not None else servo.theta_u_deg))
        self.reference_R = reference_base_R_ee
        self.safety_origin = safety_origin_base_T_ee
        self.estimators = estimators if estimators is not None else make_estimators(servo)
        self.identity = (
            identity if identity is not None else SectionIdentity(min_dwell_frames=servo.identity_dwell_frames)
        )
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.hold_frames = hold_frames
        self.world = world
        self.features = features
        self.ee_T_probe = calibration.ee_T_probe()
        self._envelope_ee_T_probe = (envelope_calibration or calibration).ee_T_probe()
        self._W_inv = np.linalg.inv(geo.twist_transform(self.ee_T_probe))
        self._scales = calibration.scales
        #: the wire estimators learn only from frames whose sections are at least this far apart
        self.estimate_min_sep_px = 8.0
        self.law = ServoLaw(
            make_gain(servo),
            self.ee_T_probe,
            safety.max_linear_m_s,
            math.radians(safety.max_angular_deg_s),
            secondary_gain=servo.gain.secondary,
        )

    # ------------------------------------------------------------------------------------------------
    def run(self) -> ServoResult:
        """Run until converged (and held), or until a stop cause; the robot is stopped on every exit."""
        clock = self.source.context.clock
        robot = self.robot
        cfg = self.cfg
        period = self.source.frame_period_s
        t_start = clock.now()
        reason, message = "timeout", f"not converged within {cfg.timeout_s:g} s"
        fault_seen: float | None = None
        stop_time: float | None = None
        compute = array("d")  # 8 bytes per iteration
        late = skipped = 0
        lost = 0
        swaps0 = self.identity.swaps
        last_pts: np.ndarray | None = None
        translation_only = cfg.secondary_task_gate_px > 0
        in_tol = 0
        converged_at: float | None = None
        previous = self.features
        last_index: int | None = None
        err_px = math.inf
        tu_deg = math.inf
        held_px: list[np.ndarray] = []
        held_T: list[np.ndarray] = []
        path_first: np.ndarray | None = None  # image path of P1, P2: first and last points, length so far
        path_last = np.zeros((2, 2))
        path_len = np.zeros(2)
        prev_cmd = np.zeros(6)
        tol = cfg.convergence.tolerance_px
        tu_tol = cfg.convergence.theta_u_tolerance_deg
        K = cfg.convergence.hold_frames
        lin_acc = self.safety.max_linear_acc_m_s2
        ang_acc = math.radians(self.safety.max_angular_acc_deg_s2)
        max_tilt = math.radians(self.safety.max_tilt_deg)
        try:
            base_T_ee0 = robot.pose()
            ref_R = self.reference_R if self.reference_R is not None else base_T_ee0[:3, :3]
            origin_T = self.safety_origin if self.safety_origin is not None else base_T_ee0
            origin_probe = (origin_T @ self._envelope_ee_T_probe)[:3, 3]
            # desired probe orientation: reference rotated so that the initial error is theta_u (sec. V.B)
            R_hat = self.ee_T_probe[:3, :3]
            desired_R = ref_R @ R_hat @ geo.rotation_from_theta_u(self.theta_u).T
            desired_m = np.tile(
                self.calibration.pixels_to_probe(self.target_px[None, :], self.center), (2, 1)
            )
            while True:
                now = clock.now()
                if now - t_start > cfg.timeout_s:
                    reason, message = "timeout", f"not converged within {cfg.timeout_s:g} s"
                    break
                if self.switch is not None:
                    self.switch.check()
                try:
                    frame = self.source.grab(timeout_s=max(2.5 * period, 0.05))
                except FrameTimeout as exc:
                    lost += 1
                    robot.stop()
                    prev_cmd = np.zeros(6)
                    if lost > cfg.max_lost_frames:
                        raise ImageSourceError(f"image lost for {lost} frames: {exc}") from exc
                    continue
                t0 = time.perf_counter()
                if last_index is not None and frame.index > last_index + 1:
                    skipped += frame.index - last_index - 1
                last_index = frame.index
                res = extract_points(frame.image, previous, self.vision)
                row = self.telemetry.new_row()
                row[INDEX["t_s"]] = frame.timestamp_s - t_start
                row[INDEX["frame"]] = frame.index
                row[INDEX["n_found"]] = res.n_found
                pts_px = np.asarray(res.points_px, dtype=float)
                joined = (
                    res.n_found == 1
                    and last_pts is not None
                    and float(np.hypot(*(last_pts[0] - last_pts[1]))) <= 2 * cfg.rank3_threshold_px
                    and np.all(np.isfinite(pts_px[0]))
                )
                if joined:  # one section where two were about to join: full overlap, P1 = P2
                    pts_px = np.tile(np.nanmean(pts_px, axis=0), (2, 1))
                elif res.n_found < 2 and not res.fused:
                    self.identity.reset()
                    lost += 1
                    robot.stop()
                    prev_cmd = np.zeros(6)
                    if fault_seen is None and lost > cfg.max_lost_frames:
                        fault_seen = clock.now()
                        reason = "features_lost"
                        message = f"wire sections lost for {lost} frames (found {res.n_found})"
                        break
                    continue
                lost = 0
                base_T_ee = robot.pose()
                base_T_probe = base_T_ee @ self.ee_T_probe
                ordered = self.identity.order(pts_px)
                previous = ordered  # nearest-previous matching (a bounce); crossings are caught by identity
                pts_px = ordered
                last_pts = pts_px
                pts_m = self.calibration.pixels_to_probe(pts_px, self.center)
                pb = points_to_base(pts_m, base_T_probe)
                sep_px = float(np.hypot(*(pts_px[0] - pts_px[1])))
                if sep_px >= self.estimate_min_sep_px:
                    # closer than this, which section is which is uncertain: keep such points out of the lines
                    for est, p in zip(self.estimators, pb, strict=True):
                        est.update(p)
                u_probe = np.stack([est.direction_probe(base_T_probe[:3, :3]) for est in self.estimators])
                tu = _theta_u(desired_R.T @ base_T_probe[:3, :3])
                rank = choose_rank(pts_px, cfg.rank3_threshold_px)
                d = pts_px - self.target_px
                err_px = float(np.max(np.hypot(d[:, 0], d[:, 1])))
                gate = cfg.secondary_task_gate_px
                if gate > 0:
                    # hysteresis: translations alone from 3 gates away, the full law again below one gate
                    if err_px > 3 * gate:
                        translation_only = True
                    elif err_px < gate:
                        translation_only = False
                row[INDEX["translation_only"]] = float(translation_only)
                ctrl_m = pts_m
                if sep_px < cfg.fusion_deadband_px:
                    # sections this close: which is which is a coin toss and the depth is within tolerance;
                    # steer their midpoint only, so a wrong label cannot drive the plane off the crossing
                    ctrl_m = np.tile(pts_m.mean(axis=0), (2, 1))
                if translation_only:
                    # far from the target: translations alone can join the sections on it (3 constraints);
                    # rotating with an uncertain L_s there only couples the tasks and tilts the probe
                    out = self.law.step(ctrl_m, desired_m, u_probe, np.zeros(3), rank, translation_only=True)
                else:
                    out = self.law.step(ctrl_m, desired_m, u_probe, tu, rank, decoupled=cfg.law == "decoupled")
                cmd = self._limit_acceleration(out.twist_ee, prev_cmd, period, lin_acc, ang_acc)
                self._check_envelope(base_T_ee, origin_probe, ref_R, max_tilt)
                robot.send_velocity(cmd, "ee")
                prev_cmd = cmd
                self.identity.predict(
                    interaction_matrix(pts_m[0], pts_m[1], u_probe[0], u_probe[1]),
                    self._W_inv @ cmd,
                    period,
                    self._scales,
                )
                ms = (time.perf_counter() - t0) * 1e3
                compute.append(ms)
                if ms > 1e3 * period:
                    late += 1
                tu_deg = math.degrees(float(np.linalg.norm(tu)))
                if path_first is None:
                    path_first = pts_px.copy()
                else:
                    step = pts_px - path_last
                    path_len += np.hypot(step[:, 0], step[:, 1])
                path_last = pts_px.copy()
                self._fill_row(row, pts_px, res, d, err_px, tu_deg, out, cmd, ms, base_T_probe)
                if err_px <= tol and tu_deg <= tu_tol:
                    in_tol += 1
                    if in_tol >= K and converged_at is None:
                        converged_at = frame.timestamp_s - t_start
                        if self.hold_frames <= 0:
                            reason, message = "converged", f"converged in {converged_at:.2f} s"
                            break
                    if converged_at is not None:
                        held_px.append(pts_px.mean(axis=0))
                        held_T.append(base_T_ee)
                        if len(held_px) >= self.hold_frames:
                            reason, message = "converged", f"converged in {converged_at:.2f} s, held"
                            break
                else:
                    in_tol = 0
                    held_px.clear()
                    held_T.clear()
                    converged_at = None
        except RobotFault as exc:
            fault_seen = clock.now()
            reason, message = "robot_fault", f"robot fault: {exc}"
        except SwitchReleased as exc:
            fault_seen = clock.now()
            reason, message = "switch_released", str(exc)
        except SafetyViolation as exc:
            fault_seen = clock.now()
            reason, message = "safety", f"safety envelope: {exc}"
        except ImageSourceError as exc:
            fault_seen = clock.now()
            reason, message = "image_source", f"image source: {exc}"
        except (KeyboardInterrupt, Interrupted) as exc:
            fault_seen = clock.now()
            name = exc.signal_name if isinstance(exc, Interrupted) else "SIGINT"
            reason, message = "interrupted", f"interrupted by {name}"
        except Exception as exc:
            fault_seen = clock.now()
            reason, message = "exception", f"{type(exc).__name__}: {exc}"
            log.debug("servo loop exception", exc_info=True)
        finally:
            try:
                robot.stop()
            finally:
                stop_time = clock.now()
        res_ = ServoResult(
            reason=reason,
            message=message,
            converged=reason == "converged",
            time_to_converge_s=converged_at,
            final_error_px=err_px,
            final_theta_u_deg=tu_deg,
            iterations=len(compute),
            late_iterations=late,
            skipped_frames=max(skipped, self.source.dropped_frames),
            compute_ms=np.asarray(compute),
            stop_time_s=stop_time,
            fault_seen_time_s=fault_seen,
            path_ratio=_path_ratio(path_first, path_last, path_len),
            extras={"identity_swaps": self.identity.swaps - swaps0},
            features=previous,
        )
        if held_px:
            res_.held_pixel_rc = np.mean(held_px, axis=0)
            res_.held_spread_px = float(
                np.max(np.linalg.norm(np.array(held_px) - res_.held_pixel_rc, axis=1))
            )
            res_.held_base_T_ee = _average_pose(held_T)
        return res_

    # ------------------------------------------------------------------------------------------------
    @staticmethod
    def _limit_acceleration(
        cmd: np.ndarray, prev: np.ndarray, dt: float, lin_acc: float, ang_acc: float
    ) -> np.ndarray:
        """Bound the change of the commanded twist per frame by the acceleration limits."""
        out = cmd.copy()
        for sl, amax in ((slice(0, 3), lin_acc), (slice(3, 6), ang_acc)):
            dv = cmd[sl] - prev[sl]
            n = float(np.sqrt(dv @ dv))
            if n > amax * dt:
                out[sl] = prev[sl] + dv * (amax * dt / n)
        return out

    def _check_envelope(
        self, base_T_ee: np.ndarray, origin_probe: np.ndarray, ref_R: np.ndarray, max_tilt: float
    ) -> None:
        s = self.safety
        p = (base_T_ee @ self._envelope_ee_T_probe)[:3, 3]
        if s.workspace is not None:
            lo, hi = np.asarray(s.workspace.min_m), np.asarray(s.workspace.max_m)
            if np.any(p < lo) or np.any(p > hi):
                raise SafetyViolation(f"probe origin {np.round(p, 4).tolist()} m left the workspace box")
        if s.max_workspace_radius_m is not None:
            r = float(np.linalg.norm(p - origin_probe))
            if r > s.max_workspace_radius_m:
                raise SafetyViolation(
                    f"probe origin {r * 1e3:.1f} mm from its start, limit {s.max_workspace_radius_m * 1e3:.1f} mm"
                )
        tilt = float(np.linalg.norm(_theta_u(ref_R.T @ base_T_ee[:3, :3])))
        if tilt > max_tilt:
            raise SafetyViolation(
                f"tilt {math.degrees(tilt):.1f} deg from the start, limit {s.max_tilt_deg:g} deg"
            )

    def _fill_row(self, row, pts_px, res, d, err_px, tu_deg, out, cmd, ms, base_T_probe) -> None:
        row[INDEX["u1"] : INDEX["v2"] + 1] = pts_px.reshape(4)
        row[INDEX["fused"]] = float(res.fused)
        row[INDEX["err_norm_px"]] = float(np.linalg.norm(d))
        row[INDEX["err_max_px"]] = err_px
        row[INDEX["theta_u_deg"]] = tu_deg
        row[INDEX["rank"]] = out.rank
        row[INDEX["gain"]] = out.gain
        row[INDEX["task_norm"]] = out.task_norm
        row[INDEX["vx"] : INDEX["wz"] + 1] = cmd
        row[INDEX["saturated"]] = float(out.saturated)
        row[INDEX["compute_ms"]] = ms
        row[INDEX["u1_base_x"] : INDEX["u1_base_z"] + 1] = self.estimators[0].direction_base()
        row[INDEX["u2_base_x"] : INDEX["u2_base_z"] + 1] = self.estimators[1].direction_base()
        if self.world is not None:
            row[INDEX["true_u1"] : INDEX["true_v2"] + 1] = self.world.line_pixels()[:2].reshape(4)


def _average_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Mean of nearby poses: arithmetic mean of translations, chordal (scipy) mean of rotations."""
    from scipy.spatial.transform import Rotation

    arr = np.asarray(Ts)
    R = Rotation.from_matrix(arr[:, :3, :3]).mean().as_matrix()
    return geo.make_T(R, arr[:, :3, 3].mean(axis=0))


def _path_ratio(first: np.ndarray | None, last: np.ndarray, length: np.ndarray) -> float | None:
    """Image path length over straight-line distance, mean over both points (1 = straight)."""
    if first is None:
        return None
    straight = np.hypot(*(last - first).T)
    ratios = [float(length[k] / straight[k]) for k in range(2) if straight[k] > 1e-6]
    return float(np.mean(ratios)) if ratios else None


def _theta_u(R: np.ndarray) -> np.ndarray:
    """``geo.theta_u`` in closed form for the per-frame path (scipy's general conversion only near 180 deg)."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    cos = 0.5 * (a + e + i - 1.0)
    if cos < -0.9:  # within 26 deg of a half turn the antisymmetric part loses precision
        return geo.theta_u(R)
    x, y, z = h - f, c - g, d - b  # 2 sin(theta) u
    s = 0.5 * math.sqrt(x * x + y * y + z * z)
    k = 0.5 * math.atan2(s, cos) / s if s > 1e-12 else 0.5
    return np.array([k * x, k * y, k * z])
