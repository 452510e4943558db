"""Volume reconstruction benchmark: pasting speed (820x616 frames) and memory on long streamed sweeps.

Figures, measured side by side in one run (the machine is shared: the load average is reported with them):

- ``paste``: frames/s of usrobot's kernels (numba, PLUS-exact arithmetic) for NEAREST_NEIGHBOR and LINEAR,
  MEAN and MAXIMUM, on 820x616 frames of 0.08 mm pixels into 0.5 mm voxels (a tilted sweep), next to a plain
  numpy ``bincount`` nearest-neighbour MEAN prototype (float mean, not PLUS-exact) on the same frames;
- ``stream``: a 10,000-frame synthetic sweep (frames made on the fly, back and forth over 40 mm) through the
  streaming :class:`~usrobot.reconstruction.reconstruct.Reconstructor` in a subprocess: RSS after warm-up,
  at frame 1,000 and at the end, and the peak (``VmHWM``);
- ``file``: a sweep written as a compressed ``.igs.mha`` and reconstructed with ``reconstruct_sequence`` in a
  subprocess (read, decompressed and pasted one frame at a time): peak RSS against the file size.

    python benchmarks/bench_reconstruct.py [--quick] [--json PATH]

``run(quick=False) -> dict`` is the entry point for ``usrobot bench``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

ROWS, COLS = 616, 820
PIXEL_MM = 0.08
VOXEL_MM = 0.5
TARGET_NN_FPS = 60.0
TARGET_LINEAR_FPS = 15.0


def frame_bank(n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """B-mode-like 820x616 frames: speckle with depth attenuation and a few bright reflectors."""
    rng = np.random.default_rng(seed)
    rows = np.arange(ROWS)[:, None]
    out = []
    for _ in range(n):
        speck = rng.rayleigh(30.0, (ROWS, COLS)) * np.exp(-rows / 500.0)
        for _ in range(6):
            r, c = rng.integers(50, ROWS - 50), rng.integers(50, COLS - 50)
            speck[r - 3 : r + 3, c - 20 : c + 20] += 150
        out.append(np.clip(speck, 0, 255).astype(np.uint8))
    return out


def sweep_pose(k: int, n_period: int = 400, length_mm: float = 40.0) -> np.ndarray:
    """Reference_T_Image of frame k: back and forth along z over ``length_mm``, tilting +-5 deg."""
    phase = (k % n_period) / n_period
    z = length_mm * (1 - abs(2 * phase - 1))
    a = np.deg2rad(5.0) * np.sin(2 * np.pi * k / 157.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R @ np.diag([PIXEL_MM, PIXEL_MM, PIXEL_MM])
    T[:3, 3] = [0.0, 0.0, z]
    return T


def _bincount_prototype(frames: list[np.ndarray], poses: list[np.ndarray], origin: np.ndarray,
                        dims: tuple[int, int, int]) -> tuple[float, np.ndarray]:
    """The plain-numpy reference: voxel of every pixel, then np.bincount sums and counts (float mean)."""
    nx, ny, nz = dims
    yy, xx = np.mgrid[0:ROWS, 0:COLS]
    P = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size), np.ones(xx.size)])
    sums = np.zeros(nx * ny * nz)
    counts = np.zeros(nx * ny * nz)
    t0 = time.perf_counter()
    for k, T in enumerate(poses):
        q = np.rint((T @ P)[:3] / VOXEL_MM - (origin / VOXEL_MM)[:, None]).astype(np.int64)
        ok = np.all((q >= 0) & (q < np.array(dims)[:, None]), axis=0)
        flat = (q[2, ok] * ny + q[1, ok]) * nx + q[0, ok]
        sums += np.bincount(flat, frames[k % len(frames)].ravel()[ok], minlength=sums.size)
        counts += np.bincount(flat, minlength=counts.size)
    dt = time.perf_counter() - t0
    return len(poses) / dt, np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)


def bench_paste(n_frames: int) -> dict[str, Any]:
    """Frames/s of each mode on the same frames and poses (paste time only, after a warm-up frame)."""
    from usrobot.reconstruction.options import ReconstructionOptions
    from usrobot.reconstruction.reconstruct import Reconstructor, output_grid

    frames = frame_bank()
    poses = [sweep_pose(k) for k in range(n_frames)]
    out: dict[str, Any] = {"frames": n_frames, "frame_px": [COLS, ROWS], "pixel_mm": PIXEL_MM, "voxel_mm": VOXEL_MM}
    for interp, key in (("NEAREST_NEIGHBOR", "nn"), ("LINEAR", "linear")):
        for comp in ("MEAN", "MAXIMUM"):
            opts = ReconstructionOptions(OutputSpacing=(VOXEL_MM,) * 3, Interpolation=interp, CompoundingMode=comp)
            origin, extent = output_grid(poses, (ROWS, COLS), opts)
            rec = Reconstructor(opts, (ROWS, COLS), origin, extent)
            rec.add(frames[0], poses[0])  # compile / load the kernel
            rec.paste_s = 0.0
            t0 = time.perf_counter()
            for k, T in enumerate(poses):
                rec.add(frames[k % len(frames)], T)
            wall = time.perf_counter() - t0
            out[f"{key}_{comp.lower()}_fps"] = round(n_frames / rec.paste_s, 1)
            out[f"{key}_{comp.lower()}_wall_fps"] = round(n_frames / wall, 1)
            out["volume_dims"] = list(rec.data.shape[::-1])
    nz, ny, nx = out["volume_dims"][::-1]
    proto_fps, _ = _bincount_prototype(frames, poses[: max(10, n_frames // 4)], origin, (nx, ny, nz))
    out["numpy_bincount_nn_mean_fps"] = round(proto_fps, 1)
    out["nn_mean_speedup_vs_bincount"] = round(out["nn_mean_fps"] / proto_fps, 2)
    out["targets"] = {"nn_fps": TARGET_NN_FPS, "linear_fps": TARGET_LINEAR_FPS}
    out["meets_targets"] = bool(out["nn_mean_fps"] >= TARGET_NN_FPS and out["linear_mean_fps"] >= TARGET_LINEAR_FPS)
    return out


_STREAM_CHILD = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, {here!r})
    import bench_reconstruct as B
    from usrobot.reconstruction.options import ReconstructionOptions
    from usrobot.reconstruction.reconstruct import Reconstructor, output_grid

    def rss():
        out = {{}}
        for line in open("/proc/self/status"):
            if line.startswith(("VmRSS", "VmHWM")):
                out[line.split(":")[0]] = int(line.split()[1]) / 1024
        return out

    n = {n}
    frames = B.frame_bank()
    opts = ReconstructionOptions(OutputSpacing=(B.VOXEL_MM,) * 3)
    origin, extent = output_grid((B.sweep_pose(k) for k in range(min(n, 400))), (B.ROWS, B.COLS), opts)
    rec = Reconstructor(opts, (B.ROWS, B.COLS), origin, extent)
    rec.add(frames[0], B.sweep_pose(0))
    marks = {{"after_warmup": rss()["VmRSS"]}}
    t0 = time.perf_counter()
    for k in range(n):
        frame = frames[k % 4].copy()  # a new frame each time, as a grabber or a reader delivers it
        frame[k % B.ROWS, :] = k % 251
        rec.add(frame, B.sweep_pose(k))
        if k + 1 in (1000, n // 2, n):
            marks[f"at_{{k + 1}}"] = rss()["VmRSS"]
    dt = time.perf_counter() - t0
    vol = rec.result()
    end = rss()
    print(json.dumps({{"frames": n, "seconds": round(dt, 2), "fps": round(n / dt, 1), "rss_mb": marks,
                      "peak_rss_mb": round(end["VmHWM"], 1), "volume_mb": round((vol.data.nbytes +
                      vol.accumulation.nbytes) / 2**20, 1), "frame_mb": round(B.ROWS * B.COLS / 2**20, 2),
                      "overflows": vol.accumulation_overflows}}))
""")

