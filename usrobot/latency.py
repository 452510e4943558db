"""``usrobot latency CONFIG --out DIR``: the scanner's time offset measured with the robot (temporal calibration).

The robot moves the probe sinusoidally along its lateral axis (probe y, the image columns) over the phantom,
through the safety guard, for a few periods; every frame's wire sections give the video signal (their mean column
by frame stamp), every pose reading the robot signal (the flange position on the motion axis by its read time).
As PLUS's TemporalCalibrationAlgo does against a tracker, both are normalised (zero mean, unit std), the robot
signal is interpolated at the frame stamps shifted by a trial offset, and the offset that maximises the
correlation is searched coarsely over +-0.5 s in frame-period steps, then in 1 ms steps (with a parabola through
the best three), the sign of the correlation fitted too (the image column falls when the probe moves along +y).

``DIR/latency.json``: ``time_offset_s`` in PLUS's convention (time of the image content = frame stamp + offset,
negative for a late scanner), ``std_s`` (spread of the per-period estimates), ``n_periods``, ``video_swing_px``,
``robot_swing_m``, ``correlation``, ``sign``; ``DIR/latency.png``: both signals aligned.

Refused up front (``ConfigError``, exit 2, nothing moves): a requested swing under ``MIN_SWING_PX``, fewer than
``MIN_PERIODS`` periods or more than ``MAX_MOTION_S`` of motion, a motion the guard's limits would cut (speed,
workspace sphere), sections not both in view at the start or leaving the image on the swing. Refused after the
motion (exit 1): a measured swing under ``MIN_SWING_PX`` or a correlation under ``MIN_CORRELATION``.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from usrobot import geometry as geo
from usrobot.config import RunConfig
from usrobot.frames import FrameReader
from usrobot.interfaces import ConfigError
from usrobot.motion import Trajectory, plan_path
from usrobot.outcome import Outcome, reason_of
from usrobot.runtime import DeviceFactory, Devices, open_devices
from usrobot.vision import PointExtractor, PointsResult

log = logging.getLogger(__name__)

RESULT_FILE = "latency.json"
PLOT_FILE = "latency.png"
#: The wire sections must swing at least this far (peak to peak, px): below it the pixel noise of the extractor
#: (~0.3 px) is more than ~1 % of the signal and the offset's error grows past the 2 ms target.
MIN_SWING_PX = 30.0
#: The aligned signals must correlate at least this well: less means the sections were lost, mislabelled or the
#: motion did not reach the image (a sinusoid against itself with the extractor's noise gives > 0.99).
MIN_CORRELATION = 0.95
#: Offsets searched: +-0.5 s (the coarse search in frame-period steps), then 1 ms steps around the best.
SEARCH_S = 0.5
FINE_STEP_S = 0.001
#: At least this many periods, within at most this much motion.
MIN_PERIODS = 5
MAX_MOTION_S = 15.0
#: Default swing (peak to peak, px of ``probe.initial_calibration``), period and number of periods: the period
#: is over 2 x (the search span + the largest offset, 0.4 s), so that no sign-flipped half period is in range.
DEFAULT_SWING_PX = 60.0
DEFAULT_PERIOD_S = 2.4
DEFAULT_PERIODS = 6
#: The swing must keep both sections this far (px) inside the image.
EDGE_MARGIN_PX = 20.0
#: Frames read at the start, before moving, for one that shows both sections (else refused).
START_TRIES = 5


@dataclass(frozen=True)
class LatencyMotion:
    """The periodic motion: ``amplitude_m`` along the probe's y axis, ``periods`` sinusoids of ``period_s``.

    ``side`` 0: about the start, ``A sin(w t)``; +-1: to one side of it only, ``side A (1 - cos(w t))`` (the same
    peak-to-peak swing, for sections near a side of the image: ``_check_view``)."""

    amplitude_m: float
    period_s: float
    periods: int
    swing_px: float  #: the requested peak-to-peak swing, in ``probe.initial_calibration`` pixels
    side: float = 0.0

    @property
    def duration_s(self) -> float:
        return self.period_s * self.periods

    def twist_probe(self, t: float) -> np.ndarray:
        """Probe-frame twist at ``t`` s: position ``A sin(w t)`` along y (one-sided: ``side A (1 - cos(w t))``)."""
        w = 2 * math.pi / self.period_s
        rate = self.side * math.sin(w * t) if self.side else math.cos(w * t)
        v = self.amplitude_m * w * rate if 0.0 <= t <= self.duration_s else 0.0
        return np.array([0.0, v, 0.0, 0.0, 0.0, 0.0])

    def trajectory(self) -> Trajectory:
        swing = (f"+-{self.amplitude_m * 1e3:.2f} mm" if not self.side else
                 f"0 to {self.side * 2 * self.amplitude_m * 1e3:+.2f} mm")  # fmt: skip
        text = f"{swing} along the probe's y axis, {self.periods} periods of {self.period_s:g} s"
        return Trajectory(self.duration_s, self.twist_probe, text)


def plan_motion(cfg: RunConfig, swing_px: float = DEFAULT_SWING_PX, period_s: float = DEFAULT_PERIOD_S,
                periods: int = DEFAULT_PERIODS) -> LatencyMotion:
    """The motion for a swing of ``swing_px`` (initial calibration's Sy); ``ConfigError`` where it cannot do."""
    f = cfg.path
    if swing_px < MIN_SWING_PX:
        raise ConfigError("--swing-px", f"a swing of {swing_px:g} px is under {MIN_SWING_PX:g} px: the offset "
                          f"would drown in pixel noise; ask for at least {MIN_SWING_PX:g} px", f)
    if periods < MIN_PERIODS or period_s * periods > MAX_MOTION_S + 1e-9:
        raise ConfigError("--periods", f"{periods} periods of {period_s:g} s: need at least {MIN_PERIODS} "
                          f"periods within {MAX_MOTION_S:g} s", f)
    if period_s < 2 * SEARCH_S:
        raise ConfigError("--period-s", f"a period of {period_s:g} s is under {2 * SEARCH_S:g} s: the offset search "
                          f"over +-{SEARCH_S:g} s would see two peaks", f)
    motion = LatencyMotion(swing_px / 2 * cfg.probe.initial_calibration.sy_m_per_px, period_s, periods, swing_px)
    _check_limits(cfg, motion)
    return motion


def _check_limits(cfg: RunConfig, motion: LatencyMotion) -> None:
    """``ConfigError`` (nothing moves) where the guard would cut the motion: speed, the workspace sphere."""
    calib = cfg.probe.initial_calibration
    plan = plan_path(motion.trajectory(), calib.ee_T_probe(), calib.ee_T_probe())
    s, f = cfg.safety, cfg.path
    if plan.peak_linear_m_s > s.max_linear_m_s:
        raise ConfigError("--period-s", f"the motion moves the flange at up to {plan.peak_linear_m_s * 1e3:.2f} mm/s; "
                          f"safety.max_linear_m_s is {s.max_linear_m_s * 1e3:g} mm/s: lengthen the period or lower "
                          f"the swing", f)
    reach = 2 * motion.amplitude_m  # the sinusoid starts at 0 and swings +-A; the guard's ramps may drift it a bit
    if s.max_workspace_radius_m is not None and reach > s.max_workspace_radius_m:
        raise ConfigError("--swing-px", f"the motion may take the probe {reach * 1e3:.1f} mm from its start; "
                          f"safety.max_workspace_radius_m is {s.max_workspace_radius_m * 1e3:g} mm", f)


@dataclass
class Signals:
    """What the motion recorded: frame stamps and the sections' mean column; pose read times and positions."""

    t_video: list[float] = field(default_factory=list)
    video_px: list[float] = field(default_factory=list)
    t_robot: list[float] = field(default_factory=list)
    robot_m: list[float] = field(default_factory=list)
    frames: int = 0
    motion: LatencyMotion | None = None  #: the motion driven (its swing lowered to fit the image, if allowed)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (np.asarray(self.t_video), np.asarray(self.video_px), np.asarray(self.t_robot),
                np.asarray(self.robot_m))


