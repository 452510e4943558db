"""Building a run from a validated config: its context (clock, world), its drivers, opened safely.

The robot is opened behind the safety guard; the image source's stamps are filtered on its frame clock
(``usrobot.stamps``, ``image_source.stamp_filter_frames``).

With ``recording_dir`` set, the image source is wrapped in a ``RecordingSource``: every grabbed frame is
stored with its own stamp (the driver's, before the stamp filter) and the robot pose at grab time, the session with
the image source's ``time_offset_s`` and ``stamp_filter_frames`` (``usrobot.recording``), for replay by the
``files`` source (filtered again as the run was) and ``usrobot convert``."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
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
from usrobot.safety import SafetyGuard
from usrobot.stamps import StampFilter

log = logging.getLogger(__name__)


#: Wraps the opened drivers (robot, image source, enable switch) before the guard goes around the robot: test
#: spies and benchmark instrumentation sit there, so they see what the devices themselves receive.
DriverWrap = Callable[
    [Robot, ImageSource, EnableSwitch | None], tuple[Robot, ImageSource, EnableSwitch | None]
]


@dataclass
class Devices:
    """The opened drivers of a run; ``robot`` is the safety guard around the robot driver (``usrobot.safety``)."""

    robot: SafetyGuard
    source: ImageSource
    switch: EnableSwitch | None
    context: DriverContext
    #: ``image_source.time_offset_s``: what the frame reader adds to every frame's stamp (``usrobot.frames``)
    time_offset_s: float = 0.0
    #: told an offset measured while the devices are open (the recording's session), by ``set_time_offset``
    offset_listeners: list[Callable[[float], None]] = field(default_factory=list)
    #: whether the offset is known (set in the config, even 0, or measured): else the servo assumes
    #: ``servo.max_delay_s`` of delay
    time_offset_known: bool = False

    def set_time_offset(self, offset_s: float) -> None:
        """An offset measured now: every frame read from here on at it (the frame reader's); the recording told."""
        self.time_offset_s = float(offset_s)
        self.time_offset_known = True
        for tell in self.offset_listeners:
            tell(self.time_offset_s)

    @property
    def clock(self) -> Clock:
        return self.context.clock

    @property
    def truth(self) -> GroundTruth | None:
        """The simulated world's ground truth (None on hardware)."""
        return self.context.truth

#: How a command gets its devices: ``open_devices`` or a wrapper of it (the fault matrix, the benchmark).
DeviceFactory = Callable[[RunConfig], AbstractContextManager[Devices]]


def make_context(cfg: RunConfig) -> DriverContext:
    """The run's context: the one the config's world plug-in builds, or the wall clock alone on hardware.

    A world (``usrobot.worlds`` plug-in) builds its clock, services and truth, and starts its simulated hardware.
    ``close()`` the context after the drivers."""
    config_dir = str(Path(cfg.path).resolve().parent)
    size = cfg.probe.image_size_px
    if cfg.world is None:
        ctx = DriverContext(clock=WallClock(), config_dir=config_dir)
    else:
        ctx = cfg.world.cls(cfg.world.options).context(config_dir, (size.rows, size.cols), cfg.probe.center_rc())
    ctx.image_size_rc = (size.rows, size.cols)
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


def _logged(what: str, call: Callable[[], object]) -> Callable[[], None]:
    """``call`` for an exit path: an exception is logged, never raised (everything else must still close)."""

    def run() -> None:
        try:
            call()
        except Exception:
            log.exception("%s failed", what)

    return run


#: the oldest generation's threshold while devices run: never reached (a count of young collections)
NO_FULL_COLLECTION = 2**31 - 1
_collector_lock = threading.Lock()
_collector_users = 0
_collector_threshold: tuple[int, int, int] = gc.get_threshold()


@contextlib.contextmanager
def no_full_collections() -> Iterator[None]:
    """No full collection of the cyclic garbage collector inside (nestable; the young generations still run).

    A full collection stops every Python thread while it walks each tracked object: in a campaign it lasts longer than a
    CANopen drive's master heartbeat timeout (every drive quick-stops), the guard's command watchdog and hundreds of
    control periods, at random times. The young collections walk only recent objects. What a run leaves in reference
    cycles is little and is collected after the devices close, by the next full collection (figures: docs/benchmarks.md,
    "The collector rule while devices run")."""
    global _collector_users, _collector_threshold
    with _collector_lock:
        if _collector_users == 0:
            _collector_threshold = gc.get_threshold()
            gc.set_threshold(*_collector_threshold[:2], NO_FULL_COLLECTION)
        _collector_users += 1
    try:
        yield
    finally:
        with _collector_lock:
            _collector_users -= 1
            if _collector_users == 0:
                gc.set_threshold(*_collector_threshold)


@contextlib.contextmanager
def open_devices(
    cfg: RunConfig, context: DriverContext | None = None, wrap: DriverWrap | None = None
) -> Iterator[Devices]:
    """Construct and open the drivers, with the safety guard around the robot; all closed on any exit.

    On any exit the robot is stopped and everything is closed. ``wrap`` (test spies, instrumentation) wraps the opened
    drivers under the guard."""
    ctx = context or make_context(cfg)
    specs = cfg.drivers
    with contextlib.ExitStack() as stack:
        stack.enter_context(no_full_collections())
        if context is None:  # what the simulated world started (e.g. drives on a virtual bus) stops last
            stack.callback(_logged("closing the run's context", ctx.close))
        robot = specs["robot"].cls(specs["robot"].options, ctx)
        source = specs["image_source"].cls(specs["image_source"].options, ctx)
        session = recording_path(cfg, ctx)
        listeners: list[Callable[[float], None]] = []
        filter_frames = cfg.image_source.stamp_filter_frames
        if session is not None:  # before anything is opened: an existing recording is refused here
            recorder = Recorder(session, frame_period_s=source.frame_period_s,
                                time_offset_s=cfg.image_source.time_offset_s, stamp_filter_frames=filter_frames)
            # closed with its source; here too when the source never opened
            stack.callback(_logged(f"closing the recording {recorder.directory}", recorder.close))
            source = RecordingSource(source, recorder, lambda r=robot: _pose_or_none(r))
            listeners.append(recorder.set_time_offset)
        # after the recording: it keeps the driver's stamps, and a replay is filtered as the run was
        source = StampFilter(source, filter_frames)
        switch = None
        if "enable_switch" in specs:
            switch = specs["enable_switch"].cls(specs["enable_switch"].options, ctx)
        for drv in (switch, source, robot):
            if drv is not None:
                drv.open()
                stack.callback(_logged(f"closing {type(drv).__name__}", drv.close))
        stack.callback(_logged("robot.stop() while closing", robot.stop))  # stop() must not raise; log it
        if wrap is not None:
            robot, source, switch = wrap(robot, source, switch)
        guard = SafetyGuard(
            robot, cfg.safety, cfg.probe.initial_calibration, ctx.clock, source.frame_period_s, switch
        )
        stack.callback(guard.close)
        yield Devices(guard, source, switch, ctx, cfg.image_source.time_offset_s, listeners,
                      cfg.image_source.time_offset_set)
