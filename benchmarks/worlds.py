"""Worlds benchmark: the default campaign in N simulated labs it has never seen.

Each lab is ``configs/sim.yaml`` with its ``sim:`` world redrawn from the distribution below and everything
else unchanged (in particular the rough guess ``probe.initial_calibration`` the controller starts from). Every
lab runs ``usrobot run`` in its own subprocess (``--jobs`` at a time) and is classified from its exit code and
its ``calibration.json``:

- **accurate**: exit 0 and the calibration within ``TOLERANCE`` of the truth;
- **refused**: a non-zero exit other than 7, with its one-line message (read it: is it a reason a user can act
  on?);
- **crashed**: exit 7 (internal error) or no exit at all (killed after ``--timeout``);
- **silently wrong**: exit 0 but an error over ``TOLERANCE``: the case that must never happen.

Per lab it also writes the signed error and the error / sigma of every parameter (sigma from
``calibration.json`` ``std``) and, from ``samples.jsonl`` replayed in the lab's world, how far the image plane
was from the crossing at each recorded pose and how far the recorded pixel was from the crossing's true
projection (the audit behind point 6).

Distribution (``draw_lab``; one ``numpy`` generator seeded by ``--seed`` draws every lab in turn):

- truth: ``Sx, Sy ~ U(0.09, 0.15)`` mm/px; translation = the paper's (206, -7, 1) mm + ``U(+-25, +-15, +-8)``
  mm; X-Y-Z Euler angles ``U(-4, 4)`` deg each;
- phantom: crossing = the default crossing + ``U(-4, 4)`` mm on each base axis; each wire tilted ``U(15, 30)``
  deg from the base z axis, wire 1 at azimuth ``U(0, 360)`` deg and wire 2 ``U(140, 220)`` deg further round;
  the validation string keeps its offset from the crossing;
- start pose: the default flange pose + ``U(-5, 5)`` mm on each axis, ``U(-2, 2)`` deg on each Euler angle;
- seeds: ``sim.seed``, ``image_source.render.seed`` and ``campaign.generate.seed`` each ``U{1, 10000}``;
- image look: the base config's ``render.style`` (``bmode`` in ``configs/sim.yaml``: sections like the
  real B-mode crops) with ``render.speckle_mean ~ U(10, 30)`` and ``render.gain ~ U(0.8, 1.2)``, drawn from a
  generator seeded by the lab's render seed, so the worlds above are the same draws as before the look was
  added (a disk run of the same labs: ``--style disk``).

About a quarter of these labs have one wire section outside the image at the start pose (the truth moves the
image plane away from where the rough guess expects it): ``start_view`` says which.

Late labs (issue 27, ``--latency-max-s LMAX``): each drawn lab's scanner shows its frames ``L ~ U(0, LMAX)`` s
late (``scanner_latency_s``, jitter ``LATE_JITTER_S``), and the campaign measures the offset itself as its first
phase (``late_config``: the late world recipe). L comes from a generator of its own, seeded by the lab's three
seeds (``draw_latency``), so the labs' other draws are the same with and without the option; the named labs stay
on time. Each lab's record has ``latency_s`` and ``time_offset_s`` (the offset the campaign measured; -L is right).

    python benchmarks/worlds.py [--count 50] [--seed 1] [--jobs 2] [--out out/worlds] [--timeout 900]
                                [--latency-max-s 0.35]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import copy
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from usrobot import geometry as geo
from usrobot.campaign.solve import calibration_error
from usrobot.sim.world import SimWorldOptions, World
from usrobot.spatial import SpatialCalibration

ROOT = Path(__file__).resolve().parents[1]
BASE_CONFIG = ROOT / "configs" / "sim.yaml"

#: An exit-0 calibration farther than this from the truth is "silently wrong".
TOLERANCE = {"translation_mm": 0.5, "rotation_deg": 0.3, "sx_percent": 0.5, "sy_percent": 0.5}
#: Parameters of the error / sigma statistics: (name in calibration.json ``std``, unit factor to the error).
PARAMS = ("sx_m_per_px", "sy_m_per_px", "tx_m", "ty_m", "tz_m", "euler_a_deg", "euler_b_deg", "euler_c_deg")
#: Error / sigma targets of point 6, and the worst errors allowed there.
Z_MEAN_MAX, Z_RMS_MAX = 1.0, 2.0
WORST_TARGET = {"translation_mm": 0.1, "rotation_deg": 0.1, "sx_percent": 0.1, "sy_percent": 0.1}

_PAPER_T = np.array([0.206, -0.007, 0.001])
#: Where the crossing is put at the start pose: its true pixel (row, col ranges) and its distance in front of
#: (or behind) the image plane.
PLACEMENT_ROW_PX = (0.0, 575.0)
PLACEMENT_COL_PX = (0.0, 767.0)
PLACEMENT_DEPTH_M = (0.003, 0.016)
#: The validation string, in the true probe frame at the start pose: where the default world has it (the sweep
#: starts 12 cm beside the start pose).
STRING_POINT_PROBE_M = np.array([-0.0174, 0.1085, 0.0054])
STRING_DIRECTION_PROBE = np.array([0.1977, -0.0577, 0.9950])
#: The labs' image look: mean speckle level and gain of the synthetic frames (``render``), uniform in these.
SPECKLE_MEAN = (10.0, 30.0)
GAIN = (0.8, 1.2)
#: The late world (issue 27): the scanner latency's jitter (each frame's latency uniform in L +- this).
LATE_JITTER_S = 0.005
#: Stream of the late labs' latency generator, beside the lab's seeds (``draw_latency``).
LATENCY_STREAM = 27


# ---------------------------------------------------------------------------------------------------------
# the labs


def _wire(rng: np.random.Generator, azimuth_deg: float) -> np.ndarray:
    tilt = math.radians(rng.uniform(15.0, 30.0))
    az = math.radians(azimuth_deg)
    return np.array([math.tan(tilt) * math.cos(az), math.tan(tilt) * math.sin(az), 1.0])


def draw_lab(rng: np.random.Generator, base: dict[str, Any]) -> dict[str, Any]:
    """One lab's ``sim:`` block, placement and seeds (module docstring), from the base config."""
    sim = copy.deepcopy(base["sim"])
    center = np.array([base["probe"]["image_center_px"]["row"], base["probe"]["image_center_px"]["col"]], float)
    t = _PAPER_T + rng.uniform(-1.0, 1.0, 3) * np.array([0.025, 0.015, 0.008])
    truth = SpatialCalibration(
        sx_m_per_px=round(rng.uniform(0.9e-4, 1.5e-4), 9),
        sy_m_per_px=round(rng.uniform(0.9e-4, 1.5e-4), 9),
        translation_m=tuple(round(float(x), 6) for x in t),
        euler_xyz_deg=tuple(round(float(x), 3) for x in rng.uniform(-4.0, 4.0, 3)),
    )
    sim["truth"] = truth.model_dump(mode="json")
    st = sim["start_pose"]
    st["translation_m"] = [round(float(x), 6) for x in np.asarray(st["translation_m"]) + rng.uniform(-5e-3, 5e-3, 3)]
    st["euler_xyz_deg"] = [round(float(x), 3) for x in np.asarray(st["euler_xyz_deg"]) + rng.uniform(-2, 2, 3)]
    # the phantom, placed in the true probe frame at the start pose, then written in the base frame
    base_T_probe = geo.make_T(
        geo.euler_xyz_to_matrix(np.deg2rad(st["euler_xyz_deg"])), np.asarray(st["translation_m"])
    ) @ truth.ee_T_probe()
    R = base_T_probe[:3, :3]
    pixel = np.array([rng.uniform(*PLACEMENT_ROW_PX), rng.uniform(*PLACEMENT_COL_PX)])
    depth = rng.choice([-1.0, 1.0]) * rng.uniform(*PLACEMENT_DEPTH_M)
    xy = truth.pixels_to_probe(pixel[None, :], center)[0]
    crossing = geo.transform_points(base_T_probe, np.array([xy[0], xy[1], depth]))
    az1 = rng.uniform(0.0, 360.0)
    w1, w2 = _wire(rng, az1), _wire(rng, az1 + rng.uniform(140.0, 220.0))
    ph = sim["phantom"]
    ph["crossing_m"] = [round(float(x), 6) for x in crossing]
    ph["wire1_direction"] = [round(float(x), 6) for x in R @ w1]
    ph["wire2_direction"] = [round(float(x), 6) for x in R @ w2]
    ph["strings"] = [
        {
            "point_m": [round(float(x), 6) for x in geo.transform_points(base_T_probe, STRING_POINT_PROBE_M)],
            "direction": [round(float(x), 6) for x in R @ STRING_DIRECTION_PROBE],
        }
    ]
    sim["seed"] = int(rng.integers(1, 10001))
    render_seed = int(rng.integers(1, 10001))
    look = np.random.default_rng(render_seed)  # its own generator: the worlds stay the draws they were
    return {
        "sim": sim,
        "placement": {"pixel_rc": np.round(pixel, 1).tolist(), "depth_mm": round(float(depth) * 1e3, 3)},
        "render_seed": render_seed,
        "generate_seed": int(rng.integers(1, 10001)),
        "render": {
            "speckle_mean": round(float(look.uniform(*SPECKLE_MEAN)), 2),
            "gain": round(float(look.uniform(*GAIN)), 3),
        },
    }


