"""The servo iteration with and without the live monitor, side by side in one run.

One monitor process stays up for the whole run, with two stalled connections (the stream and ``/frame.jpg``,
never read). Blocks of servo episodes on the same planned poses take turns, round after round (the order
rotated each round), so the machine's load falls on every mode alike:

- ``off``: the loop's observer does nothing (the monitor process idles, no client is on the page);
- ``browser``: ``LiveMonitor`` is the observer and headless Chromium shows the page (loaded at the block's
  start; ``about:blank`` in the other blocks);
- ``python``: ``LiveMonitor`` and a Python client in its own process (``page_client.py``) doing what the page
  does (reads the stream, long-polls ``/frame.jpg?after=N``) with no rendering: the monitor's own cost apart
  from the browser's.

An iteration is the loop's own ``compute_ms`` (extract + estimate + law + command) plus the observer call that
follows it; its CPU time (this process's, grab -> command sent, plus the observer call) is given beside the
wall time, since on a shared machine the wall time also counts what other processes take. The target is: p99
with the monitor and a browser <= 1.10 x p99 without.

    python benchmarks/bench_monitor.py [--rounds N] [--frames-per-block N] [--no-browser] [--paced]
        [--browser-nice N] [--browser-cpus LIST] [--json PATH]

``bench_monitor(...) -> dict`` is the entry point for ``usrobot bench --only monitor``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

if not __package__:  # run as a script (or loaded from its file): the checkout, for benchmarks.bench
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench import CONFIGS, instrumented, load, loadavg, machine, stats_ms
from usrobot.campaign import plan_poses
from usrobot.campaign.plan import PlannedPose
from usrobot.config import RunConfig, ServoConfig
from usrobot.monitor import shm
from usrobot.monitor.live import LiveMonitor
from usrobot.monitor.observers import Tee, WallClockPacer
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.runtime import open_devices
from usrobot.servo.task import ServoTask
from usrobot.servo.telemetry import Telemetry

TARGET_P99_RATIO = 1.10
#: Chromium flags that work on a closed network (no background connections, no sandbox as root, no GPU)
CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-dev-shm-usage", "--window-size=1400,1000",
)  # fmt: skip


def find_chromium() -> tuple[str, str] | str:
    """(chromium, chromedriver) paths, or why they cannot be used."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install '.[test]')"
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        return "Chromium or ChromeDriver not found (Debian: apt-get install -y chromium chromium-driver)"
    return browser, driver


def chromium_driver(user_data_dir: str):
    """A headless Chromium driven by Selenium through Debian's chromedriver, logging the console."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    found = find_chromium()
    if isinstance(found, str):
        raise RuntimeError(found)
    browser, driver = found
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(driver), options=opts)


class TimedObserver(Observer):
    """Times each ``frame`` call of ``inner`` (the cost the loop pays after its command), frames with
    sections only (the loop times those alone, so the two line up)."""

    def __init__(self, inner: Observer) -> None:
        self.inner = inner
        self.hook_ms: list[float] = []
        self.hook_cpu_ms: list[float] = []

    def task_started(self, info: Mapping[str, Any]) -> None:
        self.inner.task_started(info)

    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        c0, t0 = time.process_time(), time.perf_counter()
        self.inner.frame(image, row, features)
        if features.get("state") != "lost":
            self.hook_ms.append((time.perf_counter() - t0) * 1e3)
            self.hook_cpu_ms.append((time.process_time() - c0) * 1e3)

    def task_ended(self, info: Mapping[str, Any]) -> None:
        self.inner.task_ended(info)


class PythonClient:
    """``page_client.py`` in its own process (as a real client is): what the page does, without rendering."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("page_client.py")), url],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.proc.kill()
            raise RuntimeError(f"page client: {line.strip() or 'exited'}")

    def stop(self) -> dict[str, int]:
        """End the client; what it received."""
        out, _ = self.proc.communicate(timeout=30)
        return json.loads(out.strip().splitlines()[-1])


