"""``serial`` enable switch: an operator's dead-man / enable input on a serial line, through pyserial.

Modes: ``cts`` / ``dsr`` read a modem status line (wire the switch's normally-open contact from RTS to CTS,
or DTR to DSR: the driver asserts RTS and DTR at open, so a broken wire reads as released); ``heartbeat``
expects a device to send an ASCII line (``EN`` by default) at least every ``heartbeat_timeout_s`` while the
switch is held. The line is polled in ``held()`` against the run's clock. Release, heartbeat timeout and a
lost port are latched: ``held()`` stays False until the switch is closed and opened again (``latch: false``
re-enables on the next press for a release or timeout; a lost port always needs a reopen).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, Literal

import serial
from pydantic import ConfigDict, Field, field_validator

from usrobot.interfaces import DriverContext, DriverError, DriverOptions, EnableSwitch, ReleaseLatch, SwitchReleased

#: longest partial line kept while waiting for a newline (garbage on the line cannot grow memory)
_MAX_PARTIAL = 256


class SerialSwitchOptions(DriverOptions):
    """Options of the serial enable switch (keys of the ``enable_switch:`` block)."""

    model_config = ConfigDict(allow_inf_nan=False)

    port: str = Field(min_length=1)
    baudrate: int = Field(default=9600, gt=0)
    mode: Literal["cts", "dsr", "heartbeat"] = "cts"
    heartbeat: str = Field(default="EN", min_length=1, max_length=64)
    heartbeat_timeout_s: float = Field(default=0.25, gt=0, le=10.0)
    latch: bool = True

    @field_validator("heartbeat")
    @classmethod
    def _ascii(cls, v: str) -> str:
        if not (v.isascii() and v.isprintable() and v.strip() == v):
            raise ValueError("heartbeat must be printable ASCII without surrounding spaces")
        return v


class SerialEnableSwitch(EnableSwitch):
    """Dead-man switch on a serial line (CTS, DSR or ASCII heartbeat); release and port loss are latched."""

    description = "enable (dead-man) switch on a serial line via pyserial: CTS, DSR or ASCII heartbeat"
    Options = SerialSwitchOptions
    #: opens the port from a pyserial URL; tests may wrap it to keep a handle on the port
    port_factory: ClassVar[Callable[..., Any]] = staticmethod(serial.serial_for_url)

    def __init__(self, options: SerialSwitchOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: SerialSwitchOptions = options
        self.port: Any = None
        self._token = options.heartbeat.encode("ascii")
        self._reset()

    def _reset(self) -> None:
        self._partial = b""
        self._last_beat: float | None = None
        self._latch = ReleaseLatch(self.options.latch)
        self._lost: str | None = None

    def _open(self) -> None:
        o = self.options
        self._reset()
        try:
            port = type(self).port_factory(o.port, baudrate=o.baudrate, timeout=0)
            port.rts = True  # feed the switch contact (cts mode) / signal presence
            port.dtr = True
            port.reset_input_buffer()
        except Exception as exc:  # pyserial URL handlers raise more than SerialException on bad URLs
            raise DriverError(f"serial switch: cannot open {o.port}: {type(exc).__name__}: {exc}") from exc
        self.port = port

    def _close(self) -> None:
        port, self.port = self.port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    @property
    def reason(self) -> str | None:
        """Why the switch is not held (latched release, timeout, lost port), or None when it may be held."""
        return self._lost or self._latch.released

    def _line_held(self) -> bool:
        """Current state of the enable input; raises SerialException/OSError when the port is gone."""
        port = self.port
        if port is None or not port.is_open:
            raise serial.SerialException("port closed")
        mode = self.options.mode
        if mode == "cts":
            return bool(port.cts)
        if mode == "dsr":
            return bool(port.dsr)
        n = port.in_waiting
        if n:
            data = self._partial + port.read(n)
            *lines, self._partial = data.split(b"\n")
            self._partial = self._partial[-_MAX_PARTIAL:]
            if any(line.strip() == self._token for line in lines):
                self._last_beat = self.context.clock.now()
        return (
            self._last_beat is not None
            and self.context.clock.now() - self._last_beat <= self.options.heartbeat_timeout_s
        )

    def held(self) -> bool:
        if self._lost:
            return False
        try:
            now_held = self._line_held()
        except (serial.SerialException, OSError) as exc:
            self._lost = f"serial switch: port {self.options.port} lost ({exc})"
            return False
        return self._latch.update(now_held, self._release_reason)

    def _release_reason(self) -> str:
        """What a release of this switch looks like on its line (for the latch's message)."""
        o = self.options
        what = (
            f"heartbeat {o.heartbeat!r} not seen for {o.heartbeat_timeout_s:g} s"
            if o.mode == "heartbeat"
            else f"{o.mode.upper()} line dropped"
        )
        return f"serial switch on {o.port}: released ({what})"

    def check(self) -> None:
        """Raise ``SwitchReleased`` with the reason unless the switch is held."""
        if not self.held():
            raise SwitchReleased(self.reason or f"serial switch on {self.options.port}: not held")
