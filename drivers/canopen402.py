"""``canopen402`` robot: an arm of CiA 402 joint drives on any python-can interface.

CiA 301 (NMT, SDO, PDO, SYNC, heartbeat, EMCY) comes from the ``canopen`` library; the CiA 402 power state machine
is ours (canopen's p402 helper asserts on NMT in ``setup_pdos``, swallows refused operation modes and does not
confirm fault resets). Open: NMT pre-operational, SDO set-up (device type checked, heartbeat producer 0x1017, mode
0x6060 confirmed by 0x6061, ramps, software limits 0x607D, PDO mapping; the drives at once, each in its own thread:
every drive has its own SDO channel), NMT start, then shutdown -> switch on -> enable operation by RPDO, each step
confirmed by the statusword in the TPDO. Each control cycle: joint velocities from the commanded twist (damped
least squares on the DH Jacobian, joint limits enforced) -> RPDO (controlword 0x6040, target velocity 0x60FF) ->
SYNC -> TPDO (statusword 0x6041, position actual 0x6064). Heartbeat loss, EMCY, a drive leaving "operation
enabled", a bus error or an exception in a driver call latch a fault: every drive gets zero velocity and quick stop
at once. Close: zero velocity, shutdown, NMT stop, bus shut down.

One code path for hardware and CI: a thread runs the cycle at ``control_rate_hz`` of the run's clock
(``Clock.every``: wall time on hardware; in lockstep with a simulated clock, which waits for each cycle), and the
public calls only read what the cycle measured or hand it the next command (``stop`` sends zero velocity at
once). Every wait for the drives' answers goes through the clock (``Clock.wait_for``): within its timeout of wall
time on hardware; on a simulated clock until the answer came or nothing is left in flight on the simulated bus.
The driver knows nothing of simulators: simulated drives (``usrobot.sim.can_drives``) are other nodes on the bus,
started by the simulated world.
"""

from __future__ import annotations

import functools
import logging
import queue
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

import can
import canopen
import numpy as np
from canopen import objectdictionary as odl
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
    Clock,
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
#: wall seconds the drives' set-up threads may take to start (they all start before any sends: see _configure_all)
SETUP_START_TIMEOUT_S = 5.0

