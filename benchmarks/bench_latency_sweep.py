"""``usrobot bench --only latency_sweep``: ``usrobot sweep`` through a late scanner, with and without its offset.

``configs/sim.yaml``'s linear sweep over the validation string (30 mm along the probe's normal) at 10 mm/s
(``sweep.speed_m_s: 0.01``), recorded with the true calibration (``sim.truth`` as ``--calibration``: only the
timing can bend the string), in four runs, each ``usrobot`` command in a subprocess:

- on time: ``configs/sim.yaml``'s world as it is;
- late, with the measured offset: the world 0.2 s late (the late world recipe, ``benchmarks.worlds.late_config``:
  jitter 5 ms), ``usrobot latency`` run on it first, its ``latency.json`` ``time_offset_s`` set as
  ``image_source.time_offset_s``;
- late without jitter, the same offset: what is left once the offset is right (the arrival jitter is per frame:
  the core's stamp filter takes most of it out, no offset the rest);
- late, without an offset: the world 0.2 s late, no ``time_offset_s``: every frame paired with the pose 0.2 s
  after what it shows.

The frames have round sections (``STYLE``, ``--style bmode`` for the default look) and the volume 0.5 mm voxels
(``VOXEL_M``): why in their comments.

From each ``sweep.igs.mha``: the string's section in every frame (the extractor, first point) mapped through the
frame's ImageToReference; its straightness (RMS distance to the fitted line) from these points and from a volume
reconstructed from a window around the section (``usrobot.validation.volume_straightness``: the campaign's
validation's volume and window); and how far the points are from the world's string (the error a missing
offset makes: about v L = 2 mm along the sweep, bent where the speed ramps).

Target (issue 27): with the measured offset, both straightness figures within 10 % of the on-time run's; the
error without it stated.

    python -m benchmarks.bench_latency_sweep [--out DIR] [--style disk|bmode]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from benchmarks.worlds import BASE_CONFIG, LATE_JITTER_S, late_config, run_cli
from usrobot.config import parse_config
from usrobot.formats.sequence import open_sequence
from usrobot.spatial import SpatialCalibration
from usrobot.stamps import residual_sd_factor
from usrobot.validation import _window, fit_line, volume_straightness
from usrobot.vision.extract import extract_points

SPEED_M_S = 0.01
LATENCY_S = 0.2
#: voxel of the volume: at 10 mm/s the frames are 0.4 mm apart, and under that (the validation's 0.25 mm) the
#: string is a row of dots whose slab centroids zigzag (0.18 mm RMS on time, whatever the timing)
VOXEL_M = 0.0005
#: frames with round sections: on the B-mode look one frame in ~90 puts the string's centroid ~10 px deeper, at
#: its echo (1.2 mm: docs/benchmarks.md), and that one frame, not the timing, sets the points' RMS
STYLE = "disk"
#: straightness with the measured offset within this fraction of the on-time run's
TARGET_RELATIVE = 0.10
TIMEOUT_S = 900.0
DEFAULT_OUT = Path("out/latency_sweep")
RUNS = ("on_time", "late_offset", "late_offset_no_jitter", "late_no_offset")
LABELS = {"on_time": "on time", "late_offset": "late, measured offset",
          "late_offset_no_jitter": "late without jitter, the same offset", "late_no_offset": "late, no offset"}


def sweep_config(
    latency_s: float | None = None, time_offset_s: float | None = None, style: str = STYLE,
    jitter_s: float = LATE_JITTER_S,
) -> dict[str, Any]:
    """``configs/sim.yaml`` at 10 mm/s, ``style`` frames; L late (``late_config``, else on time) and the offset when
    given."""
    cfg = yaml.safe_load(BASE_CONFIG.read_text())
    cfg["sweep"]["speed_m_s"] = SPEED_M_S
    cfg["image_source"]["render"]["style"] = style
    if latency_s is not None:
        cfg = late_config(cfg, latency_s, jitter_s)  # its temporal_calibration: a campaign's, not used here
    else:  # on time (the shipped world is late)
        cfg["image_source"]["scanner_latency_s"] = cfg["image_source"]["scanner_latency_jitter_s"] = 0.0
    if time_offset_s is not None:
        cfg["image_source"]["time_offset_s"] = float(time_offset_s)
    return cfg


def truth_calibration(cfg: dict[str, Any], folder: Path) -> Path:
    """A ``calibration.json`` holding the world's true calibration (``sim.truth``) for ``--calibration``."""
    folder.mkdir(parents=True, exist_ok=True)
    probe = {k: cfg["probe"][k] for k in ("image_size_px", "image_center_px")}
    truth = SpatialCalibration(**cfg["sim"]["truth"]).model_dump(mode="json")
    path = folder / "calibration.json"
    path.write_text(json.dumps({**truth, "probe": probe}, indent=2) + "\n")
    return path


