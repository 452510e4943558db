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
next); with the predictor, what it cannot know: ``servo.delay_uncertainty_s`` (the scanner's jitter, the
offset's error) plus one frame period.
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from usrobot.config import ServoConfig

#: ``lambda * D`` a gain is kept under (see the module docstring for why 0.5).
STABILITY_MARGIN = 0.5
#: The fraction of the image motion over the offset the predictor may get wrong: eq. (3) through the rough guess's
#: pixel scale (2.0e-4 m/px for 1.22e-4 true: the motion is off by up to 64 %); that part of the delay stays.
PREDICTION_ERROR = 0.64


def max_gain(delay_s: float, margin: float = STABILITY_MARGIN) -> float:
    """The largest gain lambda (1/s) with ``lambda * delay_s <= margin``; infinite for no delay."""
    if not (math.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay must be a finite number >= 0, got {delay_s!r}")
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got {margin!r}")
    return math.inf if delay_s == 0 else margin / delay_s


def loop_delay_s(time_offset_s: float, frame_period_s: float, cfg: ServoConfig, compensated: bool) -> float:
    """The delay ``D`` the gains must be stable for (module docstring): what the loop cannot compensate."""
    if time_offset_s == 0.0:
        return cfg.max_delay_s + frame_period_s
    if compensated:
        return cfg.delay_uncertainty_s + frame_period_s + PREDICTION_ERROR * abs(time_offset_s)
    return abs(time_offset_s) + frame_period_s


def twist_history(time_offset_s: float, frame_period_s: float, cfg: ServoConfig) -> TwistHistory | None:
    """The sent twists' history a task with this offset keeps for its predictor; None: no offset or no predictor."""
    if time_offset_s == 0.0 or not cfg.compensate_delay:
        return None
    return TwistHistory(abs(time_offset_s) + 4 * frame_period_s + cfg.delay_uncertainty_s)


class TwistHistory:
    """The twists sent (ee frame, after the safety guard) with the clock time each was sent at.

    A twist acts from its time until the next one's (the last one until now); before the first the arm is at rest.
    ``keep_s``: how far back ``motion`` is asked for (the offset, a few frame periods)."""

    def __init__(self, keep_s: float) -> None:
        self.keep_s = float(keep_s)
        self._t: deque[float] = deque()
        self._v: deque[np.ndarray] = deque()

    def sent(self, t_s: float, twist_ee: np.ndarray) -> None:
        """Record the twist sent at ``t_s`` (a stop is a zero twist)."""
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
