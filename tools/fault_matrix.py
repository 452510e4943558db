"""The fault matrix of issue 8: every injected fault, during one servo task and during a short campaign.

Usage: ``python tools/fault_matrix.py [--level servo|campaign|both] [--only NAME ...] [--markdown FILE]``.

Each run wraps the drivers in recorders (simulated time of every ``grab``/``pose``/``send_velocity``/``check``
call and whether it raised), so that for each fault we measure: when it was *exposed* (the first driver call
that raised, the first frame stamped after its onset, or the CAN driver's own fault log), the first
zero-velocity command from then on (``robot.stop_times``), the outcome by policy (ridden through = "recovered",
or the stop reason), the message, the ``usrobot`` exit code, and for campaigns every sample appended to
``samples.jsonl`` before the fault, read back intact. ``tests/test_fault_matrix.py`` asserts on these rows.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]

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
    """``configs/sim.yaml`` with a livelier gain and 1.5 px / 1 deg tolerance (poses of a few simulated s), the
    short campaign, and as ``servo:`` task its first pose."""
    from usrobot.config import read_yaml

    d = read_yaml(REPO / "configs" / "sim.yaml")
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


# -- instrumentation -------------------------------------------------------------------------------------
@dataclass
class Event:
    """One driver call as the loop made it: simulated time it returned or raised, and what it gave."""

    t: float
    who: str
    method: str
    error: str | None = None
    frame_ts: float | None = None
    pose: np.ndarray | None = None


class Recorder:
    """A driver as the loop sees it, every call logged; everything else passes through."""

    CALLS = frozenset({"grab", "pose", "send_velocity", "check"})

    def __init__(self, driver: Any, who: str, events: list[Event], throttle: tuple[float, float] | None = None):
        self.__dict__.update(_driver=driver, _who=who, _events=events, _throttle=throttle)

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._driver, name)
        if name not in self.CALLS:
            return attr
        clock = self._driver.context.clock

        def call(*args: Any, **kwargs: Any) -> Any:
            if self._throttle is not None and name == "grab" and clock.now() >= self._throttle[0]:
                time.sleep(self._throttle[1])
            try:
                out = attr(*args, **kwargs)
            except BaseException as exc:
                self._events.append(Event(clock.now(), self._who, name, f"{type(exc).__name__}: {exc}"))
                raise
            ev = Event(clock.now(), self._who, name, None, getattr(out, "timestamp_s", None))
            if name == "pose":
                ev.pose = np.array(out)
            self._events.append(ev)
            return out

        return call


def wrap(dev: Any, events: list[Event], throttle: tuple[float, float] | None = None) -> Any:
    """The opened drivers behind recorders (same context, hence same clock and simulated world)."""
    from usrobot.runtime import Devices

    switch = None if dev.switch is None else Recorder(dev.switch, "switch", events)
    return Devices(Recorder(dev.robot, "robot", events), Recorder(dev.source, "source", events, throttle),
                   switch, dev.context)  # fmt: skip


class _FarEnd:
    """A ``loop://`` port whose far end acts at a simulated time: the switch contact opens (CTS drops) or
    the USB adapter is pulled (the port closes)."""

    def __init__(self, port: Any, clock: Any, at_s: float, action: str) -> None:
        self.__dict__.update(_port=port, _clock=clock, _at=at_s, _action=action, _done=False)

    def __getattr__(self, name: str) -> Any:
        if not self._done and self._clock.now() >= self._at:
            self.__dict__["_done"] = True
            if self._action == "release":
                self._port.rts = False  # loop:// ties RTS to CTS
            else:
                self._port.close()
        return getattr(self._port, name)


@contextlib.contextmanager
def _patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def serial_far_end(fault: Fault | None, at_s: float) -> Iterator[None]:
    """For the serial cases: the switch's port gets a far end that releases / is lost at ``at_s``."""
    if fault is None or fault.where != "serial":
        yield
        return
    from usrobot.drivers.serial_switch import SerialEnableSwitch

    real_open = SerialEnableSwitch._open

    def _open(self: Any) -> None:
        real_open(self)
        self.port = _FarEnd(self.port, self.context.clock, at_s, fault.spec["kind"])

    with _patched(SerialEnableSwitch, "_open", _open):
        yield


@dataclass
class Run:
    """One ``usrobot`` command run in-process through ``usrobot.cli.main``, its drivers recorded."""

    code: int
    stderr: str
    stdout: str
    out: Path
    dev: Any
    events: list[Event]
    appended: list[dict[str, Any]]

    @property
    def robot(self) -> Any:
        return self.dev.robot


