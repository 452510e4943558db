"""The servo iteration with and without the live monitor, side by side in one run (issue 17).

One monitor process and its clients stay up for the whole run: headless Chromium on the page (or, without
Chromium, a Python client that reads the stream and pulls frames as the page does), plus a stalled client that
opens the stream and ``/frame.jpg`` and never reads. Blocks of servo episodes alternate monitor off (the loop's
observer does nothing) and on (``LiveMonitor``), on the same planned poses, so machine load falls on both alike.
An iteration is the loop's own ``compute_ms`` (extract + estimate + law + command) plus the observer call that
follows it; the target is: p99 with the monitor <= 1.10 x p99 without.

    python benchmarks/bench_monitor.py [--frames-per-block N] [--blocks N] [--no-browser] [--paced] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from usrobot.bench import CONFIGS, InstrumentedRobot, InstrumentedSource, load, loadavg, machine, make_task, stats_ms

from usrobot.campaign import plan_poses
from usrobot.monitor import shm
from usrobot.monitor.live import LiveMonitor
from usrobot.monitor.observers import Tee, WallClockPacer
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.runtime import open_devices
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


class PageClient:
    """What the page does, in Python: read the event stream, pull ``/frame.jpg`` for each new frame."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.images = 0
        self._stop = threading.Event()
        self._seq = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with urllib.request.urlopen(self.url + "events", timeout=10) as stream:
            while not self._stop.is_set():
                line = stream.readline()
                if not line:
                    return
                if line.startswith(b"data: "):
                    seq = json.loads(line[6:]).get("frame_seq")
                    if seq and seq > self._seq:
                        self._seq = seq
                        with urllib.request.urlopen(self.url + f"frame.jpg?seq={seq}", timeout=10) as r:
                            r.read()
                        self.images += 1

    def stop(self) -> None:
        self._stop.set()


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


def _block(
    cfg, servo, poses, k0: int, frames: int, observer: Observer, hold_frames: int, d: dict[str, list],
    pacer: Observer | None = None,
) -> int:
    """Servo episodes until ``frames`` iterations are timed (the pacer's sleep outside the timing); appends to
    ``d``'s lists; returns the next pose index."""
    done, k = 0, k0
    while done < frames:
        pose = poses[k % len(poses)]
        k += 1
        timed = TimedObserver(observer)
        with open_devices(cfg) as dev:
            src = InstrumentedSource(dev.source)
            task = make_task(cfg, dev, src, robot=InstrumentedRobot(dev.robot, src), servo=servo,
                             target_px=pose.target_px, theta_u_deg=pose.theta_u_deg, hold_frames=hold_frames,
                             telemetry=Telemetry(), observer=timed if pacer is None else Tee(timed, pacer))  # fmt: skip
            res = task.run()
        n = min(res.compute_ms.size, len(timed.hook_ms), len(src.cpu_ms), frames - done)
        d["compute"].extend(res.compute_ms[:n].tolist())
        d["hook"].extend(timed.hook_ms[:n])
        d["cpu"].extend(src.cpu_ms[:n])
        d["hook_cpu"].extend(timed.hook_cpu_ms[:n])
        done += n
    return k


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