def draw_latency(lab: dict[str, Any], latency_max_s: float) -> float:
    """A late lab's scanner latency L ~ U(0, ``latency_max_s``) s, from a generator of its own.

    Seeded by the lab's sim, render and generate seeds and ``LATENCY_STREAM``: ``draw_lab``'s generator draws
    nothing more, so every other parameter of every lab is what it is without late labs."""
    rng = np.random.default_rng([lab["sim"]["seed"], lab["render_seed"], lab["generate_seed"], LATENCY_STREAM])
    return round(float(rng.uniform(0.0, latency_max_s)), 4)


def late_config(
    cfg: dict[str, Any], latency_s: float, jitter_s: float = LATE_JITTER_S, offset_known: bool = False
) -> dict[str, Any]:
    """The late world recipe (issue 27): a copy of ``cfg`` whose synthetic scanner shows each frame L s late.

    ``image_source.scanner_latency_s`` L and ``scanner_latency_jitter_s``; ``max_delay_s`` dropped from the servo
    blocks (the shipped sim configs declare their frames on time with 0; a late lab keeps the default 0.3 s);
    the campaign measures the offset itself (``campaign.temporal_calibration: {enabled: true}``), or, with
    ``offset_known``, it is given: ``image_source.time_offset_s: -L`` (PLUS's sign: content = stamp + offset)."""
    out = copy.deepcopy(cfg)
    src = out["image_source"]
    src["scanner_latency_s"], src["scanner_latency_jitter_s"] = float(latency_s), float(jitter_s)
    for block in (out.get("servo"), (out.get("campaign") or {}).get("servo")):
        if isinstance(block, dict):
            block.pop("max_delay_s", None)
    if offset_known:
        src["time_offset_s"] = -float(latency_s)
    else:
        camp = out.setdefault("campaign", {})
        camp["temporal_calibration"] = {**(camp.get("temporal_calibration") or {}), "enabled": True}
    return out


