"""The ``canopen402`` driver against the simulated CiA 402 drives, over python-can's virtual bus.

The test fixture starts the simulated drives on a fresh virtual channel (as the ``sim`` world does from
``sim.can_drives``); the driver only sees nodes on a bus. A bus monitor (a second ``can.Bus`` on the same
channel) records every frame; the frame checks below decode CiA 301 / 402 by hand, independently of canopen
and of the driver.
"""

from __future__ import annotations

import itertools
import struct
import threading
import time
import uuid
from typing import Any

import can
import canopen
import numpy as np
import pytest
from conftest import WALL_CLOCK
from pydantic import ValidationError
from usrobot.drivers.canopen402 import CANopen402Options, CANopen402Robot

from usrobot import cia402
from usrobot import geometry as geo
from usrobot.cia402 import decode_statusword, next_controlword
from usrobot.interfaces import DriverContext, DriverError, RobotFault, WallClock
from usrobot.kinematics import UR5E_DH
from usrobot.sim.can_drives import SimulatedCiA402Drives
from usrobot.sim.can_options import SimCanDrivesOptions
from usrobot.sim.clock import SimClock
from usrobot.sim.world import SimWorldOptions, World

Q0_DEG = [26.381, -131.167, -125.762, 166.929, 90.0, 63.619]  # flange at (0.30, 0, 0.20) m, z up
CPR = 131072
GEAR = 100.0
DH = [{"a_m": lk.a_m, "d_m": lk.d_m, "alpha_deg": float(np.rad2deg(lk.alpha_rad))} for lk in UR5E_DH]
FRAME_S = 0.04