def _mean_col(res: PointsResult) -> float:
    """The sections' mean column, NaN unless both points are there (fused ones count: their mean is right)."""
    pts = res.points_px
    return float(np.mean(pts[:, 1])) if np.all(np.isfinite(pts)) else math.nan


def _check_view(cfg: RunConfig, res: PointsResult, motion: LatencyMotion, fit: bool = False) -> LatencyMotion:
    """The motion to drive, or a ``ConfigError`` before moving (sections not both in view, a swing leaving the image).

    ``fit`` (the campaign's phase): a swing that would leave the image is lowered to the largest that stays in it,
    if that is still ``MIN_SWING_PX`` (the sections near a side of the image, where the campaign's poses servo them
    away from anyway); else the swing goes to the image's far side only (``LatencyMotion.side``: the probe along
    +y moves the sections to lower columns through the initial calibration), lowered to fit there if need be."""
    if not math.isfinite(_mean_col(res)):
        raise ConfigError("probe", "the wire sections are not both in view at the start: move the probe over the "
                          "phantom's crossing wires first", cfg.path)
    cols = res.points_px[:, 1]
    half = motion.swing_px  # half the swing, doubled: the true scale may be finer than the initial guess
    width = cfg.probe.image_size_px.cols
    left, right = cols.min() - EDGE_MARGIN_PX, width - EDGE_MARGIN_PX - cols.max()
    room = min(left, right)
    if room >= half:
        return motion
    far = max(left, right) / 2  # one-sided: the whole swing (doubled) toward the far side
    swing = room if room >= MIN_SWING_PX else min(far, motion.swing_px)
    if fit and swing >= MIN_SWING_PX:
        side = 0.0 if room >= MIN_SWING_PX else (1.0 if right < left else -1.0)
        log.info("temporal calibration: swing %s %.0f px (asked %g): the sections (columns %.0f-%.0f) stay in the "
                 "image", "to one side," if side else "lowered to", swing, motion.swing_px, cols.min(), cols.max())
        return replace(motion, amplitude_m=motion.amplitude_m * swing / motion.swing_px, swing_px=float(swing),
                       side=side)  # fmt: skip
    raise ConfigError("--swing-px", f"a swing of {motion.swing_px:g} px would take the sections (columns "
                      f"{cols.min():.0f}-{cols.max():.0f}) out of the image: lower the swing or centre them",
                      cfg.path)


