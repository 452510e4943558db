"""``usrobot bench --only latency_campaign``: the default campaign through a late scanner, its offset self-measured.

For each scanner latency L (default 0, 0.15 and 0.30 s, jitter 5 ms) ``configs/sim.yaml`` is made late by the
late world recipe (``benchmarks.worlds.late_config``: ``image_source.scanner_latency_s`` L and its jitter,
``servo.max_delay_s`` dropped, ``campaign.temporal_calibration`` on) and ``usrobot run`` runs it in a subprocess of
its own (``benchmarks.worlds.run_lab``: the worlds benchmark's run and classification). Per L: the offset the
campaign measured (``calibration.json`` ``time_offset_s``) and its error against -L (PLUS's sign), the samples (+
validation poses), trusted, the exit code, the error against the truth (``benchmarks.worlds.compare``: the
campaign's own ``calibration_error`` norms) and the robot time of the poses and checks (``robot_time``), with its
ratio to the L = 0 row's.

Robot time of the poses and checks (simulated s, ``robot_time``): ``campaign_summary.json``
``campaign_simulated_time_s`` (the clock when the last pose, with its crossing check, was journaled: every pose,
solve and validation, its servo, hold and check, and the failed ones) plus ``outlier_reservo_time_s`` (poses the
final solve had re-servoed), minus the time before the first pose: the clock at the end of the temporal
calibration's motion (``temporal.jsonl`` ``t_s``; it follows the start check and any start search), 0 without a
temporal calibration (the default world's start check does not move; its few frames, 0.08 s, are then counted
in). The return to the start after the motion (which ends where it began: ~0 s) is counted in the poses: the
first pose's servo starts at 15.84 s in the runs at 0.15 and 0.30 s, from its telemetry, as ``temporal.jsonl``
says. Not in it: the solve, the verification run and the validation sweep after the poses. A campaign that
stopped early has no summary: its last journaled record's ``t_s`` stands in (marked partial).

Targets (issue 27, one run each, not timed tests): every planned pose a sample (20/20 + the validation poses),
trusted, error <= 0.05 mm / 0.05 deg, robot time <= 1.3x the L = 0 run's. ``--offset-known`` gives the offset
(``image_source.time_offset_s = -L``) instead of measuring it: the comparison.

    python -m benchmarks.bench_latency_campaign [--latencies 0 0.15 0.3] [--offset-known] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from benchmarks.worlds import BASE_CONFIG, LATE_JITTER_S, _journal, late_config, run_lab
from usrobot.campaign import plan_poses
from usrobot.config import parse_config

LATENCIES_S = (0.0, 0.15, 0.30)
#: the issue's targets
TARGET_TRANSLATION_MM = 0.05
TARGET_ROTATION_DEG = 0.05
TARGET_TIME_RATIO = 1.3
#: seconds before a campaign's process is killed
TIMEOUT_S = 1800.0
DEFAULT_OUT = Path("out/latency_campaign")


def campaign_config(latency_s: float, offset_known: bool = False, base: Path = BASE_CONFIG) -> dict[str, Any]:
    """The default campaign's config made L late (``late_config``): the offset measured, or given (``offset_known``)."""
    return late_config(yaml.safe_load(base.read_text()), latency_s, LATE_JITTER_S, offset_known)


def planned(cfg: dict[str, Any]) -> dict[str, int]:
    """How many solve and validation poses the campaign of ``cfg`` plans (its ``campaign:`` block)."""
    c = parse_config(cfg, "campaign.yaml").campaign
    poses = plan_poses(c.pose_list(), c.holdout_poses)
    return {"solve": sum(not p.holdout for p in poses), "validation": sum(p.holdout for p in poses)}


