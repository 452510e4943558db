"""``configs/sim_can.yaml``: the default simulated task run through the ``canopen402`` arm over CAN frames.

The config is loaded as a lab would use it (only the virtual channel name is made unique per test), then run
by the same code paths as ``usrobot servo`` / ``usrobot run``: the ``sim`` world starts the simulated drives
(``sim.can_drives``), the ``canopen402`` driver talks to them as to hardware. A bus monitor (a second
``can.Bus`` on that channel) records every frame of the servo run; the frames are decoded by hand,
independently of canopen.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml
from margins import Z_MAX, calibration_z, campaign_truth, within
from usrobot.drivers.canopen402 import CANopen402Robot

from usrobot import cli
from usrobot.cia402 import decode_statusword
from usrobot.config import RunConfig, parse_config
from usrobot.interfaces import DriverContext
from usrobot.servo.result import ServoResult
from usrobot.servo.run import run_servo_command
from usrobot.sim.clock import SimClock
from usrobot.sim.world import SimWorldOptions

pytestmark = [pytest.mark.slow, pytest.mark.closed_loop]  # end to end: not in the quick loop (pytest -m 'not slow')

REPO = Path(__file__).resolve().parents[1]
SIM_YAML = REPO / "configs" / "sim.yaml"
SIM_CAN_YAML = REPO / "configs" / "sim_can.yaml"

#: A short campaign: targets around the start image, 8-10 deg rotations about one axis each (x, y, beam
#: axis), which condition the solve far better than mixed tilts of the same size (condition number ~36).
CAMPAIGN_POSES = [
    ((290, 420), (0, 0, 0)),
    ((260, 380), (8, 0, 0)),
    ((260, 460), (0, 8, 0)),
    ((330, 460), (-8, 0, 0)),
    ((330, 380), (0, -8, 0)),
    ((290, 420), (0, 0, 10)),
]


def _yaml(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())


def _can_data(**top: Any) -> dict[str, Any]:
    """configs/sim_can.yaml as a mapping, on a fresh virtual channel, with top-level blocks replaced."""
    data = _yaml(SIM_CAN_YAML)
    channel = f"usrobot-sim-can-test-{uuid.uuid4().hex[:10]}"
    data["robot"]["channel"] = data["sim"]["can_drives"]["channel"] = channel
    data.update(top)
    return data


def _config(data: dict[str, Any], path: Path) -> RunConfig:
    return parse_config(data, str(path))


def test_sim_can_is_sim_yaml_with_the_can_arm_at_the_same_start() -> None:
    can_data, sim_data = _yaml(SIM_CAN_YAML), _yaml(SIM_YAML)
    assert can_data["robot"]["driver"] == "canopen402" and sim_data["robot"]["driver"] == "sim"
    drives = can_data["sim"].pop("can_drives")
    assert {k: v for k, v in can_data.items() if k != "robot"} == {k: v for k, v in sim_data.items() if k != "robot"}
    # the simulated hardware is the arm the robot block describes, on its channel (YAML anchors)
    robot_block = can_data["robot"]
    assert (drives["channel"], drives["joints"], drives["dh"]) == (
        robot_block["channel"], robot_block["joints"], robot_block["dh"]
    )
    cfg = _config(_can_data(), SIM_CAN_YAML)
    spec = cfg.drivers["robot"]
    assert spec.options.interface == "virtual"
    robot = CANopen402Robot(spec.options, DriverContext(clock=SimClock(), config_dir=str(REPO / "configs")))
    T0 = robot.kin.forward(np.deg2rad(cfg.world.options.can_drives.initial_joints_deg))
    for start in (cfg.world.options.start_pose.matrix(), SimWorldOptions().start_pose.matrix()):
        np.testing.assert_allclose(T0[:3, 3], start[:3, 3], atol=5e-6)
        np.testing.assert_allclose(T0[:3, :3], start[:3, :3], atol=1e-9)


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


@pytest.fixture(scope="module")
def servo_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The ``servo:`` task of configs/sim.yaml and of configs/sim_can.yaml (bus monitored), as ``usrobot servo``."""
    out = tmp_path_factory.mktemp("servo")
    sim = run_servo_command(_config(_yaml(SIM_YAML), SIM_YAML), out / "sim", plots=False)
    cfg = _config(_can_data(), SIM_CAN_YAML)
    monitor = can.Bus(interface="virtual", channel=cfg.drivers["robot"].options.channel)
    try:
        res = run_servo_command(cfg, out / "can", plots=False)
        frames = _drain(monitor)
    finally:
        monitor.shutdown()
    return {"sim": sim, "can": res, "cfg": cfg, "frames": frames, "out": out}