def _joints(over: dict[int, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    over = over or {}
    return [
        {
            "node_id": i + 1,
            "counts_per_rev": CPR,
            "gear_ratio": GEAR,
            "direction": 1 if i % 2 == 0 else -1,
            "min_position_deg": Q0_DEG[i] - 90.0,
            "max_position_deg": Q0_DEG[i] + 90.0,
            "max_velocity_deg_s": 60.0,
        }
        | over.get(i, {})
        for i in range(6)
    ]


def _options(channel: str, **over: Any) -> CANopen402Options:
    raw: dict[str, Any] = {
        "interface": "virtual",
        "channel": channel,
        "joints": _joints(),
        "dh": DH,
        "heartbeat_period_ms": 20,
        # wall time on a wall clock: generous, the test machine may be loaded (on a simulated clock the simulated
        # bus decides when an answer is missing, and heartbeats age on the simulated clock). The drives' threads
        # share this process with the master: at load 7 on 2 cores an open once waited 0.3 s (the SDO default) for
        # an answer, and the master's heartbeat once reached the drives 0.5 s late right after an open
        "heartbeat_timeout_s": 0.5,
        "pdo_timeout_s": 0.5,
        "sdo_timeout_s": 1.0,
        "master_heartbeat_timeout_ms": 1000,
    }
    raw.update(over)
    return CANopen402Options.model_validate(raw)


def _sim_options(channel: str, **over: Any) -> SimCanDrivesOptions:
    """The simulated hardware: the same joints and DH table as the driver's (a lab's arm), at Q0."""
    raw: dict[str, Any] = {"channel": channel, "joints": _joints(), "dh": DH, "initial_joints_deg": Q0_DEG}
    raw.update(over)
    return SimCanDrivesOptions.model_validate(raw)


def _channel() -> str:
    return f"usrobot-test-{uuid.uuid4().hex[:10]}"


class Rig:
    """Simulated drives (started as the sim world would) + world + bus monitor + the driver, on one fresh
    virtual channel; ``sim`` keys go to the simulated hardware, the others to the driver."""

    def __init__(
        self, clock: Any = None, config_dir: str = ".", sim: dict[str, Any] | None = None, **over: Any
    ) -> None:
        self.channel = _channel()
        self.clock = clock or SimClock()
        self.world = World(SimWorldOptions())
        self.monitor = can.Bus(interface="virtual", channel=self.channel)
        self.sim = SimulatedCiA402Drives(_sim_options(self.channel, **(sim or {})), self.clock, self.world)
        self.sim.start()
        ctx = DriverContext(clock=self.clock, config_dir=config_dir)
        ctx.provide(self.world)
        self.robot = CANopen402Robot(_options(self.channel, **over), ctx)
        self.frames: list[can.Message] = []

    def drain(self) -> list[can.Message]:
        """Every frame seen so far, in bus order."""
        while (m := self.monitor.recv(0)) is not None:
            self.frames.append(m)
        return self.frames

    def close(self) -> None:
        self.robot.close()
        self.sim.stop()
        self.drain()
        self.monitor.shutdown()


@pytest.fixture
def rig():
    rigs: list[Rig] = []

    def make(**over: Any) -> Rig:
        r = Rig(**over)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


# -- independent decoding of the frames --------------------------------------------------------------------
def _rpdo(frames: list[can.Message], nid: int) -> list[tuple[int, int]]:
    """(controlword, target velocity) of every RPDO1 to a node."""
    return [struct.unpack("<Hi", bytes(m.data)) for m in frames if m.arbitration_id == 0x200 + nid]


def _tpdo(frames: list[can.Message], nid: int) -> list[tuple[int, int]]:
    """(statusword, position actual) of every TPDO1 from a node."""
    return [struct.unpack("<Hi", bytes(m.data)) for m in frames if m.arbitration_id == 0x180 + nid]


def _sdo_downloads(frames: list[can.Message], nid: int) -> list[tuple[int, int, int, int]]:
    """(frame position, index, subindex, value) of every expedited SDO download to a node."""
    out = []
    for k, m in enumerate(frames):
        if m.arbitration_id == 0x600 + nid and m.data[0] & 0xE3 == 0x23:  # ccs=1, expedited, size given
            size = 4 - ((m.data[0] >> 2) & 3)
            index = m.data[1] | m.data[2] << 8
            value = int.from_bytes(bytes(m.data[4 : 4 + size]), "little", signed=True)
            out.append((k, index, m.data[3], value))
    return out


def _dedupe(seq: list[int]) -> list[int]:
    return [k for k, _ in itertools.groupby(seq)]


def _positions(frames: list[can.Message], cond: Any) -> list[int]:
    return [k for k, m in enumerate(frames) if cond(m)]


# -- tests -------------------------------------------------------------------------------------------------
def test_statusword_decoding_and_enable_steps() -> None:
    assert decode_statusword(0x0250) == "SWITCH ON DISABLED"
    assert decode_statusword(0x0231) == "READY TO SWITCH ON"
    assert decode_statusword(0x0233) == "SWITCHED ON"
    assert decode_statusword(0x0237) == "OPERATION ENABLED"
    assert decode_statusword(0x0217) == "QUICK STOP ACTIVE"
    assert decode_statusword(0x0218) == "FAULT"
    assert decode_statusword(0x021F) == "FAULT REACTION ACTIVE"
    assert decode_statusword(0x0200) == "NOT READY TO SWITCH ON"
    assert next_controlword("SWITCH ON DISABLED", 0) == 0x06
    assert next_controlword("READY TO SWITCH ON", 0x06) == 0x07
    assert next_controlword("SWITCHED ON", 0x07) == 0x0F
    assert next_controlword("OPERATION ENABLED", 0x0F) is None
    assert next_controlword("FAULT", 0x00) == 0x80
    assert next_controlword("FAULT", 0x80) == 0x00  # a new rising edge next time


def test_frames_follow_cia402(rig) -> None:
    r = rig()
    r.robot.open()
    for _ in range(3):
        r.robot.send_velocity(np.array([0.01, 0, 0, 0, 0, 0.05]), "ee")
        r.clock.advance(FRAME_S)
    sim = r.sim
    r.robot.close()
    f = r.drain()
    ids = [j.node_id for j in r.robot.options.joints]
    for nid in ids:
        nmt = _positions(f, lambda m, n=nid: m.arbitration_id == 0 and bytes(m.data) == bytes([0x80, n]))
        start = _positions(f, lambda m, n=nid: m.arbitration_id == 0 and bytes(m.data) == bytes([0x01, n]))
        stop = _positions(f, lambda m, n=nid: m.arbitration_id == 0 and bytes(m.data) == bytes([0x02, n]))
        assert len(nmt) == len(start) == len(stop) == 1
        sdo = _sdo_downloads(f, nid)
        writes = {(i, s): v for _, i, s, v in sdo}
        assert writes[(0x6060, 0)] == 9  # cyclic synchronous velocity
        assert writes[(0x1017, 0)] == 20  # heartbeat producer time, ms
        # PDO mapping (CiA 301 procedure): RPDO1 = 0x6040 (16 bit) + 0x60FF (32), TPDO1 = 0x6041 + 0x6064
        assert writes[(0x1600, 1)] == 0x60400010 and writes[(0x1600, 2)] == 0x60FF0020 and writes[(0x1600, 0)] == 2
        assert writes[(0x1A00, 1)] == 0x60410010 and writes[(0x1A00, 2)] == 0x60640020 and writes[(0x1A00, 0)] == 2
        # TPDO COB-ID with bit 30 set: no remote transmission request (a drive without RTR refuses bit 30 clear)
        assert writes[(0x1400, 1)] == 0x200 + nid and writes[(0x1800, 1)] == (0x180 + nid) | 1 << 30
        assert writes[(0x1400, 2)] == 1 and writes[(0x1800, 2)] == 1  # synchronous, every SYNC
        # mode confirmed by reading 0x6061 (upload request 0x40) and its answer 9
        reads = [m for m in f if m.arbitration_id == 0x600 + nid and m.data[0] == 0x40]
        assert any(m.data[1:4] == bytearray([0x61, 0x60, 0]) for m in reads)
        answers = [m for m in f if m.arbitration_id == 0x580 + nid and m.data[1:4] == bytearray([0x61, 0x60, 0])]
        assert answers and answers[-1].data[4] == 9
        # everything configured by SDO in pre-operational, before the NMT start; at close, once the drive is
        # shut down, its heartbeat consumer is switched off before the NMT stop
        config = [k for k, i, *_ in sdo if i != 0x1016 or (writes[(0x1016, 1)] != 0 and k < start[0])]
        assert nmt[0] < min(config) and max(config) < start[0]
        off = [k for k, i, sub, v in sdo if (i, sub, v) == (0x1016, 1, 0)]
        shutdown = [k for k in _positions(f, lambda m, n=nid: m.arbitration_id == 0x200 + n) if f[k].data[0] == 0x06]
        assert len(off) == 1 and shutdown and shutdown[-1] < off[0] < stop[0]
        # controlwords on RPDO 0x200+id: shutdown -> switch on -> enable operation ... shutdown at close
        rpdo_pos = _positions(f, lambda m, n=nid: m.arbitration_id == 0x200 + n)
        assert start[0] < rpdo_pos[0] and rpdo_pos[-1] < stop[0]
        cws = _dedupe([cw for cw, _ in _rpdo(f, nid)])
        assert cws == [0x06, 0x07, 0x0F, 0x06]
        # statusword on TPDO 0x180+id follows: ready to switch on -> switched on -> operation enabled
        states = _dedupe([decode_statusword(sw) for sw, _ in _tpdo(f, nid)])
        assert states[:3] == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]
        assert states[-1] == "READY TO SWITCH ON"
        # heartbeat 0x700+id: boot-up (0), pre-operational (0x7F), operational (5), stopped (4)
        hb = _dedupe([m.data[0] for m in f if m.arbitration_id == 0x700 + nid])
        hb_at = _positions(f, lambda m, n=nid: m.arbitration_id == 0x700 + n)
        assert hb == [0, 0x7F, 5, 4]
        assert hb_at[-1] > stop[0]
        assert sim.drives[nid - 1].node.nmt.state == "STOPPED"
    # each SYNC (0x80, no data) is answered by the TPDO of every node, and the RPDOs go out after those TPDOs,
    # to act at the next SYNC: one per node and cycle (opening and closing send their own before a SYNC)
    _check_cycles(f, ids)


def _check_cycles(f: list[can.Message], ids: list[int], transitions: int = 2) -> None:
    """Between two SYNCs, what CiA 301 and the driver's cycle demand and no more (on a real bus the TPDOs of
    different nodes come in any order, among other frames): exactly one TPDO of every node (transmission type 1);
    whole sets of RPDOs (as many to every node, in any order: synchronous, they act at the next SYNC), each node's
    last one after the TPDOs (the cycle commands from the positions just measured); one set per cycle but at most
    ``transitions`` cycles (the ends of opening and closing)."""
    syncs = _positions(f, lambda m: m.arbitration_id == 0x80)
    assert syncs and all(len(f[k].data) == 0 for k in syncs)
    odd = 0
    for a, b in itertools.pairwise(syncs):
        between = [(k, f[k].arbitration_id) for k in range(a + 1, b)]
        tpdo = [(k, c) for k, c in between if 0x180 < c < 0x200]
        rpdo = [(k, c) for k, c in between if 0x200 < c < 0x280]
        assert sorted(c for _, c in tpdo) == [0x180 + n for n in ids]
        counts = {n: sum(c == 0x200 + n for _, c in rpdo) for n in ids}
        assert len(set(counts.values())) == 1, counts
        if rpdo:
            assert all(max(k for k, c in rpdo if c == 0x200 + n) > max(k for k, _ in tpdo) for n in ids)
        odd += counts[ids[0]] != 1
    assert odd <= transitions


@pytest.mark.slow  # a motion of the rig on the bus
def test_ee_twist_moves_the_pose_as_the_jacobian_predicts(rig) -> None:
    r = rig()
    robot = r.robot
    robot.open()
    period = robot.control_period_s
    T0 = robot.pose()
    np.testing.assert_allclose(T0, robot.kin.forward(np.deg2rad(Q0_DEG)), atol=1e-5)
    np.testing.assert_allclose(r.world.true_base_T_ee(), T0, atol=1e-5)
    twist = np.array([0.01, -0.005, 0.008, 0.03, -0.02, 0.05])
    robot.send_velocity(twist, "ee")
    n = 10
    for _ in range(n):
        r.clock.advance(FRAME_S)
        robot.send_velocity(twist, "ee")
    # each cycle solved the twist at the joint angles it had just measured: J(q) qd = twist, sent on the bus
    qd = robot.last_command.qd_rad_s
    np.testing.assert_allclose(robot.kin.jacobian(robot.joint_positions(), "ee") @ qd, twist, atol=1e-10)
    sent = [_rpdo(r.drain(), nid)[-1] for nid in robot.node_ids]
    assert all(cw == 0x0F for cw, _ in sent)
    np.testing.assert_allclose([v for _, v in sent], qd * robot._cpr, atol=0.5)
    # the commanded constant body twist, to first order: computed at the first cycle after the command, it acts
    # from the SYNC after that (synchronous RPDO)
    T1 = robot.pose()
    expect = geo.integrate_body_twist(T0, twist, n * FRAME_S - 2 * period)
    np.testing.assert_allclose(T1[:3, 3], expect[:3, 3], atol=1e-4)
    assert np.linalg.norm(geo.theta_u(expect[:3, :3].T @ T1[:3, :3])) < 1e-4
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) > 0.004  # it did move
    # the world (synthetic images) sees the same arm
    np.testing.assert_allclose(r.world.true_base_T_ee(), T1, atol=1e-5)
    # stopped at the next SYNC, then a base-frame twist moves the flange origin along base axes
    robot.stop()
    r.clock.advance(period)
    T1 = robot.pose()
    robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.2)
    T2 = robot.pose()
    np.testing.assert_allclose(T2[:3, 3] - T1[:3, 3], [0.0, 0.0, 0.01 * (0.2 - 2 * period)], atol=5e-6)
    robot.stop()  # zero velocity from the next SYNC on: one more period of motion at most
    r.clock.advance(period)
    T3 = robot.pose()
    assert np.linalg.norm(T3[:3, 3] - T2[:3, 3]) <= 0.01 * period + 1e-6
    r.clock.advance(0.2)
    np.testing.assert_allclose(robot.pose(), T3, atol=1e-6)
    assert robot.fault() is None


