"""Size limits of the product code, checked on the source (AST): no function of ``usrobot/`` or ``drivers/`` over
``MAX_FUNCTION_LINES`` lines (its signature, docstring and body), so that each reads on one screen."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest
from conftest import parsed_source

#: one worker runs these and reads the checkout once (as the import rules do)
pytestmark = pytest.mark.xdist_group("source_trees")

REPO = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80


def long_functions(paths: list[Path], limit: int) -> list[str]:
    """``file:line name (N lines)`` of every function (methods and nested ones too) longer than ``limit`` lines."""
    out = []
    for path in paths:
        for node in ast.walk(parsed_source(path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                lines = node.end_lineno - first + 1
                if lines > limit:
                    out.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({lines} lines)")
    return out


def _product_files() -> list[Path]:
    return sorted([*(REPO / "usrobot").rglob("*.py"), *(REPO / "drivers").rglob("*.py")])


def test_no_product_function_is_longer_than_the_limit() -> None:
    files = _product_files()
    assert len(files) > 50 and any(p.name == "solver.py" for p in files)
    assert long_functions(files, MAX_FUNCTION_LINES) == []


def test_a_long_function_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The check counts a function's lines from its first decorator to its last line (so it can fail)."""
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    src = tmp_path / "m.py"
    src.write_text("@staticmethod\ndef f():\n" + "    x = 1\n" * 80 + "\n\ndef g():\n    pass\n")
    assert long_functions([src], MAX_FUNCTION_LINES) == ["m.py:2 f (82 lines)"]
    assert long_functions([src], 82) == []
