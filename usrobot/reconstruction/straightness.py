"""Straightness of a string in a reconstructed volume (the paper's sec. V.C validation, done in 3-D).

The string is the set of bright filled voxels (above halfway from the median to the maximum of the filled
voxels, unless a threshold is given); its centreline is the intensity-weighted centroid of those voxels in
slabs one voxel thick across the string's principal axis; a 3-D line is fitted to the centreline (least
squares, SVD) and the RMS of the centreline's distances to it is the straightness (mm). A perfectly
calibrated sweep over a straight string gives a straight centreline; calibration errors bend or kink it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from usrobot.reconstruction.reconstruct import Volume


def fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares 3-D line through (N, 3) points: (a point on it, unit direction, distances to it)."""
    P = np.asarray(points, dtype=float)
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    d = vt[0]
    r = (P - c) - np.outer((P - c) @ d, d)
    return c, d, np.linalg.norm(r, axis=1)


def string_straightness(
    volume: Volume, threshold: float | None = None, min_voxels_per_slab: int = 3
) -> dict[str, Any]:
    """Fit the centreline of the brightest elongated structure of ``volume``; its straightness in mm.

    Returns ``rms_mm``, ``max_mm`` (distances of the centreline to the fitted line), ``n_points``,
    ``point_mm`` and ``direction`` of the line (Reference frame), ``length_mm``, ``threshold`` and the
    ``centreline_mm`` points. Raises ``ValueError`` when too few voxels or slabs are found.
    """
    data = np.asarray(volume.data)
    filled = volume.accumulation > 0 if volume.accumulation is not None else np.ones(data.shape, bool)
    values = data[filled].astype(float)
    if values.size < 10:
        raise ValueError("the volume has fewer than 10 filled voxels")
    if threshold is None:  # halfway from the background (median) to the string (the brightest voxels)
        threshold = 0.5 * (float(np.median(values)) + float(values.max()))
    bright = filled & (data > threshold)
    idx = np.argwhere(bright)
    if len(idx) < 2 * min_voxels_per_slab:
        raise ValueError(f"only {len(idx)} voxels above the threshold {threshold:g}")
    P = volume.index_to_mm(idx)
    w = data[bright].astype(float)
    c = np.average(P, axis=0, weights=w)
    _, _, vt = np.linalg.svd((P - c) * np.sqrt(w)[:, None], full_matrices=False)
    axis = vt[0]
    s = (P - c) @ axis
    step = float(np.max(volume.spacing_mm))
    bins = np.floor((s - s.min()) / step).astype(int)
    order = np.argsort(bins, kind="stable")
    b_sorted = bins[order]
    starts = np.flatnonzero(np.r_[True, b_sorted[1:] != b_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    centre = []
    for a, b in zip(starts, ends, strict=True):
        if b - a >= min_voxels_per_slab:
            sel = order[a:b]
            centre.append(np.average(P[sel], axis=0, weights=w[sel]))
    if len(centre) < 3:
        raise ValueError(f"the string is found in only {len(centre)} slabs (need 3)")
    C = np.array(centre)
    p0, d, dist = fit_line(C)
    proj = (C - p0) @ d
    return {
        "rms_mm": float(np.sqrt(np.mean(dist**2))),
        "max_mm": float(dist.max()),
        "n_points": len(C),
        "point_mm": p0.tolist(),
        "direction": d.tolist(),
        "length_mm": float(proj.max() - proj.min()),
        "threshold": float(threshold),
        "centreline_mm": C.tolist(),
    }
