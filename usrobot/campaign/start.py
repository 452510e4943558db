"""The campaign's start stage: both wire sections in view and apart before any pose, else the campaign stops.

Read without tracking history, one blob is one section, or both fused, which nothing tells apart. With
``campaign.start_search_m``, one blob sends the probe along its normal, step by step each way (two touching
sections part there, as the plane moves off the crossing), and back where it was when that finds nothing.
"""

from __future__ import annotations

import logging

import numpy as np

from usrobot.campaign.context import CampaignContext, CampaignFailed, CampaignStop
from usrobot.frames import FrameReader, unknown_delay_s
from usrobot.motion import move_to
from usrobot.vision.extract import PointExtractor, PointsResult

log = logging.getLogger(__name__)

#: Frames read at the start (no tracking history); most of them must show two separate sections.
START_FRAMES = 3


def separate(found: list[PointsResult]) -> list[PointsResult]:
    """The frames that show two separate sections, if they are most of ``found`` (else none)."""
    apart = [r for r in found if r.n_found >= 2 and not r.fused]
    return apart if 2 * len(apart) > len(found) else []


class StartStage:
    """Check (and search for) the two wire sections at the start.

    On success the context knows where they are (``start_px``) and how they look (``tracker``), for the first
    pose."""

    def __init__(self, ctx: CampaignContext) -> None:
        self.ctx = ctx
        self.extract = PointExtractor(ctx.cfg.vision)
        resumed = ctx.samples or ctx.failure_records
        self.where = "where the campaign resumes" if resumed else "at the start pose"

    def run(self) -> None:
        """Both sections apart in most of the start frames (after the search, when configured), or a stop.

        Raises ``CampaignStop`` (``CampaignFailed`` when they are not in view)."""
        cc = self.ctx.cfg.campaign
        found = self.frames()
        if self._apart(found):
            return
        searched = ""
        if any(r.n_found >= 1 for r in found) and cc.start_search_m > 0.0 and not self.ctx.samples:
            found = self.search(found)
            if self._apart(found):
                return
            searched = f", nor {cc.start_search_m * 1e3:g} mm either way along the probe's normal"
        raise CampaignFailed(self._refusal(found, searched))

    def _refusal(self, found: list[PointsResult], searched: str) -> str:
        """Why the campaign does not start, and what to do."""
        where = self.where
        blobs = [r for r in found if r.n_found >= 1]
        if not blobs:
            return (
                f"no wire section is visible {where}: move the probe over the phantom so that both wire sections "
                "are in the image (or check the imaging depth and gain)"
            )
        r, c = np.nanmean(np.asarray(blobs[-1].points_px, dtype=float), axis=0).tolist()
        return (
            f"only one wire section is visible {where} (row {r:.0f}, col {c:.0f}; one blob: a single section, or "
            f"both fused at the crossing){searched}: move the probe so that both wire sections are in the image, "
            "apart"
        )

    def frames(self, rest_since_s: float | None = None) -> list[PointsResult]:
        """``START_FRAMES`` frames read without history; a stop cause stops the arm and the campaign.

        ``rest_since_s``: the arm came to rest then (after a search step): the frames are imaged after it
        (``FrameReader.read_still``: with no offset set yet, ``servo.max_delay_s`` waited for a late scanner)."""
        dev, cfg = self.ctx.devices, self.ctx.cfg
        frames = FrameReader(dev)
        delay = unknown_delay_s(dev.time_offset_known, cfg.servo.max_delay_s)
        try:
            first = [] if rest_since_s is None else [frames.read_still(rest_since_s, delay)]
            return [self.extract(f.image) for f in first + [frames.read() for _ in range(START_FRAMES - len(first))]]
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            raise CampaignStop.caused_by(exc, self.where) from None

    def _apart(self, found: list[PointsResult]) -> bool:
        """Most frames show two separate sections: their points and look are kept for the first pose."""
        apart = separate(found)
        if not apart:
            return False
        self.ctx.start_px = np.mean([r.points_px for r in apart], axis=0)
        self.ctx.tracker.keep(apart[-1])  # learnt apart: the sections' look, their separation's direction
        return True

    def search(self, found: list[PointsResult]) -> list[PointsResult]:
        """Step the probe along its normal until the sections are apart; the last frames read.

        Steps ``+s, -s, +2s, -2s, ...`` up to ``start_search_m``, through the guard; back to where it was when the
        sections are never apart."""
        ctx, cc = self.ctx, self.ctx.cfg.campaign
        origin = ctx.devices.robot.pose()
        normal = origin[:3, :3] @ ctx.cfg.probe.initial_calibration.ee_T_probe()[:3, 2]
        n = round(cc.start_search_m / cc.start_search_step_m)
        for k in range(1, n + 1):
            for sign in (1.0, -1.0):
                target = origin.copy()
                target[:3, 3] += sign * k * cc.start_search_step_m * normal
                self._move(target, f"searching for both wire sections {self.where}")
                found = self.frames(ctx.devices.clock.now())
                if separate(found):
                    log.info("both wire sections apart %+.1f mm along the probe's normal from the start pose",
                             sign * k * cc.start_search_step_m * 1e3)  # fmt: skip
                    return found
        self._move(origin, "back to the start pose after the search")
        return found

    def _move(self, target: np.ndarray, what: str) -> None:
        """``move_to`` (through the guard; the arm stopped at its end); a stop cause stops the campaign."""
        try:
            move_to(self.ctx.devices, target)
        except (Exception, KeyboardInterrupt) as exc:
            raise CampaignStop.caused_by(exc, what) from None
