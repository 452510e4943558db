"""``usrobot bench``: the performance figures of the project, measured side by side in one run.

A developer tool: it lives in the checkout, not in the installed package; ``usrobot bench`` (from a checkout),
``python -m benchmarks.bench`` and ``python tools/bench.py`` run it.

- latency of the whole servo iteration (extract + estimate + control law + command, ``ServoResult.compute_ms``)
  on 576x768 synthetic frames, against the bare OpenCV floor timed on the same frames in the same run;
- servo convergence (simulated seconds) for the constant and adaptive gains, rough and true parameters;
- the default campaign of ``configs/sim.yaml``: robot (simulated) time, wall time, peak RSS (a subprocess);
- the point-phantom solver for 20, 200 and 2000 samples;
- RSS growth over a long servo soak (90,000 frames: one hour of 25 fps video in simulated time);
- volume reconstruction (``benchmarks/bench_reconstruct.py``'s ``run()``): pasting frames/s, streamed RSS;
- the servo iteration with the live monitor off / on with headless Chromium on the page / on with a Python client,
  and monitor off with a process taking a third of a core (the control: CPU contention alone)
  (``benchmarks/bench_monitor.py``; Chromium where it is installed; ``--quick``: one round, the Python client).

- on request only (``--only worlds``): the worlds benchmark (``benchmarks/worlds.py``), the default campaign in
  ``--count`` simulated labs it has never seen, ``--jobs`` at a time; its JSON and markdown in ``--worlds-out``.
  ``--only latency_cal``: ``usrobot latency`` against the world's scanner latency over L 0.03-0.4 s, jitter 0-10 ms
  and two seeds (``benchmarks/bench_latency_cal.py``; ``--quick``: two cases).
  ``--only latency_campaign``: the default campaign at scanner latency ``--latencies`` (0, 0.15, 0.30 s), the offset
  measured by the campaign (``--offset-known``: given), one ``usrobot run`` process each
  (``benchmarks/bench_latency_campaign.py``; runs in ``--latency-out``/campaign).
  ``--only latency_sweep``: ``usrobot sweep`` at 10 mm/s on a world 0.2 s late, the string's straightness with the
  offset ``usrobot latency`` measured, without it, and on time (``benchmarks/bench_latency_sweep.py``).
  ``--only worlds --latency-max-s S``: late labs, scanner latency U(0, S) s each, the offset measured by each.
  ``--only igtl``: the ``igtl`` source's CPU per 820x616 frame at 25 Hz from a sender process over loopback
  (``benchmarks/bench_igtl.py``; 10 s, ``--quick`` 2 s).

    usrobot bench [--quick] [--json PATH] [--frames N] [--soak-frames N] [--monitor-rounds N] [--only SECTION ...]
    usrobot bench --only worlds [--count N] [--jobs J] [--seed S] [--worlds-out DIR] [--latency-max-s S]
    usrobot bench --only latency_campaign [--latencies L ...] [--offset-known] [--latency-out DIR]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import scipy
from scipy.spatial.transform import Rotation

from usrobot import geometry as geo
from usrobot.calibration import solve_point_phantom
from usrobot.campaign import plan_poses, run_campaign
from usrobot.config import RunConfig, load_config, parse_config, read_yaml
from usrobot.interfaces import Frame, ImageSource, ImageSourceError, Robot, TwistFrame
from usrobot.outcome import EXIT_CODES
from usrobot.runtime import DriverWrap, open_devices
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask
from usrobot.servo.telemetry import Telemetry, read_csv
from usrobot.spatial import PAPER_ROUGH, SpatialCalibration
from usrobot.vision.params import VisionParams
from usrobot.wrappers import RobotWrapper, SourceWrapper

#: the checkout this file is in, and its configs/
CHECKOUT = Path(__file__).resolve().parents[1]
CONFIGS = CHECKOUT / "configs"
#: Fixed level of the floor's threshold: about the extractor's own (auto) level on these frames (55-57).
FLOOR_LEVEL = 60
#: Frame periods the headroom is given for (s).
PERIODS = {"25fps": 1 / 25, "60fps": 1 / 60}
#: Performance targets (2-core machine).
TARGET_P99_MS = 2.0
TARGET_P99_RATIO = 1.5
TARGET_CONVERGE_S = 5.0
TARGET_CAMPAIGN_S = 120.0
TARGET_REALTIME_FACTOR = 20.0
TARGET_SOLVER_2000_S = 1.0
SOLVER_CENTER = np.array([240.0, 320.0])
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


# ---------------------------------------------------------------------------------------------------------
# helpers


def stats_ms(ms: np.ndarray) -> dict[str, float]:
    """Median, p99 and max of durations in milliseconds."""
    a = np.asarray(ms, dtype=float)
    if a.size == 0:
        return {"median_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def rss_mb() -> float:
    """Resident set size of this process now (MB, from /proc/self/statm; NaN where there is no /proc)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * _PAGE / 2**20
    except OSError:
        return math.nan


def loadavg() -> str:
    """``/proc/loadavg`` (1, 5, 15 min load averages), or "" where there is none."""
    try:
        with open("/proc/loadavg") as fh:
            return " ".join(fh.read().split()[:3])
    except OSError:
        return ""


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), model)
    except OSError:
        pass
    return {
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu_model": model,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "platform": platform.platform(),
    }