@pytest.mark.slow
def test_servo_over_can_converges_like_the_sim_robot(servo_runs: dict[str, Any]) -> None:
    sim: ServoResult = servo_runs["sim"]
    res: ServoResult = servo_runs["can"]
    assert sim.converged, sim.message
    assert res.converged, res.message
    tol = servo_runs["cfg"].servo.convergence
    assert res.final_error_px <= tol.tolerance_px and res.final_theta_u_deg <= tol.theta_u_tolerance_deg
    # the arm over CAN (commands on the SYNC grid, positions read back through the drives) takes another path to
    # the same end: 0.28 s (7 frames) apart in time to converge over the kernels; 3 s of frames allowed
    within("time to converge CAN - sim (s)", abs(res.time_to_converge_s - sim.time_to_converge_s), 3.0)
    within("iterations CAN - sim", abs(res.iterations - sim.iterations), 75)  # 3 s of frames at 25 Hz
    summary = json.loads((servo_runs["out"] / "can" / "summary.json").read_text())
    assert summary["converged"] and summary["simulated_time_s"] == pytest.approx(res.stop_time_s, abs=0.1)


@pytest.mark.slow
def test_frames_on_the_bus_follow_cia402_during_the_servo_run(servo_runs: dict[str, Any]) -> None:
    opts = servo_runs["cfg"].drivers["robot"].options
    ids = [j.node_id for j in opts.joints]
    rpdo_ids, tpdo_ids = [0x200 + n for n in ids], [0x180 + n for n in ids]
    frames: list[can.Message] = servo_runs["frames"]
    assert not any(m.is_error_frame for m in frames)
    assert not any(0x81 <= m.arbitration_id <= 0xFF for m in frames)  # no EMCY
    # NMT start of every node (0x01, id), each once, and the NMT stop at close (0x02, id)
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == 0]
    assert sorted(d for d in nmt if d[0] == 0x01) == [bytes([0x01, n]) for n in ids]
    assert sorted(d for d in nmt if d[0] == 0x02) == [bytes([0x02, n]) for n in ids]
    # the process data between two SYNCs, as CiA 301 and the driver's cycle demand it and no more (on a real bus the
    # TPDOs of different nodes come in any order, among other frames, by arbitration and by when each is ready)
    pdo = [m for m in frames if m.arbitration_id in (0x80, *rpdo_ids, *tpdo_ids)]
    syncs = [k for k, m in enumerate(pdo) if m.arbitration_id == 0x80]
    assert all(len(pdo[k].data) == 0 for k in syncs)
    sets = []
    for a, b in itertools.pairwise(syncs):
        cycle = [m.arbitration_id for m in pdo[a + 1 : b]]
        # transmission type 1: every node answers every SYNC with exactly one TPDO, before the next SYNC
        assert sorted(c for c in cycle if c in tpdo_ids) == tpdo_ids
        # synchronous RPDOs act at the next SYNC whatever their order: whole sets, as many to every node
        counts = {c: cycle.count(c) for c in rpdo_ids}
        assert len(set(counts.values())) == 1, counts
        sets.append(counts[rpdo_ids[0]])
        if sets[-1]:  # the cycle commands from the positions just measured: each node's last RPDO after the TPDOs
            last_tpdo = max(k for k, c in enumerate(cycle) if c in tpdo_ids)
            assert all(max(k for k, c in enumerate(cycle) if c == r) > last_tpdo for r in rpdo_ids)
    # one set per cycle, but none at the end of enabling, one more for each stop() (zero velocity sent at once:
    # at the end of the task and when the run closes) and for the shutdown at close
    assert sum(k != 1 for k in sets) <= 4 and set(sets) <= {0, 1, 2, 3}
    # the cycle ran at control_rate_hz of the simulated clock for the whole task, whatever the machine's speed
    # (plus the SYNCs of the enable steps at open and of the standstill wait and shutdown at close)
    res: ServoResult = servo_runs["can"]
    assert 0 <= len(syncs) - res.stop_time_s * opts.control_rate_hz <= 20
    rpdo = {i: [struct.unpack("<Hi", bytes(m.data)) for m in pdo if m.arbitration_id == 0x200 + i] for i in ids}
    tpdo = {i: [struct.unpack("<Hi", bytes(m.data)) for m in pdo if m.arbitration_id == 0x180 + i] for i in ids}
    for joint, q0_deg in zip(opts.joints, servo_runs["cfg"].world.options.can_drives.initial_joints_deg, strict=True):
        nid = joint.node_id
        # controlwords: shutdown -> switch on -> enable operation, held through the run, shutdown at close
        assert [cw for cw, _ in itertools.groupby(cw for cw, _ in rpdo[nid])] == [0x06, 0x07, 0x0F, 0x06]
        states = [s for s, _ in itertools.groupby(decode_statusword(sw) for sw, _ in tpdo[nid])]
        if states[0] == "SWITCH ON DISABLED":  # this drive's first step came a SYNC later: the SYNC overtook it
            states = states[1:]
        assert states == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "READY TO SWITCH ON"]
        # the run moved the joint by target velocities, and ended at zero velocity before the shutdown
        velocities = [v for cw, v in rpdo[nid] if cw == 0x0F]
        assert any(v != 0 for v in velocities) and velocities[-1] == 0
        # position actual in counts, through the config's encoder, gear and direction: the power-up angle
        counts_per_deg = joint.direction * joint.counts_per_rev * joint.gear_ratio / 360.0
        assert tpdo[nid][0][1] / counts_per_deg == pytest.approx(q0_deg, abs=1e-3)
        positions = {p for _, p in tpdo[nid]}
        assert len(positions) > 10
    # heartbeats of every node: boot-up, pre-operational, operational, stopped (after the NMT stop)
    for nid in ids:
        hb = [m.data[0] for m in frames if m.arbitration_id == 0x700 + nid]
        assert [s for s, _ in itertools.groupby(hb)] == [0x00, 0x7F, 0x05, 0x04]