def record_motion(
    dev: Devices, cfg: RunConfig, motion: LatencyMotion, extract: PointExtractor, fit: bool = False
) -> Signals:
    """Check the start frame, then drive the motion through the guard, one twist per frame; the signals.

    The motion axis is the probe's y axis at the start (base frame); each pose reading is projected on it. ``fit``:
    a swing that would leave the image is lowered (``_check_view``)."""
    robot, clock = dev.robot, dev.clock
    frames = FrameReader(dev)
    ee_T_probe = cfg.probe.initial_calibration.ee_T_probe()
    W = geo.twist_transform(ee_T_probe)
    res = extract(frames.read().image)
    for _ in range(START_TRIES - 1):  # one frame may miss a section (speckle, fused): the next ones may not
        if math.isfinite(_mean_col(res)):
            break
        res = extract(frames.read().image)
    motion = _check_view(cfg, res, motion, fit)
    start = robot.pose().copy()
    robot.set_reference(start)
    base_T_probe0 = start @ ee_T_probe
    axis, origin = base_T_probe0[:3, 1].copy(), base_T_probe0[:3, 3].copy()
    sig = Signals(motion=motion)
    t0 = clock.now()
    try:
        while clock.now() - t0 < motion.duration_s:
            robot.check_enabled()
            frame = frames.read()
            t_pose, T = clock.now(), robot.pose()
            res = extract(frame.image, res)
            sig.frames += 1
            sig.t_video.append(frame.timestamp_s)
            sig.video_px.append(_mean_col(res))
            sig.t_robot.append(t_pose)
            sig.robot_m.append(float(((T @ ee_T_probe)[:3, 3] - origin) @ axis))
            robot.command(W @ motion.twist_probe(clock.now() - t0), "ee")
    finally:
        robot.stop()
    return sig


# -- the estimate ------------------------------------------------------------------------------------------------
def _normalised(x: np.ndarray) -> np.ndarray:
    sd = float(np.std(x))
    return (x - np.mean(x)) / sd if sd > 0 else x - np.mean(x)