def robot_time(out: Path) -> dict[str, Any]:
    """Robot time of the poses and checks of a campaign folder (module docstring), and its parts."""
    summary_path = out / "campaign_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    temporal = _journal(out / "temporal.jsonl")
    before = float(temporal[-1]["t_s"]) if temporal else 0.0
    records = [r for name in ("samples.jsonl", "holdout.jsonl", "failures.jsonl") for r in _journal(out / name)]
    last_t = max((float(r["t_s"]) for r in records), default=None)
    end = summary.get("campaign_simulated_time_s")
    partial = end is None
    if partial:
        end = last_t
    if end is None:
        return {"poses_and_checks_s": None, "before_first_pose_s": before, "partial": True}
    reservo = float(summary.get("outlier_reservo_time_s") or 0.0)
    return {
        "poses_and_checks_s": float(end) - before + reservo,
        "before_first_pose_s": before,
        "campaign_simulated_time_s": summary.get("campaign_simulated_time_s"),
        "outlier_reservo_time_s": reservo,
        "crossing_check_time_s": summary.get("crossing_check_time_s"),
        "partial": partial,
    }


def run_one(latency_s: float, offset_known: bool, out: Path, timeout_s: float = TIMEOUT_S) -> dict[str, Any]:
    """One campaign at latency L in its own process; its row's figures (``verdicts`` adds the ratio and targets)."""
    cfg = campaign_config(latency_s, offset_known)
    lab_dir = out / f"L{latency_s:.3f}{'_known' if offset_known else ''}"
    if lab_dir.exists():
        shutil.rmtree(lab_dir)  # this benchmark's own folder of the previous run: replaced
    rec = run_lab(f"L={latency_s:g}", cfg, lab_dir, timeout_s)
    run = lab_dir / "run"
    calib_path = run / "calibration.json"
    calib = json.loads(calib_path.read_text()) if calib_path.exists() else {}
    offset = calib.get("time_offset_s", rec.get("time_offset_s"))
    holdout = _journal(run / "holdout.jsonl")
    converge = [r["time_to_converge_s"] for r in _journal(run / "samples.jsonl") + holdout
                if r.get("time_to_converge_s") is not None]  # fmt: skip
    return {
        "latency_s": latency_s,
        "offset_known": offset_known,
        "dir": str(run),
        "exit_code": rec["exit_code"],
        "outcome": rec["outcome"],
        "message": rec["message"],
        "time_offset_s": offset,
        "offset_error_ms": None if offset is None else (offset + latency_s) * 1e3,
        "samples": calib.get("n_samples", rec["n_samples"]),
        "validation": (calib.get("accuracy") or {}).get("n_validation_poses", len(holdout)),
        "planned": planned(cfg),
        "failed_poses": rec["n_failed_poses"],
        "trusted": rec.get("trusted"),
        "error": rec.get("error"),
        "robot": robot_time(run),
        "converge_median_s": statistics.median(converge) if converge else None,
        "converge_max_s": max(converge) if converge else None,
        "wall_s": rec["wall_s"],
    }


def verdicts(rows: list[dict[str, Any]]) -> None:
    """Add to each row its robot-time ratio to the L = 0 row's and which of the issue's targets it meets."""
    zero = next((r for r in rows if r["latency_s"] == 0.0), None)
    t0 = zero["robot"]["poses_and_checks_s"] if zero else None
    for r in rows:
        t = r["robot"]["poses_and_checks_s"]
        r["time_ratio"] = t / t0 if (t is not None and t0) else None
        e = r["error"] or {}
        p = r["planned"]
        r["targets"] = {
            "all_poses": r["samples"] == p["solve"] and r["validation"] == p["validation"],
            "trusted": r["trusted"] is True and r["exit_code"] == 0,
            "error": bool(e) and e["translation_mm"] <= TARGET_TRANSLATION_MM
            and e["rotation_deg"] <= TARGET_ROTATION_DEG,
            "robot_time": r["time_ratio"] is not None and r["time_ratio"] <= TARGET_TIME_RATIO,
        }
        r["pass"] = all(r["targets"].values())