def test_the_cycle_runs_at_its_rate_of_the_run_clock(rig) -> None:
    """One code path: the cycle thread runs at control_rate_hz of the run's clock, a simulated one too (in
    lockstep), whether the loop calls the driver or not; pose() only reads what the cycle measured."""
    r = rig(control_rate_hz=200.0)
    r.robot.open()
    start = len([m for m in r.drain() if m.arbitration_id == 0x80])
    r.clock.advance(1.0)
    syncs = len([m for m in r.drain() if m.arbitration_id == 0x80]) - start
    assert syncs == 200
    def process_data() -> int:  # SYNC, TPDOs, RPDOs
        return len([m for m in r.drain() if m.arbitration_id == 0x80 or 0x180 < m.arbitration_id < 0x280])

    before = process_data()
    for _ in range(20):
        r.robot.pose()
    assert process_data() == before  # reading the pose does not run a cycle
    assert r.robot._thread is not None and r.robot._thread.is_alive()


def test_profile_velocity_mode_ramps(rig) -> None:
    r = rig(mode=3, profile_acceleration_deg_s2=100.0)
    r.robot.open()
    writes = {(i, s): v for _, i, s, v in _sdo_downloads(r.drain(), 1)}
    assert writes[(0x6060, 0)] == 3 and (0x6083, 0) in writes
    assert r.sim.drive_state(1) == "OPERATION ENABLED"
    T0 = r.robot.pose()
    r.robot.send_velocity(np.array([0, 0, 0.02, 0, 0, 0]), "base")
    r.clock.advance(0.02)
    dz_early = r.robot.pose()[2, 3] - T0[2, 3]
    moving_s = 0.02 - 2 * r.robot.control_period_s  # from the SYNC after the first cycle that had the command
    assert 0 < dz_early < 0.02 * moving_s * 0.9  # still accelerating on the ramp


def test_joint_limit_holds_the_joint(rig) -> None:
    q_hi = Q0_DEG[0] + 0.5
    r = rig(joints=_joints({0: {"max_position_deg": q_hi}}))
    robot = r.robot
    robot.open()
    twist = robot.kin.jacobian(robot.joint_positions(), "base")[:, 0] * 0.2  # joint 1 alone
    for _ in range(10):
        robot.send_velocity(twist, "base")
        r.clock.advance(FRAME_S)
    q = np.rad2deg(robot.joint_positions())
    assert Q0_DEG[0] + 0.3 < q[0] <= q_hi + 1e-5  # held short of the limit (1e-5 deg: velocity rounding)
    assert robot.last_command.blocked[0] and robot.last_command.qd_rad_s[0] == 0.0
    # the drive got the same limit as software position limit 0x607D (counts)
    writes = {(i, s): v for _, i, s, v in _sdo_downloads(r.drain(), 1)}
    assert writes[(0x607D, 2)] == pytest.approx(np.deg2rad(q_hi) * CPR * GEAR / (2 * np.pi), abs=1)


def _halt_frames_after(frames: list[can.Message], k0: int, ids: list[int]) -> int:
    """Position of the first SYNC after ``k0`` that follows a quick stop + zero velocity to every node."""
    seen: set[int] = set()
    for k in range(k0, len(frames)):
        m = frames[k]
        if 0x200 < m.arbitration_id < 0x280 and struct.unpack("<Hi", bytes(m.data)) == (0x02, 0):
            seen.add(m.arbitration_id - 0x200)
        if m.arbitration_id == 0x80 and seen >= set(ids):
            return k
    raise AssertionError("no quick stop + zero velocity to every drive followed by SYNC")


