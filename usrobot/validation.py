"""After a campaign: the verification run (sec. V.B second experiment) and the straightness sweep (sec. V.C)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from usrobot import geometry as geo
from usrobot.config import RunConfig
from usrobot.interfaces import RobotFault, UsrobotError
from usrobot.runtime import Devices
from usrobot.servo.control import saturate
from usrobot.servo.loop import RECOVERABLE, ServoTask, make_estimators
from usrobot.servo.telemetry import Telemetry
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import extract_points


class TaskAborted(UsrobotError):
    """A servo task after the poses (verification) ended by a stop cause that must end the campaign."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def move_to(dev: Devices, target_base_T_ee: np.ndarray, cfg: RunConfig, timeout_s: float = 30.0) -> None:
    """Closed-loop Cartesian move of the flange to a pose, at frame rate, within the safety limits."""
    robot, clock = dev.robot, dev.clock
    period = dev.source.frame_period_s
    vmax = cfg.safety.max_linear_m_s
    wmax = math.radians(cfg.safety.max_angular_deg_s)
    t_end = clock.now() + timeout_s
    try:
        while clock.now() < t_end:
            if dev.switch is not None:
                dev.switch.check()
            T = robot.pose()
            dp = target_base_T_ee[:3, 3] - T[:3, 3]
            dw = geo.theta_u(target_base_T_ee[:3, :3] @ T[:3, :3].T)
            if np.linalg.norm(dp) < 5e-5 and np.linalg.norm(dw) < math.radians(0.02):
                return
            twist = saturate(np.concatenate([dp, dw]) * 2.0, vmax, wmax)
            robot.send_velocity(twist, "base")
            clock.sleep(period)
        raise RobotFault(f"move to the start pose did not finish within {timeout_s:g} s")
    finally:
        robot.stop()


def run_verification(
    cfg: RunConfig, dev: Devices, out: Path, start: np.ndarray, calibrated: SpatialCalibration
) -> dict[str, Any]:
    """Run the ``servo:`` task from the start pose with the rough and with the calibrated parameters."""
    results: dict[str, Any] = {}
    for label, calib in (("rough", cfg.probe.initial_calibration), ("calibrated", calibrated)):
        move_to(dev, start, cfg)
        tel = Telemetry(out / f"verification_{label}_telemetry.csv")
        try:
            task = ServoTask(
                dev.robot,
                dev.source,
                cfg.servo,
                cfg.safety,
                cfg.vision,
                calib,
                cfg.probe.center_rc(),
                switch=dev.switch,
                reference_base_R_ee=start[:3, :3],
                safety_origin_base_T_ee=start,
                estimators=make_estimators(cfg.servo),
                telemetry=tel,
                world=dev.truth,
            )
            res = task.run()
        finally:
            tel.close()
        if not res.converged and res.reason not in RECOVERABLE:
            raise TaskAborted(res.reason, f"verification ({label} parameters): {res.message}")
        results[label] = {
            "converged": res.converged,
            "reason": res.reason,
            "time_to_converge_s": res.time_to_converge_s,
            "iterations": res.iterations,
            "path_ratio": res.path_ratio,
            "final_error_px": res.final_error_px,
        }
    return results


def fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total-least-squares 3-D line (centroid, unit direction) and each point's distance to it."""
    c = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    d = Vt[0]
    rel = points - c
    dist = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
    return c, d, dist


def reconstruct(
    pixels_rc: np.ndarray, poses: np.ndarray, calib: SpatialCalibration, center_rc: tuple[float, float]
) -> np.ndarray:
    """Base-frame 3-D points of image pixels through eq. (1): ``base_T_ee @ ee_T_probe @ (x, y, 0)``."""
    xy = calib.pixels_to_probe(pixels_rc, np.asarray(center_rc))
    p_probe = np.column_stack([xy, np.zeros(len(xy))])
    T = poses @ calib.ee_T_probe()
    return np.einsum("nij,nj->ni", T[:, :3, :3], p_probe) + T[:, :3, 3]


def run_validation_sweep(
    cfg: RunConfig, dev: Devices, out: Path, start: np.ndarray, calibrated: SpatialCalibration
) -> dict[str, Any]:
    """Sweep the probe over a straight string (constant z translation, sinusoidal lateral motions and
    rotations, sec. V.C), reconstruct the string with the initial and the calibrated parameters and report
    the RMS distance to a fitted 3-D line (straightness) for both."""
    v = cfg.campaign.validation
    robot, clock, source = dev.robot, dev.clock, dev.source
    sweep_start = start.copy()
    sweep_start[:3, 3] += np.asarray(v.start_offset_m)
    move_to(dev, sweep_start, cfg)
    ee_T_probe = calibrated.ee_T_probe()
    W = geo.twist_transform(ee_T_probe)
    w = 2 * math.pi / v.period_s
    amp_rot = math.radians(v.rotation_amplitude_deg)
    pixels, poses = [], []
    t0 = clock.now()
    try:
        while clock.now() - t0 < v.duration_s:
            if dev.switch is not None:
                dev.switch.check()
            frame = source.grab(timeout_s=2.5 * source.frame_period_s)
            T = robot.pose()
            res = extract_points(frame.image, None, cfg.vision)
            if res.n_found >= 1:
                pixels.append(np.asarray(res.points_px, dtype=float)[0])
                poses.append(T)
            t = frame.timestamp_s - t0
            c = math.cos(w * t)
            twist_probe = np.array(
                [
                    v.lateral_amplitude_m * w * c,
                    v.lateral_amplitude_m * w * math.cos(w * t + 1.0),
                    v.forward_speed_m_s,
                    amp_rot * w * c,
                    amp_rot * w * math.cos(w * t + 2.0),
                    amp_rot * w * math.cos(w * t + 0.5),
                ]
            )
            twist_ee = saturate(
                W @ twist_probe, cfg.safety.max_linear_m_s, math.radians(cfg.safety.max_angular_deg_s)
            )
            robot.send_velocity(twist_ee, "ee")
    finally:
        robot.stop()
    if len(pixels) < 10:
        raise RobotFault(f"validation sweep saw the string in only {len(pixels)} frames")
    px = np.asarray(pixels)
    Ts = np.asarray(poses)
    center = cfg.probe.center_rc()
    out_pts: dict[str, Any] = {"n_frames": len(px)}
    for label, calib in (("initial", cfg.probe.initial_calibration), ("calibrated", calibrated)):
        P = reconstruct(px, Ts, calib, center)
        _, _, dist = fit_line(P)
        out_pts[f"rms_{label}_mm"] = float(np.sqrt(np.mean(dist**2)) * 1e3)
        out_pts[f"_points_{label}"] = P
    out_pts["improvement"] = out_pts["rms_initial_mm"] / max(out_pts["rms_calibrated_mm"], 1e-12)
    np.savez(
        out / "validation_points.npz",
        pixels=px,
        poses=Ts,
        initial=out_pts["_points_initial"],
        calibrated=out_pts["_points_calibrated"],
    )
    return out_pts
