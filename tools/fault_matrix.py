"""Regenerate the fault matrix (``tests/faults``): ``python tools/fault_matrix.py [--level servo|campaign|both]
[--only NAME ...] [--markdown FILE]``, from the checkout (the matrix is test infrastructure, not installed)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from faults.matrix import main

if __name__ == "__main__":
    sys.exit(main())
