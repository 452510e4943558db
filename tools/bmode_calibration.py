"""Measure wire sections on the real PLUS crops and on frames rendered at the same points, side by side.

The ``bmode`` style of ``usrobot/sim/render.py`` is calibrated to these figures: section size above the
extractor's threshold, FWHM, elongation, peak, texture inside the section, axial profile (tail) and the
background. Saves a figure of the mean profiles and example crops.

    .venv/bin/python tools/bmode_calibration.py --out bmode_calibration.png [--json calib.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from usrobot.sim.render import Renderer, RenderParams
from usrobot.vision import extract_points

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus-nwire-pairs"
ROWS = np.arange(-15, 21)  # axial profile: rows from the section point (down the image = away from the probe)
COLS = np.arange(-25, 26)  # lateral profile


def load_crops(data: Path = DATA) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The real crops: (file, uint8 image, (2, 2) truth points (row, col))."""
    recs = json.loads((data / "truth.json").read_text())
    out = []
    for rec in recs:
        img = cv2.imread(str(data / rec["file"]), cv2.IMREAD_UNCHANGED)
        out.append((rec["file"], img, np.array([[p["row"], p["col"]] for p in rec["points"]], float)))
    return out


def render_like(crops, params: RenderParams, seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Frames of each crop's size with sections rendered at its truth points (one renderer per crop size)."""
    renderers: dict[tuple[int, int], Renderer] = {}
    out = []
    for k, (name, img, pts) in enumerate(crops):
        shape = img.shape[:2]
        if shape not in renderers:
            renderers[shape] = Renderer(shape, params.model_copy(update={"seed": seed + len(renderers)}))
        out.append((name, renderers[shape].render(pts, frame=k), pts))
    return out


def _fwhm(profile: np.ndarray, i0: int) -> float:
    """Full width at half maximum around index ``i0`` with linear interpolation of both crossings."""
    half = 0.5 * profile[i0]
    a = i0
    while a > 0 and profile[a] > half:
        a -= 1
    b = i0
    while b < len(profile) - 1 and profile[b] > half:
        b += 1
    left = a + (half - profile[a]) / (profile[a + 1] - profile[a]) if profile[a + 1] != profile[a] else a
    right = b - (half - profile[b]) / (profile[b - 1] - profile[b]) if profile[b - 1] != profile[b] else b
    return float(right - left)


def _section(img: np.ndarray, labels: np.ndarray, point: np.ndarray) -> dict | None:
    """Figures of the above-threshold section at ``point``; None if no component is within 3 px."""
    r, c = (round(float(v)) for v in point)
    win = labels[max(r - 3, 0) : r + 4, max(c - 3, 0) : c + 4]
    ids, counts = np.unique(win[win > 0], return_counts=True)
    if ids.size == 0:
        return None
    full = labels == ids[np.argmax(counts)]
    ys, xs = np.nonzero(full)
    r0, r1, c0, c1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    mask, sub = full[r0:r1, c0:c1], img[r0:r1, c0:c1].astype(float)
    peak = float(np.percentile(sub[mask], 99))
    w = sub * mask
    rr, cc = np.mgrid[r0:r1, c0:c1]
    tot = w.sum()
    mr, mc = (w * rr).sum() / tot, (w * cc).sum() / tot
    cov = np.array(
        [
            [(w * (rr - mr) ** 2).sum(), (w * (rr - mr) * (cc - mc)).sum()],
            [(w * (rr - mr) * (cc - mc)).sum(), (w * (cc - mc) ** 2).sum()],
        ]
    ) / tot
    ev, vec = np.linalg.eigh(cov)
    smooth = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    pr, pc = np.unravel_index(np.argmax(np.where(full, smooth, 0)), img.shape)
    core = mask & (sub > 0.5 * peak)
    return {
        "width_px": float(c1 - c0),
        "height_px": float(r1 - r0),
        "area_px": float(mask.sum()),
        "fwhm_lateral_px": _fwhm(smooth[pr].astype(float), int(pc)),
        "fwhm_axial_px": _fwhm(smooth[:, pc].astype(float), int(pr)),
        "elongation": float(np.sqrt(ev[1] / ev[0])) if ev[0] > 0 else np.nan,
        "major_axis_lateral": bool(abs(vec[1, 1]) > np.cos(np.radians(20.0))),
        "peak": peak,
        "core_cv": float(sub[core].std() / sub[core].mean()) if core.any() else np.nan,
    }


def _profiles(img: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Axial (7 columns wide) and lateral (5 rows high) mean profiles around ``point``, over the local peak."""
    r, c = (round(float(v)) for v in point)
    if r + ROWS[0] < 0 or r + ROWS[-1] >= img.shape[0] or c + COLS[0] < 0 or c + COLS[-1] >= img.shape[1]:
        return None
    f = img.astype(float)
    peak = np.percentile(f[r - 8 : r + 9, c - 15 : c + 16], 99)
    if peak <= 0:
        return None
    axial = f[r + ROWS[0] : r + ROWS[-1] + 1, c - 3 : c + 4].mean(axis=1) / peak
    lateral = f[r - 2 : r + 3, c + COLS[0] : c + COLS[-1] + 1].mean(axis=0) / peak
    return axial, lateral


def measure(crops) -> dict:
    """All figures over a list of crops: per-section medians (p5, p95), mean profiles, background."""
    sections, axial, lateral, bg = [], [], [], []
    for _, img, pts in crops:
        level = extract_points(img).diagnostics.threshold
        _, labels = cv2.connectedComponents((img > level).astype(np.uint8), connectivity=8)
        rr, cc = np.mgrid[: img.shape[0], : img.shape[1]]
        far = np.ones(img.shape, bool)  # background: farther than 25 px from both sections
        for p in pts:
            far &= np.hypot(rr - p[0], cc - p[1]) > 25.0
            if (s := _section(img, labels, p)) is not None:
                sections.append(s)
            if (pr := _profiles(img, p)) is not None:
                axial.append(pr[0])
                lateral.append(pr[1])
        bg.append(img[far])
    background = np.concatenate(bg).astype(float)
    ax = np.median(axial, axis=0)
    out: dict = {"n_sections": len(sections)}
    for key in sections[0]:
        v = np.array([s[key] for s in sections], float)
        share = key == "major_axis_lateral"
        out[key] = float(v.mean()) if share else [float(x) for x in np.nanpercentile(v, [5, 50, 95])]
    below = ax[(ROWS >= 6) & (ROWS <= 12)].mean()
    above = ax[(ROWS >= -12) & (ROWS <= -6)].mean()
    out.update(
        tail_below_6_12px=float(below),
        above_6_12px=float(above),
        axial_profile=ax.round(3).tolist(),
        lateral_profile=np.median(lateral, axis=0).round(3).tolist(),
        background={
            "mean": float(background.mean()),
            "p50": float(np.percentile(background, 50)),
            "p99": float(np.percentile(background, 99)),
            "zero_share": float((background == 0).mean()),
        },
    )
    return out


def print_side_by_side(real: dict, rendered: dict) -> None:
    """One line per figure: real p5 / median / p95 next to rendered."""
    def fmt(v) -> str:
        return " / ".join(f"{x:6.2f}" for x in v) if isinstance(v, list) else f"{v:6.3f}"

    print(f"{'figure':22s} {'real (p5 / median / p95)':>28s}   {'rendered':>28s}")
    for key, v in real.items():
        if key in ("axial_profile", "lateral_profile"):
            continue
        if key == "background":
            for k2, v2 in v.items():
                print(f"{'background ' + k2:22s} {v2:28.3f}   {rendered[key][k2]:28.3f}")
            continue
        print(f"{key:22s} {fmt(v):>28s}   {fmt(rendered[key]):>28s}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bmode_calibration.png", help="figure path")
    ap.add_argument("--json", dest="json_path", default=None, help="write the figures to this JSON file")
    ap.add_argument("--render", default="{}", help="RenderParams overrides as JSON (style bmode is implied)")
    args = ap.parse_args(argv)
    if not (DATA / "truth.json").is_file():
        print(f"real crops not found: {DATA / 'truth.json'}", file=sys.stderr)
        return 2
    crops = load_crops()
    params = RenderParams.model_validate({"style": "bmode", **json.loads(args.render)})
    real = measure(crops)
    rendered = measure(render_like(crops, params))
    print(f"{len(crops)} real crops; rendered with {params.model_dump(exclude_defaults=True)}")
    print_side_by_side(real, rendered)
    _figure(args.out, crops, real, rendered, params)
    print(f"saved {args.out}")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps({"real": real, "rendered": rendered}, indent=2) + "\n")
    return 0


def _figure(path: str, crops, real: dict, rendered: dict, params: RenderParams) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 7))
    ax1 = fig.add_subplot(2, 2, 1)
    ax1.plot(ROWS, real["axial_profile"], "k.-", label="real crops (median)")
    ax1.plot(ROWS, rendered["axial_profile"], "r.-", label="rendered bmode")
    ax1.set_xlabel("row from the section point (px, down = deeper)")
    ax1.set_ylabel("gray / local peak")
    ax1.set_title("axial profile (7 columns)")
    ax1.legend(fontsize=8)
    ax2 = fig.add_subplot(2, 2, 2)
    ax2.plot(COLS, real["lateral_profile"], "k.-", label="real")
    ax2.plot(COLS, rendered["lateral_profile"], "r.-", label="rendered")
    ax2.set_xlabel("column from the section point (px)")
    ax2.set_title("lateral profile (5 rows)")
    for i, (crop_list, title) in enumerate(((crops, "real"), (render_like(crops, params), "rendered"))):
        ax = fig.add_subplot(2, 2, 3 + i)
        tiles = [np.pad(img[:56, :140], ((0, 56 - min(56, img.shape[0])), (0, 140 - min(140, img.shape[1]))))
                 for _, img, _ in crop_list[::40][:6]]
        ax.imshow(np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:6])]), cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"{title} crops")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
