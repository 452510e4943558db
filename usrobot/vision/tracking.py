"""What the extractor tracks between frames besides the points: the separation P2 - P1 and its direction.

Near the crossing the two sections fuse and look alike, so which one is wire 1 is decided by where the
separation ``s = P2 - P1`` is predicted to be: an alpha-beta tracker of ``s`` with a drift term, fed with
the caller's predicted change of ``s`` (eq. (3) and the commanded twist) when there is one. Within
``COAST_SEP_PX`` of 0 the fused fit's ``|s|`` is noise-floored and says nothing about the side, so the
tracker dead-reckons there (``update_track``): it carries a crossing through at the speed it came with, or
follows the caller's prediction. The direction of ``s`` is learnt while apart (``update_direction``) or
given by the caller from the wire estimates (``separation_direction``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_DIRECTION_EMA = 0.3  # weight of a new separated frame's P2 - P1 direction in the learnt separation direction
# Separation tracker (alpha-beta on P2 - P1, with the caller's predicted change as control input): its
# prediction decides which fused section is wire 1. The drift term learns what the caller's prediction
# misses (all of the motion without one; the lever-arm error of a rough calibration with one).
_TRACK_ALPHA = 0.5
_TRACK_BETA = 0.25
# The drift learns less and less from the fused fit below ``LEARN_SEP_PX`` and nothing below
# ``COAST_SEP_PX`` (``update_track``). A drift change per frame is bounded (the probe has inertia).
COAST_SEP_PX = 0.75
LEARN_SEP_PX = 2.0
_MAX_DRIFT_STEP_PX = 0.1
_COAST_DRIFT_DECAY = 0.9  # per coasting frame when the caller predicts the motion: trust its prediction there


@dataclass(frozen=True, slots=True)
class SectionPrediction:
    """What a servo knows about the next frame before it is seen (all optional).

    ``points_px``: (2, 2) where P1 and P2 are expected, (row, col): the last ordered points moved by the
    commanded twist through eq. (3). ``separation_dir_px``: (2,) direction (row, col; any length, sign
    free) along which P2 - P1 lies near the crossing, from the estimated wire directions
    (``separation_direction``). The extractor uses them for the ROI, the fused-or-lost decision, the labels
    through fusion and crossing, and the fused fit's separation prior; they never replace the history.
    """

    points_px: np.ndarray | None = None
    separation_dir_px: np.ndarray | None = None


def separation_direction(u1_probe: np.ndarray, u2_probe: np.ndarray, scales_m_per_px: np.ndarray) -> np.ndarray:
    """Unit (row, col) direction of P2 - P1 in the image for wires of probe-frame directions ``u1``, ``u2``.

    A plane at distance ``d`` from the crossing cuts wire ``i`` at ``-d (u_ix, u_iy) / u_iz`` from the
    crossing's projection, so ``P2 - P1 = d (a1 - a2)`` with ``a_i = (u_ix, u_iy) / u_iz``, for every ``d``
    and only a function of the probe's orientation; in pixels divide by (Sx, Sy).
    """
    u1, u2 = np.asarray(u1_probe, float), np.asarray(u2_probe, float)
    v = (u1[:2] / u1[2] - u2[:2] / u2[2]) / np.asarray(scales_m_per_px, float)
    n = float(np.hypot(v[0], v[1]))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"no separation direction for wire directions {u1.tolist()} and {u2.tolist()}")
    return v / n


@dataclass(frozen=True, slots=True)
class Tracking:
    """The tracker's state after the last frame, prepared for this one."""

    track: np.ndarray | None = None  # (2, 2): filtered P2 - P1, its drift per frame
    sep_predicted: np.ndarray | None = None  # P2 - P1 expected in this frame (both points known only)
    controlled: bool = False  # the caller predicted this frame's change of P2 - P1
    direction: np.ndarray | None = None  # learnt P2 - P1 direction (unit, sign free)
    prior_direction: np.ndarray | None = None  # the caller's direction (the wire estimates)