def correlation_at(offset_s: float, t_video: np.ndarray, video: np.ndarray, t_robot: np.ndarray,
                   robot: np.ndarray) -> float:
    """Correlation of the video samples with the robot signal at the frame stamps + ``offset_s`` (overlap only)."""
    t = t_video + offset_s
    keep = (t >= t_robot[0]) & (t <= t_robot[-1])
    if keep.sum() < 8:
        return 0.0
    v = _normalised(video[keep])
    r = _normalised(np.interp(t[keep], t_robot, robot))
    return float(np.mean(v * r))


def _best(offsets: np.ndarray, t_video: np.ndarray, video: np.ndarray, t_robot: np.ndarray, robot: np.ndarray,
          sign: float) -> tuple[float, float]:
    """The offset of ``offsets`` maximising ``sign`` x correlation, refined by a parabola; (offset, its correlation)."""
    c = np.array([sign * correlation_at(o, t_video, video, t_robot, robot) for o in offsets])
    i = int(np.argmax(c))
    best = float(offsets[i])
    if 0 < i < len(c) - 1:
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        if den < 0:
            best += 0.5 * (c[i - 1] - c[i + 1]) / den * float(offsets[i + 1] - offsets[i])
    return best, correlation_at(best, t_video, video, t_robot, robot)


@dataclass(frozen=True)
class OffsetEstimate:
    """The estimated time offset (image content time = frame stamp + ``offset_s``) and how well it is known."""

    offset_s: float
    correlation: float  #: signed: negative when the image signal moves against the robot's
    per_period_s: tuple[float, ...]

    @property
    def sign(self) -> int:
        return 1 if self.correlation >= 0 else -1

    @property
    def std_s(self) -> float:
        p = self.per_period_s
        return float(np.std(p, ddof=1)) if len(p) > 1 else math.nan


def estimate_offset(t_video: np.ndarray, video: np.ndarray, t_robot: np.ndarray, robot: np.ndarray,
                    frame_period_s: float, period_s: float) -> OffsetEstimate:
    """Coarse search over +-``SEARCH_S`` in frame periods (both signs), fine 1 ms search; per-period estimates."""
    ok = np.isfinite(video)
    tv, v = t_video[ok], video[ok]
    coarse = np.arange(-SEARCH_S, SEARCH_S + 1e-9, frame_period_s)
    c = np.array([correlation_at(o, tv, v, t_robot, robot) for o in coarse])
    i = int(np.argmax(np.abs(c)))
    sign = 1.0 if c[i] >= 0 else -1.0
    fine = np.arange(coarse[i] - frame_period_s, coarse[i] + frame_period_s + 1e-9, FINE_STEP_S)
    offset, corr = _best(fine, tv, v, t_robot, robot, sign)
    per: list[float] = []
    t_start = float(tv[0]) if len(tv) else 0.0
    near = np.arange(offset - 2 * frame_period_s, offset + 2 * frame_period_s + 1e-9, FINE_STEP_S)
    # a period counts when its frames span it (the last one ends a frame early)
    for k in range(int((float(tv[-1]) - t_start) / period_s + 0.05) if len(tv) else 0):
        m = (tv >= t_start + k * period_s) & (tv < t_start + (k + 1) * period_s)
        if m.sum() >= 8:
            per.append(_best(near, tv[m], v[m], t_robot, robot, sign)[0])
    return OffsetEstimate(offset, corr, tuple(per))


# -- the command -------------------------------------------------------------------------------------------------
@dataclass
class LatencyOutcome:
    """How ``usrobot latency`` ended: the outcome, its one-line message, what it wrote."""

    outcome: Outcome
    message: str
    result: dict[str, Any] = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.outcome is Outcome.COMPLETED

    def text(self) -> str:
        r = self.result
        return (f"latency: time_offset_s {r['time_offset_s']:+.4f} s (+-{r['std_s'] * 1e3:.2f} ms over "
                f"{r['n_periods']} periods; correlation {r['correlation']:.4f}, sign {r['sign']:+d}, swing "
                f"{r['video_swing_px']:.1f} px / {r['robot_swing_m'] * 1e3:.2f} mm)")


def _swing(x: np.ndarray) -> float:
    """Peak-to-peak of a signal, robust to a few outliers (the 1st to the 99th percentile)."""
    x = x[np.isfinite(x)]
    return float(np.percentile(x, 99) - np.percentile(x, 1)) if len(x) else 0.0


