"""The campaign's temporal calibration: the scanner's time offset measured with the robot before the first pose.

With ``campaign.temporal_calibration.enabled`` and no ``image_source.time_offset_s`` in the config, the campaign
runs ``usrobot latency``'s measurement (``usrobot.latency``: the periodic motion through the guard, the same
estimate, ``DIR/latency.json`` and ``latency.png``) right after the start check, returns the probe to where the
motion began, journals the offset (``temporal.jsonl``) and pairs every later frame at that offset: the devices'
``time_offset_s`` (what the frame reader adds) and the config the later stages read (``calibration.json``, the
PLUS export, the validation sweep). ``resume`` reads the journal and does not measure again.

After the start check, not before it: the motion needs both sections in view (the check, and its search along
the normal, make sure they are, else the campaign stops without moving for nothing), and nothing the check reads
depends on time (the probe is still). A refused measurement (swing or correlation too small, the swing leaving
the image) ends the campaign before any pose (``campaign_failed``, exit 1) in one line saying what to change.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.campaign.context import CampaignContext, CampaignFailed, CampaignStop
from usrobot.campaign.state import TEMPORAL, CampaignState
from usrobot.config import RunConfig, with_time_offset
from usrobot.interfaces import ConfigError
from usrobot.journal import Journal, read_journal
from usrobot.latency import RESULT_FILE, LatencyMotion, measure_latency, plan_motion
from usrobot.motion import move_to

log = logging.getLogger(__name__)

KEY = "campaign.temporal_calibration"
#: the one-line refusal's last words: the two ways on
INSTEAD = f"; or set image_source.time_offset_s (e.g. from 'usrobot latency'), or disable {KEY}"


def wanted(cfg: RunConfig) -> bool:
    """The phase is on and the config sets no offset (one given, even 0, is used as it is)."""
    return cfg.campaign.temporal_calibration.enabled and not cfg.image_source.time_offset_set


def planned_motion(cfg: RunConfig) -> LatencyMotion:
    """The phase's motion; a ``ConfigError`` (nothing opened) names the campaign's keys, not the command's flags."""
    tc = cfg.campaign.temporal_calibration
    try:
        return plan_motion(cfg, tc.swing_px, tc.period_s, tc.periods)
    except ConfigError as exc:
        key = exc.key_path.replace("--", f"{KEY}.").replace("-", "_")
        raise ConfigError(key, exc.reason.replace("--swing-px", f"{KEY}.swing_px"), exc.file) from None


def resumed_config(cfg: RunConfig, state: CampaignState) -> RunConfig:
    """``cfg`` with the offset the campaign journaled (``resume``: not measured again), else ``cfg``."""
    if not wanted(cfg) or state.temporal is None:
        return cfg
    return with_time_offset(cfg, float(state.temporal["time_offset_s"]))


def offset_record(cfg: RunConfig, out: Path) -> dict[str, Any]:
    """The offset the run paired its frames at and where it came from: for the result line and the summary.

    ``source``: ``measured`` (this campaign's temporal calibration, ``temporal.jsonl``, with its spread and
    correlation), ``config`` (``image_source.time_offset_s``) or ``not set`` (frames taken as imaged at their
    stamps)."""
    offset = cfg.image_source.time_offset_s
    recs = read_journal(out / TEMPORAL)[0] if (out / TEMPORAL).exists() else []
    if recs and float(recs[-1]["time_offset_s"]) == offset:
        r = recs[-1]
        return {"time_offset_s": offset, "source": "measured", "std_s": r.get("std_s"),
                "n_periods": r.get("n_periods"), "correlation": r.get("correlation")}  # fmt: skip
    return {"time_offset_s": offset, "source": "config" if cfg.image_source.time_offset_set else "not set"}


def _finite(x: Any) -> Any:
    return x if not isinstance(x, float) or math.isfinite(x) else None


class TemporalStage:
    """Measure the offset (when ``wanted``), go back, journal it, and use it for every later frame."""

    def __init__(self, ctx: CampaignContext) -> None:
        self.ctx = ctx

    def run(self) -> None:
        """The measurement, or nothing when an offset is set (or journaled); a refusal is a ``CampaignFailed``."""
        ctx = self.ctx
        if not wanted(ctx.cfg):
            return
        dev = ctx.devices
        motion = planned_motion(ctx.cfg)
        ctx.bar.show(f"temporal calibration: {motion.trajectory().description}")
        origin = dev.robot.pose().copy()
        try:
            res = measure_latency(dev, ctx.cfg, motion, ctx.out, swing_key=f"{KEY}.swing_px", fit_swing=True)
        except ConfigError as exc:  # the start frame: sections not both in view, or the swing leaving the image
            dev.robot.stop()
            raise CampaignFailed(f"temporal calibration refused: {exc.reason}{INSTEAD}") from None
        except (Exception, KeyboardInterrupt) as exc:
            dev.robot.stop()
            raise CampaignStop.caused_by(exc, "temporal calibration") from None
        self._back(origin)
        if not res.completed:
            raise CampaignFailed(f"temporal calibration refused: {res.message}{INSTEAD}")
        self._journal(res.result)
        offset = float(res.result["time_offset_s"])
        ctx.cfg = with_time_offset(ctx.cfg, offset)
        try:
            dev.set_time_offset(offset)  # the frame reader's offset, every frame from now on; a recording's session
        except Exception as exc:
            raise CampaignStop.caused_by(exc, "recording the measured time offset") from None
        log.info("temporal calibration: time_offset_s %+.4f s (%s)", offset, RESULT_FILE)

    def _back(self, origin: np.ndarray) -> None:
        """Back where the motion began (through the guard), the envelope around the campaign's start again."""
        ctx = self.ctx
        try:
            move_to(ctx.devices, origin)
        except (Exception, KeyboardInterrupt) as exc:
            raise CampaignStop.caused_by(exc, "back to the start pose after the temporal calibration") from None
        ctx.devices.robot.set_reference(ctx.start_pose)

    def _journal(self, result: dict[str, Any]) -> None:
        """The offset and its figures, one durable line (``resume`` reads the last)."""
        keys = ("time_offset_s", "std_s", "n_periods", "correlation", "sign", "video_swing_px", "robot_swing_m",
                "motion_s")
        record = {k: _finite(result[k]) for k in keys}
        record["t_s"] = self.ctx.devices.clock.now()
        record["file"] = RESULT_FILE
        try:
            with Journal(self.ctx.out / TEMPORAL) as j:
                j.append(record)
        except Exception as exc:
            raise CampaignStop.caused_by(exc, f"journaling the temporal calibration ({TEMPORAL})") from None