def load(path: Path, edit: Callable[[dict[str, Any]], None] | None = None) -> RunConfig:
    """Read a YAML config, let ``edit`` change the mapping, then validate it as ``usrobot`` would."""
    data = read_yaml(path)
    if edit is not None:
        edit(data)
    return parse_config(data, str(path))


def _servo_block(data: dict[str, Any]) -> dict[str, Any]:
    servo = data.get("servo")
    if servo is None:
        servo = data["servo"] = {}
    return servo


class OpenCvFloor:
    """The bare OpenCV work of one frame: fixed threshold, binary closing, ``connectedComponentsWithStats``
    (or, ``stats=False``, ``connectedComponents``: labels only), on the full frame into preallocated buffers."""

    def __init__(self, shape: tuple[int, int], vision: VisionParams, stats: bool = True) -> None:
        k = max(vision.close_kernel_px, 1)
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        self.connectivity = vision.connectivity
        self.components = cv2.connectedComponentsWithStats if stats else cv2.connectedComponents
        self.bin = np.empty(shape, np.uint8)
        self.closed = np.empty(shape, np.uint8)
        self.labels = np.empty(shape, np.int32)

    def __call__(self, image: np.ndarray) -> None:
        cv2.threshold(image, FLOOR_LEVEL, 1, cv2.THRESH_BINARY, dst=self.bin)
        cv2.morphologyEx(self.bin, cv2.MORPH_CLOSE, self.kernel, dst=self.closed)
        self.components(self.closed, labels=self.labels, connectivity=self.connectivity, ltype=cv2.CV_32S)


class InstrumentedSource(SourceWrapper):
    """An image source as the servo loop sees it, plus: OpenCV floors timed (wall and CPU) on every frame
    handed out, RSS samples at given frame counts, and an end (``ImageSourceError``) after ``max_frames``.

    With ``InstrumentedRobot`` it also gives the CPU time of each iteration, frame handed out -> command sent
    (``cpu_ms``): the code's own cost, apart from the time other processes take on a loaded machine.
    """

    def __init__(
        self,
        inner: ImageSource,
        floors: dict[str, OpenCvFloor] | None = None,
        max_frames: int | None = None,
        rss_at: tuple[int, ...] = (),
    ) -> None:
        super().__init__(inner)
        self._floors = floors or {}
        self.max_frames = max_frames
        self._rss_at = set(rss_at)
        self.frames = 0
        self.floor_ms: dict[str, list[float]] = {name: [] for name in self._floors}
        self.floor_cpu_ms: dict[str, list[float]] = {name: [] for name in self._floors}
        self.cpu_ms: list[float] = []
        self._cpu_mark: float | None = None
        self.rss_mb: dict[int, float] = {}

    def grab(self, timeout_s: float = 1.0) -> Frame:
        """The inner source's next frame (the floors' time is spent here, outside the loop's timing)."""
        if self.max_frames is not None and self.frames >= self.max_frames:
            raise ImageSourceError(f"benchmark: {self.frames} frames done")
        frame = self.inner.grab(timeout_s)
        self.frames += 1
        for name, floor in self._floors.items():
            c0, t0 = time.process_time(), time.perf_counter()
            floor(frame.image)
            self.floor_ms[name].append((time.perf_counter() - t0) * 1e3)
            self.floor_cpu_ms[name].append((time.process_time() - c0) * 1e3)
        if self.frames in self._rss_at:
            self.rss_mb[self.frames] = rss_mb()
        self._cpu_mark = time.process_time()
        return frame

    def command_sent(self) -> None:
        """Called by ``InstrumentedRobot``: close the CPU timing of the iteration of the last frame."""
        if self._cpu_mark is not None:
            self.cpu_ms.append((time.process_time() - self._cpu_mark) * 1e3)
            self._cpu_mark = None


class InstrumentedRobot(RobotWrapper):
    """The robot driver as the guard sees it; tells ``source`` when a command has gone out."""

    def __init__(self, inner: Robot, source: InstrumentedSource) -> None:
        super().__init__(inner)
        self._source = source

    def send_velocity(self, twist: np.ndarray, frame: TwistFrame = "ee") -> None:
        """Forward the command, then mark the end of the iteration's CPU timing."""
        super().send_velocity(twist, frame)
        self._source.command_sent()


def instrumented(source_kw: dict[str, Any], robot_too: bool = False) -> tuple[DriverWrap, dict[str, Any]]:
    """An ``open_devices`` wrap putting an ``InstrumentedSource`` (and ``InstrumentedRobot``) under the guard;
    the dict gets the source as ``"source"`` once the devices are open."""
    made: dict[str, Any] = {}

    def wrap(robot: Robot, source: ImageSource, switch: Any) -> tuple[Any, Any, Any]:
        src = made["source"] = InstrumentedSource(source, **source_kw)
        return (InstrumentedRobot(robot, src) if robot_too else robot), src, switch

    return wrap, made


# ---------------------------------------------------------------------------------------------------------
# sections


