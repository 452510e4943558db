"""Simulated CiA 402 joint drives answering on python-can's virtual bus (the ros2_control mock-hardware idea).

Each drive is a canopen ``LocalNode`` (NMT slave, heartbeat producer, SDO server, EMCY producer) with an
object dictionary built in code, plus what canopen does not do for a local node: PDO mapping written by
SDO (changes refused unless the PDO is invalid and the node pre-operational, as CiA 301 asks),
synchronous RPDO/TPDO on SYNC, the CiA 402 state machine driven by the controlword, velocity modes
3 (profile velocity, ramped) and 9 (cyclic synchronous velocity), software position limits, and the
encoder position integrated on the run's clock (so a ``SimClock`` that jumps 40 ms per frame gives the
same motion as wall time). Bus traffic itself is real: threads and wall-clock timing.

The drives bring the shared sim ``World`` up to date (``world.attach_robot``), so synthetic images follow
the CAN arm. Faults (``CanFaultSpec``) are injected on the run's clock: heartbeat loss, EMCY, drive fault,
bus error (the master's bus refuses to send, and an error frame is seen).
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import can
import canopen
import numpy as np
from canopen import objectdictionary as odl
from canopen.sdo import SdoAbortedError
from pydantic import BaseModel, ConfigDict, Field

from usrobot.interfaces import Clock
from usrobot.sim.world import World

log = logging.getLogger(__name__)

CanFaultKind = Literal["heartbeat_loss", "emcy", "drive_fault", "bus_error"]
CAN_FAULT_KINDS: tuple[str, ...] = ("heartbeat_loss", "emcy", "drive_fault", "bus_error")

#: EMCY codes sent by default (CiA 301 / 402): excess temperature of the device; continuous over-current.
DEFAULT_EMCY_CODE = {"emcy": 0x4210, "drive_fault": 0x2310}
#: CiA 402 device type (0x1000): profile 402, servo drive.
DEVICE_TYPE_402 = 0x00020192
_PDO_INVALID = 1 << 31
_ABORT_STATE = 0x08000022  # data cannot be transferred or stored because of the present device state
_ABORT_NOT_MAPPABLE = 0x06040041
_ABORT_RANGE = 0x06090030


class CanFaultSpec(BaseModel):
    """One injected CAN fault: what, on which drive (None: every drive), from when (s of the run's clock
    since the drives started), for how long (0 = forever), and the EMCY code to send where one applies."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: CanFaultKind
    at_s: float = Field(ge=0)
    duration_s: float = Field(default=0.0, ge=0)
    node_id: int | None = Field(default=None, ge=1, le=127)
    emcy_code: int | None = Field(default=None, ge=0x1000, le=0xFFFF)

    def active(self, t_s: float) -> bool:
        """True while the fault is in effect at ``t_s`` (s since the drives started)."""
        return t_s >= self.at_s and (self.duration_s == 0.0 or t_s < self.at_s + self.duration_s)


def _var(
    name: str,
    index: int,
    subindex: int,
    data_type: int,
    access: str = "rw",
    default: int = 0,
    pdo: bool = False,
) -> odl.ODVariable:
    v = odl.ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    v.pdo_mappable = pdo
    return v


