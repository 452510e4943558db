"""The campaign end to end on the simulated world (shortened), resume after a torn journal, offline solve."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO, apply_edits
from margins import assert_calibration_honest, at_least, campaign_truth, within

from usrobot.cli import main
from usrobot.config import read_yaml

pytestmark = [pytest.mark.slow, pytest.mark.closed_loop]  # end to end: not in the quick loop (pytest -m 'not slow')

#: On round disks: the figures here (the volume's straightness < 0.1 mm above all) were taken on them. On the default
#: B-mode sections this short campaign's volume straightness measured 0.108 mm (the 20-pose one: 0.045 mm); the
#: campaign on B-mode frames: tests/test_vision_bmode.py
SHORT = {
    "image_source.render.style": "disk",
    "campaign.generate": {"count": 8, "seed": 3, "max_tilt_deg": 15,
                          "region_px": {"row_min": 120, "row_max": 460, "col_min": 160, "col_max": 610}},
    "campaign.hold_frames": 5,
    "campaign.holdout_poses": 2,
    "campaign.validation": {"enabled": True, "duration_s": 6, "period_s": 3, "start_offset_m": [0.0, 0.12, 0.0]},
}
#: the same without the verification run and the sweep (the tests that resume or re-solve a copy)
BARE = {**SHORT, "campaign.verification": {"enabled": False}, "campaign.validation": {"enabled": False}}


def _write(repo, tmp_path, edits, name="short.yaml"):
    import yaml

    data = apply_edits(read_yaml(repo / "configs" / "sim.yaml"), edits)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("campaign")
    cfg = _write(REPO, tmp, SHORT)
    out = tmp / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    return out


def test_campaign_recovers_the_true_calibration(campaign_dir):
    calib = json.loads((campaign_dir / "calibration.json").read_text())
    assert_calibration_honest(calib, campaign_truth(campaign_dir))
    assert calib["n_samples"] == 8
    for key in ("sx_m_per_px", "sy_m_per_px", "translation_m", "euler_xyz_deg", "ee_T_probe", "point_base_m",
                "rms_residual_mm", "std", "condition_number"):
        assert key in calib
    assert calib["trusted"] is True and calib["trust_reason"] is None and calib["outlier_actions"] == []
    acc = calib["accuracy"]  # the validation poses were not solved on; they reconstruct the point
    assert acc["n_validation_poses"] == 2 and 0 < acc["pra_mean_mm"] <= acc["pra_max_mm"]
    within("PRA max (mm)", acc["pra_max_mm"], 0.1)
    assert 0 < acc["cr_mm"]
    within("CR (mm)", acc["cr_mm"], 0.2)
    assert calib["sample_poses"] == list(range(8))


def test_campaign_outputs(campaign_dir):
    lines = (campaign_dir / "samples.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    assert sorted(r["pose_index"] for r in recs) == list(range(8))
    for r in recs:
        assert np.asarray(r["base_T_ee"]).shape == (4, 4)
        assert set(r["pixel"]) == {"row", "col"}
        c = r["crossing_check"]  # every sample verified, and moved onto the crossing the check measured
        assert c["corrected"]
        within("held separation (px)", c["held_separation_px"], 2.0)
        at_least("check separation (px)", min(c["separation_px"]), 10)
        assert set(r["held"]) == {"base_T_ee", "pixel"}
    holdout = [json.loads(x) for x in (campaign_dir / "holdout.jsonl").read_text().splitlines()]
    assert [r["pose_index"] for r in holdout] == [8, 9] and all(r["holdout"] for r in holdout)
    assert len(list((campaign_dir / "poses").glob("*_telemetry.csv"))) == 10
    html = (campaign_dir / "report.html").read_text()
    assert "data:image/png;base64," in html and "Validation sweep" in html and "Verification" in html
    assert "Calibration trusted" in html and "PRA mean" in html and "CR (image corners" in html
    assert "Per-pose verification (crossing check)" in html and html.count("sample (corrected)") == 10
    summary = json.loads((campaign_dir / "campaign_summary.json").read_text())
    check = summary["crossing_check"]
    assert check["verified"] == check["converged"] == 10 and check["rejected"] == 0
    assert 0 < check["robot_time_s_per_pose"]
    within("check robot time per pose (s)", check["robot_time_s_per_pose"], 1.5)
    v = summary["validation"]
    at_least("straightness improvement", v["rms_initial_mm"] / v["rms_calibrated_mm"], 5)
    assert summary["verification"]["calibrated"]["converged"]


def test_campaign_reports_the_volume_straightness_and_exports_the_calibration(campaign_dir):
    from usrobot.formats.export import load_calibration, plus_image_to_probe
    from usrobot.formats.plus_xml import read_plus_config

    calib = json.loads((campaign_dir / "calibration.json").read_text())
    s = calib["straightness"]
    within("volume straightness (mm)", s["volume_rms_calibrated_mm"], 0.1)
    at_least("volume straightness improvement", s["volume_rms_initial_mm"] / s["volume_rms_calibrated_mm"], 5)
    within("points straightness (mm)", s["points_rms_calibrated_mm"], 0.1)
    assert s["volume_voxel_mm"] == 0.25
    summary = json.loads((campaign_dir / "campaign_summary.json").read_text())
    assert summary["validation"]["volume_calibrated"]["rms_mm"] == s["volume_rms_calibrated_mm"]
    assert "reconstructed volume (0.25 mm voxels)" in (campaign_dir / "report.html").read_text()
    assert summary["export"] == ["export/PlusDeviceSet_usrobot_ImageToProbe.xml", "export/ImageToProbe.h5",
                                 "export/ImageToProbe.tfm"]
    info = load_calibration(campaign_dir)
    (t,) = read_plus_config(campaign_dir / summary["export"][0]).transforms
    assert np.allclose(t.matrix, plus_image_to_probe(info["calibration"], info["center_rc"]), atol=1e-6)


def test_run_refuses_an_existing_campaign(campaign_dir, capsys):
    assert main(["run", str(campaign_dir / "campaign.yaml"), "--out", str(campaign_dir)]) == 2
    assert "already holds a campaign" in capsys.readouterr().err


def test_solve_offline_reproduces_the_result(campaign_dir, tmp_path):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(campaign_dir, d)
    before = json.loads((d / "calibration.json").read_text())
    assert main(["solve", str(d)]) == 0
    after = json.loads((d / "calibration.json").read_text())
    assert np.allclose(before["translation_m"], after["translation_m"], atol=1e-9)


def test_resume_skips_recorded_poses_and_drops_a_torn_line(repo, tmp_path, capsys):
    edits = dict(SHORT)
    edits["campaign.verification"] = {"enabled": False}
    edits["campaign.validation"] = {"enabled": False}
    cfg = _write(repo, tmp_path, edits)
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    lines = (out / "samples.jsonl").read_text().splitlines()
    # simulate a crash after pose 4: keep 5 samples and a half-written sixth
    (out / "samples.jsonl").write_text("\n".join(lines[:5]) + "\n" + lines[5][: len(lines[5]) // 2])
    (out / "calibration.json").unlink()
    capsys.readouterr()
    assert main(["resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "torn last line" in err
    recs = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    assert recs[:5] == [json.loads(x) for x in lines[:5]]  # what was recorded before the crash is kept as is
    failed = []
    if (out / "failures.jsonl").exists():
        failed = [json.loads(x)["pose_index"] for x in (out / "failures.jsonl").read_text().splitlines()]
    idx = [r["pose_index"] for r in recs] + failed
    # every pose recorded exactly once (as a sample, or as a failure with its reason), none twice
    assert sorted(idx) == list(range(8)) and len(idx) == len(set(idx))
    assert 5 in idx and len(recs) >= 6
    assert (out / "calibration.json").exists()


def test_servo_model_is_refined_from_the_samples(campaign_dir):
    """From ``refine_model.after_samples`` (6) on, each pose is servoed with the calibration solved on the
    samples before it; the journal says which, and the summary lists every solve with its figures."""
    recs = [json.loads(x) for x in (campaign_dir / "samples.jsonl").read_text().splitlines()]
    assert [r["servo_model_samples"] for r in recs] == [0, 0, 0, 0, 0, 0, 6, 7]
    summary = json.loads((campaign_dir / "campaign_summary.json").read_text())
    updates = summary["servo_model_updates"]
    assert [u["n_samples"] for u in updates] == [6, 7, 8]
    assert all(u["used"] for u in updates)
    for u in updates:
        within("update residual RMS (mm)", u["rms_residual_mm"], 1.0)
        assert u["condition_number"] > 1
    report = (campaign_dir / "report.html").read_text()
    assert "servoed with the solve on the samples so far from 6 samples on; 3 solves, 3 used" in report


def test_an_untrusted_solve_is_not_used_for_the_servo(repo, tmp_path):
    """A solve that fits worse than ``max_residual_rms_m`` leaves the servo on the configured calibration."""
    edits = dict(SHORT)
    edits["campaign.verification"] = {"enabled": False}
    edits["campaign.validation"] = {"enabled": False}
    edits["campaign.refine_model"] = {"enabled": True, "after_samples": 6, "max_residual_rms_m": 1e-9}
    out = tmp_path / "out"
    assert main(["run", str(_write(repo, tmp_path, edits)), "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    assert [r["servo_model_samples"] for r in recs] == [0] * 8
    updates = json.loads((out / "campaign_summary.json").read_text())["servo_model_updates"]
    assert [u["n_samples"] for u in updates] == [6, 7, 8]
    assert not any(u["used"] for u in updates)
    assert all("RMS residual" in u["reason"] for u in updates)
    report = (out / "report.html").read_text()
    assert "never (no solve was trusted); 3 solves, 0 used" in report
    assert report.count("not used: RMS residual") == 3


def test_resumed_campaign_servos_with_the_model_of_its_samples(repo, tmp_path):
    edits = dict(SHORT)
    edits["campaign.verification"] = {"enabled": False}
    edits["campaign.validation"] = {"enabled": False}
    out = tmp_path / "out"
    assert main(["run", str(_write(repo, tmp_path, edits)), "--out", str(out), "--quiet"]) == 0
    lines = (out / "samples.jsonl").read_text().splitlines()
    (out / "samples.jsonl").write_text("\n".join(lines[:6]) + "\n")  # as if stopped after pose 5
    (out / "calibration.json").unlink()
    assert main(["resume", str(out), "--quiet"]) == 0
    recs = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    assert [r["servo_model_samples"] for r in recs] == [0, 0, 0, 0, 0, 0, 6, 7]


@pytest.fixture(scope="module")
def bare_dir(tmp_path_factory):
    """A finished campaign without verification run and sweep, for the tests that change a copy of it."""
    tmp = tmp_path_factory.mktemp("bare")
    out = tmp / "out"
    assert main(["run", str(_write(REPO, tmp, BARE)), "--out", str(out), "--quiet"]) == 0
    return out


def _copy_with_outlier(src, dst, pose: int):
    """A copy of a campaign folder whose sample of ``pose`` is 40 px off (as a false crossing would be)."""
    import shutil

    shutil.copytree(src, dst)
    recs = [json.loads(x) for x in (dst / "samples.jsonl").read_text().splitlines()]
    for r in recs:
        if r["pose_index"] == pose:
            r["pixel"]["row"] += 40.0
    (dst / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (dst / "calibration.json").unlink()
    return dst


def test_an_outlier_is_re_servoed_once_and_replaced(bare_dir, tmp_path, capsys):
    """Point 3: the solve flags the bad sample; the campaign servoes that pose again (a new pose index, with
    ``redo_of``), solves with the new sample instead, and says so in calibration.json and the summary lines."""
    d = _copy_with_outlier(bare_dir, tmp_path / "copy", pose=3)
    capsys.readouterr()
    assert main(["resume", str(d), "--quiet"]) == 0
    out = capsys.readouterr().out
    recs = [json.loads(x) for x in (d / "samples.jsonl").read_text().splitlines()]
    redo = [r for r in recs if r.get("redo_of") is not None]
    assert [(r["pose_index"], r["redo_of"]) for r in redo] == [(10, 3)]  # after the 8 + 2 planned poses
    calib = json.loads((d / "calibration.json").read_text())
    assert calib["trusted"] and not calib["warnings"] and calib["n_samples"] == 8
    assert 3 not in calib["sample_poses"] and 10 in calib["sample_poses"]
    assert calib["outlier_actions"] == [
        {"action": "re-servoed", "pose_index": 3, "new_pose_index": 10, "result": "sample"}
    ]
    assert_calibration_honest(calib, campaign_truth(d))
    assert "outliers: pose 3 re-servoed (new sample, pose 10)" in out and "calibration trusted" in out


def test_an_outlier_left_is_dropped_offline_and_said(bare_dir, tmp_path, capsys):
    """``usrobot solve`` applies the campaign's policy without the robot: the flagged sample dropped, recorded."""
    d = _copy_with_outlier(bare_dir, tmp_path / "copy", pose=5)
    assert main(["solve", str(d)]) == 0
    calib = json.loads((d / "calibration.json").read_text())
    assert calib["trusted"] and calib["n_samples"] == 7 and 5 not in calib["sample_poses"]
    (act,) = calib["outlier_actions"]
    assert act["action"] == "dropped" and act["pose_index"] == 5 and act["held_out_distance_mm"] > 2.0
    assert calib["accuracy"]["n_validation_poses"] == 2
    assert "outliers: pose 5 dropped" in capsys.readouterr().out


def test_a_residual_over_the_limit_is_not_trusted_exit_1_files_written(bare_dir, tmp_path, capsys):
    import shutil

    import yaml

    d = tmp_path / "copy"
    shutil.copytree(bare_dir, d)
    cfg = yaml.safe_load((d / "campaign.yaml").read_text())
    cfg["campaign"]["max_residual_rms_m"] = 1e-6  # 1 um: no real campaign fits that well
    (d / "campaign.yaml").write_text(yaml.safe_dump(cfg))
    (d / "calibration.json").unlink()
    capsys.readouterr()
    assert main(["resume", str(d), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "calibration not trusted: RMS residual" in err and "campaign.max_residual_rms_m (0.001 mm)" in err
    calib = json.loads((d / "calibration.json").read_text())
    assert calib["trusted"] is False and "RMS residual" in calib["trust_reason"]
    assert "Calibration NOT TRUSTED" in (d / "report.html").read_text()
    assert (d / "campaign_summary.json").exists()
