"""Reproduce the paper's Fig. 3b: measured P1-P2 distance while two equal wire sections are overlaid.

Two disks of equal radius move from well apart to fully overlapped on synthetic speckle frames; the
distance is measured by (a) plain component centroids, (b) k-means only (2 d_m) and (c) k-means + d_c
(2 d_c, the paper's method). Saves the plot and prints the error table.

    /work/venv/bin/python tools/fig3b.py --out fig3b.png
"""

from __future__ import annotations

import argparse
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from usrobot.sim.render import Renderer, RenderParams
from usrobot.vision import VisionParams, extract_points

METHODS = {
    "(a) component centroids": "centroid",
    "(b) k-means, 2 d_m": "kmeans",
    "(c) k-means + d_c, 2 d_c": "kmeans_dc",
}


def sweep(
    fused_model: str, radius_px: float, step_px: float, seed: int, angle_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True distances, measured distances, worst point errors and fused flags of one method's approach."""
    renderer = Renderer(params=RenderParams(radius_px=radius_px, seed=seed))
    params = VisionParams(fused_model=fused_model)
    mid = np.array([288.0, 384.0]) + np.array([0.37, 0.21])
    a = np.deg2rad(angle_deg)
    u = np.array([np.sin(a), np.cos(a)])
    true_d = np.arange(4.0 * radius_px, -1e-9, -step_px)
    measured, errors = np.empty_like(true_d), np.empty_like(true_d)
    fused = np.zeros(true_d.shape, bool)
    res = None
    for k, d in enumerate(true_d):
        truth = np.stack([mid - 0.5 * d * u, mid + 0.5 * d * u])
        res = extract_points(renderer.render(truth, frame=k), previous=res, params=params)
        measured[k], fused[k] = res.distance_px, res.fused
        err = np.hypot(*(res.points_px - truth).T)
        err_swapped = np.hypot(*(res.points_px[::-1] - truth).T)
        errors[k] = min(err.max(), err_swapped.max()) if k == 0 else err.max()
    return true_d, measured, errors, fused


def main(argv: list[str] | None = None) -> int:
    """Run the three sweeps, save the figure and print the error table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="fig3b.png", help="output PNG path (default fig3b.png)")
    ap.add_argument("--radius-px", type=float, default=5.0, help="disk radius in pixels (default 5)")
    ap.add_argument("--step-px", type=float, default=0.25, help="distance step between frames (default 0.25)")
    ap.add_argument("--seed", type=int, default=0, help="speckle seed")
    ap.add_argument("--angle-deg", type=float, default=20.0, help="direction of the P1-P2 line in the image")
    args = ap.parse_args(argv)

    results = {
        name: sweep(model, args.radius_px, args.step_px, args.seed, args.angle_deg) for name, model in METHODS.items()
    }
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