@pytest.mark.slow
def test_campaign_over_can(tmp_path: Path) -> None:
    """``usrobot run`` on configs/sim_can.yaml with a short campaign: every pose converges over CAN and the
    calibration is recovered from the paper's rough guess."""
    campaign = {
        "poses": [{"target_px": {"row": r, "col": c}, "theta_u_deg": list(tu)} for (r, c), tu in CAMPAIGN_POSES],
        "hold_frames": 5,
        "verification": {"enabled": False},
        "validation": {"enabled": False},
    }
    cfg_file = tmp_path / "sim_can_short.yaml"
    cfg_file.write_text(yaml.safe_dump(_can_data(campaign=campaign)))
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg_file), "--out", str(out), "--quiet"]) == 0
    samples = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    assert [s["pose_index"] for s in samples] == list(range(len(CAMPAIGN_POSES)))
    assert not (out / "failures.jsonl").exists() or not (out / "failures.jsonl").read_text().strip()
    summary = json.loads((out / "campaign_summary.json").read_text())
    assert summary["n_samples"] == len(CAMPAIGN_POSES)
    err = summary["error_vs_truth"]
    # the rough guess is 37 mm, 5 deg and 64 % (Sx) off; the sim robot recovers these poses to about 0.15 mm,
    # 1 deg, 0.3 %: the arm over CAN must do as well (small rotations leave the orientation the weakest: its 6
    # samples state 0.6 mm and 0.7 deg of 1-sigma, and the error is 0.03 mm, 0.09 deg), and be honest about it
    for k, bound in {"translation_mm": 1.0, "rotation_deg": 2.0, "sx_percent": 1.0, "sy_percent": 1.0}.items():
        within(f"CAN campaign error {k}", err[k], bound)
    for k, z in calibration_z(json.loads((out / "calibration.json").read_text()), campaign_truth(out)).items():
        within(f"|error| / sigma {k}", abs(z), Z_MAX, "the stated uncertainty is honest")
    assert math.isfinite(summary["campaign_simulated_time_s"])
