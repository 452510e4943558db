"""The ``sim.can_drives`` block: simulated CiA 402 joint drives on python-can's virtual bus, and their faults.

The joint and DH keys are those of the ``canopen402`` robot block, so a YAML anchor can share them (the
simulated hardware is what the config says the arm is, unless a test makes them differ on purpose).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from usrobot import kinematics as km
from usrobot.spatial import PoseModel

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

CanFaultKind = Literal["heartbeat_loss", "emcy", "emcy_warning", "drive_fault", "bus_error"]

#: EMCY codes sent by default (CiA 301 / 402): excess temperature of the device; continuous over-current.
DEFAULT_EMCY_CODE = {"emcy": 0x4210, "emcy_warning": 0x4210, "drive_fault": 0x2310}


class CanFaultSpec(BaseModel):
    """One fault of the simulated CAN hardware: what, on which drive, from when, for how long, its EMCY code.

    The drive None is every drive; from when in s of the run's clock since the drives started; for how long 0 is
    forever; the EMCY code where one applies.

    ``heartbeat_loss``: the drive stops its heartbeat; ``emcy``: an error EMCY (error register: generic +
    temperature) without a state change; ``emcy_warning``: a warning EMCY (register: temperature only);
    ``drive_fault``: FAULT (the brake holds the joint), EMCY 0x2310; ``bus_error``: the master's adapter goes
    bus-off: one error frame, then no frame passes between master and drives."""

    model_config = _STRICT

    kind: CanFaultKind
    at_s: float = Field(ge=0)
    duration_s: float = Field(default=0.0, ge=0)
    node_id: int | None = Field(default=None, ge=1, le=127)
    emcy_code: int | None = Field(default=None, ge=0x1000, le=0xFFFF)

    def active(self, t_s: float) -> bool:
        """True while the fault is in effect at ``t_s`` (s since the drives started)."""
        return t_s >= self.at_s and (self.duration_s == 0.0 or t_s < self.at_s + self.duration_s)


class SimJoint(BaseModel):
    """One simulated joint drive: the keys of a ``canopen402`` joint, read as what the hardware is."""

    model_config = _STRICT

    node_id: int = Field(ge=1, le=127)
    counts_per_rev: int = Field(gt=0, le=2**31 - 1)
    gear_ratio: float = Field(default=1.0, gt=0)
    direction: Literal[1, -1] = 1
    min_position_deg: float
    max_position_deg: float
    max_velocity_deg_s: float = Field(gt=0)
    velocity_unit: Literal["counts_per_s", "rpm", "rev_per_s"] = Field(
        default="counts_per_s", description="the unit of 0x60FF / 0x606C this drive works in (0x60A9)"
    )
    velocity_unit_exponent: int = Field(default=0, ge=-6, le=6)
    acceleration_unit_code: int | None = Field(
        default=None, ge=0, le=2**32 - 1, description="0x60AA this drive reports (default: the DR-303-2 code)"
    )


class SimDH(BaseModel):
    """One row of a standard DH table (the keys of the ``canopen402`` ``dh`` rows)."""

    model_config = _STRICT

    a_m: float
    d_m: float
    alpha_deg: float
    theta_offset_deg: float = 0.0


class SimCanDrivesOptions(BaseModel):
    """Simulated CiA 402 drives of an arm on a python-can virtual channel (what ``canopen402`` talks to).

    Every drive honours its heartbeat consumer (0x1016) with the abort connection option (0x6007) and the quick
    stop option (0x605A), and reports its units (0x60A8-0x60AA, 0x608F) unless ``si_units`` is off. What varies
    between real drives is optional: made strict (``pdos: 2``, ``refuse_rtr_tpdo``, ``mode_switch_s``,
    ``position_noise_counts``, ``adapter_tx_mailboxes``) it refuses and behaves like demanding hardware."""

    model_config = _STRICT

    channel: str = Field(min_length=1)
    joints: list[SimJoint] = Field(min_length=1, max_length=16)
    dh: list[SimDH] = Field(min_length=1, max_length=16)
    base_T_robot: PoseModel | None = None
    flange_T_ee: PoseModel | None = None
    initial_joints_deg: list[float]
    pdos: int = Field(default=4, ge=1, le=4, description="RPDO / TPDO pairs each drive has (2: no PDO 3 and 4)")
    refuse_rtr_tpdo: bool = Field(
        default=False, description="refuse TPDO COB-IDs with bit 30 (no RTR) clear: SDO abort 0x06090030"
    )
    si_units: bool = Field(default=True, description="the drives have 0x60A8-0x60AA and 0x608F")
    supported_modes: list[Literal[3, 9]] = Field(default_factory=lambda: [3, 9], min_length=1)
    mode_switch_s: float = Field(
        default=0.0, ge=0, le=5, description="wall time before 0x6061 shows a new mode of operation"
    )
    position_noise_counts: int = Field(
        default=0, ge=0, le=1000, description="+- this many counts on every position actual value reported"
    )
    adapter_tx_mailboxes: int = Field(
        default=1, ge=1, le=8,
        description="transmit mailboxes of the master's adapter: a SYNC sent in the same instant as RPDOs "
        "overtakes the last (n - 1) of them (it wins arbitration), which then act one SYNC later",
    )
    seed: int = 0
    faults: list[CanFaultSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> SimCanDrivesOptions:
        n = len(self.joints)
        ids = [j.node_id for j in self.joints]
        km.check_arm(self.dh, ids)
        if len(self.initial_joints_deg) != n:
            raise ValueError(f"initial_joints_deg needs {n} values")
        for j, q in zip(self.joints, self.initial_joints_deg, strict=True):
            if j.min_position_deg >= j.max_position_deg:
                raise ValueError(f"node {j.node_id}: min_position_deg must be below max_position_deg")
            if not j.min_position_deg <= q <= j.max_position_deg:
                raise ValueError(f"initial_joints_deg: {q} is outside the limits of node {j.node_id}")
        for f in self.faults:
            if f.node_id is not None and f.node_id not in ids:
                raise ValueError(f"fault {f.kind!r} on node {f.node_id}, which is not one of the drives {ids}")
        return self
