"""Building a run from a validated config: clock, simulated world, drivers; and opening them safely."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from usrobot.config import RunConfig
from usrobot.interfaces import (
    Clock,
    DriverContext,
    EnableSwitch,
    ImageSource,
    Robot,
    SimClock,
    WallClock,
)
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


@contextlib.contextmanager
def open_devices(cfg: RunConfig, context: DriverContext | None = None) -> Iterator[Devices]:
    """Construct and open the drivers; on any exit the robot is stopped and everything is closed."""
    ctx = context or make_context(cfg)
    specs = cfg.drivers
    opened: list = []
    robot = source = switch = None
    try:
        robot = specs["robot"].cls(specs["robot"].options, ctx)
        source = specs["image_source"].cls(specs["image_source"].options, ctx)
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
