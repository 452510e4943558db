"""The crossing check: a converged pose is a sample only when its image plane holds the wires' crossing.

Not just a blob on the target: the plane must pass through the crossing.

At the crossing the two wire sections fuse into one blob, and one blob is also what a single section looks
like when the other is out of the image: only a motion tells them apart. For a pure translation of the probe
by ``z`` along its image normal, each wire's section moves in the image by ``z (u_x / u_z, u_y / u_z)`` (``u``
the wire's direction in the probe frame: eq. (3)'s ``a``, ``b``), so the sections' separation ``s = P2 - P1`` is
affine in ``z`` and zero only where the plane holds the crossing.

The check (``CrossingChecker.check``), after the servo task has converged and held:

1. step the flange along the image normal (the servo calibration's) by ``+h``, stop, measure the two sections
   over a few still frames; then the same at ``-h``. The frames are read without tracking history, so a single
   blob is a failure whatever it is. ``h`` aims at ``separation_px`` of predicted separation (the estimated
   wires seen through the servo's calibration), within ``min_step_m`` .. ``max_step_m``;
2. each end must show two separate sections; they must be on opposite sides at the two ends (the crossing lies
   between them), move apart along the direction the estimated wires predict (within ``MAX_ANGLE_DEG``, rate
   within a factor ``MAX_RATE_RATIO``: the estimates and the rough scales are approximate), and the two ends
   interpolated at the held pose must agree with what the servo held there: separation within twice the
   convergence tolerance, midpoint within it;
3. the sample: with ``correct``, the crossing itself: the point of the segment between the two measured ends
   where the interpolated separation is zero (pose and pixel interpolated linearly; exact for straight wires
   and a pure translation, whatever the calibration: the plane then holds the crossing, as eq. (2) assumes);
   else the held pose and pixel.

Every motion goes through the safety guard (``usrobot.motion.guarded_move``: a command per frame, ``stop`` on
every way out); the envelope is the campaign's (no new reference is declared). The probe ends on the crossing
(passed, corrected) or at the held pose: the sections fused as the servo task's tracker left them, and the next
pose's task starts from there with that tracker (started from two separate sections, the next approach would
fuse them in fast motion, where the tracking can lose one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from usrobot.config import CrossingCheckConfig, ServoConfig
from usrobot.frames import FrameReader
from usrobot.motion import MoveLaw, guarded_move
from usrobot.servo.estimator import LineEstimator, points_to_base
from usrobot.servo.result import ServoResult, average_pose
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import PointExtractor
from usrobot.vision.params import VisionParams

if TYPE_CHECKING:
    from usrobot.runtime import Devices

#: Frames grabbed after the stop before measuring (the arm settles), and frames averaged per end.
SETTLE_FRAMES = 1
MEASURE_FRAMES = 2
#: The step's proportional law: this fraction of the remaining offset per frame period (saturated and ramped
#: by the guard), until within ``STEP_TOLERANCE_M`` (the measured pose is what counts, not reaching the target)
#: or ``STEP_TIMEOUT_S``.
STEP_GAIN_PER_PERIOD = 0.8
STEP_TOLERANCE_M = 2e-4
#: The way back (onto the crossing, or to the held pose) ends this close (m): the sections one blob again.
RETURN_TOLERANCE_M = 2e-5
STEP_TIMEOUT_S = 3.0
#: Still one blob at an end: the step grows by this factor (up to ``max_step_m``) before that counts as a failure.
STEP_GROWTH = 1.6
#: Largest angle between the measured and the predicted change of separation, and largest ratio of their
#: lengths (either way), when predicted from the wire estimates (until a check passed: the estimates and the
#: rough calibration's scales are approximate, the first poses' estimates far off) and from the chords of the
#: checks before (tighter: the same wires, measured).
MAX_ANGLE_DEG = {False: 90.0, True: 30.0}
MAX_RATE_RATIO = {False: 5.0, True: 2.0}
#: Each end's frames are searched around the held pixel, this many times the predicted displacement of the
#: sections plus this margin (px) either way.
WINDOW_FACTOR = 3.0
WINDOW_MARGIN_PX = 40.0
#: A wire estimate closer than this to the image plane (|u_z|) predicts nothing.
MIN_UZ = 1e-3


@dataclass
class CrossingCheck:
    """What the check found.

    ``ok`` and why not (``message``), the sample to record (``base_T_ee``, ``pixel_rc``) and the figures journaled
    with it (``record``)."""

    ok: bool
    message: str
    record: dict[str, Any] = field(default_factory=dict)
    base_T_ee: np.ndarray | None = None
    pixel_rc: np.ndarray | None = None


@dataclass(frozen=True)
class _Step:
    """The step's geometry.

    The held pose and pixel, the image normal (base frame), each section's predicted image motion per metre along
    it (px), and the step length either way (m)."""

    T0: np.ndarray
    m0: np.ndarray
    normal: np.ndarray
    rates: np.ndarray
    h: float
    learned: bool  #: the prediction comes from measured chords (else from the wire estimates)


@dataclass
class _End:
    """One end of the step: the mean pose and the mean section pixels (ordered as predicted)."""

    base_T_ee: np.ndarray
    points_px: np.ndarray | None
    problem: str = ""
    single: bool = False  #: the problem is one blob


def _rates(directions_base: np.ndarray, base_R_probe: np.ndarray, calibration: SpatialCalibration) -> np.ndarray | None:
    """Each section's image motion per metre of probe motion along its normal; None when a wire lies in the plane.

    (2, 2), px as (row, col), for wires of these base-frame directions, through the calibration's scales."""
    rates = []
    for d in directions_base:
        u = base_R_probe.T @ d
        if abs(u[2]) < MIN_UZ * float(np.linalg.norm(u)):
            return None
        rates.append([u[0] / u[2] / calibration.sx_m_per_px, u[1] / u[2] / calibration.sy_m_per_px])
    return np.array(rates)