def start_tracking(
    state: Tracking, track: np.ndarray | None, sep: np.ndarray, sep_velocity: np.ndarray, control: np.ndarray | None
) -> Tracking:
    """``state`` with this frame's prediction of P2 - P1.

    From the last ``track`` (or, first, from the last points' separation ``sep`` and its velocity) and the
    caller's predicted change ``control``."""
    if track is None:
        track = np.array([sep, sep_velocity if control is None else sep_velocity - control])
    predicted = track[0] + track[1] if control is None else track[0] + track[1] + control
    return Tracking(track, predicted, control is not None, state.direction, state.prior_direction)


def fit_direction(prev: Tracking, sigma_px: float) -> tuple[np.ndarray, float]:
    """Direction of the fused separation and the prior std across it.

    The caller's direction (the wire estimates) holds for every plane position: held to ``sigma_px``.
    Without it the fit is free along the tracker's predicted separation while that is long enough to
    show its own direction, and held to the direction last seen (apart, or fused and long) when shorter.
    """
    if prev.prior_direction is not None:
        return prev.prior_direction, sigma_px
    n = float(np.hypot(*prev.sep_predicted))
    if n >= LEARN_SEP_PX or prev.direction is None:
        return (prev.sep_predicted / n if n > 0.0 else np.array([0.0, 1.0])), math.inf
    return prev.direction, sigma_px


def update_track(prev: Tracking | None, points: np.ndarray) -> np.ndarray:
    """Alpha-beta update of the separation tracker with this frame's P2 - P1.

    Within ``COAST_SEP_PX`` of 0 the measured |P2 - P1| is noise-floored (it cannot go below 0), and its
    sign is the tracker's own choice: it is not used there unless it clearly leaves that zone. The tracker
    then dead-reckons with its drift (and the caller's predicted change), so it goes through a crossing at
    the speed it came with, or follows the caller's prediction, instead of bouncing off 0.
    """
    sr, sc = float(points[1, 0] - points[0, 0]), float(points[1, 1] - points[0, 1])
    if prev is None or prev.track is None or prev.sep_predicted is None:
        return np.array([[sr, sc], [0.0, 0.0]])
    pr, pc = prev.sep_predicted.tolist()
    (_, _), (dr, dc) = prev.track.tolist()
    dist = math.hypot(pr, pc)
    if dist < COAST_SEP_PX and math.hypot(sr, sc) < 2.0 * COAST_SEP_PX:
        k = _COAST_DRIFT_DECAY if prev.controlled else 1.0
        return np.array([[pr, pc], [k * dr, k * dc]])
    ir, ic = sr - pr, sc - pc
    gain = _TRACK_BETA * min(max((dist - COAST_SEP_PX) / (LEARN_SEP_PX - COAST_SEP_PX), 0.0), 1.0)
    step = gain * math.hypot(ir, ic)
    if step > _MAX_DRIFT_STEP_PX:
        gain *= _MAX_DRIFT_STEP_PX / step
    return np.array([[pr + _TRACK_ALPHA * ir, pc + _TRACK_ALPHA * ic], [dr + gain * ir, dc + gain * ic]])


def update_direction(old: np.ndarray | None, sep: np.ndarray) -> np.ndarray | None:
    """Exponential mean of the unit P2 - P1 direction (sign free: aligned with the old one first)."""
    r, c = float(sep[0]), float(sep[1])
    n = math.hypot(r, c)
    if not n > 0.0:
        return old
    r, c = r / n, c / n
    if old is None:
        return np.array([r, c])
    o_r, o_c = old.tolist()
    if r * o_r + c * o_c < 0.0:
        r, c = -r, -c
    r, c = (1.0 - _DIRECTION_EMA) * o_r + _DIRECTION_EMA * r, (1.0 - _DIRECTION_EMA) * o_c + _DIRECTION_EMA * c
    n = math.hypot(r, c)
    return np.array([r / n, c / n])