def usrobot(args: list[str], timeout_s: float = TIMEOUT_S) -> dict[str, Any]:
    """``usrobot ARGS`` in a subprocess (``python -m usrobot.cli``): exit code, the last stderr line, wall time."""
    code, stderr, wall = run_cli(args, timeout_s)
    if code is None:
        return {"exit_code": None, "message": f"killed: no exit within {timeout_s:g} s", "wall_s": timeout_s}
    err = [ln for ln in stderr.splitlines() if ln.strip()]
    return {"exit_code": code, "message": err[-1] if (err and code) else "", "wall_s": wall}


def string_figures(seq_path: Path, cfg: dict[str, Any]) -> dict[str, Any]:
    """The string in the sweep's frames: straightness from the points and from a volume, distance to the world's."""
    rc = parse_config(cfg, "sweep.yaml")
    window_px = rc.campaign.validation.volume.window_px
    seq = open_sequence(seq_path)
    points, windows, corners, poses, probe_mm = [], [], [], [], []
    for k, image in seq.frames():
        res = extract_points(image, None, rc.vision)
        image_T, ok = seq.transform(k, "ImageToReference")
        probe_T, ok_probe = seq.transform(k, "ProbeToReference")
        if res.n_found < 1 or not (ok and ok_probe):
            continue
        r, c = np.asarray(res.points_px, dtype=float)[0]
        points.append((image_T @ [c, r, 0.0, 1.0])[:3])  # PLUS's Image frame: x = col, y = row; mm
        w, rc0 = _window(image, np.array([r, c]), window_px)
        windows.append(w)
        corners.append(rc0)
        probe_mm.append(probe_T[:3, 3])
        base_T_ee = probe_T.copy()
        base_T_ee[:3, 3] *= 1e-3
        poses.append(base_T_ee)
    if len(points) < 10:
        return {"frames": len(seq), "frames_with_string": len(points), "error": "the string in fewer than 10 frames"}
    P = np.asarray(points)
    _, u, dist = fit_line(P)
    string = cfg["sim"]["phantom"]["strings"][0]
    p0, d = np.asarray(string["point_m"]) * 1e3, np.asarray(string["direction"], float)
    d /= np.linalg.norm(d)
    rel = P - p0
    to_world = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
    sweep_dir = fit_line(np.asarray(probe_mm))[1]  # the flange's path: along the probe's normal
    vol = volume_straightness(windows, corners, np.asarray(poses), SpatialCalibration(**cfg["sim"]["truth"]),
                              rc.probe.center_rc(), VOXEL_M)  # fmt: skip
    return {
        "frames": len(seq),
        "frames_with_string": len(P),
        "points_rms_mm": float(np.sqrt(np.mean(dist**2))),
        "points_max_mm": float(dist.max()),
        "volume_rms_mm": vol.get("rms_mm"),
        "volume_max_mm": vol.get("max_mm"),
        "volume_error": vol.get("error"),
        "to_world_rms_mm": float(np.sqrt(np.mean(to_world**2))),
        "to_world_max_mm": float(to_world.max()),
        "angle_to_world_deg": float(np.degrees(np.arccos(min(1.0, abs(float(u @ d)))))),
        "sweep_to_string_deg": float(np.degrees(np.arccos(min(1.0, abs(float(sweep_dir @ d)))))),
        "length_mm": float(np.ptp(P @ u)),
        "voxel_mm": VOXEL_M * 1e3,
    }