class CrossingChecker:
    """The campaign's crossing checks (module docstring), configured once.

    It keeps what its passed checks measured: at each, each wire's section at both ends, so the wire's chord in
    the base frame (seen through the calibration of the time the prediction is made). The wires' directions
    for the next prediction (how the sections will move apart, and which is which) come from these chords,
    once there is one: the servo's on-line estimates (eqs. 10-15) are the prior of the first check only; they
    wander when the sections' labels get mixed. The chords are fed to those estimators too.
    """

    def __init__(self, cfg: CrossingCheckConfig, vision: VisionParams, center_rc: tuple[float, float]) -> None:
        self.cfg, self.vision = cfg, vision
        self.extract = PointExtractor(vision)
        self.center = np.asarray(center_rc, dtype=float)
        #: per passed check: its two ends' (mean pose, (2, 2) section pixels P1, P2)
        self.measured: list[tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]] = []

    def wire_directions(self, calibration: SpatialCalibration) -> np.ndarray | None:
        """(2, 3) unit base-frame directions of the wires from the chords measured so far (None: none yet)."""
        if not self.measured:
            return None
        total = np.zeros((2, 3))
        for (Tp, Pp), (Tm, Pm) in self.measured:
            chord = self._points(Tp, Pp, calibration) - self._points(Tm, Pm, calibration)
            total += chord / np.linalg.norm(chord, axis=1, keepdims=True)
        return total / np.linalg.norm(total, axis=1, keepdims=True)

    def _points(self, T: np.ndarray, px: np.ndarray, calibration: SpatialCalibration) -> np.ndarray:
        return points_to_base(calibration.pixels_to_probe(px, self.center), T @ calibration.ee_T_probe())

    def check(
        self,
        dev: Devices,
        calibration: SpatialCalibration,
        estimators: list[LineEstimator],
        res: ServoResult,
        servo: ServoConfig,
    ) -> CrossingCheck:
        """Step along the image normal either way from the pose ``res`` held, and judge.

        ``res`` was servoed with ``calibration`` and ``servo``'s tolerance. A single blob at either end makes the
        step grow (``STEP_GROWTH``, up to ``max_step_m``) and both ends be measured again before it counts as a
        failure. The probe then goes back: onto the crossing the check measured (passed) or to the held pose
        (failed), where the sections are one blob again, as the servo task's tracker left them (the next task
        starts from there). A passed check is kept (class docstring)."""
        cfg, clock = self.cfg, dev.clock
        t0 = clock.now()
        T0 = np.asarray(res.held_base_T_ee, dtype=float)
        R_probe = (T0 @ calibration.ee_T_probe())[:3, :3]
        learned = self.wire_directions(calibration)
        dirs = learned if learned is not None else np.stack([e.direction_base() for e in estimators])
        rates = _rates(dirs, R_probe, calibration)
        if rates is None:
            return CrossingCheck(False, "crossing check: a wire estimate lies in the image plane: nothing to predict")
        rate = float(np.linalg.norm(rates[1] - rates[0]))
        h = float(np.clip(cfg.separation_px / max(rate, 1e-9), cfg.min_step_m, cfg.max_step_m))
        m0 = np.asarray(res.held_pixel_rc, dtype=float)
        frames = FrameReader(dev, servo.max_lost_frames)
        record: dict[str, Any] = {"prediction": "measured chords" if learned is not None else "wire estimates"}
        while True:
            ends, problem, single = self._ends(dev, frames, T0, R_probe[:, 2], m0, rates, h)
            if not (single and h < cfg.max_step_m):
                break
            h = min(h * STEP_GROWTH, cfg.max_step_m)  # still one blob at an end: the sections may not be apart yet
        record["step_mm"] = h * 1e3
        if not problem:
            step = _Step(T0, m0, R_probe[:, 2], rates, h, learned is not None)
            check = _judge(ends[0], ends[1], step, servo.convergence.tolerance_px, cfg.correct, record)
        else:
            check = CrossingCheck(False, problem, record)
        if check.ok:
            self._learn(ends, calibration, estimators)
        back = check.base_T_ee if check.ok and cfg.correct else T0
        _step(dev, frames, T0, back[:3, 3], RETURN_TOLERANCE_M)
        record["time_s"] = clock.now() - t0
        return check

    def _ends(
        self,
        dev: Devices,
        frames: FrameReader,
        T0: np.ndarray,
        normal: np.ndarray,
        m0: np.ndarray,
        rates: np.ndarray,
        h: float,
    ) -> tuple[list[_End], str, bool]:
        """Both ends of a step of ``h`` (+h first); else the ends so far, the first problem, whether one blob.

        One blob on either side counts: which side the sections part first depends on their shape, the speckle and
        how far the held plane rests from the crossing."""
        ends: list[_End] = []
        for sign in (1.0, -1.0):
            reached = _step(dev, frames, T0, T0[:3, 3] + sign * h * normal)
            end = _measure(dev, frames, self.extract, m0, m0 + sign * h * rates)
            if not reached and not end.problem:
                end.problem = f"the step did not reach {sign * h * 1e3:+.2f} mm within {STEP_TIMEOUT_S:g} s"
            if end.problem:
                where = f"crossing check at {sign * h * 1e3:+.2f} mm along the image normal"
                return ends, f"{where}: {end.problem}", end.single
            ends.append(end)
        return ends, "", False

    def _learn(self, ends: list[_End], calibration: SpatialCalibration, estimators: list[LineEstimator]) -> None:
        """Keep the passed check's ends; feed their sections to the wire estimators (eqs. 13-14)."""
        plus, minus = ends
        self.measured.append(((plus.base_T_ee, plus.points_px), (minus.base_T_ee, minus.points_px)))
        for end in ends:
            for est, p in zip(estimators, self._points(end.base_T_ee, end.points_px, calibration), strict=True):
                est.update(p)