def run(latencies: tuple[float, ...] = LATENCIES_S, offset_known: bool = False, out: Path = DEFAULT_OUT) -> dict:
    """Every latency in turn (one process at a time: the robot time is simulated, the wall time is noisy)."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for L in latencies:
        rows.append(run_one(L, offset_known, out))
        r = rows[-1]
        print(f"latency_campaign: L {L:g} s: exit {r['exit_code']}, {r['samples']} samples, offset "
              f"{_f(r['time_offset_s'], '+.5f')} s, {r['wall_s']:.0f} s wall", flush=True)
    verdicts(rows)
    res = {"rows": rows, "offset_known": offset_known, "jitter_s": LATE_JITTER_S, "out": str(out),
           "wall_s": time.perf_counter() - t0, "all_pass": all(r["pass"] for r in rows)}
    (out / "latency_campaign.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    return res


def mean_latency_s(latency_s: float, jitter_s: float) -> float:
    """The synthetic scanner's mean latency: L + U(-J, J) clipped at 0 (``usrobot.sim.synthetic``): not L if L < J."""
    if latency_s >= jitter_s:
        return latency_s
    return (latency_s + jitter_s) ** 2 / (4.0 * jitter_s)


def _f(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


def report(res: dict[str, Any]) -> str:
    """The table of ``run`` as Markdown, one row per latency, the targets met or missed."""
    given = res["offset_known"]
    head = ("| L (s) | offset " + ("given" if given else "measured") + " (s) | offset + L (ms) | "
            "samples (+ validation) | failed poses | trusted | exit | error vs truth | poses + checks robot time | "
            "vs L = 0 | converge median / max (s) | wall (s) | targets |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in res["rows"]:
        e, rt, p = r["error"] or {}, r["robot"], r["planned"]
        err = f"{_f(e.get('translation_mm'))} mm / {_f(e.get('rotation_deg'))} deg" if e else "-"
        missed = [k for k, v in r["targets"].items() if not v]
        time_s = _f(rt["poses_and_checks_s"], ".1f") + (" (partial)" if rt["partial"] else "")
        lines.append(
            f"| {r['latency_s']:g} | {_f(r['time_offset_s'], '+.5f')} | {_f(r['offset_error_ms'], '+.2f')} | "
            f"{r['samples']}/{p['solve']} (+{r['validation']}/{p['validation']}) | {r['failed_poses']} | "
            f"{'yes' if r['trusted'] else 'no'} | {r['exit_code']} | {err} | {time_s} s "
            f"(before the first pose {rt['before_first_pose_s']:.2f} s) | {_f(r['time_ratio'], '.2f')}x | "
            f"{_f(r['converge_median_s'], '.1f')} / {_f(r['converge_max_s'], '.1f')} | {r['wall_s']:.0f} | "
            f"{'PASS' if r['pass'] else 'FAIL: ' + ', '.join(missed)} |"
        )
    lines += ["", f"targets: every planned pose a sample, trusted (exit 0), error <= {TARGET_TRANSLATION_MM:g} mm / "
              f"{TARGET_ROTATION_DEG:g} deg, poses + checks robot time <= {TARGET_TIME_RATIO:g}x the L = 0 row's; "
              f"jitter {res['jitter_s'] * 1e3:g} ms; offset {'given (-L)' if given else 'measured by the campaign'}: "
              f"{'PASS' if res['all_pass'] else 'FAIL'} (runs in {res['out']})"]
    for r in res["rows"]:
        if r["latency_s"] < res["jitter_s"] and r["time_offset_s"] is not None:
            mean = mean_latency_s(r["latency_s"], res["jitter_s"])
            lines.append(f"  L {r['latency_s']:g} < jitter: each frame's latency L + U(-J, J) is clipped at 0, mean "
                         f"latency {mean * 1e3:.2f} ms: offset + mean latency "
                         f"{(r['time_offset_s'] + mean) * 1e3:+.2f} ms")
    lines += [f"  L {r['latency_s']:g}: {r['message']}" for r in res["rows"] if r["message"]]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Command line: run, print the table; exit 1 when a target is missed."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_latency_campaign",
                                 description=__doc__.split("\n\n")[0])  # fmt: skip
    ap.add_argument("--latencies", type=float, nargs="+", default=list(LATENCIES_S), metavar="L",
                    help="scanner latencies (s; default 0 0.15 0.3)")  # fmt: skip
    ap.add_argument("--offset-known", action="store_true", help="give the offset (-L) instead of measuring it")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"runs' folder (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    if any(not 0.0 <= L <= 1.0 for L in args.latencies):
        ap.error("--latencies must be in [0, 1] s")
    res = run(tuple(args.latencies), args.offset_known, args.out)
    print(report(res))
    return 0 if res["all_pass"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
