"""Plots of a servo run in the style of the paper's Figs. 4-6 (errors, theta-u, rank, unit vectors, paths)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from usrobot.servo.telemetry import INDEX


def plot_servo(
    data: np.ndarray, out_dir: Path, target_px: np.ndarray, true_u_base: np.ndarray | None, label: str = ""
) -> list[Path]:
    """Write fig4_errors.png, fig5_unit_vectors.png, fig6_trajectories.png; returns their paths."""
    out_dir = Path(out_dir)
    ok = np.isfinite(data[:, INDEX["u1"]])
    d = data[ok]
    t = d[:, INDEX["t_s"]]
    paths = []
    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for k, name in enumerate(("u1", "v1", "u2", "v2")):
        ax[0].plot(t, d[:, INDEX[name]] - target_px[k % 2], label=f"{name} - {name[0]}*")
    ax[0].set_ylabel("visual error (px)")
    ax[0].legend(ncol=4, fontsize=8)
    ax[0].grid(alpha=0.3)
    ax[1].plot(t, d[:, INDEX["theta_u_deg"]], color="k")
    ax[1].set_ylabel("|theta-u| error (deg)")
    ax[1].grid(alpha=0.3)
    ax[2].step(t, d[:, INDEX["rank"]], where="post", color="C3")
    ax[2].set_ylabel("rank of L_s")
    ax[2].set_yticks([3, 4])
    ax[2].set_xlabel("time (s)")
    fig.suptitle(f"Fig. 4 style: visual error, theta-u error and rank {label}")
    fig.tight_layout()
    paths.append(out_dir / "fig4_errors.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for w in range(2):
        for c, comp in enumerate("xyz"):
            ax[w].plot(t, d[:, INDEX[f"u{w + 1}_base_{comp}"]], color=f"C{c}", label=f"u{w + 1}{comp}")
            if true_u_base is not None:
                ax[w].axhline(true_u_base[w, c], color=f"C{c}", ls="--", lw=0.8)
        ax[w].set_ylabel(f"0u{w + 1} estimate")
        ax[w].legend(ncol=3, fontsize=8)
        ax[w].grid(alpha=0.3)
    ax[1].set_xlabel("time (s)")
    fig.suptitle(f"Fig. 5 style: estimated unit vectors in the base frame (dashed: truth) {label}")
    fig.tight_layout()
    paths.append(out_dir / "fig5_unit_vectors.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 5.5))
    for w, color in ((1, "C0"), (2, "C1")):
        ax.plot(d[:, INDEX[f"v{w}"]], d[:, INDEX[f"u{w}"]], color=color, label=f"P{w}")
        ax.plot(d[0, INDEX[f"v{w}"]], d[0, INDEX[f"u{w}"]], "o", color=color)
    ax.plot(target_px[1], target_px[0], "k+", ms=14, label="target")
    ax.invert_yaxis()
    ax.set_xlabel("col (px)")
    ax.set_ylabel("row (px)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(f"Fig. 6 style: image trajectories {label}")
    fig.tight_layout()
    paths.append(out_dir / "fig6_trajectories.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths
