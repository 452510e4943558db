"""The one frame reader of every motion: how long a grab waits, and what a lost frame does.

The servo task, the crossing check, the campaign's start check, the guarded moves and the sweeps all read
their frames here, so that the grab-timeout rule and the lost-frame counting exist once (and whatever a frame's
time will need, in one place).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from usrobot.interfaces import Frame, FrameTimeout, ImageSourceError

if TYPE_CHECKING:
    from usrobot.runtime import Devices

#: A grab waits this many frame periods for its frame (at least ``MIN_GRAB_TIMEOUT_S``) before the frame counts
#: as lost.
GRAB_TIMEOUT_PERIODS = 2.5
MIN_GRAB_TIMEOUT_S = 0.05


def grab_timeout_s(frame_period_s: float) -> float:
    """How long a grab waits for a frame of a source of this period before the frame is lost."""
    return max(GRAB_TIMEOUT_PERIODS * frame_period_s, MIN_GRAB_TIMEOUT_S)


class FrameReader:
    """Frames of one task or motion from ``dev.source``, each grab bounded by ``grab_timeout_s``.

    ``grab`` counts lost frames in a row (``lost``); at each the arm is stopped (nothing moves on a stale
    image), and more than ``max_lost`` of them raise ``ImageSourceError``. ``reset_on_frame``: a frame ends a
    run of lost ones; without it the owner decides (the servo task also counts frames without both sections,
    and resets ``lost`` when they are found).
    """

    def __init__(self, dev: Devices, max_lost: int = 0, reset_on_frame: bool = True) -> None:
        self.source, self.robot = dev.source, dev.robot
        self.max_lost, self.reset_on_frame = max_lost, reset_on_frame
        self.timeout_s = grab_timeout_s(dev.source.frame_period_s)
        self.lost = 0

    def read(self) -> Frame:
        """The next frame; a lost one raises ``FrameTimeout`` (a motion that cannot go on without it)."""
        return self.source.grab(timeout_s=self.timeout_s)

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
