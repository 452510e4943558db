"""``usrobot bench --only latency_cal``: the temporal calibration (``usrobot latency``) against the simulated truth.

For each scanner latency L, jitter J and seed of the default sim world (``configs/sim.yaml`` with the synthetic
source's ``scanner_latency_s`` / ``scanner_latency_jitter_s`` set and the render seed changed), it runs the command's
motion and estimate and compares the offset with -L (PLUS's convention: a late scanner's offset is negative).
Target: |offset + L| <= 2 ms for L from 0.03 to 0.4 s and jitter up to 10 ms, from at most 15 s of motion.

    python -m benchmarks.bench_latency_cal [--quick]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from usrobot.config import load_config
from usrobot.latency import run_latency

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
#: |offset + L| within this is on target
TARGET_S = 0.002
LATENCIES_S = (0.03, 0.08, 0.15, 0.25, 0.4)
JITTERS_S = (0.0, 0.005, 0.01)
SEEDS = (3, 11)


def _config(tmp: Path, latency_s: float, jitter_s: float, seed: int) -> Path:
    """``configs/sim.yaml`` with a late scanner of this latency, jitter and render seed."""
    data = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    src = data["image_source"]
    src["scanner_latency_s"], src["scanner_latency_jitter_s"] = latency_s, jitter_s
    src["render"]["seed"] = seed
    data["sim"]["seed"] = seed
    path = tmp / f"sim_L{latency_s:g}_J{jitter_s:g}_s{seed}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_one(tmp: Path, latency_s: float, jitter_s: float, seed: int) -> dict[str, Any]:
    """One temporal calibration: the estimate, its error against -L, its stated spread."""
    cfg = load_config(str(_config(tmp, latency_s, jitter_s, seed)))
    t0 = time.perf_counter()
    res = run_latency(cfg, tmp / f"out_L{latency_s:g}_J{jitter_s:g}_s{seed}")
    r = res.result
    return {"latency_s": latency_s, "jitter_s": jitter_s, "seed": seed, "outcome": str(res.outcome),
            "offset_s": r.get("time_offset_s"), "error_s": r["time_offset_s"] + latency_s if r else None,
            "std_s": r.get("std_s"), "n_periods": r.get("n_periods"), "motion_s": r.get("motion_s"),
            "correlation": r.get("correlation"), "wall_s": time.perf_counter() - t0}


def run(quick: bool = False) -> dict[str, Any]:
    """All cases (quick: L 0.03 and 0.4 s, jitter 10 ms, one seed); the worst error and whether it is on target."""
    cases = [(L, J, s) for L in LATENCIES_S for J in JITTERS_S for s in SEEDS]
    if quick:
        cases = [(0.03, 0.01, 3), (0.4, 0.01, 3)]
    with tempfile.TemporaryDirectory(prefix="usrobot-latcal-") as d:
        rows = [run_one(Path(d), L, J, s) for L, J, s in cases]
    errs = [abs(r["error_s"]) for r in rows if r["error_s"] is not None]
    worst = max(errs) if len(errs) == len(rows) else None
    return {"rows": rows, "worst_error_s": worst, "target_s": TARGET_S,
            "on_target": worst is not None and worst <= TARGET_S}


def report(res: dict[str, Any]) -> str:
    """The table of ``run`` as Markdown."""
    head = "| L (s) | jitter (ms) | seed | offset (s) | error (ms) | std_s (ms) | periods | motion (s) | correlation |"
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if r["error_s"] is None:
            lines.append(f"| {r['latency_s']:g} | {r['jitter_s'] * 1e3:g} | {r['seed']} | {r['outcome']} | | | | | |")
            continue
        lines.append(f"| {r['latency_s']:g} | {r['jitter_s'] * 1e3:g} | {r['seed']} | {r['offset_s']:+.5f} | "
                     f"{r['error_s'] * 1e3:+.2f} | {r['std_s'] * 1e3:.2f} | {r['n_periods']} | {r['motion_s']:.1f} | "
                     f"{r['correlation']:.5f} |")
    w = res["worst_error_s"]
    verdict = "PASS" if res["on_target"] else "FAIL"
    lines.append(f"\nworst |offset + L|: {'-' if w is None else f'{w * 1e3:.2f} ms'} "
                 f"(target <= {res['target_s'] * 1e3:g} ms: {verdict})")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_latency_cal", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="two cases only")
    res = run(quick=ap.parse_args(argv).quick)
    print(report(res))
    return 0 if res["on_target"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
