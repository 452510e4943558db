"""The closed-loop tests' margins over several floating-point kernels.

Each run of the suite with ``USROBOT_MARGINS=FILE`` logs every bounded check of a closed-loop result (value,
bound, value / bound: ``tests/margins.py``). Given one such file per kernel setting, this prints per check the
worst ratio over the settings (1 fails) and the value under each, worst first::

    OPENBLAS_CORETYPE=Prescott USROBOT_MARGINS=out/m_prescott.jsonl pytest -q -m slow
    USROBOT_TEST_CV_UNOPTIMIZED=1 USROBOT_MARGINS=out/m_cvoff.jsonl pytest -q -m slow
    python tools/margins.py out/m_*.jsonl [--top 40]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def load(paths: list[Path]) -> dict[tuple[str, str], dict[str, list[dict]]]:
    """(test, check) -> setting (file stem) -> its logged records (a test may run a check several times)."""
    out: dict[tuple[str, str], dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for path in paths:
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            if "ratio" in rec:
                out[(rec["test"], rec["check"])][path.stem].append(rec)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument("--top", type=int, default=0, help="only the N worst checks")
    args = ap.parse_args(argv)
    data = load(args.files)
    settings = [p.stem for p in args.files]
    rows = []
    for (test, check), by_setting in data.items():
        worst = max(r["ratio"] for recs in by_setting.values() for r in recs)
        values = {s: max(by_setting[s], key=lambda r: r["ratio"]) if by_setting.get(s) else None for s in settings}
        rows.append((worst, test, check, values))
    rows.sort(key=lambda r: -r[0])
    if args.top:
        rows = rows[: args.top]
    print("| worst value / bound | test | check | bound | " + " | ".join(settings) + " |")
    print("|---" * (4 + len(settings)) + "|")
    for worst, test, check, values in rows:
        bound = next(v["bound"] for v in values.values() if v)
        cells = [f"{v['value']:.4g}" if v else "-" for v in values.values()]
        print(f"| {worst:.3f} | {test.split('::')[-1]} | {check} | {bound:.4g} | " + " | ".join(cells) + " |")
    failed = sum(r[0] > 1 for r in rows)
    print(f"\n{len(rows)} checks, {failed} over their bound")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
