"""The worlds benchmark's pieces (no campaign is run here): the lab distribution, the configs it writes, the
error / sigma bookkeeping and the classification."""

from __future__ import annotations

import copy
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


def _flat(d: dict, prefix: str = "") -> dict:
    """``{"a.b": value}`` of a nested mapping (the leaves)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _changed(a: dict, b: dict) -> set[str]:
    """The leaf keys whose values differ between two nested mappings (present in one only included)."""
    fa, fb = _flat(a), _flat(b)
    return {k for k in fa.keys() | fb.keys() if fa.get(k, "absent") != fb.get(k, "absent")}


#: what the late world recipe may change (issue 27): the scanner's latency, the servo's declared delay, the phase
#: (the shipped sim configs are late already: on them only the latency and jitter differ)
LATE_KEYS = {"image_source.scanner_latency_s", "image_source.scanner_latency_jitter_s", "servo.max_delay_s",
             "campaign.temporal_calibration.enabled"}


def _on_time(cfg: dict) -> dict:
    """A config's world on time, its frames declared so (what the recipe undoes)."""
    out = copy.deepcopy(cfg)
    out["image_source"].update(scanner_latency_s=0.0, scanner_latency_jitter_s=0.0)
    out["servo"]["max_delay_s"] = 0.0
    out["campaign"].pop("temporal_calibration", None)
    return out


def test_the_late_world_recipe(base) -> None:
    """L late, jitter 5 ms, no declared on-time frames, the offset measured by the campaign, or given as -L."""
    late = worlds.late_config(_on_time(base), 0.3)
    src = late["image_source"]
    assert src["scanner_latency_s"] == 0.3 and src["scanner_latency_jitter_s"] == 0.005
    assert "max_delay_s" not in late["servo"]
    assert late["campaign"]["temporal_calibration"] == {"enabled": True} and "time_offset_s" not in src
    assert _changed(_on_time(base), late) == LATE_KEYS
    shipped = worlds.late_config(base, 0.3)  # the shipped world is late already: only its latency changes
    assert _changed(base, shipped) == {"image_source.scanner_latency_s"} and shipped["campaign"] == late["campaign"]
    known = worlds.late_config(_on_time(base), 0.15, offset_known=True)
    assert known["image_source"]["time_offset_s"] == -0.15 and "temporal_calibration" not in known["campaign"]
    cfg = parse_config(late, "late.yaml")  # a valid campaign config that measures its offset
    assert cfg.campaign.temporal_calibration.enabled and not cfg.image_source.time_offset_set
    assert parse_config(known, "known.yaml").image_source.time_offset_s == -0.15
    assert base == yaml.safe_load((ROOT / "configs" / "sim.yaml").read_text())  # the base is not changed


def test_late_labs_leave_every_other_draw_as_it_was(base) -> None:
    """``--latency-max-s``: L ~ U(0, max) per lab from a generator of its own; every other key of every lab, the
    world, the look and the seeds, is what the same seed draws without late labs (and what it drew before)."""
    plain = worlds.draw_labs(base, 12, 1)
    rng = np.random.default_rng(1)
    assert plain == [worlds.lab_config(base, worlds.draw_lab(rng, base)) for _ in range(12)]
    late = worlds.draw_labs(base, 12, 1, latency_max_s=0.35)
    assert late == worlds.draw_labs(base, 12, 1, latency_max_s=0.35)  # deterministic
    Ls = [cfg["image_source"]["scanner_latency_s"] for cfg in late]
    assert all(0.0 <= L <= 0.35 for L in Ls) and len(set(Ls)) == len(Ls)
    for p, q, L in zip(plain, late, Ls, strict=True):
        assert q == worlds.late_config(p, L)
        assert _changed(p, q) <= LATE_KEYS and q["image_source"]["scanner_latency_s"] == L
    parse_config(late[0], "lab.yaml")
    # more labs: the first ones keep their latency (it comes from each lab's own seeds, not from the count)
    assert [c["image_source"]["scanner_latency_s"] for c in worlds.draw_labs(base, 14, 1, 0.35)[:12]] == Ls


def test_the_late_labs_figures(tmp_path) -> None:
    """Each lab's measured offset is read from its temporal journal; the summary says how far the worst is."""
    out = tmp_path / "run"
    out.mkdir()
    assert worlds.measured_offset(out) is None
    (out / "temporal.jsonl").write_text('{"time_offset_s": -0.2101, "t_s": 15.8}\n')
    assert worlds.measured_offset(out) == -0.2101
    labs = [{"latency_s": 0.21, "time_offset_s": -0.2101}, {"latency_s": 0.05, "time_offset_s": None},
            {"latency_s": 0.3, "time_offset_s": -0.3004}]
    stats = worlds.latency_stats(labs)
    assert stats["labs"] == 3 and stats["offset_measured"] == 2 and stats["latency_s_range"] == [0.05, 0.3]
    assert stats["worst_offset_error_ms"] == pytest.approx(0.4)
    assert worlds.latency_stats([{"latency_s": None}]) is None
    # the shipped late config's labs (no --latency-max-s): said so, and each lab's L and offset in the table
    assert worlds.latency_source({"latency_max_s": None}) == "L and its jitter the base config's"
    assert worlds.latency_source({"latency_max_s": 0.35}) == "L ~ U(0, 0.35) s, jitter 5 ms"