def bench_latency(cfg_path: Path, n_frames: int, hold_frames: int = 100, episode_s: float = 20.0) -> dict[str, Any]:
    """Servo iterations timed by the loop itself, and the OpenCV floor on the same frames.

    Episodes start from the sim's start pose and servo to the campaign's planned poses in turn (sections
    approaching, fusing, held fused at the target for ``hold_frames``), until ``n_frames`` are timed.
    """
    cfg = load(cfg_path)
    servo = cfg.servo.model_copy(update={"timeout_s": min(cfg.servo.timeout_s, episode_s)})
    poses = plan_poses(cfg.campaign.pose_list())
    size = cfg.probe.image_size_px
    shape = (size.rows, size.cols)
    floors = {"floor": OpenCvFloor(shape, cfg.vision), "floor_labels_only": OpenCvFloor(shape, cfg.vision, False)}
    compute: list[np.ndarray] = []
    cpu: list[float] = []
    floor_ms: dict[str, list[float]] = {name: [] for name in floors}
    floor_cpu: dict[str, list[float]] = {name: [] for name in floors}
    fused: list[np.ndarray] = []
    outcomes: dict[str, int] = {}
    done = k = 0
    wall0 = time.perf_counter()
    while done < n_frames and k < 10 * len(poses):
        pose = poses[k % len(poses)]
        k += 1
        tel = Telemetry()
        wrap, made = instrumented(
            {"floors": floors, "max_frames": n_frames - done + servo.max_lost_frames + 1}, robot_too=True
        )
        with open_devices(cfg, wrap=wrap) as dev:
            src = made["source"]
            task = ServoTask.from_config(
                cfg,
                dev,
                servo=servo,
                target_px=pose.target_px,
                theta_u_deg=pose.theta_u_deg,
                hold_frames=hold_frames,
                telemetry=tel,
            )
            res = task.run()
        tel.close()
        cm = res.compute_ms[: n_frames - done]
        compute.append(cm)
        cpu.extend(src.cpu_ms[: cm.size])
        for name in floors:
            floor_ms[name].extend(src.floor_ms[name])
            floor_cpu[name].extend(src.floor_cpu_ms[name])
        timed = np.isfinite(tel.column("compute_ms"))
        fused.append(tel.column("fused")[timed][: cm.size])
        done += cm.size
        outcomes[res.reason] = outcomes.get(res.reason, 0) + 1
    loop = np.concatenate(compute) if compute else np.empty(0)
    lo, fl = stats_ms(loop), stats_ms(np.asarray(floor_ms["floor"]))
    return {
        "frames": int(loop.size),
        "floor_frames": len(floor_ms["floor"]),
        "image_px": [size.rows, size.cols],
        "episodes": k,
        "episode_outcomes": outcomes,
        "fused_share": float(np.mean(np.concatenate(fused))) if fused and loop.size else math.nan,
        "loop": lo,
        "floor": fl,
        "ratio_p99": lo["p99_ms"] / fl["p99_ms"],
        "ratio_median": lo["median_ms"] / fl["median_ms"],
        "headroom": {name: 1e3 * period / lo["p99_ms"] for name, period in PERIODS.items()},
        "cpu": {
            "loop": stats_ms(np.asarray(cpu)),
            "floor": stats_ms(np.asarray(floor_cpu["floor"])),
            "floor_labels_only": stats_ms(np.asarray(floor_cpu["floor_labels_only"])),
        },
        "floor_labels_only": stats_ms(np.asarray(floor_ms["floor_labels_only"])),
        "wall_s": time.perf_counter() - wall0,
    }


def bench_convergence(paths: dict[str, Path], timeout_s: float | None = None) -> list[dict[str, Any]]:
    """Simulated seconds from the paper's start pose to converged, per gain law and parameter set."""
    rows = []
    for params, path in paths.items():
        for kind in ("constant", "adaptive"):

            def edit(data: dict[str, Any], kind: str = kind) -> None:
                servo = _servo_block(data)
                servo["gain"] = {**(servo.get("gain") or {}), "kind": kind}
                if timeout_s is not None:
                    servo["timeout_s"] = timeout_s

            cfg = load(path, edit)
            with open_devices(cfg) as dev:
                task = ServoTask.from_config(cfg, dev)
                t0 = time.perf_counter()
                res: ServoResult = task.run()
                wall = time.perf_counter() - t0
            rows.append(
                {
                    "gain": kind,
                    "parameters": params,
                    "converged": res.converged,
                    "reason": res.reason,
                    "time_to_converge_s": res.time_to_converge_s,
                    "iterations": res.iterations,
                    "final_error_px": res.final_error_px,
                    "path_ratio": res.path_ratio,
                    "wall_s": wall,
                }
            )
    return rows


class CollectorPauses:
    """Every pause of the cyclic garbage collector (it stops all Python threads: drivers' cycles, watchdogs)."""

    def __init__(self) -> None:
        self.pauses: list[tuple[int, float]] = []  # (generation, s)
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses.append((info["generation"], time.perf_counter() - self._t0))

    def summary(self) -> dict[str, Any]:
        young = [s for g, s in self.pauses if g < 2]
        full = [s for g, s in self.pauses if g == 2]
        return {"gc_full_collections": len(full), "gc_full_max_ms": max(full, default=0.0) * 1e3,
                "gc_young_collections": len(young), "gc_young_max_ms": max(young, default=0.0) * 1e3}  # fmt: skip


def campaign_child(cfg_path: str, out_dir: str, result_path: str) -> int:
    """Subprocess body of ``bench_campaign``: run the campaign, write wall time, own peak RSS and the collector's
    pauses (all of the campaign but its config load runs with the devices open) as JSON."""
    rss0 = rss_mb()
    cfg = load_config(cfg_path)
    pauses = CollectorPauses()
    gc.callbacks.append(pauses)
    t0 = time.perf_counter()
    code = EXIT_CODES[run_campaign(cfg, Path(out_dir), progress=False).outcome]
    wall = time.perf_counter() - t0
    gc.callbacks.remove(pauses)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    info = {"exit_code": code, "wall_s": wall, "rss_after_imports_mb": rss0, "peak_rss_mb": peak, **pauses.summary()}
    Path(result_path).write_text(json.dumps(info) + "\n")
    return code


