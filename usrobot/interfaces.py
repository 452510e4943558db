"""The driver contract: the ABCs of image sources, robots, enable switches, simulated worlds and clocks, and the errors.

Drivers implement these ABCs and are registered by entry point (see ``usrobot.registry``). The
lifecycle follows ros2_control: construct (configure) -> ``open()`` (activate) -> read/write calls ->
``close()`` (deactivate). Every driver is a context manager, and ``close()`` is idempotent.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from usrobot.outcome import Outcome

log = logging.getLogger(__name__)
_T = TypeVar("_T")


class UsrobotError(Exception):
    """Base of every error usrobot raises on purpose.

    A subclass that ends a task in a known way names it: ``outcome`` (an ``Outcome``) and ``prefix`` (the start of
    its one-line message), read by ``usrobot.outcome.reason_of``; without them an error is an ``EXCEPTION``.
    """

    prefix: ClassVar[str] = ""


class ConfigError(UsrobotError):
    """A configuration problem: reported as ``config error: FILE: key.path: reason``, exit code 2."""

    def __init__(self, key_path: str, reason: str, file: str | None = None) -> None:
        self.key_path = key_path
        self.reason = reason
        self.file = file
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """The single-line message a user sees."""
        return f"config error: {self.file or '<config>'}: {self.key_path or '<root>'}: {self.reason}"


class DriverError(UsrobotError):
    """A device could not be opened or answered something unusable."""


class RobotFault(DriverError):
    """The robot is (or went) in a state where it must not move: protective stop, lost link, drive fault."""

    outcome: ClassVar[Outcome] = Outcome.ROBOT_FAULT
    prefix: ClassVar[str] = "robot fault: "


class ImageSourceError(DriverError):
    """The image source died or returned something that is not a frame."""

    outcome: ClassVar[Outcome] = Outcome.IMAGE_SOURCE
    prefix: ClassVar[str] = "image source: "


class FrameTimeout(ImageSourceError):
    """No frame arrived within the timeout."""


class EndOfRecording(ImageSourceError):
    """A replayed source (a recording, a folder, a video) has served its last frame and does not loop."""


class SwitchReleased(DriverError):
    """The operator's enable (dead-man) switch is not held, or its line was lost."""

    outcome: ClassVar[Outcome] = Outcome.SWITCH_RELEASED


class Interrupted(UsrobotError):
    """The operator asked to stop (SIGINT / SIGTERM)."""

    outcome: ClassVar[Outcome] = Outcome.INTERRUPTED

    def __init__(self, signal_name: str = "SIGINT") -> None:
        self.signal_name = signal_name
        super().__init__(f"interrupted by {signal_name}")


class Clock(abc.ABC):
    """Time base of a run: wall-clock on hardware, simulated (faster than real time) in tests."""

    simulated: ClassVar[bool] = False

    @abc.abstractmethod
    def now(self) -> float:
        """Current time in seconds (monotonic)."""

    @abc.abstractmethod
    def sleep_until(self, t_s: float) -> None:
        """Block (or advance simulated time) until ``now() >= t_s``."""

    def sleep(self, dt_s: float) -> None:
        """Wait ``dt_s`` seconds of this clock's time."""
        self.sleep_until(self.now() + max(0.0, dt_s))

    def hold_while(self, busy: Callable[[], bool]) -> Callable[[], None]:
        """Hold time while ``busy()`` is true; returns what removes the hold.

        For a simulator's work in flight (e.g. frames not yet received). Real time does not wait: a no-op here."""
        return lambda: None

    def wait_for(self, answered: threading.Event, timeout_s: float) -> bool:
        """Wait for hardware to answer (``answered`` set), at most ``timeout_s`` of wall time; whether it did.

        A device that does not answer in time is a fault."""
        return answered.wait(timeout_s)

    def every(self, period_s: float, stop: threading.Event) -> Iterator[float]:
        """Yield this clock's time once per period, the first time at once, until ``stop`` is set.

        For a periodic thread (a driver's control cycle). A period that starts late is not made up for (no bursts)."""
        next_t = self.now()
        while not stop.is_set():
            yield self.now()
            next_t += period_s
            delay = next_t - self.now()
            if delay < 0:
                next_t = self.now()
            elif stop.wait(delay):
                return


