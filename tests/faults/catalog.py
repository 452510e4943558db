"""The fault catalogue of issue 8: every fault the fault matrix injects, where, and what the policy says must happen;
the configs the runs use (``configs/sim.yaml`` made brisk, the short campaign, the CAN arm)."""

from __future__ import annotations

import copy
import math
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]

#: joint angles that put the UR5e flange of the CAN arm at the sim start pose (0.30, 0, 0.20) m, identity
CAN_Q0_DEG = [26.381, -131.167, -125.762, 166.929, 90.0, 63.619]
#: the short campaign: targets and orientations that converge within a few simulated seconds each
CAMPAIGN_POSES = [
    ((144, 384), (0, 3, 5)),
    ((200, 320), (3, 0, -4)),
    ((260, 450), (-3, 2, 0)),
    ((300, 350), (2, -3, 4)),
    ((180, 460), (-2, -2, -5)),
    ((240, 300), (4, 3, 2)),
]
#: where the fault starts during a servo task (simulated s after the drivers opened)
SERVO_FAULT_AT_S = 1.0
#: wall-time pause per frame from the onset of a CAN heartbeat loss: the heartbeat timeout runs on wall time
#: (bus traffic is real even on a simulated clock), so the simulated run must not end before it can expire
HEARTBEAT_THROTTLE_S = 0.02
#: transient faults ridden through in one campaign (``recovered_campaign``), each at its own simulated time
RIDE_THROUGH_AT_S = {
    "dropped frames (0.1 s)": 1.0,
    "late frames (0.3 s late, 0.2 s)": 4.5,
    "blank frames (0.1 s)": 7.5,
    "noise burst (0.4 s)": 10.5,
    "third bright blob (1 s)": 13.5,
    "command latency spike (+0.2 s for 0.3 s)": 16.5,
}


@dataclass(frozen=True)
class Fault:
    """One row of the matrix: the fault, where it is injected, and what the policy says must happen."""

    name: str
    #: "image_source", "robot", "switch" (sim enable switch), "serial" (serial switch on loop://), "can"
    where: str
    spec: dict[str, Any]
    #: transient: the run must ride it through ("recovered"); else the stop reason of the servo task
    reason: str
    #: exit code of ``usrobot run`` (campaign level)
    exit_code: int
    #: regular expression the stop message must match (terminal faults)
    message: str = ""
    #: a ridden-through fault the loop must still react to with a zero-velocity command (lost frames)
    stops: bool = True

    @property
    def recovers(self) -> bool:
        return self.reason == "recovered"

    @property
    def driver(self) -> str:
        """Which driver shows the fault: "source", "robot" or "switch"."""
        return {"image_source": "source", "robot": "robot", "can": "robot"}.get(self.where, "switch")


