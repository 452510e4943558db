"""Fault injection: the simulated devices' own faults, and ``faulty``, a wrapper of any robot driver.

The simulated devices' faults are the ``faults:`` of a sim driver (from YAML and tests); ``faulty`` injects faults into
the calls of any robot driver (like pyserial's ``spy://``).

Faults of simulated CAN hardware are the simulated drives' (``sim.can_drives.faults``, ``can_options.py``)."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from usrobot.interfaces import ConfigError, DriverContext, DriverOptions, Robot, TwistFrame

ROBOT_FAULTS = ("disconnect", "protective_stop", "latency_spike", "pose_dropout", "exception")
IMAGE_FAULTS = (
    "drop_frames",
    "late_frames",
    "blank_frames",
    "noise_burst",
    "third_blob",
    "source_dies",
    "exception",
)
SWITCH_FAULTS = ("release", "port_lost")
#: what the ``faulty`` wrapper injects into the wrapped driver's calls
WRAPPER_FAULTS = ("exception",)


class FaultSpec(BaseModel):
    """One injected fault: what, from when (simulated s since open), for how long (0 = forever)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal[
        "disconnect",
        "protective_stop",
        "latency_spike",
        "pose_dropout",
        "exception",
        "drop_frames",
        "late_frames",
        "blank_frames",
        "noise_burst",
        "third_blob",
        "source_dies",
        "release",
        "port_lost",
    ]
    at_s: float = Field(ge=0)
    duration_s: float = Field(default=0.0, ge=0)
    #: size of the effect where one applies: latency (s), delay of late frames (s).
    magnitude: float = Field(default=0.0, ge=0)

    def active(self, t_s: float) -> bool:
        """True while the fault is in effect at simulated time ``t_s``."""
        return t_s >= self.at_s and (self.duration_s == 0.0 or t_s < self.at_s + self.duration_s)


def active_faults(faults: list[FaultSpec] | tuple[FaultSpec, ...], t_s: float) -> set[str]:
    """Kinds of the faults active at ``t_s``."""
    return {f.kind for f in faults if f.active(t_s)}


def check_kinds(faults: list[FaultSpec], allowed: tuple[str, ...], who: str) -> list[FaultSpec]:
    """Validator helper: refuse fault kinds a driver does not simulate."""
    for f in faults:
        if f.kind not in allowed:
            raise ValueError(f"{who} cannot inject {f.kind!r} (it can: {', '.join(allowed)})")
    return faults


class FaultyRobotOptions(DriverOptions):
    """``wraps``: the wrapped robot's block (``driver: NAME`` plus its options); ``faults``: what to inject."""

    wraps: dict[str, Any]
    faults: list[FaultSpec] = Field(default_factory=list)
    _inner: tuple[type, DriverOptions] = PrivateAttr()

    @field_validator("faults")
    @classmethod
    def _kinds(cls, v: list[FaultSpec]) -> list[FaultSpec]:
        return check_kinds(v, WRAPPER_FAULTS, "the faulty wrapper")

    @model_validator(mode="after")
    def _wrapped(self) -> FaultyRobotOptions:
        from usrobot import registry

        block = dict(self.wraps)
        name = block.pop("driver", None)
        if not isinstance(name, str):
            raise ValueError("wraps needs 'driver: NAME' (the robot driver to wrap)")
        if name == "faulty":
            raise ValueError("wraps cannot be another faulty wrapper")
        try:
            inner = registry.resolve("robot", name, "wraps.driver")
        except ConfigError as exc:
            raise ValueError(f"{exc.key_path}: {exc.reason}") from None
        try:
            options = inner.Options(**block)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err.get("loc", ()))
            raise ValueError(f"wraps.{where}: {err.get('msg', 'invalid value')}") from None
        self._inner = (inner, options)
        return self

    def inner(self) -> tuple[type, DriverOptions]:
        """The wrapped driver's class and validated options."""
        return self._inner


class FaultyRobot(Robot):
    """``faulty``: a robot driver seen through injected faults, like pyserial's ``spy://`` around a port.

    Every call goes to the wrapped driver on its own code path (``stop`` and ``fault`` always, untouched); while
    an ``exception`` fault is active (s of the run's clock since open) ``pose`` and ``send_velocity`` raise
    ``RuntimeError`` before reaching it. Attributes it does not define are the wrapped driver's."""

    description = "test aid: another robot driver (wraps: {driver: NAME, ...}) with exceptions injected in its calls"
    Options = FaultyRobotOptions

    def __init__(self, options: FaultyRobotOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        cls, inner_options = options.inner()
        self.inner: Robot = cls(inner_options, context)
        self._name = options.wraps["driver"]
        self._t_open = context.clock.now()

    def __getattr__(self, name: str) -> Any:
        inner = self.__dict__.get("inner")
        if inner is None:
            raise AttributeError(name)
        return getattr(inner, name)

    def _open(self) -> None:
        self.inner.open()
        self._t_open = self.context.clock.now()

    def _close(self) -> None:
        self.inner.close()

    def _inject(self, call: str) -> None:
        if "exception" in active_faults(self.options.faults, self.context.clock.now() - self._t_open):
            raise RuntimeError(f"{self._name} (faulty wrapper): injected exception in {call}()")

    def pose(self) -> np.ndarray:
        self._inject("pose")
        return self.inner.pose()

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        self._inject("send_velocity")
        self.inner.send_velocity(twist, frame)

    def stop(self) -> None:
        self.inner.stop()

    def fault(self) -> str | None:
        return self.inner.fault()

    @property
    def control_period_s(self) -> float:
        return self.inner.control_period_s
