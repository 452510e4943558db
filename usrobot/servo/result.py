"""What a servo task gives back (``ServoResult``) and the per-task statistics it is made of."""

from __future__ import annotations

import math
from array import array
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.outcome import Outcome

#: A point moved less than this (px) from its first position has no straight-line distance to compare with.
MIN_STRAIGHT_PX = 1e-6


@dataclass
class ServoResult:
    """Outcome of one servo task."""

    reason: Outcome
    message: str
    converged: bool
    time_to_converge_s: float | None
    final_error_px: float
    final_theta_u_deg: float
    iterations: int
    late_iterations: int
    skipped_frames: int
    compute_ms: np.ndarray
    stop_time_s: float | None
    fault_seen_time_s: float | None
    held_pixel_rc: np.ndarray | None = None
    held_base_T_ee: np.ndarray | None = None
    held_spread_px: float | None = None
    path_ratio: float | None = None
    extras: dict = field(default_factory=dict)
    #: the config key of the limit the stop cause broke, when it names one (``SafetyViolation.config_key``)
    config_key: str | None = None

    def summary(self) -> dict:
        """The ``summary.json`` fields."""
        cm = self.compute_ms
        return {
            "converged": self.converged,
            "reason": self.reason,
            "message": self.message,
            "time_to_converge_s": self.time_to_converge_s,
            "final_error_px": self.final_error_px,
            "final_theta_u_deg": self.final_theta_u_deg,
            "iterations": self.iterations,
            "late_iterations": self.late_iterations,
            "skipped_frames": self.skipped_frames,
            "compute_ms_median": float(np.median(cm)) if cm.size else None,
            "compute_ms_p99": float(np.percentile(cm, 99)) if cm.size else None,
            "compute_ms_max": float(np.max(cm)) if cm.size else None,
            "path_ratio": self.path_ratio,
            **self.extras,
        }


class IterationStats:
    """Compute time per iteration (8 bytes each), late iterations, skipped frames, the image path of P1, P2."""

    def __init__(self, frame_period_s: float) -> None:
        self.frame_period_s = frame_period_s
        self.compute_ms = array("d")
        self.late = 0
        self.skipped = 0
        self._last_index: int | None = None
        self.path_first: np.ndarray | None = None  # first and last points, length so far
        self.path_last = np.zeros((2, 2))
        self.path_len = np.zeros(2)

    def frame_seen(self, index: int) -> None:
        """Count the frames the source skipped before this one (index gaps)."""
        if self._last_index is not None and index > self._last_index + 1:
            self.skipped += index - self._last_index - 1
        self._last_index = index

    def iteration(self, ms: float) -> None:
        """One iteration took ``ms`` from frame to command; late if longer than a frame period."""
        self.compute_ms.append(ms)
        if ms > 1e3 * self.frame_period_s:
            self.late += 1

    def path(self, pts_px: np.ndarray) -> None:
        if self.path_first is None:
            self.path_first = pts_px.copy()
        else:
            step = pts_px - self.path_last
            self.path_len += np.hypot(step[:, 0], step[:, 1])
        self.path_last = pts_px.copy()

    def path_ratio(self) -> float | None:
        """Image path length over straight-line distance, mean over both points (1 = straight)."""
        if self.path_first is None:
            return None
        straight = np.hypot(*(self.path_last - self.path_first).T)
        ratios = [float(self.path_len[k] / straight[k]) for k in range(2) if straight[k] > MIN_STRAIGHT_PX]
        return float(np.mean(ratios)) if ratios else None


