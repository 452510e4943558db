"""Fault injection for the simulated backends, switchable from YAML (``faults:`` of a sim driver) and tests."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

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
