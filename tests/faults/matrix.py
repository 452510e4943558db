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
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from faults.catalog import BY_NAME, FAULTS, RIDE_THROUGH_AT_S, SERVO_FAULT_AT_S, Fault, base_config, inject
from faults.recorder import Event, Run, run_cli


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
    truth = run.dev.context.truth if run.dev is not None else None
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


#: Simulated s between the first pose's convergence and the start of the second: its hold and its crossing
#: check (``usrobot/campaign/crossing.py``; on the base config's B-mode frames about 2.5 s: its first step grows
#: once before the sections part, on disks 1.2 s), rounded up.
FIRST_POSE_AFTER_CONVERGED_S = 3.0


def campaign_fault_time(servo_baseline: Row) -> float:
    """During the campaign's second pose: 1 simulated s into it, after the first pose (the servo task)
    converged, held and passed its crossing check."""
    return float(servo_baseline.extra["summary"]["time_to_converge_s"]) + FIRST_POSE_AFTER_CONVERGED_S + 1.0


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
