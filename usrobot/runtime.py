"""Building a run from a validated config: clock (and simulated world, a plug-in), drivers; opening them safely.

With ``recording_dir`` set, the image source is wrapped in a ``RecordingSource``: every grabbed frame is
stored with the robot pose at grab time (``usrobot.recording``), for replay by the ``files`` source.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from usrobot.config import RunConfig
from usrobot.interfaces import (
    Clock,
    DriverContext,
    EnableSwitch,
    GroundTruth,
    ImageSource,
    Robot,
    RobotFault,
    WallClock,
)
from usrobot.recording import Recorder, RecordingSource

log = logging.getLogger(__name__)


@dataclass
class Devices:
    """The opened drivers of a run."""

    robot: Robot
    source: ImageSource
    switch: EnableSwitch | None
    context: DriverContext

    @property
    def clock(self) -> Clock:
        return self.context.clock

    @property
    def truth(self) -> GroundTruth | None:
        """The simulated world's ground truth (None on hardware)."""
        return self.context.truth


def make_context(cfg: RunConfig) -> DriverContext:
    """The context the config's simulated world (a ``usrobot.worlds`` plug-in) builds (its clock, services,
    truth, simulated hardware started), or the wall clock alone on hardware. ``close()`` it after the drivers."""
    config_dir = str(Path(cfg.path).resolve().parent)
    if cfg.world is None:
        return DriverContext(clock=WallClock(), config_dir=config_dir)
    size = cfg.probe.image_size_px
    return cfg.world.cls(cfg.world.options).context(config_dir, (size.rows, size.cols), cfg.probe.center_rc())


def recording_path(cfg: RunConfig, context: DriverContext) -> Path | None:
    """The session folder of ``recording_dir`` (relative to the config's folder), or None."""
    if cfg.recording_dir is None:
        return None
    return Path(context.config_dir, os.path.expanduser(cfg.recording_dir))


def _pose_or_none(robot: Robot) -> np.ndarray | None:
    """The robot pose to record with a frame; None (recorded as null) while the robot is faulted."""
    try:
        return robot.pose()
    except RobotFault:
        return None


@contextlib.contextmanager
def open_devices(cfg: RunConfig, context: DriverContext | None = None) -> Iterator[Devices]:
    """Construct and open the drivers; on any exit the robot is stopped and everything is closed."""
    ctx = context or make_context(cfg)
    specs = cfg.drivers
    opened: list = []
    robot = source = switch = None
    recorder: Recorder | None = None
    try:
        robot = specs["robot"].cls(specs["robot"].options, ctx)
        source = specs["image_source"].cls(specs["image_source"].options, ctx)
        session = recording_path(cfg, ctx)
        if session is not None:  # before anything is opened: an existing recording is refused here
            recorder = Recorder(session, frame_period_s=source.frame_period_s)
            source = RecordingSource(source, recorder, lambda r=robot: _pose_or_none(r))
        if "enable_switch" in specs:
            switch = specs["enable_switch"].cls(specs["enable_switch"].options, ctx)
        for drv in (switch, source, robot):
            if drv is not None:
                drv.open()
                opened.append(drv)
        yield Devices(robot, source, switch, ctx)
    finally:
        if robot is not None and robot.is_open:
            try:
                robot.stop()
            except Exception:  # stop() must not raise; log and carry on closing
                log.exception("robot.stop() raised while closing")
        for drv in reversed(opened):
            try:
                drv.close()
            except Exception:
                log.exception("closing %s failed", type(drv).__name__)
        if recorder is not None:  # closed with its source; here too when the source never opened
            try:
                recorder.close()
            except Exception:
                log.exception("closing the recording %s failed", recorder.directory)
        if context is None:  # what the simulated world started (e.g. drives on a virtual bus) stops last
            ctx.close()
