"""Reproduce the paper's Fig. 3b: measured P1-P2 distance while two equal wire sections are overlaid.

Two sections move from well apart to fully overlapped on synthetic frames, along a direction of the image
(the wires' orientation decides it). ``--style disk`` compares the paper's three estimates on round
sections: (a) component centroids, (b) k-means only (2 d_m), (c) k-means + d_c (2 d_c).
``--style bmode`` (the sections of real B-mode images, ``usrobot/sim/render.py``) compares, at several
approach directions, main's extractor (k-means + d_c; loaded from git by ``reference_vision.py``) chained
as the servo loop chains it (by points only, so nothing learnt while apart reaches the fused frames) and
by results, with this checkout's template model.
``--real-crops`` composes real sections of the PLUS crops (``../shared``) into fused frames. Saves the
plot and prints the error table.

    .venv/bin/python tools/fig3b.py --out fig3b.png
    .venv/bin/python tools/fig3b.py --style bmode --angles 0,45,90,135 --out fig3b_bmode.png
    .venv/bin/python tools/fig3b.py --real-crops --out fig3b_real.png
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from usrobot.sim.render import Renderer, RenderParams
from usrobot.vision import VisionParams, extract_points

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus-nwire-pairs"
METHODS = {
    "(a) component centroids": "centroid",
    "(b) k-means, 2 d_m": "kmeans",
    "(c) k-means + d_c, 2 d_c": "kmeans_dc",
}
#: bmode comparison: label -> (extractor revision, chaining); "points" is what the servo loop passes today
#: (a (2, 2) array: nothing learnt while apart reaches the fused frames), "result" the whole PointsResult
BMODE_VARIANTS = {
    "before: main, chained by points (its servo loop)": ("main", "points"),
    "before: main, chained by results": ("main", "result"),
    "this branch, chained by points (a points-only caller)": ("new", "points"),
    "after: this branch, chained by results (templates; the servo task)": ("new", "result"),
}


@dataclass(frozen=True)
class Sweep:
    """One approach: true and measured distances, worst point error per frame, fused flags, label flips."""

    true_d: np.ndarray
    measured: np.ndarray
    errors: np.ndarray
    fused: np.ndarray
    flipped: np.ndarray  # the labels are swapped (counted where the true distance exceeds 1 px)

    def summary(self) -> dict[str, float]:
        """Fused-regime figures: worst point error, worst |measured - true| distance, flips, final distance."""
        f = self.fused
        return {
            "fused_from_px": float(self.true_d[f].max()) if f.any() else float("nan"),
            "fused_max_err_px": float(self.errors[f].max()) if f.any() else float("nan"),
            "fused_max_dist_err_px": float(np.abs(self.measured[f] - self.true_d[f]).max()) if f.any() else np.nan,
            "separated_max_err_px": float(self.errors[~f].max()) if (~f).any() else float("nan"),
            "flips": int(self.flipped.sum()),
            "final_distance_px": float(self.measured[-1]),
        }


def extractor(revision: str) -> Callable:
    """``extract_points(image, previous)`` of this checkout ("new") or of a git revision (the old one)."""
    if revision == "new":
        return lambda img, previous: extract_points(img, previous)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_vision import load

    old = load(revision)
    params = old.VisionParams()
    return lambda img, previous: old.extract_points(img, previous, params)


def run_sweep(frames, truths, extract: Callable | VisionParams, chain: str = "result") -> Sweep:
    """Chain an extractor (``extractor(...)``, or this checkout's with these params) over ``frames`` (truth
    (2, 2) per frame); the labels of the first frame (the extractor's own no-history rule) define wire 1."""
    if isinstance(extract, VisionParams):
        params = extract
        extract = lambda img, previous: extract_points(img, previous, params)  # noqa: E731
    res = None
    out = []
    for img in frames:
        previous = res if chain == "result" or res is None else res.points_px
        res = extract(img, previous)
        out.append(res)
    swap = np.hypot(*(out[0].points_px[::-1] - truths[0]).T).sum() < np.hypot(*(out[0].points_px - truths[0]).T).sum()
    truths = [t[::-1] if swap else t for t in truths]
    true_d = np.array([float(np.hypot(*(t[1] - t[0]))) for t in truths])
    errors = np.array([np.hypot(*(r.points_px - t).T).max() for r, t in zip(out, truths, strict=True)])
    swapped = np.array([np.hypot(*(r.points_px[::-1] - t).T).max() for r, t in zip(out, truths, strict=True)])
    errors = np.where(np.isfinite(errors), errors, np.inf)
    return Sweep(
        true_d,
        np.array([r.distance_px for r in out]),
        errors,
        np.array([r.fused for r in out]),
        (swapped < errors) & (true_d > 1.0),
    )


def render_approach(
    render: RenderParams, angle_deg: float, step_px: float = 0.25, start_px: float | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Frames of two sections approaching along ``angle_deg`` (from +col toward +row) to full overlap."""
    renderer = Renderer(params=render)
    mid = np.array([288.0, 384.0]) + np.array([0.37, 0.21])
    a = np.deg2rad(angle_deg)
    u = np.array([np.sin(a), np.cos(a)])
    reach = render.radius_px * (2.0 * render.bmode_aspect if render.style == "bmode" else 2.0)
    start = start_px if start_px is not None else 2.0 * reach + 4.0
    truths = [np.stack([mid - 0.5 * d * u, mid + 0.5 * d * u]) for d in np.arange(start, -1e-9, -step_px)]
    return [renderer.render(t, frame=k) for k, t in enumerate(truths)], truths


def sweep(
    fused_model: str, radius_px: float, step_px: float, seed: int, angle_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Round sections (the paper's figure): true and measured distances, worst point errors, fused flags."""
    frames, truths = render_approach(RenderParams(radius_px=radius_px, seed=seed), angle_deg, step_px, 4 * radius_px)
    s = run_sweep(frames, truths, VisionParams(fused_model=fused_model))
    return s.true_d, s.measured, s.errors, s.fused


def real_sections(rec: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """The two sections of a real crop as black-background patches with their truth point in the patch."""
    img = cv2.imread(str(DATA / rec["file"]), cv2.IMREAD_UNCHANGED)
    pts = np.array([[p["row"], p["col"]] for p in rec["points"]], float)
    half_r, half_c = 18, 34
    rr, cc = np.mgrid[: img.shape[0], : img.shape[1]]
    out = []
    for k in range(2):
        mine = np.hypot(rr - pts[k, 0], cc - pts[k, 1]) <= np.hypot(rr - pts[1 - k, 0], cc - pts[1 - k, 1])
        alone = np.where(mine, img, 0).astype(np.uint8)
        r, c = round(float(pts[k, 0])), round(float(pts[k, 1]))
        patch = np.zeros((2 * half_r + 1, 2 * half_c + 1), np.uint8)
        r0, c0 = r - half_r, c - half_c
        sub = alone[max(r0, 0) : r + half_r + 1, max(c0, 0) : c + half_c + 1]
        patch[max(r0, 0) - r0 : max(r0, 0) - r0 + sub.shape[0], max(c0, 0) - c0 : max(c0, 0) - c0 + sub.shape[1]] = sub
        out.append((patch, pts[k] - (r0, c0)))
    return out


def real_composite_sweep(
    rec: dict, angle_deg: float, extract: Callable | VisionParams, chain: str = "result", step_px: float = 0.5
) -> Sweep:
    """Two real sections (max-composited on black, as max(T1, T2)) approaching along ``angle_deg``.

    The reference of each point is where the extractor finds that section alone in the same frame geometry,
    corrected by the offset the composite shows while the two are far apart (the shared threshold moves a
    dim section's centroid): what is measured is the error the fusion adds.
    """
    (pa, ca), (pb, cb) = real_sections(rec)
    shape = (160, 240)
    a = np.deg2rad(angle_deg)
    u = np.array([np.sin(a), np.cos(a)])
    fixed = np.array([80.3, 120.4]) - 25.0 * u

    def place(patch: np.ndarray, at: np.ndarray, center: np.ndarray) -> np.ndarray:
        m = np.float32([[1, 0, at[1] - center[1]], [0, 1, at[0] - center[0]]])
        return cv2.warpAffine(patch, m, (shape[1], shape[0]), flags=cv2.INTER_LINEAR)

    frames, refs = [], []
    for d in np.arange(50.0, -1e-9, -step_px):
        fa, fb = place(pa, fixed, ca), place(pb, fixed + d * u, cb)
        frames.append(np.maximum(fa, fb))
        refs.append(np.stack([extract_points(fa).points_px[0], extract_points(fb).points_px[0]]))
    first = extract_points(frames[0]).points_px
    if np.hypot(*(first[::-1] - refs[0]).T).sum() < np.hypot(*(first - refs[0]).T).sum():
        first = first[::-1]
    offset = first - refs[0]
    return run_sweep(frames, [r + offset for r in refs], extract, chain)


def _pyplot():
    """matplotlib's pyplot on the Agg backend, imported only to plot (the tests import this module for its sweeps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_bmode(path: str, results: dict, angles: list[float], render: RenderParams) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(angles), figsize=(4.2 * len(angles), 7), squeeze=False)
    for j, angle in enumerate(angles):
        top, bottom = axes[0, j], axes[1, j]
        for name, per_angle in results.items():
            s = per_angle[angle]
            top.plot(s.true_d, s.measured, ".-", ms=2, lw=0.8, label=name)
            bottom.plot(s.true_d, np.minimum(s.errors, 5.0), ".-", ms=2, lw=0.8, label=name)
        s0 = next(iter(results.values()))[angle]
        top.plot(s0.true_d, s0.true_d, "k:", lw=1)
        for ax in (top, bottom):
            ax.axvspan(0, s0.true_d[s0.fused].max() if s0.fused.any() else 0, color="grey", alpha=0.12)
            ax.invert_xaxis()
            ax.grid(alpha=0.3)
        bottom.axhline(1.0, color="r", lw=0.8, ls="--")
        top.set_title(f"approach at {angle:g} deg (shaded: fused)")
        top.set_ylabel("measured P1-P2 distance (px)")
        bottom.set_ylabel("worst point error (px, clipped at 5)")
        bottom.set_xlabel("true distance (px)")
        bottom.set_ylim(0.0, 5.2)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Fig. 3b, B-mode sections ({render.model_dump(exclude_defaults=True)})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _print_table(results: dict) -> None:
    keys = ("fused_from_px", "fused_max_err_px", "fused_max_dist_err_px", "separated_max_err_px", "flips")
    print(f"{'variant':55s} {'angle':>5s} " + " ".join(f"{k:>22s}" for k in (*keys, "final_distance_px")))
    for name, per_angle in results.items():
        for angle, s in per_angle.items():
            vals = s.summary()
            print(f"{name:55s} {angle:5g} " + " ".join(f"{vals[k]:22.3f}" for k in (*keys, "final_distance_px")))


def main_bmode(args: argparse.Namespace) -> int:
    """B-mode sweeps at several approach directions, before and after, and the figure."""
    angles = [float(a) for a in args.angles.split(",")]
    render = RenderParams(style="bmode", radius_px=args.radius_px, seed=args.seed, speckle_mean=args.speckle_mean)
    frames = {a: render_approach(render, a, args.step_px) for a in angles}
    results = {
        name: {a: run_sweep(*frames[a], extractor(rev), chain) for a in angles}
        for name, (rev, chain) in BMODE_VARIANTS.items()
    }
    _plot_bmode(args.out, results, angles, render)
    print(f"saved {args.out}")
    _print_table(results)
    if args.json_path:
        data = {n: {str(a): s.summary() for a, s in r.items()} for n, r in results.items()}
        Path(args.json_path).write_text(json.dumps(data, indent=2) + "\n")
    return 0


def main_real(args: argparse.Namespace) -> int:
    """Real sections composed into fused frames, before and after."""
    if not (DATA / "truth.json").is_file():
        print(f"real crops not found: {DATA / 'truth.json'}", file=sys.stderr)
        return 2
    recs = json.loads((DATA / "truth.json").read_text())[:: args.crop_step]
    angles = [float(a) for a in args.angles.split(",")]
    print(f"{len(recs)} crops x {len(angles)} directions; error the fusion adds (px), fused frames")
    print(f"{'variant':55s} {'median':>7s} {'p95':>7s} {'max':>7s} {'<=1 px':>7s} {'flips':>6s}")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, (rev, chain) in BMODE_VARIANTS.items():
        sweeps = [real_composite_sweep(r, a, extractor(rev), chain) for r in recs for a in angles]
        err = np.concatenate([s.errors[s.fused] for s in sweeps])
        flips = sum(int(s.flipped[s.fused].sum()) for s in sweeps)
        med, p95, worst = np.median(err), np.percentile(err, 95), err.max()
        print(f"{name:55s} {med:7.2f} {p95:7.2f} {worst:7.2f} {(err <= 1).mean():7.1%} {flips:6d}")
        ax.hist(np.minimum(err, 10.0), bins=50, range=(0, 10), histtype="step", label=name, density=True)
    ax.set_xlabel("fused-frame point error the fusion adds (px, clipped at 10)")
    ax.set_title(f"real PLUS sections composed into fused frames ({len(recs)} crops x {len(angles)} directions)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"saved {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the sweeps, save the figure and print the error table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="fig3b.png", help="output PNG path (default fig3b.png)")
    ap.add_argument("--style", choices=["disk", "bmode"], default="disk", help="section look (default disk)")
    ap.add_argument("--real-crops", action="store_true", help="compose real PLUS sections into fused frames")
    ap.add_argument("--radius-px", type=float, default=5.0, help="section radius in pixels (default 5)")
    ap.add_argument("--step-px", type=float, default=0.25, help="distance step between frames (default 0.25)")
    ap.add_argument("--seed", type=int, default=0, help="speckle seed")
    ap.add_argument("--speckle-mean", type=float, default=12.0, help="bmode: background speckle (default 12)")
    ap.add_argument("--angle-deg", type=float, default=20.0, help="disk: direction of the P1-P2 line in the image")
    ap.add_argument("--angles", default="0,45,90,135", help="bmode / real: approach directions (deg)")
    ap.add_argument("--crop-step", type=int, default=12, help="real: every n-th crop (default 12)")
    ap.add_argument("--json", dest="json_path", default=None, help="bmode: write the figures to this JSON file")
    args = ap.parse_args(argv)
    if args.real_crops:
        return main_real(args)
    if args.style == "bmode":
        return main_bmode(args)

    results = {
        name: sweep(model, args.radius_px, args.step_px, args.seed, args.angle_deg) for name, model in METHODS.items()
    }
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    true_d = next(iter(results.values()))[0]
    ax.plot(true_d, true_d, "k:", lw=1, label="truth")
    for name, (d, m, _, _) in results.items():
        ax.plot(d, m, ".-", ms=3, lw=1, label=name)
    touch = 2 * args.radius_px
    ax.axvline(touch, color="grey", lw=0.8, ls="--")
    ax.text(touch, 0.5, " d = 2r", color="grey", fontsize=8)
    ax.set_xlabel("true distance P1-P2 (px)")
    ax.set_ylabel("measured distance (px)")
    ax.set_title(f"Fig. 3b reproduction: disks r={args.radius_px:g} px on speckle, step {args.step_px:g} px")
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)

    ranges = {
        "separated (2 blobs)": lambda d, f: ~f,
        "fused (1 blob), d > 0": lambda d, f: f & (d > 0.0),
        "full overlap d = 0": lambda d, f: d == 0.0,
    }
    print(f"saved {args.out}")
    print(f"fused from true d = {true_d[results[next(iter(results))][3]].max():.2f} px (r = {args.radius_px:g} px)")
    print(f"{'method':28s} {'range':22s} {'mean|err|':>9s} {'max|err|':>9s} {'max jump':>9s} {'max pt err':>10s}")
    for name, (d, m, e, f) in results.items():
        jumps = np.abs(np.diff(m))
        for rname, sel in ranges.items():
            s = sel(d, f)
            dist_err = np.abs(m[s] - d[s])
            jump_sel = s[1:] & s[:-1]
            jump = f"{jumps[jump_sel].max():9.3f}" if jump_sel.any() else f"{'-':>9s}"
            print(f"{name:28s} {rname:22s} {dist_err.mean():9.3f} {dist_err.max():9.3f} {jump} {e[s].max():10.3f}")
        print(f"{name:28s} {'whole sweep':22s} {'':9s} {'':9s} {jumps.max():9.3f} {e.max():10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
