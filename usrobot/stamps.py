"""Frame stamps filtered on the source's frame clock: the grabber's arrival jitter taken out, as PLUS does.

A scanner images its frames on a regular clock; the grabber stamps each when it arrives, later by a transfer and
scheduling delay that varies from frame to frame (USB, the OS). Paired with poses at those stamps, a sweep at 10
mm/s puts each frame ``v * jitter`` off along the motion. PLUS filters every device's stamps
(``vtkPlusTimestampedCircularBuffer``, ``AveragedItemsForFiltering`` 20): a least-squares line of stamp against
frame number over the last frames, the current frame's stamp read off the line, the fit rejected when it is far
from the stamp. ``StampFilter`` does the same, with the frame number counted from the stamps themselves (a step of
n frame periods is n frames: frames the driver or the grabber dropped keep their place on the clock, whatever the
driver's own ``Frame.index`` counts), and wraps every image source in ``usrobot.runtime.open_devices``
(``image_source.stamp_filter_frames``; 0 leaves the stamps as the driver gives them).

A stamp the line does not explain (further from it than ``OUTLIER_SIGMAS`` sds of a new stamp about the fit, at least
``OUTLIER_FLOOR_S``, or less than half a fitted period after the last) keeps its own and is left out of the fit, as
PLUS rejects a filtered stamp too far from its own: a frame held up on its way, or the one bunched behind it.
``OUTLIER_RUN`` of them in a row on one side mean the clock moved under the fit (a reopened grabber, a stalled
source): the fit starts again from them; the first ``MIN_FIT_FRAMES`` of every fit keep their own stamps (a stamp
too soon after the last before there is a fit starts one). The count uses the fitted period once there is a fit (a
source's nominal period may be off). A stamp given is never before the previous one (``MIN_STEP_S`` after it at
least): frames stay in order. A move of the clock by less than the fit's band is not told from jitter: the fit takes
it in over its window."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from usrobot.interfaces import Frame, ImageSource
from usrobot.wrappers import SourceWrapper

#: PLUS's default window (``AveragedItemsForFiltering``) is 20; a video clock is crystal-stable, and 50 frames (2 s at
#: 25 Hz) take the jitter down to 0.28 of its sd at the newest frame, against 0.43 (docs/benchmarks.md, issue 27).
DEFAULT_FILTER_FRAMES = 50
#: Frames a fit needs before its line gives the stamps (before that, each frame keeps its own).
MIN_FIT_FRAMES = 5
#: A stamp further from the line than this many sds (a new stamp's about the fitted line), and than
#: ``OUTLIER_FLOOR_S``, is not on it ...
OUTLIER_SIGMAS = 3.0
OUTLIER_FLOOR_S = 0.001
#: ... once the fit has this many frames (a residual sd of fewer is too rough to judge by)
OUTLIER_MIN_FRAMES = 10
#: stamps off the line in a row, on one side, that make a new clock
OUTLIER_RUN = 3
#: A stamp this close to the line is kept as it is (a regular clock's stamps stay bit for bit the driver's).
NEGLIGIBLE_S = 1e-9
#: A stamp not after the previous one given is moved to this much after it (frames stay in order).
MIN_STEP_S = 1e-6


class StampLine:
    """The filter itself: each stamp given read off the line fitted over the last ``frames``.

    The stamps come in order, one a frame, of a source of period ``period_s``. ``StampFilter`` runs it on a
    source's frames, ``filter_stamps`` on a recorded session's."""

    def __init__(self, period_s: float, frames: int = DEFAULT_FILTER_FRAMES) -> None:
        if frames < MIN_FIT_FRAMES:
            raise ValueError(f"a stamp filter needs at least {MIN_FIT_FRAMES} frames, not {frames}")
        self.period_s, self.frames = period_s, frames
        self._count: deque[float] = deque(maxlen=frames)
        self._stamp: deque[float] = deque(maxlen=frames)
        self._pending: list[tuple[float, bool]] = []  #: (stamp, above the line) of the stamps off it in a row
        self._slope: float | None = None  #: the fitted period, once there is a fit
        self._last_out = -math.inf
        self.restarts = 0  #: fits started again after a stamp off the clock (not counting the first)

    def filter(self, raw_s: float) -> float:
        """The stamp of the frame stamped ``raw_s`` (the driver's), read off the fitted line."""
        if not self._stamp:
            return self._emit(self._start([raw_s]))
        n = round((raw_s - self._stamp[-1]) / (self._slope or self.period_s))
        if len(self._count) < MIN_FIT_FRAMES:
            if n < 1:  # too soon after the last, and no fit to judge it by: a new clock
                self.restarts += 1
                return self._emit(self._start([raw_s]))
            self._accept(self._count[-1] + n, raw_s)
            return self._emit(raw_s)
        count = self._count[-1] + max(n, 1)  # too soon after the last: the next frame, off the line
        line, sd = self._fit(count)
        r = raw_s - line
        if len(self._count) >= OUTLIER_MIN_FRAMES and abs(r) > max(OUTLIER_SIGMAS * sd, OUTLIER_FLOOR_S):
            if self._pending and self._pending[-1][1] != (r > 0):
                self._pending.clear()
            self._pending.append((raw_s, r > 0))
            if len(self._pending) < OUTLIER_RUN:
                return self._emit(raw_s)
            self.restarts += 1
            return self._emit(self._start([t for t, _side in self._pending]))
        self._pending.clear()
        self._accept(count, raw_s)
        line = self._fit(count)[0]  # with this frame in, as PLUS fits
        return self._emit(raw_s if abs(raw_s - line) < NEGLIGIBLE_S else line)

    def _emit(self, t_s: float) -> float:
        """``t_s``, or just after the last stamp given if it is not later (frames stay in order)."""
        if t_s <= self._last_out:
            t_s = self._last_out + MIN_STEP_S
        self._last_out = t_s
        return t_s

    def _fit(self, count: float) -> tuple[float, float]:
        """The fitted line's stamp at ``count`` and the sd of a new stamp about it (the residuals' and the line's)."""
        c = np.asarray(self._count)
        s = np.asarray(self._stamp)
        cm, sm = c.mean(), s.mean()
        sxx = float(((c - cm) ** 2).sum())
        slope = float(((c - cm) * (s - sm)).sum() / sxx)
        self._slope = slope if slope > 0 else None
        res = s - (sm + slope * (c - cm))
        sd = float(np.sqrt((res ** 2).sum() / max(len(c) - 2, 1)))
        return float(sm + slope * (count - cm)), sd * float(np.sqrt(1.0 + 1.0 / len(c) + (count - cm) ** 2 / sxx))

    def _accept(self, count: float, raw_s: float) -> None:
        self._count.append(count)
        self._stamp.append(raw_s)

    def _start(self, stamps: list[float]) -> float:
        """A new fit from ``stamps`` (counted on the nominal period from the first); the newest, its own."""
        self._count.clear()
        self._stamp.clear()
        self._pending.clear()
        self._slope = None
        for t in stamps:
            self._accept(float(round((t - stamps[0]) / self.period_s)), t)
        return stamps[-1]


class StampFilter(SourceWrapper):
    """``inner``'s frames with their stamps on the line fitted over the last ``frames`` (stamp vs frame count).

    ``frames`` is the config's window; a source that says otherwise once open (``ImageSource.stamp_filter_frames``:
    a recorded session's own window, or 0 for stamps filtered already) is filtered as it says; 0 passes the
    stamps through."""

    def __init__(self, inner: ImageSource, frames: int = DEFAULT_FILTER_FRAMES) -> None:
        super().__init__(inner)
        self.frames = frames
        self.line: StampLine | None = None

    @property
    def window(self) -> int:
        """The window in use (0: the stamps as the driver gives them)."""
        return 0 if self.line is None else self.line.frames

    @property
    def restarts(self) -> int:
        return 0 if self.line is None else self.line.restarts

    def open(self) -> None:
        super().open()
        frames = window_for(self.inner, self.frames)
        # the period a driver knows once open
        self.line = StampLine(self.inner.frame_period_s, frames) if frames else None

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = super().grab(timeout_s)
        if self.line is None:
            return frame
        return replace(frame, timestamp_s=self.line.filter(frame.timestamp_s))


def window_for(source: ImageSource, configured: int) -> int:
    """The stamp filter's window for the opened ``source``: what it says, else ``configured``.

    What it says: ``ImageSource.stamp_filter_frames`` (a replayed session's own window, 0 for stamps filtered
    already)."""
    said = source.stamp_filter_frames
    return configured if said is None else said


def residual_sd_factor(frames: int) -> float:
    """The sd of a filtered stamp about the frame clock, in units of the arrival jitter's sd.

    That of a least-squares line over ``frames`` unit steps read at its newest point: sqrt(1/n + 3 (n-1) /
    (n (n+1))); 0.43 at 20 frames, 0.28 at 50; 1 without the filter (0)."""
    n = frames
    return 1.0 if not n else math.sqrt(1.0 / n + ((n - 1) / 2) ** 2 / (n * (n * n - 1) / 12))


def filter_stamps(stamps: Sequence[float], period_s: float, frames: int) -> np.ndarray:
    """``stamps`` (a recorded session's, in order) as the run's filter gave them (``frames`` 0: as they are)."""
    if not frames:
        return np.asarray(stamps, dtype=float)
    line = StampLine(period_s, frames)
    return np.array([line.filter(float(t)) for t in stamps])
