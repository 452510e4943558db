"""Smoke test of ``usrobot bench --quick`` (``benchmarks/bench.py`` through the command line's entry point): every
section runs and lands in the JSON (no timing asserted). How the installed command finds the checkout's
benchmarks, and says how when there are none."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_import_rules import imported_names

from usrobot import cli
from usrobot.outcome import EXIT_CODES, EXIT_USAGE, Outcome

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_bench_writes_every_section(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--quick", "--frames", "60", "--soak-frames", "200", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for key in ("machine", "latency", "convergence", "campaign", "solver", "soak", "reconstruct", "monitor"):
        assert key in res, key
    lat = res["latency"]
    assert lat["frames"] == 60 and lat["floor_frames"] >= 60
    for part in (lat["loop"], lat["floor"], lat["floor_labels_only"], *lat["cpu"].values()):
        assert set(part) == {"median_ms", "p99_ms", "max_ms"}
        assert 0 < part["median_ms"] <= part["p99_ms"] <= part["max_ms"]
    assert math.isclose(lat["ratio_p99"], lat["loop"]["p99_ms"] / lat["floor"]["p99_ms"])
    assert set(lat["headroom"]) == {"25fps", "60fps"}
    assert {(r["gain"], r["parameters"]) for r in res["convergence"]} == {
        (g, p) for g in ("constant", "adaptive") for p in ("rough", "true")
    }
    assert res["campaign"]["status"].startswith("skipped")
    assert [r["n_samples"] for r in res["solver"]] == [20, 200, 2000]
    assert all(r["translation_error_mm"] < 5.0 for r in res["solver"])
    soak = res["soak"]
    assert soak["completed"] and soak["frames"] == 200 and soak["iterations"] > 150
    assert list(soak["rss_mb"]) == ["22", "100", "200"]
    rec = res["reconstruct"]  # benchmarks/bench_reconstruct.py's run(quick=True)
    assert rec["paste"]["frames"] == 10 and rec["paste"]["nn_mean_fps"] > 0 and rec["paste"]["linear_mean_fps"] > 0
    assert rec["stream"]["frames"] == 300 and rec["file"]["frames"] == 20
    mon = res["monitor"]  # quick: one round of 60 frames per mode, the Python client (no browser)
    assert mon["modes"] == ["off", "python"] and mon["rounds"] == 1
    assert mon["off"]["frames"] == mon["python"]["frames"] == 60
    assert 0 < mon["frames_handed_over"] < mon["frames_offered"] and mon["console_errors"] == []
    assert mon["python"]["page_images_per_s"] > 0
    out_text = capsys.readouterr().out
    assert "per-frame latency" in out_text and "volume reconstruction, 820x616 frames" in out_text
    assert "monitor benchmark" in out_text


def test_error_rise_is_the_overshoot_above_the_running_minimum(tmp_path: Path) -> None:
    from benchmarks.bench import _error_rise_px
    from usrobot.servo.telemetry import INDEX, Telemetry

    def telemetry(errors: list[float]) -> Path:
        """A pose's telemetry CSV as the servo loop writes it, with these ``err_max_px`` values."""
        path = tmp_path / "000_telemetry.csv"
        tel = Telemetry(path)
        for k, e in enumerate(errors):
            row = tel.new_row()
            row[INDEX["t_s"]] = 0.04 * (k + 1)
            row[INDEX["err_max_px"]] = e
        tel.close()
        return path

    assert _error_rise_px(telemetry([10, 5, 8, 2, 3])) == 3.0  # 5 -> 8 after the minimum 5; 2 -> 3 is less
    assert _error_rise_px(telemetry([10, 6, 1])) == 0.0  # monotone: no overshoot
    assert _error_rise_px(telemetry([10, float("nan"), 4, 6])) == 2.0  # a frame without sections is skipped
    assert _error_rise_px(telemetry([])) is None


def test_exit_codes_live_beside_the_outcomes() -> None:
    """One table, in ``usrobot.outcome``: the command line uses it, it does not own it."""
    assert cli.EXIT_CODES is EXIT_CODES and set(EXIT_CODES) == set(Outcome) and cli.EXIT_USAGE == EXIT_USAGE == 2


