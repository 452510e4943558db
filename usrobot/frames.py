"""The one frame reader of every motion: grab timeout, lost frames, a frame's time and the pose it is paired with.

The servo task, the crossing check, the campaign's start check, the guarded moves and the sweeps all read
their frames here, so that the grab-timeout rule and the lost-frame counting exist once, and so that a frame's
time (``Frame.timestamp_s``, on the run's clock) is taken in one place: the source's stamp plus the image
source's ``time_offset_s`` (the time of the image content, PLUS's ``LocalTimeOffsetSec`` convention), added
here and nowhere else.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from usrobot import geometry as geo
from usrobot.interfaces import Frame, FrameTimeout, ImageSourceError

if TYPE_CHECKING:
    from usrobot.runtime import Devices

#: A grab waits this many frame periods for its frame (at least ``MIN_GRAB_TIMEOUT_S``) before the frame counts
#: as lost.
GRAB_TIMEOUT_PERIODS = 2.5
MIN_GRAB_TIMEOUT_S = 0.05
#: Poses kept for the interpolation at a frame's time (a few frame periods are enough without a time offset).
POSE_HISTORY = 32


#: Frames ``FrameReader.read_still`` skips at most beyond the assumed delay's before it gives up.
MAX_STILL_SKIP = 50


def unknown_delay_s(time_offset_set: bool, max_delay_s: float) -> float:
    """How long after the arm stopped its still frames may still show it moving, on top of their content times.

    None with an offset set (each frame's content time says when it was imaged); else the image delay the servo
    is kept stable for (``servo.max_delay_s``): a late scanner's frames would otherwise be taken for still ones."""
    return 0.0 if time_offset_set else float(max_delay_s)


def grab_timeout_s(frame_period_s: float) -> float:
    """How long a grab waits for a frame of a source of this period before the frame is lost."""
    return max(GRAB_TIMEOUT_PERIODS * frame_period_s, MIN_GRAB_TIMEOUT_S)


# -- the pose at a frame's time ----------------------------------------------------------------------------
def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The pose ``s`` of the way from ``a`` to ``b`` (linear in position, along the geodesic in rotation)."""
    if s <= 0.0:
        return a
    if s >= 1.0:
        return b
    R = a[:3, :3] @ geo.rotation_from_theta_u(s * geo.theta_u_fast(a[:3, :3].T @ b[:3, :3]))
    return geo.make_T(R, (1.0 - s) * a[:3, 3] + s * b[:3, 3])


class PoseHistory:
    """The last poses read, with the clock time they were read at.

    ``at(t)`` interpolates between the two readings around ``t`` (a frame is stamped when it was captured, which on
    a grabber is before ``grab`` returns and the pose after it is read; a late scanner's content is older still).
    Outside the history: the nearest reading."""

    def __init__(self, keep: int = POSE_HISTORY) -> None:
        self._t: deque[float] = deque(maxlen=keep)
        self._T: deque[np.ndarray] = deque(maxlen=keep)

    def add(self, t_s: float, base_T_ee: np.ndarray) -> None:
        if self._t and t_s < self._t[-1]:
            raise ValueError(f"pose readings must come in time order ({t_s} after {self._t[-1]})")
        self._t.append(t_s)
        self._T.append(base_T_ee)

    def at(self, t_s: float) -> np.ndarray:
        if not self._t:
            raise ValueError("no pose read yet")
        if t_s >= self._t[-1]:
            return self._T[-1]
        for i in range(len(self._t) - 2, -1, -1):
            t0 = self._t[i]
            if t_s >= t0:
                t1 = self._t[i + 1]
                return interpolate_pose(self._T[i], self._T[i + 1], (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0)
        return self._T[0]


def history_length(time_offset_s: float, frame_period_s: float) -> int:
    """Pose readings (one a frame) to keep so that a frame's content time, ``time_offset_s`` away, is inside."""
    return max(POSE_HISTORY, math.ceil(abs(time_offset_s) / frame_period_s) + 4)


class FrameReader:
    """Frames of one task or motion from ``dev.source``, at their content time, with the pose of each.

    Each grab is bounded by ``grab_timeout_s``; each frame's time is moved to its content time by
    ``dev.time_offset_s``; ``pose`` gives the flange pose of a frame.

    ``grab`` counts lost frames in a row (``lost``); at each the arm is stopped (nothing moves on a stale
    image), and more than ``max_lost`` of them raise ``ImageSourceError``. ``reset_on_frame``: a frame ends a
    run of lost ones; without it the owner decides (the servo task also counts frames without both sections,
    and resets ``lost`` when they are found). ``track_poses`` (always with a time offset or filtered stamps,
    ``usrobot.stamps``): the pose is read after every frame, so that ``pose`` interpolates the readings at the
    frame's content time.
    """

    def __init__(self, dev: Devices, max_lost: int = 0, reset_on_frame: bool = True, track_poses: bool = False) -> None:
        self.source, self.robot, self.clock = dev.source, dev.robot, dev.clock
        self.max_lost, self.reset_on_frame = max_lost, reset_on_frame
        self.timeout_s = grab_timeout_s(dev.source.frame_period_s)
        self.lost = 0
        self.time_offset_s = float(getattr(dev, "time_offset_s", 0.0))
        keep = history_length(self.time_offset_s, dev.source.frame_period_s)
        # a frame's time is not its delivery's with an offset or filtered stamps: the pose then is interpolated
        filtered = getattr(dev.source, "window", 0) > 0
        self.poses = PoseHistory(keep) if track_poses or filtered or self.time_offset_s != 0.0 else None
        self.last: Frame | None = None

    def read(self) -> Frame:
        """The next frame; a lost one raises ``FrameTimeout`` (a motion that cannot go on without it)."""
        frame = self.source.grab(timeout_s=self.timeout_s)
        if self.time_offset_s != 0.0:
            off = self.time_offset_s
            frame = replace(frame, timestamp_s=frame.timestamp_s + off, time_offset_s=frame.time_offset_s + off)
        if self.poses is not None:
            self.poses.add(self.clock.now(), self.robot.pose())
        self.last = frame
        return frame

    def pose(self, frame: Frame | None = None) -> np.ndarray:
        """The flange pose when ``frame`` (default: the last one read) was imaged.

        Interpolated at its content time from the poses read with the frames; without pose tracking, the pose read
        now (no offset)."""
        frame = frame if frame is not None else self.last
        if self.poses is None or frame is None:
            return self.robot.pose()
        return self.poses.at(frame.timestamp_s)

    def read_still(self, since_s: float, unknown_delay_s: float = 0.0) -> Frame:
        """The first frame imaged after ``since_s`` (the clock time the arm came to rest), the later ones skipped.

        A frame's content time says when it was imaged (its stamp + the offset); with no offset set, the image
        delay the owner assumes (``unknown_delay_s``: ``servo.max_delay_s``) is waited on top, since a late
        scanner's frames would otherwise show the arm before it stopped. Each read is bounded by the grab timeout,
        the skipping by that delay's frames + ``MAX_STILL_SKIP``."""
        limit = math.ceil(unknown_delay_s / self.source.frame_period_s) + MAX_STILL_SKIP
        for _ in range(limit):
            frame = self.read()
            if frame.timestamp_s >= since_s + unknown_delay_s:
                return frame
        raise FrameTimeout(f"no frame imaged after the arm stopped within {limit} frames (the source's time "
                           f"offset {self.time_offset_s:+.3f} s, {unknown_delay_s:g} s more assumed)")

    def grab(self) -> Frame | None:
        """The next frame, or None for a lost one (the arm stopped, the frame counted)."""
        try:
            frame = self.read()
        except FrameTimeout as exc:
            self.lost += 1
            self.robot.stop()
            if self.lost > self.max_lost:
                raise ImageSourceError(f"image lost for {self.lost} frames: {exc}") from exc
            return None
        if self.reset_on_frame:
            self.lost = 0
        return frame
