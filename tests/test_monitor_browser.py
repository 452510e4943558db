"""The monitor page in a real browser: headless Chromium (Debian's chromium + chromium-driver) driven by
Selenium against a simulated servo run. Skips, saying why, where Chromium or Selenium is missing.

``USROBOT_UPDATE_SCREENSHOT=1`` also runs a campaign and saves the README's screenshot, docs/monitor.jpg.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from usrobot.monitor.annotate import P1_BGR, P2_BGR
from usrobot.monitor.hub import Hub
from usrobot.monitor.server import MonitorHTTPServer

REPO = Path(__file__).resolve().parents[1]


def _bench_module():
    if "bench_monitor" not in sys.modules:
        spec = importlib.util.spec_from_file_location("bench_monitor", REPO / "benchmarks" / "bench_monitor.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["bench_monitor"] = module
        spec.loader.exec_module(module)
    return sys.modules["bench_monitor"]


@pytest.fixture
def browser(tmp_path: Path):
    bench = _bench_module()
    found = bench.find_chromium()
    if isinstance(found, str):
        pytest.skip(f"no headless browser: {found}")
    driver = bench.chromium_driver(str(tmp_path / "chromium-profile"))
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def _start(args: list[str]) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "usrobot.cli", *args], stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)  # fmt: skip
    line = proc.stderr.readline()
    if not line.startswith("monitor: http://"):
        proc.kill()
        raise AssertionError(f"no monitor URL: {line}{proc.stderr.read()}")
    return proc, line.split()[1]


def _until(fn, timeout: float = 30.0, what: str = ""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"not seen in {timeout:g} s: {what}")


def _element_png(driver, element_id: str) -> np.ndarray:
    png = driver.find_element("id", element_id).screenshot_as_png
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _overlay_pixels(img: np.ndarray, bgr: tuple[int, int, int]) -> int:
    return int(np.all(np.abs(img.astype(int) - np.array(bgr)) <= 60, axis=2).sum())


def _stats(driver) -> dict:
    return driver.execute_script("return window.monitorStats")


def _errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


@pytest.mark.slow
def test_page_in_headless_chromium_during_a_servo_run(browser, tmp_path: Path) -> None:
    proc, url = _start(["servo", str(REPO / "configs" / "sim.yaml"), "--out", str(tmp_path / "servo"), "--no-plots",
                        "--monitor", "127.0.0.1:0", "--monitor-speed", "4", "--monitor-linger", "60"])  # fmt: skip
    try:
        browser.get(url)
        _until(lambda: _stats(browser)["images"] >= 2, what="two frames shown")
        rows1 = int(browser.find_element("id", "iter-count").text)
        shot1 = _element_png(browser, "frame")
        _until(lambda: _stats(browser)["images"] >= 8, what="more frames")
        time.sleep(0.3)
        shot2 = _element_png(browser, "frame")
        rows2 = int(browser.find_element("id", "iter-count").text)
        # the image updates, and carries the overlays (P1 red, P2 blue on a gray B-mode frame)
        assert shot1.shape == shot2.shape and np.mean(np.abs(shot1.astype(int) - shot2.astype(int))) > 0.5
        for shot in (shot1, shot2):
            assert _overlay_pixels(shot, P1_BGR) > 15 and _overlay_pixels(shot, P2_BGR) > 15
        assert rows2 > rows1 > 0  # the plots grow
        canvases = browser.find_elements("css selector", "#plots canvas")
        assert len(canvases) == 5
        # the final state: the task's stop reason and the run's exit code
        _until(lambda: "converged" in browser.find_element("id", "stop-reason").text, 60, "the task's end")
        _until(lambda: "exit code 0" in browser.find_element("id", "run-status").text, 30, "the run's end")
        assert browser.find_element("id", "stop").is_displayed()  # loopback: the stop button is there
        assert _errors(browser) == []
        browser.save_screenshot(str(tmp_path / "monitor.png"))
    finally:
        proc.send_signal(2)  # Ctrl-C ends the linger
        assert proc.wait(timeout=30) == 0
    # bound to a non-loopback address: the page says it is read-only and offers no stop button
    browser.get("about:blank")
    browser.get_log("browser")  # what the first page logged once its server had gone is expected
    srv = MonitorHTTPServer(("0.0.0.0", 0), Hub([]), on_stop=lambda: None)
    srv.start()
    try:
        browser.get(f"http://127.0.0.1:{srv.server_address[1]}/")
        banner = _until(lambda: browser.find_element("id", "banner"), what="the page")
        assert banner.is_displayed() and "Read-only" in banner.text
        assert not browser.find_element("id", "stop").is_displayed()
        assert _errors(browser) == []
    finally:
        srv.stop()


@pytest.mark.slow
def test_page_in_headless_chromium_during_a_campaign(browser, tmp_path: Path) -> None:
    """A short simulated campaign (paced at 20x): the page counts the poses, lists each with its outcome, shows
    the servo model solved so far, and ends with the validation sweep, the campaign's outcome and report link."""
    import yaml
    from conftest import SHORT_MONITOR_CAMPAIGN, apply_edits

    from usrobot.config import read_yaml

    edits = SHORT_MONITOR_CAMPAIGN
    cfg = tmp_path / "short.yaml"
    cfg.write_text(yaml.safe_dump(apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)))
    proc, url = _start(["run", str(cfg), "--out", str(tmp_path / "campaign"), "--quiet", "--monitor", "127.0.0.1:0",
                        "--monitor-speed", "20", "--monitor-linger", "60"])  # fmt: skip
    try:
        browser.get(url)
        # 7 poses for the solve, then campaign.holdout_poses (5) validation poses
        _until(lambda: "pose 12 / 12 done" in browser.find_element("id", "pose-k").text, 120, "all poses done")
        _until(lambda: "exit code 0" in browser.find_element("id", "run-status").text, 60, "the run's end")
        rows = browser.find_elements("css selector", "#poses tbody tr")
        cells = sorted((int(c[0].text), c[1].text) for c in (r.find_elements("css selector", "td") for r in rows))
        assert [k for k, _ in cells] == list(range(1, 13))
        assert [t for _, t in cells] == ["sample"] * 7 + ["validation sample (not solved on)"] * 5
        assert "failed" not in browser.find_element("id", "pose-k").text
        model = browser.find_element("id", "model").text
        assert "solved on 7 samples" in model and "in use" in model and "RMS residual mm" in model
        assert "Sx, Sy mm/px" in model and "translation mm" in model
        assert "Campaign completed" in browser.find_element("id", "outcome").text
        link = browser.find_element("css selector", "#outcome a")
        assert link.get_attribute("href") == url + "run/report.html"
        task = browser.find_element("id", "task").text
        assert "validation sweep" in task and "calibrated parameters" in task
        assert "Task ended: completed" in browser.find_element("id", "stop-reason").text
        assert _errors(browser) == []
    finally:
        proc.send_signal(2)
        assert proc.wait(timeout=30) == 0


