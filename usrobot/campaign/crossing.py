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

A late scanner (the image source's ``time_offset_s``) delivers an end's still frames a latency after they were
imaged: the arm rests at each end only while the frames that end needs are being imaged, then goes on, and the end
is measured from them as they come in during the next motion (``_PendingEnd``, ``_Ends``): by their content time,
each with the flange pose at it. The way back heads for the held pose until the last end is in and judged, then for
the verdict's pose (``_Verdict``), and waits at the end only for frames still missing. With frames on time every end
is measured while the arm rests there: the same motions as without the latency.

Every motion goes through the safety guard (``usrobot.motion.guarded_move``: a command per frame, ``stop`` on
every way out); the envelope is the campaign's (no new reference is declared). The probe ends on the crossing
(passed, corrected) or at the held pose: the sections fused as the servo task's tracker left them, and the next
pose's task starts from there with that tracker (started from two separate sections, the next approach would
fuse them in fast motion, where the tracking can lose one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from usrobot.config import CrossingCheckConfig, ServoConfig
from usrobot.frames import FrameReader, unknown_delay_s
from usrobot.interfaces import Frame
from usrobot.motion import MoveLaw, guarded_move
from usrobot.servo.estimator import LineEstimator, points_to_base
from usrobot.servo.result import ServoResult, average_pose
from usrobot.spatial import SpatialCalibration
from usrobot.vision.extract import PointExtractor, PointsResult
from usrobot.vision.params import VisionParams

if TYPE_CHECKING:
    from usrobot.runtime import Devices

#: A check whose verdict goes against both ends measured in full is measured once more from the held pose before
#: the sample is refused: a transient (a bubble or reverberation near the sections, a third bright blob) must not
#: cost the pose. A plane truly off the crossing fails the second measurement as well.
VERDICT_RETRIES = 1
#: A frame without any section near the held pixel: the features are lost (not evidence against the crossing: a
#: step of millimetres does not take both sections away); the arm stops and the ends are measured again, once.
NO_SECTION = "no wire section in view (features lost): stopped"
#: Frames grabbed after the stop before measuring (the arm settles), and frames averaged per end.
SETTLE_FRAMES = 1
MEASURE_FRAMES = 2
#: With late frames the arm rests at an end until the frames it still needs, and this many frame periods more, have
#: been imaged (their content times are known to the scanner's latency jitter, a few ms), not until they arrive.
REST_MARGIN_PERIODS = 0.5


def settle_s(frame_period_s: float) -> float:
    """How long after a stop a frame must be imaged to count as still: ``SETTLE_FRAMES`` periods less half a one.

    In content time, so that a late scanner's frames of the settling arm are passed over as on time; on time the
    first frame imaged after it is the one after the settle reads (the same frames either way)."""
    return (SETTLE_FRAMES - 0.5) * frame_period_s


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
    #: frames imaged up to this long after a stop may show the arm moving (``frames.unknown_delay_s``)
    unknown_delay_s: float = 0.0


@dataclass
class _End:
    """One end of the step: the mean pose and the mean section pixels (ordered as predicted)."""

    base_T_ee: np.ndarray | None  #: None when its frames were lost
    points_px: np.ndarray | None
    problem: str = ""
    single: bool = False  #: the problem is one blob
    lost: bool = False  #: the problem is frames lost among those imaged at rest there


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

        With no time offset known to the devices, frames imaged up to ``servo.max_delay_s`` after each stop may still
        show the arm moving (``frames.unknown_delay_s``): an end's still frames are imaged after that.

        ``res`` was servoed with ``calibration`` and ``servo``'s tolerance. A single blob at either end makes the
        step grow (``STEP_GROWTH``, up to ``max_step_m``) and both ends be measured again before it counts as a
        failure; a verdict against both ends measured in full has them measured once more (``VERDICT_RETRIES``). The
        probe then goes back: onto the crossing the check measured (passed) or to the held pose (failed), where the
        sections are one blob again, as the servo task's tracker left them (the next task starts from there). A
        passed check is kept (class docstring)."""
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
        step = _Step(T0, np.asarray(res.held_pixel_rc, dtype=float), R_probe[:, 2], rates, h, learned is not None,
                     unknown_delay_s(dev.time_offset_known, servo.max_delay_s))
        frames = FrameReader(dev, servo.max_lost_frames)
        record: dict[str, Any] = {"prediction": "measured chords" if learned is not None else "wire estimates"}
        for attempt in range(1 + VERDICT_RETRIES):
            ends, verdict = self._measure_ends(dev, frames, step, servo.convergence.tolerance_px, record)
            bad = ends.failed
            check = verdict.judge() if verdict is not None and bad is None else None
            if check is None:
                check = CrossingCheck(False, bad.message if bad is not None else "crossing check: unmeasured", record)
            if check.ok or verdict is None or bad is not None or attempt == VERDICT_RETRIES:
                break
            # both ends measured in full, the verdict against them: measured once more from the held pose
            record["failed_first"] = check.message
            if not verdict.went_back(T0):
                _step(dev, frames, T0, T0[:3, 3], RETURN_TOLERANCE_M)
        if check.ok:
            self._learn([e.result for e in ends.ends if e.result is not None], calibration, estimators)
        back = check.base_T_ee if check.ok and cfg.correct else T0
        if verdict is None or not verdict.went_back(back):
            _step(dev, frames, T0, back[:3, 3], RETURN_TOLERANCE_M)
        record["time_s"] = clock.now() - t0
        return check

    def _measure_ends(
        self, dev: Devices, frames: FrameReader, step: _Step, tolerance_px: float, record: dict[str, Any]
    ) -> tuple[_Ends, _Verdict | None]:
        """Both ends measured, the step grown while one shows one blob; the last ends and their verdict (if any).

        With both ends' frames in at rest (frames on time) the way back then goes where the verdict sends the probe.
        A late scanner's last frames arrive on the way back: it heads for the held pose until they are in and judged
        (then for the verdict's pose), and waits at the end only for what is still missing; an end that shows a
        problem meanwhile stops it there. An end that lost its still frames is measured again, once."""
        retried = False
        while True:
            record["step_mm"] = step.h * 1e3
            ends = self._ends(dev, frames, step)
            verdict = None
            if ends.failed is None:
                verdict = _Verdict(ends, step, tolerance_px, self.cfg.correct, record)
                verdict.reached = _step(dev, frames, step.T0, verdict.target, RETURN_TOLERANCE_M, ends.feed)
                ends.wait()
            bad = ends.failed.result if ends.failed is not None else None
            if bad is not None and bad.single and step.h < self.cfg.max_step_m:
                step = replace(step, h=min(step.h * STEP_GROWTH, self.cfg.max_step_m))  # the sections not apart yet?
            elif (bad is not None and bad.lost and not retried
                  and (bad.problem != NO_SECTION or ends.watch.back(frames))):  # fmt: skip
                retried = True  # lost still frames, or the sections gone for a moment and back
            else:
                return ends, verdict

    def _ends(self, dev: Devices, frames: FrameReader, step: _Step) -> _Ends:
        """Both ends of the step (+h first), each measured from the still frames imaged there; up to a problem.

        At each end the arm rests only while that end needs it (``_PendingEnd.resting``), then goes on: a late
        scanner's frames of an end are measured during the next motion, which stops as soon as one shows a problem.
        On return the last end's frames may still be coming in (``_Ends.failed``: the first problem). One blob on
        either side counts: which side the sections part first depends on their shape, the speckle and how far the
        held plane rests from the crossing."""
        ends = _Ends(dev, frames, _Watch(self.extract, step.m0, step.m0 + step.h * step.rates))
        for sign in (1.0, -1.0):
            along = sign * step.h
            reached = _step(dev, frames, step.T0, step.T0[:3, 3] + along * step.normal, on_frame=ends.feed)
            if ends.failed is not None:
                break
            at_rest = dev.clock.now() + step.unknown_delay_s
            settle = settle_s(dev.source.frame_period_s)
            end = _PendingEnd(self.extract, step.m0, step.m0 + along * step.rates, at_rest, along, reached, settle)
            ends.ends.append(end)
            ends.rest(end)
            if ends.failed is not None:
                break
        return ends

    def relearn(self, estimators: list[LineEstimator], calibration: SpatialCalibration) -> int:
        """The wire estimators learnt again from the kept chords alone, seen through ``calibration``; how many.

        A wire estimate is a line through base-frame points that a calibration made of pixels: learnt through the
        rough guess (pixel scales off by up to 2x, the lever by centimetres) its points lie centimetres off the
        wires, and the line it fits points tens of degrees away from them. Once the servo's model is replaced by
        a solved one the estimators go back to their prior and take the passed checks' chords again (each a
        millimetre-scale stretch of each wire on either side of the crossing, through the new model); the servo
        adds its own points from there. Nothing kept: the estimators as they were."""
        if not self.measured:
            return 0
        for est in estimators:
            est.reset()
        for ends in self.measured:
            for T, px in ends:
                self._feed(estimators, T, px, calibration)
        return len(self.measured)

    def _learn(self, ends: list[_End], calibration: SpatialCalibration, estimators: list[LineEstimator]) -> None:
        """Keep the passed check's ends; feed their sections to the wire estimators (eqs. 13-14)."""
        plus, minus = ends
        self.measured.append(((plus.base_T_ee, plus.points_px), (minus.base_T_ee, minus.points_px)))
        for end in ends:
            self._feed(estimators, end.base_T_ee, end.points_px, calibration)

    def _feed(
        self, estimators: list[LineEstimator], T: np.ndarray, px: np.ndarray, calibration: SpatialCalibration
    ) -> None:
        """One end's two sections (flange pose ``T``, pixels ``px``) to the wire estimators, through ``calibration``."""
        for est, p in zip(estimators, self._points(T, px, calibration), strict=True):
            est.update(p)


def _step(
    dev: Devices,
    frames: FrameReader,
    T0: np.ndarray,
    target: np.ndarray | Callable[[], np.ndarray],
    tolerance_m: float = STEP_TOLERANCE_M,
    on_frame: Callable[[Frame], bool] | None = None,
) -> bool:
    """Translate the flange to ``target`` (base frame) with ``T0``'s orientation; False when not there in time.

    ``guarded_move``, one command per frame, within the campaign's envelope and ``STEP_TIMEOUT_S``; ``target`` may be
    a function (asked at every step), ``on_frame`` sees every frame read and may stop the step (``guarded_move``)."""
    law = MoveLaw(STEP_GAIN_PER_PERIOD / dev.source.frame_period_s, tolerance_m, None, STEP_TIMEOUT_S)

    def goal() -> np.ndarray:
        T = T0.copy()
        T[:3, 3] = target() if callable(target) else target
        return T

    return guarded_move(dev, goal if callable(target) else goal(), law, frames, transfer=False, on_frame=on_frame)


def _window(shape: tuple[int, ...], m0: np.ndarray, predicted: np.ndarray) -> tuple[int, int, int, int]:
    """The part of the frame searched at one end: around the held pixel, not the whole frame.

    ``WINDOW_FACTOR`` times the predicted displacement plus ``WINDOW_MARGIN_PX``: other bright things in the
    image, such as another string, are not the sections."""
    half = WINDOW_FACTOR * float(np.max(np.linalg.norm(predicted - m0, axis=1))) + WINDOW_MARGIN_PX
    r0, c0 = (max(math.floor(m0[k] - half), 0) for k in range(2))
    r1, c1 = (min(math.ceil(m0[k] + half) + 1, shape[k]) for k in range(2))
    return r0, r1, c0, c1


def _extract_near(
    extract: PointExtractor, image: np.ndarray, m0: np.ndarray, predicted: np.ndarray
) -> tuple[PointsResult, np.ndarray]:
    """The extractor's answer in the check's window of ``image`` (``_window``) and the window's origin (row, col)."""
    r0, r1, c0, c1 = _window(image.shape, m0, predicted)
    return extract(np.ascontiguousarray(image[r0:r1, c0:c1])), np.array([r0, c0], dtype=float)


class _PendingEnd:
    """One end of the step, measured from the still frames imaged while the arm rested there, whenever they arrive.

    Fed every frame read from the stop on (``feed``; None: a lost one). The first ``SETTLE_FRAMES`` reads are passed
    over (the arm settles); then the first ``MEASURE_FRAMES`` frames whose content time lies in the rest window,
    from ``settle_s`` after the stop (``at_rest_s``) to the start of the next motion (``rest_end_s``, open until
    then), are measured: the two sections near the held pixel, read without tracking history and labelled by the
    nearer prediction, each frame with the flange pose at its content time. A frame imaged before the arm settled
    (a late scanner's, by the image source's ``time_offset_s``: the settle read alone would not pass over it) is
    not still: skipped (on time the settle read passes over the frame imaged within ``settle_s`` of the stop, and
    the next is imaged later: the same frames either way); one imaged after the window while frames are still missing
    means they were lost. ``result``: the end or its problem, once known.
    """

    def __init__(
        self,
        extract: PointExtractor,
        m0: np.ndarray,
        predicted: np.ndarray,
        at_rest_s: float,
        along_m: float = 0.0,
        reached: bool = True,
        settle_s: float = 0.0,
    ) -> None:
        self.extract, self.m0, self.predicted = extract, m0, predicted
        self.at_rest_s, self.rest_end_s = at_rest_s, math.inf
        self.settle_s = settle_s  #: a still frame is imaged this long after the stop at least (the arm settles)
        self.along_m, self.reached = along_m, reached  #: where the end is along the normal, whether the step got there
        self.skip = SETTLE_FRAMES
        self.newest_s = -math.inf  #: the latest content time read
        self.pts: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []
        self.times: list[float] = []  #: content times of the frames measured
        self.result: _End | None = None

    @property
    def message(self) -> str:
        """The end's problem, saying where the end is."""
        problem = self.result.problem if self.result is not None else "not measured"
        return f"crossing check at {self.along_m * 1e3:+.2f} mm along the image normal: {problem}"

    def resting(self, now_s: float, time_offset_s: float, period_s: float) -> bool:
        """Whether the arm must stay still here: the end is not measured, and its frames may not all be imaged yet.

        Frames imaged but not read yet (a late scanner's, in flight) have content times from that of a frame read
        now, ``now_s + time_offset_s``, to now. Once the rest has room among them for the frames still needed and
        ``REST_MARGIN_PERIODS`` more, the next motion may start: they arrive during it. With frames on time none
        is in flight: the arm rests until the end is measured."""
        if self.result is not None:
            return False
        if self.skip:
            return True
        imaged_from = max(self.at_rest_s + self.settle_s, self.newest_s, now_s + time_offset_s)
        return now_s - imaged_from < (MEASURE_FRAMES - len(self.pts) + REST_MARGIN_PERIODS) * period_s

    def feed(self, frames: FrameReader, frame: Frame | None) -> None:
        """Take one frame read by ``frames`` (None: lost): passed over, measured, or the sign that frames were lost."""
        if self.result is not None:
            return
        if frame is not None:
            self.newest_s = max(self.newest_s, frame.timestamp_s)
        if self.skip:
            self.skip -= 1
            return
        if frame is None or frame.timestamp_s < self.at_rest_s + self.settle_s:
            return
        if frame.timestamp_s > self.rest_end_s:
            self.result = _End(None, None, f"{MEASURE_FRAMES - len(self.pts)} of the {MEASURE_FRAMES} still frames "
                               "imaged at rest there were lost", lost=True)  # fmt: skip
            return
        self.poses.append(frames.pose(frame))
        self.times.append(frame.timestamp_s)
        res, origin = _extract_near(self.extract, frame.image, self.m0, self.predicted)
        if res.n_found == 0:
            self.result = _End(None, None, NO_SECTION, lost=True)
            return
        if res.n_found < 2 or res.fused:
            self.result = _End(average_pose(self.poses), None, "one blob, not two separate sections: the image "
                               "plane is not at the wires' crossing (one section only, the other out of the image or "
                               "the plane?)", single=True)  # fmt: skip
            return
        p = np.asarray(res.points_px, dtype=float) + origin
        straight = np.linalg.norm(p - self.predicted, axis=1).sum()
        swapped = np.linalg.norm(p[::-1] - self.predicted, axis=1).sum()
        self.pts.append(p if straight <= swapped else p[::-1])
        if len(self.pts) == MEASURE_FRAMES:
            self.result = _End(average_pose(self.poses), np.mean(self.pts, axis=0))
            if not self.reached:
                self.result.problem = f"the step did not reach {self.along_m * 1e3:+.2f} mm within {STEP_TIMEOUT_S:g} s"


class _Watch:
    """Every frame read during a check, looked at around the held pixel (the ends' window).

    No section there at all is lost features (``NO_SECTION``): the motion stops, and the ends are measured again
    once the sections are back."""

    along_m = 0.0

    def __init__(self, extract: PointExtractor, m0: np.ndarray, predicted: np.ndarray) -> None:
        self.extract, self.m0, self.predicted = extract, m0, predicted
        self.result: _End | None = None

    @property
    def message(self) -> str:
        """The problem, as a check's message."""
        return f"crossing check: {NO_SECTION}"

    def sees_nothing(self, image: np.ndarray) -> bool:
        """Whether ``image`` shows no section at all in the window."""
        return _extract_near(self.extract, image, self.m0, self.predicted)[0].n_found == 0

    def feed(self, frame: Frame | None) -> None:
        """Look at a frame read (None: lost, the reader's business)."""
        if frame is not None and self.result is None and self.sees_nothing(frame.image):
            self.result = _End(None, None, NO_SECTION, lost=True)

    def back(self, frames: FrameReader) -> bool:
        """At rest: read frames until one shows a section again, at most ``frames.max_lost``; whether one did."""
        for _ in range(frames.max_lost):
            frame = frames.grab()
            if frame is not None and not self.sees_nothing(frame.image):
                return True
        return False


class _Ends:
    """The ends of one step size, each measured from its frames as they come in, the arm at rest or moving on.

    Every frame read from the first stop on is fed to every end (``feed``, also the motions' ``on_frame``): each
    keeps the ones imaged while it rested, which a late scanner delivers after the arm has left it."""

    def __init__(self, dev: Devices, frames: FrameReader, watch: _Watch) -> None:
        self.clock, self.frames, self.period_s = dev.clock, frames, dev.source.frame_period_s
        self.ends: list[_PendingEnd] = []
        #: every frame read is looked at around the held pixel (the +h end's window): none of the sections there is
        #: lost features, whichever end the frame belongs to (the motion stops; the ends are measured again)
        self.watch = watch

    @property
    def failed(self) -> _PendingEnd | _Watch | None:
        """The first end that showed a problem, or the watch (None: none so far)."""
        if self.watch.result is not None:
            return self.watch
        return next((e for e in self.ends if e.result is not None and e.result.problem), None)

    @property
    def complete(self) -> bool:
        """Whether every end has its result."""
        return all(e.result is not None for e in self.ends)

    def feed(self, frame: Frame | None) -> bool:
        """Hand a frame read to every end; True once one showed a problem (what the motion is for is void)."""
        for end in self.ends:
            end.feed(self.frames, frame)
        self.watch.feed(frame)
        return self.failed is not None

    def rest(self, end: _PendingEnd) -> None:
        """At rest at ``end``: read frames while it needs the arm still, then close its rest window."""
        while self.failed is None and end.resting(self.clock.now(), self.frames.time_offset_s, self.period_s):
            self.feed(self.frames.grab())
        end.rest_end_s = self.clock.now()

    def wait(self) -> None:
        """At rest: read frames until every end has its result or one showed a problem (what a late scanner owes)."""
        while self.failed is None and not self.complete:
            self.feed(self.frames.grab())


class _Verdict:
    """The check's verdict on its two ends, judged as soon as both are measured, and the way back it decides.

    Until both ends are in (a late scanner's last frames), the way back heads for the held pose."""

    def __init__(self, ends: _Ends, step: _Step, tolerance_px: float, correct: bool, record: dict[str, Any]) -> None:
        self.ends, self.step, self.tolerance_px, self.correct, self.record = ends, step, tolerance_px, correct, record
        self.check: CrossingCheck | None = None
        self.aimed: np.ndarray | None = None  #: the last position the way back was sent to
        self.final = False  #: and it was the verdict's
        self.reached = False  #: the way back got there

    def judge(self) -> CrossingCheck | None:
        """The tests and the sample (``_judge``) once both ends are measured without a problem; None before."""
        if self.check is None and self.ends.complete and self.ends.failed is None:
            plus, minus = (e.result for e in self.ends.ends)
            assert plus is not None and minus is not None
            self.check = _judge(plus, minus, self.step, self.tolerance_px, self.correct, self.record)
        return self.check

    def target(self) -> np.ndarray:
        """Where the flange goes back to (base frame): the verdict's pose, the held pose until it is known."""
        check = self.judge()
        self.final = check is not None
        T = check.base_T_ee if check is not None and check.ok and self.correct else self.step.T0
        assert T is not None
        self.aimed = T[:3, 3]
        return self.aimed

    def went_back(self, back: np.ndarray) -> bool:
        """Whether the way back ended going to ``back`` (the verdict known by then, or got there anyway)."""
        aimed = self.aimed
        return aimed is not None and np.array_equal(aimed, back[:3, 3]) and (self.final or self.reached)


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
