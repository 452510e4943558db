"""``usrobot solve DIR`` on bad journals: torn lines, NaN poses, non-rigid matrices -> exit 2, one clear line.

The folder is a ``campaign.yaml`` copied from ``configs/sim.yaml`` and a hand-written ``samples.jsonl`` of exact
samples of a point phantom seen through the simulated truth; one line is then broken per case.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot.campaign import RIGIDITY_TOL
from usrobot.cli import main
from usrobot.config import load_config

N = 10
POINT = np.array([0.507, -0.003, 0.209])


def _samples(repo: Path, seed: int = 4) -> list[dict]:
    """Exact samples: flange poses that put the phantom point at random pixels, tilted up to ~20 deg."""
    cfg = load_config(repo / "configs" / "sim.yaml")
    truth = cfg.world.options.truth
    center = np.asarray(cfg.probe.center_rc())
    ee_T_probe = truth.ee_T_probe()
    rng = np.random.default_rng(seed)
    out = []
    for k in range(N):
        px = np.array([rng.uniform(120, 460), rng.uniform(160, 610)])
        q = np.append(truth.pixels_to_probe(px[None, :], center)[0], 0.0)
        R = geo.rotation_from_theta_u(rng.normal(0, np.deg2rad(12), 3))
        base_T_probe = geo.make_T(R, POINT - R @ q)
        T = base_T_probe @ geo.inv(ee_T_probe)
        out.append({"pose_index": k, "base_T_ee": T.tolist(), "pixel": {"row": px[0], "col": px[1]}})
    return out


def _folder(repo: Path, tmp_path: Path, samples: list[dict], lines: list[str] | None = None) -> Path:
    d = tmp_path / "campaign"
    d.mkdir()
    shutil.copy(repo / "configs" / "sim.yaml", d / "campaign.yaml")
    text = [json.dumps(s) for s in samples] if lines is None else lines
    (d / "samples.jsonl").write_text("".join(t + "\n" for t in text))
    return d


def _solve(d: Path, capsys) -> tuple[int, str, str]:
    code = main(["solve", str(d)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _assert_refused(code: int, err: str, d: Path, line: int, reason: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line, no traceback
    assert "Traceback" not in err
    assert lines[0].startswith(f"config error: {d / 'samples.jsonl'}: line {line}"), lines[0]
    assert re.search(reason, lines[0]), lines[0]
    assert not (d / "calibration.json").exists()


def test_good_journal_solves(repo, tmp_path, capsys) -> None:
    samples = _samples(repo)
    d = _folder(repo, tmp_path, samples)
    code, out, err = _solve(d, capsys)
    assert code == 0, err
    cal = json.loads((d / "calibration.json").read_text())
    truth = load_config(repo / "configs" / "sim.yaml").world.options.truth
    assert "calibration from 10 samples" in out
    assert cal["n_samples"] == N
    assert abs(cal["sx_m_per_px"] / truth.sx_m_per_px - 1) < 1e-6
    np.testing.assert_allclose(cal["point_base_m"], POINT, atol=1e-7)


def _tracker_rotation(R: np.ndarray, level: float, rng: np.random.Generator) -> np.ndarray:
    """``R`` made orthonormal only to ``level``: ``R (I + S/2)``, ``S`` symmetric with max |entry| = level."""
    S = rng.normal(size=(3, 3))
    S = S + S.T
    S *= level / np.max(np.abs(S))
    return R @ (np.eye(3) + S / 2)


def test_tracker_grade_orthonormality_passes(repo, tmp_path, capsys) -> None:
    """Every rotation orthonormal only to 1e-3 (|R^T R - I| ~ 1e-3, as real trackers give) is accepted."""
    rng = np.random.default_rng(0)
    samples = _samples(repo)
    for s in samples:
        T = np.array(s["base_T_ee"])
        T[:3, :3] = _tracker_rotation(T[:3, :3], 1e-3, rng)
        assert 1e-3 * 0.9 < geo.rigidity_error(T[:3, :3]) < RIGIDITY_TOL
        s["base_T_ee"] = T.tolist()
    d = _folder(repo, tmp_path, samples)
    code, _, err = _solve(d, capsys)
    assert code == 0, err


@pytest.mark.parametrize("level", [2e-2, 1.0])
def test_non_rigid_matrix_is_refused_with_its_line(repo, tmp_path, capsys, level) -> None:
    rng = np.random.default_rng(1)
    samples = _samples(repo)
    T = np.array(samples[6]["base_T_ee"])
    T[:3, :3] = _tracker_rotation(T[:3, :3], level, rng)
    assert geo.rigidity_error(T[:3, :3]) > RIGIDITY_TOL
    samples[6]["base_T_ee"] = T.tolist()
    d = _folder(repo, tmp_path, samples)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, 7, r"line 7\.base_T_ee: rotation is not rigid: error .* > tolerance 0\.005")


def test_scaled_rotation_is_refused(repo, tmp_path, capsys) -> None:
    """A pose in millimetres or a scaled matrix is not a rigid motion."""
    samples = _samples(repo)
    T = np.array(samples[2]["base_T_ee"])
    T[:3, :3] *= 1.01
    samples[2]["base_T_ee"] = T.tolist()
    d = _folder(repo, tmp_path, samples)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, 3, "not rigid")


@pytest.mark.parametrize("where", ["middle", "last"])
def test_torn_line_is_refused_with_its_line(repo, tmp_path, capsys, where) -> None:
    lines = [json.dumps(s) for s in _samples(repo)]
    k = 4 if where == "middle" else len(lines) - 1
    lines[k] = lines[k][: len(lines[k]) // 2]  # a write cut short
    d = _folder(repo, tmp_path, [], lines)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, k + 1, "torn or invalid JSON")


def test_torn_tail_without_newline_is_refused(repo, tmp_path, capsys) -> None:
    lines = [json.dumps(s) for s in _samples(repo)]
    d = _folder(repo, tmp_path, [], lines)
    with open(d / "samples.jsonl", "a") as fh:
        fh.write('{"pose_index": 10, "base_T_ee": [[1.0, 0.0')
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, N + 1, "torn or invalid JSON")


@pytest.mark.parametrize(
    ("literal", "place"),
    [("NaN", "pose"), ("Infinity", "pose"), ("-Infinity", "pose"), ("NaN", "pixel")],
)
def test_non_finite_values_are_refused_with_their_line(repo, tmp_path, capsys, literal, place) -> None:
    """``json`` reads NaN / Infinity literals (Python wrote them): they must not reach the solver."""
    samples = _samples(repo)
    lines = [json.dumps(s) for s in samples]
    rec = samples[3]
    if place == "pose":
        rec["base_T_ee"][1][3] = float(literal.replace("Infinity", "inf"))
    else:
        rec["pixel"]["col"] = float(literal)
    lines[3] = json.dumps(rec)  # json.dumps writes NaN / Infinity / -Infinity
    assert literal in lines[3]
    d = _folder(repo, tmp_path, [], lines)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, 4, "NaN or infinite value")


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda r: r.pop("base_T_ee"), "lacks a valid base_T_ee or pixel"),
        (lambda r: r.pop("pixel"), "lacks a valid base_T_ee or pixel"),
        (lambda r: r.__setitem__("pixel", {"row": "abc", "col": 1.0}), "lacks a valid base_T_ee or pixel"),
        (lambda r: r.__setitem__("base_T_ee", [[1.0, 0.0], [0.0, 1.0]]), r"must be 4x4, got \(2, 2\)"),
        (lambda r: r["base_T_ee"].__setitem__(3, [0.0, 0.0, 1.0, 1.0]), "bottom row"),
    ],
)
def test_malformed_samples_are_refused_with_their_line(repo, tmp_path, capsys, mutate, reason) -> None:
    samples = _samples(repo)
    mutate(samples[5])
    d = _folder(repo, tmp_path, samples)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, 6, reason)


@pytest.mark.parametrize("line", ["[1, 2, 3]", "null", '"text"', "42"])
def test_a_line_that_is_not_an_object_is_refused(repo, tmp_path, capsys, line) -> None:
    lines = [json.dumps(s) for s in _samples(repo)]
    lines.insert(2, line)
    d = _folder(repo, tmp_path, [], lines)
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, 3, "lacks a valid base_T_ee or pixel")


def test_binary_garbage_line_is_refused(repo, tmp_path, capsys) -> None:
    lines = [json.dumps(s) for s in _samples(repo)]
    d = _folder(repo, tmp_path, [], lines)
    with open(d / "samples.jsonl", "ab") as fh:
        fh.write(b"\x00\xff\xfe\x89PNG\r\n")
    code, _, err = _solve(d, capsys)
    _assert_refused(code, err, d, N + 1, "torn or invalid JSON")


def test_too_few_and_no_samples_are_clear(repo, tmp_path, capsys) -> None:
    samples = _samples(repo)
    d = _folder(repo, tmp_path, samples[:4])
    code, _, err = _solve(d, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"config error: {d / 'samples.jsonl'}" in err and "4 samples, at least 6 needed" in err
    (d / "samples.jsonl").write_text("")
    code, _, err = _solve(d, capsys)
    assert code == 2 and "no samples recorded" in err and len(err.strip().splitlines()) == 1
    (d / "samples.jsonl").unlink()
    code, _, err = _solve(d, capsys)
    assert code == 2 and "missing samples.jsonl" in err


def test_no_campaign_yaml_is_clear(tmp_path, capsys) -> None:
    code, _, err = _solve(tmp_path, capsys)
    assert code == 2 and "no campaign here" in err and len(err.strip().splitlines()) == 1
