"""Performance benchmark of issue 7 (same as ``usrobot bench``): latency vs the OpenCV floor, convergence,
campaign, solver, memory.

    /work/venv/bin/python tools/bench.py [--quick] [--json bench.json] [--frames N] [--soak-frames N]
"""

from __future__ import annotations

import sys

from usrobot.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