def _step(
    dev: Devices, frames: FrameReader, T0: np.ndarray, target: np.ndarray, tolerance_m: float = STEP_TOLERANCE_M
) -> bool:
    """Translate the flange to ``target`` (base frame) with ``T0``'s orientation; False when not there in time.

    ``guarded_move``, one command per frame, within the campaign's envelope and ``STEP_TIMEOUT_S``."""
    law = MoveLaw(STEP_GAIN_PER_PERIOD / dev.source.frame_period_s, tolerance_m, None, STEP_TIMEOUT_S)
    goal = T0.copy()
    goal[:3, 3] = target
    return guarded_move(dev, goal, law, frames, transfer=False)


def _window(shape: tuple[int, ...], m0: np.ndarray, predicted: np.ndarray) -> tuple[int, int, int, int]:
    """The part of the frame searched at one end: around the held pixel, not the whole frame.

    ``WINDOW_FACTOR`` times the predicted displacement plus ``WINDOW_MARGIN_PX``: other bright things in the
    image, such as another string, are not the sections."""
    half = WINDOW_FACTOR * float(np.max(np.linalg.norm(predicted - m0, axis=1))) + WINDOW_MARGIN_PX
    r0, c0 = (max(math.floor(m0[k] - half), 0) for k in range(2))
    r1, c1 = (min(math.ceil(m0[k] + half) + 1, shape[k]) for k in range(2))
    return r0, r1, c0, c1