# -- options ---------------------------------------------------------------------------------------------
class JointOptions(BaseModel):
    """One joint drive: node id, encoder and gear, direction, position and speed limits, velocity unit.

    Joint angle ``q = direction * counts / (counts_per_rev * gear_ratio)`` turns; a zero offset goes into
    the DH ``theta_offset_deg``. Target velocities (0x60FF) go out in ``velocity_unit`` x 10^``exponent``,
    ramps (0x6083-0x6085) in that unit per second; the drive's own 0x60A9 / 0x60AA must agree (checked at open).
    """

    model_config = _STRICT

    node_id: int = Field(ge=1, le=127)
    counts_per_rev: float = Field(gt=0)
    gear_ratio: float = Field(default=1.0, gt=0)
    direction: Literal[1, -1] = 1
    min_position_deg: float
    max_position_deg: float
    max_velocity_deg_s: float = Field(gt=0)
    velocity_unit: Literal["counts_per_s", "rpm", "rev_per_s"] = Field(
        default="counts_per_s", description="the unit of the drive's 0x60FF / 0x606C (motor side)"
    )
    velocity_unit_exponent: int = Field(default=0, ge=-6, le=6, description="10^n prefix, e.g. -3: 0.001 rpm")
    acceleration_unit_code: int | None = Field(
        default=None, ge=0, le=2**32 - 1,
        description="0x60AA the drive must report when usrobot cannot derive it (rpm/s has no common code)",
    )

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
    master_node_id: int = Field(default=127, ge=1, le=127, description="node id of the master's heartbeat")
    master_heartbeat_period_ms: int = Field(default=20, ge=1, le=1000, description="sent by the control cycle")
    master_heartbeat_timeout_ms: int = Field(
        default=100, ge=2, le=65535,
        description="consumer time written to each drive (0x1016): no master heartbeat this long -> quick stop "
        "(0x6007 = 3)",
    )
    quick_stop_option: int = Field(
        default=6, ge=1, le=8,
        description="0x605A: 1/2 slow-down/quick-stop ramp then disabled, 5/6 the same and stay powered at rest",
    )
    standstill_tolerance_counts: int = Field(
        default=8, ge=0, le=10**6, description="position jitter still counted as standstill (at close)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> CANopen402Options:
        ids = [j.node_id for j in self.joints]
        km.check_arm(self.dh, ids)
        if self.master_node_id in ids:
            raise ValueError(f"master_node_id {self.master_node_id} is also a joint's node id")
        if self.heartbeat_timeout_s <= 1.5e-3 * self.heartbeat_period_ms:
            raise ValueError("heartbeat_timeout_s must exceed 1.5 x heartbeat_period_ms")
        if self.master_heartbeat_timeout_ms <= 1.5 * self.master_heartbeat_period_ms:
            raise ValueError("master_heartbeat_timeout_ms must exceed 1.5 x master_heartbeat_period_ms")
        return self


class _Handled(can.Listener):
    """The last listener of the master's bus: counts each received frame as handled once dispatched.

    Counted once canopen has dispatched it, for a simulated clock (``Clock.hold_while``) to hold time while frames sent
    to the master are unhandled.

    Only an in-process interface can tell what it has received and not yet delivered: python-can's ``virtual``
    bus puts each frame in a ``queue.Queue``, whose unfinished tasks are then the frames in flight to the master
    (the simulated drives count theirs the same way). On any other interface nothing is ever pending, and on the
    wall clock ``hold_while`` is a no-op."""

    def __init__(self, bus: can.BusABC) -> None:
        q = getattr(bus, "queue", None)
        self._queue = q if isinstance(q, queue.Queue) else None

    def on_message_received(self, msg: can.Message) -> None:
        if self._queue is not None:
            self._queue.task_done()

    def pending(self) -> bool:
        """A frame was put in the bus's receive queue and not yet handled."""
        return self._queue is not None and self._queue.unfinished_tasks > 0


class _SdoClient(canopen.sdo.SdoClient):
    """canopen's SDO client, each answer awaited through the run's clock (``Clock.wait_for``).

    Within ``RESPONSE_TIMEOUT`` of wall time on hardware, as canopen itself waits; on a simulated clock until the
    simulated drive has answered or has nothing left to answer."""

    def __init__(self, rx_cobid: int, tx_cobid: int, od: Any, clock: Clock) -> None:
        super().__init__(rx_cobid, tx_cobid, od)
        self._clock = clock
        self._answered = threading.Event()

    def on_response(self, can_id: int, data: bytearray, timestamp: float) -> None:
        super().on_response(can_id, data, timestamp)
        self._answered.set()

    def read_response(self) -> bytes:
        self._answered.clear()
        if self.responses.empty() and not self._clock.wait_for(self._answered, self.RESPONSE_TIMEOUT):
            raise SdoCommunicationError("No SDO response received")
        return super().read_response()  # the answer is there: canopen decodes it (aborts included)


class _RemoteNode(canopen.RemoteNode):
    """canopen's remote node with the SDO client above."""

    def __init__(self, node_id: int, od: Any, clock: Clock) -> None:
        self._clock = clock  # before canopen's __init__, which adds the default SDO channel
        super().__init__(node_id, od)

    def add_sdo(self, rx_cobid: int, tx_cobid: int) -> _SdoClient:
        client = _SdoClient(rx_cobid, tx_cobid, self.object_dictionary, self._clock)
        self.sdo_channels.append(client)
        if self.has_network():
            self.network.subscribe(client.tx_cobid, client.on_response)
        return client


def _eds_dictionary(path: str, node_id: int) -> canopen.ObjectDictionary | str:
    """The object dictionary of node ``node_id`` from an EDS file, parsed once per version of the file.

    A version is the file's modification time and size, with the node id. Where the file cannot be read, the path itself
    (canopen then says why)."""
    try:
        st = Path(path).stat()
    except OSError:
        return path
    return _parsed_eds(path, st.st_mtime_ns, st.st_size, node_id)


@functools.lru_cache(maxsize=64)
def _parsed_eds(path: str, mtime_ns: int, size: int, node_id: int) -> canopen.ObjectDictionary:
    """canopen's import of an EDS for one node id (read-only afterwards, as ``c4.shared_object_dictionary``)."""
    return canopen.import_od(path, node_id)


def _od_variable(node: canopen.RemoteNode, index: int, subindex: int | None) -> odl.ODVariable:
    """The dictionary's entry of ``index`` (``subindex`` of a record or array), for raw SDO access.

    What ``node.sdo[index][subindex]`` reads and writes through (``Variable.raw``: ``decode_raw`` of the upload,
    download of ``encode_raw``), without the SDO variable objects canopen builds on each access. KeyError where the
    dictionary lacks it."""
    obj = node.object_dictionary[index]
    return obj if subindex is None else obj[subindex]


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
    #: position samples (one per cycle) over which the joints must stay within the standstill tolerance
    STANDSTILL_SAMPLES = 5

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
        #: drive velocity units per encoder count/s, per joint (ramps: the same per second)
        self._units = np.array(
            [c4.velocity_units_per_count_s(j.velocity_unit, j.velocity_unit_exponent, j.counts_per_rev) for j in js]
        )
        self.limits = km.JointLimits(
            np.deg2rad([j.min_position_deg for j in js]),
            np.deg2rad([j.max_position_deg for j in js]),
            np.deg2rad([j.max_velocity_deg_s for j in js]),
        )
        self._period = 1.0 / o.control_rate_hz
        self.network: canopen.Network | None = None
        self._nodes: list[canopen.RemoteNode] = []
        self._rpdo_cob: list[int] = []  #: RPDO1 COB-ID of each drive
        n = len(js)
        self._counts = np.zeros(n)
        self._statusword = [0] * n
        self._last_cw = [0] * n
        self._hb_time = [0.0] * n  #: run-clock time of each node's last heartbeat
        self._hb_state = [0] * n
        self._hb_expect = c4.NMT_OPERATIONAL  #: the NMT state every node's heartbeat should confirm
        self._hb_event = threading.Event()  #: set when every node's heartbeat reported it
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
        self._next_heartbeat_t = -np.inf
        self._history: deque[np.ndarray] = deque(maxlen=self.STANDSTILL_SAMPLES)
        self._release_rx_hold: Callable[[], None] = lambda: None
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self._cycling = threading.Event()  #: set once the cycle thread has done its first cycle
        #: every fault seen, in order: (run clock s, message); the first one is ``fault()``
        self.fault_log: list[tuple[float, str]] = []
        #: warnings the drives reported (EMCY without the generic error bit): (run clock s, message)
        self.warnings: list[tuple[float, str]] = []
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
        self._history.clear()
        self._next_heartbeat_t = -np.inf
        try:
            self._connect()
            self._configure_all()
            self._start_nodes()
            self._enable()
        except Exception as exc:
            self._teardown()
            if isinstance(exc, DriverError):
                raise
            raise DriverError(f"canopen402 on {o.interface}:{o.channel}: {type(exc).__name__}: {exc}") from exc
        self._armed = True
        for i, node in enumerate(self._nodes):  # an error EMCY that came while opening and was not reset since
            for e in [e for e in node.emcy.active if c4.emcy_is_error(e.code, e.register)][-1:]:
                self._on_emcy(i, e)
        self._cmd = (np.zeros(6), "base")
        self._cmd_t = self.clock.now()
        self._stop_thread.clear()
        self._cycling.clear()
        self._thread = threading.Thread(target=self._run, name="canopen402-cycle", daemon=True)
        self._thread.start()
        if not self._cycling.wait(max(1.0, 10 * self.options.pdo_timeout_s)):  # its first cycle, at open time
            log.warning("canopen402: the control cycle did not start in time")

    def _connect(self) -> None:
        o = self.options
        kwargs: dict[str, Any] = {"interface": o.interface, "channel": o.channel}
        if o.interface != "virtual":
            kwargs["bitrate"] = o.bitrate
        try:
            bus = can.Bus(**kwargs)
        except Exception as exc:
            raise DriverError(f"canopen402: cannot open CAN interface {o.interface}:{o.channel}: {exc}") from exc
        net = c4.FrameNetwork(bus)
        net.NOTIFIER_CYCLE = 0.01  # quick close: the notifier thread polls the bus at this period
        handled = _Handled(bus)
        net.listeners += [_ErrorFrames(self._on_error_frame), handled]  # before connect: the notifier copies them
        net.connect()
        self._release_rx_hold = self.clock.hold_while(handled.pending)
        self.network = net
        eds = None if o.eds_file is None else str(Path(self.context.config_dir) / o.eds_file)
        for i, nid in enumerate(self.node_ids):
            node = _RemoteNode(nid, c4.shared_object_dictionary(nid) if eds is None else _eds_dictionary(eds, nid),
                               self.clock)  # fmt: skip
            node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
            net.add_node(node)
            node.nmt.add_heartbeat_callback(lambda state, i=i: self._on_heartbeat(i, state))
            node.emcy.add_callback(lambda e, i=i: self._on_emcy(i, e))
            self._nodes.append(node)

    def _configure_all(self) -> None:
        """Set every drive up at once, one thread each; an error is the first drive's in node order.

        The ~40 SDO transfers of a drive wait for its answers one after the other, the drives do not wait for each other
        (each has its own SDO channel). The threads start together (a barrier): on a loaded machine the first one could
        otherwise do its whole set-up before the next one is even created. The error is raised once every drive's set-up
        has ended."""
        start = threading.Barrier(len(self._nodes))

        def configure(i: int, node: canopen.RemoteNode) -> int:
            try:
                start.wait(SETUP_START_TIMEOUT_S)
            except threading.BrokenBarrierError:
                msg = f"canopen402: the set-up threads did not start in {SETUP_START_TIMEOUT_S} s"
                raise DriverError(msg) from None
            return self._configure(i, node)

        with ThreadPoolExecutor(len(self._nodes), thread_name_prefix="canopen402-configure") as pool:
            self._rpdo_cob = list(pool.map(configure, range(len(self._nodes)), self._nodes))

    def _configure(self, i: int, node: canopen.RemoteNode) -> int:
        """SDO set-up of one drive in pre-operational; returns its RPDO1 COB-ID.

        Identity, units, heartbeats and what the drive does without its master, quick stop, mode, ramps, limits,
        PDOs."""
        o = self.options
        nid = node.id
        node.nmt.state = "PRE-OPERATIONAL"
        device_type = self._sdo_read(node, c4.DEVICE_TYPE)
        if device_type & 0xFFFF != c4.DEVICE_PROFILE_402:
            raise DriverError(f"canopen402: node {nid} is not a CiA 402 drive (device type 0x{device_type:08X})")
        self._check_units(i, node)
        self._sdo_write(node, c4.PRODUCER_HEARTBEAT_TIME, o.heartbeat_period_ms)
        # the drive watches the master's heartbeat and quick-stops without it (process died or hangs, adapter
        # unplugged, bus-off): CiA 301 starts the watch with the first heartbeat, which the cycle sends
        entry = c4.heartbeat_consumer_entry(o.master_node_id, o.master_heartbeat_timeout_ms)
        self._sdo_write(node, c4.CONSUMER_HEARTBEAT_TIME, entry, 1)
        self._sdo_write(node, c4.ABORT_CONNECTION_OPTION, c4.ABORT_QUICK_STOP)
        self._sdo_write(node, c4.QUICK_STOP_OPTION, o.quick_stop_option)
        self._sdo_write(node, c4.TARGET_VELOCITY, 0)
        self._sdo_write(node, c4.MODES_OF_OPERATION, o.mode)
        deadline = time.monotonic() + o.state_timeout_s
        while (shown := self._sdo_read(node, c4.MODES_OF_OPERATION_DISPLAY)) != o.mode:
            if time.monotonic() > deadline:
                raise DriverError(
                    f"canopen402: node {nid} did not take mode of operation {o.mode} (0x6061 shows {shown})"
                )
            time.sleep(0.005)
        per_rad_s2 = abs(self._cpr[i]) * self._units[i]  # drive units/s per rad/s^2 of the joint
        acc = int(min(np.deg2rad(o.profile_acceleration_deg_s2) * per_rad_s2, 2**32 - 1))
        if o.mode == c4.PROFILE_VELOCITY:
            self._sdo_write(node, c4.PROFILE_ACCELERATION, acc)
            self._sdo_write(node, c4.PROFILE_DECELERATION, acc)
        qs = int(min(np.deg2rad(o.quick_stop_deceleration_deg_s2) * per_rad_s2, 2**32 - 1))
        self._sdo_write(node, c4.QUICK_STOP_DECELERATION, qs)
        if o.mode == c4.CYCLIC_SYNCHRONOUS_VELOCITY:
            self._interpolation_period(node)
        lo, hi = sorted((self.limits.min_rad[i] * self._cpr[i], self.limits.max_rad[i] * self._cpr[i]))
        # software position limits: optional in CiA 402 (the driver's own limits remain without them)
        self._sdo_write(node, c4.SOFTWARE_POSITION_LIMIT, int(np.clip(np.floor(lo), *_INT32)), 1, optional=True)
        self._sdo_write(node, c4.SOFTWARE_POSITION_LIMIT, int(np.clip(np.ceil(hi), *_INT32)), 2, optional=True)
        cob = self._map_pdos(i, node)
        self._counts[i] = self._sdo_read(node, c4.POSITION_ACTUAL)
        self._statusword[i] = self._sdo_read(node, c4.STATUSWORD)
        if not self._statusword[i] & c4.SW_REMOTE:
            raise DriverError(f"canopen402: node {nid} is in local mode (statusword bit 9 'remote' clear)")
        return cob

    def _check_units(self, i: int, node: canopen.RemoteNode) -> None:
        """Refuse a drive whose units (0x60A8-0x60AA, 0x608F) are not the ones the config says.

        Read from the EDS where the drive lacks them. A 30 deg/s command in the wrong unit can be full speed."""
        j = self.options.joints[i]
        nid, key = node.id, f"joints.{i}"
        pos = self._optional_u32(node, c4.SI_UNIT_POSITION)
        if pos is not None and pos[0] != c4.POSITION_UNIT_INCREMENTS:
            raise DriverError(
                f"canopen402: node {nid}: position unit 0x60A8 = 0x{pos[0]:08X} ({pos[1]}), but usrobot reads "
                "0x6064 in encoder increments (0x00B50000): set the drive's position unit to increments"
            )
        inc = self._optional_u32(node, c4.POSITION_ENCODER_RESOLUTION, 1)
        revs = self._optional_u32(node, c4.POSITION_ENCODER_RESOLUTION, 2)
        if inc is not None and revs is not None and revs[0] and inc[0] / revs[0] != j.counts_per_rev:
            raise DriverError(
                f"canopen402: node {nid}: encoder resolution 0x608F is {inc[0]}/{revs[0]} counts per motor turn "
                f"({inc[1]}), but {key}.counts_per_rev is {j.counts_per_rev:g}"
            )
        want = c4.velocity_unit_code(j.velocity_unit, j.velocity_unit_exponent)
        configured = c4.velocity_unit_name(want)
        vel = self._optional_u32(node, c4.SI_UNIT_VELOCITY)
        if vel is None and want != c4.velocity_unit_code("counts_per_s"):
            raise DriverError(
                f"canopen402: node {nid} does not report its velocity unit (no 0x60A9 on the drive or in the EDS): "
                f"{key}.velocity_unit {configured} cannot be checked; only counts_per_s can be assumed"
            )
        if vel is not None and vel[0] != want:
            raise DriverError(
                f"canopen402: node {nid}: velocity unit mismatch: the drive's 0x60A9 is "
                f"{c4.velocity_unit_name(vel[0])} (0x{vel[0]:08X}, {vel[1]}) but {key}.velocity_unit is {configured}"
            )
        acc = self._optional_u32(node, c4.SI_UNIT_ACCELERATION)
        if acc is not None:
            want_acc = j.acceleration_unit_code
            if want_acc is None:
                want_acc = c4.acceleration_unit_code(j.velocity_unit, j.velocity_unit_exponent)
            if want_acc is None:
                raise DriverError(
                    f"canopen402: node {nid} reports its acceleration unit 0x60AA = 0x{acc[0]:08X} ({acc[1]}), which "
                    f"usrobot cannot check for {configured}: if the manual says it is {configured}/s, set "
                    f"{key}.acceleration_unit_code: 0x{acc[0]:08X}"
                )
            if acc[0] != want_acc:
                raise DriverError(
                    f"canopen402: node {nid}: acceleration unit mismatch: the drive's 0x60AA is 0x{acc[0]:08X} "
                    f"({acc[1]}) but usrobot writes the ramps 0x6083-0x6085 in 0x{want_acc:08X} ({configured}/s)"
                )

    def _optional_u32(self, node: canopen.RemoteNode, index: int, subindex: int = 0) -> tuple[int, str] | None:
        """(value, where from) of an object a drive may lack: read by SDO, else the EDS's value, else None."""
        try:
            return int.from_bytes(node.sdo.upload(index, subindex)[:4], "little"), "drive"
        except SdoAbortedError as exc:
            if exc.code not in (c4.ABORT_OBJECT_DOES_NOT_EXIST, c4.ABORT_SUBINDEX_DOES_NOT_EXIST):
                where = f"0x{index:04X}:{subindex}"
                raise DriverError(f"canopen402: node {node.id} refused reading {where}: {exc}") from exc
        except SdoCommunicationError as exc:
            raise DriverError(f"canopen402: node {node.id}: no SDO answer reading 0x{index:04X}: {exc}") from exc
        if self.options.eds_file is None:
            return None  # the built-in dictionary describes no drive in particular
        od = node.object_dictionary
        if index not in od:
            return None
        var = od[index]
        if not isinstance(var, canopen.objectdictionary.ODVariable):
            var = var[subindex] if subindex in var else None
        value = None if var is None else (var.value if var.value is not None else var.default)
        return (int(value), "from the EDS") if value is not None else None

    def _interpolation_period(self, node: canopen.RemoteNode) -> None:
        """0x60C2 = the SYNC period (value x 10^index s), for cyclic synchronous velocity."""
        for index in (-3, -4, -5):
            value = self._period * 10.0 ** (-index)
            if abs(value - round(value)) < 1e-6 and round(value) <= 255:
                self._sdo_write(node, c4.INTERPOLATION_TIME_PERIOD, round(value), 1, optional=True)
                self._sdo_write(node, c4.INTERPOLATION_TIME_PERIOD, index, 2, optional=True)
                return
        log.warning("canopen402: node %d: control period %.6f s does not fit 0x60C2", node.id, self._period)

    def _map_pdos(self, i: int, node: canopen.RemoteNode) -> int:
        """Map RPDO1 (controlword + target velocity) and TPDO1 (statusword + position actual); the RPDO1 COB-ID.

        Both synchronous (type 1: the drive actuates the RPDO and samples the TPDO at each SYNC); TPDO COB-IDs with bit
        30 set (no RTR: drives without it refuse the other). PDOs 2-4 are disabled where the drive has them. Written by
        SDO (canopen ``PdoMap.save``) in pre-operational. The cycle then packs and unpacks these two frames itself
        (``c4.PDO1_LAYOUT``: canopen's per-variable PDO access costs more than the rest of the cycle)."""
        assert self.network is not None
        for pdo, objects, cob in ((node.rpdo, c4.RPDO1_OBJECTS, 0x200), (node.tpdo, c4.TPDO1_OBJECTS, 0x180)):
            m = pdo[1]
            m.clear()
            m.cob_id = cob + node.id
            m.rtr_allowed = pdo is not node.tpdo
            m.enabled = True
            m.trans_type = c4.SYNCHRONOUS_EVERY_SYNC
            for obj in objects:
                m.add_variable(obj)
            if [v.length for v in m.map] != [16, 32]:  # an EDS that types them otherwise than CiA 402
                raise DriverError(f"canopen402: node {node.id}: the object dictionary does not type 0x{objects[0]:04X} "
                                  f"as 16 bit and 0x{objects[1]:04X} as 32 bit")  # fmt: skip
            m.save()
        for k in (1, 2, 3):
            self._disable_pdo(node, c4.RPDO_COMMUNICATION + k, (0x200 + 0x100 * k + node.id) | c4.PDO_INVALID)
            cob = (0x180 + 0x100 * k + node.id) | c4.PDO_INVALID | c4.RTR_NOT_ALLOWED
            self._disable_pdo(node, c4.TPDO_COMMUNICATION + k, cob)
        tpdo = node.tpdo[1]
        self.network.unsubscribe(tpdo.cob_id, tpdo.on_message)
        self.network.subscribe(tpdo.cob_id, lambda _id, data, _ts, i=i: self._on_tpdo(i, data))
        return node.rpdo[1].cob_id

    def _disable_pdo(self, node: canopen.RemoteNode, com_index: int, cob_id: int) -> None:
        try:
            node.sdo.download(com_index, 1, struct.pack("<I", cob_id))
        except SdoAbortedError as exc:
            if exc.code not in (c4.ABORT_OBJECT_DOES_NOT_EXIST, c4.ABORT_SUBINDEX_DOES_NOT_EXIST):
                raise DriverError(f"canopen402: node {node.id} refused disabling PDO 0x{com_index:04X}: {exc}") from exc
        except SdoCommunicationError as exc:
            raise DriverError(f"canopen402: node {node.id}: no SDO answer writing 0x{com_index:04X}: {exc}") from exc

    def _start_nodes(self) -> None:
        """NMT start, confirmed by a heartbeat reporting OPERATIONAL from every node."""
        o = self.options
        self._expect_nmt(c4.NMT_OPERATIONAL)
        for node in self._nodes:
            node.nmt.state = "OPERATIONAL"
        if bad := self._confirm_nmt(o.state_timeout_s + o.heartbeat_timeout_s):
            raise DriverError(f"canopen402: node(s) {bad}: no heartbeat reporting OPERATIONAL after NMT start")

    def _expect_nmt(self, state: int) -> None:
        """Before an NMT command to every node: forget the states heard so far, wait for ``state``."""
        self._hb_state = [0] * len(self._nodes)
        self._hb_expect = state
        self._hb_event.clear()

    def _confirm_nmt(self, timeout_s: float) -> list[int]:
        """Wait until a heartbeat of every node reported the expected NMT state; the ids of those that did not.

        The wait is ``Clock.wait_for``'s."""
        self.clock.wait_for(self._hb_event, timeout_s)
        return [self.node_ids[i] for i, s in enumerate(self._hb_state) if s != self._hb_expect]

    def _enable(self) -> None:
        """Shutdown -> switch on -> enable operation (fault reset first where needed), by RPDO.

        Each step is confirmed by the TPDO statusword after the next SYNC; a drive that does not progress in time is an
        error."""
        o = self.options
        n = len(self._nodes)
        progress = [time.monotonic()] * n
        states = [decode_statusword(sw) for sw in self._statusword]
        while True:
            cws = [next_controlword(s, last) for s, last in zip(states, self._last_cw, strict=True)]
            if all(cw is None for cw in cws):
                return
            self._send_rpdos([(ENABLE_OPERATION if cw is None else cw, 0) for cw in cws], allow_faulted=True)
            if missing := self._sync(o.pdo_timeout_s):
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
            if self._fault is None and not self._wait_standstill():
                timeout = self.options.state_timeout_s
                log.warning("canopen402: close: no standstill within %.3f s; disabling anyway", timeout)
        except Exception as exc:
            log.warning("canopen402: close: waiting for standstill failed: %s", exc)
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._armed = False
        n = len(self._nodes)
        disabled = False
        try:
            deadline = time.monotonic() + self.options.state_timeout_s
            while time.monotonic() < deadline and not disabled:
                self._send_rpdos([(SHUTDOWN, 0)] * n, allow_faulted=True)
                if self._sync(self.options.pdo_timeout_s):
                    break
                disabled = all(decode_statusword(sw) != OPERATION_ENABLED for sw in self._statusword)
        except Exception as exc:
            log.warning("canopen402: close: disabling the drives failed: %s", exc)
        if disabled:  # the drives are not enabled any more: they need not watch the master's heartbeat now
            for node in self._nodes:
                try:
                    self._sdo_write(node, c4.CONSUMER_HEARTBEAT_TIME, 0, 1)
                except DriverError as exc:
                    log.warning("canopen402: close: %s", exc)
        self._expect_nmt(c4.NMT_STOPPED)
        for node in self._nodes:
            try:
                node.nmt.state = "STOPPED"
            except Exception as exc:
                log.warning("canopen402: close: NMT stop of node %d failed: %s", node.id, exc)
        if bad := self._confirm_nmt(self.options.heartbeat_timeout_s):
            log.warning("canopen402: close: node(s) %s did not confirm NMT STOPPED by heartbeat", bad)
        self._teardown()

    def _standstill(self) -> bool:
        """Every joint within ``standstill_tolerance_counts`` over the last ``STANDSTILL_SAMPLES`` samples."""
        if len(self._history) < self.STANDSTILL_SAMPLES:
            return False
        h = np.array(self._history)
        return bool(np.all(h.max(axis=0) - h.min(axis=0) <= self.options.standstill_tolerance_counts))

    def _wait_standstill(self) -> bool:
        """Zero velocity until the joints are at rest; whether they came to rest.

        The cycle goes on meanwhile; the wait is one control period of the run's clock at a time, at most
        ``state_timeout_s`` of it."""
        t_end = self.clock.now() + self.options.state_timeout_s
        self._history.clear()
        while self.clock.now() < t_end and self._fault is None:
            self.clock.sleep(self._period)
            if self._standstill():
                return True
        return False

    def _teardown(self) -> None:
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception as exc:
                log.warning("canopen402: closing the bus failed: %s", exc)
            self.network = None
        self._release_rx_hold()
        self._nodes = []
        self._rpdo_cob = []

    # -- SDO helpers -----------------------------------------------------------------------------------
    def _sdo_read(self, node: canopen.RemoteNode, index: int, subindex: int | None = None) -> int:
        where = f"0x{index:04X}" + ("" if subindex is None else f":{subindex}")
        try:
            var = _od_variable(node, index, subindex)
            return int(var.decode_raw(node.sdo.upload(var.index, var.subindex)))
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
            var = _od_variable(node, index, subindex)
            node.sdo.download(var.index, var.subindex, var.encode_raw(value), var.data_type == odl.DOMAIN)
        except SdoCommunicationError as exc:
            raise DriverError(f"canopen402: node {node.id}: no SDO answer writing {where}: {exc}") from exc
        except SdoAbortedError as exc:
            if optional:
                log.warning(
                    "canopen402: node %d refused writing %s = %d (optional, skipped): %s", node.id, where, value, exc
                )
                return
            raise DriverError(f"canopen402: node {node.id} refused writing {where} = {value}: {exc}") from exc
        except KeyError:
            raise DriverError(f"canopen402: node {node.id}: the object dictionary has no {where}") from None

    def _error_code(self, i: int) -> int:
        try:
            return self._sdo_read(self._nodes[i], c4.ERROR_CODE)
        except Exception:
            return 0

    # -- bus callbacks (notifier thread: never wait for the bus here) -----------------------------------
    def _on_tpdo(self, i: int, data: bytearray) -> None:
        if len(data) != c4.PDO1_LAYOUT.size:
            self._set_fault(f"canopen402: node {self.node_ids[i]}: TPDO1 of {len(data)} bytes, not the "
                            f"{c4.PDO1_LAYOUT.size} of statusword + position actual")  # fmt: skip
            return
        sw, counts = c4.PDO1_LAYOUT.unpack(data)
        with self._tpdo_lock:
            self._statusword[i] = sw
            self._counts[i] = counts
            self._awaiting.discard(i)
            if not self._awaiting:
                self._tpdo_event.set()

    def _on_heartbeat(self, i: int, state: int) -> None:
        self._hb_time[i] = self.clock.now()
        self._hb_state[i] = state
        if all(s == self._hb_expect for s in self._hb_state):
            self._hb_event.set()
        if self._armed and state != c4.NMT_OPERATIONAL:
            name = canopen.nmt.NMT_STATES.get(state, f"0x{state:02X}")
            self._set_fault(
                f"canopen402: node {self.node_ids[i]} left NMT OPERATIONAL (heartbeat reports {name})", from_bus=True
            )

    def _on_error_frame(self, msg: str) -> None:
        if self._armed:
            self._set_fault(msg, from_bus=True)

    def _on_emcy(self, i: int, e: canopen.emcy.EmcyError) -> None:
        """An error EMCY latches a fault; a warning (error register without the generic bit) is logged once."""
        what = f"node {self.node_ids[i]}: EMCY 0x{e.code:04X} ({e.get_desc()}), error register 0x{e.register:02X}"
        if c4.emcy_is_error(e.code, e.register):
            if self._armed:
                self._set_fault(f"canopen402: {what}", from_bus=True)
        elif e.code & 0xFF00 and f"warning {what}" not in self._seen:
            self._seen.add(f"warning {what}")
            self.warnings.append((self.clock.now(), what))
            log.warning("canopen402: %s (a warning: not a fault)", what)

    # -- faults ----------------------------------------------------------------------------------------
    def _set_fault(self, msg: str, from_bus: bool = False) -> None:
        """Latch a fault (the first message is kept) and send zero velocity + quick stop to every drive at once.

        The stop acts at the next SYNC, at most a period away; the cycle repeats it every period from then on."""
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
            self._halt()

    def _halt(self) -> None:
        """Zero target velocity and quick stop to every drive (RPDOs, acted on at the next SYNC); never raises."""
        try:
            self._send_rpdos([(QUICK_STOP, 0)] * len(self._rpdo_cob), allow_faulted=True)
        except Exception as exc:
            log.warning("canopen402: sending quick stop failed: %s", exc)

    def _check_links(self) -> None:
        """Heartbeat ages, on the run's clock (a simulated drive's heartbeat producer runs on it too)."""
        if not self._armed:
            return
        timeout = self.options.heartbeat_timeout_s
        now = self.clock.now()
        for i, t in enumerate(self._hb_time):
            if now - t > timeout:
                self._set_fault(f"canopen402: node {self.node_ids[i]}: heartbeat lost (none within {timeout} s)")

    def _check_states(self) -> None:
        """Check the drives' states: a drive fault is always logged, any state but OPERATION ENABLED a fault.

        The drive fault is logged once, with 0x603F; another state is a fault when it is the first."""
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
                self._send_rpdos([(DISABLE_VOLTAGE, 0)] * len(self._nodes), allow_faulted=True)
                self._sync(self.options.pdo_timeout_s)  # a drive that does not answer: _enable says which
                self._enable()
            except Exception:
                self._halt()  # drives already re-enabled must not stay so while another is faulted
                raise
            finally:
                self._armed = True
            with self._fault_lock:
                self._fault = None
                self._seen.clear()
                self._drive_faults.clear()

    # -- control cycle ---------------------------------------------------------------------------------
    def _sync(self, wait_s: float) -> list[int]:
        """The master's heartbeat when due, SYNC, then wait for every TPDO; the ids of the nodes that did not answer.

        The TPDOs are those sampled at this SYNC: waited for at most ``wait_s`` of wall time on hardware; on a simulated
        clock until the simulated bus has nothing left in flight (``Clock.wait_for``: a simulated drive answers at the
        instant of the SYNC, whatever the machine's load). After a send error every node counts as not answering."""
        assert self.network is not None
        with self._tpdo_lock:
            self._awaiting = set(range(len(self._nodes)))
            self._tpdo_event.clear()
        try:
            with self._tx_lock:
                now = self.clock.now()
                if now + 0.5 * self._period >= self._next_heartbeat_t:  # at the cycle nearest its due time
                    self.network.send_message(0x700 + self.options.master_node_id, [c4.NMT_OPERATIONAL])
                    self._next_heartbeat_t = now + self.options.master_heartbeat_period_ms / 1000.0
                self.network.sync.transmit()
        except can.CanError as exc:
            self._set_fault(f"canopen402: bus error: {type(exc).__name__}: {exc}")
            return list(self.node_ids)
        self.clock.wait_for(self._tpdo_event, wait_s)
        with self._tpdo_lock:  # the answers that came, in one look (one may come just as the wait ends)
            missing = sorted(self.node_ids[i] for i in self._awaiting)
            if not missing:
                self._history.append(self._counts.copy())
        return missing

    def _send_rpdos(self, cmds: list[tuple[int, int]], allow_faulted: bool = False) -> None:
        """Send the RPDO (controlword, target velocity) to every drive, acted on at the next SYNC.

        Synchronous RPDOs: their order on the bus, or a SYNC overtaking them, does not matter. Once faulted, only a
        quick stop goes out, whoever sends."""
        try:
            with self._tx_lock:
                if self._fault is not None and not allow_faulted:
                    cmds = [(QUICK_STOP, 0)] * len(cmds)
                assert self.network is not None or not cmds
                for cob, (cw, vel) in zip(self._rpdo_cob, cmds, strict=True):
                    self.network.send_message(cob, c4.PDO1_LAYOUT.pack(cw, vel))
                self._last_cw = [cw for cw, _ in cmds]
        except can.CanError as exc:
            self._set_fault(f"canopen402: bus error: {type(exc).__name__}: {exc}")

    def _joint_velocities(self, q: np.ndarray) -> np.ndarray:
        """0x60FF of each drive (drive units) for the held twist at joint angles ``q``."""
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
        units = np.rint(cmd.qd_rad_s * self._cpr * self._units)
        return np.clip(units, *_INT32).astype(np.int64)

    def _cycle(self) -> None:
        """One control cycle: SYNC, TPDOs, checks, joint velocities of the held twist, RPDOs.

        SYNC -> TPDOs (positions, states) -> checks -> joint velocities of the held twist at the positions just measured
        -> RPDOs (acted on at the next SYNC); faulted: the quick stop again."""
        with self._cycle_lock:
            self._check_links()
            missing = self._sync(self.options.pdo_timeout_s if self._fault is None else self._period)
            if missing and self._fault is None:
                self._set_fault(f"canopen402: node(s) {missing}: no TPDO within {self.options.pdo_timeout_s} s of SYNC")
            self._check_states()
            if self._fault is not None:
                self._halt()
                return
            vel = self._joint_velocities(self.joint_positions())
            self._send_rpdos([(ENABLE_OPERATION, int(v)) for v in vel])

    def _run(self) -> None:
        """The cycle thread: one cycle per control period of the run's clock."""
        for _ in self.clock.every(self._period, self._stop_thread):
            try:
                self._cycle()
            except Exception as exc:
                self._set_fault(f"canopen402: control cycle failed: {type(exc).__name__}: {exc}")
            self._cycling.set()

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
        """Zero velocity (quick stop when faulted) to every drive now; never raises.

        It acts at the next SYNC, not waiting for the cycle."""
        try:
            self._cmd = (np.zeros(6), "base")
            self._cmd_t = self.clock.now()
            if not self.is_open:
                return
            self.stop_times.append(self.clock.now())
            with self._cycle_lock:
                self._send_rpdos([(ENABLE_OPERATION, 0)] * len(self._nodes))
        except Exception as exc:
            log.warning("canopen402: stop: %s", exc)
