"""After a campaign: the verification run (sec. V.B second experiment) and the straightness sweep (sec. V.C).

Both move the arm through the safety guard (``Devices.robot``): ``usrobot.motion.move_to`` declares each
transfer to it (``set_reference`` with ``path_from``), the sweep is ``usrobot.motion.run_motion`` (the loop
``usrobot sweep`` drives too) on the V.C motion.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.config import RunConfig
from usrobot.interfaces import Frame, RobotFault, UsrobotError
from usrobot.motion import MotionStats, Trajectory, move_to, run_motion
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.runtime import Devices
from usrobot.servo.task import ServoTask, make_estimators
from usrobot.servo.telemetry import COLUMNS, INDEX, Telemetry
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import PointExtractor

#: the sweep stops seeing the string before this many frames: no line to fit
MIN_SWEEP_FRAMES = 10


class TaskAborted(UsrobotError):
    """A servo task after the poses (verification) ended by a stop cause that must end the campaign."""

    def __init__(self, outcome: Outcome, message: str) -> None:
        self.outcome = outcome
        super().__init__(message)


def run_verification(
    cfg: RunConfig,
    dev: Devices,
    out: Path,
    start: np.ndarray,
    calibrated: SpatialCalibration,
    observer: Observer = NULL_OBSERVER,
) -> dict[str, Any]:
    """Run the ``servo:`` task from the start pose with the rough and with the calibrated parameters."""
    results: dict[str, Any] = {}
    for label, calib in (("rough", cfg.probe.initial_calibration), ("calibrated", calibrated)):
        move_to(dev, start)
        tel = Telemetry(out / f"verification_{label}_telemetry.csv")
        try:
            task = ServoTask.from_config(
                cfg,
                dev,
                calibration=calib,
                reference_base_R_ee=start[:3, :3],
                estimators=make_estimators(cfg.servo),
                telemetry=tel,
                observer=observer,
                info={"kind": "verification", "servo_model": label},
            )
            res = task.run()
        finally:
            tel.close()
        if not res.converged and not res.reason.recoverable:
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


def _window(image: np.ndarray, center_rc: np.ndarray, size: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The ``size`` x ``size`` square of ``image`` around a pixel, and the (row, col) of its first pixel.

    Moved inside the image at its borders."""
    rows, cols = image.shape[:2]
    r0 = int(min(max(round(center_rc[0]) - size // 2, 0), max(rows - size, 0)))
    c0 = int(min(max(round(center_rc[1]) - size // 2, 0), max(cols - size, 0)))
    return image[r0 : r0 + size, c0 : c0 + size].copy(), (r0, c0)


def volume_straightness(
    windows: list[np.ndarray],
    corners_rc: list[tuple[int, int]],
    poses: np.ndarray,
    calib: SpatialCalibration,
    center_rc: tuple[float, float],
    voxel_size_m: float,
) -> dict[str, Any]:
    """Reconstruct the string's neighbourhood on ``calib`` and fit its centreline (``string_straightness``).

    Each frame's window around the string is pasted as PLUS does: nearest neighbour, MEAN, no hole filling.

    Returns ``rms_mm``, ``max_mm``, ``length_mm``, ``n_points``, ``dims`` and ``seconds``; ``error`` (and no
    figures) when no string is found in the volume."""
    from usrobot.formats.convert import flange_pose_mm
    from usrobot.formats.export import plus_image_to_probe
    from usrobot.reconstruction.options import ReconstructionOptions
    from usrobot.reconstruction.reconstruct import Reconstructor, output_grid
    from usrobot.reconstruction.straightness import string_straightness

    t0 = time.perf_counter()
    image_to_probe = plus_image_to_probe(calib, center_rc)
    ref_T_windows = []
    for T, (r0, c0) in zip(poses, corners_rc, strict=True):
        shift = np.eye(4)
        shift[:2, 3] = (c0, r0)  # the window's first pixel in PLUS's Image frame (x = col, y = row)
        ref_T_windows.append(flange_pose_mm(T) @ image_to_probe @ shift)
    opts = ReconstructionOptions(OutputSpacing=(voxel_size_m * 1e3,) * 3)
    shape = windows[0].shape
    origin, extent = output_grid(ref_T_windows, shape, opts)
    rec = Reconstructor(opts, shape, origin, extent)
    for w, M in zip(windows, ref_T_windows, strict=True):
        rec.add(w, M)
    vol = rec.result()
    out: dict[str, Any] = {"dims": list(vol.data.shape[::-1])}
    try:
        fit = string_straightness(vol)
    except ValueError as exc:
        out["error"] = str(exc)
    else:
        out.update({k: fit[k] for k in ("rms_mm", "max_mm", "length_mm", "n_points")})
    out["seconds"] = time.perf_counter() - t0
    return out


def run_validation_sweep(
    cfg: RunConfig,
    dev: Devices,
    out: Path,
    start: np.ndarray,
    calibrated: SpatialCalibration,
    observer: Observer = NULL_OBSERVER,
) -> dict[str, Any]:
    """Sweep the probe over a straight string and report its straightness, initial and calibrated.

    Constant z translation, sinusoidal lateral motions and rotations (sec. V.C); straightness: the RMS distance to
    a fitted 3-D line, from the string's section in each frame mapped through eq. (1), and (``volume.enabled``)
    from a volume reconstructed from the frames. ``observer`` sees a task of kind "validation sweep": each frame
    with a row of time, frame and section (before its command: ``run_motion`` commands after ``on_frame``)."""
    v = cfg.campaign.validation
    sweep_start = start.copy()
    sweep_start[:3, 3] += np.asarray(v.start_offset_m)
    move_to(dev, sweep_start)
    window = v.volume.window_px if v.volume.enabled else 0
    pixels, poses, windows, corners = [], [], [], []
    row = np.full(len(COLUMNS), np.nan)  # the observer's row, reused (observers copy what they keep)
    head = [INDEX[c] for c in ("t_s", "frame", "n_found", "fused")]
    stats = MotionStats()
    extract = PointExtractor(cfg.vision)

    def on_frame(frame: Frame, T: np.ndarray) -> None:
        res = extract(frame.image)
        if res.n_found >= 1:
            px = np.asarray(res.points_px, dtype=float)[0]
            pixels.append(px)
            poses.append(T)
            if window:
                w, rc0 = _window(frame.image, px, window)
                windows.append(w)
                corners.append(rc0)
        row[head] = frame.timestamp_s - stats.start_s, frame.index, res.n_found, res.fused
        row[INDEX["u1"] : INDEX["v2"] + 1] = np.ravel(res.points_px)
        observer.frame(frame.image, row, {
            "points_px": res.points_px, "n_found": res.n_found, "fused": res.fused, "target_px": None,
            "roi": res.diagnostics.roi, "state": "" if res.n_found else "lost",
        })  # fmt: skip

    outcome, message = Outcome.COMPLETED, ""
    observer.task_started({"kind": "validation sweep", "pose_index": None, "n_poses": None,
                           "servo_model": "calibrated", "target_px": None, "theta_u_deg": None})  # fmt: skip
    try:
        run_motion(dev, Trajectory(v.duration_s, v.twist_probe, "validation"), calibrated.ee_T_probe(), on_frame,
                   stats)  # fmt: skip
    except (Exception, KeyboardInterrupt) as exc:
        outcome, message = reason_of(exc)
        raise
    finally:
        observer.task_ended({"reason": outcome, "message": message or f"string seen in {len(pixels)} frames",
                             "iterations": len(pixels)})  # fmt: skip
    if len(pixels) < MIN_SWEEP_FRAMES:
        raise RobotFault(f"validation sweep saw the string in only {len(pixels)} frames")
    px = np.asarray(pixels)
    Ts = np.asarray(poses)
    center = cfg.probe.center_rc()
    out_pts: dict[str, Any] = {"n_frames": len(px), "stale_frames_dropped": stats.stale_frames}
    for label, calib in (("initial", cfg.probe.initial_calibration), ("calibrated", calibrated)):
        P = reconstruct(px, Ts, calib, center)
        _, _, dist = fit_line(P)
        out_pts[f"rms_{label}_mm"] = float(np.sqrt(np.mean(dist**2)) * 1e3)
        out_pts[f"_points_{label}"] = P
        if window:
            out_pts[f"volume_{label}"] = volume_straightness(windows, corners, Ts, calib, center, v.volume.voxel_size_m)
    out_pts["improvement"] = out_pts["rms_initial_mm"] / max(out_pts["rms_calibrated_mm"], 1e-12)
    if window:
        out_pts["volume_voxel_mm"] = v.volume.voxel_size_m * 1e3
        out_pts["volume_window_px"] = window
    np.savez(
        out / "validation_points.npz",
        pixels=px,
        poses=Ts,
        initial=out_pts["_points_initial"],
        calibrated=out_pts["_points_calibrated"],
    )
    return out_pts


def straightness_record(validation: dict[str, Any]) -> dict[str, Any]:
    """The validation's straightness figures for calibration.json: the points' and the volume's, side by side."""
    rec: dict[str, Any] = {
        "n_frames": validation["n_frames"],
        "points_rms_initial_mm": validation["rms_initial_mm"],
        "points_rms_calibrated_mm": validation["rms_calibrated_mm"],
    }
    for label in ("initial", "calibrated"):
        vol = validation.get(f"volume_{label}")
        if vol is not None:
            rec[f"volume_rms_{label}_mm"] = vol.get("rms_mm")
            rec[f"volume_max_{label}_mm"] = vol.get("max_mm")
            if "error" in vol:
                rec[f"volume_error_{label}"] = vol["error"]
    if "volume_voxel_mm" in validation:
        rec["volume_voxel_mm"] = validation["volume_voxel_mm"]
    return rec