def bench_monitor(
    cfg_path: Path = CONFIGS / "sim.yaml",
    frames_per_block: int = 400,
    blocks: int = 20,
    browser: bool = True,
    paced: bool = False,
    hold_frames: int = 100,
) -> dict[str, Any]:
    """Iteration figures with the monitor off and on (alternating blocks), the page's update rate, the clients."""
    cfg = load(cfg_path)
    servo = cfg.servo.model_copy(update={"timeout_s": min(cfg.servo.timeout_s, 20.0)})
    poses = plan_poses(cfg.campaign.pose_list())
    tmp = tempfile.mkdtemp(prefix="bench-monitor-")
    mon = LiveMonitor("127.0.0.1", 0, None, title="bench_monitor")
    url = mon.start()
    driver = client = None
    why_no_browser = ""
    found = find_chromium() if browser else "not asked for (--no-browser)"
    if browser and not isinstance(found, str):
        driver = chromium_driver(tmp)
        driver.get(url)
    else:
        why_no_browser = found if isinstance(found, str) else ""
        client = PageClient(url)
    stalled = stalled_client(url)
    pacer = WallClockPacer(1.0) if paced else None
    per: dict[str, dict[str, list]] = {m: {"compute": [], "hook": [], "cpu": [], "hook_cpu": []} for m in ("off", "on")}
    images = {"n": 0, "s": 0.0}
    block_p99: dict[str, list[float]] = {"off": [], "on": []}
    cpu = {"monitor_s": 0.0, "browser_s": 0.0}
    monitor_pid = mon._proc.pid
    browser_pid = driver.service.process.pid if driver is not None else None
    k = 0
    wall0 = time.perf_counter()
    try:
        for b in range(blocks):
            mode = "off" if b % 2 == 0 else "on"
            obs: Observer = mon if mode == "on" else NULL_OBSERVER
            shown0 = _images(driver, client)
            browser_pids = _tree(browser_pid) if browser_pid else []
            c_mon, c_brw, t0 = _cpu_s([monitor_pid]), _cpu_s(browser_pids), time.perf_counter()
            n0 = len(per[mode]["compute"])
            k = _block(cfg, servo, poses, k, frames_per_block, obs, hold_frames, per[mode], pacer)
            it = np.add(per[mode]["compute"][n0:], per[mode]["hook"][n0:])
            block_p99[mode].append(float(np.percentile(it, 99)))
            if mode == "on":
                images["n"] += _images(driver, client) - shown0
                images["s"] += time.perf_counter() - t0
                cpu["monitor_s"] += _cpu_s([monitor_pid]) - c_mon
                cpu["browser_s"] += _cpu_s(browser_pids) - c_brw
        console = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"] if driver else []
        offered, copied = int(mon._block.header[shm.H_OFFERED]), int(mon._block.header[shm.H_COPIED])
    finally:
        for s in stalled:
            s.close()
        if driver is not None:
            driver.quit()
        if client is not None:
            client.stop()
        mon.close()
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict[str, Any] = {"machine": machine(), "loadavg": loadavg(), "frames_per_block": frames_per_block,
                           "blocks": blocks, "paced": paced,
                           "client": "chromium" if driver else f"python ({why_no_browser})",
                           "stalled_connections": len(stalled)}  # fmt: skip
    for mode, d in per.items():
        c, h = np.asarray(d["compute"]), np.asarray(d["hook"])
        cc, hc = np.asarray(d["cpu"]), np.asarray(d["hook_cpu"])
        out[mode] = {"frames": int(c.size), "compute": stats_ms(c), "hook": stats_ms(h), "iteration": stats_ms(c + h),
                     "iteration_cpu": stats_ms(cc + hc)}  # fmt: skip
    out["ratio_p99"] = out["on"]["iteration"]["p99_ms"] / out["off"]["iteration"]["p99_ms"]
    out["ratio_p99_compute"] = out["on"]["compute"]["p99_ms"] / out["off"]["compute"]["p99_ms"]
    out["ratio_median"] = out["on"]["iteration"]["median_ms"] / out["off"]["iteration"]["median_ms"]
    pairs = np.array(block_p99["on"]) / np.array(block_p99["off"][: len(block_p99["on"])])
    out["block_p99_ms"] = block_p99
    out["pair_ratio_p99"] = {"median": float(np.median(pairs)), "min": float(pairs.min()), "max": float(pairs.max())}
    out["ratio_p99_cpu"] = out["on"]["iteration_cpu"]["p99_ms"] / out["off"]["iteration_cpu"]["p99_ms"]
    out["page_images_per_s"] = images["n"] / images["s"] if images["s"] else math.nan
    out["monitor_process_cpu_percent"] = 100 * cpu["monitor_s"] / images["s"] if images["s"] else math.nan
    out["browser_cpu_percent"] = 100 * cpu["browser_s"] / images["s"] if images["s"] and driver else None
    out["frames_offered"], out["frames_handed_over"] = offered, copied
    out["console_errors"] = [e.get("message") for e in console]
    out["target_p99_ratio"] = TARGET_P99_RATIO
    out["ok"] = out["ratio_p99"] <= TARGET_P99_RATIO and not console
    out["wall_s"] = time.perf_counter() - wall0
    return out


def _images(driver, client: PageClient | None) -> int:
    if driver is not None:
        return int(driver.execute_script("return window.monitorStats ? window.monitorStats.images : 0"))
    return client.images if client is not None else 0


def report(r: dict[str, Any]) -> str:
    def row(name: str, st: dict[str, float]) -> str:
        return f"  {name:34s} {st['median_ms']:8.3f} {st['p99_ms']:8.3f} {st['max_ms']:8.2f}"

    lines = [
        f"monitor benchmark: {r['blocks']} alternating blocks of {r['frames_per_block']} frames, "
        f"{'paced to 25 fps' if r['paced'] else 'simulated clock, unpaced'}; client: {r['client']}, "
        f"plus {r['stalled_connections']} stalled connections; load average {r['loadavg']}",
        f"  {'':34s} {'median':>8s} {'p99':>8s} {'max':>8s}  (ms)",
    ]
    for mode in ("off", "on"):
        m = r[mode]
        lines += [row(f"monitor {mode}: iteration", m["iteration"]), row(f"monitor {mode}: loop compute", m["compute"]),
                  row(f"monitor {mode}: observer call", m["hook"]),
                  row(f"monitor {mode}: iteration CPU time", m["iteration_cpu"])]  # fmt: skip
    lines += [
        f"  p99 ratio on/off: iteration {r['ratio_p99']:.3f} (target <= {r['target_p99_ratio']}: "
        f"{'OK' if r['ratio_p99'] <= r['target_p99_ratio'] else 'MISSED'}), loop compute {r['ratio_p99_compute']:.3f}, "
        f"CPU time {r['ratio_p99_cpu']:.3f}; median ratio {r['ratio_median']:.3f}",
        f"  p99 ratio of adjacent off/on blocks: median {r['pair_ratio_p99']['median']:.3f} "
        f"(min {r['pair_ratio_p99']['min']:.3f}, max {r['pair_ratio_p99']['max']:.3f})",
        f"  page: {r['page_images_per_s']:.1f} images/s while on; frames handed over "
        f"{r['frames_handed_over']} of {r['frames_offered']} offered; console errors: {len(r['console_errors'])}",
        f"  CPU while on: monitor process {r['monitor_process_cpu_percent']:.0f} % of a core, browser "
        + (f"{r['browser_cpu_percent']:.0f} %" if r["browser_cpu_percent"] is not None else "n/a"),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=CONFIGS / "sim.yaml")
    p.add_argument("--frames-per-block", type=int, default=400)
    p.add_argument("--blocks", type=int, default=20, help="even: as many off as on")
    p.add_argument("--no-browser", action="store_true", help="a Python client instead of headless Chromium")
    p.add_argument("--paced", action="store_true", help="25 fps wall-clock pacing in both modes (slow)")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    r = bench_monitor(a.config, a.frames_per_block, a.blocks, not a.no_browser, a.paced)
    print(report(r))
    if a.json:
        a.json.write_text(json.dumps(r, indent=2, default=float) + "\n")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