def lab_config(base: dict[str, Any], lab: dict[str, Any]) -> dict[str, Any]:
    """The campaign config of a lab: the base config with the lab's world and seeds; nothing else changed.

    A late lab (``latency_s`` in ``lab``, from ``draw_latency``) is then made late by ``late_config``."""
    cfg = copy.deepcopy(base)
    cfg["sim"] = lab["sim"]
    render = cfg["image_source"].setdefault("render", {})
    render.update(lab["render"], seed=lab["render_seed"])
    cfg["campaign"]["generate"]["seed"] = lab["generate_seed"]
    if lab.get("latency_s") is not None:
        cfg = late_config(cfg, lab["latency_s"])
    return cfg


def _world(cfg: dict[str, Any]) -> World:
    size = cfg["probe"]["image_size_px"]
    c = cfg["probe"]["image_center_px"]
    return World(SimWorldOptions(**cfg["sim"]), (size["rows"], size["cols"]), (c["row"], c["col"]))


def start_view(cfg: dict[str, Any]) -> dict[str, Any]:
    """Which wire sections are in the image at the start pose, the crossing's distance from the plane there."""
    w = _world(cfg)
    px = w.line_pixels()[:2]
    rows, cols = w.image_size_rc
    inside = [bool(np.all(np.isfinite(p)) and 0 <= p[0] <= rows - 1 and 0 <= p[1] <= cols - 1) for p in px]
    cross_probe = geo.transform_points(geo.inv(w.true_base_T_probe()), w.crossing_base_m)
    return {
        "sections_in_view": int(sum(inside)),
        "section_pixels": np.round(px, 1).tolist(),
        "crossing_plane_distance_mm": float(cross_probe[2] * 1e3),
    }


#: Fixed labs run besides the drawn ones: the default world with only the truth changed (a lab where, at the
#: start pose one section is below the image; it used to end exit 0 with 3.7 mm / 1.6 deg of error).
NAMED_LABS: dict[str, dict[str, Any]] = {
    "issue13": {
        "truth": {
            "sx_m_per_px": 9.1e-5,
            "sy_m_per_px": 1.05e-4,
            "translation_m": [0.183, 0.012, -0.004],
            "euler_xyz_deg": [-2.2, 3.1, 1.4],
        }
    },
}


def named_lab_config(base: dict[str, Any], name: str) -> dict[str, Any]:
    """The base config with a named lab's ``sim:`` keys replaced."""
    cfg = copy.deepcopy(base)
    cfg["sim"].update(copy.deepcopy(NAMED_LABS[name]))
    return cfg


# ---------------------------------------------------------------------------------------------------------
# one lab


