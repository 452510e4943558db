"""Building a run from a validated config: clock, simulated world, drivers; and opening them safely.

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
    ImageSource,
    Robot,
    RobotFault,
    SimClock,
    WallClock,
)
from usrobot.recording import Recorder, RecordingSource
from usrobot.sim.world import World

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
    def world(self) -> World | None:
        w = self.context.shared.get("world")
        return w if isinstance(w, World) else None


def make_context(cfg: RunConfig) -> DriverContext:
    """Simulated clock and world when the config has a ``sim:`` block, wall clock otherwise."""
    clock: Clock = SimClock() if cfg.sim is not None else WallClock()
    ctx = DriverContext(clock=clock, config_dir=str(Path(cfg.path).resolve().parent))
    if cfg.sim is not None:
        size = cfg.probe.image_size_px
        ctx.shared["world"] = World(cfg.sim, (size.rows, size.cols), cfg.probe.center_rc())
    return ctx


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