def stalled_client(url: str) -> list[socket.socket]:
    """Connections that ask for the stream and a frame and then never read (small receive buffers)."""
    host, port = url.split("//")[1].rstrip("/").rsplit(":", 1)
    socks = []
    for path in ("/events", "/frame.jpg"):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect((host.strip("[]"), int(port)))
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        socks.append(s)
    return socks


@dataclass
class Episodes:
    """Servo episodes on the planned poses in turn, each in a fresh simulated world, the task built by
    ``ServoTask.from_config`` as the commands build it; ``pacer`` (if any) sleeps after the timed observer call."""

    cfg: RunConfig
    servo: ServoConfig
    poses: list[PlannedPose]
    hold_frames: int
    pacer: Observer | None = None
    k: int = 0  #: the next pose

    def block(self, frames: int, observer: Observer, d: dict[str, list]) -> None:
        """Episodes until ``frames`` iterations are timed; appends to ``d``'s lists."""
        done = 0
        while done < frames:
            pose = self.poses[self.k % len(self.poses)]
            self.k += 1
            timed = TimedObserver(observer)
            wrap, made = instrumented({}, robot_too=True)
            with open_devices(self.cfg, wrap=wrap) as dev:
                task = ServoTask.from_config(
                    self.cfg, dev, servo=self.servo, target_px=pose.target_px, theta_u_deg=pose.theta_u_deg,
                    hold_frames=self.hold_frames, telemetry=Telemetry(),
                    observer=timed if self.pacer is None else Tee(timed, self.pacer),
                )  # fmt: skip
                res = task.run()
            src = made["source"]
            n = min(res.compute_ms.size, len(timed.hook_ms), len(src.cpu_ms), frames - done)
            d["compute"].extend(res.compute_ms[:n].tolist())
            d["hook"].extend(timed.hook_ms[:n])
            d["cpu"].extend(src.cpu_ms[:n])
            d["hook_cpu"].extend(timed.hook_cpu_ms[:n])
            done += n


def _cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of processes (and their threads) so far."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(p.name))
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo.extend(children.get(q, []))
    return out


def _tune(pids: list[int], nice: int | None, cpus: frozenset[int] | None) -> None:
    """Renice and / or pin every thread of ``pids`` (Linux applies both per thread; new threads inherit)."""
    for pid in pids:
        try:
            tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
        except OSError:
            continue
        for tid in tids:
            try:
                if nice is not None:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
                if cpus is not None:
                    os.sched_setaffinity(tid, cpus)
            except OSError:  # the thread ended meanwhile
                pass


#: a process busy ``fraction`` of each 100 ms (one core at most): the control mode's stand-in for a browser's CPU
BURNER = """
import sys, time
busy = 0.1 * float(sys.argv[1])
while True:
    end = time.perf_counter() + busy
    while time.perf_counter() < end:
        pass
    time.sleep(0.1 - busy)
"""


@dataclass(frozen=True)
class ClientOptions:
    """Who is on the page: headless Chromium (if installed and ``browser``), reniced / pinned if asked, and the
    Python client. ``burn``: also a control mode, monitor off and a process burning that fraction of a core (the
    browser's share) with nothing of the monitor: what that much CPU contention alone does to the loop."""

    browser: bool = True
    nice: int | None = None
    cpus: frozenset[int] | None = None
    burn: float | None = None


