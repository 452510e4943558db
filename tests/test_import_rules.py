"""Import rules of the architecture, checked on the source (AST), so that adding a forbidden import fails here:

- the core (``usrobot/`` outside ``usrobot/sim/``) never imports the simulator (``usrobot.sim``);
- no device driver (``drivers/``, installed as ``usrobot.drivers``) imports the simulator;
- the core never imports a device driver.

The simulator is a plug-in like the drivers (entry points), so nothing needs these imports. Every form counts:
``import``, ``from ... import`` (relative ones resolved), and ``importlib.import_module`` / ``__import__`` of a
literal name, at module level or inside a function.

Size rules, so that the code stays readable piece by piece: no function of ``usrobot/`` over ``MAX_FUNCTION_LINES``
lines, no class over ``MAX_CLASS_LINES`` (the device drivers, ``drivers/``, are not held to them); ruff's
complexity (C901) and argument-count (PLR0913) limits stay on as configured. Every frame is grabbed through
``usrobot.frames.FrameReader`` (one grab-timeout rule).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import NamedTuple

import pytest
from conftest import parsed_source

#: one worker runs these and reads the checkout once (``_file_imports``)
pytestmark = pytest.mark.xdist_group("source_trees")

REPO = Path(__file__).resolve().parents[1]
SIM, DRIVERS = "usrobot.sim", "usrobot.drivers"


def _module_name(path: Path) -> str:
    """The installed module name of a source file (``drivers/`` is installed as ``usrobot.drivers``)."""
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "drivers":
        parts = ["usrobot", *parts]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_names(tree: ast.Module, module: str, is_package: bool = False) -> Iterator[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``tree`` (the code of ``module``); for ``from a
    import b`` both ``a`` and ``a.b`` (``b`` may be a submodule)."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*base_parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                yield node.lineno, node.args[0].value


@cache
def _file_imports(path: Path, module: str) -> tuple[tuple[int, str], ...]:
    """(line, name) of every import in a file, read once per test process (every check reads the whole checkout)."""
    return tuple(imported_names(parsed_source(path), module, path.name == "__init__.py"))


def _is(name: str, forbidden: str) -> bool:
    return name == forbidden or name.startswith(forbidden + ".")


def violations(files: list[Path], forbidden: str) -> list[str]:
    """``file:line: name`` of every import of ``forbidden`` (or a submodule) in ``files``."""
    out = []
    for path in files:
        module = _module_name(path)
        for line, name in _file_imports(path, module):
            if _is(name, forbidden):
                out.append(f"{path.relative_to(REPO)}:{line}: {name}")
    return sorted(set(out))


def _core_files() -> list[Path]:
    sim_dir = REPO / "usrobot" / "sim"
    return [p for p in sorted((REPO / "usrobot").rglob("*.py")) if sim_dir not in p.parents]


def _driver_files() -> list[Path]:
    return sorted((REPO / "drivers").rglob("*.py"))


def test_the_trees_are_there() -> None:
    """The rules below look at real files (a moved tree must not make them pass vacuously)."""
    assert len(_core_files()) > 20 and any(p.name == "runtime.py" for p in _core_files())
    assert any(p.name == "canopen402.py" for p in _driver_files())


def test_the_core_does_not_import_the_simulator() -> None:
    assert violations(_core_files(), SIM) == []


def test_no_driver_imports_the_simulator() -> None:
    assert violations(_driver_files(), SIM) == []


def test_the_core_does_not_import_a_driver() -> None:
    assert violations(_core_files(), DRIVERS) == []


@pytest.mark.parametrize(
    ("source", "module"),
    [
        ("import usrobot.sim\n", "usrobot.runtime"),
        ("import usrobot.sim.world as w\n", "usrobot.runtime"),
        ("from usrobot.sim.world import World\n", "usrobot.config"),
        ("from usrobot import sim\n", "usrobot.config"),
        ("from .sim import world\n", "usrobot.config"),
        ("from . import sim\n", "usrobot.config"),
        ("from ..sim.can_drives import X\n", "usrobot.servo.loop"),
        ("from ..sim import can_drives\n", "usrobot.drivers.canopen402"),
        ("def f():\n    from usrobot.sim.faults import FaultSpec\n", "usrobot.drivers.canopen402"),
        ("import importlib\nm = importlib.import_module('usrobot.sim.world')\n", "usrobot.runtime"),
        ("m = __import__('usrobot.sim')\n", "usrobot.runtime"),
    ],
)
def test_every_form_of_import_is_caught(source: str, module: str) -> None:
    """The checker sees each way of writing the import (so the rules above can fail)."""
    names = [name for _, name in imported_names(ast.parse(source), module)]
    assert any(_is(n, SIM) for n in names), names


@pytest.mark.parametrize(
    "source",
    ["import usrobot.simulation\n", "from usrobot.spatial import PoseModel\n", "from usrobot import interfaces\n"],
)
def test_look_alike_names_are_not_the_simulator(source: str) -> None:
    assert not any(_is(n, SIM) for _, n in imported_names(ast.parse(source), "usrobot.runtime"))


def test_a_file_with_a_forbidden_import_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """End to end on a file: an added ``from usrobot.sim.world import World`` in the core is reported."""
    fake_repo = tmp_path / "repo"
    bad = fake_repo / "usrobot" / "runtime.py"
    bad.parent.mkdir(parents=True)
    bad.write_text('"""x"""\n\nimport numpy as np\n\n\ndef f():\n    from usrobot.sim.world import World\n')
    monkeypatch.setattr(sys.modules[__name__], "REPO", fake_repo)
    found = violations([bad], SIM)
    assert found == ["usrobot/runtime.py:7: usrobot.sim.world", "usrobot/runtime.py:7: usrobot.sim.world.World"]


# -- sizes -------------------------------------------------------------------------------------------------
MAX_FUNCTION_LINES = 80
MAX_CLASS_LINES = 400


class Sized(NamedTuple):
    where: str  #: ``file:name``
    lines: int


def _walk(node: ast.AST, kinds: tuple[type, ...], prefix: str) -> Iterator[tuple[str, int]]:
    """``(qualified name, lines)`` of the definitions of ``kinds`` under ``node``, decorators included."""
    for child in ast.iter_child_nodes(node):
        name = prefix
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            name = f"{prefix}{child.name}"
            if isinstance(child, kinds):
                first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                yield name, (child.end_lineno or child.lineno) - first + 1
            name += "."
        yield from _walk(child, kinds, name)


def sizes(files: list[Path], kinds: tuple[type, ...]) -> list[Sized]:
    """Every function (or class) of ``files`` as ``file:qualified name`` with its length in lines (decorators
    and docstring included)."""
    out = []
    for path in files:
        rel = path.relative_to(REPO) if path.is_relative_to(REPO) else path
        out.extend(Sized(f"{rel}:{name}", n) for name, n in _walk(parsed_source(path), kinds, ""))
    return out


def _product_files() -> list[Path]:
    """The core (``usrobot/``): the class limit's scope."""
    return sorted((REPO / "usrobot").rglob("*.py"))