_FILE_CHILD = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {here!r})
    from usrobot.formats.sequence import open_sequence
    from usrobot.reconstruction.options import ReconstructionOptions
    from usrobot.reconstruction.reconstruct import reconstruct_sequence
    import bench_reconstruct as B

    def hwm():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024

    import numpy as np
    from usrobot.reconstruction.reconstruct import Reconstructor
    warm = Reconstructor(ReconstructionOptions(OutputSpacing=(1, 1, 1)), (2, 2), np.zeros(3), (0, 1, 0, 1, 0, 1))
    warm.add(np.zeros((2, 2), np.uint8), np.eye(4))  # load the compiled kernels before measuring
    seq = open_sequence({path!r})
    before = hwm()
    vol = reconstruct_sequence(seq, ReconstructionOptions(OutputSpacing=(B.VOXEL_MM,) * 3))
    print(json.dumps({{"frames": vol.frames_pasted, "peak_rss_mb_before": round(before, 1),
                      "peak_rss_mb": round(hwm(), 1), "seconds": round(vol.stats["total_s"], 2),
                      "volume_mb": round((vol.data.nbytes + vol.accumulation.nbytes) / 2**20, 1)}}))
""")


def _child(code: str) -> dict[str, Any]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=3600)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark child failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def bench_stream(n_frames: int) -> dict[str, Any]:
    """The long synthetic sweep through the streaming reconstructor, in a subprocess (its own RSS)."""
    out = _child(_STREAM_CHILD.format(here=str(Path(__file__).resolve().parent), n=n_frames))
    marks = out["rss_mb"]
    out["growth_mb_from_1000"] = round(marks[f"at_{n_frames}"] - marks.get("at_1000", marks["after_warmup"]), 1)
    return out


def bench_file(n_frames: int) -> dict[str, Any]:
    """A compressed .igs.mha of n frames, reconstructed from disk in a subprocess."""
    from usrobot.formats.sequence import SequenceWriter

    frames = frame_bank()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sweep.igs.mha"
        with SequenceWriter(path) as w:
            for k in range(n_frames):
                w.write(frames[k % 4], timestamp_s=k / 25, transforms={"ImageToReference": sweep_pose(k)})
        out = _child(_FILE_CHILD.format(here=str(Path(__file__).resolve().parent), path=str(path)))
        out["file_mb"] = round(path.stat().st_size / 2**20, 1)
        out["pixels_mb"] = round(n_frames * ROWS * COLS / 2**20, 1)
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Every figure of this benchmark (``quick``: a smoke run of a few frames, seconds instead of minutes; its
    rates are not figures to quote)."""
    import numba

    load_before = os.getloadavg()
    t0 = time.perf_counter()
    res: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                    "numba": numba.__version__, "load_average_before": [round(x, 2) for x in load_before]},
        "paste": bench_paste(10 if quick else 200),
        "stream": bench_stream(300 if quick else 10_000),
        "file": bench_file(20 if quick else 1000),
    }
    res["machine"]["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    res["seconds"] = round(time.perf_counter() - t0, 1)
    return res


def table(r: dict[str, Any]) -> str:
    """The printed lines of ``run()``'s figures (``usrobot bench`` prints them in its report)."""
    return _table(r)


def _table(r: dict[str, Any]) -> str:
    p, s, f, m = r["paste"], r["stream"], r["file"], r["machine"]
    lines = [
        f"volume reconstruction, {p['frame_px'][0]}x{p['frame_px'][1]} frames, {p['pixel_mm']} mm pixels -> "
        f"{p['voxel_mm']} mm voxels {p['volume_dims']} (load average {m['load_average_before'][0]} -> "
        f"{m['load_average_after'][0]} on {m['cpus']} CPUs)",
        f"  NEAREST_NEIGHBOR MEAN {p['nn_mean_fps']} frames/s, MAXIMUM {p['nn_maximum_fps']} (target "
        f"{TARGET_NN_FPS:g}); numpy bincount prototype {p['numpy_bincount_nn_mean_fps']} "
        f"({p['nn_mean_speedup_vs_bincount']}x)",
        f"  LINEAR MEAN {p['linear_mean_fps']} frames/s, MAXIMUM {p['linear_maximum_fps']} (target "
        f"{TARGET_LINEAR_FPS:g})",
        f"  stream {s['frames']} frames: {s['fps']} frames/s, RSS {s['rss_mb']} MB, peak {s['peak_rss_mb']} MB, "
        f"growth after {'frame 1000' if s['frames'] >= 1000 else 'warm-up'} {s['growth_mb_from_1000']} MB (volume "
        f"{s['volume_mb']} MB)",
        f"  file {f['frames']} frames ({f['file_mb']} MB compressed, {f['pixels_mb']} MB of pixels): peak RSS "
        f"{f['peak_rss_mb']} MB (before reading {f['peak_rss_mb_before']} MB), {f['seconds']} s",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (seconds)")
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    res = run(quick=args.quick)
    print(_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