@pytest.mark.parametrize(
    ("fault", "expect"),
    [
        ({"kind": "emcy", "at_s": 0.2, "node_id": 4}, "node 4: EMCY 0x4210"),
        ({"kind": "drive_fault", "at_s": 0.2, "node_id": 2}, "node 2: EMCY 0x2310"),
        ({"kind": "heartbeat_loss", "at_s": 0.2, "node_id": 3}, "node 3: heartbeat lost"),
        ({"kind": "bus_error", "at_s": 0.2, "duration_s": 0.1}, "bus error"),
    ],
)
def test_fault_of_the_hardware_stops_every_drive(rig, fault: dict[str, Any], expect: str) -> None:
    """Faults of the simulated hardware (``sim.can_drives.faults``), seen by the driver as it would see them on
    a real bus: every drive gets zero velocity and quick stop, and stays stopped."""
    r = rig(sim={"faults": [fault]})
    robot = r.robot
    robot.open()
    twist = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05])
    while robot.fault() is None and r.clock.now() < 2.0:
        try:
            robot.send_velocity(twist, "ee")
        except RobotFault:
            break
        r.clock.advance(FRAME_S)
    msg = robot.fault()
    assert msg is not None and expect in msg, msg
    # zero velocity + quick stop went out at the run-clock time the fault was seen
    assert robot.stop_times and robot.stop_times[0] == pytest.approx(robot.fault_log[0][0])
    seen_after = robot.fault_log[0][0] - fault["at_s"]
    if fault["kind"] == "heartbeat_loss":
        # the heartbeat timeout on the run's clock, counted from the last heartbeat (at most a period before the
        # onset); the cycle looks every control period
        timeout, period = robot.options.heartbeat_timeout_s, robot.options.heartbeat_period_ms / 1000
        assert timeout - period - 1e-9 <= seen_after <= timeout + robot.control_period_s + 1e-9, seen_after
    else:  # seen within a control period of the onset
        assert 0 <= seen_after <= robot.control_period_s + 1e-9, seen_after
    with pytest.raises(RobotFault, match="canopen402"):
        robot.send_velocity(twist, "ee")
    with pytest.raises(RobotFault):
        robot.pose()
    r.clock.advance(0.2)  # past the bus error; stop() repeats the quick stop and never raises
    robot.stop()
    f = r.drain()
    ids = robot.node_ids
    sync_k = _halt_frames_after(f, 0, ids)
    # after the halt, no drive is ever commanded a non-zero velocity or enable operation again
    for m in f[sync_k:]:
        if 0x200 < m.arbitration_id < 0x280:
            cw, v = struct.unpack("<Hi", bytes(m.data))
            assert v == 0 and cw != 0x0F
    # the drives stopped (after the quick-stop ramp): no motion of the simulated arm from here on
    r.clock.advance(0.1)
    r.sim.sync()
    before = r.sim.positions_counts().copy()
    r.clock.advance(0.5)
    r.sim.sync()
    np.testing.assert_allclose(r.sim.positions_counts(), before, atol=1e-6)
    if fault["kind"] == "drive_fault":
        assert r.sim.drive_state(2) == "FAULT"
        assert any(
            "node 2: drive fault (statusword 0x" in m and "error code 0x2310" in m for _, m in robot.fault_log
        ), robot.fault_log
    if fault["kind"] == "emcy":
        emcy = _positions(f, lambda m: m.arbitration_id == 0x84)
        assert emcy and _halt_frames_after(f, emcy[0], ids) > emcy[0]
    if fault["kind"] == "bus_error":
        assert any(m.is_error_frame for m in f)
    assert r.sim.drive_state(1) in ("QUICK STOP ACTIVE", "SWITCH ON DISABLED")
    robot.close()  # never raises, even faulted


def test_exception_inside_a_driver_call_latches_a_fault(rig) -> None:
    """An unexpected exception inside a public call (here the kinematics) latches a fault: quick stop to every
    drive at once, and every later call refused."""
    r = rig()
    robot = r.robot
    robot.open()
    robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(FRAME_S)

    def broken(q: np.ndarray) -> np.ndarray:
        raise ZeroDivisionError("bad kinematics")

    robot.kin.forward = broken  # type: ignore[method-assign]
    k0 = len(r.drain())
    with pytest.raises(ZeroDivisionError):
        robot.pose()
    assert "ZeroDivisionError in pose(): bad kinematics" in (robot.fault() or "")
    assert robot.stop_times == [pytest.approx(r.clock.now())]
    r.clock.advance(robot.control_period_s)  # the quick stop went out at once and acts at the next SYNC
    _halt_frames_after(r.drain(), k0, robot.node_ids)
    with pytest.raises(RobotFault):
        robot.send_velocity(np.zeros(6), "ee")


def test_faulty_wrapper_injects_exceptions_without_touching_the_driver(rig) -> None:
    """``faulty`` (the spy:// idea): the wrapped canopen402 driver runs its own code path; the wrapper raises in
    pose() / send_velocity() while its fault is active, and forwards stop() and fault() untouched."""
    from usrobot.sim.faults import FaultyRobot, FaultyRobotOptions

    r = rig()
    block = {"driver": "canopen402", **r.robot.options.model_dump(mode="json", exclude_none=True)}
    opts = FaultyRobotOptions.model_validate({"wraps": block, "faults": [{"kind": "exception", "at_s": 0.1}]})
    wrapped = FaultyRobot(opts, r.robot.context)
    r.robot = wrapped  # closed by the fixture
    wrapped.open()
    assert isinstance(wrapped.inner, CANopen402Robot) and wrapped.inner.is_open
    wrapped.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.12)
    with pytest.raises(RuntimeError, match=r"canopen402 \(faulty wrapper\): injected exception in pose\(\)"):
        wrapped.pose()
    wrapped.stop()
    assert wrapped.fault() is None and wrapped.stop_times  # the driver itself saw no fault; it was stopped
    with pytest.raises(ValidationError, match=r"wraps\.joints"):
        FaultyRobotOptions.model_validate({"wraps": {**block, "joints": []}})


@pytest.mark.slow  # recovery: a fault, a reset and motion again on the bus
def test_fault_reset_is_confirmed_and_motion_resumes(rig) -> None:
    fault = {"kind": "drive_fault", "at_s": 0.1, "duration_s": 0.2, "node_id": 5}
    r = rig(sim={"faults": [fault]}, state_timeout_s=0.2)
    robot = r.robot
    robot.open()
    for _ in range(5):
        r.clock.advance(FRAME_S)
        robot.stop()
    assert "node 5" in (robot.fault() or "")
    with pytest.raises(DriverError, match=r"node 5 stuck in FAULT.*fault reset not confirmed.*0x2310"):
        robot.reset_faults()  # the fault condition is still there
    assert "node 5" in (robot.fault() or "")
    r.clock.advance(0.3)  # the fault condition is gone now
    robot.reset_faults()
    assert robot.fault() is None
    assert all(r.sim.drive_state(n) == "OPERATION ENABLED" for n in robot.node_ids)
    cws = _dedupe([cw for cw, _ in _rpdo(r.drain(), 5)])
    assert 0x80 in cws and cws[-3:] == [0x06, 0x07, 0x0F]
    T0 = robot.pose()
    robot.send_velocity(np.array([0, 0, 0.01, 0, 0, 0]), "base")
    r.clock.advance(0.1)
    assert robot.pose()[2, 3] - T0[2, 3] == pytest.approx(0.01 * (0.1 - 2 * robot.control_period_s), abs=5e-6)


@pytest.mark.slow  # a rig with a vendor EDS, opened and moved
def test_vendor_eds_file_describes_the_drives(tmp_path) -> None:
    """``eds_file``: the master takes the drives' object dictionary from an EDS (here the simulator's own)."""
    canopen.export_od(cia402.object_dictionary(1), str(tmp_path / "drive.eds"), doc_type="eds")
    r = Rig(eds_file="drive.eds", config_dir=str(tmp_path))
    try:
        r.robot.open()
        T0 = r.robot.pose()
        r.robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
        r.clock.advance(0.1)
        dz = 0.01 * (0.1 - 2 * r.robot.control_period_s)
        assert r.robot.pose()[2, 3] - T0[2, 3] == pytest.approx(dz, abs=5e-6)
    finally:
        r.close()
    bad = Rig(eds_file="missing.eds", config_dir=str(tmp_path))
    try:
        with pytest.raises(DriverError, match=r"missing\.eds"):
            bad.robot.open()
    finally:
        bad.close()


