"""Smoke test of ``usrobot bench --quick`` (``benchmarks/bench.py`` through the command line's entry point): every
section runs and lands in the JSON (no timing asserted)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from usrobot import cli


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