def cia402_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """Object dictionary of a CiA 402 velocity drive: the communication objects (0x1000-0x1A03) and the
    drive objects usrobot uses. The driver also takes it as the description of a standard drive."""
    od = canopen.ObjectDictionary()
    u8, u16, u32 = odl.UNSIGNED8, odl.UNSIGNED16, odl.UNSIGNED32
    i8, i16, i32 = odl.INTEGER8, odl.INTEGER16, odl.INTEGER32
    od.add_object(_var("Device type", 0x1000, 0, u32, "ro", DEVICE_TYPE_402))
    od.add_object(_var("Error register", 0x1001, 0, u8, "ro"))
    od.add_object(_var("Producer heartbeat time", 0x1017, 0, u16))
    for k in range(4):
        for base, tx, mapping in ((0x1400, False, 0x1600), (0x1800, True, 0x1A00)):
            com = odl.ODRecord(f"{'T' if tx else 'R'}PDO{k + 1} communication parameter", base + k)
            com.add_member(_var("Highest sub-index", base + k, 0, u8, "ro", 5 if tx else 2))
            cob = (0x180 if tx else 0x200) + 0x100 * k + node_id
            com.add_member(_var("COB-ID", base + k, 1, u32, "rw", cob | _PDO_INVALID))
            com.add_member(_var("Transmission type", base + k, 2, u8, "rw", 255))
            if tx:
                com.add_member(_var("Inhibit time", base + k, 3, u16))
                com.add_member(_var("Event timer", base + k, 5, u16))
            od.add_object(com)
            m = odl.ODRecord(f"{'T' if tx else 'R'}PDO{k + 1} mapping parameter", mapping + k)
            m.add_member(_var("Number of mapped objects", mapping + k, 0, u8))
            for s in range(1, 9):
                m.add_member(_var(f"Mapped object {s}", mapping + k, s, u32))
            od.add_object(m)
    od.add_object(_var("Error code", 0x603F, 0, u16, "ro", pdo=True))
    od.add_object(_var("Controlword", 0x6040, 0, u16, pdo=True))
    od.add_object(_var("Statusword", 0x6041, 0, u16, "ro", pdo=True))
    od.add_object(_var("Quick stop option code", 0x605A, 0, i16, "rw", 2))
    od.add_object(_var("Modes of operation", 0x6060, 0, i8, pdo=True))
    od.add_object(_var("Modes of operation display", 0x6061, 0, i8, "ro", pdo=True))
    od.add_object(_var("Position actual value", 0x6064, 0, i32, "ro", pdo=True))
    od.add_object(_var("Velocity actual value", 0x606C, 0, i32, "ro", pdo=True))
    lim = odl.ODRecord("Software position limit", 0x607D)
    lim.add_member(_var("Highest sub-index", 0x607D, 0, u8, "ro", 2))
    lim.add_member(_var("Min position limit", 0x607D, 1, i32, "rw", -(2**31)))
    lim.add_member(_var("Max position limit", 0x607D, 2, i32, "rw", 2**31 - 1))
    od.add_object(lim)
    od.add_object(_var("Profile acceleration", 0x6083, 0, u32, "rw", 10_000_000))
    od.add_object(_var("Profile deceleration", 0x6084, 0, u32, "rw", 10_000_000))
    od.add_object(_var("Quick stop deceleration", 0x6085, 0, u32, "rw", 50_000_000))
    ip = odl.ODRecord("Interpolation time period", 0x60C2)
    ip.add_member(_var("Highest sub-index", 0x60C2, 0, u8, "ro", 2))
    ip.add_member(_var("Interpolation time period value", 0x60C2, 1, u8, "rw", 1))
    ip.add_member(_var("Interpolation time index", 0x60C2, 2, i8, "rw", -3))
    od.add_object(ip)
    od.add_object(_var("Target velocity", 0x60FF, 0, i32, pdo=True))
    od.add_object(_var("Supported drive modes", 0x6502, 0, u32, "ro", (1 << 2) | (1 << 8)))
    return od


#: CiA 402 power states of the simulated drive and their statusword bits (bits 0-3, 5, 6).
_STATUS_BITS = {
    "NOT READY TO SWITCH ON": 0x0000,
    "SWITCH ON DISABLED": 0x0040,
    "READY TO SWITCH ON": 0x0021,
    "SWITCHED ON": 0x0023,
    "OPERATION ENABLED": 0x0027,
    "QUICK STOP ACTIVE": 0x0007,
    "FAULT REACTION ACTIVE": 0x000F,
    "FAULT": 0x0008,
}
_SW_VOLTAGE_ENABLED = 1 << 4
_SW_REMOTE = 1 << 9
_SW_TARGET_REACHED = 1 << 10
_SW_INTERNAL_LIMIT = 1 << 11


@dataclass(frozen=True)
class SimDriveSpec:
    """One simulated drive: its node id and encoder position at power-up (counts)."""

    node_id: int
    initial_counts: float


