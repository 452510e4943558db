"""Servoing through a late image: the gain bound of a delayed loop and a Smith predictor of the features.

A late scanner shows the world as it was ``D`` seconds before the command acts. Each feature's error then obeys,
to first order, ``e'(t) = -k lambda e(t - D)`` (``k``: the true over the estimated image motion, 1 for an exact
``L_s``). Its characteristic equation ``s = -k lambda exp(-s D)`` has all its roots in the left half-plane iff
``k lambda D < pi/2``; at ``lambda D = 1/e`` the decay is fastest and still free of oscillation, and the phase
margin is ``pi/2 - lambda D`` rad. ``STABILITY_MARGIN`` (``lambda D <= 0.5``) keeps a phase margin of 61 deg and
a gain margin of pi: the controller's rough guess of the pixel scales (2.0e-4 m/px for 1.22e-4 true in the sim
configs) makes ``k`` up to 1.64, and ``1.64 * 0.5 = 0.82`` is still below pi/2 and below 1, the point at which
the overshoot a saturated twist makes in ``D`` (``v_max D``) would leave the linear region (``v_max / lambda``)
again: a saturated loop falls back into its linear one instead of cycling between the limits (by the describing
function of a saturation, at most 1, a limit cycle needs ``k lambda D >= pi/2``).

``D`` is, without the predictor (``servo.compensate_delay`` false, or no offset measured), the offset's magnitude
or ``servo.max_delay_s`` when none is set, plus one frame period (the sampling: a frame's command acts until the
next); with the predictor, what it cannot know: ``D_u`` = ``servo.delay_uncertainty_s`` (the scanner's jitter, the
offset's error) plus one frame period, and the part of the motion over the offset ``L`` it predicts wrong.

The predictor and its mismatch. The law commands the image rate ``u = -lambda s^`` as eq. (3) through its model
predicts it; the image moves at ``k u``, ``D_u`` after; the frame shows ``s(t - L)``, and the predictor adds the
motion eq. (3) gives for the twists sent since, corrected by the measured ratio ``k^``:
``s^(t) = s(t - L) + k^ int_{t-L}^{t} u``. The loop's characteristic equation is::

    s + lambda k^ (1 - exp(-s L)) + lambda k exp(-s (L + D_u)) = 0.

With ``D_u = 0`` it is ``s + a + a eps exp(-s L) = 0``, ``a = lambda k^``, ``eps = k / k^ - 1`` (the fraction of
the motion the corrected predictor gets wrong): for ``|eps| < 1`` stable whatever ``L`` (the delayed term is
smaller than the direct decay), for ``|eps| > 1`` while ``a |eps| L < r acos(-1/r) / sqrt(r^2 - 1)``, ``r = |eps|``,
a bound of at least pi/2 for every ``r``. The mismatch thus acts at worst like a pure delay ``|eps| L``, and the
predictor's ``D = D_u + |eps| |offset|`` with ``lambda D <= 0.5`` bounds both parts as one delay. The loop gain
``k = k^ (1 + eps)`` the margin leaves room for is ``LOOP_GAIN_ROOM`` (2); beyond, the bound is lowered in
proportion (the critical gain of a delayed loop falls like ``1 / k``). On the full equation the bound keeps a gain
margin of at least 2 (tests/test_servo_delay.py: ``k^`` 1-2.5, ``eps`` -0.5..4, ``L`` 0.05-0.6 s, ``D_u``
0.02-0.1 s).

The prediction is dropped while it leaves more delay than none, ``D_u + |eps| |offset|`` over ``D_u + |offset|``:
``eps`` measured beyond 1, the predictor getting more of the motion wrong than it predicts. The loop then servos on
the late frames as they are, its gain bounded for that delay (the loop ``s + lambda k exp(-s (|offset| + D_u)) = 0``:
a gain margin of pi/2 up to ``LOOP_GAIN_ROOM``, as the uncompensated loop's), and the mismatch goes on being
measured, so that the prediction comes back once eq. (3) predicts the motion again. Measured: where a pose's model
was badly wrong (wire estimates 85 deg off, the sections moving ten times the predicted amount) ``eps`` reached 20
and the predictor's cap 0.07/s; the motion it allowed was too small to count as evidence (``MIN_MOTION_PX``), so the
mismatch stayed there and every later pose timed out (4 of 24 late worlds).

``eps`` is not assumed but measured (``PredictionMismatch``): every frame against the one the offset before it,
the points moved by eq. (3) for the twists sent between; the least-squares ratio of the measured to the predicted
motion is ``k^``, the relative residual of ``k^`` times the prediction ``eps``. Until ``MIN_EVIDENCE_PX2`` of
predicted motion was seen the predictor is not corrected and ``eps`` is ``PREDICTION_ERROR`` (0.64, the rough
guess's scale error, the earlier assumption); never below ``ERROR_FLOOR`` (what one window of motion does not
show); above 0.64 when so measured (a worse guess lowers the cap). In the sim worlds the rough guess measures
``k^`` 1.1-1.9 and ``eps`` 0.2-0.8 from pose to pose (0.64 was of that order, not a bound: 1.05 in one pose), the
calibration the campaign solves from 6 samples on ``k^`` 1.00 and ``eps`` 0.04-0.09 (the floor: cap 6.9/s at
0.15 s, 5.3/s at 0.3 s, against 3.4/s and 2.1/s assumed). A pair is only a model error: it takes the labelling
of its two frames' sections and the assignment of the wires that fit best (a wrong label is the identity
tracker's business), and no frame imaged before the task's first twist is used (the previous motion's end, in
the first late frames of a task, is not in the task's twist history).

Fused sections. Near the crossing the two sections are one blob and which is which is the extractor's guess (its
separation tracker coasts there). A wrong guess flips the sign of the separation's loop: the plane is driven
away from the crossing, the error growing like ``exp(lambda t)``, and no frame can show it before those imaged
after it arrive, ``|offset| + D_u`` later. With the sections fused the cap is therefore also
``lambda (|offset| + D_u) <= ln(LABEL_GROWTH)``: a wrong label grows at most 2x before it can be seen (at zero
latency the campaign's gain 5 lets it grow 1.2x in a frame period); 3.5/s at 0.15 s, 2.0/s at 0.3 s. Measured:
without it the campaign's gain 5 acted on fused sections at 0.3 s once the solved model's mismatch had lifted
the cap, and coin-toss labels ran away for 1-2 s in several poses of each world (world C 1.76x the zero-latency
robot time, 1.41x with it). A wrong label flips the separation ``(P1 - P2) / 2`` only, not the midpoint; bounding
the separation's gain alone (the midpoint's at the predictor's cap) was tried: the default world at 0.3 s converged
in 70.7 s of robot time instead of 87.0 (67.6 on time), but in one late world a pose approached 320 px with the
sections fused and ended with their separation cycling +-10 px, the labels wrong in half the frames, for its 60 s
(it converges with the whole gain bounded): not kept.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from usrobot.geometry import twist_transform
from usrobot.servo.interaction import interaction_matrix

if TYPE_CHECKING:
    from usrobot.config import ServoConfig

#: ``lambda * D`` a gain is kept under (see the module docstring for why 0.5).
STABILITY_MARGIN = 0.5
#: The fraction of the image motion over the offset the predictor may get wrong: eq. (3) through the rough guess's
#: pixel scale (2.0e-4 m/px for 1.22e-4 true: the motion is off by up to 64 %); that part of the delay stays.
PREDICTION_ERROR = 0.64
#: The loop gain (the image motion over what the law commands: the measured ratio times 1 + the error) the margin
#: leaves room for; beyond, the cap is lowered in proportion (module docstring)
LOOP_GAIN_ROOM = 2.0
#: With the sections fused, a wrong label may grow by at most this factor before the frames can show it
#: (module docstring)
LABEL_GROWTH = 2.0
#: The measured fraction is never taken below this: what a window of motion does not show (another part of the
#: workspace, the fused fits' noise averaged out) is allowed for.
ERROR_FLOOR = 0.15
#: A pair of frames counts toward the mismatch with at least this much predicted motion (px, over both points):
#: the fused fits' jitter (about 1 px) is then a small part of it.
MIN_MOTION_PX = 3.0
#: The mismatch is measured once the pairs' predicted motion (decayed sum of squares, px^2) reaches this: about
#: 10 pairs of 5 px.
MIN_EVIDENCE_PX2 = 250.0
#: Per pair: the weight of the older ones (about 20 pairs of memory, a pose's approach).
MISMATCH_DECAY = 0.95
#: The correction stays within [1 / MAX_RATIO, MAX_RATIO] (a ratio beyond is no scale error but a broken model).
MAX_RATIO = 4.0
#: The model changed (the mismatch restarts) with a pixel scale changed by more than this fraction or the
#: probe origin moved by more than this (m): the rough guess replaced by a solved calibration; a solve refined by
#: one more sample is not a new model.
MODEL_CHANGE = 0.05
MODEL_MOVE_M = 0.005


def max_gain(delay_s: float, margin: float = STABILITY_MARGIN, loop_gain: float = 1.0) -> float:
    """The largest gain lambda (1/s) with ``lambda * delay_s <= margin``; infinite for no delay.

    ``loop_gain``: the image motion over the one the law commands (``PredictionMismatch.loop_gain``); beyond
    ``LOOP_GAIN_ROOM`` the bound is lowered in proportion (module docstring)."""
    if not (math.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay must be a finite number >= 0, got {delay_s!r}")
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got {margin!r}")
    return math.inf if delay_s == 0 else margin / delay_s / max(1.0, loop_gain / LOOP_GAIN_ROOM)


def loop_delay_s(
    time_offset_s: float, frame_period_s: float, cfg: ServoConfig, compensated: bool,
    prediction_error: float = PREDICTION_ERROR, known: bool | None = None,
) -> float:  # fmt: skip
    """The delay ``D`` the gains must be stable for (module docstring): what the loop cannot compensate.

    ``prediction_error``: with the predictor, the fraction of the motion over the offset it gets wrong (the
    assumption, or ``PredictionMismatch.error`` once measured). ``known``: whether the offset was set or measured
    (default: a nonzero one is); unknown, ``servo.max_delay_s`` is assumed (an offset known to be 0: on time)."""
    if not (time_offset_s != 0.0 if known is None else known):
        return cfg.max_delay_s + frame_period_s
    if compensated:
        return cfg.delay_uncertainty_s + frame_period_s + prediction_error * abs(time_offset_s)
    return abs(time_offset_s) + frame_period_s


def twist_history(time_offset_s: float, frame_period_s: float, cfg: ServoConfig) -> TwistHistory | None:
    """The sent twists' history a task with this offset keeps for its predictor; None: no offset or no predictor.

    Twice the offset: the mismatch is measured over the offset between two late frames (``PredictionMismatch``)."""
    if time_offset_s == 0.0 or not cfg.compensate_delay:
        return None
    return TwistHistory(2 * abs(time_offset_s) + 4 * frame_period_s + cfg.delay_uncertainty_s)


def late_image(
    time_offset_s: float, frame_period_s: float, cfg: ServoConfig, mismatch: PredictionMismatch | None,
    model: tuple[np.ndarray, np.ndarray],
) -> LateImage | None:  # fmt: skip
    """What a task with this offset keeps for its predictor; None: no offset or no predictor (on-time images).

    ``mismatch``: the one measured by the previous tasks (a new one if None), bound to the task's ``model``
    (its pixel scales and ee_T_probe: ``PredictionMismatch.bind``)."""
    history = twist_history(time_offset_s, frame_period_s, cfg)
    if history is None:
        return None
    mismatch = mismatch if mismatch is not None else PredictionMismatch()
    mismatch.bind(*model)
    return LateImage(time_offset_s, frame_period_s, cfg, history, mismatch, model)


class LateImage:
    """A task's predictor of a late image: the twists sent, the predictor's measured mismatch, the delay it leaves.

    ``shift_px`` is the predictor (eq. (3) for the twists sent since a frame's content time, corrected by the
    measured ratio), ``observe`` feeds the mismatch with each measured frame, ``delay_s`` is the ``D`` the gains
    are bounded for with the mismatch as measured so far. ``model``: the task's pixel scales and ee_T_probe."""

    def __init__(
        self, time_offset_s: float, frame_period_s: float, cfg: ServoConfig, history: TwistHistory,
        mismatch: PredictionMismatch, model: tuple[np.ndarray, np.ndarray],
    ) -> None:  # fmt: skip
        self.offset_s = float(time_offset_s)
        self.period_s = float(frame_period_s)
        self.cfg = cfg
        self.history = history
        self.mismatch = mismatch
        #: eq. (3)'s (m, probe twist) to px per ee motion: the rows over the pixel scales, the twist from the ee's
        self._to_px = np.linalg.inv(twist_transform(model[1])), 1.0 / np.tile(np.asarray(model[0], float), 2)[:, None]
        #: the frames compared are the offset apart (what the predictor spans), at least one period
        self.horizon_s = max(abs(self.offset_s), self.period_s)

    def sent(self, t_s: float, twist_ee: np.ndarray) -> None:
        """Record the twist sent at ``t_s`` (``TwistHistory.sent``)."""
        self.history.sent(t_s, twist_ee)

    def motion(self, t0_s: float, t1_s: float) -> np.ndarray:
        """The sent twist's integral over ``[t0_s, t1_s]`` (``TwistHistory.motion``)."""
        return self.history.motion(t0_s, t1_s)

    @property
    def predicting(self) -> bool:
        """Whether the prediction leaves less delay than none (module docstring): ``shift_px`` is applied."""
        return self._predicted_delay_s() <= self._late_delay_s()

    @property
    def delay_s(self) -> float:
        """The delay the gains are bounded for, with the prediction or without it where that leaves less.

        ``loop_delay_s`` with the mismatch's ``error``; without the prediction (``predicting`` false): the offset,
        ``D_u`` and a period."""
        return min(self._predicted_delay_s(), self._late_delay_s())

    def _predicted_delay_s(self) -> float:
        return loop_delay_s(self.offset_s, self.period_s, self.cfg, True, self.mismatch.error, known=True)

    def _late_delay_s(self) -> float:
        return abs(self.offset_s) + self.cfg.delay_uncertainty_s + self.period_s

    @property
    def max_gain(self) -> float:
        """The visual gain's cap: ``max_gain`` of ``delay_s`` and the mismatch's ``loop_gain``."""
        return max_gain(self.delay_s, loop_gain=self.mismatch.loop_gain)

    def max_gain_for(self, fused: bool) -> float:
        """The visual gain's cap for a frame, lower with its sections fused (a wrong label's growth bounded).

        ``fused`` (the sections one blob, which is which the extractor's guess): also
        ``lambda (|offset| + D_u) <= ln(LABEL_GROWTH)`` (module docstring)."""
        cap = self.max_gain
        if fused:
            cap = min(cap, math.log(LABEL_GROWTH) / (abs(self.offset_s) + self.cfg.delay_uncertainty_s + self.period_s))
        return cap

    def observe(self, t_s: float, pts_px: np.ndarray, pts_m: np.ndarray, u_probe: np.ndarray) -> None:
        """A measured frame for the mismatch, so that the predictor's error is measured over the offset.

        Its points and eq. (3) at them, as labelled and with the wires exchanged (a wrong label is no model error;
        ``PredictionMismatch.observe``). Not one imaged before the task's first twist: how the arm moved then (the
        previous motion's end) is not in the history."""
        if not t_s >= self.history.first_s:
            return
        p1, p2 = pts_m
        J = [self._px(interaction_matrix(p1, p2, u_probe[i], u_probe[1 - i])) for i in (0, 1)]
        self.mismatch.observe(t_s, pts_px, np.stack(J), self.history, self.horizon_s)

    def _px(self, L: np.ndarray) -> np.ndarray:
        """Eq. (3) ``L`` (m per probe twist) as px per ee motion."""
        W_inv, per_px = self._to_px
        return (L @ W_inv) * per_px

    def summary(self) -> dict[str, float | int | bool]:
        """The mismatch as measured so far and the bound it gives (a task's record)."""
        m = self.mismatch
        return {"measured": m.measured, "pairs": m.pairs, "ratio": m.ratio, "error": m.error,
                "predicting": self.predicting, "delay_s": self.delay_s, "max_gain": self.max_gain}  # fmt: skip

    def shift_px(self, L: np.ndarray, t0_s: float, t1_s: float) -> np.ndarray:
        """The points' motion (2, 2) px from ``t0_s`` to ``t1_s``: eq. (3) ``L`` times the measured ratio.

        None (zeros) while the prediction is dropped (``predicting``)."""
        if not self.predicting:
            return np.zeros((2, 2))
        return self.mismatch.ratio * (self._px(L) @ self.history.motion(t0_s, t1_s)).reshape(2, 2)


