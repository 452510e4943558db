"""``report.html``: one self-contained page (plots embedded as base64 PNG) summarising a campaign."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from usrobot.servo.telemetry import read_csv


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return "<img src='data:image/png;base64," + base64.b64encode(buf.getvalue()).decode() + "'/>"


def _table(rows: list[tuple[str, ...]], head: tuple[str, ...]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


#: which truth value belongs to which row of the result table
_TRUTH_OF = {
    "Sx": ("sx_m_per_px", None),
    "Sy": ("sy_m_per_px", None),
    "tx": ("translation_m", 0),
    "ty": ("translation_m", 1),
    "tz": ("translation_m", 2),
    "Euler a": ("euler_xyz_deg", 0),
    "Euler b": ("euler_xyz_deg", 1),
    "Euler c": ("euler_xyz_deg", 2),
}


def _result_rows(result, truth: dict[str, Any] | None) -> list[tuple[str, ...]]:
    """Parameter, estimate, 1-sigma, truth (when simulated), unit."""
    c, std = result.calibration, result.std
    rows = []
    for key, val, unit, s in (
        ("Sx", c.sx_m_per_px, "m/px", std.get("sx_m_per_px")),
        ("Sy", c.sy_m_per_px, "m/px", std.get("sy_m_per_px")),
        ("tx", c.translation_m[0], "m", std.get("tx_m")),
        ("ty", c.translation_m[1], "m", std.get("ty_m")),
        ("tz", c.translation_m[2], "m", std.get("tz_m")),
        ("Euler a", c.euler_xyz_deg[0], "deg", std.get("euler_a_deg")),
        ("Euler b", c.euler_xyz_deg[1], "deg", std.get("euler_b_deg")),
        ("Euler c", c.euler_xyz_deg[2], "deg", std.get("euler_c_deg")),
    ):
        tv = ""
        if truth is not None:
            name, k = _TRUTH_OF[key]
            tv = f"{(truth[name] if k is None else truth[name][k]):.6g}"
        rows.append((key, f"{val:.6g}", f"{s:.2g}" if s is not None else "", tv, unit))
    return rows


def _trust(calib: dict[str, Any] | None) -> list[str]:
    """The verdict first: trusted, or not and why."""
    if not calib:
        return []
    if calib.get("trusted"):
        return ["<p class='ok'><b>Calibration trusted</b>: the final solve raised no warning and its residuals "
                "and the validation poses are within <code>campaign.max_residual_rms_m</code>.</p>"]
    return [f"<p class='bad'><b>Calibration NOT TRUSTED</b>: {html.escape(str(calib.get('trust_reason')))}</p>"]


def _mm(x: Any) -> str:
    return "-" if x is None else f"{x:.4f}"


def _accuracy(calib: dict[str, Any] | None) -> list[str]:
    """PRA (validation poses held out of the solve), CR (jackknife re-solves), what was done with outliers."""
    if not calib:
        return []
    a = calib.get("accuracy") or {}
    rows = [
        ("PRA mean (validation poses)", _mm(a.get("pra_mean_mm")), "mm"),
        ("PRA max", _mm(a.get("pra_max_mm")), "mm"),
        ("validation poses", str(a.get("n_validation_poses", 0)), ""),
        ("CR (image corners, flange frame)", _mm(a.get("cr_mm")), "mm"),
        ("CR, worst corner", _mm(a.get("cr_max_mm")), "mm"),
    ]
    parts = [
        "<h2>Accuracy</h2><p>PRA: distance of the phantom point reconstructed from each validation pose (recorded "
        "like the samples, not used in the solve) to the solved point. CR: "
        f"{html.escape(str(a.get('cr_method', 'jackknife')))} standard error of the image corners' positions in the "
        "flange frame over re-solves.</p>",
        _table(rows, ("figure", "value", "unit")),
    ]
    parts += [f"<p>{html.escape(n)}</p>" for n in a.get("notes", [])]
    acts = calib.get("outlier_actions") or []
    if acts:
        rows = [
            (a.get("action", ""), a.get("pose_index", ""), a.get("new_pose_index", ""),
             a.get("result", ""), f"{a['distance_mm']:.3f}" if "distance_mm" in a else "", a.get("message", ""))
            for a in acts
        ]  # fmt: skip
        parts += [
            "<h3>Outliers acted on</h3>",
            _table(rows, ("action", "pose", "re-servoed as", "result", "distance (mm)", "message")),
        ]
    return parts


def _num(x: Any, f: str) -> str:
    return "" if x is None else format(x, f)


def _pose_checks(records: list[dict[str, Any]]) -> list[str]:
    """The per-pose verification (crossing check): every pose, sample or failure, with what the check measured."""
    if not records:
        return []
    rows = []
    for r in sorted(records, key=lambda r: int(r["pose_index"])):
        c = r.get("crossing_check") or {}
        role = "validation" if r.get("holdout") else "solve"
        if r.get("redo_of") is not None:
            role += f" (re-servo of {r['redo_of']})"
        if "pixel" in r:
            verdict = "sample" + (" (corrected)" if c.get("corrected") else "")
        else:
            verdict = f"failed: {r.get('reason')}: {r.get('message', '')}"
        rows.append((
            r["pose_index"], role, _num(c.get("step_mm"), ".2f"),
            " / ".join(f"{x:.1f}" for x in c.get("separation_px", [])),
            _num(None if c.get("plane_offset_mm") is None else c["plane_offset_mm"] * 1e3, "+.1f"),
            _num(c.get("direction_error_deg"), ".1f"), _num(c.get("rate_ratio"), ".2f"),
            _num(c.get("held_midpoint_gap_px"), ".3f"), verdict,
        ))  # fmt: skip
    head = ("pose", "role", "step (mm)", "separation -/+ (px)", "plane offset (um)", "direction error (deg)",
            "rate ratio", "held midpoint gap (px)", "result")  # fmt: skip
    return [
        "<h2>Per-pose verification (crossing check)</h2><p>After convergence the probe steps along the image normal "
        "either way: the blob must split into two sections that change sides through the held pose and move apart as "
        "the estimated wires predict; the sample is then the crossing itself (where the separation vanishes).</p>",
        _table(rows, head),
    ]


def _head(cfg, result, extras: dict[str, Any]) -> list[str]:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>usrobot calibration report</title>",
        "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}img{max-width:100%}"
        ".ok{color:#060}.bad{color:#a00;font-size:120%}</style></head><body>",
        f"<h1>usrobot calibration report</h1><p>config: {html.escape(str(cfg.path))}; samples: "
        f"{result.n_samples}; RMS residual {result.rms_residual_m * 1e3:.4f} mm; condition number "
        f"{result.condition_number:.3g}</p>",
        *_trust(extras.get("calibration")),
        "<h2>Result</h2>",
        _table(_result_rows(result, extras.get("truth")), ("parameter", "estimate", "1-sigma", "truth (sim)", "unit")),
    ]
    if "error_vs_truth" in extras:
        e = extras["error_vs_truth"]
        parts.append(
            f"<p>Error against the simulator's truth: translation {e['translation_mm']:.3f} mm, "
            f"rotation {e['rotation_deg']:.3f} deg, Sx {e['sx_percent']:.3f} %, "
            f"Sy {e['sy_percent']:.3f} %</p>"
        )
    parts += [f"<p><b>warning:</b> {html.escape(w)}</p>" for w in result.warnings]
    return parts


def _convergence(out: Path, samples: list[dict[str, Any]]) -> list[str]:
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    for p in sorted(out.glob("poses/*_telemetry.csv")):
        d = read_csv(p)
        ok = np.isfinite(d["err_max_px"])
        ax[0].semilogy(d["t_s"][ok], d["err_max_px"][ok] + 1e-3, lw=0.8)
    ax[0].set_xlabel("time in pose (s)")
    ax[0].set_ylabel("max point error (px)")
    ax[0].set_title("per-pose convergence")
    idx = [s["pose_index"] for s in samples]
    ax[1].bar(idx, [s.get("time_to_converge_s") or 0 for s in samples])
    ax[1].set_xlabel("pose")
    ax[1].set_ylabel("time to converge (s)")
    return ["<h2>Per-pose convergence</h2>", _png(fig)]


def _residuals(result, samples: list[dict[str, Any]]) -> list[str]:
    std = result.std
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    ax[0].bar([s["pose_index"] for s in samples], result.distances_m * 1e3)
    ax[0].set_xlabel("pose")
    ax[0].set_ylabel("residual distance (mm)")
    ax[0].set_title("residual per sample")
    names = [k for k in std if not k.startswith("p")]
    vals = [std[k] * (1e3 if k.endswith("_m") else 1e6 if "per_px" in k else 1) for k in names]
    ax[1].barh(names, vals)
    ax[1].set_xlabel("1-sigma (mm, deg, um/px)")
    ax[1].set_title("parameter uncertainty")
    return ["<h2>Residuals and uncertainty</h2>", _png(fig)]


def _verification(out: Path, verification: dict) -> list[str]:
    rows = [
        (
            k,
            v["converged"],
            f"{v['time_to_converge_s'] or float('nan'):.2f}",
            v["iterations"],
            f"{v['path_ratio'] or float('nan'):.3f}",
        )
        for k, v in verification.items()
    ]
    parts = [
        "<h2>Verification (sec. V.B task, rough vs calibrated parameters)</h2>",
        _table(rows, ("parameters", "converged", "time (s)", "frames", "path / straight")),
    ]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for k in verification:
        p = out / f"verification_{k}_telemetry.csv"
        if p.exists():
            d = read_csv(p)
            ok = np.isfinite(d["u1"])
            ax[0].semilogy(d["t_s"][ok], d["err_max_px"][ok] + 1e-3, label=k)
            for w in (1, 2):
                ax[1].plot(d[f"v{w}"][ok], d[f"u{w}"][ok], label=f"{k} P{w}")
    ax[0].set_xlabel("time (s)")
    ax[0].set_ylabel("max point error (px)")
    ax[0].legend()
    ax[1].invert_yaxis()
    ax[1].set_xlabel("col (px)")
    ax[1].set_ylabel("row (px)")
    ax[1].legend(fontsize=7)
    ax[1].set_title("image trajectories (Fig. 6 style)")
    return [*parts, _png(fig)]


def _volume_fit(fit: dict) -> tuple[str, str, str]:
    if "rms_mm" not in fit:
        return (f"no string found ({fit.get('error')})", "", "")
    return (f"{fit['rms_mm']:.3f}", f"{fit['max_mm']:.3f}", f"{fit['length_mm']:.1f}")


def _validation(validation: dict) -> list[str]:
    parts = [
        f"<h2>Validation sweep (sec. V.C)</h2><p>{validation['n_frames']} frames; straightness "
        f"RMS initial {validation['rms_initial_mm']:.3f} mm, calibrated "
        f"{validation['rms_calibrated_mm']:.3f} mm ({validation['improvement']:.1f}x better)</p>"
    ]
    if "volume_calibrated" in validation:
        rows = [("string sections (eq. 1)", "initial", f"{validation['rms_initial_mm']:.3f}", "", ""),
                ("string sections (eq. 1)", "calibrated", f"{validation['rms_calibrated_mm']:.3f}", "", "")]
        rows += [(f"reconstructed volume ({validation['volume_voxel_mm']:g} mm voxels)", label,
                  *_volume_fit(validation[f"volume_{label}"])) for label in ("initial", "calibrated")]
        parts += [
            "<p>Straightness from the points and from the volume reconstructed from the sweep's frames (each "
            f"frame's {validation['volume_window_px']} px window around the string pasted as PLUS does: nearest "
            "neighbour, MEAN; the centreline fitted in the volume):</p>",
            _table(rows, ("from", "parameters", "RMS (mm)", "max (mm)", "length (mm)")),
        ]
    fig = plt.figure(figsize=(10, 4.5))
    for k, label in enumerate(("initial", "calibrated")):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        P = validation[f"_points_{label}"] * 1e3
        ax.plot(P[:, 0], P[:, 1], P[:, 2], ".", ms=2)
        ax.set_title(f"string, {label} parameters (mm)")
    return [*parts, _png(fig)]


def _timing_and_model(extras: dict[str, Any]) -> list[str]:
    parts = []
    if extras.get("campaign_wall_time_s") is not None:
        robot = extras.get("campaign_simulated_time_s")
        robot_txt = f"{robot:.1f} s of simulated robot time, " if robot is not None else ""
        parts.append(f"<p>Poses: {robot_txt}{extras['campaign_wall_time_s']:.1f} s of wall time.</p>")
    updates = extras.get("servo_model_updates") or []
    if updates:
        used = [u for u in updates if u.get("used")]
        first = f"from {used[0]['n_samples']} samples on" if used else "never (no solve was trusted)"
        parts.append(
            f"<p>Servo model: the campaign poses were servoed with the solve on the samples so far {first}; "
            f"{len(updates)} solves, {len(used)} used (<code>servo_model_samples</code> in samples.jsonl).</p>"
        )
        for u in updates:
            if not u.get("used"):
                parts.append(f"<p>solve on {u['n_samples']} samples not used: {html.escape(str(u.get('reason')))}</p>")
    return parts


def write_report(
    out: Path,
    cfg,
    result,
    samples: list[dict[str, Any]],
    verification: dict | None,
    validation: dict | None,
    extras: dict[str, Any],
    records: list[dict[str, Any]] | None = None,
) -> Path:
    """Write ``out/report.html`` and return its path.

    ``samples``: those solved on (in ``result``'s order); ``records``: every pose's journal record (samples, validation
    samples, failures) for the per-pose table."""
    parts = _head(cfg, result, extras) + _accuracy(extras.get("calibration"))
    parts += _convergence(out, samples) + _residuals(result, samples) + _pose_checks(records or [])
    if verification:
        parts += _verification(out, verification)
    if validation:
        parts += _validation(validation)
    parts += [*_timing_and_model(extras), "</body></html>"]
    path = out / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
