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
``OUTLIER_FLOOR_S``) keeps its own and is left out of the fit, as PLUS rejects a filtered stamp too far from its
own: a frame held up on its way. ``OUTLIER_RUN`` of them in a row on one side mean the clock moved under the fit (a
reopened grabber, a stalled source): the fit starts again from them, as it does at a stamp not a period after the
last one; the first ``MIN_FIT_FRAMES`` of every fit keep their own stamps. A frame's stamp is thus its own or
within a few sds of it: in order whenever the driver's stamps are a jitter apart.
A move of the clock by less than those sds is not told from jitter: the fit takes it in over its window."""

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


class StampLine:
    """The filter itself: each stamp given read off the line fitted over the last ``frames``.

    The stamps come in order, one a frame, of a source of period ``period_s``. ``StampFilter`` runs it on a
    source's frames, ``filter_stamps`` on a recorded session's."""

    def __init__(self, period_s: float, frames: int = DEFAULT_FILTER_FRAMES) -> None:
        if frames < MIN_FIT_FRAMES:
            raise ValueError(f"a stamp filter needs at least {MIN_FIT_FRAMES} frames, not {frames}")
        self.period_s = period_s
        self._count: deque[float] = deque(maxlen=frames)
        self._stamp: deque[float] = deque(maxlen=frames)
        #: (count, stamp, above the line) of the stamps off the line in a row
        self._pending: list[tuple[float, float, bool]] = []
        self.restarts = 0  #: fits started again after a stamp off the clock (not counting the first)

    def reset(self) -> None:
        """Forget the fit (a source opened again)."""
        self._restart()
        self.restarts = 0

    def filter(self, raw_s: float) -> float:
        """The stamp of the frame stamped ``raw_s`` (the driver's), read off the fitted line."""
        if not self._stamp:
            return self._start([(0.0, raw_s)])
        period = self.period_s
        n = round((raw_s - self._stamp[-1]) / period)
        if n < 1:
            self.restarts += 1
            return self._start([(0.0, raw_s)])
        count = self._count[-1] + n
        if len(self._count) < MIN_FIT_FRAMES:
            self._accept(count, raw_s)
            return raw_s
        line, sd = self._fit(count)
        r = raw_s - line
        if len(self._count) >= OUTLIER_MIN_FRAMES and abs(r) > max(OUTLIER_SIGMAS * sd, OUTLIER_FLOOR_S):
            if self._pending and self._pending[-1][2] != (r > 0):
                self._pending.clear()
            self._pending.append((count, raw_s, r > 0))
            if len(self._pending) < OUTLIER_RUN:
                return raw_s
            self.restarts += 1
            t0 = self._pending[0][1]
            return self._start([(float(round((t - t0) / period)), t) for _c, t, _side in self._pending])
        self._pending.clear()
        self._accept(count, raw_s)
        line = self._fit(count)[0]  # with this frame in, as PLUS fits
        return raw_s if abs(raw_s - line) < NEGLIGIBLE_S else line

    def _fit(self, count: float) -> tuple[float, float]:
        """The fitted line's stamp at ``count`` and the sd of a new stamp about it (the residuals' and the line's)."""
        c = np.asarray(self._count)
        s = np.asarray(self._stamp)
        cm, sm = c.mean(), s.mean()
        sxx = float(((c - cm) ** 2).sum())
        slope = float(((c - cm) * (s - sm)).sum() / sxx)
        res = s - (sm + slope * (c - cm))
        sd = float(np.sqrt((res ** 2).sum() / max(len(c) - 2, 1)))
        return float(sm + slope * (count - cm)), sd * float(np.sqrt(1.0 + 1.0 / len(c) + (count - cm) ** 2 / sxx))

    def _accept(self, count: float, raw_s: float) -> None:
        self._count.append(count)
        self._stamp.append(raw_s)

    def _start(self, frames: list[tuple[float, float]]) -> float:
        """A new fit from ``frames`` (count, stamp); the stamp of the newest, its own."""
        self._restart()
        for c, t in frames:
            self._accept(c, t)
        return frames[-1][1]

    def _restart(self) -> None:
        self._count.clear()
        self._stamp.clear()
        self._pending.clear()


class StampFilter(SourceWrapper):
    """``inner``'s frames with their stamps on the line fitted over the last ``frames`` (stamp vs frame count)."""

    def __init__(self, inner: ImageSource, frames: int = DEFAULT_FILTER_FRAMES) -> None:
        super().__init__(inner)
        self.frames = frames
        self.line = StampLine(inner.frame_period_s, frames)

    @property
    def restarts(self) -> int:
        return self.line.restarts

    def open(self) -> None:
        super().open()
        self.line = StampLine(self.inner.frame_period_s, self.frames)  # the period a driver knows once open

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = super().grab(timeout_s)
        return replace(frame, timestamp_s=self.line.filter(frame.timestamp_s))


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