class ConvergenceHold:
    """Convergence: ``hold_frames`` frames in tolerance in a row, then the held frames of the sample.

    With ``hold_samples``, that many more frames whose mean pixel and pose are the task's sample (any frame out of
    tolerance starts over).

    With a ``frame_tolerance_px`` above ``tolerance_px``, a frame is in tolerance within the former, and the
    frames counted (the ``hold_frames``, then the held ones) must be within the latter on their mean error of
    each section (the held window slides until it is): a fused fit's jitter averages out of the sample, and
    held frames would otherwise not come in a row where the true sections sat still within tolerance. Equal
    tolerances test the same as each frame within ``tolerance_px`` (a mean of errors each within it is)."""

    def __init__(
        self, tolerance_px: float, tolerance_deg: float, in_tol_frames: int, hold_samples: int,
        frame_tolerance_px: float | None = None,
    ) -> None:  # fmt: skip
        self.tolerance_px, self.tolerance_deg = tolerance_px, tolerance_deg
        self.frame_tolerance_px = tolerance_px if frame_tolerance_px is None else frame_tolerance_px
        self.in_tol_frames, self.hold_samples = in_tol_frames, hold_samples
        self.in_tol = 0
        self.converged_at: float | None = None
        self.held_px: list[np.ndarray] = []
        self.held_T: list[np.ndarray] = []
        #: the last ``in_tol_frames`` frames in tolerance: each section's error (px)
        self._errors: deque[np.ndarray] = deque(maxlen=in_tol_frames)
        self._held_errors: list[np.ndarray] = []

    def update(
        self, t_s: float, err_px: float, tu_deg: float, pts_px: np.ndarray, base_T_ee: np.ndarray,
        d_px: np.ndarray | None = None,
    ) -> str | None:  # fmt: skip
        """Feed one frame; the end message when the task is done (converged, and held if asked), else None.

        ``err_px`` is the larger section error, ``d_px`` the (2, 2) errors themselves (needed for the mean test of
        a looser frame tolerance)."""
        if not (err_px <= self.frame_tolerance_px and tu_deg <= self.tolerance_deg):
            self.in_tol = 0
            self.held_px.clear()
            self.held_T.clear()
            self._errors.clear()
            self._held_errors.clear()
            self.converged_at = None
            return None
        self.in_tol += 1
        d = np.zeros((2, 2)) if d_px is None else np.asarray(d_px, dtype=float)
        self._errors.append(d)
        if self.in_tol >= self.in_tol_frames and self.converged_at is None and self._mean_ok(self._errors):
            self.converged_at = t_s
            if self.hold_samples <= 0:
                return f"converged in {self.converged_at:.2f} s"
        if self.converged_at is not None:
            self.held_px.append(pts_px.mean(axis=0))
            self.held_T.append(base_T_ee)
            self._held_errors.append(d)
            if len(self.held_px) >= self.hold_samples:
                if self._mean_ok(self._held_errors):
                    return f"converged in {self.converged_at:.2f} s, held"
                del self.held_px[0], self.held_T[0], self._held_errors[0]  # slide the held window
        return None

    def _mean_ok(self, errors: Iterable[np.ndarray]) -> bool:
        """Each section's mean error over ``errors`` within ``tolerance_px`` (always so with equal tolerances)."""
        if self.frame_tolerance_px <= self.tolerance_px:
            return True
        return float(np.max(np.linalg.norm(np.mean(list(errors), axis=0), axis=1))) <= self.tolerance_px

    def fill(self, result: ServoResult) -> None:
        """The held sample (mean pixel, its spread, mean pose) into ``result``, if frames were held."""
        if self.held_px:
            result.held_pixel_rc = np.mean(self.held_px, axis=0)
            result.held_spread_px = float(np.max(np.linalg.norm(np.array(self.held_px) - result.held_pixel_rc, axis=1)))
            result.held_base_T_ee = average_pose(self.held_T)


def average_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Mean of nearby poses: arithmetic mean of translations, chordal (scipy) mean of rotations."""
    arr = np.asarray(Ts)
    R = Rotation.from_matrix(arr[:, :3, :3]).mean().as_matrix()
    return geo.make_T(R, arr[:, :3, 3].mean(axis=0))


def final_theta_u_deg(tu: np.ndarray | None) -> float:
    """The orientation error (deg) of a theta-u vector (inf before the first measured frame)."""
    return math.inf if tu is None else math.degrees(float(np.linalg.norm(tu)))
