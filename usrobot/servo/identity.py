"""Which section is which wire, through fusion: a label-swap detector driven by the interaction matrix.

Near fusion the image alone cannot tell a crossing from a bounce, so the extractor's frame-to-frame tracking
may swap P1 and P2. A swap is not harmless: with the labels exchanged, the part of eq. (3) that couples the
separation ``P1 - P2`` to the plane's normal motion changes sign, and the servo pushes the plane away from
the crossing. That is also what makes a swap visible: the measured change of ``P1 - P2`` then runs against
the change predicted by ``L_s`` for the twist actually commanded. The detector accumulates the agreement of
measured and predicted changes (an exponentially weighted correlation) and swaps the labels back when they
clearly disagree. It relies on the same model accuracy as the servo's own convergence, and nothing here
depends on the calibration being right.

A second, geometric vote (``wire_labels``): once the wire lines are learnt, the section next to where wire
1's estimated line cuts the image plane is P1, on every frame where the lines say so clearly. It keeps the
estimators consistent (a swap through fusion not undone fed wire 2's points to wire 1's estimator) and ends a
crossing taken for a bounce, which otherwise drove the sections apart until a pose timed out.
"""

from __future__ import annotations

import math

import numpy as np

#: Per-component variance (px^2) of a fused fit's frame-to-frame separation change about its prediction before
#: any fused frame was seen: B-mode sections' fused fits jitter by 0.7-1.1 px (std of the separation)
FUSED_NOISE_PX2 = 1.0
NOISE_EMA = 0.1  # weight of a fused frame's residual in that variance
NOISE_CLIP = 9.0  # a residual counts at most this many times the current variance (a swap is not noise)
NOISE_SIGMAS = 3.0  # how far out of the fused frames' noise the disagreement must be to swap


class SectionIdentity:
    """Keeps P1 = wire 1 by undoing swaps that make ``d(P1 - P2)`` oppose its prediction ``(L1 - L2) v dt``."""

    def __init__(self, decay: float = 0.9, threshold: float = -0.3, min_pred_px: float = 0.05,
                 max_sep_px: float = 40.0, min_dwell_frames: int = 0) -> None:
        self.decay = decay
        self.threshold = threshold
        self.min_pred_px = min_pred_px
        self.max_sep_px = max_sep_px
        #: frames after a swap before the next may happen: the evidence for a swap back must span them.
        #: With a poor L_s estimate both labellings can disagree with one frame's prediction, and the labels
        #: (and the command) then flipped every frame; the paper's law, though, needs the quick correction
        #: (its rotation comes from the visual task, so a wrong label held for 5 frames can tilt the probe)
        self.min_dwell_frames = min_dwell_frames
        self._since_swap = min_dwell_frames
        self._corr = 0.0
        self._energy = 0.0
        self._prev_sep: np.ndarray | None = None
        self._pred: np.ndarray | None = None
        self._spread = 0.0
        self._noise = FUSED_NOISE_PX2
        self._prev_fused = False
        self.swaps = 0

    def reset(self) -> None:
        """Forget the motion history (after lost frames, or when the robot was moved otherwise)."""
        self._prev_sep = None
        self._pred = None
        self._corr = self._energy = self._spread = 0.0
        self._since_swap = self.min_dwell_frames

    def order(self, pts_px: np.ndarray, fused: bool = False, lines: bool | None = None) -> np.ndarray:
        """The frame's points (2, 2), swapped back if the last frames show a label swap.

        ``fused``: the points come from a fused fit, whose separation jitters about as much as it moves; the
        evidence then carries that noise (``_spread``, the variance of the correlation about what agreeing
        labels would give) and a swap needs the disagreement ``NOISE_SIGMAS`` standard deviations out of it.
        ``lines``: the learnt wire lines' verdict on this frame (``wire_labels``: True swap, False keep, None
        nothing). Where they give one it stands, and the motion evidence starts again: a disagreement of
        measured and predicted motion that the geometry contradicts is the model's error (wire estimates still
        poor), not a swap.
        """
        pts = np.asarray(pts_px, dtype=float)
        sep = pts[0] - pts[1]
        if lines is not None:
            if lines:
                pts, sep = pts[::-1].copy(), -sep
                self.swaps += 1
                self._since_swap = 0
            self._corr = self._energy = self._spread = 0.0
        elif self._prev_sep is not None and self._pred is not None:
            # the extractor keeps its own frame-to-frame order: compare with the previous (ordered) frame
            d = sep - self._prev_sep
            pp = float(self._pred @ self._pred)
            self._corr = self.decay * self._corr + float(d @ self._pred)
            self._energy = self.decay * self._energy + pp
            self._spread *= self.decay
            if fused or self._prev_fused:  # a change to or from a fused frame carries its fit's noise
                self._spread += self._noise * pp
                r = d - self._pred
                self._noise += NOISE_EMA * (min(0.5 * float(r @ r), NOISE_CLIP * self._noise) - self._noise)
            near = math.hypot(sep[0], sep[1]) < self.max_sep_px
            self._since_swap += 1
            dwelt = self._since_swap >= self.min_dwell_frames
            clear = self._energy - self._corr > NOISE_SIGMAS * math.sqrt(self._spread)
            if (
                dwelt and near and clear and self._energy > self.min_pred_px**2
                and self._corr < self.threshold * self._energy
            ):
                pts = pts[::-1].copy()
                sep = -sep
                self.swaps += 1
                self._since_swap = 0
                self._corr = self._energy = self._spread = 0.0
        self._prev_sep = sep
        self._prev_fused = fused
        self._pred = None
        return pts

    def predict(self, L: np.ndarray, twist_probe: np.ndarray, dt_s: float, scales: np.ndarray) -> None:
        """Record the change of ``P1 - P2`` (px) expected over the next frame from the commanded probe twist."""
        ds = (L[0:2] - L[2:4]) @ twist_probe * dt_s
        self._pred = ds / scales


#: The wire lines must be learnt from this many points each before they may relabel a frame
MIN_LINE_UPDATES = 25
#: and must place both sections within this share of their separation (else they say nothing)
LINE_GATE = 0.25


def wire_labels(pts_m: np.ndarray, lines_m: tuple[np.ndarray | None, np.ndarray | None]) -> bool | None:
    """Whether the labels of ``pts_m`` should be swapped (True) or kept (False); None where the lines do not tell.

    ``pts_m``: (2, 2) probe-frame x, y of P1, P2. Swapped or kept so that each point is the section of the wire
    whose estimated line (``LineEstimator.plane_point``, in the same order) cuts the image plane next to it.

    This is what keeps the wire estimators consistent: a label swapped through fusion and not undone would feed
    wire 2's points to wire 1's estimator. Only decisive frames count: the lines must place both sections within
    ``LINE_GATE`` of their separation under one labelling; near the crossing nothing is decided.
    """
    q1, q2 = lines_m
    if q1 is None or q2 is None:
        return None
    p1, p2 = pts_m
    same = float(np.sum((p1 - q1) ** 2) + np.sum((p2 - q2) ** 2))
    cross = float(np.sum((p1 - q2) ** 2) + np.sum((p2 - q1) ** 2))
    gate = (LINE_GATE * float(np.hypot(*(p2 - p1)))) ** 2
    if min(same, cross) > gate:
        return None
    return cross < same