class TwistHistory:
    """The twists sent (ee frame, after the safety guard) with the clock time each was sent at.

    A twist acts from its time until the next one's (the last one until now); before the first the arm is at rest.
    ``keep_s``: how far back ``motion`` is asked for (the offset, a few frame periods)."""

    def __init__(self, keep_s: float) -> None:
        self.keep_s = float(keep_s)
        self._t: deque[float] = deque()
        self._v: deque[np.ndarray] = deque()
        self.first_s = math.inf  #: when the first twist was sent

    def sent(self, t_s: float, twist_ee: np.ndarray) -> None:
        """Record the twist sent at ``t_s`` (a stop is a zero twist)."""
        self.first_s = min(self.first_s, float(t_s))
        self._t.append(float(t_s))
        self._v.append(np.asarray(twist_ee, dtype=float))
        while len(self._t) > 1 and self._t[1] < t_s - self.keep_s:
            self._t.popleft()
            self._v.popleft()

    def motion(self, t0_s: float, t1_s: float) -> np.ndarray:
        """The integral of the sent twist over ``[t0_s, t1_s]`` (6,), the last twist held on past its time."""
        out = np.zeros(6)
        n = len(self._t)
        for i in range(n):
            a = max(self._t[i], t0_s)
            b = min(self._t[i + 1], t1_s) if i + 1 < n else t1_s
            if b > a:
                out += self._v[i] * (b - a)
        return out


