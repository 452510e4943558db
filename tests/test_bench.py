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
    for name in ("benchmarks.bench_monitor", "benchmarks.bench_reconstruct", "benchmarks.bench_latency_campaign",
                 "benchmarks.bench_latency_sweep"):
        importlib.import_module(name)
    assert Path(bench.__file__) == REPO / "benchmarks" / "bench.py" and sys.path == path_before


# -- issue 27's late-scanner benchmarks: their pure parts (no campaign, no sweep run here) -----------------------
def _jsonl(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_robot_time_of_the_poses_and_checks(tmp_path: Path) -> None:
    """From the campaign folder's files: the clock after the last pose, plus the final solve's re-servos, minus the
    temporal calibration before the first pose (0 without one); a stopped campaign's last record stands in."""
    from benchmarks.bench_latency_campaign import robot_time

    _jsonl(tmp_path / "samples.jsonl", [{"pose_index": 0, "t_s": 20.7}, {"pose_index": 1, "t_s": 26.3}])
    _jsonl(tmp_path / "failures.jsonl", [{"pose_index": 2, "t_s": 90.0}])
    _jsonl(tmp_path / "holdout.jsonl", [{"pose_index": 3, "t_s": 96.5, "holdout": True}])
    _jsonl(tmp_path / "temporal.jsonl", [{"time_offset_s": -0.3, "t_s": 15.84}])
    partial = robot_time(tmp_path)  # no summary yet: the campaign stopped before its finish
    assert partial["partial"] and partial["poses_and_checks_s"] == pytest.approx(96.5 - 15.84)
    summary = {"campaign_simulated_time_s": 96.5, "outlier_reservo_time_s": 7.25, "crossing_check_time_s": 9.0}
    (tmp_path / "campaign_summary.json").write_text(json.dumps(summary))
    rt = robot_time(tmp_path)
    assert not rt["partial"] and rt["before_first_pose_s"] == 15.84
    assert rt["poses_and_checks_s"] == pytest.approx(96.5 + 7.25 - 15.84)
    (tmp_path / "temporal.jsonl").unlink()  # the offset given: nothing before the first pose
    assert robot_time(tmp_path)["poses_and_checks_s"] == pytest.approx(96.5 + 7.25)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert robot_time(empty)["poses_and_checks_s"] is None


def test_latency_campaign_configs_and_verdicts() -> None:
    """The default campaign made late by the worlds' recipe, its planned poses, the ratio to L = 0, the targets."""
    from benchmarks import bench_latency_campaign as blc
    from benchmarks.worlds import late_config
    from usrobot.config import read_yaml

    base = read_yaml(REPO / "configs" / "sim.yaml")
    assert blc.campaign_config(0.15) == late_config(base, 0.15)
    assert blc.campaign_config(0.3, offset_known=True)["image_source"]["time_offset_s"] == -0.3
    assert blc.planned(blc.campaign_config(0.0)) == {"solve": 20, "validation": 5}

    def row(latency_s: float, seconds: float, mm: float = 0.03, samples: int = 20) -> dict:
        return {"latency_s": latency_s, "robot": {"poses_and_checks_s": seconds, "partial": False,
                                                  "before_first_pose_s": 15.8},
                "error": {"translation_mm": mm, "rotation_deg": 0.02}, "planned": {"solve": 20, "validation": 5},
                "samples": samples, "validation": 5, "trusted": True, "exit_code": 0}

    rows = [row(0.0, 110.0), row(0.15, 140.0), row(0.3, 150.0, mm=0.06), row(0.35, 120.0, samples=19)]
    blc.verdicts(rows)
    assert [r["time_ratio"] for r in rows] == pytest.approx([1.0, 140 / 110, 150 / 110, 120 / 110])
    assert [r["pass"] for r in rows] == [True, True, False, False]
    assert not rows[2]["targets"]["error"] and not rows[2]["targets"]["robot_time"]
    assert not rows[3]["targets"]["all_poses"] and rows[3]["targets"]["robot_time"]
    no_zero = [row(0.15, 140.0)]
    blc.verdicts(no_zero)  # no L = 0 row: no ratio, the time target not met
    assert no_zero[0]["time_ratio"] is None and not no_zero[0]["pass"]
    for r in rows:
        r.update(time_offset_s=-r["latency_s"], offset_error_ms=0.0, failed_poses=0, converge_median_s=2.5,
                 converge_max_s=4.0, wall_s=30.0, message="")
    text = blc.report({"rows": rows, "offset_known": False, "jitter_s": 0.005, "out": "x", "all_pass": False})
    assert text.count("\n| ") == 4 and "FAIL: error, robot_time" in text and "1.27x" in text  # a line per row
    assert "mean latency 1.25 ms" in text  # L = 0 < jitter: the latency clipped at 0
    assert blc.mean_latency_s(0.0, 0.005) == pytest.approx(0.00125) and blc.mean_latency_s(0.2, 0.005) == 0.2


def test_latency_sweep_configs_and_verdict(tmp_path: Path) -> None:
    """10 mm/s sweeps of the default world, on time or late (the recipe), the offset set when given; the truth as
    a calibration.json the sweep reads; within 10 % of the on-time straightness or not."""
    from benchmarks import bench_latency_sweep as bls
    from usrobot.config import parse_config
    from usrobot.spatial import SpatialCalibration
    from usrobot.sweep import sweep_calibration

    on_time = bls.sweep_config()
    assert on_time["sweep"]["speed_m_s"] == 0.01 and on_time["image_source"]["scanner_latency_s"] == 0.0
    assert on_time["image_source"]["scanner_latency_jitter_s"] == 0.0 and "time_offset_s" not in on_time["image_source"]
    late = bls.sweep_config(0.2, -0.2003)
    src = late["image_source"]
    assert src["scanner_latency_s"] == 0.2 and src["scanner_latency_jitter_s"] == 0.005
    assert src["time_offset_s"] == -0.2003 and "time_offset_s" not in bls.sweep_config(0.2)["image_source"]
    cfg = parse_config(late, "late.yaml")
    cal = sweep_calibration(cfg, str(bls.truth_calibration(late, tmp_path / "truth")))
    assert cal.calibration == SpatialCalibration(**late["sim"]["truth"]) and cal.center_rc == cfg.probe.center_rc()

    runs = {"on_time": {"points_rms_mm": 0.020, "volume_rms_mm": 0.040},
            "late_offset": {"points_rms_mm": 0.021, "volume_rms_mm": 0.045}}
    v = bls.verdict(runs)
    assert v["points_relative"] == pytest.approx(0.05) and v["points_ok"]
    assert v["volume_relative"] == pytest.approx(0.125) and not v["volume_ok"] and not v["pass"]
    assert not bls.verdict({"on_time": runs["on_time"], "late_offset": {}})["pass"]  # a sweep that did not run
    assert v["no_jitter_points_relative"] is None  # that run not there
    assert on_time["image_source"]["render"]["style"] == "disk" and bls.sweep_config(style="bmode") != on_time
    assert bls.sweep_config(0.2, -0.2, jitter_s=0.0)["image_source"]["scanner_latency_jitter_s"] == 0.0
    # the jitter across the string: v J / sqrt(3) of uniform jitter, none when the sweep runs along the string
    assert bls.jitter_rms_mm(0.01, 0.005, 90.0, 0) == pytest.approx(0.05 / 3**0.5)  # no filter: all of it
    assert bls.jitter_rms_mm(0.01, 0.005, 90.0, 50) == pytest.approx(0.05 / 3**0.5 * 0.2787, rel=1e-3)
    assert bls.jitter_rms_mm(0.01, 0.005, 0.0, 50) == 0.0