def run_cli(command: str, d: dict[str, Any], out: Path, fault: Fault | None = None, at_s: float = 0.0) -> Run:
    """``usrobot servo`` / ``usrobot run`` on config ``d`` (written beside ``out``); drivers and journal
    recorded, stdout/stderr captured, the SIGTERM handler the CLI installs put back afterwards."""
    import signal

    import yaml

    import usrobot.campaign as campaign
    import usrobot.servo.task as servo_task
    from usrobot.cli import main
    from usrobot.journal import Journal
    from usrobot.runtime import open_devices

    out.parent.mkdir(parents=True, exist_ok=True)
    cfg_path = out.parent / f"{out.name}.yaml"
    cfg_path.write_text(yaml.safe_dump(d, sort_keys=False))
    events: list[Event] = []
    captured: list[Any] = []
    appended: list[dict[str, Any]] = []
    throttle = None
    if fault is not None and fault.spec["kind"] == "heartbeat_loss":
        throttle = (at_s, HEARTBEAT_THROTTLE_S)

    @contextlib.contextmanager
    def recorded(cfg: Any, context: Any = None) -> Iterator[Any]:
        with open_devices(cfg, context) as dev:
            captured.append(dev)
            yield wrap(dev, events, throttle)

    class RecordingJournal(Journal):
        def append(self, record: dict[str, Any]) -> None:
            super().append(record)
            if self.path.name == "samples.jsonl":
                appended.append(json.loads(json.dumps(record)))

    argv = ["servo", str(cfg_path), "--out", str(out), "--no-plots"]
    if command == "run":
        argv = ["run", str(cfg_path), "--out", str(out), "--quiet"]
    err, std = io.StringIO(), io.StringIO()
    old_term = signal.getsignal(signal.SIGTERM)
    try:
        with (
            serial_far_end(fault, at_s),
            _patched(campaign, "open_devices", recorded),
            _patched(servo_task, "open_devices", recorded),
            _patched(campaign, "Journal", RecordingJournal),
            contextlib.redirect_stderr(err),
            contextlib.redirect_stdout(std),
        ):
            code = main(argv)
    finally:
        signal.signal(signal.SIGTERM, old_term)
    return Run(code, err.getvalue(), std.getvalue(), out, captured[0] if captured else None, events, appended)


# -- measurements ----------------------------------------------------------------------------------------
@dataclass
class Row:
    """What one run showed, for one fault."""

    fault: str
    level: str
    onset_s: float | None
    exposed_s: float | None = None
    first_stop_s: float | None = None
    outcome: str = ""
    message: str = ""
    exit_code: int | None = None
    control_period_s: float = 0.0
    samples_kept: int | None = None
    samples_recorded: int | None = None
    samples_intact: bool | None = None
    moved_after_fault: bool | None = None
    max_linear_m_s: float = 0.0
    max_angular_deg_s: float = 0.0
    max_linear_step_m_s: float = 0.0
    max_angular_step_deg_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def stop_latency_s(self) -> float | None:
        """From the fault being exposed to the first zero-velocity command (simulated s)."""
        if self.exposed_s is None or self.first_stop_s is None:
            return None
        return self.first_stop_s - self.exposed_s


def exposure(fault: Fault, events: list[Event], onset: float, robot: Any) -> tuple[float, int] | None:
    """When the fault first showed to the run, as (simulated time, index in ``events``): the first call of the
    faulted driver that raised, the first frame stamped at or after the onset (image faults), the first delayed
    command (latency spike), or the CAN driver's own fault log (then the index of the first call refused after
    it), whichever came first. A grab may start up to a frame before the onset."""
    found: list[tuple[float, int]] = []
    for i, e in enumerate(events):
        if e.who != fault.driver or e.t < onset - 0.1:
            continue
        frame_shows = fault.where == "image_source" and e.frame_ts is not None and e.frame_ts >= onset
        delayed = fault.spec["kind"] == "latency_spike" and e.method == "send_velocity" and e.t >= onset
        if e.error is not None or frame_shows or delayed:
            found.append((e.t, i))
            break
    log = [t for t, _ in getattr(robot, "fault_log", []) if t >= onset - 0.1]
    if log:
        refused = [i for i, e in enumerate(events) if e.who == "robot" and e.error is not None and e.t >= log[0]]
        found.append((log[0], refused[0] if refused else len(events)))
    return min(found) if found else None


