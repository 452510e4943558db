"""The worlds benchmark's pieces (no campaign is run here): the lab distribution, the configs it writes, the
error / sigma bookkeeping and the classification."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from usrobot.config import parse_config
from usrobot.spatial import SpatialCalibration

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("worlds_bench", ROOT / "benchmarks" / "worlds.py")
worlds = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(worlds)


@pytest.fixture(scope="module")
def base() -> dict:
    return yaml.safe_load((ROOT / "configs" / "sim.yaml").read_text())


def test_labs_are_deterministic_valid_configs_with_the_rough_guess_unchanged(base) -> None:
    a = [worlds.lab_config(base, worlds.draw_lab(np.random.default_rng(5), base)) for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(5)
    views = []
    for _ in range(40):
        cfg = worlds.lab_config(base, worlds.draw_lab(rng, base))
        assert cfg["probe"] == base["probe"] and cfg["servo"] == base["servo"]
        assert cfg["campaign"]["generate"]["count"] == base["campaign"]["generate"]["count"]
        parse_config(cfg, "lab.yaml")  # every lab is a valid campaign config
        look = cfg["image_source"]["render"]  # B-mode sections (the default), speckle and gain drawn per lab
        assert look["style"] == "bmode" and 10.0 <= look["speckle_mean"] <= 30.0 and 0.8 <= look["gain"] <= 1.2
        v = worlds.start_view(cfg)
        views.append(v["sections_in_view"])
        assert 3.0 - 1e-6 <= abs(v["crossing_plane_distance_mm"]) <= 16.0 + 1e-6  # PLACEMENT_DEPTH_M
    assert views.count(2) > 25 and views.count(1) >= 2  # mostly in view, some with a hidden section


def test_issue_lab_has_a_section_below_the_image(base) -> None:
    v = worlds.start_view(worlds.named_lab_config(base, "issue13"))
    assert v["sections_in_view"] == 1 and v["section_pixels"][1][0] > 575


def test_compare_and_classify() -> None:
    truth = SpatialCalibration(sx_m_per_px=1e-4, sy_m_per_px=1.2e-4, translation_m=(0.2, 0.0, 0.0),
                               euler_xyz_deg=(1.0, 2.0, 3.0))
    calib = {**truth.model_dump(mode="json"), "std": {k: 1e-9 for k in worlds.PARAMS}}
    calib["translation_m"] = [0.2003, 0.0, 0.0]
    calib["std"]["tx_m"] = 1e-4
    rec = worlds.compare(calib, truth)
    assert rec["error"]["translation_mm"] == pytest.approx(0.3)
    assert rec["z"]["tx_m"] == pytest.approx(3.0) and rec["z"]["ty_m"] == 0.0
    ok = {"exit_code": 0, **rec}
    assert worlds.classify(ok) == "accurate"
    calib["translation_m"] = [0.2006, 0.0, 0.0]
    assert worlds.classify({"exit_code": 0, **worlds.compare(calib, truth)}) == "silently_wrong"
    assert worlds.classify({"exit_code": 0}) == "silently_wrong"  # exit 0 without a calibration to check
    assert worlds.classify({"exit_code": 1}) == "refused"
    assert worlds.classify({"exit_code": 7}) == "crashed" and worlds.classify({"exit_code": None}) == "crashed"
    stats = worlds.z_stats([ok, ok])
    assert stats["tx_m"]["mean"] == pytest.approx(3.0) and stats["tx_m"]["rms"] == pytest.approx(3.0)
    assert math.isnan(worlds.z_stats([])["tx_m"]["mean"])


@pytest.mark.slow
def test_a_drawn_lab_with_a_hidden_section_is_refused_with_what_to_do(base, tmp_path) -> None:
    """Lab 2 of seed 1 (a section outside the image at the start pose), run as the benchmark runs it (its own
    ``usrobot run`` process): refused before any pose with a message a user can act on, nothing recorded."""
    rng = np.random.default_rng(1)
    labs = [worlds.lab_config(base, worlds.draw_lab(rng, base)) for _ in range(3)]
    assert worlds.start_view(labs[2])["sections_in_view"] == 1
    rec = worlds.run_lab(2, labs[2], tmp_path / "lab", timeout_s=120)
    assert rec["outcome"] == "refused" and rec["exit_code"] == 1 and rec["n_samples"] == 0
    assert "only one wire section is visible at the start pose" in rec["message"]
    assert "move the probe so that both wire sections are in the image" in rec["message"]
