"""``usrobot sweep CONFIG --out DIR``: a robotized sweep recorded as a PLUS sequence file.

The robot moves the probe along the config's ``sweep:`` trajectory (``usrobot.motion``: a linear scan, a tilt
(fan) sweep about the probe's lateral axis, the paper's sec. V.C motion) through the safety guard, and every
frame is recorded at its content time (capture stamp + ``image_source.time_offset_s``) with the flange pose
then: ``ProbeToReferenceTransform`` (Probe = the flange, Reference = the robot base, mm) and
``ImageToReferenceTransform`` (= ProbeToReference @ ImageToProbe, from the sweep's calibration: ``--calibration
calibration.json``, default ``probe.initial_calibration``).

Crash safety: the frames go to ``DIR/sweep.igs.mhd`` + ``DIR/sweep.igs.raw`` as they come (raw pixels, a
durable ``SequenceWriter``: the header is rewritten in place every second after the pixels it lists are on
disk), so after any crash, ``kill -9`` or power cut that pair is a valid sequence of the frames up to its last
checkpoint. When the sweep ends, however it ends (done, fault, Ctrl-C), the arm is stopped, the header is
completed and the pair is packed into ``DIR/sweep.igs.mha`` (one file; zlib with ``--compress``), the pair
being removed only once that file is in place. ``DIR/sweep.json`` says how the sweep went.

Before anything moves, the trajectory is checked against the guard's limits (speeds, sphere, tilt; a
``ConfigError``, exit 2, when it would leave them): the guard would otherwise cut the sweep short or distort it.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from usrobot import geometry as geo
from usrobot.config import RunConfig, with_time_offset
from usrobot.formats import FormatError
from usrobot.formats.convert import flange_pose_mm
from usrobot.formats.export import load_calibration, plus_image_to_probe
from usrobot.formats.sequence import SequenceWriter, copy_sequence, open_sequence
from usrobot.interfaces import ConfigError, Frame
from usrobot.journal import JournalError
from usrobot.motion import MotionStats, PlannedPath, Trajectory, move_to, plan_path, run_motion
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.outcome import Outcome, reason_of
from usrobot.progress import ProgressLine
from usrobot.runtime import DeviceFactory, Devices, open_devices
from usrobot.servo.telemetry import COLUMNS, INDEX
from usrobot.spatial import SpatialCalibration

log = logging.getLogger(__name__)

SEQUENCE_FILE = "sweep.igs.mha"
JOURNAL_FILE = "sweep.igs.mhd"
SUMMARY_FILE = "sweep.json"
#: which key to name when the trajectory goes too fast for the guard
_SPEED_KEY = {"linear": "sweep.speed_m_s", "tilt": "sweep.speed_deg_s", "validation": "sweep"}


@dataclass
class SweepCalibration:
    """The calibration a sweep records ImageToReference with, and where it came from."""

    calibration: SpatialCalibration
    center_rc: tuple[float, float]
    source: str
    #: the campaign's time offset (its calibration.json ``time_offset_s``); None: no calibration file
    time_offset_s: float | None = None


@dataclass
class SweepOutcome:
    """How a sweep ended; ``path``: the file that holds its frames (None when no frame was recorded)."""

    outcome: Outcome
    message: str
    path: Path | None
    frames: int
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.outcome is Outcome.COMPLETED

    def text(self) -> str:
        s = self.summary
        return (f"sweep: {s['trajectory']}: {self.frames} frames in {s['duration_s']:.1f} s; wrote {self.path} "
                f"(ProbeToReference and ImageToReference per frame, ImageToProbe from {s['calibration']})")

    def stop_line(self) -> str:
        kept = f"{self.frames} frames kept in {self.path}" if self.path is not None else "no frame recorded"
        return f"sweep stopped: {self.outcome}: {self.message}; robot stopped ({kept})"


def sweep_calibration(cfg: RunConfig, calibration: str | None) -> SweepCalibration:
    """``--calibration`` (a campaign's calibration.json or its folder), else the config's initial calibration."""
    if calibration is None:
        return SweepCalibration(cfg.probe.initial_calibration, cfg.probe.center_rc(),
                                f"probe.initial_calibration of {cfg.path}")
    cal = Path(calibration)
    info = load_calibration(cal.parent if cal.name == "calibration.json" else cal)
    size = (info["probe"] or {}).get("image_size_px") or {}
    want = cfg.probe.image_size_px
    if size and (size.get("rows"), size.get("cols")) != (want.rows, want.cols):
        raise ConfigError("probe.image_size_px", f"the calibration is for {size.get('rows')}x{size.get('cols')} px "
                          f"images, the config's probe has {want.rows}x{want.cols}", str(info["path"]))
    return SweepCalibration(info["calibration"], info["center_rc"], str(info["path"]), info["time_offset_s"])


#: A config's offset and its calibration's further apart than this (s) are warned about.
OFFSET_DISAGREEMENT_S = 0.002


def sweep_time_offset(cfg: RunConfig, cal: SweepCalibration) -> RunConfig:
    """The config with the offset the sweep pairs frames at: the config's when set, else the calibration's.

    A campaign that measured the scanner's offset (``campaign.temporal_calibration``) wrote it to its
    calibration.json with the calibration; a sweep recorded with that calibration on the same scanner uses it
    unless the config states its own (then a disagreement over ``OFFSET_DISAGREEMENT_S`` is warned about)."""
    if cal.time_offset_s is None:
        return cfg
    if not cfg.image_source.time_offset_set:
        if cal.time_offset_s == 0.0:  # none measured (or an older campaign's file): nothing to add
            return cfg
        log.warning("sweep: image_source.time_offset_s not set in %s: using the calibration's %+.4f s (%s)",
                    cfg.path, cal.time_offset_s, cal.source)
        return with_time_offset(cfg, cal.time_offset_s)
    if abs(cfg.image_source.time_offset_s - cal.time_offset_s) > OFFSET_DISAGREEMENT_S:
        log.warning("sweep: image_source.time_offset_s %+.4f s of %s differs from the calibration's %+.4f s (%s): "
                    "using the config's", cfg.image_source.time_offset_s, cfg.path, cal.time_offset_s, cal.source)
    return cfg


def preflight(cfg: RunConfig, trajectory: Trajectory, calib: SpatialCalibration) -> PlannedPath:
    """The nominal path of the sweep; ``ConfigError`` (nothing moves) where it would exceed the guard's limits."""
    plan = plan_path(trajectory, calib.ee_T_probe(), cfg.probe.initial_calibration.ee_T_probe())
    s, f = cfg.safety, cfg.path
    key = _SPEED_KEY[cfg.sweep.kind]
    rtol = 1 + 1e-9
    if plan.peak_linear_m_s > s.max_linear_m_s * rtol:
        raise ConfigError(key, f"the sweep moves the flange at up to {plan.peak_linear_m_s * 1e3:.2f} mm/s; "
                          f"safety.max_linear_m_s is {s.max_linear_m_s * 1e3:g} mm/s (the guard would cut it)", f)
    if plan.peak_angular_rad_s > math.radians(s.max_angular_deg_s) * rtol:
        raise ConfigError(key, f"the sweep turns the flange at up to {math.degrees(plan.peak_angular_rad_s):.2f} "
                          f"deg/s; safety.max_angular_deg_s is {s.max_angular_deg_s:g}", f)
    if s.max_workspace_radius_m is not None and plan.max_distance_m > s.max_workspace_radius_m:
        raise ConfigError("sweep", f"the sweep takes the probe {plan.max_distance_m * 1e3:.1f} mm from its start; "
                          f"safety.max_workspace_radius_m is {s.max_workspace_radius_m * 1e3:g} mm", f)
    if plan.max_tilt_rad > math.radians(s.max_tilt_deg):
        raise ConfigError("sweep", f"the sweep tilts the probe {math.degrees(plan.max_tilt_rad):.1f} deg from its "
                          f"start; safety.max_tilt_deg is {s.max_tilt_deg:g}", f)
    return plan


_NO_POINTS = np.full((2, 2), np.nan)  # a sweep does not look for wire sections


class _Recorder:
    """Writes each frame of the sweep with its poses into the durable sequence; shows the progress line."""

    def __init__(self, writer: SequenceWriter, image_to_probe_mm: np.ndarray, expected_frames: int,
                 progress: bool, observer: Observer = NULL_OBSERVER) -> None:
        self.writer = writer
        self.image_to_probe_mm = image_to_probe_mm
        self.expected = max(expected_frames, 1)
        self.bar = ProgressLine("sweep") if progress else None
        self.observer = observer
        self.row = np.full(len(COLUMNS), np.nan)  # the observer's row, reused (observers copy what they keep)
        self.t0: float | None = None

    def __call__(self, frame: Frame, base_T_ee: np.ndarray) -> None:
        probe = flange_pose_mm(base_T_ee)
        try:
            transforms = {"ProbeToReference": probe, "ImageToReference": probe @ self.image_to_probe_mm}
            self.writer.write(frame.image, timestamp_s=frame.timestamp_s, frame_number=frame.index,
                              transforms=transforms)
        except FormatError as exc:
            raise JournalError(f"cannot record frame {len(self.writer)}: {exc.one_line()}") from None
        if self.bar is not None:
            n = len(self.writer)
            self.bar(n, max(self.expected, n + 1), f"{self.writer.frames_on_disk} on disk")
        if self.t0 is None:
            self.t0 = frame.timestamp_s
        self.row[INDEX["t_s"]], self.row[INDEX["frame"]] = frame.timestamp_s - self.t0, frame.index
        self.observer.frame(frame.image, self.row, {"points_px": _NO_POINTS, "n_found": 0, "fused": False,
                                                    "target_px": None, "roi": None, "state": ""})

    def done(self) -> None:
        """The progress line's last state (however the sweep ended)."""
        if self.bar is None:
            return
        n = len(self.writer)
        if n:
            self.bar(n, n, "recorded")
        else:
            self.bar.finish()


def _go_to_start(dev: Devices, cfg: RunConfig, trajectory: Trajectory, ee_T_probe: np.ndarray) -> np.ndarray:
    """Move (guarded transfer) to the sweep's start, declare it to the guard, drive the lead-in; the start pose."""
    start = dev.robot.pose().copy()
    offset = np.asarray(cfg.sweep.start_offset_m, dtype=float)
    start[:3, 3] += offset
    if np.any(offset):
        move_to(dev, start)
    dev.robot.set_reference(start)
    if trajectory.lead_in is not None:
        run_motion(dev, trajectory.lead_in, ee_T_probe, lambda frame, T: None)
    return start


def _close(writer: SequenceWriter) -> str | None:
    """Complete the durable header; the reason when the disk refused (the last checkpoint stays valid)."""
    try:
        writer.close()
    except FormatError as exc:
        return exc.one_line()
    return None


def _pack(out: Path, writer: SequenceWriter, compress: bool, progress: bool) -> tuple[Path | None, str | None]:
    """The durable pair -> ``sweep.igs.mha`` (the pair removed once it is in place); (file, problem)."""
    journal, raw = out / JOURNAL_FILE, writer.data_path
    if writer.frames_on_disk == 0:
        for p in (journal, raw):
            p.unlink(missing_ok=True)
        return None, None
    try:
        copy_sequence(open_sequence(journal), out / SEQUENCE_FILE, compress=compress,
                      progress=ProgressLine("sweep: packing") if progress else None)
    except (FormatError, OSError) as exc:
        why = exc.one_line() if isinstance(exc, FormatError) else str(exc)
        return journal, f"packing into {SEQUENCE_FILE} failed ({why}); the frames are in {journal}"
    journal.unlink()
    raw.unlink()
    return out / SEQUENCE_FILE, None


def run_sweep(
    cfg: RunConfig,
    out: Path,
    *,
    calibration: str | None = None,
    compress: bool = False,
    progress: bool = True,
    devices: DeviceFactory = open_devices,
    observer: Observer = NULL_OBSERVER,
) -> SweepOutcome:
    """Check, move to the start, sweep while recording, stop, pack: see the module docstring.

    ``observer`` (a live view) sees the sweep as a task of kind "sweep" with every recorded frame."""
    if cfg.sweep is None:
        raise ConfigError(
            "sweep", "the config has no sweep: block (the trajectory: docs/configuration.md, usrobot sweep)", cfg.path
        )
    cal = sweep_calibration(cfg, calibration)
    cfg = sweep_time_offset(cfg, cal)
    trajectory = cfg.sweep.trajectory(cal.calibration, cal.center_rc)
    plan = preflight(cfg, trajectory, cal.calibration)
    for name in (SEQUENCE_FILE, JOURNAL_FILE):
        if (out / name).exists():
            raise ConfigError("--out", f"{out} already holds a sweep ({name}); record into a new folder", str(out))
    ee_T_probe = cal.calibration.ee_T_probe()
    stats = MotionStats()
    outcome, message = Outcome.COMPLETED, ""
    fields = {"UsrobotSweep": trajectory.description, "UsrobotImageToProbeFrom": cal.source,
              "UsrobotProbeFrame": "Probe = the robot flange, Reference = the robot base"}
    offset = cfg.image_source.time_offset_s
    if offset:  # the timestamps are content times: say by how much they were moved
        fields["UsrobotTimeOffsetSec"] = f"{offset:.9g}"
    with devices(cfg) as dev:
        writer = SequenceWriter(out / JOURNAL_FILE, compress=False, durable=True, fields=fields)
        expected = round(trajectory.duration_s / dev.source.frame_period_s)
        record = _Recorder(writer, plus_image_to_probe(cal.calibration, cal.center_rc), expected, progress, observer)
        observer.task_started({"kind": "sweep", "pose_index": None, "n_poses": None, "servo_model": cal.source,
                               "target_px": None, "theta_u_deg": None})
        try:
            _go_to_start(dev, cfg, trajectory, ee_T_probe)
            run_motion(dev, trajectory, ee_T_probe, record, stats)
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            outcome, message = reason_of(exc)
            if outcome is Outcome.EXCEPTION:
                log.debug("sweep exception", exc_info=True)
        finally:
            record.done()
            problem = _close(writer)
            observer.task_ended({"reason": outcome, "message": message or f"{len(writer)} frames recorded",
                                 "iterations": len(writer)})
        simulated = dev.clock.simulated
    if problem is not None and outcome is Outcome.COMPLETED:
        outcome, message = Outcome.JOURNAL, problem
    path, pack_problem = _pack(out, writer, compress, progress)
    if pack_problem is not None and outcome is Outcome.COMPLETED:
        outcome, message = Outcome.JOURNAL, pack_problem
    summary = {
        "outcome": str(outcome), "message": message, "trajectory": trajectory.description,
        "kind": cfg.sweep.kind, "calibration": cal.source, "file": str(path) if path else None,
        "frames": writer.frames_on_disk, "stale_frames_dropped": stats.stale_frames, "time_offset_s": offset,
        "duration_s": (stats.end_s - stats.start_s) if math.isfinite(stats.start_s) else 0.0,
        "clock": "simulated" if simulated else "wall",
        "planned": {"peak_linear_m_s": plan.peak_linear_m_s,
                    "peak_angular_deg_s": math.degrees(plan.peak_angular_rad_s),
                    "max_distance_m": plan.max_distance_m, "max_tilt_deg": math.degrees(plan.max_tilt_rad),
                    "end_translation_m": plan.end_ee0_T_ee[:3, 3].tolist(),
                    "end_rotation_deg": np.degrees(geo.theta_u(plan.end_ee0_T_ee[:3, :3])).tolist()},
    }
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return SweepOutcome(outcome, message, path, writer.frames_on_disk, summary)