def _measure(
    dev: Devices, frames: FrameReader, extract: PointExtractor, m0: np.ndarray, predicted: np.ndarray
) -> _End:
    """Still frames at one end: the two sections near the held pixel, labelled by the nearer prediction.

    Read without tracking history. A frame whose content was imaged before the step ended (a late scanner's, by
    the image source's ``time_offset_s``) is not still: skipped."""
    at_rest_s = dev.clock.now()
    for _ in range(SETTLE_FRAMES):
        frames.grab()
    pts, poses = [], []
    while len(poses) < MEASURE_FRAMES:
        frame = frames.grab()
        if frame is None or frame.timestamp_s < at_rest_s:
            continue
        image = frame.image
        poses.append(frames.pose(frame))
        r0, r1, c0, c1 = _window(image.shape, m0, predicted)
        res = extract(np.ascontiguousarray(image[r0:r1, c0:c1]))
        if res.n_found < 2 or res.fused:
            seen = "no section" if res.n_found == 0 else "one blob"
            return _End(average_pose(poses), None, f"{seen}, not two separate sections: the image plane is not "
                        "at the wires' crossing (one section only, the other out of the image or the plane?)",
                        single=res.n_found > 0)  # fmt: skip
        p = np.asarray(res.points_px, dtype=float) + np.array([r0, c0], dtype=float)
        straight = np.linalg.norm(p - predicted, axis=1).sum()
        swapped = np.linalg.norm(p[::-1] - predicted, axis=1).sum()
        pts.append(p if straight <= swapped else p[::-1])
    return _End(average_pose(poses), np.mean(pts, axis=0))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))


def _judge(
    plus: _End, minus: _End, step: _Step, tolerance_px: float, correct: bool, record: dict[str, Any]
) -> CrossingCheck:
    """The tests of step 2 on the two measured ends, and the sample of step 3."""
    T0, m0, normal, rates = step.T0, step.m0, step.normal, step.rates
    Pp, Pm = plus.points_px, minus.points_px
    assert Pp is not None and Pm is not None
    s_p, s_m = Pp[1] - Pp[0], Pm[1] - Pm[0]
    tp, tm = plus.base_T_ee[:3, 3], minus.base_T_ee[:3, 3]
    seg = tp - tm
    ds = s_p - s_m
    mid_p, mid_m = Pp.mean(axis=0), Pm.mean(axis=0)
    lam0 = float((T0[:3, 3] - tm) @ seg / (seg @ seg))  # the held pose on the segment
    lam = float(-(s_m @ ds) / max(ds @ ds, 1e-300))  # where the separation vanishes
    s0 = s_m + lam0 * ds
    held_gap = float(np.linalg.norm(mid_m + lam0 * (mid_p - mid_m) - m0))
    predicted = (rates[1] - rates[0]) * float(seg @ normal)
    angle = _angle_deg(ds, predicted)
    ratio = float(np.linalg.norm(ds) / max(np.linalg.norm(predicted), 1e-300))
    record.update(
        separation_px=[float(np.linalg.norm(s_m)), float(np.linalg.norm(s_p))],
        plane_offset_mm=(lam - lam0) * float(seg @ normal) * 1e3,  # crossing minus held plane, along the normal
        held_separation_px=float(np.linalg.norm(s0)),
        held_midpoint_gap_px=held_gap,
        direction_error_deg=angle,
        rate_ratio=ratio,
    )
    max_angle, max_ratio = MAX_ANGLE_DEG[step.learned], MAX_RATE_RATIO[step.learned]
    fail = ""
    if float(s_p @ s_m) >= 0.0:
        fail = ("the sections do not change sides between the two ends: the crossing is not within "
                f"{record['step_mm']:.2f} mm of the image plane")  # fmt: skip
    elif angle > max_angle or not 1.0 / max_ratio <= ratio <= max_ratio:
        fail = (f"the sections move apart {angle:.0f} deg off the predicted direction, {ratio:.2f} times as fast "
                f"(limits {max_angle:g} deg, {max_ratio:g}x; predicted from {record['prediction']}): not the "
                "wires' crossing")
    elif float(np.linalg.norm(s0)) > 2.0 * tolerance_px:
        fail = (f"at the held pose the sections are {np.linalg.norm(s0):.2f} px apart (limit "
                f"{2 * tolerance_px:g} px): the servo stopped off the crossing")
    elif held_gap > tolerance_px:
        fail = (f"the held pixel is {held_gap:.2f} px from the sections' midpoint interpolated there (limit "
                f"{tolerance_px:g} px): the blob held is not the two sections")
    if fail:
        return CrossingCheck(False, f"crossing check: {fail}", record)
    if correct:
        pixel = mid_m + lam * (mid_p - mid_m)
        T = average_pose([plus.base_T_ee, minus.base_T_ee])
        T[:3, 3] = tm + lam * seg
    else:
        pixel, T = m0, T0
    record["corrected"] = correct
    return CrossingCheck(True, "", record, T, pixel)