def test_no_function_is_longer_than_the_limit() -> None:
    """Every product function, the device drivers' too, within the limit."""
    files = [*_product_files(), *sorted((REPO / "drivers").rglob("*.py"))]
    assert len(files) > 50 and any(p.name == "solver.py" for p in files) and any(p.name == "v4l2.py" for p in files)
    functions = sizes(files, (ast.FunctionDef, ast.AsyncFunctionDef))
    assert [s for s in functions if s.lines > MAX_FUNCTION_LINES] == []


def test_no_core_class_is_longer_than_the_limit() -> None:
    """Core classes within the limit (device drivers excepted: a driver is one device's whole protocol)."""
    assert [s for s in sizes(_product_files(), (ast.ClassDef,)) if s.lines > MAX_CLASS_LINES] == []


def test_the_sizes_are_measured(tmp_path: Path) -> None:
    """A function one line over the limit (methods and nested functions too) is seen, with its decorators."""
    body = "".join(f"        x{k} = {k}\n" for k in range(MAX_FUNCTION_LINES - 2))
    src = tmp_path / "m.py"
    src.write_text(f"class C:\n    @staticmethod\n    def f():\n{body}\n\ndef g():\n    def h():\n{body}    return h\n")
    found = {s.where.split(":")[1]: s.lines for s in sizes([src], (ast.FunctionDef,))}
    assert found == {"C.f": MAX_FUNCTION_LINES, "g": MAX_FUNCTION_LINES + 1, "g.h": MAX_FUNCTION_LINES - 1}
    assert [s.lines for s in sizes([src], (ast.ClassDef,))] == [MAX_FUNCTION_LINES + 1]