class WallClock(Clock):
    """``time.monotonic`` based clock for hardware runs."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        dt = t_s - time.monotonic()
        if dt > 0:
            time.sleep(dt)


@dataclass(frozen=True)
class Frame:
    """One grabbed image: 2-D uint8 array, its time on the run's clock, running index.

    A driver gives the capture stamp (``time_offset_s`` 0), which the core filters on the source's frame clock
    (``usrobot.stamps``). The core's frame reader adds the image source's
    ``time_offset_s`` once, so that ``timestamp_s`` is the time of the image content (PLUS's convention: stamp +
    offset, negative for a late scanner), the time a frame is paired with a pose at."""

    image: np.ndarray
    timestamp_s: float
    index: int
    time_offset_s: float = 0.0  #: the offset already in ``timestamp_s`` (s)

    @property
    def stamp_s(self) -> float:
        """The frame's stamp without the offset: what says how fresh a frame is.

        The driver's, filtered on the frame clock by the core (``usrobot.stamps``)."""
        return self.timestamp_s - self.time_offset_s


class DriverOptions(BaseModel):
    """Base of every driver's options model: unknown keys and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


@dataclass(frozen=True)
class GroundTruth:
    """What a simulated world knows and a real lab does not, offered to the core for telemetry and reports.

    Set by a simulated world on ``DriverContext.truth``; the core reads it only through this type, so it never
    imports the simulator.
    """

    calibration: Any  #: the true ``SpatialCalibration`` (typed ``Any``: interfaces import nothing of the core)
    section_pixels: Callable[[], np.ndarray]  #: (2, 2) true (row, col) of the two wire sections now (NaN if none)
    wire_directions_base: np.ndarray  #: (2, 3) true unit directions of the two wires in the base frame


@dataclass
class DriverContext:
    """What a run gives its drivers: the clock, the config's folder, services and the ground truth.

    Services are typed objects of the run (such as a simulated world), found by their type with ``service``; the ground
    truth is set when the world is simulated.

    ``close()`` (at the end of the run, after the drivers closed) runs what was registered with ``on_close``."""

    clock: Clock
    config_dir: str = "."
    truth: GroundTruth | None = None
    #: ``probe.image_size_px`` (rows, cols): the frames a source must give (None: not checked)
    image_size_rc: tuple[int, int] | None = None
    services: list[Any] = field(default_factory=list)
    _closers: list[Callable[[], None]] = field(default_factory=list, repr=False)

    def provide(self, service: Any) -> None:
        """Offer a service (any object) to the run's drivers."""
        self.services.append(service)

    def service(self, kind: type[_T]) -> _T | None:
        """The first service that is a ``kind``, or None."""
        return next((s for s in self.services if isinstance(s, kind)), None)

    def on_close(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` when the run ends (last registered, first run)."""
        self._closers.append(fn)

    def close(self) -> None:
        """Run the ``on_close`` callbacks once; never raises (each failure is logged)."""
        while self._closers:
            fn = self._closers.pop()
            try:
                fn()
            except Exception:
                log.exception("closing the run's context: %r failed", fn)


class Driver(abc.ABC):
    """Common lifecycle of every device driver (configure in ``__init__``, then open/close)."""

    #: One-line description shown by ``usrobot drivers``.
    description: ClassVar[str] = ""
    #: Pydantic model validating this driver's keys in the YAML block.
    Options: ClassVar[type[DriverOptions]] = DriverOptions
    #: Name of the simulated world (top-level config block, entry point of ``usrobot.worlds``) this driver needs.
    requires_world: ClassVar[str | None] = None

    def __init__(self, options: DriverOptions, context: DriverContext) -> None:
        self.options = options
        self.context = context
        self._is_open = False

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        """Connect to the device and make it ready (ros2_control: activate)."""
        if not self._is_open:
            self._open()
            self._is_open = True

    def close(self) -> None:
        """Release the device; safe to call twice and after a failure."""
        if self._is_open:
            self._is_open = False
            self._close()

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ImageSource(Driver):
    """A stream of 2-D uint8 ultrasound frames."""

    @abc.abstractmethod
    def grab(self, timeout_s: float = 1.0) -> Frame:
        """Next frame; raises ``FrameTimeout`` when none came in time, ``ImageSourceError`` when dead."""

    @property
    @abc.abstractmethod
    def frame_period_s(self) -> float:
        """Nominal time between frames (1 / fps)."""

    @property
    def dropped_frames(self) -> int:
        """Frames the source knows it skipped (index gaps, driver drops)."""
        return 0

    @property
    def stamp_filter_frames(self) -> int | None:
        """How the core's stamp filter (``usrobot.stamps``) treats this source's stamps once open.

        None: with the config's window; 0: not at all (stamps not on a frame clock, or filtered already); N: with
        this window (a recording's own)."""
        return None


TwistFrame = Literal["ee", "base"]


def checked_twist(twist: np.ndarray, frame: str) -> np.ndarray:
    """``twist`` as a new float (6,) array for ``Robot.send_velocity``, after checking it.

    ``ValueError`` for a frame other than "ee" / "base" or a NaN / inf component: caller bugs, refused before anything
    reaches the arm."""
    if frame not in ("ee", "base"):
        raise ValueError(f"frame must be 'ee' or 'base', not {frame!r}")
    tw = np.array(twist, dtype=float).reshape(6)
    if not np.all(np.isfinite(tw)):
        raise ValueError("twist contains NaN or inf")
    return tw


class Robot(Driver):
    """A 6-DOF arm commanded by Cartesian velocity of its end-effector (flange)."""

    @abc.abstractmethod
    def pose(self) -> np.ndarray:
        """Measured ``base_T_ee`` (4x4). Raises ``RobotFault`` when the robot is faulted."""

    @abc.abstractmethod
    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        """Command the end-effector twist ``(vx, vy, vz, wx, wy, wz)`` in m/s, rad/s.

        ``frame="ee"``: expressed in the end-effector frame; ``"base"``: velocity of the end-effector
        origin and angular velocity, both expressed in the base frame. Raises ``RobotFault``.
        """

    @abc.abstractmethod
    def stop(self) -> None:
        """Command zero velocity now. Must never raise: it is called on every exit path.

        Must also be safe to call from another thread, even while another call of the driver is in progress:
        on the wall clock the safety guard's command watchdog (``usrobot.safety``) calls it from its own thread
        when the command stream stalls (the guard serialises its own calls, but a stalled call is exactly when
        the watchdog must get through).
        """

    @abc.abstractmethod
    def fault(self) -> str | None:
        """Current fault message, or None when the robot may move."""

    @property
    @abc.abstractmethod
    def control_period_s(self) -> float:
        """Period of the robot's own command cycle (e.g. 0.002 s for a UR e-Series)."""

    def check(self) -> None:
        """Raise ``RobotFault`` if the robot reports a fault."""
        msg = self.fault()
        if msg:
            raise RobotFault(msg)


class WorldPlugin(abc.ABC):
    """A simulated world: a plug-in found by name like the drivers, configured by its top-level block.

    The entry-point group is ``usrobot.worlds``. It builds the run's context: its clock, the services its simulated
    drivers find there (``DriverContext.service``), the ground truth (``DriverContext.truth``), and what it starts (e.g.
    simulated hardware on a virtual bus), stopped by ``DriverContext.close``."""

    description: ClassVar[str] = ""
    Options: ClassVar[type[DriverOptions]] = DriverOptions
    #: Whether a run in this world is simulated (its clock its own, faster than real time): the live monitor paces
    #: such a run to the wall clock. True unless the world says otherwise (e.g. a twin of a lab on the wall clock).
    simulated: ClassVar[bool] = True

    def __init__(self, options: DriverOptions) -> None:
        self.options = options

    @abc.abstractmethod
    def context(
        self, config_dir: str, image_size_rc: tuple[int, int], image_center_rc: tuple[float, float]
    ) -> DriverContext:
        """The run's context, for a probe image of ``image_size_rc`` with centre ``image_center_rc`` (u0, v0)."""


class ReleaseLatch:
    """The dead-man latch of an enable switch: a release is remembered until the driver is reopened.

    Once the switch was seen held, a release is remembered (with ``latch``), so motion does not resume by itself when
    the line comes back."""

    def __init__(self, latch: bool) -> None:
        self.latch = latch
        self.seen_held = False
        self.released: str | None = None  #: why it was released, while that holds

    def update(self, line_held: bool, why: Callable[[], str]) -> bool:
        """Whether motion is allowed with the input line in state ``line_held``; ``why()`` names a new release."""
        if line_held:
            self.seen_held = True
            if not self.latch:
                self.released = None
            return self.released is None
        if self.seen_held and self.released is None:
            self.released = why()
        return False


class EnableSwitch(Driver):
    """Operator's enable / dead-man input: motion is allowed only while it is held."""

    @abc.abstractmethod
    def held(self) -> bool:
        """True while the operator holds the switch and its line is alive."""

    def check(self) -> None:
        """Raise ``SwitchReleased`` unless the switch is held."""
        if not self.held():
            raise SwitchReleased(f"enable switch {type(self).__name__}: released or line lost")