def test_units_from_the_eds_where_the_drive_lacks_the_unit_objects(tmp_path) -> None:
    """Drives without 0x60A8-0x60AA (``si_units`` off): the EDS's defaults are the units. An EDS saying rpm with a
    config in rpm opens; the same EDS with a config in counts/s is refused, naming the EDS as the source."""
    rpm = cia402.velocity_unit_code("rpm", 0)
    si = (cia402.POSITION_UNIT_INCREMENTS, rpm, cia402.acceleration_unit_code("rpm", 0))
    canopen.export_od(cia402.object_dictionary(1, si_units=si), str(tmp_path / "drive.eds"), doc_type="eds")
    joints = _joints({i: {"velocity_unit": "rpm"} for i in range(6)})
    ok = Rig(eds_file="drive.eds", config_dir=str(tmp_path), joints=joints, sim={"si_units": False, "joints": joints})
    try:
        ok.robot.open()
        assert ok.robot.fault() is None
    finally:
        ok.close()
    bad = Rig(eds_file="drive.eds", config_dir=str(tmp_path), sim={"si_units": False, "joints": joints})
    try:
        with pytest.raises(DriverError, match=r"node 1: velocity unit mismatch: the drive's 0x60A9 is rpm .*EDS"):
            bad.robot.open()
    finally:
        bad.close()


def test_emcy_while_opening_is_a_fault_once_armed(rig) -> None:
    """An EMCY sent during open (here right after the NMT start, never reset) latches the fault as soon as the
    driver is armed."""
    r = rig()

    class EmcyOnStart(can.Listener):
        def on_message_received(self, msg: can.Message) -> None:
            if msg.arbitration_id == 0 and bytes(msg.data) == bytes([0x01, 3]):
                with r.sim._lock:
                    r.sim.drive(3).send_emcy(0x4210, cia402.ERR_GENERIC | cia402.ERR_TEMPERATURE)

    watcher = can.Bus(interface="virtual", channel=r.channel)
    notifier = can.Notifier(watcher, [EmcyOnStart()], timeout=0.01)
    try:
        r.robot.open()
    finally:
        notifier.stop()
        watcher.shutdown()
    assert "node 3: EMCY 0x4210" in (r.robot.fault() or "")
    with pytest.raises(RobotFault):
        r.robot.send_velocity(np.zeros(6), "ee")


def test_refused_mode_is_an_error_at_open(rig) -> None:
    """A drive that stores 0x6060 but does not take the mode (0x6061 unchanged) is caught by the read-back."""
    r = rig(sim={"supported_modes": [3]}, state_timeout_s=0.1)
    with pytest.raises(DriverError, match=r"node 1 did not take mode of operation 9 \(0x6061 shows 0\)"):
        r.robot.open()
    assert not r.robot.is_open


def test_no_drives_is_a_clear_error() -> None:
    opts = _options(_channel(), sdo_timeout_s=0.05)
    robot = CANopen402Robot(opts, DriverContext(clock=SimClock()))
    with pytest.raises(DriverError, match="node 1: no SDO answer reading 0x1000"):
        robot.open()
    assert not robot.is_open
    robot.stop()
    robot.close()


@WALL_CLOCK
def test_wall_clock_cycle_thread_and_command_watchdog(rig) -> None:
    r = rig(clock=WallClock(), command_timeout_s=0.1, control_rate_hz=200.0, pdo_timeout_s=0.5)
    robot = r.robot
    robot.open()
    T0 = robot.pose()
    robot.send_velocity(np.array([0, 0, 0.01, 0, 0, 0]), "base")  # then nothing: the watchdog must stop it
    deadline = time.monotonic() + 3.0
    stopped = False
    while time.monotonic() < deadline and not stopped:
        time.sleep(0.05)
        vels = [v for _, v in _rpdo(r.drain(), 2)]  # shoulder lift: moves for a vertical twist
        stopped = any(v != 0 for v in vels) and vels[-1] == 0
    assert stopped
    assert robot.pose()[2, 3] > T0[2, 3]
    assert robot.fault() is None


@pytest.mark.slow  # a second of drives on the wall clock
def test_wall_clock_fault_keeps_the_drives_stopped(rig) -> None:
    # the EMCY comes 1 s after the drives started (an EMCY sent while the master is still opening is not seen:
    # under the full suite's load an open took more than the 0.3 s this test used to give it)
    r = rig(clock=WallClock(), pdo_timeout_s=0.5, sim={"faults": [{"kind": "emcy", "at_s": 1.0, "node_id": 6}]})
    robot = r.robot
    robot.open()
    assert r.clock.now() - r.sim._t0 < 1.0, "the open took longer than the fault's delay"
    deadline = time.monotonic() + 4.0
    with pytest.raises(RobotFault):  # the loop commands until the fault stops it
        while time.monotonic() < deadline:
            robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
            time.sleep(0.01)
    assert "node 6: EMCY 0x4210" in (robot.fault() or "")
    time.sleep(0.1)  # the cycle thread goes on, repeating the quick stop each period
    f = r.drain()
    k = _halt_frames_after(f, 0, robot.node_ids)
    halts = [m for m in f[k:] if m.arbitration_id == 0x202 and struct.unpack("<Hi", bytes(m.data)) == (0x02, 0)]
    assert len(halts) >= 3
    assert all(struct.unpack("<Hi", bytes(m.data))[1] == 0 for m in f[k:] if 0x200 < m.arbitration_id < 0x280)
    assert len(robot.fault_log) <= 3 and len(robot.stop_times) == 1  # a lasting condition is logged once


def test_options_are_validated() -> None:
    ch = _channel()
    with pytest.raises(ValidationError, match="simulate_drives"):  # the driver has no simulator switch
        _options(ch, simulate_drives=True)
    with pytest.raises(ValidationError, match="faults"):  # nor injected faults: those are the hardware's
        _options(ch, faults=[{"kind": "emcy", "at_s": 1.0}])
    with pytest.raises(ValidationError, match="dh has 5 rows"):
        _options(ch, dh=DH[:5])
    with pytest.raises(ValidationError):
        _options(ch, damping=float("nan"))
    with pytest.raises(ValidationError, match="node ids must be distinct"):
        _options(ch, joints=_joints({1: {"node_id": 1}}))
    with pytest.raises(ValidationError, match="outside the limits"):
        _sim_options(ch, initial_joints_deg=[0.0] * 6)
    with pytest.raises(ValidationError, match="not one of the drives"):
        _sim_options(ch, faults=[{"kind": "emcy", "at_s": 1.0, "node_id": 9}])
    ok = _sim_options(ch, faults=[{"kind": "emcy", "at_s": 1.0, "node_id": 2}, {"kind": "bus_error", "at_s": 2.0}])
    assert [f.kind for f in ok.faults] == ["emcy", "bus_error"]


# -- issue 14: the drives without their master, units, strict drives, frame order, standstill, EMCY severity --
def test_the_drives_watch_the_master(rig) -> None:
    """Each drive gets a heartbeat consumer on the master (0x1016), quick stop as its reaction to losing it
    (0x6007 = 3) and the configured quick stop option (0x605A); the master's heartbeat (0x700 + master id,
    state OPERATIONAL) comes from the control cycle, at its period of the run's clock."""
    r = rig(quick_stop_option=5, master_heartbeat_period_ms=20, master_heartbeat_timeout_ms=80)
    r.robot.open()
    assert r.clock.now() == 0.0  # opening takes no simulated time: each drive confirmed NMT start by a heartbeat
    k0 = len(r.drain())  # sent at once on the state change (as CANopenNode does), not a period later
    assert all(any(m.arbitration_id == 0x700 + n and m.data[0] == 5 for m in r.frames) for n in r.robot.node_ids)
    r.clock.advance(1.0)
    f = r.drain()
    for nid in r.robot.node_ids:
        writes = {(i, s): v for _, i, s, v in _sdo_downloads(f, nid)}
        assert writes[(0x1016, 1)] == (127 << 16) | 80
        assert writes[(0x6007, 0)] == 3 and writes[(0x605A, 0)] == 5
        assert r.sim.drive(nid).consumer == (127, 0.08)
    hb = [m for m in f[k0:] if m.arbitration_id == 0x77F]
    assert {bytes(m.data) for m in hb} == {b"\x05"}
    assert abs(len(hb) - 50) <= 1  # every 20 ms of the run's clock
    for nid in r.robot.node_ids:  # and the drives' heartbeats every heartbeat_period_ms (20) of it too
        assert abs(sum(m.arbitration_id == 0x700 + nid for m in f[k0:]) - 50) <= 1