def command_stats(row: Row, robot: Any, after: float | None) -> None:
    """Speeds and per-command changes of the commanded twists (sim robot: every command and every stop), and
    whether any motion was commanded at or after ``after`` (a terminal fault's exposure)."""
    log = getattr(robot, "command_log", None)
    if not log:
        return
    prev = np.zeros(6)
    lin = ang = dlin = dang = 0.0
    moved = False
    for t, tw, _ in log:
        if np.any(tw):
            lin, ang = max(lin, float(np.linalg.norm(tw[:3]))), max(ang, float(np.linalg.norm(tw[3:])))
            d = tw - prev  # a stop may drop to zero at once; a command must ramp, even from a stop
            dlin, dang = max(dlin, float(np.linalg.norm(d[:3]))), max(dang, float(np.linalg.norm(d[3:])))
            moved = moved or (after is not None and t > after)  # same instant: see the event order
        prev = tw
    row.max_linear_m_s, row.max_angular_deg_s = lin, math.degrees(ang)
    row.max_linear_step_m_s, row.max_angular_step_deg_s = dlin, math.degrees(dang)
    row.moved_after_fault = moved if after is not None else None


def measure(row: Row, fault: Fault | None, run: Run) -> Row:
    """Exposure, first stop after it, command statistics; for campaigns the journal read back."""
    robot = run.robot
    row.exit_code = run.code
    row.control_period_s = robot.control_period_s
    if fault is not None and row.onset_s is not None:
        seen = exposure(fault, run.events, row.onset_s, robot)
        if seen is not None:
            row.exposed_s, row.extra["exposed_index"] = seen
            stops = [t for t in robot.stop_times if t >= row.exposed_s - 1e-12]
            row.first_stop_s = min(stops) if stops else None
    command_stats(row, robot, row.exposed_s if fault is not None and not fault.recovers else None)
    if (run.out / "samples.jsonl").exists() or row.level == "campaign":
        recs, ok = read_samples(run.out / "samples.jsonl")
        row.samples_kept, row.samples_recorded = len(recs), len(run.appended)
        row.samples_intact = ok and recs == run.appended
        row.extra["records"] = recs
    row.extra["run"] = run
    return row


