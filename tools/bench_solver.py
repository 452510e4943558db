"""Time the Detmer point-phantom solver on synthetic data for 20, 200 and 2000 samples.

Usage: ``python tools/bench_solver.py [--sizes 20 200 2000] [--repeats 7] [--json out.json]``.
Data: random true calibration, random probe tilts up to 30 deg, 0.5 px pixel noise, 0.1 mm pose noise.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench import bench_solver


def main() -> None:
    """Run the benchmark, print a table, optionally write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 200, 2000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    rows = bench_solver(tuple(args.sizes), args.repeats, args.seed)  # one implementation, shared with usrobot bench
    header = ("N", "median ms", "min ms", "nfev", "rms mm", "dt mm", "dR deg", "cond")
    widths = (6, 10, 8, 5, 7, 7, 7, 6)
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, widths, strict=True)))
    for r in rows:
        print(
            f"{r['n_samples']:>6} {r['median_s'] * 1e3:>10.2f} {r['min_s'] * 1e3:>8.2f} {r['nfev']:>5} "
            f"{r['rms_residual_mm']:>7.3f} {r['translation_error_mm']:>7.3f} {r['rotation_error_deg']:>7.3f} "
            f"{r['condition_number']:>6.1f}"
        )
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "repeats": args.repeats}
        args.json.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