def summarise(sig: Signals, motion: LatencyMotion, frame_period_s: float) -> dict[str, Any]:
    """The estimate and what it came from, as written to ``latency.json``."""
    tv, v, tr, r = sig.arrays()
    est = estimate_offset(tv, v, tr, r, frame_period_s, motion.period_s)
    return {
        "time_offset_s": est.offset_s, "std_s": est.std_s, "n_periods": len(est.per_period_s),
        "per_period_s": list(est.per_period_s), "video_swing_px": _swing(v), "robot_swing_m": _swing(r),
        "correlation": abs(est.correlation), "sign": est.sign,
        "frames": sig.frames, "frames_with_sections": int(np.isfinite(v).sum()), "motion_s": motion.duration_s,
        "motion": motion.trajectory().description,
        "convention": "PLUS LocalTimeOffsetSec: image content time = frame stamp + time_offset_s",
    }


def _refusal(result: dict[str, Any], swing_key: str = "--swing-px") -> str | None:
    """Why the estimate is not to be used (one line saying what to change), or None."""
    if result["video_swing_px"] < MIN_SWING_PX:
        return (f"the sections swung {result['video_swing_px']:.1f} px, under {MIN_SWING_PX:g} px: raise {swing_key} "
                f"(or check probe.initial_calibration's scale)")
    if result["correlation"] < MIN_CORRELATION:
        return (f"the signals correlate {result['correlation']:.3f} at best, under {MIN_CORRELATION:g}: the sections "
                f"were lost or mislabelled; check the image and the vision: block")
    return None


def _plot(sig: Signals, result: dict[str, Any], path: Path) -> None:
    """Both signals normalised, the video one shifted by the offset (and the fitted sign) onto the robot's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tv, v, tr, r = sig.arrays()
    ok = np.isfinite(v)
    t0 = float(tr[0])
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(tr - t0, _normalised(r), label="robot: position on the motion axis (pose read time)")
    ax.plot(tv[ok] + result["time_offset_s"] - t0, result["sign"] * _normalised(v[ok]), ".", ms=3,
            label=f"video: sections' mean column x {result['sign']:+d} at stamp {result['time_offset_s']:+.4f} s")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("normalised")
    ax.set_title(f"temporal calibration: offset {result['time_offset_s'] * 1e3:+.1f} ms, "
                 f"correlation {result['correlation']:.4f}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def measure_latency(dev: Devices, cfg: RunConfig, motion: LatencyMotion, out: Path,
                    swing_key: str = "--swing-px", fit_swing: bool = False) -> LatencyOutcome:
    """Move and record on open devices, estimate, write ``out/latency.json`` and the plot; refused or not.

    ``swing_key`` names the setting a too-small swing asks to raise (the flag, or the campaign's key); ``fit_swing``
    lowers a swing that would leave the image (the campaign's phase). A stop cause (the guard, a fault, a signal)
    and a ``ConfigError`` of the start frame are raised, the arm stopped."""
    sig = record_motion(dev, cfg, motion, PointExtractor(cfg.vision), fit_swing)
    result = summarise(sig, sig.motion or motion, dev.source.frame_period_s)
    why = _refusal(result, swing_key)
    result["refused"] = why
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULT_FILE).write_text(json.dumps(result, indent=2) + "\n")
    _plot(sig, result, out / PLOT_FILE)
    if why is not None:
        return LatencyOutcome(Outcome.NOT_CONVERGED, why, result)
    return LatencyOutcome(Outcome.COMPLETED, "", result)


def run_latency(cfg: RunConfig, out: Path, *, swing_px: float = DEFAULT_SWING_PX, period_s: float = DEFAULT_PERIOD_S,
                periods: int = DEFAULT_PERIODS, devices: DeviceFactory = open_devices) -> LatencyOutcome:
    """Plan (refused up front when it cannot do), move and record, estimate, write: see the module docstring."""
    motion = plan_motion(cfg, swing_px, period_s, periods)
    out.mkdir(parents=True, exist_ok=True)
    with devices(cfg) as dev:
        try:
            return measure_latency(dev, cfg, motion, out)
        except ConfigError:
            raise
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            outcome, message = reason_of(exc)
            if outcome is Outcome.EXCEPTION:
                log.debug("latency exception", exc_info=True)
            return LatencyOutcome(outcome, message)