def _journal(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def bench_campaign(cfg_path: Path, tmp: Path, timeout_s: float = 3600.0) -> dict[str, Any]:
    """The config's campaign in a subprocess: robot time, wall time, their ratio, peak RSS; failures as such."""
    out, res_path = tmp / "campaign", tmp / "campaign_child.json"
    code = (
        f"import sys\nsys.path.insert(0, {str(CHECKOUT)!r})\nfrom benchmarks.bench import campaign_child\n"
        "sys.exit(campaign_child(sys.argv[1], sys.argv[2], sys.argv[3]))"
    )
    cmd = [sys.executable, "-c", code, str(cfg_path), str(out), str(res_path)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return {"status": f"did not finish within {timeout_s:g} s", "completed": False}
    process_wall = time.perf_counter() - t0
    child = json.loads(res_path.read_text()) if res_path.exists() else {}
    samples, failures = _journal(out / "samples.jsonl"), _journal(out / "failures.jsonl")
    samples += _journal(out / "holdout.jsonl")  # the validation poses are poses too
    summary_path = out / "campaign_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    stderr_tail = [ln for ln in proc.stderr.splitlines() if ln.strip()][-3:]
    last_t = max((float(r.get("t_s", 0.0)) for r in samples + failures), default=math.nan)
    sim_s = summary.get("campaign_simulated_time_s", last_t)
    wall_s = summary.get("campaign_wall_time_s", child.get("wall_s", process_wall))
    converge = [r["time_to_converge_s"] for r in samples if r.get("time_to_converge_s") is not None]
    rises = [_error_rise_px(f) for f in sorted((out / "poses").glob("*_telemetry.csv"))]
    rises = [r for r in rises if r is not None]
    return {
        "status": "completed" if proc.returncode == 0 and summary else f"failed (exit {proc.returncode})",
        "completed": proc.returncode == 0 and bool(summary),
        "exit_code": proc.returncode,
        "poses_converged": len(samples),
        "poses_failed": len(failures),
        "failure_reasons": sorted({str(f.get("reason")) for f in failures}),
        "simulated_s": sim_s,
        "wall_s": wall_s,
        "process_wall_s": process_wall,
        "faster_than_real_time": sim_s / wall_s if wall_s else math.nan,
        "pose_converge_s_median": statistics.median(converge) if converge else None,
        "pose_converge_s_max": max(converge) if converge else None,
        "poses_over_target_s": sum(1 for t in converge if t > TARGET_CONVERGE_S),
        "pose_error_rise_px_median": statistics.median(rises) if rises else None,
        "pose_error_rise_px_max": max(rises) if rises else None,
        "error_vs_truth": summary.get("error_vs_truth"),
        "crossing_check": summary.get("crossing_check"),
        "trusted": (summary.get("calibration") or {}).get("trusted"),
        "peak_rss_mb": child.get("peak_rss_mb", resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024),
        "rss_after_imports_mb": child.get("rss_after_imports_mb"),
        **{k: v for k, v in child.items() if k.startswith("gc_")},
        "stderr_tail": stderr_tail if proc.returncode else [],
    }


def _error_rise_px(telemetry_csv: Path) -> float | None:
    """Overshoot of one pose: how far (px) the visual error ever rose above its lowest value so far."""
    err = read_csv(telemetry_csv)["err_max_px"]
    err = err[np.isfinite(err)]  # frames without both sections
    if not err.size:
        return None
    return float(np.max(err - np.minimum.accumulate(err)))


def solver_data(rng: np.random.Generator, n: int) -> tuple[SpatialCalibration, np.ndarray, np.ndarray]:
    """(truth, noisy base_T_ee, noisy pixels) for n random poses seeing one fixed point (tools/bench_solver.py):
    random true calibration, tilts up to 30 deg, 0.5 px pixel noise, 0.1 mm pose noise."""
    cal = SpatialCalibration(
        sx_m_per_px=rng.uniform(8e-5, 2e-4),
        sy_m_per_px=rng.uniform(8e-5, 2e-4),
        translation_m=tuple(rng.uniform(-0.2, 0.2, 3)),
        euler_xyz_deg=tuple(Rotation.random(random_state=rng).as_euler("XYZ", degrees=True)),
    )
    point = np.array([0.6, 0.0, 0.2])
    rv = Rotation.random(n, random_state=rng).as_rotvec()
    rv *= (np.deg2rad(rng.uniform(0, 30, n)) / np.linalg.norm(rv, axis=1))[:, None]
    R = (Rotation.random(random_state=rng) * Rotation.from_rotvec(rv)).as_matrix()
    pixels = np.column_stack([rng.uniform(0, 480, n), rng.uniform(0, 640, n)])
    xy = cal.pixels_to_probe(pixels, SOLVER_CENTER)
    base_T_probe = np.zeros((n, 4, 4))
    base_T_probe[:, :3, :3] = R
    base_T_probe[:, :3, 3] = point - np.einsum("nij,nj->ni", R, np.column_stack([xy, np.zeros(n)]))
    base_T_probe[:, 3, 3] = 1.0
    base_T_ee = base_T_probe @ geo.inv(cal.ee_T_probe())
    base_T_ee[:, :3, 3] += rng.normal(0, 1e-4, (n, 3))
    return cal, base_T_ee, pixels + rng.normal(0, 0.5, pixels.shape)


def bench_solver(sizes: tuple[int, ...], repeats: int, seed: int = 0) -> list[dict[str, Any]]:
    """Wall time of ``solve_point_phantom`` per sample count (median and min of ``repeats``) and fit quality."""
    rows = []
    for n in sizes:
        cal, T, px = solver_data(np.random.default_rng(seed + n), n)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = solve_point_phantom(T, px, SOLVER_CENTER, PAPER_ROUGH)
            times.append(time.perf_counter() - t0)
        err = np.subtract(result.calibration.translation_m, cal.translation_m)
        dR = Rotation.from_matrix(result.ee_T_probe[:3, :3].T @ cal.ee_T_probe()[:3, :3]).magnitude()
        rows.append(
            {
                "n_samples": n,
                "median_s": statistics.median(times),
                "min_s": min(times),
                "nfev": result.nfev,
                "rms_residual_mm": result.rms_residual_m * 1e3,
                "translation_error_mm": float(np.max(np.abs(err))) * 1e3,
                "rotation_error_deg": float(np.rad2deg(dR)),
                "condition_number": result.condition_number,
            }
        )
    return rows


def bench_soak(cfg_path: Path, n_frames: int, tmp: Path) -> dict[str, Any]:
    """A servo task that never converges (the robot held by a tiny velocity limit) for ``n_frames`` frames,
    telemetry streamed to a file; RSS sampled at 1/9, 1/2 and all of the frames (10k, 45k, 90k for 90k), and
    where the task ended if it ended early (the growth is then given up to there).

    The sim robot's ``command_log`` (a test aid of the simulator, not part of the servo) is bounded here.
    """

    def edit(data: dict[str, Any]) -> None:
        if isinstance(data.get("robot"), dict) and data["robot"].get("driver") == "sim":
            data["robot"]["command_log_len"] = 1000
        data.setdefault("safety", {}).update(max_linear_m_s=1e-9, max_angular_deg_s=1e-7)

    cfg = load(cfg_path, edit)
    marks = tuple(sorted({max(n_frames // 9, 1), max(n_frames // 2, 1), n_frames}))
    servo = cfg.servo.model_copy(update={"timeout_s": 2.0 * n_frames + 60.0})  # beyond any frame period
    tel = Telemetry(tmp / "soak_telemetry.csv")
    t0 = time.perf_counter()
    wrap, made = instrumented({"max_frames": n_frames, "rss_at": marks})
    try:
        with open_devices(cfg, wrap=wrap) as dev:
            src = made["source"]
            res = ServoTask.from_config(cfg, dev, servo=servo, telemetry=tel).run()
            sim_s = dev.clock.now()
    finally:
        tel.close()
    src.rss_mb.setdefault(src.frames, rss_mb())
    first, last = src.rss_mb.get(marks[0], math.nan), src.rss_mb[max(src.rss_mb)]
    return {
        "completed": src.frames >= n_frames and res.reason == "image_source",
        "frames_asked": n_frames,
        "frames": src.frames,
        "iterations": res.iterations,
        "simulated_s": sim_s,
        "wall_s": time.perf_counter() - t0,
        "end": f"{res.reason}: {res.message}",
        "rss_mb": {str(k): v for k, v in sorted(src.rss_mb.items())},
        "growth_mb": last - first,
        "growth_from_frame": marks[0],
        "growth_to_frame": max(src.rss_mb),
        "loop": stats_ms(res.compute_ms),
    }


# ---------------------------------------------------------------------------------------------------------
# report


def _f(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _row(label: str, st: dict[str, float]) -> str:
    return f"{label:57s} {st['median_ms']:9.3f} {st['p99_ms']:8.3f} {st['max_ms']:8.2f}"


def _verdict(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def report(res: dict[str, Any]) -> str:
    """The printed table of every figure, with the issue's targets."""
    m = res["machine"]
    lines = [
        f"usrobot bench{' --quick' if res['quick'] else ''}: {m['nproc']} CPU(s) {m['cpu_model']}, "
        f"Python {m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']} ({m['opencv_threads']} threads), "
        f"load {res['load_start']} -> {res['load_end']}",
    ]
    lat = res.get("latency")
    if lat:
        lo, fl, bare = lat["loop"], lat["floor"], lat["floor_labels_only"]
        lines += [
            "",
            f"per-frame latency, {lat['frames']} frames {lat['image_px'][0]}x{lat['image_px'][1]} "
            f"({lat['episodes']} episodes, {100 * lat['fused_share']:.0f}% fused)".ljust(57)
            + "  median ms   p99 ms   max ms",
            _row("  servo iteration (extract+estimate+law+command)", lo),
            _row("  OpenCV floor (threshold+close+CCwithStats, full frame)", fl),
            _row("  OpenCV floor, labels only (connectedComponents)", bare),
            _row("  CPU time: servo iteration", lat["cpu"]["loop"]),
            _row("  CPU time: OpenCV floor", lat["cpu"]["floor"]),
            _row("  CPU time: OpenCV floor, labels only", lat["cpu"]["floor_labels_only"]),
            f"  ratio to the floor: median {lat['ratio_median']:.2f}, p99 {lat['ratio_p99']:.2f} "
            f"(target <= {TARGET_P99_RATIO}: {_verdict(lat['ratio_p99'] <= TARGET_P99_RATIO)}); to the labels-only "
            f"floor: median {lo['median_ms'] / bare['median_ms']:.2f}, p99 {lo['p99_ms'] / bare['p99_ms']:.2f}",
            f"  p99 {lo['p99_ms']:.3f} ms (target <= {TARGET_P99_MS} ms: {_verdict(lo['p99_ms'] <= TARGET_P99_MS)}); "
            f"headroom frame period / p99: {lat['headroom']['25fps']:.1f}x at 25 fps, "
            f"{lat['headroom']['60fps']:.1f}x at 60 fps",
        ]
    conv = res.get("convergence")
    if conv:
        lines += ["", "servo convergence from the start pose   simulated s  frames  final px  path ratio  wall s"]
        for r in conv:
            t = _f(r["time_to_converge_s"], ".2f") if r["converged"] else r["reason"]
            lines.append(
                f"  {r['gain']:8s} gain, {r['parameters']:5s} parameters   {t:>11s} {r['iterations']:7d} "
                f"{_f(r['final_error_px'], '9.2f')} {_f(r['path_ratio'], '11.2f')} {r['wall_s']:7.2f}"
            )
    camp = res.get("campaign")
    if camp:
        lines += ["", f"campaign ({res['config']}): {camp['status']}"]
        if "simulated_s" in camp:
            lines += [
                f"  poses converged {camp['poses_converged']}, failed {camp['poses_failed']} "
                f"{camp['failure_reasons'] or ''}; per pose median {_f(camp['pose_converge_s_median'], '.1f')} s, "
                f"max {_f(camp['pose_converge_s_max'], '.1f')} s robot time (target each <= {TARGET_CONVERGE_S:g} s: "
                f"{_verdict(camp['poses_over_target_s'] == 0 and camp['poses_failed'] == 0)}, "
                f"{camp['poses_over_target_s']} over)",
                f"  crossing check per pose (in the robot time below): "
                f"{_f((camp.get('crossing_check') or {}).get('robot_time_s_per_pose'), '.2f')} s; calibration "
                f"trusted: {camp.get('trusted')}",
                f"  overshoot: visual error rise above its running minimum, per pose median "
                f"{_f(camp['pose_error_rise_px_median'], '.1f')} px, "
                f"max {_f(camp['pose_error_rise_px_max'], '.1f')} px",
                f"  robot time {_f(camp['simulated_s'], '.1f')} s (target <= {TARGET_CAMPAIGN_S:g} s: "
                f"{_verdict(camp['simulated_s'] <= TARGET_CAMPAIGN_S)}), wall {_f(camp['wall_s'], '.1f')} s, "
                f"{_f(camp['faster_than_real_time'], '.1f')}x faster than real time (target >= "
                f"{TARGET_REALTIME_FACTOR:g}x: {_verdict(camp['faster_than_real_time'] >= TARGET_REALTIME_FACTOR)})",
                f"  peak RSS {_f(camp['peak_rss_mb'], '.0f')} MB "
                f"(after imports {_f(camp['rss_after_imports_mb'], '.0f')} MB)",
            ]
            if "gc_full_collections" in camp:
                lines.append(
                    f"  garbage collector pauses (every thread stopped): {camp['gc_full_collections']} full, longest "
                    f"{camp['gc_full_max_ms']:.0f} ms; {camp['gc_young_collections']} young, longest "
                    f"{camp['gc_young_max_ms']:.1f} ms"
                )
            lines += [f"  stderr: {ln}" for ln in camp["stderr_tail"]]
    sol = res.get("solver")
    if sol:
        lines += ["", "solver solve_point_phantom      median ms    min ms  nfev  translation error mm"]
        for r in sol:
            lines.append(
                f"  {r['n_samples']:6d} samples {r['median_s'] * 1e3:19.1f} {r['min_s'] * 1e3:9.1f} {r['nfev']:5d} "
                f"{r['translation_error_mm']:21.3f}"
            )
        big = [r for r in sol if r["n_samples"] >= 2000]
        if big:
            lines.append(f"  2000 samples < {TARGET_SOLVER_2000_S:g} s: {_verdict(big[0]['median_s'] < 1.0)}")
    soak = res.get("soak")
    if soak:
        marks = ", ".join(f"{k}: {v:.1f}" for k, v in soak["rss_mb"].items())
        lines += [
            "",
            f"servo soak {soak['frames']} frames ({soak['simulated_s']:.0f} s simulated, {soak['wall_s']:.0f} s wall), "
            f"ended by {soak['end']}",
            f"  RSS MB at frame {marks}; growth from frame {soak['growth_from_frame']} to "
            f"{soak['growth_to_frame']}: {soak['growth_mb']:+.1f} MB"
            + ("" if soak["completed"] else f" (ENDED EARLY: {soak['frames']} of {soak['frames_asked']} frames)"),
            f"  iteration median {soak['loop']['median_ms']:.3f} ms, p99 {soak['loop']['p99_ms']:.3f} ms, "
            f"max {soak['loop']['max_ms']:.1f} ms",
        ]
    rec = res.get("reconstruct")
    if rec:
        from benchmarks import bench_reconstruct

        lines += ["", bench_reconstruct.table(rec)]
    if res.get("monitor"):
        from benchmarks.bench_monitor import report as monitor_report

        lines += ["", monitor_report(res["monitor"])]
    lines += _on_request_lines(res)
    return "\n".join(lines)


def _on_request_lines(res: dict[str, Any]) -> list[str]:
    """The report's lines of the sections run only when named (``ON_REQUEST``)."""
    lines: list[str] = []
    if res.get("worlds"):
        lines += _worlds_lines(res["worlds"])
    if res.get("latency_cal"):
        from benchmarks import bench_latency_cal

        lines += ["", "temporal calibration (usrobot latency) against the world's scanner latency:",
                  bench_latency_cal.report(res["latency_cal"])]
    if res.get("latency_campaign"):
        from benchmarks import bench_latency_campaign

        lines += ["", "default campaign through a late scanner (issue 27 a):",
                  bench_latency_campaign.report(res["latency_campaign"])]
    if res.get("latency_sweep"):
        from benchmarks import bench_latency_sweep

        lines += ["", "usrobot sweep through a late scanner (issue 27 b):",
                  bench_latency_sweep.report(res["latency_sweep"])]
    if res.get("igtl"):
        from benchmarks import bench_igtl

        lines += ["", "OpenIGTLink in (issue 31):", bench_igtl.report(res["igtl"])]
    return lines


SECTIONS = ("latency", "convergence", "campaign", "solver", "soak", "reconstruct", "monitor")
#: sections run only when named in ``--only`` (minutes to tens of minutes)
ON_REQUEST = ("worlds", "latency_cal", "latency_campaign", "latency_sweep", "igtl")


def bench_worlds(count: int, jobs: int, seed: int, out: Path, latency_max_s: float | None = None) -> dict[str, Any]:
    """The worlds benchmark (``benchmarks/worlds.py``): its summary, the named labs, where its files are."""
    from benchmarks.worlds import LabVariant, run_worlds

    result = run_worlds(count, seed, jobs, out, variant=LabVariant(latency_max_s=latency_max_s))
    keys = ("seed", "count", "jobs", "style", "latency_max_s", "wall_s", "load_average", "summary", "named")
    return {k: result[k] for k in keys} | {
        "out": str(out)
    }


def _worlds_lines(w: dict[str, Any]) -> list[str]:
    s = w["summary"]
    t, both = s["tally"], s["by_start_view"]["both_in_view"]
    worst = s["worst_error_accurate"]
    z = s["z_accurate"]
    lines = [
        "",
        f"worlds ({w['count']} labs, seed {w['seed']}, {w['jobs']} processes, {w['wall_s']:.0f} s wall, load "
        f"{w['load_average']}): accurate {t['accurate']}, refused {t['refused']}, crashed {t['crashed']}, "
        f"silently wrong {t['silently_wrong']} (target 0: {_verdict(t['silently_wrong'] == 0)})",
        f"  both sections in view at the start: {both['accurate']}/{both['labs']} accurate (target >= 98 %: "
        f"{_verdict(both['labs'] > 0 and both['accurate'] >= 0.98 * both['labs'])}); exit 0 on a solve that "
        f"warned: {len(s['exit0_with_solver_warnings'])}",
        f"  worst error of the accurate labs: {_f(worst['translation_mm'])} mm, {_f(worst['rotation_deg'])} deg, "
        f"Sx {_f(worst['sx_percent'])} %, Sy {_f(worst['sy_percent'])} %; error / sigma |mean| max "
        f"{_f(max(abs(v['mean']) for v in z.values()), '.2f')}, RMS max {_f(max(v['rms'] for v in z.values()), '.2f')}"
        f" (point 6: {_verdict(s['point6_met'])})",
    ]
    lat = s.get("latency")
    if lat:
        from benchmarks.worlds import latency_source

        lines.append(f"  late labs ({latency_source(w)}): {lat['labs']}, offset measured in {lat['offset_measured']}, "
                     f"worst |offset + L| {_f(lat['worst_offset_error_ms'], '.2f')} ms")
    lines += [f"  named lab {k}: {r['outcome']}, exit {r['exit_code']}: {r['message'] or 'ok'}"
              for k, r in w["named"].items()]  # fmt: skip
    return [*lines, f"  per-lab table: {w['out']}/worlds.md"]


def run_sections(args: argparse.Namespace, frames: int, soak_frames: int, res: dict[str, Any]) -> None:
    """Run the sections named in ``args.only`` into ``res``."""
    with tempfile.TemporaryDirectory(prefix="usrobot-bench-") as tmp_dir:
        tmp = Path(tmp_dir)
        if "latency" in args.only:
            res["latency"] = bench_latency(args.config, frames)
        if "convergence" in args.only:
            paths = {"rough": args.config, "true": args.true_config}
            res["convergence"] = bench_convergence(paths, timeout_s=1.0 if args.quick else None)
        if "campaign" in args.only:
            res["campaign"] = {"status": "skipped (--quick)"} if args.quick else bench_campaign(args.config, tmp)
        if "solver" in args.only:
            res["solver"] = bench_solver((20, 200, 2000), repeats=1 if args.quick else 7)
        if "soak" in args.only:
            res["soak"] = bench_soak(args.config, soak_frames, tmp)
        if "reconstruct" in args.only:
            from benchmarks import bench_reconstruct

            res["reconstruct"] = bench_reconstruct.run(quick=args.quick)
        if "monitor" in args.only:
            from benchmarks.bench_monitor import ClientOptions, bench_monitor

            block = min(frames, 100) if args.quick else 400
            rounds = args.monitor_rounds or (1 if args.quick else 10)
            clients = ClientOptions(browser=False) if args.quick else ClientOptions(burn=0.35)  # burn: the control
            res["monitor"] = bench_monitor(args.config, block, rounds, clients=clients)
        if "worlds" in args.only:
            res["worlds"] = bench_worlds(args.count, args.jobs, args.seed, args.worlds_out, args.latency_max_s)
        if "latency_cal" in args.only:
            from benchmarks import bench_latency_cal

            res["latency_cal"] = bench_latency_cal.run(quick=args.quick)
        if "latency_campaign" in args.only:
            from benchmarks import bench_latency_campaign

            res["latency_campaign"] = bench_latency_campaign.run(
                tuple(args.latencies), args.offset_known, args.latency_out / "campaign"
            )
        if "latency_sweep" in args.only:
            from benchmarks import bench_latency_sweep

            res["latency_sweep"] = bench_latency_sweep.run(args.latency_out / "sweep")
        if "igtl" in args.only:
            from benchmarks import bench_igtl

            res["igtl"] = bench_igtl.run(2.0 if args.quick else 10.0)


def main(argv: list[str]) -> int:
    """Run the benchmark sections, print the table, write JSON if asked."""
    ap = argparse.ArgumentParser(prog="usrobot bench", description=__doc__.split("\n\n", 1)[0])
    ap.add_argument("--quick", action="store_true", help="small sizes for a smoke test; campaign skipped")
    ap.add_argument("--json", dest="json_path", type=Path, metavar="PATH", help="write every figure to this JSON file")
    ap.add_argument(
        "--frames", type=int, metavar="N", help="servo iterations timed for the latency (default 5000, quick 300)"
    )
    ap.add_argument(
        "--soak-frames", type=int, metavar="N", help="frames of the memory soak (default 90000, quick 2000)"
    )
    ap.add_argument(
        "--config", type=Path, metavar="YAML", default=CONFIGS / "sim.yaml", help="sim config (rough parameters)"
    )
    ap.add_argument(
        "--true-config",
        type=Path,
        metavar="YAML",
        default=CONFIGS / "sim_true.yaml",
        help="sim config, true parameters",
    )
    ap.add_argument("--only", nargs="+", choices=SECTIONS + ON_REQUEST, default=list(SECTIONS),
                    help="run only these sections (worlds, latency_*: only when named)")  # fmt: skip
    ap.add_argument(
        "--monitor-rounds", type=int, metavar="N", help="rounds of the monitor section, one block of 400 frames per "
        "mode each (default 10; quick: 1 round of 100 frames, Python client only)",
    )  # fmt: skip
    ap.add_argument("--count", type=int, default=50, help="worlds: number of simulated labs (default 50)")
    ap.add_argument("--jobs", type=int, default=2, help="worlds: labs run at a time (default 2)")
    ap.add_argument("--seed", type=int, default=1, help="worlds: seed of the lab distribution (default 1)")
    ap.add_argument("--worlds-out", type=Path, default=Path("out/worlds"), help="worlds: output folder")
    ap.add_argument("--latency-max-s", type=float, metavar="S",
                    help="worlds: late labs, scanner latency U(0, S) s each, the offset measured by the campaign")
    ap.add_argument("--latencies", type=float, nargs="+", default=[0.0, 0.15, 0.30], metavar="L",
                    help="latency_campaign: scanner latencies (s; default 0 0.15 0.3)")
    ap.add_argument("--offset-known", action="store_true",
                    help="latency_campaign: give the offset (-L) instead of the campaign measuring it")
    ap.add_argument("--latency-out", type=Path, default=Path("out/latency"),
                    help="latency_campaign, latency_sweep: runs' folder (campaign/, sweep/ in it)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.count < 1 or args.jobs < 1:
        ap.error("--count and --jobs must be >= 1")
    frames = args.frames or (300 if args.quick else 5000)
    soak_frames = args.soak_frames or (2000 if args.quick else 90000)
    if frames < 10 or soak_frames < 10:
        ap.error("--frames and --soak-frames must be >= 10")
    if args.monitor_rounds is not None and args.monitor_rounds < 1:
        ap.error("--monitor-rounds must be >= 1")
    if args.latency_max_s is not None and not 0.0 < args.latency_max_s <= 1.0:
        ap.error("--latency-max-s must be in (0, 1] s")
    if any(not 0.0 <= L <= 1.0 for L in args.latencies):
        ap.error("--latencies must be in [0, 1] s")
    for p in (args.config, args.true_config):
        if not p.is_file():
            ap.error(f"config not found: {p} (pass --config / --true-config)")

    res: dict[str, Any] = {"machine": machine(), "quick": args.quick, "config": str(args.config)}
    res["load_start"] = loadavg()
    run_sections(args, frames, soak_frames, res)
    res["load_end"] = loadavg()
    print(report(res))
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(res, indent=2, default=float) + "\n")
        print(f"wrote {args.json_path}")
    w = res.get("worlds")
    if w and (w["summary"]["tally"]["silently_wrong"] or w["summary"]["tally"]["crashed"]):
        return 1  # a lab ended wrong with exit 0, or crashed
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