@pytest.mark.skipif(not os.environ.get("USROBOT_UPDATE_SCREENSHOT"), reason="set USROBOT_UPDATE_SCREENSHOT=1 "
                    "to regenerate docs/monitor.jpg")  # fmt: skip
def test_update_readme_screenshot(browser, tmp_path: Path) -> None:
    proc, url = _start(["run", str(REPO / "configs" / "sim.yaml"), "--out", str(tmp_path / "campaign"), "--quiet",
                        "--monitor", "127.0.0.1:0", "--monitor-speed", "3", "--monitor-linger", "60"])  # fmt: skip
    try:
        browser.set_window_size(1400, 1060)
        browser.get(url)
        _until(lambda: "pose 9 /" in browser.find_element("id", "pose-k").text, 120, "pose 9")
        _until(lambda: "pose" in browser.find_element("id", "stop-reason").text
               and _stats(browser)["images"] > 3, 30, "a pose running")  # fmt: skip
        time.sleep(1.0)
        png = cv2.imdecode(np.frombuffer(browser.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)
        cv2.imwrite(str(REPO / "docs" / "monitor.jpg"), png, [cv2.IMWRITE_JPEG_QUALITY, 85])
        assert _errors(browser) == []
    finally:
        proc.send_signal(2)
        proc.wait(timeout=120)
