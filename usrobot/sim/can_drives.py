"""Simulated CiA 402 joint drives on python-can's virtual bus (the ros2_control mock-hardware idea).

Started by the ``sim`` world from ``sim.can_drives`` (or by a test), never by the ``canopen402`` driver, which
cannot tell them from hardware. Each drive is a canopen ``LocalNode`` (NMT slave, heartbeat producer, SDO
server, EMCY producer) with its own object dictionary (``usrobot.cia402``), plus what canopen does not do for a
local node: PDO mapping written by SDO (changes refused unless the PDO is invalid and the node pre-operational,
as CiA 301 asks), synchronous RPDOs actuated and TPDOs sampled on SYNC, the CiA 402 state machine, velocity
modes 3 and 9 in the drive's own velocity unit (0x60A9), ramps and the quick stop per 0x605A, software position
limits, the heartbeat consumer (0x1016) with the abort connection option (0x6007), and the encoder integrated on
the run's clock. A strict drive refuses what demanding hardware refuses, with its SDO abort code (a TPDO COB-ID
that allows RTR: 0x06090030; PDO 3/4 it lacks: 0x06020000).

Bus traffic is real (python-can's virtual bus, a notifier thread); motion, the heartbeat producer and consumer
and the injected faults run on the run's clock, driven by a periodic thread (``Clock.every``, in lockstep with a
``SimClock``), and simulated time holds while frames sent to the drives are unhandled (``Clock.hold_while``), so
the drives answer at the simulated instant they are asked, however loaded the machine. Faults
(``CanFaultSpec``) are timed from ``start()``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Any

import can
import canopen
import numpy as np
from canopen import objectdictionary as odl
from canopen.sdo import SdoAbortedError

from usrobot import cia402 as c4
from usrobot import kinematics as km
from usrobot.interfaces import Clock
from usrobot.sim.can_options import DEFAULT_EMCY_CODE, SimCanDrivesOptions, SimJoint
from usrobot.sim.world import World

log = logging.getLogger(__name__)

#: run-clock period of the drives' own work when no SYNC comes (heartbeat consumer, faults, EMCY); the motion
#: and the consumer's reaction are computed exactly in between, this only bounds when they show on the bus
TICK_S = 0.01
#: RPDOs received this close (run-clock s) before a SYNC were queued in the same instant as it by the master
SAME_INSTANT_S = 0.5e-3
#: error register of each injected EMCY kind (CiA 301 bits: generic, current, temperature)
_EMCY_REGISTER = {"emcy": c4.ERR_GENERIC | c4.ERR_TEMPERATURE, "emcy_warning": c4.ERR_TEMPERATURE}
#: 0x605A codes that stop on the slow-down ramp (0x6084); the others use the quick-stop ramp (0x6085)
_SLOW_DOWN_RAMP = (1, 5)


class _DrivesBus(can.BusABC):
    """The drives' side of the bus: while the master's adapter is bus-off nothing passes either way.

    ``busy()`` is true from the moment a frame reaches the drives' queue until they have handled it (the
    notifier asks for the next one), so that simulated time holds while frames are in flight (zero latency)."""

    def __init__(self, inner: can.interfaces.virtual.VirtualBus, off: Any) -> None:
        self._inner = inner
        self._off = off
        self._handed_out = False
        self.channel_info = f"{inner.channel_info} (simulated CiA 402 drives)"
        super().__init__(channel=getattr(inner, "channel", None))

    def busy(self) -> bool:
        """Frames received but not handled yet (python-can's virtual queue counts every put until task_done)."""
        return self._inner.queue.unfinished_tasks > 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._off():
            self._inner.send(msg, timeout)

    def send_raw(self, msg: can.Message) -> None:
        """Send whatever the state (the error frame that announces the bus-off)."""
        self._inner.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._handed_out:  # the notifier asks for the next frame: the previous one is handled
            self._handed_out = False
            self._inner.queue.task_done()
        msg = self._inner.recv(timeout)
        self._handed_out = msg is not None
        return (None if msg is not None and self._off() else msg), False

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()


class _Periodic:
    """A periodic message of the drives' network (a heartbeat producer), sent on the run's clock.

    Sent when due by the drives' own work, at once when started, and at once when its content changes (a new NMT state),
    as CANopenNode does; then again a period later."""

    def __init__(self, network: _ClockedNetwork, can_id: int, data: bytes, period_s: float) -> None:
        self.network = network
        self.can_id = can_id
        self.data = data
        self.period_s = period_s
        self.next_t = -math.inf
        self.stopped = False

    def send(self, t: float) -> None:
        self.network.send_message(self.can_id, self.data)
        self.next_t = t + self.period_s

    def send_due(self, t: float) -> None:
        """Send if due at run-clock time ``t`` (a late one is sent once, not made up for)."""
        if not self.stopped and t >= self.next_t - 1e-9:
            self.send(self.next_t if t - self.next_t < self.period_s else t)  # on its schedule unless far behind

    def update(self, data: bytes) -> None:
        """canopen's ``PeriodicMessageTask.update``: new content, announced at once."""
        with self.network.periodic_lock:
            data = bytes(data)
            if data != self.data and not self.stopped:
                self.data = data
                self.send(self.network.clock.now())

    def stop(self) -> None:
        with self.network.periodic_lock:
            self.stopped = True
            if self in self.network.periodic:
                self.network.periodic.remove(self)


class _ClockedNetwork(c4.FrameNetwork):
    """The drives' canopen network, its periodic messages sent on the run's clock.

    canopen's ``NmtSlave`` heartbeat producer is sent from the drives' own work (``send_due``) rather than by a
    wall-time thread: heartbeats are then timed in simulated time like everything else on the bus, and a loaded machine
    cannot delay them."""

    def __init__(self, clock: Clock) -> None:
        super().__init__()
        self.clock = clock
        self.periodic: list[_Periodic] = []
        self.periodic_lock = threading.RLock()

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> Any:
        with self.periodic_lock:
            task = _Periodic(self, can_id, bytes(data), period)
            self.periodic.append(task)
            task.send(self.clock.now())
            return task

    def send_due(self, t: float) -> None:
        """Send the periodic messages due at run-clock time ``t``."""
        with self.periodic_lock:
            for task in list(self.periodic):
                task.send_due(t)


class _Drive:
    """One simulated CiA 402 drive: state machine, velocity loop and encoder behind a canopen LocalNode."""

    def __init__(self, joint: SimJoint, initial_counts: float, chain: SimulatedCiA402Drives) -> None:
        o = chain.options
        unit, exp = joint.velocity_unit, joint.velocity_unit_exponent
        si = None
        if o.si_units:
            acc = joint.acceleration_unit_code
            si = (c4.POSITION_UNIT_INCREMENTS, c4.velocity_unit_code(unit, exp),
                  acc if acc is not None else c4.acceleration_unit_code(unit, exp))  # fmt: skip
        od = c4.shared_object_dictionary(joint.node_id, o.pdos, si, joint.counts_per_rev if o.si_units else None)
        self.node = canopen.LocalNode(joint.node_id, od)
        self.id = joint.node_id
        self.chain = chain
        #: drive velocity units per encoder count/s (accelerations: the same per second)
        self.units = c4.velocity_units_per_count_s(unit, exp, joint.counts_per_rev)
        self.state = c4.SWITCH_ON_DISABLED  # NOT READY TO SWITCH ON -> SOD is automatic at power-up
        self.position = float(initial_counts)  #: true encoder position, counts
        self.velocity = 0.0  #: counts/s
        self.target = 0  #: 0x60FF, drive units
        self.mode = 0
        self._pending_mode: tuple[int, float] | None = None  # (mode, wall time it takes effect)
        self.controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.fault_condition = False
        self.internal_limit = False
        self.warning = False
        self._rng = np.random.default_rng(o.seed * 1000 + joint.node_id)
        self._noise: list[int] = []  #: encoder jitter drawn ahead, next one last
        self._sync_counts = [0] * o.pdos
        self._rx_cobs: dict[int, int] = {}
        self._config: dict[tuple[int, int], int] = {}
        self._carry: dict[int, bytes] = {}  # RPDOs a SYNC overtook: in the drive from just after that SYNC
        self._mapped: dict[int, list[tuple[int, int, int, odl.ODVariable]]] = {}
        self._tpdos: list[tuple[int, int, int, list[tuple[int, int, odl.ODVariable]]]] | None = None
        #: heartbeat consumer (0x1016): (producer id, time s); the run-clock time of its last heartbeat heard
        self.consumer: tuple[int, float] | None = None
        self.consumer_last: float | None = None
        #: run-clock times: of the heartbeat consumer timeout (and when the drive acted on it: its next tick or
        #: SYNC), of the last entry into QUICK STOP ACTIVE, and of the standstill that ended it
        self.consumer_timeout_at: float | None = None
        self.consumer_reacted_at: float | None = None
        self.quick_stop_at: float | None = None
        self.stopped_at: float | None = None
        #: (run-clock time it took effect, new 0x60FF), the latest ones, for tests
        self.target_changes: deque[tuple[float, int]] = deque(maxlen=1000)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # -- object dictionary -----------------------------------------------------------------------------
    def raw(self, index: int, subindex: int = 0) -> int:
        """A configuration value (communication, mapping, ramps, limits), cached until written."""
        key = (index, subindex)
        if key not in self._config:
            obj = self.node._find_object(index, subindex)
            self._config[key] = obj.decode_raw(self.node.get_data(index, subindex))
        return self._config[key]

    def statusword(self) -> int:
        """The CiA 402 statusword of the present state and flags."""
        sw = c4.statusword_bits(self.state) | c4.SW_REMOTE
        if self.state != c4.NOT_READY:
            sw |= c4.SW_VOLTAGE_ENABLED
        if self.state == c4.OPERATION_ENABLED and abs(self.velocity - self.target / self.units) < 1.0:
            sw |= c4.SW_TARGET_REACHED
        if self.internal_limit:
            sw |= c4.SW_INTERNAL_LIMIT
        if self.warning:
            sw |= c4.SW_WARNING
        return sw

    def _reported_position(self) -> int:
        n = self.chain.options.position_noise_counts
        if not n:
            return round(self.position)
        if not self._noise:  # drawn in batches (the same sequence as one at a time, a tenth of the cost)
            self._noise = self._rng.integers(-n, n + 1, size=256).tolist()[::-1]
        return round(self.position) + self._noise.pop()

    def _on_read(self, index: int, subindex: int, od: odl.ODVariable) -> int | None:
        """An SDO upload: the drive integrated up to now first."""
        with self.chain._lock:
            if index == c4.POSITION_ACTUAL:
                self.chain._advance(self.chain.clock.now())
            return self._value(index)

    def _value(self, index: int) -> int | None:
        """The present value of a process object (None: the stored one)."""
        if index == c4.STATUSWORD:
            return self.statusword()
        if index == c4.POSITION_ACTUAL:
            return self._reported_position()
        if index == c4.VELOCITY_ACTUAL:
            return round(self.velocity * self.units)
        if index == c4.MODES_OF_OPERATION_DISPLAY:
            if self._pending_mode is not None and time.monotonic() >= self._pending_mode[1]:
                self.mode, self._pending_mode = self._pending_mode[0], None
            return self.mode
        if index == c4.ERROR_CODE:
            return self.error_code
        if index == c4.ERROR_REGISTER:
            return self.error_register
        return None

    def _on_write(self, index: int, subindex: int, od: odl.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        with self.chain._lock:
            self._check_write(index, subindex, value)
            self._config[(index, subindex)] = value
            self._mapped.clear()
            self._tpdos = None

    def _check_write(self, index: int, subindex: int, value: int) -> None:
        """Act on an SDO (or RPDO) write; refusals raise the SDO abort a strict drive gives."""
        o = self.chain.options
        if c4.RPDO_COMMUNICATION <= index < c4.RPDO_COMMUNICATION + o.pdos and subindex == 1:
            self.chain._resubscribe(self, index - c4.RPDO_COMMUNICATION, value)
        elif c4.TPDO_COMMUNICATION <= index < c4.TPDO_COMMUNICATION + o.pdos and subindex == 1:
            if o.refuse_rtr_tpdo and not value & c4.RTR_NOT_ALLOWED:
                raise SdoAbortedError(c4.ABORT_VALUE_RANGE)  # this drive has no RTR: bit 30 must be set
        elif c4.RPDO_MAPPING <= index < c4.RPDO_MAPPING + o.pdos or c4.TPDO_MAPPING <= index < c4.TPDO_MAPPING + o.pdos:
            self._check_mapping_write(index, subindex, value)
        elif index == c4.CONTROLWORD:
            self._command(value)
        elif index == c4.TARGET_VELOCITY:
            if value != self.target:
                self.target_changes.append((self.chain.clock.now(), value))
            self.target = value
        elif index == c4.MODES_OF_OPERATION:
            if value in o.supported_modes:  # an unsupported mode is stored but not taken: 0x6061 tells
                self._pending_mode = (value, time.monotonic() + o.mode_switch_s)
        elif index == c4.QUICK_STOP_OPTION and value not in c4.QUICK_STOP_OPTIONS:
            raise SdoAbortedError(c4.ABORT_VALUE_RANGE)
        elif index == c4.ABORT_CONNECTION_OPTION and not c4.ABORT_NO_ACTION <= value <= c4.ABORT_QUICK_STOP:
            raise SdoAbortedError(c4.ABORT_VALUE_RANGE)
        elif index == c4.CONSUMER_HEARTBEAT_TIME and subindex == 1:
            producer, ms = c4.decode_heartbeat_consumer_entry(value)
            self.consumer = (producer, ms / 1000.0) if producer and ms else None
            self.consumer_last = None  # CiA 301: monitoring starts with the first heartbeat received
            if self.consumer is not None:
                self.chain._listen_heartbeat(producer)

    def _pdo_valid(self, com_index: int) -> bool:
        return not self.raw(com_index, 1) & c4.PDO_INVALID

    def _check_mapping_write(self, index: int, subindex: int, value: int) -> None:
        com = index - 0x200  # 0x1600 -> 0x1400, 0x1A00 -> 0x1800
        if self._pdo_valid(com) or self.node.nmt.state == "OPERATIONAL":
            raise SdoAbortedError(c4.ABORT_DEVICE_STATE)
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(c4.ABORT_VALUE_RANGE)
            return
        if value == 0:
            return
        obj_index, obj_sub = value >> 16, (value >> 8) & 0xFF
        try:
            obj = self.node._find_object(obj_index, obj_sub)
        except SdoAbortedError:
            raise SdoAbortedError(c4.ABORT_NOT_MAPPABLE) from None
        if not obj.pdo_mappable or len(obj) != value & 0xFF:
            raise SdoAbortedError(c4.ABORT_NOT_MAPPABLE)

    def _mapping(self, map_index: int) -> list[tuple[int, int, int, odl.ODVariable]]:
        """(index, subindex, bytes, OD variable) of each object a PDO maps, cached until an SDO write."""
        if map_index not in self._mapped:
            n = self.raw(map_index, 0)
            entries = [self.raw(map_index, s) for s in range(1, n + 1)]
            self._mapped[map_index] = [
                (e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8, self.node._find_object(e >> 16, (e >> 8) & 0xFF))
                for e in entries
            ]
        return self._mapped[map_index]

    # -- CiA 402 state machine -------------------------------------------------------------------------
    def _command(self, cw: int, t: float | None = None) -> None:
        prev, self.controlword = self.controlword, cw
        was = self.state
        self.state = c4.drive_transition(was, cw, prev, self.raw(c4.QUICK_STOP_OPTION), self.fault_condition)
        if self.state == c4.QUICK_STOP_ACTIVE and was != c4.QUICK_STOP_ACTIVE:
            self.quick_stop_at, self.stopped_at = self.chain.clock.now() if t is None else t, None
        if was == c4.FAULT and self.state != c4.FAULT:  # fault reset
            self.error_code = self.error_register = 0
            self.node.emcy.reset()

    def enter_fault(self, code: int, register: int, condition: bool) -> None:
        """Enter a fault: fault reaction (the brake holds the joint), FAULT state, EMCY.

        Resettable once the condition is gone."""
        self.fault_condition = condition
        self.state = c4.FAULT
        self.velocity = 0.0
        self.error_code = code
        self.error_register = register
        self._emcy(code)

    def _emcy(self, code: int) -> None:
        if self.node.nmt.state in ("OPERATIONAL", "PRE-OPERATIONAL"):  # no EMCY in STOPPED
            self.node.emcy.send(code, self.error_register)

    def send_emcy(self, code: int, register: int) -> None:
        """An EMCY without a state change (an error the drive reports but rides, or a warning)."""
        self.error_register |= register
        self._emcy(code)

    def block_heartbeat(self, on: bool) -> None:
        """Stop (or resume) the heartbeat producer."""
        if on:
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self.raw(c4.PRODUCER_HEARTBEAT_TIME))

    def heartbeat_heard(self, producer: int, t: float) -> None:
        if self.consumer is not None and self.consumer[0] == producer:
            self.consumer_last = t

    def consumer_deadline(self) -> float | None:
        """Run-clock time at which the heartbeat consumer times out (None: not monitoring, or timed out)."""
        if self.consumer is None or self.consumer_last is None or self.consumer_timeout_at is not None:
            return None
        return self.consumer_last + self.consumer[1]

    def consumer_timeout(self, t: float) -> None:
        """No heartbeat of the master within the consumer time: EMCY 0x8130, then the 0x6007 reaction."""
        self.consumer_timeout_at = t
        self.consumer_reacted_at = self.chain.clock.now()
        self.error_register |= c4.ERR_GENERIC | c4.ERR_COMMUNICATION
        self._emcy(c4.EMCY_HEARTBEAT_ERROR)
        option = self.raw(c4.ABORT_CONNECTION_OPTION)
        if option == c4.ABORT_FAULT:
            self.enter_fault(c4.EMCY_HEARTBEAT_ERROR, self.error_register, condition=False)
        elif option == c4.ABORT_DISABLE_VOLTAGE and self.state != c4.FAULT:
            self.state = c4.SWITCH_ON_DISABLED
        elif option == c4.ABORT_QUICK_STOP and self.state == c4.OPERATION_ENABLED:
            self._command(c4.QUICK_STOP, t)

    # -- motion ----------------------------------------------------------------------------------------
    def advance(self, dt: float, t_end: float) -> None:
        """Integrate velocity and position over ``dt`` s, ending at run-clock ``t_end``.

        Ramps in mode 3 and in the quick stop, limits, brake; the end of a quick stop per 0x605A."""
        if dt <= 0:
            return
        if self.state == c4.OPERATION_ENABLED:
            target = self.target / self.units
            if self.mode == c4.CYCLIC_SYNCHRONOUS_VELOCITY:
                rate = math.inf
            else:
                speeding_up = abs(target) > abs(self.velocity) and target * self.velocity >= 0
                rate = self.raw(c4.PROFILE_ACCELERATION if speeding_up else c4.PROFILE_DECELERATION) / self.units
        elif self.state == c4.QUICK_STOP_ACTIVE:
            slow = self.raw(c4.QUICK_STOP_OPTION) in _SLOW_DOWN_RAMP
            ramp = c4.PROFILE_DECELERATION if slow else c4.QUICK_STOP_DECELERATION
            target, rate = 0.0, self.raw(ramp) / self.units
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
        lo, hi = self.raw(c4.SOFTWARE_POSITION_LIMIT, 1), self.raw(c4.SOFTWARE_POSITION_LIMIT, 2)
        self.internal_limit = False
        if lo < hi and (self.position > hi or self.position < lo):
            self.position = min(max(self.position, lo), hi)
            self.velocity = 0.0
            self.internal_limit = True
        if self.state == c4.QUICK_STOP_ACTIVE and self.velocity == 0.0:
            if self.stopped_at is None:
                self.stopped_at = t_end - max(0.0, dt - t_ramp)
            if 1 <= self.raw(c4.QUICK_STOP_OPTION) <= 4:
                self.state = c4.SWITCH_ON_DISABLED  # quick stop option codes 1-4: disable after standstill

    # -- PDOs ------------------------------------------------------------------------------------------
    def on_rpdo(self, k: int, data: bytes) -> None:
        """An RPDO arrived: synchronous ones (type 0-240) act at the next SYNC, others at once."""
        if self.node.nmt.state != "OPERATIONAL" or not self._pdo_valid(c4.RPDO_COMMUNICATION + k):
            return
        if self.raw(c4.RPDO_COMMUNICATION + k, 2) <= c4.SYNCHRONOUS_MAX:
            self.chain._arrived(self, k, bytes(data))
        else:
            self.apply_rpdo(k, bytes(data))

    def apply_rpdo(self, k: int, data: bytes) -> None:
        """Write the mapped objects, as an SDO download of each would (same checks and effects)."""
        offset = 0
        for index, subindex, size, var in self._mapping(c4.RPDO_MAPPING + k):
            chunk = data[offset : offset + size]
            offset += size
            if len(chunk) == size and var.writable:
                value = var.decode_raw(chunk)
                self._check_write(index, subindex, value)
                self.node.data_store.setdefault(index, {})[subindex] = chunk

    def on_sync(self, arrived: dict[int, bytes], overtaken: dict[int, bytes]) -> None:
        """SYNC: actuate the synchronous RPDOs received before it, then sample and send the synchronous TPDOs.

        The RPDOs acted on are those that ``arrived`` before it; those it ``overtook`` act at the next one."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        for k in sorted(self._carry.keys() | arrived.keys()):
            for data in (self._carry.pop(k, None), arrived.get(k)):
                if data is not None:
                    self.apply_rpdo(k, data)
        self._carry.update(overtaken)
        for k, cob, trans, entries in self._tpdo_plan():
            self._sync_counts[k] += 1
            if self._sync_counts[k] % trans:
                continue
            self.node.network.send_message(cob, b"".join(self._encoded(i, s, var) for i, s, var in entries))

    def _tpdo_plan(self) -> list[tuple[int, int, int, list[tuple[int, int, odl.ODVariable]]]]:
        """(PDO number, CAN id, transmission type, mapped objects) of each valid synchronous TPDO.

        Cached until an SDO write: the per-SYNC work then only samples and encodes."""
        if self._tpdos is None:
            self._tpdos = []
            for k in range(len(self._sync_counts)):
                cob = self.raw(c4.TPDO_COMMUNICATION + k, 1)
                trans = self.raw(c4.TPDO_COMMUNICATION + k, 2)
                if not cob & c4.PDO_INVALID and 1 <= trans <= c4.SYNCHRONOUS_MAX:
                    entries = [(i, sub, var) for i, sub, _, var in self._mapping(c4.TPDO_MAPPING + k)]
                    self._tpdos.append((k, cob & 0x7FF, trans, entries))
        return self._tpdos

    def _encoded(self, index: int, subindex: int, var: odl.ODVariable) -> bytes:
        value = self._value(index)
        return self.node.get_data(index, subindex) if value is None else var.encode_raw(value)


class SimulatedCiA402Drives:
    """The simulated drives of an arm (``sim.can_drives``) on one python-can virtual channel.

    With a ``world`` the drives keep its true flange pose up to date (forward kinematics of the true encoder
    positions), so synthetic images follow the CAN arm. Faults are timed on ``clock`` from ``start()``.
    """

    NOTIFIER_CYCLE_S = 0.01

    def __init__(self, options: SimCanDrivesOptions, clock: Clock, world: World | None = None) -> None:
        self.options = options
        self.clock = clock
        self.world = world
        o = options
        self.kin = km.ArmKinematics(
            [km.DHLink(r.a_m, r.d_m, np.deg2rad(r.alpha_deg), np.deg2rad(r.theta_offset_deg)) for r in o.dh],
            None if o.base_T_robot is None else o.base_T_robot.matrix(),
            None if o.flange_T_ee is None else o.flange_T_ee.matrix(),
        )
        self._cpr = np.array([km.counts_per_rad(j.counts_per_rev, j.gear_ratio, j.direction) for j in o.joints])
        self._lock = threading.RLock()
        self.network = _ClockedNetwork(clock)
        self.network.NOTIFIER_CYCLE = self.NOTIFIER_CYCLE_S
        q0 = np.deg2rad(o.initial_joints_deg) * self._cpr
        self.drives = [_Drive(j, float(c), self) for j, c in zip(o.joints, q0, strict=True)]
        self._by_id = {d.id: d for d in self.drives}
        self._fault_on = [False] * len(o.faults)
        self._arrivals: list[tuple[float, _Drive, int, bytes]] = []
        self._listening: set[int] = set()
        self._t0 = clock.now()
        self._t = self._t0
        self._running = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------------------
    def start(self) -> None:
        """Connect to the virtual channel, power the drives up and start their periodic work.

        Power-up sends the boot-up message (pre-operational); the periodic work runs on the run's clock."""
        inner = can.Bus(interface="virtual", channel=self.options.channel, receive_own_messages=False)
        self._bus = _DrivesBus(inner, self.bus_off)
        self._release_hold = self.clock.hold_while(self._bus.busy)
        self.network.bus = self._bus
        self.network.connect()
        for d in self.drives:
            self.network.add_node(d.node)
        self.network.subscribe(c4.SYNC_COB_ID, self._on_sync)
        self._t0 = self._t = self.clock.now()
        for d in self.drives:
            d.node.nmt.send_command(0x81)  # -> INITIALISING: boot-up message 0x700+id [0]
            d.node.nmt.send_command(0x80)  # -> PRE-OPERATIONAL: heartbeat producer per 0x1017
        self._running = True
        if self.world is not None:
            self.world.attach_robot(self.sync)
        self._publish()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-cia402-drives", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for t in self.clock.every(TICK_S, self._stop):
            try:
                with self._lock:
                    self._advance(t)
            except Exception:
                log.exception("simulated drives: periodic work failed")

    def stop(self) -> None:
        """Stop the periodic work and the heartbeats, and disconnect (idempotent)."""
        if not self._running:
            return
        self._running = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self._release_hold()
        self.network.disconnect()

    # -- the run's clock -------------------------------------------------------------------------------
    def _advance(self, t: float) -> None:
        """Integrate every drive up to ``t``; the injected faults and the heartbeats due by then.

        Integration stops at each heartbeat consumer timeout, to react exactly then."""
        while True:
            deadlines = [dl for d in self.drives if (dl := d.consumer_deadline()) is not None and dl <= t]
            step_to = max(min(deadlines), self._t) if deadlines else t
            dt = step_to - self._t
            if dt > 0:
                for d in self.drives:
                    d.advance(dt, step_to)
                self._t = step_to
            if not deadlines:
                break
            for d in self.drives:
                dl = d.consumer_deadline()
                if dl is not None and dl <= step_to:
                    d.consumer_timeout(step_to)
        self._apply_faults(t - self._t0)
        self.network.send_due(t)

    def _apply_faults(self, t_rel: float) -> None:
        for i, f in enumerate(self.options.faults):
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
                    d.fault_condition = on
                    if on:
                        d.enter_fault(code, c4.ERR_GENERIC | c4.ERR_CURRENT, condition=True)
                elif f.kind in _EMCY_REGISTER:
                    d.warning = on and f.kind == "emcy_warning"
                    if on:
                        d.send_emcy(code, _EMCY_REGISTER[f.kind])
            if f.kind == "bus_error" and on:  # the master's controller reports bus-off: an error frame
                self._bus.send_raw(can.Message(is_error_frame=True, arbitration_id=0x20000040, data=[0] * 8))

    def bus_off(self) -> bool:
        """True while an injected bus error is in effect (on the run's clock)."""
        t_rel = self.clock.now() - self._t0
        return any(f.kind == "bus_error" and f.active(t_rel) for f in self.options.faults)

    def sync(self) -> None:
        """Integrate the drives up to the clock's time and publish the true pose.

        ``World.attach_robot``: the world asks for it whenever it reads the pose."""
        with self._lock:
            self._advance(self.clock.now())
            self._publish()

    def _arrived(self, drive: _Drive, k: int, data: bytes) -> None:
        self._arrivals.append((self.clock.now(), drive, k, data))

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            now = self.clock.now()
            self._advance(now)
            n_late = self.options.adapter_tx_mailboxes - 1
            same_instant = [a for a in self._arrivals if now - a[0] <= SAME_INSTANT_S]
            late = {id(a) for a in same_instant[-n_late:]} if n_late else set()
            arrived: dict[_Drive, dict[int, bytes]] = {d: {} for d in self.drives}
            overtaken: dict[_Drive, dict[int, bytes]] = {d: {} for d in self.drives}
            for a in self._arrivals:
                (overtaken if id(a) in late else arrived)[a[1]][a[2]] = a[3]
            self._arrivals.clear()
            for d in self.drives:
                d.on_sync(arrived[d], overtaken[d])

    def _listen_heartbeat(self, producer: int) -> None:
        if producer not in self._listening:
            self._listening.add(producer)
            self.network.subscribe(0x700 + producer, self._on_heartbeat)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            now = self.clock.now()
            self._advance(now)
            for d in self.drives:
                d.heartbeat_heard(can_id - 0x700, now)

    def _resubscribe(self, drive: _Drive, k: int, cob_value: int) -> None:
        old = drive._rx_cobs.pop(k, None)
        if old is not None:
            self.network.unsubscribe(old)
        if not cob_value & c4.PDO_INVALID:
            cob = cob_value & 0x7FF
            drive._rx_cobs[k] = cob
            self.network.subscribe(cob, lambda _id, data, _ts, d=drive, k=k: d.on_rpdo(k, data))

    def _publish(self) -> None:
        if self.world is not None:
            T = self.kin.forward(self.positions_counts() / self._cpr)
            self.world.set_true_pose(T)
            self.world.record_pose(self.clock.now(), T)

    # -- for tests -------------------------------------------------------------------------------------
    def positions_counts(self) -> np.ndarray:
        """True encoder positions (float counts), in ``drives`` order."""
        return np.array([d.position for d in self.drives])

    def drive(self, node_id: int) -> _Drive:
        """One drive by node id."""
        return self._by_id[node_id]

    def drive_state(self, node_id: int) -> str:
        """CiA 402 state of one drive (e.g. ``"OPERATION ENABLED"``)."""
        return self._by_id[node_id].state