# simulated: slow (1 s of wall time)
@pytest.mark.parametrize("clock", [pytest.param("simulated", marks=pytest.mark.slow), "wall"])
@WALL_CLOCK
def test_a_late_answer_is_a_fault_on_the_wall_clock_only(rig, clock: str) -> None:
    """Drive 4 takes 4 x pdo_timeout_s of wall time to answer one SYNC (its thread starved, as on a loaded
    machine). On the wall clock that is a late drive: the master faults (the hardware's safety check; the drive
    then answers, late, without waiting out the rest of its stall). On a
    simulated clock the simulated bus decides: the drive answered before simulated time moved on, so no fault
    (before the fix the wall-time timeout fired there too: the CAN tests failed under load)."""
    r = rig(clock=SimClock() if clock == "simulated" else WallClock(), pdo_timeout_s=0.25)
    r.robot.open()
    drive = r.sim.drive(4)
    answer = drive.on_sync
    stalled: list[float] = []
    faulted = threading.Event()  # on the wall clock the stall ends once the master has faulted (a late answer)

    def late(arrived: dict[int, bytes], overtaken: dict[int, bytes]) -> None:
        if not stalled:
            stalled.append(r.clock.now())
            faulted.wait(1.0)
        answer(arrived, overtaken)

    drive.on_sync = late  # type: ignore[method-assign]
    if clock == "simulated":
        r.robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
        r.clock.advance(0.1)
        assert stalled and r.robot.fault() is None
        assert len({d.position for d in r.sim.drives}) > 1 and r.sim.drive(4).velocity != 0.0  # it went on moving
    else:
        deadline = time.monotonic() + 5.0
        while r.robot.fault() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        faulted.set()
        assert stalled and "no TPDO within 0.25 s of SYNC" in (r.robot.fault() or "")


def test_a_drive_that_stops_answering_is_named_at_the_next_sync(rig) -> None:
    """On a simulated clock a missing TPDO is found when the simulated bus has nothing left in flight: the first
    SYNC drive 3 does not answer is a fault naming it (and only it), at that SYNC's simulated time."""
    r = rig()
    r.robot.open()
    r.clock.advance(0.05)
    r.sim.drive(3).on_sync = lambda arrived, overtaken: None  # type: ignore[method-assign]
    t0 = r.clock.now()
    r.clock.advance(0.05)
    assert "canopen402: node(s) [3]: no TPDO within" in (r.robot.fault() or "")
    assert t0 < r.robot.fault_log[0][0] <= t0 + r.robot.control_period_s + 1e-9


def _moving_rig(rig, **over: Any) -> Any:
    """An open rig whose arm moves (every joint) under a twist held by the loop."""
    r = rig(**over)
    r.robot.open()
    twist = np.array([0.02, -0.01, 0.015, 0.05, -0.04, 0.08])
    for _ in range(5):
        r.robot.send_velocity(twist, "ee")
        r.clock.sleep(FRAME_S) if isinstance(r.clock, SimClock) else time.sleep(FRAME_S)
    assert all(abs(d.velocity) > 0 for d in r.sim.drives)
    return r


def _kill_master(robot: CANopen402Robot) -> None:
    """The master dies or hangs: its cycle, and with it its heartbeat, stops; nothing else is sent."""
    robot._stop_thread.set()
    assert robot._thread is not None
    robot._thread.join()


def test_master_killed_every_drive_quick_stops_within_its_consumer_time(rig) -> None:
    """Master kill on the simulated clock: each drive quick-stops exactly when its consumer time (0x1016) has
    passed since the master's last heartbeat (0x6007 = quick stop), sends EMCY 0x8130, and decelerates on the
    quick-stop ramp (0x6085) to rest; before the fix the drives held their last velocity for ever."""
    r = _moving_rig(rig, master_heartbeat_timeout_ms=100, quick_stop_deceleration_deg_s2=720.0)
    k0 = len(r.drain())
    _kill_master(r.robot)
    t_kill = r.clock.now()
    speeds = [abs(d.target / d.units) for d in r.sim.drives]  # CSV: the velocity the last SYNC set
    for _ in range(50):
        r.clock.advance(0.01)
    f = r.drain()[k0:]
    for d, v in zip(r.sim.drives, speeds, strict=True):
        assert d.consumer_last is not None and d.consumer_last <= t_kill
        assert d.consumer_timeout_at == pytest.approx(d.consumer_last + 0.1)
        assert d.consumer_timeout_at - t_kill <= 0.1 + 1e-9
        assert d.state == "QUICK STOP ACTIVE" and d.velocity == 0.0
        decel = d.raw(0x6085) / d.units  # counts/s^2
        assert d.stopped_at - d.consumer_timeout_at == pytest.approx(v / decel, abs=1e-9)
        emcy = [m for m in f if m.arbitration_id == 0x80 + d.id]
        assert emcy and struct.unpack_from("<HB", bytes(emcy[0].data)) == (0x8130, 0x11)
    before = r.sim.positions_counts().copy()
    r.clock.advance(0.5)
    r.sim.sync()
    np.testing.assert_array_equal(r.sim.positions_counts(), before)


@WALL_CLOCK
def test_master_killed_on_the_wall_clock(rig) -> None:
    """The same with real threads and time: the drives react on their own within a firmware tick."""
    r = _moving_rig(rig, clock=WallClock(), master_heartbeat_timeout_ms=200)
    _kill_master(r.robot)
    t_kill = r.clock.now()
    deadline = t_kill + 3.0
    while any(d.stopped_at is None for d in r.sim.drives) and r.clock.now() < deadline:
        time.sleep(0.01)
    for d in r.sim.drives:
        assert d.consumer_timeout_at is not None and d.consumer_timeout_at - t_kill <= 0.2 + 1e-6
        assert d.state == "QUICK STOP ACTIVE" and d.stopped_at is not None
        assert d.stopped_at - t_kill <= 0.2 + 0.1  # consumer time, then the ramp (a few ms at these speeds)


def test_a_velocity_unit_mismatch_is_refused_at_open(rig) -> None:
    """Drive 3 works in rpm (0x60A9 = 0x00B44700), the config says counts/s: refused before anything moves
    (before the fix, 0x60FF went out in counts/s: 2184 times too fast on a 17-bit encoder)."""
    r = rig(sim={"joints": _joints({2: {"velocity_unit": "rpm"}})})
    with pytest.raises(DriverError) as info:
        r.robot.open()
    msg = str(info.value)
    assert "node 3: velocity unit mismatch: the drive's 0x60A9 is rpm (0x00B44700, drive)" in msg
    assert "joints.2.velocity_unit is counts_per_s" in msg and "\n" not in msg
    assert not r.robot.is_open
    assert not any(0x200 < m.arbitration_id < 0x280 for m in r.drain())  # no RPDO: nothing was enabled