def test_the_benchmarks_do_not_import_the_command_line() -> None:
    """No import cycle across the package boundary: the checkout's benchmarks use the library, not ``usrobot.cli``."""
    files = sorted((REPO / "benchmarks").glob("*.py"))
    assert any(p.name == "bench.py" for p in files)
    for path in files:
        names = {n for _, n in imported_names(ast.parse(path.read_text()), f"benchmarks.{path.stem}")}
        assert not any(n == "usrobot.cli" or n.startswith("usrobot.cli.") for n in names), path.name


@pytest.fixture
def no_benchmarks_imported() -> Iterator[None]:
    """No ``benchmarks`` package imported during the test; what was imported before is back afterwards."""
    saved = {m: sys.modules.pop(m) for m in list(sys.modules) if m == "benchmarks" or m.startswith("benchmarks.")}
    yield
    for m in [m for m in sys.modules if m == "benchmarks" or m.startswith("benchmarks.")]:
        del sys.modules[m]
    sys.modules.update(saved)


def _installed_elsewhere(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cwd: Path) -> None:
    """``usrobot.cli`` as if installed into a site-packages outside any checkout, run from ``cwd``."""
    site = tmp_path / "site-packages" / "usrobot"
    site.mkdir(parents=True)
    monkeypatch.setattr(cli, "__file__", str(site / "cli.py"))
    monkeypatch.chdir(cwd)


@pytest.mark.usefixtures("no_benchmarks_imported")
def test_bench_outside_a_checkout_says_how_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    _installed_elsewhere(monkeypatch, tmp_path, tmp_path)
    assert cli.checkout_root() is None
    assert cli.main(["bench", "--quick"]) == EXIT_USAGE
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == cli.BENCH_ABSENT + "\n"
    assert "python -m benchmarks.bench" in captured.err and "checkout" in captured.err


@pytest.mark.usefixtures("no_benchmarks_imported")
def test_bench_runs_the_checkout_module_off_sys_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """From a checkout (the current folder), ``usrobot bench ARGS`` is ``benchmarks.bench.main(ARGS)`` of that
    checkout, its exit code the command's; ``sys.path`` is the same before, during and after."""
    checkout = tmp_path / "checkout"
    (checkout / "benchmarks").mkdir(parents=True)
    (checkout / "benchmarks" / "__init__.py").write_text("")
    (checkout / "benchmarks" / "helper.py").write_text("CODE = 3\n")
    (checkout / "benchmarks" / "bench.py").write_text(
        "import sys\nfrom benchmarks.helper import CODE\nSEEN = []\n\n"
        "def main(argv):\n    SEEN.append((list(argv), list(sys.path)))\n    return CODE\n"
    )
    _installed_elsewhere(monkeypatch, tmp_path, checkout)
    path_before = list(sys.path)
    assert cli.checkout_root() == checkout
    assert cli.main(["bench", "--only", "solver"]) == 3
    seen = sys.modules["benchmarks.bench"].SEEN
    assert seen == [(["--only", "solver"], path_before)] and sys.path == path_before
    assert Path(sys.modules["benchmarks.bench"].__file__) == checkout / "benchmarks" / "bench.py"


@pytest.mark.parametrize("command", [["-m", "benchmarks.bench"], ["tools/bench.py"]])
def test_the_benchmarks_run_from_the_checkout(command: list[str]) -> None:
    """``python -m benchmarks.bench`` (a module of the checkout) and ``python tools/bench.py`` start the benchmark."""
    proc = subprocess.run(
        [sys.executable, *command, "--help"], cwd=REPO, capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: usrobot bench")


@pytest.mark.usefixtures("no_benchmarks_imported")
def test_the_real_benchmarks_leave_sys_path_alone() -> None:
    """The checkout's benchmark modules, imported as ``usrobot bench`` imports them, add nothing to ``sys.path``."""
    import importlib

    path_before = list(sys.path)
    bench = cli.checkout_benchmarks(REPO)
    for name in ("benchmarks.bench_monitor", "benchmarks.bench_reconstruct"):
        importlib.import_module(name)
    assert Path(bench.__file__) == REPO / "benchmarks" / "bench.py" and sys.path == path_before