def sweep_run(name: str, cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    """One ``usrobot sweep`` of ``cfg`` (true calibration) into ``out/name``, and the string's figures."""
    d = out / name
    if d.exists():
        shutil.rmtree(d)  # this benchmark's own folder of the previous run: replaced
    d.mkdir(parents=True)
    cfg_path = d / "sweep.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    calib = truth_calibration(cfg, d / "truth")
    proc = usrobot(["sweep", str(cfg_path), "--out", str(d / "sweep"), "--calibration", str(calib), "--quiet"])
    rec: dict[str, Any] = {"name": name, "latency_s": cfg["image_source"].get("scanner_latency_s", 0.0),
                           "time_offset_s": cfg["image_source"].get("time_offset_s"), **proc}  # fmt: skip
    seq = d / "sweep" / "sweep.igs.mha"
    if proc["exit_code"] == 0 and seq.exists():
        rec.update(string_figures(seq, cfg))
    return rec


def measure_offset(cfg: dict[str, Any], out: Path) -> dict[str, Any]:
    """``usrobot latency`` on the late world (``out/latency``): its ``time_offset_s`` and its error against -L."""
    d = out / "latency"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    cfg_path = d / "late.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    proc = usrobot(["latency", str(cfg_path), "--out", str(d / "run")])
    result_path = d / "run" / "latency.json"
    offset = json.loads(result_path.read_text()).get("time_offset_s") if result_path.exists() else None
    latency = cfg["image_source"]["scanner_latency_s"]
    return {**proc, "time_offset_s": offset, "error_ms": None if offset is None else (offset + latency) * 1e3}


def verdict(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The late-with-offset run's straightness against the on-time run's (within ``TARGET_RELATIVE`` each).

    Also the run without jitter against it (``no_jitter_*``): what is left once the offset is right."""
    zero = runs["on_time"]
    out: dict[str, Any] = {}
    for prefix, name in (("", "late_offset"), ("no_jitter_", "late_offset_no_jitter")):
        late = runs.get(name) or {}
        for key in ("points", "volume"):
            a, b = zero.get(f"{key}_rms_mm"), late.get(f"{key}_rms_mm")
            out[f"{prefix}{key}_relative"] = (b - a) / a if (a and b is not None) else None
    out["points_ok"], out["volume_ok"] = (out[f"{k}_relative"] is not None and abs(out[f"{k}_relative"])
                                          <= TARGET_RELATIVE for k in ("points", "volume"))  # fmt: skip
    out["pass"] = out["points_ok"] and out["volume_ok"]
    return out


def jitter_rms_mm(speed_m_s: float, jitter_s: float, sweep_to_string_deg: float, filter_frames: int) -> float:
    """How far (RMS, mm) the arrival jitter left by the stamp filter moves the string's points across the string.

    Each frame arrives U(-J, J) off its tick, RMS J / sqrt(3); the filter leaves ``residual_sd_factor`` of it, and
    the frame's plane is moved v times that along the sweep; the part across the string is that times the sine of
    the sweep's angle to the string (along the string nothing bends)."""
    left = jitter_s / math.sqrt(3.0) * residual_sd_factor(filter_frames)
    return speed_m_s * 1e3 * left * math.sin(math.radians(sweep_to_string_deg))


def run(out: Path = DEFAULT_OUT, style: str = STYLE) -> dict[str, Any]:
    """The sweeps (``RUNS``; the latency measured before those with the offset), their verdict."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    latency = measure_offset(sweep_config(LATENCY_S, style=style), out)
    print(f"latency_sweep: usrobot latency: offset {_f(latency['time_offset_s'], '+.5f')} s", flush=True)
    runs = {"on_time": sweep_run("on_time", sweep_config(style=style), out)}
    if latency["time_offset_s"] is not None:
        late = sweep_config(LATENCY_S, latency["time_offset_s"], style)
        runs["late_offset"] = sweep_run("late_offset", late, out)
        steady = sweep_config(LATENCY_S, latency["time_offset_s"], style, jitter_s=0.0)
        runs["late_offset_no_jitter"] = sweep_run("late_offset_no_jitter", steady, out)  # what the jitter costs
    else:
        for name in ("late_offset", "late_offset_no_jitter"):
            runs[name] = {"name": name, "exit_code": None, "message": "usrobot latency measured no offset"}
    runs["late_no_offset"] = sweep_run("late_no_offset", sweep_config(LATENCY_S, style=style), out)
    window = parse_config(sweep_config(LATENCY_S, style=style)).image_source.stamp_filter_frames
    res = {"speed_m_s": SPEED_M_S, "latency_s": LATENCY_S, "jitter_s": LATE_JITTER_S, "style": style,
           "stamp_filter_frames": window,
           "voxel_mm": VOXEL_M * 1e3, "latency": latency, "runs": runs, "verdict": verdict(runs), "out": str(out),
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    (out / "latency_sweep.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    return res


def _f(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f} %"


def report(res: dict[str, Any]) -> str:
    """The runs side by side as Markdown, the verdict, the error without the offset, what the jitter costs."""
    head = ("| run | L (s) | time_offset_s | exit | frames (string in) | straightness points RMS / max (mm) | "
            "straightness volume RMS / max (mm) | distance to the world's string RMS / max (mm) | angle (deg) |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for name in RUNS:
        r = res["runs"][name]
        lines.append(
            f"| {LABELS[name]} | {_f(r.get('latency_s'), 'g')} | {_f(r.get('time_offset_s'), '+.5f')} | "
            f"{r['exit_code']} | {r.get('frames', '-')} ({r.get('frames_with_string', '-')}) | "
            f"{_f(r.get('points_rms_mm'), '.4f')} / {_f(r.get('points_max_mm'), '.4f')} | "
            f"{_f(r.get('volume_rms_mm'), '.4f')} / {_f(r.get('volume_max_mm'), '.4f')} | "
            f"{_f(r.get('to_world_rms_mm'), '.4f')} / {_f(r.get('to_world_max_mm'), '.4f')} | "
            f"{_f(r.get('angle_to_world_deg'), '.3f')} |"
        )
    v, lat, bad = res["verdict"], res["latency"], res["runs"]["late_no_offset"]
    lines += [
        "",
        f"sweep at {res['speed_m_s'] * 1e3:g} mm/s, {res['style']} frames, volume {res['voxel_mm']:g} mm voxels, "
        f"scanner {res['latency_s']:g} s late (jitter {res['jitter_s'] * 1e3:g} ms); usrobot latency: offset "
        f"{_f(lat['time_offset_s'], '+.5f')} s "
        f"(offset + L {_f(lat['error_ms'], '+.2f')} ms)",
        f"with the measured offset vs on time: points {_pct(v['points_relative'])}, volume "
        f"{_pct(v['volume_relative'])} "
        f"(target within {100 * TARGET_RELATIVE:g} %: {'PASS' if v['pass'] else 'FAIL'})",
        f"without it: straightness points {_f(bad.get('points_rms_mm'), '.4f')} mm, volume "
        f"{_f(bad.get('volume_rms_mm'), '.4f')} mm RMS; the string put {_f(bad.get('to_world_rms_mm'), '.3f')} mm RMS "
        f"(max {_f(bad.get('to_world_max_mm'), '.3f')} mm) from where it is (v L = "
        f"{res['speed_m_s'] * res['latency_s'] * 1e3:.1f} mm along the sweep); runs in {res['out']}",
    ]
    zero = res["runs"]["on_time"]
    if zero.get("sweep_to_string_deg") is not None and zero.get("points_rms_mm") is not None:
        frames = res["stamp_filter_frames"]
        j = jitter_rms_mm(res["speed_m_s"], res["jitter_s"], zero["sweep_to_string_deg"], frames)
        lines.append(
            f"the arrival jitter the stamp filter leaves ({frames} frames: {residual_sd_factor(frames):.2f} of it): "
            f"v J / sqrt(3) x {residual_sd_factor(frames):.2f} x sin "
            f"{zero['sweep_to_string_deg']:.1f} deg (sweep to string) = {j:.4f} mm RMS across the string, on time "
            f"{zero['points_rms_mm']:.4f} mm with it in quadrature: {math.hypot(zero['points_rms_mm'], j):.4f} mm; "
            f"late without jitter, the same offset: points {_pct(v['no_jitter_points_relative'])}, volume "
            f"{_pct(v['no_jitter_volume_relative'])} vs on time"
        )
    lines += [f"  {name}: {res['runs'][name]['message']}" for name in RUNS if res["runs"][name].get("message")]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Command line: run, print the table; exit 1 when the target is missed."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_latency_sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"runs' folder (default {DEFAULT_OUT})")
    ap.add_argument("--style", choices=("disk", "bmode"), default=STYLE, help=f"render style (default {STYLE})")
    args = ap.parse_args(argv)
    res = run(args.out, args.style)
    print(report(res))
    return 0 if res["verdict"]["pass"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