def test_ruff_keeps_the_complexity_and_argument_limits() -> None:
    tomllib = pytest.importorskip("tomllib")
    lint = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert {"C901", "PLR0913"} <= set(lint["select"]) and not {"C901", "PLR0913"} & set(lint.get("ignore", []))
    assert lint["mccabe"]["max-complexity"] == 15 and lint["pylint"]["max-args"] == 8


def test_frames_are_grabbed_through_the_frame_reader() -> None:
    """No grab spells out its own timeout: the rule is ``usrobot.frames.grab_timeout_s``, read in one place."""
    spelled = []
    for path in _product_files():
        if path == REPO / "usrobot" / "frames.py":
            continue
        for node in ast.walk(parsed_source(path)):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "grab"
                    and any(k.arg == "timeout_s" for k in node.keywords)):  # fmt: skip
                spelled.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert spelled == []


# -- contracts and messages --------------------------------------------------------------------------------
def _message_tests(tree: ast.AST) -> Iterator[int]:
    """Lines that read an exception's text as data: ``"..." in str(exc)`` (or ``not in``)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.In | ast.NotIn) for op in node.ops):
            for side in node.comparators:
                if (isinstance(side, ast.Call) and isinstance(side.func, ast.Name) and side.func.id == "str"
                        and len(side.args) == 1 and isinstance(side.args[0], ast.Name)):  # fmt: skip
                    yield node.lineno


def test_no_exception_message_is_read_as_data() -> None:
    """A stop cause is told by its type (or an attribute such as ``SafetyViolation.config_key``), never by its
    text: rewording a message must not change what the program does."""
    files = [*_product_files(), *sorted((REPO / "drivers").rglob("*.py"))]
    found = [f"{p.relative_to(REPO)}:{n}" for p in files for n in _message_tests(parsed_source(p))]
    assert found == []
    assert list(_message_tests(ast.parse('if "end of recording" not in str(exc):\n    raise\n'))) == [1]


def test_the_driver_contract_is_the_contract_alone() -> None:
    """``usrobot/interfaces.py`` holds what a driver author reads; the simulator's clock is the simulator's."""
    tree = parsed_source(REPO / "usrobot" / "interfaces.py")
    classes = {n.name for n in tree.body if isinstance(n, ast.ClassDef)}
    assert "SimClock" not in classes and {"Robot", "ImageSource", "EnableSwitch", "Clock", "WorldPlugin"} <= classes


def test_no_hidden_per_thread_state_in_the_core() -> None:
    """No ``threading.local`` in the core: state an extraction depends on is passed in (``TrackState``)."""
    uses = [
        f"{p.relative_to(REPO)}:{n.lineno}"
        for p in _product_files()
        for n in ast.walk(parsed_source(p))
        if isinstance(n, ast.Attribute) and n.attr == "local"
        and isinstance(n.value, ast.Name) and n.value.id == "threading"
    ]
    assert uses == []


def test_every_docstring_starts_with_one_line_of_what() -> None:
    """Docstrings of the core and the drivers start with one line of what; the rest (why) after a blank line."""
    long_first = []
    for path in [*_product_files(), *sorted((REPO / "drivers").rglob("*.py"))]:
        tree = parsed_source(path)
        for node in [tree, *ast.walk(tree)]:
            if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                doc = ast.get_docstring(node)
                if doc and len(doc.split("\n\n")[0].splitlines()) > 1:
                    long_first.append(f"{path.relative_to(REPO)}:{getattr(node, 'name', '<module>')}")
    assert long_first == []