class _Clients:
    """The page's clients of the run, one at a time: headless Chromium (when there is one), the Python client,
    the control mode's burner."""

    def __init__(self, url: str, opts: ClientOptions, tmp: str) -> None:
        self.url, self.opts = url, opts
        found = find_chromium() if opts.browser else "not asked for"
        self.why_no_browser = found if isinstance(found, str) else ""
        self.driver = chromium_driver(tmp) if not isinstance(found, str) else None
        self.python: PythonClient | None = None
        self.burner: subprocess.Popen | None = None
        self.console: list[str] = []
        if self.driver is not None:
            self.driver.get("about:blank")

    @property
    def modes(self) -> tuple[str, ...]:
        on = ("browser", "python") if self.driver is not None else ("python",)
        return ("off", *on, *(("burn",) if self.opts.burn else ()))

    def open(self, mode: str) -> None:
        if mode == "browser":
            self.driver.get(self.url)
            if self.opts.nice is not None or self.opts.cpus is not None:
                _tune(self.pids(mode), self.opts.nice, self.opts.cpus)
        elif mode == "python":
            self.python = PythonClient(self.url)
        elif mode == "burn":
            self.burner = subprocess.Popen([sys.executable, "-c", BURNER, repr(self.opts.burn)])

    def pids(self, mode: str) -> list[int]:
        """The client's processes (for their CPU time)."""
        if mode == "browser" and self.driver is not None:
            return _tree(self.driver.service.process.pid)
        proc = self.python.proc if mode == "python" and self.python else self.burner if mode == "burn" else None
        return [proc.pid] if proc is not None else []

    def close(self, mode: str) -> int:
        """Take the client off the page; the images it showed since ``open``."""
        if mode == "browser":
            shown = int(self.driver.execute_script("return window.monitorStats ? window.monitorStats.images : 0"))
            self.console += [e.get("message", "") for e in self.driver.get_log("browser") if e.get("level") == "SEVERE"]
            self.driver.get("about:blank")
            return shown
        if mode == "python" and self.python is not None:
            client, self.python = self.python, None
            return client.stop()["images"]
        if mode == "burn" and self.burner is not None:
            self._end_burner()
        return 0

    def _end_burner(self) -> None:
        burner, self.burner = self.burner, None
        if burner is not None:
            burner.kill()
            burner.wait()

    def quit(self) -> None:
        if self.python is not None:
            self.python.stop()
        self._end_burner()
        if self.driver is not None:
            self.driver.quit()