def run_cli(args: list[str], timeout_s: float) -> tuple[int | None, str, float]:
    """``usrobot ARGS`` in a subprocess (``python -m usrobot.cli``): exit code (None: killed after ``timeout_s``),
    stderr, wall time."""
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "usrobot.cli", *args], capture_output=True, text=True,
                              timeout=timeout_s, check=False)  # fmt: skip
        code: int | None = proc.returncode
        stderr = proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, stderr = None, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
    return code, stderr or "", time.perf_counter() - t0


def run_lab(index: int | str, cfg: dict[str, Any], lab_dir: Path, timeout_s: float) -> dict[str, Any]:
    """Run ``usrobot run`` on one lab in a subprocess and classify the outcome."""
    lab_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = lab_dir / "lab.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    out = lab_dir / "run"
    code, stderr, wall = run_cli(["run", str(cfg_path), "--out", str(out), "--quiet"], timeout_s)
    (lab_dir / "stderr.txt").write_text(stderr)
    rec: dict[str, Any] = {
        "lab": index,
        "truth": cfg["sim"]["truth"],
        "start": start_view(cfg),
        "exit_code": code,
        "wall_s": wall,
        "message": _message(code, stderr or "", timeout_s),
    }
    samples = _journal(out / "samples.jsonl")
    rec["n_samples"] = len(samples)
    rec["n_failed_poses"] = len(_journal(out / "failures.jsonl"))
    rec["sample_audit"] = audit_samples(cfg, samples) if samples else None
    calib_path = out / "calibration.json"
    if calib_path.exists():
        calib = json.loads(calib_path.read_text())
        truth = SpatialCalibration(**cfg["sim"]["truth"])
        rec.update(compare(calib, truth))
        rec["solver_warnings"] = calib.get("warnings", [])
        rec["rms_residual_mm"] = calib.get("rms_residual_mm")
        rec["trusted"] = calib.get("trusted")
        rec["accuracy"] = {k: (calib.get("accuracy") or {}).get(k) for k in ("pra_mean_mm", "pra_max_mm", "cr_mm")}
        rec["outlier_actions"] = calib.get("outlier_actions", [])
    summary_path = out / "campaign_summary.json"
    if summary_path.exists():
        summ = json.loads(summary_path.read_text())
        rec["poses_robot_s"] = summ.get("campaign_simulated_time_s")
        rec["crossing_check"] = summ.get("crossing_check")
    rec["held_solve"] = held_solve(cfg, samples)
    rec["latency_s"] = cfg["image_source"].get("scanner_latency_s")
    rec["time_offset_s"] = measured_offset(out)
    rec["outcome"] = classify(rec)
    return rec


def measured_offset(out: Path) -> float | None:
    """The time offset a campaign measured as its first phase (``temporal.jsonl``; ``calibration.json`` has it too).

    None when it measured none (no temporal calibration, or one refused)."""
    recs = _journal(out / "temporal.jsonl")
    value = recs[-1].get("time_offset_s") if recs else None
    return None if value is None else float(value)