class _Drive:
    """One simulated CiA 402 drive: state machine, velocity loop and encoder behind a canopen LocalNode."""

    def __init__(self, spec: SimDriveSpec, supported_modes: tuple[int, ...], owner: SimulatedCiA402Drives) -> None:
        self.node = canopen.LocalNode(spec.node_id, cia402_object_dictionary(spec.node_id))
        self.id = spec.node_id
        self.owner = owner
        self.supported_modes = supported_modes
        self.state = "SWITCH ON DISABLED"  # NOT READY TO SWITCH ON -> SOD is automatic at power-up
        self.position = float(spec.initial_counts)
        self.velocity = 0.0
        self.target_velocity = 0
        self.mode = 0
        self.controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.fault_condition = False
        self.internal_limit = False
        self._pending: dict[int, bytes] = {}
        self._sync_counts = [0, 0, 0, 0]
        self._rx_cobs: dict[int, int] = {}
        self._config: dict[tuple[int, int], int] = {}
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # -- object dictionary -----------------------------------------------------------------------------
    def _raw(self, index: int, subindex: int = 0) -> int:
        """A configuration value (communication, mapping, ramps, limits), cached until written."""
        key = (index, subindex)
        if key not in self._config:
            obj = self.node._find_object(index, subindex)
            self._config[key] = obj.decode_raw(self.node.get_data(index, subindex))
        return self._config[key]

    def statusword(self) -> int:
        """The CiA 402 statusword of the present state and flags."""
        sw = _STATUS_BITS[self.state] | _SW_REMOTE
        if self.state != "NOT READY TO SWITCH ON":
            sw |= _SW_VOLTAGE_ENABLED
        if self.state not in ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE"):
            sw |= 1 << 5  # quick stop bit is active low
        if self.state == "OPERATION ENABLED" and abs(self.velocity - self.target_velocity) < 1.0:
            sw |= _SW_TARGET_REACHED
        if self.internal_limit:
            sw |= _SW_INTERNAL_LIMIT
        return sw

    def _on_read(self, index: int, subindex: int, od: odl.ODVariable) -> int | None:
        with self.owner._lock:
            if index == 0x6041:
                return self.statusword()
            if index == 0x6064:
                self.owner._advance(self.owner.clock.now())
                return round(self.position)
            if index == 0x606C:
                return round(self.velocity)
            if index == 0x6061:
                return self.mode
            if index == 0x603F:
                return self.error_code
            if index == 0x1001:
                return self.error_register
        return None

    def _on_write(self, index: int, subindex: int, od: odl.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        with self.owner._lock:
            if 0x1400 <= index <= 0x1403 and subindex == 1:
                self.owner._resubscribe(self, index - 0x1400, value)
            elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
                self._check_mapping_write(index, subindex, value)
            elif index == 0x6040:
                self._command(value)
            elif index == 0x60FF:
                self.target_velocity = value
            elif index == 0x6060:
                if value in self.supported_modes:
                    self.mode = value  # an unsupported mode is stored but not taken: 0x6061 tells
            elif index == 0x605A and not -1 <= value <= 8:
                raise SdoAbortedError(_ABORT_RANGE)
            self._config[(index, subindex)] = value

    def _pdo_valid(self, com_index: int) -> bool:
        return not self._raw(com_index, 1) & _PDO_INVALID

    def _check_mapping_write(self, index: int, subindex: int, value: int) -> None:
        com = index - 0x200  # 0x1600 -> 0x1400, 0x1A00 -> 0x1800
        if self._pdo_valid(com) or self.node.nmt.state == "OPERATIONAL":
            raise SdoAbortedError(_ABORT_STATE)
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(_ABORT_RANGE)
            return
        obj_index, obj_sub = value >> 16, (value >> 8) & 0xFF
        if value == 0:
            return
        try:
            obj = self.node._find_object(obj_index, obj_sub)
        except SdoAbortedError:
            raise SdoAbortedError(_ABORT_NOT_MAPPABLE) from None
        if not obj.pdo_mappable or len(obj) != value & 0xFF:
            raise SdoAbortedError(_ABORT_NOT_MAPPABLE)

    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        n = self._raw(map_index, 0)
        entries = [self._raw(map_index, s) for s in range(1, n + 1)]
        return [(e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8) for e in entries]

    # -- CiA 402 state machine -------------------------------------------------------------------------
    def _command(self, cw: int) -> None:
        """Apply a controlword (CiA 402 transitions 2-12, 15)."""
        prev, self.controlword = self.controlword, cw
        st = self.state
        if st == "FAULT":
            if cw & 0x80 and not prev & 0x80 and not self.fault_condition:
                self.state = "SWITCH ON DISABLED"
                self.error_code = 0
                self.error_register = 0
                self._send_emcy(0)
            return
        if cw & 0x80 or st in ("FAULT REACTION ACTIVE", "NOT READY TO SWITCH ON"):
            return
        disable_voltage = not cw & 0x02
        quick_stop = (cw & 0x06) == 0x02
        shutdown = (cw & 0x07) == 0x06
        switch_on = (cw & 0x0F) == 0x07
        enable = (cw & 0x0F) == 0x0F
        if st == "SWITCH ON DISABLED" and shutdown:
            self.state = "READY TO SWITCH ON"
        elif st == "READY TO SWITCH ON":
            if switch_on:
                self.state = "SWITCHED ON"
            elif enable:
                self.state = "OPERATION ENABLED"  # transitions 3 + 4
            elif disable_voltage or quick_stop:
                self.state = "SWITCH ON DISABLED"
        elif st == "SWITCHED ON":
            if enable:
                self.state = "OPERATION ENABLED"
            elif shutdown:
                self.state = "READY TO SWITCH ON"
            elif disable_voltage or quick_stop:
                self.state = "SWITCH ON DISABLED"
        elif st == "OPERATION ENABLED":
            if switch_on:
                self.state = "SWITCHED ON"
            elif shutdown:
                self.state = "READY TO SWITCH ON"
            elif disable_voltage:
                self.state = "SWITCH ON DISABLED"
            elif quick_stop:
                self.state = "QUICK STOP ACTIVE"
        elif st == "QUICK STOP ACTIVE":
            if disable_voltage:
                self.state = "SWITCH ON DISABLED"
            elif enable and self._raw(0x605A) >= 5:
                self.state = "OPERATION ENABLED"

    def set_fault(self, on: bool, code: int) -> None:
        """Injected drive fault: fault reaction (brake), FAULT state, EMCY; the condition clears when off."""
        self.fault_condition = on
        if on:
            self.state = "FAULT"  # fault reaction is instantaneous here: the brake holds the joint
            self.velocity = 0.0
            self.error_code = code
            self.error_register = 0x03  # generic + current
            self._send_emcy(code)

    def _send_emcy(self, code: int) -> None:
        if code:
            self.node.emcy.send(code, self.error_register)
        else:
            self.node.emcy.reset()

    def send_emcy(self, code: int) -> None:
        """Injected EMCY: an error message without a state change (e.g. a temperature warning)."""
        self.error_register |= 0x09  # generic + temperature
        self._send_emcy(code)

    def block_heartbeat(self, on: bool) -> None:
        """Injected heartbeat loss: stop (or resume) the heartbeat producer."""
        if on:
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self._raw(0x1017))

    # -- motion ----------------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Integrate velocity and position over ``dt`` s: ramps in mode 3 and quick stop, limits, brake."""
        if dt <= 0:
            return
        if self.state == "OPERATION ENABLED":
            target = float(self.target_velocity)
            if self.mode == 9:
                rate = math.inf
            else:
                speeding_up = abs(target) > abs(self.velocity) and target * self.velocity >= 0
                rate = float(self._raw(0x6083 if speeding_up else 0x6084))
        elif self.state == "QUICK STOP ACTIVE":
            target, rate = 0.0, float(self._raw(0x6085))
        else:
            target, rate = 0.0, math.inf
            self.velocity = 0.0
        v0 = self.velocity
        dv = target - v0
        t_ramp = 0.0 if rate == math.inf or dv == 0 else abs(dv) / max(rate, 1e-9)
        if t_ramp < dt:
            a = 0.0 if t_ramp == 0 else math.copysign(rate, dv)
            self.position += v0 * t_ramp + 0.5 * a * t_ramp**2 + target * (dt - t_ramp)
            self.velocity = target
        else:
            a = math.copysign(rate, dv)
            self.position += v0 * dt + 0.5 * a * dt**2
            self.velocity = v0 + a * dt
        lo, hi = self._raw(0x607D, 1), self._raw(0x607D, 2)
        self.internal_limit = False
        if lo < hi and (self.position > hi or self.position < lo):
            self.position = min(max(self.position, lo), hi)
            self.velocity = 0.0
            self.internal_limit = True
        if self.state == "QUICK STOP ACTIVE" and self.velocity == 0.0 and 1 <= self._raw(0x605A) <= 4:
            self.state = "SWITCH ON DISABLED"  # quick stop option codes 1-4: disable after standstill

    # -- PDOs ------------------------------------------------------------------------------------------
    def on_rpdo(self, k: int, data: bytes) -> None:
        """An RPDO arrived: synchronous ones (type 0-240) act at the next SYNC, others at once."""
        if self.node.nmt.state != "OPERATIONAL" or not self._pdo_valid(0x1400 + k):
            return
        if self._raw(0x1400 + k, 2) <= 240:
            self._pending[k] = bytes(data)
        else:
            self._apply_rpdo(k, bytes(data))

    def _apply_rpdo(self, k: int, data: bytes) -> None:
        offset = 0
        for index, subindex, size in self._mapping(0x1600 + k):
            chunk = data[offset : offset + size]
            offset += size
            if len(chunk) == size:
                self.node.set_data(index, subindex, chunk, check_writable=True)

    def on_sync(self) -> None:
        """SYNC: actuate the received synchronous RPDOs, then sample and send the synchronous TPDOs."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        for k in sorted(self._pending):
            self._apply_rpdo(k, self._pending.pop(k))
        for k in range(4):
            cob = self._raw(0x1800 + k, 1)
            trans = self._raw(0x1800 + k, 2)
            if cob & _PDO_INVALID or not 1 <= trans <= 240:
                continue
            self._sync_counts[k] += 1
            if self._sync_counts[k] % trans:
                continue
            payload = b"".join(self.node.get_data(i, s)[:size] for i, s, size in self._mapping(0x1A00 + k))
            self.node.network.send_message(cob & 0x7FF, payload)


class _FaultInjectingBus(can.BusABC):
    """The master's bus, seen through the simulator: sends fail while an injected bus error is active."""

    def __init__(self, inner: can.BusABC, failing: Callable[[], bool]) -> None:
        self._inner = inner
        self._failing = failing
        self.channel_info = f"{inner.channel_info} (with simulated faults)"
        super().__init__(channel=getattr(inner, "channel", None))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._failing():
            raise can.CanOperationError("bus-off: transmit failed (injected bus error)")
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), True

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()


