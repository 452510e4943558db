"""``sim`` enable switch: a scriptable dead-man switch, for tests and simulated runs.

Held from open (``initially_held``) unless ``release()`` is called or an injected fault is active (times
relative to open on the run's clock): ``release`` lets go of the switch, ``port_lost`` loses its line,
``exception`` makes ``held()`` raise. Latching follows the serial switch: once seen held, a release stays
latched until close/open (``latch: false``: until ``press()`` or the fault's end); a lost line always does.
"""

from __future__ import annotations

from pydantic import ConfigDict, Field, field_validator

from usrobot.interfaces import DriverContext, DriverOptions, EnableSwitch, ReleaseLatch, SwitchReleased
from usrobot.sim.faults import SWITCH_FAULTS, FaultSpec, active_faults, check_kinds

#: fault kinds the sim switch can inject
SIM_SWITCH_FAULTS = (*SWITCH_FAULTS, "exception")


class SimSwitchOptions(DriverOptions):
    """Options of the simulated enable switch."""

    model_config = ConfigDict(allow_inf_nan=False)

    initially_held: bool = True
    latch: bool = True
    faults: list[FaultSpec] = Field(default_factory=list)

    @field_validator("faults")
    @classmethod
    def _kinds(cls, v: list[FaultSpec]) -> list[FaultSpec]:
        return check_kinds(v, SIM_SWITCH_FAULTS, "the sim enable switch")


class SimEnableSwitch(EnableSwitch):
    """Scriptable enable switch: ``press()`` / ``release()`` from tests, faults from YAML."""

    description = "simulated enable switch: scriptable press/release, injected release, line loss, exception"
    Options = SimSwitchOptions
    requires_world = "sim"  #: its faults are timed on the simulated clock

    def __init__(self, options: SimSwitchOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: SimSwitchOptions = options
        self._t_open = context.clock.now()
        self._reset()

    def _reset(self) -> None:
        self._pressed = self.options.initially_held
        self._latch = ReleaseLatch(self.options.latch)
        self._lost: str | None = None

    def _open(self) -> None:
        self._t_open = self.context.clock.now()
        self._reset()

    def _close(self) -> None:
        pass

    def press(self) -> None:
        """The operator presses (and holds) the switch."""
        self._pressed = True

    def release(self) -> None:
        """The operator lets go of the switch."""
        self._pressed = False

    @property
    def reason(self) -> str | None:
        """Why the switch is not held (latched release or lost line), or None."""
        return self._lost or self._latch.released

    def held(self) -> bool:
        t = self.context.clock.now() - self._t_open
        active = active_faults(self.options.faults, t)
        if "exception" in active:
            raise RuntimeError("sim switch: injected exception in held()")
        if "port_lost" in active and not self._lost:
            self._lost = f"sim switch: line lost at {t:.3f} s (injected port_lost)"
        if self._lost:
            return False
        cause = "injected release" if "release" in active else "release()"
        return self._latch.update(
            self._pressed and "release" not in active, lambda: f"sim switch: released at {t:.3f} s ({cause})"
        )

    def check(self) -> None:
        """Raise ``SwitchReleased`` with the reason unless the switch is held."""
        if not self.held():
            raise SwitchReleased(self.reason or "sim switch: not held")
