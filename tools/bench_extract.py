"""Benchmark the cross-wire extractor per 576x768 frame against the bare OpenCV floor, in the same run.

The floor is threshold + binary closing + ``cv2.connectedComponentsWithStats`` on the full frame; the
extractor is timed on full frames (ROI off) and as the servo runs it (ROI on): chained by points (what the
servo loop passes today) and by results (what it must pass for the fused-section templates), next to the
extractor of another git revision (``--ref``, default main: the before figures) on the same frames. The
timings of every frame are interleaved so that machine load hits all variants alike. ``--style bmode``
renders the calibrated B-mode sections instead of disks (about 40 % of the frames have fused sections).

    .venv/bin/python tools/bench_extract.py --frames 1000 [--style bmode] [--ref main] [--repeat 3] --json bench.json
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from usrobot.sim.render import Renderer, RenderParams
from usrobot.vision import PointExtractor, PointsResult, VisionParams


def make_frames(n: int, seed: int, style: str = "disk") -> list[np.ndarray]:
    """Frames of two sections drifting across the image, approaching, fusing and separating again."""
    renderer = Renderer(params=RenderParams(seed=seed, style=style))
    frames = []
    for k in range(n):
        mid = np.array([288.0 + 80.0 * np.sin(k / 97.0), 384.0 + 150.0 * np.sin(k / 61.0)])
        d = 12.0 * (1.0 + np.cos(k / 23.0))  # 0 .. 24 px
        a = 0.4 + 0.3 * np.sin(k / 41.0)
        u = np.array([np.sin(a), np.cos(a)])
        frames.append(renderer.render(np.stack([mid - 0.5 * d * u, mid + 0.5 * d * u])))
    return frames


def stats_ms(ns: list[int]) -> dict[str, float]:
    """Median, p99 and max of a list of durations in nanoseconds, in milliseconds."""
    a = np.asarray(ns, float) / 1e6
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def main(argv: list[str] | None = None) -> int:
    """Time floor and extractor variants on the same frames and print the table and ratios."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000, help="number of frames (default 1000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads before timing (default: as is)")
    ap.add_argument("--json", dest="json_path", default=None, help="write the numbers to this JSON file")
    ap.add_argument("--style", choices=["disk", "bmode"], default="disk", help="section look (default disk)")
    ap.add_argument("--ref", default="main", help="git revision of the before extractor ('' to skip)")
    ap.add_argument(
        "--repeat", type=int, default=1, help="passes over the frames; each frame keeps its quickest (loaded machine)"
    )
    args = ap.parse_args(argv)
    if args.frames < 10:
        ap.error("--frames must be >= 10")

    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    frames = make_frames(args.frames, args.seed, args.style)
    params = VisionParams()
    full = PointExtractor(params.model_copy(update={"roi_margin_px": 0}))
    tracked = PointExtractor(params)
    by_points = PointExtractor(params)
    shape = frames[0].shape
    bin_img, closed = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
    labels = np.empty(shape, np.int32)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (params.close_kernel_px, params.close_kernel_px))
    state: dict[str, PointsResult | None] = {"full": None, "roi": None, "points": None}

    def floor(img: np.ndarray, cc: Callable[..., tuple]) -> None:
        cv2.threshold(img, 60, 1, cv2.THRESH_BINARY, dst=bin_img)
        cv2.morphologyEx(bin_img, cv2.MORPH_CLOSE, kernel, dst=closed)
        cc(closed, labels=labels, connectivity=8, ltype=cv2.CV_32S)

    variants: dict[str, Callable[[np.ndarray], object]] = {
        "floor (threshold+close+connectedComponentsWithStats)": lambda img: floor(
            img, cv2.connectedComponentsWithStats
        ),
        "floor, labels only (connectedComponents)": lambda img: floor(img, cv2.connectedComponents),
        "extractor, full frame": lambda img: state.__setitem__("full", full(img, state["full"])),
        "extractor, ROI, chained by points (main's servo loop)": lambda img: state.__setitem__(
            "points", by_points(img, None if state["points"] is None else state["points"].points_px)
        ),
        "extractor, ROI, chained by results (templates; the servo task)": lambda img: state.__setitem__(
            "roi", tracked(img, state["roi"])
        ),
    }
    if args.ref:
        variants.update(_reference_variants(args.ref, state))
    times: dict[str, list[int]] = {name: [] for name in variants}
    for img in frames[:20]:  # warm-up (caches, lazy OpenCV init)
        for fn in variants.values():
            fn(img)
    for key in state:
        state[key] = None
    gc.disable()
    try:
        for rep in range(args.repeat):
            for key in state:
                state[key] = None
            for k, img in enumerate(frames):
                for name, fn in variants.items():
                    t0 = time.perf_counter_ns()
                    fn(img)
                    dt = time.perf_counter_ns() - t0
                    if rep == 0:
                        times[name].append(dt)
                    else:  # the same frame of the same chain: keep its quickest pass (load spikes out)
                        times[name][k] = min(times[name][k], dt)
    finally:
        gc.enable()

    results = {name: stats_ms(ns) for name, ns in times.items()}
    floor_name = next(iter(results))
    fused = _fused_share(frames, params)
    print(f"{args.frames} {args.style} frames {shape[0]}x{shape[1]} ({fused:.0%} fused), OpenCV {cv2.__version__}, "
          f"{cv2.getNumThreads()} threads, quickest of {args.repeat} pass(es) per frame")
    print(f"{'variant':55s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s} {'x floor (med)':>14s}")
    for name, r in results.items():
        ratio = r["median_ms"] / results[floor_name]["median_ms"]
        r["ratio_to_floor_median"] = ratio
        r["ratio_to_floor_p99"] = r["p99_ms"] / results[floor_name]["p99_ms"]
        print(f"{name:55s} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} {r['max_ms']:8.3f} {ratio:14.2f}")
    if args.json_path:
        meta = {
            "frames": args.frames,
            "style": args.style,
            "repeat": args.repeat,
            "ref": args.ref,
            "shape": list(shape),
            "opencv": cv2.__version__,
            "python": platform.python_version(),
        }
        with open(args.json_path, "w") as fh:
            json.dump({"meta": meta, "results": results}, fh, indent=2)
        print(f"wrote {args.json_path}")
    return 0


def _reference_variants(ref: str, state: dict) -> dict[str, Callable[[np.ndarray], object]]:
    """The extractor of git revision ``ref`` (``reference_vision.py``), full frame and chained by points."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_vision import load

    old = load(ref)
    old_params = old.VisionParams()
    old_full = old.PointExtractor(old_params.model_copy(update={"roi_margin_px": 0}))
    old_tracked = old.PointExtractor(old_params)
    state.update(ref_full=None, ref_points=None)
    return {
        f"{ref}: extractor, full frame": lambda img: state.__setitem__("ref_full", old_full(img, state["ref_full"])),
        f"{ref}: extractor, ROI, chained by points (the loop)": lambda img: state.__setitem__(
            "ref_points", old_tracked(img, None if state["ref_points"] is None else state["ref_points"].points_px)
        ),
    }


def _fused_share(frames: list[np.ndarray], params: VisionParams) -> float:
    """Share of the frames the chained extractor finds fused."""
    ex, res, n = PointExtractor(params), None, 0
    for img in frames:
        res = ex(img, res)
        n += res.fused
    return n / len(frames)


if __name__ == "__main__":
    sys.exit(main())