def bench_monitor(
    cfg_path: Path = CONFIGS / "sim.yaml",
    frames_per_block: int = 400,
    rounds: int = 10,
    paced: bool = False,
    hold_frames: int = 100,
    clients: ClientOptions = ClientOptions(),
) -> dict[str, Any]:
    """Iteration figures per mode (off / browser / python [/ burn], a block each per round), the page's update
    rate, the CPU the monitor process and the clients took."""
    cfg = load(cfg_path)
    servo = cfg.servo.model_copy(update={"timeout_s": min(cfg.servo.timeout_s, 20.0)})
    episodes = Episodes(cfg, servo, plan_poses(cfg.campaign.pose_list()), hold_frames,
                        WallClockPacer(1.0) if paced else None)  # fmt: skip
    tmp = tempfile.mkdtemp(prefix="bench-monitor-")
    load0 = loadavg()
    mon = LiveMonitor("127.0.0.1", 0, None, title="bench_monitor")
    url = mon.start()
    stalled: list[socket.socket] = []
    opts, clients = clients, None
    wall0 = time.perf_counter()
    try:
        stalled = stalled_client(url)
        clients = _Clients(url, opts, tmp)
        modes = clients.modes
        per = {m: {"compute": [], "hook": [], "cpu": [], "hook_cpu": [], "block_p99_ms": [], "block_load": []}
               for m in modes}  # fmt: skip
        use = {m: {"images": 0, "s": 0.0, "monitor_s": 0.0, "client_s": 0.0} for m in modes}
        monitor_pid = mon._proc.pid
        scratch: dict[str, list] = {"compute": [], "hook": [], "cpu": [], "hook_cpu": []}
        episodes.block(min(frames_per_block, 100), NULL_OBSERVER, scratch)  # warm-up (caches, first allocations)
        for r in range(rounds):
            for mode in modes[r % len(modes) :] + modes[: r % len(modes)]:
                d, u = per[mode], use[mode]
                clients.open(mode)
                pids = clients.pids(mode)
                c_mon, c_cli, t0 = _cpu_s([monitor_pid]), _cpu_s(pids), time.perf_counter()
                n0 = len(d["compute"])
                episodes.block(frames_per_block, NULL_OBSERVER if mode in ("off", "burn") else mon, d)
                u["s"] += time.perf_counter() - t0
                u["monitor_s"] += _cpu_s([monitor_pid]) - c_mon
                u["client_s"] += _cpu_s(pids) - c_cli
                u["images"] += clients.close(mode)
                d["block_p99_ms"].append(float(np.percentile(np.add(d["compute"][n0:], d["hook"][n0:]), 99)))
                d["block_load"].append(float(loadavg().split()[0] or "nan"))
        offered, copied = int(mon._block.header[shm.H_OFFERED]), int(mon._block.header[shm.H_COPIED])
        console = clients.console
        client_info = {
            "browser": "headless Chromium" if clients.driver else f"none ({clients.why_no_browser})",
            "browser_nice": opts.nice, "browser_cpus": sorted(opts.cpus) if opts.cpus else None,
            "burn_fraction": opts.burn,
        }  # fmt: skip
    finally:
        for sock in stalled:
            sock.close()
        if clients is not None:
            clients.quit()
        mon.close()
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict[str, Any] = {
        "machine": machine(), "load_start": load0, "load_end": loadavg(), "frames_per_block": frames_per_block,
        "rounds": rounds, "paced": paced, "modes": list(modes), "clients": client_info,
        "stalled_connections": len(stalled),
    }  # fmt: skip
    for mode, d in per.items():
        c, h = np.asarray(d["compute"]), np.asarray(d["hook"])
        cc, hc = np.asarray(d["cpu"]), np.asarray(d["hook_cpu"])
        u = use[mode]
        out[mode] = {
            "frames": int(c.size), "compute": stats_ms(c), "hook": stats_ms(h), "iteration": stats_ms(c + h),
            "iteration_cpu": stats_ms(cc + hc), "compute_cpu": stats_ms(cc), "block_p99_ms": d["block_p99_ms"],
            "block_load_1min": d["block_load"],
            "page_images_per_s": u["images"] / u["s"] if mode in ("browser", "python") and u["s"] else None,
            "monitor_process_cpu_percent": 100 * u["monitor_s"] / u["s"] if u["s"] else math.nan,
            "client_cpu_percent": 100 * u["client_s"] / u["s"] if mode != "off" and u["s"] else None,
        }  # fmt: skip
    off = out["off"]
    out["ratios"] = {}
    for mode in modes[1:]:
        on = out[mode]
        pairs = np.array(on["block_p99_ms"]) / np.array(off["block_p99_ms"])
        out["ratios"][mode] = {
            "p99": on["iteration"]["p99_ms"] / off["iteration"]["p99_ms"],
            "p99_compute": on["compute"]["p99_ms"] / off["compute"]["p99_ms"],
            "p99_cpu": on["iteration_cpu"]["p99_ms"] / off["iteration_cpu"]["p99_ms"],
            "p99_compute_cpu": on["compute_cpu"]["p99_ms"] / off["compute_cpu"]["p99_ms"],
            "median": on["iteration"]["median_ms"] / off["iteration"]["median_ms"],
            "round_p99": {"median": float(np.median(pairs)), "min": float(pairs.min()), "max": float(pairs.max())},
        }
    out["frames_offered"], out["frames_handed_over"] = offered, copied
    out["console_errors"] = console
    out["target_p99_ratio"] = TARGET_P99_RATIO
    out["target_mode"] = modes[1]
    out["ok"] = out["ratios"][modes[1]]["p99"] <= TARGET_P99_RATIO and not console
    out["wall_s"] = time.perf_counter() - wall0
    return out