class SimulatedCiA402Drives:
    """A chain of simulated CiA 402 drives on one python-can virtual channel.

    ``pose_of_counts`` maps the true encoder positions (counts, in ``drives`` order) to ``base_T_ee``; with
    a ``world`` the drives keep its true pose up to date. Faults are timed on ``clock`` from ``start()``.
    """

    NOTIFIER_CYCLE_S = 0.05

    def __init__(
        self,
        channel: str | int,
        drives: Sequence[SimDriveSpec],
        clock: Clock,
        faults: Sequence[CanFaultSpec] = (),
        pose_of_counts: Callable[[np.ndarray], np.ndarray] | None = None,
        world: World | None = None,
        supported_modes: tuple[int, ...] = (3, 9),
    ) -> None:
        self.channel = channel
        self.clock = clock
        self.faults = tuple(faults)
        self.pose_of_counts = pose_of_counts
        self.world = world
        self._lock = threading.RLock()
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = self.NOTIFIER_CYCLE_S
        self.drives = [_Drive(s, supported_modes, self) for s in drives]
        self._by_id = {d.id: d for d in self.drives}
        if len(self._by_id) != len(self.drives):
            raise ValueError("simulated drives need distinct node ids")
        self._fault_on = [False] * len(self.faults)
        self._signalled: set[int] = set()
        self._t0 = clock.now()
        self._t = self._t0
        self._running = False

    # -- lifecycle -------------------------------------------------------------------------------------
    def start(self) -> None:
        """Connect to the virtual channel and power the drives up (boot-up message, pre-operational)."""
        self.network.connect(interface="virtual", channel=self.channel, receive_own_messages=False)
        for d in self.drives:
            self.network.add_node(d.node)
        self.network.subscribe(0x80, self._on_sync)
        self._t0 = self._t = self.clock.now()
        for d in self.drives:
            d.node.nmt.send_command(0x81)  # -> INITIALISING: boot-up message 0x700+id [0]
            d.node.nmt.send_command(0x80)  # -> PRE-OPERATIONAL: heartbeat producer per 0x1017
        self._running = True
        if self.world is not None:
            self.world.attach_robot(self.sync)
        self._publish()

    def stop(self) -> None:
        """Stop heartbeats and disconnect (idempotent)."""
        if not self._running:
            return
        self._running = False
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()

    # -- the run's clock -------------------------------------------------------------------------------
    def _advance(self, t: float) -> None:
        dt = t - self._t
        if dt > 0:
            for d in self.drives:
                d.advance(dt)
            self._t = t
        self._apply_faults(t - self._t0)

    def _apply_faults(self, t_rel: float) -> None:
        for i, f in enumerate(self.faults):
            on = f.active(t_rel)
            if on == self._fault_on[i]:
                continue
            self._fault_on[i] = on
            targets = self.drives if f.node_id is None else [self._by_id[f.node_id]]
            code = f.emcy_code or DEFAULT_EMCY_CODE.get(f.kind, 0x1000)
            for d in targets:
                if f.kind == "heartbeat_loss":
                    d.block_heartbeat(on)
                elif f.kind == "drive_fault":
                    d.set_fault(on, code)
                elif f.kind == "emcy" and on:
                    d.send_emcy(code)
            if f.kind == "bus_error" and on:
                self._signal_bus_error(i)

    def _signal_bus_error(self, i: int) -> None:
        """One error frame per injected bus error (controller error: bus-off), as the master would see."""
        if i not in self._signalled:
            self._signalled.add(i)
            self.network.bus.send(can.Message(is_error_frame=True, arbitration_id=0x20000040, data=[0] * 8))

    def bus_error_active(self) -> bool:
        """True while an injected bus error is in effect (on the run's clock)."""
        t_rel = self.clock.now() - self._t0
        active = [i for i, f in enumerate(self.faults) if f.kind == "bus_error" and f.active(t_rel)]
        for i in active:
            self._signal_bus_error(i)
        return bool(active)

    def sync(self) -> None:
        """Integrate the drives up to the clock's time and publish the true pose (``World.attach_robot``)."""
        with self._lock:
            self._advance(self.clock.now())
            self._publish()

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self._advance(self.clock.now())
            for d in self.drives:
                d.on_sync()
            self._publish()

    def _resubscribe(self, drive: _Drive, k: int, cob_value: int) -> None:
        old = drive._rx_cobs.pop(k, None)
        if old is not None:
            self.network.unsubscribe(old)
        if not cob_value & _PDO_INVALID:
            cob = cob_value & 0x7FF
            drive._rx_cobs[k] = cob
            self.network.subscribe(cob, lambda _id, data, _ts, d=drive, k=k: d.on_rpdo(k, data))

    def _publish(self) -> None:
        if self.world is not None and self.pose_of_counts is not None:
            self.world.set_true_pose(self.pose_of_counts(self.positions_counts()))

    # -- for the driver and tests ----------------------------------------------------------------------
    def wrap_master_bus(self, bus: can.BusABC) -> can.BusABC:
        """The master's bus with the injected bus errors applied to its sends."""
        return _FaultInjectingBus(bus, self.bus_error_active)

    def positions_counts(self) -> np.ndarray:
        """True encoder positions (float counts), in ``drives`` order."""
        return np.array([d.position for d in self.drives])

    def drive_state(self, node_id: int) -> str:
        """CiA 402 state of one drive (e.g. ``"OPERATION ENABLED"``)."""
        return self._by_id[node_id].state

    def statusword(self, node_id: int) -> int:
        """Current statusword of one drive."""
        return self._by_id[node_id].statusword()
