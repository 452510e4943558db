"""Wrappers between a driver and its user, under the safety guard.

The recording of frames (``recording.RecordingSource``), the benchmark's instrumentation, the fault matrix's
call recorder.

One base: a wrapper forwards each interface call of the driver it wraps through ``call(name, method, ...)`` (the
one hook a subclass overrides to time, log or record calls, or overrides a method for one call), and every other
attribute (options, context, a simulator's test aids) passes through. Like pyserial's ``spy://``, a wrapper is on
the same code path as the driver: the guard and the servo loop cannot tell it is there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from usrobot.interfaces import Frame, TwistFrame


class DriverWrapper:
    """Forwards the lifecycle calls and every attribute to ``inner``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def __getattr__(self, name: str) -> Any:
        if name == "inner":  # not set yet (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def call(self, name: str, method: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Every forwarded interface call goes through here: override to time, log or record it."""
        return method(*args, **kwargs)

    @property
    def is_open(self) -> bool:
        return self.inner.is_open

    def open(self) -> None:
        self.call("open", self.inner.open)

    def close(self) -> None:
        self.call("close", self.inner.close)

    def __enter__(self) -> DriverWrapper:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RobotWrapper(DriverWrapper):
    """A wrapped ``Robot``."""

    def pose(self) -> np.ndarray:
        return self.call("pose", self.inner.pose)

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        self.call("send_velocity", self.inner.send_velocity, twist, frame)

    def stop(self) -> None:
        self.call("stop", self.inner.stop)

    def fault(self) -> str | None:
        return self.call("fault", self.inner.fault)

    def check(self) -> None:
        self.call("check", self.inner.check)

    @property
    def control_period_s(self) -> float:
        return self.inner.control_period_s


class SourceWrapper(DriverWrapper):
    """A wrapped ``ImageSource``."""

    def grab(self, timeout_s: float = 1.0) -> Frame:
        return self.call("grab", self.inner.grab, timeout_s)

    @property
    def frame_period_s(self) -> float:
        return self.inner.frame_period_s

    @property
    def dropped_frames(self) -> int:
        return self.inner.dropped_frames


class SwitchWrapper(DriverWrapper):
    """A wrapped ``EnableSwitch``."""

    def held(self) -> bool:
        return self.call("held", self.inner.held)

    def check(self) -> None:
        self.call("check", self.inner.check)