def held_solve(cfg: dict[str, Any], samples: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The same campaign solved on the samples as the servo held them (``held``: the sections' midpoint, the
    plane a few tens of um off the crossing) instead of the crossing the check measured: what the correction
    of the samples is worth, on the same poses (None when the samples were not corrected)."""
    if not samples or not all("held" in s for s in samples):
        return None
    from usrobot.campaign.solve import solve_campaign
    from usrobot.config import parse_config

    held = [{**s, "base_T_ee": s["held"]["base_T_ee"], "pixel": s["held"]["pixel"]} for s in samples]
    try:
        res = solve_campaign(held, parse_config(cfg, "lab.yaml")).result
    except Exception as exc:  # a figure of the benchmark, never its end
        return {"failed": f"{type(exc).__name__}: {exc}"}
    out = compare(res.to_json_dict(), SpatialCalibration(**cfg["sim"]["truth"]))
    out["warnings"] = list(res.warnings)
    return out


def _message(code: int | None, stderr: str, timeout_s: float) -> str:
    if code is None:
        return f"killed: no exit within {timeout_s:g} s"
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip() and "Warning" not in ln]
    lines = [ln for ln in lines if not ln.startswith("return ") and not ln.startswith("warnings.warn")]
    stop = [ln for ln in lines if ln.startswith(("campaign stopped", "error:", "internal error", "config error"))]
    if stop:
        return stop[-1]
    return lines[-1] if (lines and code != 0) else ""


def _journal(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    recs = []
    for line in path.read_text().splitlines():
        try:
            recs.append(json.loads(line))
        except ValueError:
            continue
    return recs


def compare(calib: dict[str, Any], truth: SpatialCalibration) -> dict[str, Any]:
    """Errors of a ``calibration.json`` against the truth: the issue's norms, signed errors, error / sigma."""
    est = SpatialCalibration(**{k: calib[k] for k in ("sx_m_per_px", "sy_m_per_px", "translation_m", "euler_xyz_deg")})
    norms = calibration_error(est, truth)  # the campaign's own error_vs_truth
    signed = dict(
        zip(
            PARAMS,
            [
                est.sx_m_per_px - truth.sx_m_per_px,
                est.sy_m_per_px - truth.sy_m_per_px,
                *(np.asarray(est.translation_m) - np.asarray(truth.translation_m)).tolist(),
                *(np.asarray(est.euler_xyz_deg) - np.asarray(truth.euler_xyz_deg)).tolist(),
            ],
            strict=True,
        )
    )
    std = calib.get("std", {})
    z = {k: (signed[k] / std[k] if std.get(k) else math.nan) for k in PARAMS}
    return {"error": norms, "signed_error": signed, "std": {k: std.get(k) for k in PARAMS}, "z": z}


def audit_samples(cfg: dict[str, Any], samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Replay the recorded samples in the lab's world (the sim robot's pose is exact): how far the image plane
    was from the crossing at each held pose, the recorded pixel minus the crossing's orthogonal projection on
    the plane (what eq. (2) assumes it is) and minus the true midpoint of the two sections (what the servo
    held on target: the difference is the extractor's error)."""
    w = _world(cfg)
    T = np.array([s["base_T_ee"] for s in samples], dtype=float)
    px = np.array([[s["pixel"]["row"], s["pixel"]["col"]] for s in samples], dtype=float)
    dist, d_proj, d_mid = [], [], []
    for Ti, p in zip(T, px, strict=True):
        base_T_probe = Ti @ w.ee_T_probe
        q = geo.transform_points(geo.inv(base_T_probe), w.crossing_base_m)
        dist.append(q[2])
        d_proj.append(p - w.truth.probe_to_pixels(q[None, :2], w.image_center_rc)[0])
        d_mid.append(p - w.line_pixels(base_T_probe)[:2].mean(axis=0))
    dist_mm = np.asarray(dist) * 1e3
    a, b = np.asarray(d_proj), np.asarray(d_mid)
    return {
        "plane_distance_mm": np.round(dist_mm, 4).tolist(),
        "pixel_minus_projection_px": np.round(a, 3).tolist(),
        "pixel_minus_midpoint_px": np.round(b, 3).tolist(),
        "max_plane_distance_mm": float(np.max(np.abs(dist_mm))),
        "plane_distance_mean_std_mm": [float(dist_mm.mean()), float(dist_mm.std())],
        "pixel_minus_projection_mean_std_px": [a.mean(axis=0).tolist(), a.std(axis=0).tolist()],
        "pixel_minus_midpoint_mean_std_px": [b.mean(axis=0).tolist(), b.std(axis=0).tolist()],
    }


def classify(rec: dict[str, Any]) -> str:
    """accurate / refused / crashed / silently_wrong (module docstring)."""
    code = rec["exit_code"]
    if code is None or code == 7:
        return "crashed"
    if code != 0:
        return "refused"
    err = rec.get("error")
    if err is None:
        return "silently_wrong"  # exit 0 without a calibration to check
    return "accurate" if all(err[k] <= TOLERANCE[k] for k in TOLERANCE) else "silently_wrong"


# ---------------------------------------------------------------------------------------------------------
# the whole benchmark


def z_stats(labs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and RMS of error / sigma per parameter over the given labs."""
    out = {}
    for k in PARAMS:
        z = np.array([r["z"][k] for r in labs if r.get("z") and math.isfinite(r["z"][k])])
        out[k] = {
            "n": int(z.size),
            "mean": float(z.mean()) if z.size else math.nan,
            "rms": float(np.sqrt(np.mean(z**2))) if z.size else math.nan,
            "max_abs": float(np.max(np.abs(z))) if z.size else math.nan,
        }
    return out


def summarize(labs: list[dict[str, Any]]) -> dict[str, Any]:
    """The tally (overall and by start view), error / sigma statistics and worst errors."""
    outcomes = ("accurate", "refused", "crashed", "silently_wrong")
    tally = {o: sum(r["outcome"] == o for r in labs) for o in outcomes}
    by_view = {}
    for view, name in ((2, "both_in_view"), (1, "one_hidden"), (0, "none_in_view")):
        sub = [r for r in labs if r["start"]["sections_in_view"] == view]
        by_view[name] = {"labs": len(sub), **{o: sum(r["outcome"] == o for r in sub) for o in outcomes}}
    ok = [r for r in labs if r["outcome"] == "accurate"]
    exit0 = [r for r in labs if r["exit_code"] == 0 and r.get("z")]
    worst = {k: max((r["error"][k] for r in ok), default=math.nan) for k in TOLERANCE}
    warned = [r["lab"] for r in labs if r["exit_code"] == 0 and r.get("solver_warnings")]
    held = [r["held_solve"] for r in ok if r.get("held_solve") and "error" in r["held_solve"]]
    return {
        "labs": len(labs),
        "tally": tally,
        "exit0_with_solver_warnings": warned,
        "by_start_view": by_view,
        "z_accurate": z_stats(ok),
        "z_exit0": z_stats(exit0),
        "worst_error_accurate": worst,
        "held_samples": {  # the same accurate labs solved on the held samples (not corrected onto the crossing)
            "labs": len(held),
            "z": z_stats(held),
            "worst_error": {k: max((h["error"][k] for h in held), default=math.nan) for k in TOLERANCE},
        },
        "point6_met": bool(
            ok
            and all(abs(s["mean"]) <= Z_MEAN_MAX and s["rms"] <= Z_RMS_MAX for s in z_stats(ok).values())
            and all(worst[k] <= WORST_TARGET[k] for k in WORST_TARGET)
        ),
        "latency": latency_stats(labs),
    }


def latency_source(result: dict[str, Any]) -> str:
    """Where a run's labs got their scanner latency: drawn (``--latency-max-s``) or the base config's own."""
    if result.get("latency_max_s") is not None:
        return f"L ~ U(0, {result['latency_max_s']:g}) s, jitter {LATE_JITTER_S * 1e3:g} ms"
    return "L and its jitter the base config's"


def latency_stats(labs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The late labs' offsets: how many measured one, the worst |offset + L| (PLUS's sign: -L is right).

    None when no lab was late (``latency_s`` unset)."""
    late = [r for r in labs if r.get("latency_s") is not None]
    if not late:
        return None
    errs = [abs(r["time_offset_s"] + r["latency_s"]) for r in late if r.get("time_offset_s") is not None]
    return {
        "labs": len(late),
        "latency_s_range": [min(r["latency_s"] for r in late), max(r["latency_s"] for r in late)],
        "offset_measured": len(errs),
        "worst_offset_error_ms": max(errs) * 1e3 if errs else math.nan,
    }


def _fmt(x: Any, f: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, f)


def markdown(result: dict[str, Any]) -> str:
    """The per-lab table, the tally and the error / sigma statistics as markdown."""
    s = result["summary"]
    lines = [
        f"# Worlds benchmark: {s['labs']} labs (seed {result['seed']}, {result.get('style', 'disk')} frames, "
        + (f"scanner latency U(0, {result['latency_max_s']:g}) s, " if result.get("latency_max_s") else "")
        + f"{result['jobs']} processes, {result['wall_s']:.0f} s wall)",
        "",
        "| outcome | labs | both sections in view | one hidden | none in view |",
        "|---|---|---|---|---|",
    ]
    bv = s["by_start_view"]
    for o in ("accurate", "refused", "crashed", "silently_wrong"):
        lines.append(
            f"| {o} | {s['tally'][o]} | {bv['both_in_view'][o]} | {bv['one_hidden'][o]} | {bv['none_in_view'][o]} |"
        )
    lines.append(
        f"| all | {s['labs']} | {bv['both_in_view']['labs']} | {bv['one_hidden']['labs']} | "
        f"{bv['none_in_view']['labs']} |"
    )
    lines += [
        "",
        f"exit 0 although the final solve warned: {len(s['exit0_with_solver_warnings'])} lab(s) "
        f"{s['exit0_with_solver_warnings']}",
        "",
        "error / sigma over the accurate labs (and over every exit-0 lab):",
        "",
        "| parameter | n | mean | RMS | max abs | exit-0 n | exit-0 mean | exit-0 RMS |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k in PARAMS:
        a, e = s["z_accurate"][k], s["z_exit0"][k]
        lines.append(
            f"| {k} | {a['n']} | {_fmt(a['mean'], '+.2f')} | {_fmt(a['rms'], '.2f')} | {_fmt(a['max_abs'], '.2f')} "
            f"| {e['n']} | {_fmt(e['mean'], '+.2f')} | {_fmt(e['rms'], '.2f')} |"
        )
    h = s.get("held_samples") or {}
    if h.get("labs"):
        hz, hw = h["z"], h["worst_error"]
        lines += [
            "",
            f"the same {h['labs']} labs solved on the held samples (the sections' midpoint where the servo held "
            "them) instead of the crossing the check measured:",
            "",
            "| parameter | mean | RMS | max abs |",
            "|---|---|---|---|",
            *(f"| {k} | {_fmt(hz[k]['mean'], '+.2f')} | {_fmt(hz[k]['rms'], '.2f')} | {_fmt(hz[k]['max_abs'], '.2f')} |"
              for k in PARAMS),
            "",
            f"worst error, held samples: translation {_fmt(hw['translation_mm'])} mm, rotation "
            f"{_fmt(hw['rotation_deg'])} deg, Sx {_fmt(hw['sx_percent'])} %, Sy {_fmt(hw['sy_percent'])} %",
        ]  # fmt: skip
    w = s["worst_error_accurate"]
    for name, r in result.get("named", {}).items():
        e = r.get("error") or {}
        lines += ["", f"named lab {name}: {r['outcome']}, exit {r['exit_code']}, translation "
                  f"{_fmt(e.get('translation_mm'))} mm, rotation {_fmt(e.get('rotation_deg'))} deg; {r['message']}"]
    lat = s.get("latency")
    if lat:
        lines += ["", f"late labs ({latency_source(result)}, the offset measured by each campaign): "
                  f"{lat['labs']}, L {lat['latency_s_range'][0]:.3f}-"
                  f"{lat['latency_s_range'][1]:.3f} s; offset measured in {lat['offset_measured']}, worst "
                  f"|offset + L| {_fmt(lat['worst_offset_error_ms'], '.2f')} ms"]
    lines += [
        "",
        f"worst error of the accurate labs: translation {_fmt(w['translation_mm'])} mm, rotation "
        f"{_fmt(w['rotation_deg'])} deg, Sx {_fmt(w['sx_percent'])} %, Sy {_fmt(w['sy_percent'])} %",
        "",
    ]
    return "\n".join(lines + _lab_table(result)) + "\n"


def _lab_table(result: dict[str, Any]) -> list[str]:
    """The per-lab rows of ``markdown``; with late labs, each lab's L and the offset its campaign measured."""
    late = any(r.get("latency_s") for r in result["labs"])
    head = "| lab | view | outcome | exit | t mm | R deg | Sx % | Sy % | samples | failed | max plane dist mm |"
    head += " L s | offset s |" if late else ""
    lines = [f"{head} message |", "|---" * (head.count("|")) + "|"]
    for r in result["labs"]:
        e = r.get("error") or {}
        a = r.get("sample_audit") or {}
        msg = (r["message"] or "").replace("|", "/")
        if r.get("solver_warnings"):
            msg = f"{msg} [solver: {'; '.join(w[:60] for w in r['solver_warnings'])}]".strip()
        offset = f" {_fmt(r.get('latency_s'), '.4f')} | {_fmt(r.get('time_offset_s'), '+.4f')} |" if late else ""
        lines.append(
            f"| {r['lab']} | {r['start']['sections_in_view']} | {r['outcome']} | {r['exit_code']} | "
            f"{_fmt(e.get('translation_mm'))} | {_fmt(e.get('rotation_deg'))} | {_fmt(e.get('sx_percent'))} | "
            f"{_fmt(e.get('sy_percent'))} | {r['n_samples']} | {r['n_failed_poses']} | "
            f"{_fmt(a.get('max_plane_distance_mm'), '.2f')} |{offset} {msg[:160]} |"
        )
    return lines


def draw_labs(
    base: dict[str, Any], count: int, seed: int, latency_max_s: float | None = None
) -> list[dict[str, Any]]:
    """The campaign configs of ``count`` labs drawn from ``seed``; late ones with ``latency_max_s`` (docstring)."""
    rng = np.random.default_rng(seed)
    labs = []
    for _ in range(count):
        lab = draw_lab(rng, base)
        if latency_max_s is not None:
            lab["latency_s"] = draw_latency(lab, latency_max_s)
        labs.append(lab_config(base, lab))
    return labs


class LabVariant(NamedTuple):
    """What every lab of a run has besides its draw: the render style, late scanners."""

    style: str | None = None  #: render style of every lab (default: the base config's)
    latency_max_s: float | None = None  #: late labs, L ~ U(0, latency_max_s) each (module docstring)


#: the base config's style, frames on time
DEFAULT_VARIANT = LabVariant()


def run_worlds(
    count: int, seed: int, jobs: int, out: Path, timeout_s: float = 900.0, only: list[int] | None = None,
    named: bool = True, variant: LabVariant = DEFAULT_VARIANT,
) -> dict[str, Any]:
    """Draw ``count`` labs from ``seed``, run them ``jobs`` at a time, write ``worlds.json`` and ``worlds.md``."""
    base = yaml.safe_load(BASE_CONFIG.read_text())
    if variant.style is not None:
        base["image_source"].setdefault("render", {})["style"] = variant.style
    latency_max_s = variant.latency_max_s
    labs = draw_labs(base, count, seed, latency_max_s)
    jobs_list: list[tuple[int | str, dict[str, Any]]] = [
        (i, labs[i]) for i in range(count) if only is None or i in only
    ]
    if named:
        jobs_list += [(name, named_lab_config(base, name)) for name in NAMED_LABS]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futs = [pool.submit(run_lab, i, c, out / (f"lab_{i:03d}" if isinstance(i, int) else f"lab_{i}"), timeout_s)
                for i, c in jobs_list]
        for fut in concurrent.futures.as_completed(futs):
            r = fut.result()
            results.append(r)
            e = r.get("error") or {}
            print(
                f"lab {r['lab']!s:>7} view {r['start']['sections_in_view']} {r['outcome']:<14} exit {r['exit_code']} "
                f"t {_fmt(e.get('translation_mm'))} mm R {_fmt(e.get('rotation_deg'))} deg"
                + (f" L {r['latency_s']:.3f} s offset {_fmt(r['time_offset_s'], '+.4f')} s" if r["latency_s"] else "")
                + f"  {r['message'][:100]}",
                flush=True,
            )
    results.sort(key=lambda r: (isinstance(r["lab"], str), str(r["lab"]).zfill(6)))
    drawn = [r for r in results if isinstance(r["lab"], int)]
    result = {
        "seed": seed,
        "count": count,
        "jobs": jobs,
        "style": base["image_source"].get("render", {}).get("style", "disk"),
        "latency_max_s": latency_max_s,
        "tolerance": TOLERANCE,
        "wall_s": time.perf_counter() - t0,
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "summary": summarize(drawn),
        "named": {r["lab"]: {k: r.get(k) for k in ("outcome", "exit_code", "message", "error")}
                  for r in results if isinstance(r["lab"], str)},
        "labs": results,
    }
    (out / "worlds.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "worlds.md").write_text(markdown(result))
    return result


def rescore(out: Path) -> dict[str, Any]:
    """Recompute the held-sample solves and the summary of a finished run's ``worlds.json`` (nothing is run)."""
    result = json.loads((out / "worlds.json").read_text())
    for r in result["labs"]:
        d = out / (f"lab_{r['lab']:03d}" if isinstance(r["lab"], int) else f"lab_{r['lab']}")
        cfg = yaml.safe_load((d / "lab.yaml").read_text())
        r["held_solve"] = held_solve(cfg, _journal(d / "run" / "samples.jsonl"))
    result["summary"] = summarize([r for r in result["labs"] if isinstance(r["lab"], int)])
    (out / "worlds.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "worlds.md").write_text(markdown(result))
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line: run the benchmark, print the markdown; exit 1 when a lab is silently wrong or crashed."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=50, help="number of labs (default 50)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the lab distribution (default 1)")
    ap.add_argument("--jobs", type=int, default=2, help="labs run at a time (default 2)")
    ap.add_argument("--out", type=Path, default=Path("out/worlds"), help="output folder (default out/worlds)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds before a lab's process is killed")
    ap.add_argument("--only", type=int, nargs="+", help="run only these lab indices (of the same draw)")
    ap.add_argument("--no-named", action="store_true", help="skip the named labs (NAMED_LABS)")
    ap.add_argument("--rescore", action="store_true", help="recompute the figures of --out's labs without running")
    ap.add_argument("--style", choices=("bmode", "disk"), help="render style of the labs (default: configs/sim.yaml's)")
    ap.add_argument("--latency-max-s", type=float, metavar="S", help="late labs: scanner latency L ~ U(0, S) s each, "
                    "the offset measured by the campaign (default: frames on time)")
    args = ap.parse_args(argv)
    if args.rescore:
        result = rescore(args.out)
        print(markdown(result))
        return 0
    if args.count < 1 or args.jobs < 1:
        ap.error("--count and --jobs must be >= 1")
    if args.latency_max_s is not None and not 0.0 < args.latency_max_s <= 1.0:
        ap.error("--latency-max-s must be in (0, 1] s (the synthetic scanner's limit)")
    result = run_worlds(
        args.count, args.seed, args.jobs, args.out, args.timeout, only=args.only, named=not args.no_named,
        variant=LabVariant(style=args.style, latency_max_s=args.latency_max_s),
    )
    print(markdown(result))
    print(f"wrote {args.out / 'worlds.json'} and {args.out / 'worlds.md'}")
    t = result["summary"]["tally"]
    t_named = [r["outcome"] for r in result["named"].values()]
    if "silently_wrong" in t_named or "crashed" in t_named:
        return 1
    return 0 if t["silently_wrong"] == 0 and t["crashed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