@dataclass
class _Seen:
    """A measured frame kept for the mismatch: its content time, points (px) and pixel motion per ee motion."""

    t_s: float
    pts_px: np.ndarray  #: (2, 2) P1, P2
    J_px: np.ndarray  #: (n, 4, 6) eq. (3) at the frame, in px per (m, rad) of ee motion, under n wire assignments


class PredictionMismatch:
    """The predictor's mismatch measured online: the image motion the frames show against eq. (3)'s prediction.

    Each measured frame is compared with the one ``horizon_s`` (the offset) before it: the points moved by eq. (3)
    of that frame for the twists sent in between (what the predictor does over the offset) against the points
    measured now. Over pairs with at least ``MIN_MOTION_PX`` of predicted motion, exponentially forgotten, the
    least-squares ratio ``ratio`` (measured / predicted motion) corrects the predictor, and ``error`` is the
    relative residual of the corrected prediction (module docstring): ``PREDICTION_ERROR`` until
    ``MIN_EVIDENCE_PX2`` of motion was seen, never below ``ERROR_FLOOR``. Each pair takes the labelling of its two
    frames' points and the wire assignment (``J_px`` may hold one per assignment) that fit best: a label swap is
    the identity's business, not a model error.

    Carried from task to task (the model does not change with the pose); ``bind`` restarts it when the model
    (the calibration servoed with) changes.
    """

    def __init__(self) -> None:
        self._model: tuple[np.ndarray, np.ndarray] | None = None
        self._sums = np.zeros(3)  #: decayed sum of m.p, p.p, m.m over the pairs (px^2)
        self.pairs = 0
        self._seen: deque[_Seen] = deque()

    def bind(self, scales: np.ndarray, ee_T_probe: np.ndarray) -> None:
        """Servo with this model from now on: a new task (no frame kept); restarted if the model changed."""
        self._seen.clear()
        key = (np.asarray(scales, dtype=float).copy(), np.asarray(ee_T_probe, dtype=float).copy())
        if self._model is not None and same_model(self._model, key):
            return
        self._model = key
        self._sums[:] = 0.0
        self.pairs = 0

    @property
    def measured(self) -> bool:
        """Enough predicted motion was seen for ``ratio`` and ``error`` to be measured ones."""
        return bool(self._sums[1] >= MIN_EVIDENCE_PX2)

    @property
    def ratio(self) -> float:
        """Measured over predicted image motion (least squares), within ``MAX_RATIO``; 1 until measured."""
        if not self.measured:
            return 1.0
        return min(max(float(self._sums[0] / self._sums[1]), 1.0 / MAX_RATIO), MAX_RATIO)

    @property
    def error(self) -> float:
        """The fraction of the motion the corrected predictor gets wrong (``prediction_error`` of ``loop_delay_s``)."""
        if not self.measured:
            return PREDICTION_ERROR
        k = self.ratio
        mp, pp, mm = self._sums.tolist()
        residual = max(mm - 2.0 * k * mp + k * k * pp, 0.0)
        return max(math.sqrt(residual / (k * k * pp)), ERROR_FLOOR)

    @property
    def loop_gain(self) -> float:
        """The image motion over the one the law commands, as far as measured: ``ratio * (1 + error)``."""
        return self.ratio * (1.0 + self.error)

    def observe(
        self, t_s: float, pts_px: np.ndarray, J_px: np.ndarray, history: TwistHistory, horizon_s: float
    ) -> None:
        """A measured frame (content time ``t_s``): pair it with the kept frame ``horizon_s`` before, keep it."""
        while len(self._seen) > 1 and t_s - self._seen[1].t_s >= horizon_s:
            self._seen.popleft()
        old = self._seen[0] if self._seen else None
        J = np.asarray(J_px, dtype=float)
        self._seen.append(_Seen(float(t_s), np.asarray(pts_px, dtype=float).copy(), J[None] if J.ndim == 2 else J))
        if old is None or t_s - old.t_s < horizon_s:
            return
        # the pair's labelling (either frame's may be swapped) that fits the corrected prediction best
        predicted = [(Ji @ history.motion(old.t_s, t_s)).reshape(2, 2) for Ji in old.J_px]
        measured = (pts_px - old.pts_px, pts_px[::-1] - old.pts_px)
        k = self.ratio
        pairs = [(pi, d) for pi in predicted for d in measured]
        p, m = min(pairs, key=lambda pm: float(np.sum((pm[1] - k * pm[0]) ** 2)))
        pp = float(np.sum(p * p))
        if pp < MIN_MOTION_PX**2:
            return
        self._sums *= MISMATCH_DECAY
        self._sums += (float(np.sum(m * p)), pp, float(np.sum(m * m)))
        self.pairs += 1


def same_model(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether two servo models (scales, ee_T_probe) differ by no more than a refinement.

    Within ``MODEL_CHANGE`` and ``MODEL_MOVE_M``, what was learnt through one (the mismatch, the wire estimates) holds
    for the other."""
    scales = float(np.max(np.abs(b[0] / a[0] - 1.0)))
    lever = float(np.linalg.norm(b[1][:3, 3] - a[1][:3, 3]))
    return scales <= MODEL_CHANGE and lever <= MODEL_MOVE_M