FAULTS: list[Fault] = [
    Fault("dropped frames (0.1 s)", "image_source", {"kind": "drop_frames", "duration_s": 0.1}, "recovered", 0),
    Fault(
        "dropped frames (for good)",
        "image_source",
        {"kind": "drop_frames"},
        "image_source",
        4,
        r"image lost for 6 frames: .*dropped frames",
    ),
    Fault(
        "late frames (0.3 s late, 0.2 s)",
        "image_source",
        {"kind": "late_frames", "duration_s": 0.2, "magnitude": 0.3},
        "recovered",
        0,
    ),
    Fault(
        "late frames (1 s late, for good)",
        "image_source",
        {"kind": "late_frames", "magnitude": 1.0},
        "image_source",
        4,
        r"image lost for 6 frames: .*late frame",
    ),
    Fault("blank frames (0.1 s)", "image_source", {"kind": "blank_frames", "duration_s": 0.1}, "recovered", 0),
    Fault(
        "blank frames (for good)",
        "image_source",
        {"kind": "blank_frames"},
        "features_lost",
        1,
        r"wire sections lost for 6 frames \(found 0\)",
    ),
    Fault(
        "noise burst (0.4 s)",
        "image_source",
        {"kind": "noise_burst", "duration_s": 0.4},
        "recovered",
        0,
        stops=False,
    ),
    Fault(
        "third bright blob (1 s)",
        "image_source",
        {"kind": "third_blob", "duration_s": 1.0},
        "recovered",
        0,
        stops=False,
    ),
    Fault("image source dies", "image_source", {"kind": "source_dies"}, "image_source", 4, "image source died"),
    Fault(
        "exception in grab()",
        "image_source",
        {"kind": "exception"},
        "exception",
        7,
        r"RuntimeError: .*injected exception in grab\(\)",
    ),
    Fault("robot disconnect", "robot", {"kind": "disconnect"}, "robot_fault", 3, "connection lost"),
    Fault("protective stop", "robot", {"kind": "protective_stop"}, "robot_fault", 3, "protective stop"),
    Fault(
        "command latency spike (+0.2 s for 0.3 s)",
        "robot",
        {"kind": "latency_spike", "duration_s": 0.3, "magnitude": 0.2},
        "recovered",
        0,
        stops=False,
    ),
    Fault(
        "pose-measurement dropout (0.1 s)",
        "robot",
        {"kind": "pose_dropout", "duration_s": 0.1},
        "robot_fault",
        3,
        "pose measurement dropout",
    ),
    Fault(
        "exception in a robot call",
        "robot",
        {"kind": "exception"},
        "exception",
        7,
        r"RuntimeError: .*injected exception in pose\(\)",
    ),
    Fault("enable switch released (sim)", "switch", {"kind": "release"}, "switch_released", 3, r"released at"),
    Fault("enable switch line lost (sim)", "switch", {"kind": "port_lost"}, "switch_released", 3, r"line lost"),
    Fault(
        "exception in the switch (sim)",
        "switch",
        {"kind": "exception"},
        "exception",
        7,
        r"RuntimeError: .*injected exception in held\(\)",
    ),
    Fault(
        "enable switch released (serial, CTS)",
        "serial",
        {"kind": "release"},
        "switch_released",
        3,
        r"serial switch on loop://: released \(CTS line dropped\)",
    ),
    Fault(
        "serial port lost",
        "serial",
        {"kind": "port_lost"},
        "switch_released",
        3,
        r"serial switch: port loop:// lost",
    ),
    Fault(
        "CAN heartbeat loss",
        "can",
        {"kind": "heartbeat_loss", "node_id": 3},
        "robot_fault",
        3,
        r"node 3: heartbeat lost",
    ),
    Fault("CAN EMCY", "can", {"kind": "emcy", "node_id": 4}, "robot_fault", 3, r"node 4: EMCY 0x4210"),
    Fault("CAN drive fault", "can", {"kind": "drive_fault", "node_id": 2}, "robot_fault", 3, r"node 2: EMCY 0x2310"),
    Fault("CAN bus error", "can", {"kind": "bus_error"}, "robot_fault", 3, r"bus error"),
    Fault(
        "exception in a CAN driver call",
        "can",
        {"kind": "exception"},  # by the faulty wrapper around canopen402 (the spy:// idea), not by the driver
        "exception",
        7,
        r"RuntimeError: canopen402 \(faulty wrapper\): injected exception in pose\(\)",
    ),
]
BY_NAME = {f.name: f for f in FAULTS}


# -- configs ---------------------------------------------------------------------------------------------
def base_config() -> dict[str, Any]:
    """``configs/sim.yaml`` with its scanner's offset known, a livelier gain and 1.5 px / 1 deg tolerance (poses
    of a few simulated s), the short campaign, and as ``servo:`` task its first pose."""
    from usrobot.config import read_yaml

    d = read_yaml(REPO / "configs" / "sim.yaml")
    # the world's scanner latency known (as measured by usrobot latency): no temporal phase before the poses,
    # whose timeline the faults' onsets are set on
    d["image_source"]["time_offset_s"] = -d["image_source"]["scanner_latency_s"]
    d["servo"]["gain"] = {
        "kind": "adaptive",
        "lambda": 0.5,
        "gain_at_zero": 2.0,
        "gain_at_infinity": 0.8,
        "slope_at_zero": 20,
    }
    d["servo"]["convergence"] = {"tolerance_px": 1.5, "theta_u_tolerance_deg": 1.0, "hold_frames": 3}
    d["servo"]["timeout_s"] = 30
    (row, col), tu = CAMPAIGN_POSES[0]
    d["servo"]["target_px"] = {"row": row, "col": col}
    d["servo"]["theta_u_deg"] = list(tu)
    d["campaign"] = campaign_block()
    return d