def test_an_acceleration_unit_mismatch_is_refused_at_open(rig) -> None:
    """Drive 2 reports its ramps' unit 0x60AA as something else than the counts/s^2 usrobot writes 0x6083-0x6085
    in: refused before anything moves (a quick-stop ramp in the wrong unit can be far too soft or too hard)."""
    other = 0x00B40300  # not the counts/s^2 of the config's counts_per_s
    r = rig(sim={"joints": _joints({1: {"acceleration_unit_code": other}})})
    with pytest.raises(DriverError) as info:
        r.robot.open()
    msg = str(info.value)
    assert f"node 2: acceleration unit mismatch: the drive's 0x60AA is 0x{other:08X} (drive)" in msg
    assert "0x6083-0x6085" in msg and "\n" not in msg
    assert not r.robot.is_open
    assert not any(0x200 < m.arbitration_id < 0x280 for m in r.drain())  # no RPDO: nothing was enabled


@pytest.mark.slow  # a rig in other units, opened and moved
def test_rpm_drives_get_rpm_and_their_ramps_in_rpm_per_s(rig) -> None:
    """Drives in 0.001 rpm: target velocities and the ramps go out in that unit, and the arm moves as commanded."""
    joints = _joints({i: {"velocity_unit": "rpm", "velocity_unit_exponent": -3} for i in range(6)})
    r = rig(joints=joints, sim={"joints": joints}, quick_stop_deceleration_deg_s2=720.0)
    robot = r.robot
    robot.open()
    writes = {(i, s): v for _, i, s, v in _sdo_downloads(r.drain(), 1)}
    assert writes[(0x6085, 0)] == round(720 / 360 * GEAR * 60 * 1000)  # joint 2 rev/s^2 = motor 12000 rpm/s
    T0 = robot.pose()
    robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.2)
    np.testing.assert_allclose(robot.pose()[:3, 3] - T0[:3, 3], [0, 0, 0.01 * (0.2 - 2 * robot.control_period_s)],
                               atol=5e-6)  # fmt: skip
    qd = robot.last_command.qd_rad_s
    sent = [v for _, v in (_rpdo(r.drain(), nid)[-1] for nid in robot.node_ids)]
    np.testing.assert_allclose(sent, np.rint(qd * robot._cpr * 60 / CPR * 1000), atol=0.5)


def test_profile_velocity_ramps_go_out_in_the_drives_unit(rig) -> None:
    """In profile velocity mode the profile acceleration and deceleration (0x6083, 0x6084) are written in the
    drive's unit too (before the fix: counts/s^2 whatever the drive's unit)."""
    joints = _joints({i: {"velocity_unit": "rpm", "velocity_unit_exponent": -3} for i in range(6)})
    r = rig(joints=joints, sim={"joints": joints}, mode=3, profile_acceleration_deg_s2=360.0)
    r.robot.open()
    writes = {(i, s): v for _, i, s, v in _sdo_downloads(r.drain(), 1)}
    want = round(360 / 360 * GEAR * 60 * 1000)  # joint 1 rev/s^2 = motor GEAR * 60 rpm/s, in 0.001 rpm/s
    assert writes[(0x6083, 0)] == want and writes[(0x6084, 0)] == want
    assert writes[(0x6060, 0)] == 3


def test_units_the_drive_does_not_report_cannot_be_assumed(rig) -> None:
    """A drive without 0x60A9 (nor an EDS saying it): only counts/s can be assumed; rpm is refused."""
    joints = _joints({0: {"velocity_unit": "rpm"}})
    r = rig(joints=joints, sim={"si_units": False, "joints": joints})
    with pytest.raises(DriverError, match=r"node 1 does not report its velocity unit .*only counts_per_s"):
        r.robot.open()
    ok = rig(sim={"si_units": False})
    ok.robot.open()
    assert ok.robot.fault() is None


def test_an_encoder_resolution_mismatch_is_refused(rig) -> None:
    r = rig(sim={"joints": _joints({4: {"counts_per_rev": 4096}})})
    match = r"node 5: encoder resolution 0x608F is 4096/1 counts per motor turn \(drive\), but joints\.4\."
    with pytest.raises(DriverError, match=match):
        r.robot.open()


def test_the_drives_are_set_up_at_once_and_the_first_error_is_the_lowest_node(rig) -> None:
    """Each drive's SDO set-up waits for its own answers, not for the other drives': their transfers interleave on
    the bus. With two drives refusing, the error is the lower node's (as when they were set up in turn), and every
    set-up has ended before the driver gives up (nothing of it is left on the bus after open returned)."""
    r = rig()
    r.robot.open()
    frames = r.drain()
    requests = [(k, m.arbitration_id - 0x600) for k, m in enumerate(frames) if 0x601 <= m.arbitration_id <= 0x606]
    first = {nid: min(k for k, n in requests if n == nid) for nid in range(1, 7)}
    last = {nid: max(k for k, n in requests if n == nid) for nid in range(1, 7)}
    assert all(first[nid] < last[1] for nid in range(2, 7))  # every drive started before node 1 was done
    assert [n for _, n in requests].count(1) == len(requests) // 6  # the same set-up for each drive
    r.robot.close()

    bad = rig(sim={"joints": _joints({1: {"counts_per_rev": 4096}, 4: {"counts_per_rev": 4096}})})
    with pytest.raises(DriverError, match=r"node 2: encoder resolution 0x608F is 4096/1"):
        bad.robot.open()
    n_frames = len(bad.drain())
    time.sleep(0.05)
    assert len(bad.drain()) == n_frames  # no set-up went on after open raised


def test_the_strict_drive_refuses_what_demanding_hardware_refuses(rig) -> None:
    """The strict double: TPDO COB-IDs allowing RTR refused (abort 0x06090030), no PDO 3/4 (0x06020000), a slow
    mode switch; the driver opens on it (before the fix it wrote bit 30 clear and disabled PDO 3/4: refused)."""
    r = rig(sim={"pdos": 2, "refuse_rtr_tpdo": True, "mode_switch_s": 0.05})
    net = canopen.Network(can.Bus(interface="virtual", channel=r.channel))
    net.NOTIFIER_CYCLE = 0.01  # the test's own SDO client: its notifier stops in 10 ms, not python-canopen's 1 s
    net.connect()
    try:
        node = net.add_node(1, cia402.object_dictionary(1))
        with pytest.raises(canopen.sdo.SdoAbortedError) as refused:
            node.sdo.download(0x1800, 1, struct.pack("<I", 0x181 | 1 << 31))  # invalid, but RTR allowed
        assert refused.value.code == 0x06090030
        with pytest.raises(canopen.sdo.SdoAbortedError) as missing:
            node.sdo.upload(0x1402, 1)
        assert missing.value.code == 0x06020000
    finally:
        net.disconnect()
    k0 = len(r.drain())
    t0 = time.monotonic()
    r.robot.open()
    assert time.monotonic() - t0 >= 0.05  # 0x6061 showed the new mode only after the switch time
    f = r.drain()[k0:]
    for nid in r.robot.node_ids:
        tpdo_cobs = [v for _, i, s, v in _sdo_downloads(f, nid) if (i, s) == (0x1800, 1)]
        assert tpdo_cobs and all(v & 1 << 30 for v in tpdo_cobs)
    r.robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.1)
    assert r.robot.fault() is None


