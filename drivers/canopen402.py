"""``canopen402`` robot: an arm of CiA 402 joint drives on any python-can interface.

CiA 301 (NMT, SDO, PDO, SYNC, heartbeat, EMCY) comes from the ``canopen`` library; the CiA 402 power state
machine is ours (canopen's p402 helper asserts on NMT in ``setup_pdos``, swallows refused operation modes
and does not confirm fault resets). Open: NMT pre-operational, SDO set-up (device type checked,
heartbeat producer 0x1017, mode 0x6060 confirmed by 0x6061, ramps, software limits 0x607D, PDO mapping),
NMT start, then shutdown -> switch on -> enable operation by RPDO, each step confirmed by the statusword
in the TPDO. Each control cycle: joint velocities from the commanded twist (damped least squares on the
DH Jacobian, joint limits enforced) -> RPDO (controlword 0x6040, target velocity 0x60FF) -> SYNC ->
TPDO (statusword 0x6041, position actual 0x6064). Heartbeat loss, EMCY, a drive leaving "operation
enabled", a bus error or an exception in a driver call latch a fault: every drive gets zero velocity
and quick stop at once. Close: zero velocity, shutdown, NMT stop, bus shut down.

One code path for hardware and CI: a thread runs the cycle at ``control_rate_hz`` of the run's clock
(``Clock.every``: wall time on hardware; in lockstep with a simulated clock, which waits for each cycle), and the
public calls only read what the cycle measured or hand it the next command (``stop`` sends zero velocity at
once). The driver knows nothing of simulators: simulated drives (``usrobot.sim.can_drives``) are other nodes on
the bus, started by the simulated world.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from pydantic import BaseModel, ConfigDict, Field, model_validator

from usrobot import cia402 as c4
from usrobot import kinematics as km
from usrobot.cia402 import (
    DISABLE_VOLTAGE,
    ENABLE_OPERATION,
    FAULT,
    FAULT_REACTION_ACTIVE,
    OPERATION_ENABLED,
    QUICK_STOP,
    SHUTDOWN,
    decode_statusword,
    next_controlword,
)
from usrobot.interfaces import (
    DriverContext,
    DriverError,
    DriverOptions,
    Robot,
    RobotFault,
    TwistFrame,
    checked_twist,
)
from usrobot.spatial import PoseModel

log = logging.getLogger(__name__)

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
_INT32 = (-(2**31), 2**31 - 1)

# -- options ---------------------------------------------------------------------------------------------
class JointOptions(BaseModel):
    """One joint drive: node id, encoder and gear, direction, position and speed limits.

    Joint angle ``q = direction * counts / (counts_per_rev * gear_ratio)`` turns; a zero offset goes into
    the DH ``theta_offset_deg``. ``velocity_factor`` = 0x60FF units per count/s (1 when the drive takes
    counts/s; e.g. ``60 / counts_per_rev`` for a drive taking motor rpm).
    """

    model_config = _STRICT

    node_id: int = Field(ge=1, le=127)
    counts_per_rev: float = Field(gt=0)
    gear_ratio: float = Field(default=1.0, gt=0)
    direction: Literal[1, -1] = 1
    min_position_deg: float
    max_position_deg: float
    max_velocity_deg_s: float = Field(gt=0)
    velocity_factor: float = Field(default=1.0, gt=0)

    @model_validator(mode="after")
    def _range(self) -> JointOptions:
        if self.min_position_deg >= self.max_position_deg:
            raise ValueError("min_position_deg must be below max_position_deg")
        return self


class DHOptions(BaseModel):
    """One row of a standard DH table."""

    model_config = _STRICT

    a_m: float
    d_m: float
    alpha_deg: float
    theta_offset_deg: float = 0.0


class CANopen402Options(DriverOptions):
    """Options of the ``canopen402`` robot driver."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    interface: str = "socketcan"
    channel: str | int = "can0"
    bitrate: int = Field(default=1_000_000, gt=0)
    control_rate_hz: float = Field(default=250.0, gt=0, le=2000)
    mode: Literal[3, 9] = 9
    heartbeat_period_ms: int = Field(default=50, ge=1, le=65535)
    heartbeat_timeout_s: float = Field(default=0.25, gt=0)
    sdo_timeout_s: float = Field(default=0.3, gt=0)
    state_timeout_s: float = Field(default=1.0, gt=0)
    pdo_timeout_s: float = Field(default=0.1, gt=0)
    command_timeout_s: float = Field(default=0.5, gt=0)
    profile_acceleration_deg_s2: float = Field(default=360.0, gt=0)
    quick_stop_deceleration_deg_s2: float = Field(default=720.0, gt=0)
    joints: list[JointOptions] = Field(min_length=1, max_length=16)
    dh: list[DHOptions] = Field(min_length=1, max_length=16)
    base_T_robot: PoseModel | None = None
    flange_T_ee: PoseModel | None = None
    damping: float = Field(default=0.05, ge=0)
    damping_threshold: float = Field(default=0.05, gt=0)
    eds_file: str | None = None

    @model_validator(mode="after")
    def _consistent(self) -> CANopen402Options:
        n = len(self.joints)
        if len(self.dh) != n:
            raise ValueError(f"dh has {len(self.dh)} rows but there are {n} joints")
        ids = [j.node_id for j in self.joints]
        if len(set(ids)) != n:
            raise ValueError(f"joint node ids must be distinct (got {ids})")
        if self.heartbeat_timeout_s <= 1.5e-3 * self.heartbeat_period_ms:
            raise ValueError("heartbeat_timeout_s must exceed 1.5 x heartbeat_period_ms")
        return self