def use_can_arm(d: dict[str, Any], faults: list[dict[str, Any]]) -> None:
    """Replace the sim arm of config ``d`` by the CAN arm: the canopen402 robot block and, in the sim world, its
    simulated drives on the same fresh channel with the hardware ``faults``; an ``exception`` fault goes to the
    faulty wrapper around the driver instead."""
    robot = can_robot_block()
    wrapper = [f for f in faults if f["kind"] == "exception"]
    d["robot"] = {"driver": "faulty", "wraps": robot, "faults": wrapper} if wrapper else robot
    d["sim"]["can_drives"] = {
        "channel": robot["channel"],
        "joints": robot["joints"],
        "dh": robot["dh"],
        "initial_joints_deg": CAN_Q0_DEG,
        "faults": [f for f in faults if f["kind"] != "exception"],
    }


def can_robot_block() -> dict[str, Any]:
    """A UR5e of six CiA 402 drives on a fresh virtual CAN channel (the drives: ``use_can_arm``)."""
    from usrobot.kinematics import UR5E_DH

    joints = [
        {
            "node_id": i + 1,
            "counts_per_rev": 131072,
            "gear_ratio": 101,
            "direction": 1 if i % 2 == 0 else -1,
            "min_position_deg": q - 90.0,
            "max_position_deg": q + 90.0,
            "max_velocity_deg_s": 60.0,
        }
        for i, q in enumerate(CAN_Q0_DEG)
    ]
    dh = [{"a_m": lk.a_m, "d_m": lk.d_m, "alpha_deg": math.degrees(lk.alpha_rad)} for lk in UR5E_DH]
    return {
        "driver": "canopen402",
        "interface": "virtual",
        "channel": f"usrobot-fm-{uuid.uuid4().hex[:10]}",
        "control_rate_hz": 250,
        "heartbeat_period_ms": 50,
        # wall-time timeouts, generous for a loaded machine (a simulated clock waits for the cycle, not for them)
        "heartbeat_timeout_s": 0.5,
        "pdo_timeout_s": 0.5,
        "sdo_timeout_s": 1.0,
        "state_timeout_s": 2.0,
        "joints": joints,
        "dh": dh,
    }


def campaign_block() -> dict[str, Any]:
    """The short campaign: listed poses, few hold frames, no verification or sweep; one failed pose aborts."""
    return {
        "poses": [{"target_px": {"row": r, "col": c}, "theta_u_deg": list(tu)} for (r, c), tu in CAMPAIGN_POSES],
        "hold_frames": 3,
        "max_failures": 0,
        "verification": {"enabled": False},
        "validation": {"enabled": False},
    }


def inject(d: dict[str, Any], fault: Fault, at_s: float) -> dict[str, Any]:
    """A copy of config ``d`` with ``fault`` starting at ``at_s`` (simulated s after the drivers opened)."""
    d = copy.deepcopy(d)
    spec = {**fault.spec, "at_s": at_s}
    if fault.where in ("image_source", "robot"):
        d[fault.where]["faults"] = [*d[fault.where].get("faults", []), spec]
    elif fault.where == "switch":
        d["enable_switch"] = {"driver": "sim", "faults": [spec]}
    elif fault.where == "serial":
        d["enable_switch"] = {"driver": "serial", "port": "loop://", "mode": "cts"}
    elif fault.where == "can":
        use_can_arm(d, [spec])
    else:
        raise ValueError(fault.where)
    return d
