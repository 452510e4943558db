"""The project's performance benchmark from the checkout, as ``usrobot bench`` (the code is ``benchmarks/bench.py``;
``python -m benchmarks.bench`` is the same): latency vs the OpenCV floor, convergence, campaign, solver, memory.

    .venv/bin/python tools/bench.py [--quick] [--json bench.json] [--frames N] [--soak-frames N]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