def report(r: dict[str, Any]) -> str:
    """The printed table: per mode, the iteration (wall and CPU time), the loop's compute, the observer call."""

    def row(name: str, st: dict[str, float]) -> str:
        return f"  {name:40s} {st['median_ms']:8.3f} {st['p99_ms']:8.3f} {st['max_ms']:8.2f}"

    c = r["clients"]
    tuned = ", ".join(f"{k.split('_')[1]} {c[k]}" for k in ("browser_nice", "browser_cpus") if c[k] is not None)
    burn = f"; control mode burn: a process busy {c['burn_fraction']:.2f} of a core" if c["burn_fraction"] else ""
    lines = [
        f"monitor benchmark: {r['rounds']} rounds of {len(r['modes'])} blocks ({' / '.join(r['modes'])}) of "
        f"{r['frames_per_block']} frames, {'paced to 25 fps' if r['paced'] else 'simulated clock, unpaced'}; "
        f"browser: {c['browser']}{f' ({tuned})' if tuned else ''}{burn}; {r['stalled_connections']} stalled "
        f"connections; load average {r['load_start']} -> {r['load_end']}",
        f"  {'':40s} {'median':>8s} {'p99':>8s} {'max':>8s}  (ms)",
    ]
    for mode in r["modes"]:
        m = r[mode]
        lines += [row(f"{mode}: iteration", m["iteration"]), row(f"{mode}: iteration CPU time", m["iteration_cpu"]),
                  row(f"{mode}: loop compute", m["compute"]), row(f"{mode}: loop compute CPU time", m["compute_cpu"]),
                  row(f"{mode}: observer call", m["hook"])]  # fmt: skip
    for mode, q in r["ratios"].items():
        m = r[mode]
        target = f" (target <= {r['target_p99_ratio']}: {'ok' if q['p99'] <= r['target_p99_ratio'] else 'MISSED'})"
        lines += [
            f"  {mode} / off, p99: iteration {q['p99']:.3f}{target if mode == r['target_mode'] else ''}, "
            f"CPU time {q['p99_cpu']:.3f} (loop compute alone {q['p99_compute_cpu']:.3f}), loop compute "
            f"{q['p99_compute']:.3f}; median {q['median']:.3f}; "
            f"per round {q['round_p99']['median']:.2f} ({q['round_p99']['min']:.2f}-{q['round_p99']['max']:.2f})",
            ("    " if m["page_images_per_s"] is None else f"    page {m['page_images_per_s']:.1f} images/s; ")
            + f"CPU: monitor process {m['monitor_process_cpu_percent']:.0f} % of a core"
            + (f", client {m['client_cpu_percent']:.0f} %" if m["client_cpu_percent"] is not None else ""),
        ]
    lines.append(f"  frames handed over {r['frames_handed_over']} of {r['frames_offered']} offered; "
                 f"console errors: {len(r['console_errors'])}")  # fmt: skip
    return "\n".join(lines)


def _cpus(text: str) -> frozenset[int]:
    """``0``, ``0,1`` or ``0-1`` (as taskset -c)."""
    out: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return frozenset(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=CONFIGS / "sim.yaml")
    p.add_argument("--frames-per-block", type=int, default=400)
    p.add_argument("--rounds", type=int, default=10, help="each round: one block per mode (order rotated)")
    p.add_argument("--no-browser", action="store_true", help="no headless Chromium: modes off / python only")
    p.add_argument("--paced", action="store_true", help="25 fps wall-clock pacing in every mode (slow)")
    p.add_argument("--browser-nice", type=int, metavar="N", help="renice the browser's threads to N")
    p.add_argument("--browser-cpus", type=_cpus, metavar="LIST", help="pin the browser's threads (taskset -c LIST)")
    p.add_argument("--burn", type=float, metavar="FRACTION",
                   help="add a control mode: monitor off, a process busy FRACTION of a core (e.g. the browser's)")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    if a.burn is not None and not 0 < a.burn < 1:
        p.error("--burn must be in (0, 1)")
    if a.rounds < 1 or a.frames_per_block < 1:
        p.error("--rounds and --frames-per-block must be >= 1")
    opts = ClientOptions(not a.no_browser, a.browser_nice, a.browser_cpus, a.burn)
    r = bench_monitor(a.config, a.frames_per_block, a.rounds, a.paced, clients=opts)
    print(report(r))
    if a.json:
        a.json.write_text(json.dumps(r, indent=2, default=float) + "\n")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