class _ErrorFrames(can.Listener):
    """Reports CAN error frames (bus errors seen by the controller) to the driver."""

    def __init__(self, on_error: Callable[[str], None]) -> None:
        self._on_error = on_error

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error(f"canopen402: bus error frame (id 0x{msg.arbitration_id:X}, data {msg.data.hex()})")


# -- driver ----------------------------------------------------------------------------------------------
class CANopen402Robot(Robot):
    """A 6-DOF (or n-DOF) arm of CiA 402 velocity drives on CAN, Cartesian velocity in, DH pose out."""

    description = "arm of CiA 402 joint drives over CANopen (python-can bus, DH kinematics, DLS velocity)"
    Options = CANopen402Options

    def __init__(self, options: CANopen402Options, context: DriverContext) -> None:
        super().__init__(options, context)
        o = options
        self.clock = context.clock
        self.kin = km.ArmKinematics(
            [km.DHLink(r.a_m, r.d_m, np.deg2rad(r.alpha_deg), np.deg2rad(r.theta_offset_deg)) for r in o.dh],
            None if o.base_T_robot is None else o.base_T_robot.matrix(),
            None if o.flange_T_ee is None else o.flange_T_ee.matrix(),
        )
        js = o.joints
        self.node_ids = [j.node_id for j in js]
        self._cpr = np.array([km.counts_per_rad(j.counts_per_rev, j.gear_ratio, j.direction) for j in js])
        self._vel_factor = np.array([j.velocity_factor for j in js])
        self.limits = km.JointLimits(
            np.deg2rad([j.min_position_deg for j in js]),
            np.deg2rad([j.max_position_deg for j in js]),
            np.deg2rad([j.max_velocity_deg_s for j in js]),
        )
        self._period = 1.0 / o.control_rate_hz
        self.network: canopen.Network | None = None
        self._nodes: list[canopen.RemoteNode] = []
        self._rpdo: list[Any] = []
        n = len(js)
        self._counts = np.zeros(n)
        self._statusword = [0] * n
        self._last_cw = [0] * n
        self._tpdo_time = np.zeros(n)
        self._hb_time = np.zeros(n)
        self._hb_state = [0] * n
        self._awaiting: set[int] = set()
        self._tpdo_event = threading.Event()
        self._tpdo_lock = threading.Lock()
        self._tx_lock = threading.RLock()
        self._cycle_lock = threading.RLock()
        self._fault_lock = threading.Lock()
        self._fault: str | None = None
        self._seen: set[str] = set()
        self._drive_faults: set[int] = set()  #: drives whose FAULT state was logged
        self._armed = False
        self._cmd: tuple[np.ndarray, TwistFrame] = (np.zeros(6), "base")
        self._cmd_t = self.clock.now()
        self._samples = 0  #: completed TPDO sets (one per cycle that got every answer)
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        #: every fault seen, in order: (run clock s, message); the first one is ``fault()``
        self.fault_log: list[tuple[float, str]] = []
        #: run-clock times at which zero velocity went on the bus (``stop()``, and quick stops on faults)
        self.stop_times: list[float] = []
        #: last joint velocity command (rad/s), its speed-limit scale and the joints held at a limit
        self.last_command: km.JointVelocityCommand | None = None

    # -- lifecycle -------------------------------------------------------------------------------------
    @property
    def control_period_s(self) -> float:
        return self._period

    def _open(self) -> None:
        o = self.options
        self._fault = None
        self._seen.clear()
        self._drive_faults.clear()
        try:
            self._connect()
            for i, node in enumerate(self._nodes):
                self._configure(i, node)
            self._start_nodes()
            self._enable()
        except Exception as exc:
            self._teardown()
            if isinstance(exc, DriverError):
                raise
            raise DriverError(f"canopen402 on {o.interface}:{o.channel}: {type(exc).__name__}: {exc}") from exc
        self._armed = True
        for i, node in enumerate(self._nodes):  # an EMCY that came while opening and was not reset since
            if node.emcy.active:
                self._on_emcy(i, node.emcy.active[-1])
        self._cmd = (np.zeros(6), "base")
        self._cmd_t = self.clock.now()
        self._stop_thread.clear()
        self._thread = threading.Thread(target=self._run, name="canopen402-cycle", daemon=True)
        self._thread.start()

    def _connect(self) -> None:
        o = self.options
        kwargs: dict[str, Any] = {"interface": o.interface, "channel": o.channel}
        if o.interface != "virtual":
            kwargs["bitrate"] = o.bitrate
        try:
            bus = can.Bus(**kwargs)
        except Exception as exc:
            raise DriverError(f"canopen402: cannot open CAN interface {o.interface}:{o.channel}: {exc}") from exc
        net = canopen.Network(bus)
        net.NOTIFIER_CYCLE = 0.05  # quick close: the notifier thread polls the bus at this period
        net.listeners.append(_ErrorFrames(self._on_error_frame))
        net.connect()
        self.network = net
        od_source = None
        if o.eds_file is not None:
            od_source = str(Path(self.context.config_dir) / o.eds_file)
        for i, nid in enumerate(self.node_ids):
            node = canopen.RemoteNode(nid, od_source or c4.object_dictionary(nid))
            node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
            net.add_node(node)
            node.nmt.add_heartbeat_callback(lambda state, i=i: self._on_heartbeat(i, state))
            node.emcy.add_callback(lambda e, i=i: self._on_emcy(i, e))
            self._nodes.append(node)

    def _configure(self, i: int, node: canopen.RemoteNode) -> None:
        """SDO set-up of one drive in pre-operational: identity, heartbeat, mode, ramps, limits, PDOs."""
        o = self.options
        nid = node.id
        node.nmt.state = "PRE-OPERATIONAL"
        device_type = self._sdo_read(node, 0x1000)
        if device_type & 0xFFFF != 402:
            raise DriverError(f"canopen402: node {nid} is not a CiA 402 drive (device type 0x{device_type:08X})")
        self._sdo_write(node, 0x1017, o.heartbeat_period_ms)
        self._sdo_write(node, 0x60FF, 0)
        self._sdo_write(node, 0x6060, o.mode)
        deadline = time.monotonic() + o.state_timeout_s
        while (shown := self._sdo_read(node, 0x6061)) != o.mode:
            if time.monotonic() > deadline:
                raise DriverError(
                    f"canopen402: node {nid} did not take mode of operation {o.mode} (0x6061 shows {shown})"
                )
            time.sleep(0.005)
        cpr = abs(self._cpr[i])
        acc = int(min(np.deg2rad(o.profile_acceleration_deg_s2) * cpr, 2**32 - 1))
        if o.mode == 3:
            self._sdo_write(node, 0x6083, acc)
            self._sdo_write(node, 0x6084, acc)
        self._sdo_write(node, 0x6085, int(min(np.deg2rad(o.quick_stop_deceleration_deg_s2) * cpr, 2**32 - 1)))
        if o.mode == 9:
            self._interpolation_period(node)
        lo, hi = sorted((self.limits.min_rad[i] * self._cpr[i], self.limits.max_rad[i] * self._cpr[i]))
        # software position limits: optional in CiA 402 (the driver's own limits remain without them)
        self._sdo_write(node, 0x607D, int(np.clip(np.floor(lo), *_INT32)), 1, optional=True)
        self._sdo_write(node, 0x607D, int(np.clip(np.ceil(hi), *_INT32)), 2, optional=True)
        self._map_pdos(i, node)
        self._counts[i] = self._sdo_read(node, 0x6064)
        self._statusword[i] = self._sdo_read(node, 0x6041)
        if not self._statusword[i] & c4.SW_REMOTE:
            raise DriverError(f"canopen402: node {nid} is in local mode (statusword bit 9 'remote' clear)")

    def _interpolation_period(self, node: canopen.RemoteNode) -> None:
        """0x60C2 = the SYNC period (value x 10^index s), for cyclic synchronous velocity."""
        for index in (-3, -4, -5):
            value = self._period * 10.0 ** (-index)
            if abs(value - round(value)) < 1e-6 and round(value) <= 255:
                self._sdo_write(node, 0x60C2, round(value), 1, optional=True)
                self._sdo_write(node, 0x60C2, index, 2, optional=True)
                return
        log.warning("canopen402: node %d: control period %.6f s does not fit 0x60C2", node.id, self._period)

    def _map_pdos(self, i: int, node: canopen.RemoteNode) -> None:
        """RPDO1 = controlword + target velocity, TPDO1 = statusword + position actual, both synchronous
        (type 1); PDOs 2-4 disabled. Written by SDO (canopen ``PdoMap.save``) in pre-operational."""
        nid = node.id
        for pdo, objects, cob in ((node.rpdo, (0x6040, 0x60FF), 0x200), (node.tpdo, (0x6041, 0x6064), 0x180)):
            for k in (1, 2, 3, 4):
                m = pdo[k]
                m.clear()
                m.cob_id = m.predefined_cob_id
                m.enabled = k == 1
                m.trans_type = 1 if k == 1 else None
                if k == 1:
                    m.cob_id = cob + nid
                    for obj in objects:
                        m.add_variable(obj)
                m.save()
        node.tpdo[1].add_callback(lambda m, i=i: self._on_tpdo(i, m))
        self._rpdo.append(node.rpdo[1])

    def _start_nodes(self) -> None:
        """NMT start, confirmed by a heartbeat reporting OPERATIONAL from every node."""
        o = self.options
        self._hb_state = [0] * len(self._nodes)
        for node in self._nodes:
            node.nmt.state = "OPERATIONAL"
        deadline = time.monotonic() + o.state_timeout_s + o.heartbeat_timeout_s
        while any(s != 5 for s in self._hb_state):
            if time.monotonic() > deadline:
                bad = [self.node_ids[i] for i, s in enumerate(self._hb_state) if s != 5]
                raise DriverError(f"canopen402: node(s) {bad}: no heartbeat reporting OPERATIONAL after NMT start")
            time.sleep(0.002)

    def _enable(self) -> None:
        """Shutdown -> switch on -> enable operation (fault reset first where needed), over RPDO + SYNC,
        each step confirmed by the TPDO statusword; a drive that does not progress in time is an error."""
        o = self.options
        n = len(self._nodes)
        progress = [time.monotonic()] * n
        states = [decode_statusword(sw) for sw in self._statusword]
        while True:
            cws = [next_controlword(s, last) for s, last in zip(states, self._last_cw, strict=True)]
            if all(cw is None for cw in cws):
                return
            cmds = [(ENABLE_OPERATION if cw is None else cw, 0) for cw in cws]
            if not self._exchange(cmds, o.pdo_timeout_s, allow_faulted=True):
                missing = sorted(self.node_ids[i] for i in self._awaiting)
                raise DriverError(f"canopen402: no TPDO from node(s) {missing} after SYNC while enabling")
            now = time.monotonic()
            for i, sw in enumerate(self._statusword):
                new = decode_statusword(sw)
                if new != states[i]:
                    progress[i] = now
                    states[i] = new
                elif new != OPERATION_ENABLED and now - progress[i] > o.state_timeout_s:
                    what = f"fault reset not confirmed (error code 0x{self._error_code(i):04X})"
                    if new != FAULT:
                        what = f"no progress after controlword 0x{self._last_cw[i]:02X}"
                    raise DriverError(
                        f"canopen402: node {self.node_ids[i]} stuck in {new} (statusword 0x{sw:04X}): {what}"
                    )
            time.sleep(min(self._period, 0.002))

    def _close(self) -> None:
        self._cmd = (np.zeros(6), "base")
        try:
            if self._fault is None:
                self._wait_standstill()
        except Exception as exc:
            log.warning("canopen402: close: waiting for standstill failed: %s", exc)
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._armed = False
        n = len(self._nodes)
        try:
            deadline = time.monotonic() + self.options.state_timeout_s
            while time.monotonic() < deadline:
                if not self._exchange([(SHUTDOWN, 0)] * n, self.options.pdo_timeout_s, allow_faulted=True):
                    break
                if all(decode_statusword(sw) != OPERATION_ENABLED for sw in self._statusword):
                    break
        except Exception as exc:
            log.warning("canopen402: close: disabling the drives failed: %s", exc)
        self._hb_state = [0] * len(self._nodes)
        for node in self._nodes:
            try:
                node.nmt.state = "STOPPED"
            except Exception as exc:
                log.warning("canopen402: close: NMT stop of node %d failed: %s", node.id, exc)
        deadline = time.monotonic() + self.options.heartbeat_timeout_s
        while any(s != 4 for s in self._hb_state) and time.monotonic() < deadline:
            time.sleep(0.002)  # confirmation: a heartbeat reporting STOPPED from each node
        if any(s != 4 for s in self._hb_state):
            log.warning("canopen402: close: not every node confirmed NMT STOPPED by heartbeat")
        self._teardown()

    def _wait_standstill(self) -> None:
        """Zero velocity (the cycle goes on) until two position samples agree or ``state_timeout_s`` of the
        run's clock passed; each wait is one control period of the run's clock."""
        t_end = self.clock.now() + self.options.state_timeout_s
        before, seen = None, self._samples
        while self.clock.now() < t_end and self._fault is None:
            self.clock.sleep(self._period)
            if self._samples == seen:
                continue
            seen = self._samples
            now = self.joint_positions()
            if before is not None and np.array_equal(now, before):
                return
            before = now

    def _teardown(self) -> None:
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception as exc:
                log.warning("canopen402: closing the bus failed: %s", exc)
            self.network = None
        self._nodes = []
        self._rpdo = []

    # -- SDO helpers -----------------------------------------------------------------------------------
    def _sdo_read(self, node: canopen.RemoteNode, index: int, subindex: int | None = None) -> int:
        where = f"0x{index:04X}" + ("" if subindex is None else f":{subindex}")
        try:
            var = node.sdo[index] if subindex is None else node.sdo[index][subindex]
            return int(var.raw)
        except SdoCommunicationError as exc:
            raise DriverError(f"canopen402: node {node.id}: no SDO answer reading {where}: {exc}") from exc
        except SdoAbortedError as exc:
            raise DriverError(f"canopen402: node {node.id} refused reading {where}: {exc}") from exc

    def _sdo_write(
        self, node: canopen.RemoteNode, index: int, value: int, subindex: int | None = None, optional: bool = False
    ) -> None:
        """SDO download; a refusal of an ``optional`` object (one a CiA 402 drive may lack) is only logged."""
        where = f"0x{index:04X}" + ("" if subindex is None else f":{subindex}")
        try:
            var = node.sdo[index] if subindex is None else node.sdo[index][subindex]
            var.raw = value
        except SdoCommunicationError as exc:
            raise DriverError(f"canopen402: node {node.id}: no SDO answer writing {where}: {exc}") from exc
        except SdoAbortedError as exc:
            if optional:
                log.warning(
                    "canopen402: node %d refused writing %s = %d (optional, skipped): %s", node.id, where, value, exc
                )
                return
            raise DriverError(f"canopen402: node {node.id} refused writing {where} = {value}: {exc}") from exc

    def _error_code(self, i: int) -> int:
        try:
            return self._sdo_read(self._nodes[i], 0x603F)
        except Exception:
            return 0

    # -- bus callbacks (notifier thread: never wait for the bus here) -----------------------------------
    def _on_tpdo(self, i: int, m: Any) -> None:
        sw = int(m[0x6041].raw)
        counts = int(m[0x6064].raw)
        with self._tpdo_lock:
            self._statusword[i] = sw
            self._counts[i] = counts
            self._tpdo_time[i] = time.monotonic()
            self._awaiting.discard(i)
            if not self._awaiting:
                self._tpdo_event.set()

    def _on_heartbeat(self, i: int, state: int) -> None:
        self._hb_time[i] = time.monotonic()
        self._hb_state[i] = state
        if self._armed and state != 5:
            name = canopen.nmt.NMT_STATES.get(state, f"0x{state:02X}")
            self._set_fault(
                f"canopen402: node {self.node_ids[i]} left NMT OPERATIONAL (heartbeat reports {name})", from_bus=True
            )

    def _on_error_frame(self, msg: str) -> None:
        if self._armed:
            self._set_fault(msg, from_bus=True)

    def _on_emcy(self, i: int, e: canopen.emcy.EmcyError) -> None:
        if self._armed and e.code & 0xFF00:
            self._set_fault(
                f"canopen402: node {self.node_ids[i]}: EMCY 0x{e.code:04X} ({e.get_desc()}), "
                f"error register 0x{e.register:02X}",
                from_bus=True,
            )

    # -- faults ----------------------------------------------------------------------------------------
    def _set_fault(self, msg: str, from_bus: bool = False) -> None:
        """Latch a fault (the first message is kept) and command zero velocity + quick stop at once.

        From a bus callback (``from_bus``) the halt is sent without waiting for the drives' answers; the cycle
        repeats it every period from then on."""
        with self._fault_lock:
            if msg not in self._seen:  # a condition that persists is logged once
                self._seen.add(msg)
                self.fault_log.append((self.clock.now(), msg))
            first = self._fault is None
            if first:
                self._fault = msg
        if first:
            log.error("%s", msg)
            self.stop_times.append(self.clock.now())
            self._halt(wait=not from_bus)

    def _halt(self, wait: bool) -> None:
        """Zero target velocity and quick stop to every drive, then SYNC (and, with ``wait``, up to one period
        for the TPDOs); never raises."""
        try:
            if wait:
                with self._cycle_lock:
                    self._exchange([(QUICK_STOP, 0)] * len(self._rpdo), self._halt_wait_s(), allow_faulted=True)
                return
            with self._tx_lock:
                for m in self._rpdo:
                    m[0x6040].raw = QUICK_STOP
                    m[0x60FF].raw = 0
                    m.transmit()
                if self.network is not None:
                    self.network.sync.transmit()
        except Exception as exc:
            log.warning("canopen402: sending quick stop failed: %s", exc)

    def _halt_wait_s(self) -> float:
        return min(self._period, self.options.pdo_timeout_s)

    def _check_links(self) -> None:
        """Heartbeat ages (wall time: bus traffic is real even on a simulated clock)."""
        if not self._armed:
            return
        timeout = self.options.heartbeat_timeout_s
        for i in np.flatnonzero(time.monotonic() - self._hb_time > timeout):
            self._set_fault(f"canopen402: node {self.node_ids[i]}: heartbeat lost (none within {timeout} s)")

    def _check_states(self) -> None:
        """A drive fault is always logged (once, with 0x603F); any other state than OPERATION ENABLED is a fault
        when it is the first."""
        for i, sw in enumerate(self._statusword):
            state = decode_statusword(sw)
            nid = self.node_ids[i]
            if state in (FAULT, FAULT_REACTION_ACTIVE):
                if i not in self._drive_faults:
                    self._drive_faults.add(i)
                    code = self._error_code(i)
                    self._set_fault(
                        f"canopen402: node {nid}: drive fault (statusword 0x{sw:04X}, error code 0x{code:04X})"
                    )
            else:
                self._drive_faults.discard(i)
                if state != OPERATION_ENABLED and self._fault is None:
                    self._set_fault(f"canopen402: node {nid} left OPERATION ENABLED: {state} (statusword 0x{sw:04X})")

    def fault(self) -> str | None:
        self._check_links()
        return self._fault

    def reset_faults(self) -> None:
        """Explicit recovery: fault reset and re-enable every drive (confirmed), then clear the latch."""
        if not self.is_open:
            raise DriverError("canopen402: not open")
        with self._cycle_lock:
            self._armed = False
            self._cmd = (np.zeros(6), "base")
            try:
                self._exchange([(DISABLE_VOLTAGE, 0)] * len(self._nodes), self.options.pdo_timeout_s, True)
                self._enable()
            except Exception:
                self._halt(wait=True)  # drives already re-enabled must not stay so while another is faulted
                raise
            finally:
                self._armed = True
            with self._fault_lock:
                self._fault = None
                self._seen.clear()
                self._drive_faults.clear()

    # -- control cycle ---------------------------------------------------------------------------------
    def _exchange(self, cmds: list[tuple[int, int]], wait_s: float, allow_faulted: bool = False) -> bool:
        """RPDO (controlword, target velocity) to every drive, SYNC, then wait for every TPDO."""
        with self._tpdo_lock:
            self._awaiting = set(range(len(self._nodes)))
            self._tpdo_event.clear()
        try:
            with self._tx_lock:
                if self._fault is not None and not allow_faulted:
                    return False
                for m, (cw, vel) in zip(self._rpdo, cmds, strict=True):
                    m[0x6040].raw = cw
                    m[0x60FF].raw = vel
                    m.transmit()
                assert self.network is not None
                self.network.sync.transmit()
                self._last_cw = [cw for cw, _ in cmds]
        except can.CanError as exc:
            self._set_fault(f"canopen402: bus error: {type(exc).__name__}: {exc}")
            return False
        return self._tpdo_event.wait(wait_s)

    def _joint_counts_per_s(self, q: np.ndarray) -> np.ndarray:
        twist, frame = self._cmd
        if self.clock.now() - self._cmd_t > self.options.command_timeout_s:
            twist = np.zeros(6)  # watchdog: the loop stopped commanding
        if not np.any(twist):
            self.last_command = km.JointVelocityCommand(np.zeros(len(q)), 1.0, np.zeros(len(q), bool))
            return np.zeros(len(q), dtype=np.int64)
        o = self.options
        # look two periods ahead for the joint limits: this command acts from the next SYNC on, for a period
        cmd = km.twist_to_joint_velocities(
            self.kin, q, twist, frame, self.limits, 2 * self._period, o.damping, o.damping_threshold
        )
        self.last_command = cmd
        counts = np.rint(cmd.qd_rad_s * self._cpr * self._vel_factor)
        return np.clip(counts, *_INT32).astype(np.int64)

    def _cycle(self) -> None:
        """One control cycle: held twist -> joint velocities -> RPDO + SYNC -> TPDO -> checks; faulted: the
        quick stop again."""
        with self._cycle_lock:
            self._check_links()
            if self._fault is not None:
                self._halt(wait=True)
                self._check_states()
                return
            vel = self._joint_counts_per_s(self.joint_positions())
            self._transfer([(ENABLE_OPERATION, int(v)) for v in vel])

    def _transfer(self, cmds: list[tuple[int, int]]) -> None:
        """Exchange + the checks of the answer: TPDO ages, drive states."""
        if self._exchange(cmds, self.options.pdo_timeout_s):
            self._samples += 1
        elif self._fault is None:
            late = time.monotonic() - self._tpdo_time > self.options.pdo_timeout_s
            if late.any():
                nodes = [self.node_ids[i] for i in np.flatnonzero(late)]
                self._set_fault(f"canopen402: node(s) {nodes}: no TPDO within {self.options.pdo_timeout_s} s of SYNC")
        self._check_states()

    def _run(self) -> None:
        """The cycle thread: one cycle per control period of the run's clock."""
        for _ in self.clock.every(self._period, self._stop_thread):
            try:
                self._cycle()
            except Exception as exc:
                self._set_fault(f"canopen402: control cycle failed: {type(exc).__name__}: {exc}")

    def _guarded(self, call: str, fn: Callable[[], Any]) -> Any:
        """Run a public call; an unexpected exception latches a fault (quick stop) before propagating."""
        try:
            self.check()
            return fn()
        except RobotFault:
            raise
        except Exception as exc:
            self._set_fault(f"canopen402: {type(exc).__name__} in {call}(): {exc}")
            raise

    # -- Robot API -------------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Joint angles (rad) from the latest position actual values."""
        with self._tpdo_lock:
            return self._counts / self._cpr

    def pose(self) -> np.ndarray:
        if not self.is_open:
            raise RobotFault("canopen402: not open")
        return self._guarded("pose", lambda: self.kin.forward(self.joint_positions()))

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        tw = checked_twist(twist, frame)
        if not self.is_open:
            raise RobotFault("canopen402: not open")

        def _send() -> None:
            self._cmd = (tw.copy(), frame)
            self._cmd_t = self.clock.now()

        self._guarded("send_velocity", _send)

    def stop(self) -> None:
        """Zero velocity now (quick stop again when faulted), not waiting for the next cycle; never raises."""
        try:
            self._cmd = (np.zeros(6), "base")
            self._cmd_t = self.clock.now()
            if not self.is_open:
                return
            self.stop_times.append(self.clock.now())
            if self._fault is not None:
                self._halt(wait=True)
                return
            with self._cycle_lock:
                self._transfer([(ENABLE_OPERATION, 0)] * len(self._nodes))
        except Exception as exc:
            log.warning("canopen402: stop: %s", exc)