def read_samples(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """Every line of a journal parsed; False when the file is missing or a line is not a whole JSON object."""
    if not path.exists():
        return [], False
    lines = path.read_bytes().split(b"\n")
    ok = lines[-1] == b""  # the last record ends with its newline
    recs = []
    for line in lines[:-1] if ok else lines:
        try:
            rec = json.loads(line)
        except ValueError:
            ok = False
            continue
        ok = ok and isinstance(rec, dict)
        recs.append(rec)
    return recs, ok


# -- runs ------------------------------------------------------------------------------------------------
def run_servo(fault: Fault | None, out: Path, d: dict[str, Any] | None = None, at_s: float = SERVO_FAULT_AT_S) -> Row:
    """``usrobot servo`` on the first campaign pose with ``fault`` injected at ``at_s``."""
    d = base_config() if d is None else d
    if fault is not None:
        d = inject(d, fault, at_s)
    run = run_cli("servo", d, out, fault, at_s)
    row = Row(fault.name if fault else "none", "servo", at_s if fault else None)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    reason = summary.get("reason", f"exit {run.code}")
    row.outcome = "recovered" if fault is not None and fault.recovers and reason == "converged" else reason
    row.message = summary.get("message", run.stderr.strip())
    row.extra["summary"] = summary
    truth = run.dev.truth if run.dev is not None else None
    row.extra["true_px"] = truth.section_pixels() if truth is not None else None
    return measure(row, fault, run)


def _campaign_reason(run: Run) -> tuple[str, str]:
    for line in run.stderr.splitlines():
        if line.startswith("campaign stopped: "):
            return line.split(": ", 2)[1], line
    return ("completed" if run.code == 0 else f"exit {run.code}"), run.stderr.strip()


def run_campaign(fault: Fault | None, out: Path, at_s: float = 0.0, d: dict[str, Any] | None = None) -> Row:
    """``usrobot run`` of the short campaign (sim arm, the CAN arm for CAN faults) with ``fault`` at ``at_s``."""
    d = base_config() if d is None else d
    if fault is not None:
        d = inject(d, fault, at_s)
    run = run_cli("run", d, out, fault, at_s)
    row = Row(fault.name if fault else "none", "campaign", at_s if fault else None)
    reason, row.message = _campaign_reason(run)
    row.outcome = "recovered" if fault is not None and fault.recovers and run.code == 0 else reason
    return measure(row, fault, run)


def campaign_fault_time(servo_baseline: Row) -> float:
    """During the campaign's second pose: 1 simulated s after its first pose (the servo task) converged."""
    return float(servo_baseline.extra["summary"]["time_to_converge_s"]) + 1.0


def recovered_campaign(out: Path) -> tuple[Row, dict[str, Row]]:
    """One campaign through every transient fault (``RIDE_THROUGH_AT_S``): the run and one row per fault."""
    d = base_config()
    for name, at in RIDE_THROUGH_AT_S.items():
        d = inject(d, BY_NAME[name], at)
    run = run_cli("run", d, out)
    whole = measure(Row("all transient faults", "campaign", None, outcome=_campaign_reason(run)[0]), None, run)
    whole.message = _campaign_reason(run)[1]
    rows = {}
    for name, at in RIDE_THROUGH_AT_S.items():
        row = Row(name, "campaign", at, outcome="recovered" if run.code == 0 else whole.outcome)
        rows[name] = measure(row, BY_NAME[name], run)
    return whole, rows


# -- table -----------------------------------------------------------------------------------------------
def _latency(row: Row | None, fault: Fault) -> str:
    if row is None:
        return "-"
    if fault.recovers and not fault.stops:
        return "no stop needed"
    lat = row.stop_latency_s
    return "-" if lat is None else f"{lat * 1e3:.1f} ms"


def markdown(servo: list[Row], campaign: dict[str, Row]) -> str:
    """The matrix as a markdown table, one line per fault, servo and campaign columns side by side."""
    lines = [
        "| fault | servo: exposed at (s) | servo: stop latency | servo: outcome (exit) | campaign: exposed at (s) "
        "| campaign: stop latency | campaign: outcome (exit) | samples kept / recorded, intact | message |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in servo:
        f = BY_NAME[r.fault]
        c = campaign.get(r.fault)
        kept = "-"
        if c is not None and c.samples_kept is not None:
            kept = f"{c.samples_kept} / {c.samples_recorded}, {'intact' if c.samples_intact else 'NOT INTACT'}"
        msg = (c.message if c is not None and c.message and not f.recovers else r.message).replace("|", "/")
        msg = msg.removeprefix("campaign stopped: ").split("; robot stopped")[0]
        msg = msg if len(msg) <= 110 else msg[:107] + "..."
        se = "-" if r.exposed_s is None else f"{r.exposed_s:.2f}"
        ce = "-" if c is None or c.exposed_s is None else f"{c.exposed_s:.2f}"
        co = "-" if c is None else f"{c.outcome} ({c.exit_code})"
        lines.append(
            f"| {f.name} | {se} | {_latency(r, f)} | {r.outcome} ({r.exit_code}) | {ce} | {_latency(c, f)} | {co} "
            f"| {kept} | {msg} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--level", choices=["servo", "campaign", "both"], default="both")
    p.add_argument("--only", nargs="*", help="run only the faults whose names contain one of these")
    p.add_argument("--markdown", type=Path, help="write the table into this file (between matrix markers)")
    args = p.parse_args(argv)
    faults = [f for f in FAULTS if not args.only or any(s in f.name for s in args.only)]
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        baseline = run_servo(None, root / "baseline")
        if baseline.outcome != "converged":
            print(f"the fault-free servo task did not converge: {baseline.message}", file=sys.stderr)
            return 1
        servo = [run_servo(f, root / f"s{k:02d}") for k, f in enumerate(faults)] if args.level != "campaign" else []
        campaign: dict[str, Row] = {}
        if args.level != "servo":
            at = campaign_fault_time(baseline)
            for k, f in enumerate(faults):
                if f.recovers:
                    continue
                campaign[f.name] = run_campaign(f, root / f"c{k:02d}", at)
            if any(f.recovers for f in faults):
                whole, rows = recovered_campaign(root / "ride_through")
                campaign.update({k: v for k, v in rows.items() if k in {f.name for f in faults}})
                print(f"ride-through campaign: {whole.outcome} (exit {whole.exit_code}), "
                      f"{whole.samples_kept} samples", file=sys.stderr)  # fmt: skip
    if not servo:
        servo = [Row(f.name, "servo", None, outcome="-") for f in faults]
    table = markdown(servo, campaign)
    print(table)
    print(f"({time.monotonic() - t0:.1f} s wall)", file=sys.stderr)
    if args.markdown:
        text = args.markdown.read_text() if args.markdown.exists() else ""
        begin, end = "<!-- matrix:begin -->", "<!-- matrix:end -->"
        if begin in text and end in text:
            text = text[: text.index(begin) + len(begin)] + "\n" + table + text[text.index(end) :]
        else:
            text += f"{begin}\n{table}{end}\n"
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