def test_a_sync_overtaking_the_rpdos_does_not_split_the_joints(rig) -> None:
    """An adapter with 3 transmit mailboxes: a SYNC queued with the RPDOs wins arbitration over the last two. The
    RPDOs go out right after the TPDOs, a period before the next SYNC, so every joint takes its new velocity at
    the same SYNC (before the fix joints 5 and 6 ran one cycle behind)."""
    r = rig(sim={"adapter_tx_mailboxes": 3})
    r.robot.open()
    t0 = r.clock.now()
    r.robot.send_velocity(np.array([0.01, 0.0, 0.0, 0.0, 0.05, 0.0]), "ee")
    r.clock.advance(0.1)
    r.robot.stop()
    r.clock.advance(0.1)
    starts = {min(t for t, v in d.target_changes if t > t0 and v != 0) for d in r.sim.drives}
    stops = {max(t for t, v in d.target_changes if v == 0) for d in r.sim.drives}
    assert len(starts) == 1 and len(stops) == 1, (starts, stops)


def test_close_finds_standstill_despite_encoder_jitter(rig) -> None:
    """Encoders jitter by +-2 counts: close still sees the arm at rest within a few cycles and shuts down (before
    the fix it waited for two bit-identical samples, which never come, for the whole state_timeout_s)."""
    r = rig(sim={"position_noise_counts": 2}, state_timeout_s=2.0)
    r.robot.open()
    r.robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.1)
    r.robot.stop()
    r.robot.close()
    f = r.drain()
    rpdo2 = _positions(f, lambda m: m.arbitration_id == 0x202)
    moving = max(k for k in rpdo2 if struct.unpack("<Hi", bytes(f[k].data))[1])
    shutdown = min(k for k in rpdo2 if k > moving and f[k].data[0] == 0x06)
    syncs = [k for k in _positions(f, lambda m: m.arbitration_id == 0x80) if moving < k < shutdown]
    assert len(syncs) <= 12, len(syncs)  # 5 samples within the tolerance, and the ramp of a CSV drive is instant


@pytest.mark.slow  # a motion of the rig on the bus
def test_a_warning_emcy_does_not_stop_the_arm(rig) -> None:
    """An EMCY whose error register lacks the generic error bit (a temperature warning, 0x08) is logged as a
    warning; the arm goes on (before the fix every EMCY latched a fault); an error EMCY still stops it."""
    r = rig(sim={"faults": [{"kind": "emcy_warning", "at_s": 0.1, "node_id": 4},
                            {"kind": "emcy", "at_s": 0.5, "node_id": 2}]})  # fmt: skip
    robot = r.robot
    robot.open()
    T0 = robot.pose()
    for _ in range(10):
        robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
        r.clock.advance(FRAME_S)
    assert robot.fault() is None
    assert [m for _, m in robot.warnings] == ["node 4: EMCY 0x4210 (Temperature), error register 0x08"]
    assert robot.pose()[2, 3] - T0[2, 3] > 0.003
    with pytest.raises(RobotFault, match=r"node 2: EMCY 0x4210 .*error register 0x09"):
        for _ in range(10):
            r.clock.advance(FRAME_S)
            robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")


@pytest.mark.parametrize(
    ("code", "register", "error"),
    [(0x4210, 0x08, False), (0x4210, 0x09, True), (0x2310, 0x03, True), (0x8130, 0x10, True), (0x0000, 0x00, False),
     (0xFF01, 0x80, False), (0xFF01, 0x81, True)],
)  # fmt: skip
def test_emcy_severity(code: int, register: int, error: bool) -> None:
    assert cia402.emcy_is_error(code, register) is error


def _dictionary_snapshot(od: canopen.ObjectDictionary) -> list[tuple[Any, ...]]:
    """Every variable of a dictionary with every attribute a node could change (its parent aside)."""
    out = []
    for obj in od.values():
        members = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.values())
        out += [(v.index, v.subindex, *sorted((k, repr(a)) for k, a in vars(v).items() if k != "parent"))
                for v in members]  # fmt: skip
    return out


@pytest.mark.slow  # twelve rigs opened, moved, faulted and closed
def test_shared_dictionaries_are_per_node_and_left_unchanged(rig) -> None:
    """The driver's built-in dictionary and the simulated drives' are built once per node id and description
    (``cia402.shared_object_dictionary``): each node has its own, the same as a fresh build, and opening, moving,
    faulting and closing the arm changes nothing in them (a later run's nodes read the same description)."""
    r = rig(sim={"faults": [{"kind": "drive_fault", "at_s": 0.3, "node_id": 2}]})
    drives = {d.id: d.node.object_dictionary for d in r.sim.drives}
    before = {nid: _dictionary_snapshot(od) for nid, od in drives.items()}
    r.robot.open()
    master = {n.id: n.object_dictionary for n in r.robot._nodes}
    assert len({id(od) for od in [*master.values(), *drives.values()]}) == 12  # no two nodes share one
    master_before = {nid: _dictionary_snapshot(od) for nid, od in master.items()}
    assert master_before[3] == _dictionary_snapshot(cia402.object_dictionary(3))
    assert master_before[3] != master_before[4]  # node-id relative defaults (COB-IDs)
    r.robot.send_velocity(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0]), "base")
    r.clock.advance(0.5)
    assert "node 2" in (r.robot.fault() or "")
    r.robot.close()
    assert {nid: _dictionary_snapshot(od) for nid, od in drives.items()} == before
    assert {nid: _dictionary_snapshot(od) for nid, od in master.items()} == master_before
    again = rig()
    assert again.sim.drive(3).node.object_dictionary is drives[3]


def test_a_frame_copy_is_the_message_python_can_makes() -> None:
    """What the virtual bus hands every other bus (``copy.deepcopy`` of a ``cia402.Frame``) is field for field the
    ``can.Message`` python-can's constructor makes from the same values, with its own data buffer."""
    import copy

    fields = [name for name in can.Message.__slots__ if name != "__weakref__"]
    frames = [
        cia402.Frame(arbitration_id=0x201, is_extended_id=False, data=b"\x0f\x00\x10\x27\x00\x00"),
        cia402.Frame(arbitration_id=0x80, is_extended_id=False, data=b""),
        cia402.Frame(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, channel="vcan0"),
        cia402.Frame(arbitration_id=0x1ABCDE, is_extended_id=True, data=[1, 2, 3], channel=3, timestamp=12.5,
                     is_rx=False, is_error_frame=True),
    ]  # fmt: skip
    for f in frames:
        c = copy.deepcopy(f)
        want = can.Message(**{k: getattr(f, k) for k in fields})
        assert type(c) is can.Message
        assert [getattr(c, k) for k in fields] == [getattr(want, k) for k in fields]
        assert c.data is not f.data
