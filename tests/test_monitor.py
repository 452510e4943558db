"""The live monitor: overlays, the store, the server's routes and security, slow clients, the monitor process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import WALL_CLOCK

from usrobot import cli
from usrobot.geometry import make_T
from usrobot.interfaces import ConfigError
from usrobot.monitor import server as server_mod
from usrobot.monitor import shm
from usrobot.monitor.annotate import P1_BGR, P2_BGR, Overlay, cv_point, draw, encode_jpeg, wire_traces_px
from usrobot.monitor.cli import parse_address
from usrobot.monitor.hub import MAX_ROWS_PER_MESSAGE, Cursor, Hub
from usrobot.monitor.live import LiveMonitor
from usrobot.monitor.observers import Tee, WallClockPacer
from usrobot.monitor.server import MonitorHTTPServer, is_loopback
from usrobot.observer import Observer
from usrobot.servo.telemetry import COLUMNS, INDEX
from usrobot.spatial import SpatialCalibration

REPO = Path(__file__).resolve().parents[1]


def colour_mask(img: np.ndarray, bgr: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(bgr)) <= tol, axis=2)


def get(url: str, timeout: float = 10.0, headers: dict | None = None) -> tuple[int, dict, bytes]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def post(url: str, body: bytes = b"", headers: dict | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, data=body, method="POST", headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


# -- overlays ---------------------------------------------------------------------------------------------
def test_row_col_points_are_drawn_at_x_col_y_row() -> None:
    assert cv_point((10.0, 50.0)) == (50 * 16, 10 * 16)
    assert cv_point((2.5, 7.25)) == (116, 40)
    img = draw(np.zeros((120, 200), np.uint8), Overlay(points_px=np.array([[10.0, 50.0], [90.0, 150.0]]),
                                                      n_found=2, state="separated"))
    p1, p2 = colour_mask(img, P1_BGR), colour_mask(img, P2_BGR)
    assert p1[6:15, 44:57].any() and not p1[85:95, 145:155].any()  # P1 ring around row 10, col 50
    assert p2[85:95, 145:155].any() and not p2[6:15, 44:57].any()
    assert not p1[45:56, 5:16].any()  # nothing at the transposed place (row 50, col 10)


def test_fused_sections_show_both_rings_through_the_jpeg() -> None:
    """P1 = P2 (fused): P2's ring would hide P1's; P1's is drawn around it, and both survive JPEG encoding (the
    page's image), not only the labels."""
    pts = np.array([[60.0, 100.0], [60.4, 100.3]])
    img = draw(np.full((120, 200), 30, np.uint8), Overlay(points_px=pts, n_found=1, state="fused"))
    jpeg = cv2.imdecode(np.frombuffer(encode_jpeg(img), np.uint8), cv2.IMREAD_COLOR)
    ring = np.zeros((120, 200), bool)
    ring[50:71, 90:111] = True  # around the point, clear of the labels (right of col 108)
    ring[:, 107:] = False
    for shot in (img, jpeg):
        assert (colour_mask(shot, P1_BGR, 60) & ring).sum() > 15 and (colour_mask(shot, P2_BGR, 60) & ring).sum() > 15


def test_lost_frames_show_no_points_and_the_state() -> None:
    img = draw(np.zeros((120, 200), np.uint8), Overlay(points_px=np.array([[60.0, 100.0], [60.0, 100.0]]),
                                                      state="lost"))
    assert not colour_mask(img, P2_BGR)[50:70, 90:110].any()
    assert colour_mask(img, P1_BGR)[5:25, 5:60].any()  # "LOST" in red at the top left


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_wire_traces_are_where_the_wire_crosses_the_moved_plane(seed: int) -> None:
    """The drawn trace ends are the true intersections of a 3-D wire with the image plane moved +-dz."""
    rng = np.random.default_rng(seed)
    cal = SpatialCalibration(sx_m_per_px=rng.uniform(1e-4, 3e-4), sy_m_per_px=rng.uniform(1e-4, 3e-4),
                             translation_m=(0.2, 0.0, 0.0), euler_xyz_deg=(0.0, 0.0, 0.0))
    center = np.array([288.0, 384.0])
    R = make_T(_random_rotation(rng), np.zeros(3))[:3, :3]
    base_T_probe = make_T(R, rng.uniform(-0.1, 0.1, 3))
    # wires crossing the plane at up to ~60 deg from its normal
    u_base = np.stack([R @ _unit(rng.normal(size=3) + np.array([0.0, 0.0, 2.0])) for _ in range(2)])
    # each wire passes through a point of the image plane at a known pixel
    px = np.array([[200.0, 300.0], [260.0, 420.0]])
    p_probe = np.c_[cal.pixels_to_probe(px, center), np.zeros(2)]
    p_base = (base_T_probe[:3, :3] @ p_probe.T).T + base_T_probe[:3, 3]
    u_probe = (base_T_probe[:3, :3].T @ u_base.T).T
    dz = 2e-3
    traces = wire_traces_px(px, u_probe, cal.scales, dz)
    for k in range(2):
        ends = []
        for sign in (-1, 1):  # plane z = sign * dz of the probe frame (the probe moved along its normal)
            n = base_T_probe[:3, 2]
            o = base_T_probe[:3, 3] + sign * dz * n
            s = float((o - p_base[k]) @ n / (u_base[k] @ n))
            hit_probe = base_T_probe[:3, :3].T @ (p_base[k] + s * u_base[k] - base_T_probe[:3, 3])
            ends.append(cal.probe_to_pixels(hit_probe[None, :2], center)[0])
        assert np.allclose(sorted(map(tuple, traces[k])), sorted(map(tuple, ends)), atol=1e-6)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# -- the store -----------------------------------------------------------------------------------------------
def test_hub_cursor_rows_reset_state_and_strict_json() -> None:
    hub = Hub(["t", "e"])
    cur = Cursor()
    hub.add_rows(1, [[0.0, 1.0], [0.1, float("nan")]], {"t": 0.1, "e": float("inf")})
    m = hub.wait_message(cur, 0.01)
    assert m["reset"] and m["rows"] == [[0.0, 1.0], [0.1, None]]
    assert hub.wait_message(cur, 0.01) == {}  # nothing new: a heartbeat
    hub.set_state({"a": float("nan"), "b": np.array([1.0, 2.0])})
    m = hub.wait_message(cur, 0.01)
    assert m["state"] == {"a": None, "b": [1.0, 2.0]} and m["columns"] == ["t", "e"]
    json.dumps(hub.snapshot(), allow_nan=False)
    hub.add_rows(2, [[0.0, 5.0]], {})  # a new task: its own plot
    m = hub.wait_message(cur, 0.01)
    assert m["reset"] and m["rows"] == [[0.0, 5.0]]
    hub.add_rows(2, [[k, k] for k in range(MAX_ROWS_PER_MESSAGE + 10)], {})
    assert len(hub.wait_message(cur, 0.01)["rows"]) == MAX_ROWS_PER_MESSAGE
    assert len(hub.wait_message(cur, 0.01)["rows"]) == 10
    hub.close()
    assert hub.wait_message(cur, 1.0) is None


@WALL_CLOCK
def test_frame_long_poll_waits_for_a_newer_frame() -> None:
    hub = Hub([])
    hub.publish_frame(b"one", {})
    assert hub.jpeg() == (b"one", 1)
    threading.Timer(0.2, hub.publish_frame, (b"two", {})).start()
    assert hub.jpeg(after=1, timeout_s=10.0) == (b"two", 2)
    assert hub.jpeg(after=2, timeout_s=0.05) == (b"two", 2)  # none newer in time: the newest


# -- the server --------------------------------------------------------------------------------------------
@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    (run / "poses").mkdir(parents=True)
    (run / "report.html").write_text("<html>report</html>")
    (run / "poses" / "000_telemetry.csv").write_text("t_s\n0\n")
    (run / "calibration.key").write_text("unknown type")
    (tmp_path / "secret.txt").write_text("outside the run folder")
    (run / "link.txt").symlink_to(tmp_path / "secret.txt")
    return run


@pytest.fixture
def served(run_dir: Path):
    hub = Hub(["t_s"])
    stops: list[int] = []
    srv = MonitorHTTPServer(("127.0.0.1", 0), hub, run_dir=run_dir, on_stop=lambda: stops.append(1))
    srv.start()
    yield srv, hub, stops
    srv.stop()


def test_routes_and_the_run_folder_only(served) -> None:
    srv, _, _ = served
    code, hdr, body = get(srv.url)
    assert code == 200 and b"usrobot monitor" in body and srv.token.encode() in body
    code, hdr, body = get(srv.url + "frame.jpg")
    assert code == 200 and hdr["Content-Type"] == "image/jpeg"
    assert cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR) is not None  # the placeholder
    assert json.loads(get(srv.url + "state.json")[2])["frame_seq"] == 0
    assert get(srv.url + "run/report.html")[:3:2] == (200, b"<html>report</html>")
    assert get(srv.url + "run/poses/000_telemetry.csv")[0] == 200
    for bad in ("run/../secret.txt", "run/%2e%2e/secret.txt", "run/link.txt", "run/poses", "run/calibration.key",
                "run/" + str(srv.run_dir.parent / "secret.txt"), "run/%2Fetc%2Fpasswd", "etc/passwd", "run/",
                "static/index.html"):
        assert get(srv.url + bad)[0] == 404, bad
    req = urllib.request.Request(srv.url + "state.json", method="DELETE")
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(req, timeout=5)
    assert exc.value.code == 405


def test_stop_needs_the_token_and_only_calls_the_stop_hook(served) -> None:
    srv, _, stops = served
    assert post(srv.url + "stop")[0] == 403
    assert post(srv.url + "stop", headers={"X-Monitor-Token": "guess"})[0] == 403
    assert post(srv.url + "control", headers={"X-Monitor-Token": srv.token})[0] == 404  # no controls live
    assert stops == []
    assert post(srv.url + "stop", headers={"X-Monitor-Token": srv.token})[0] == 202
    assert stops == [1]
    assert post(srv.url + "move", headers={"X-Monitor-Token": srv.token})[0] == 404


def test_non_loopback_binding_is_read_only(run_dir: Path) -> None:
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1")
    stops: list[int] = []
    srv = MonitorHTTPServer(("0.0.0.0", 0), Hub([]), run_dir=run_dir, on_stop=lambda: stops.append(1),
                            on_control=lambda r: {"ok": True})
    srv.start()
    try:
        local = f"http://127.0.0.1:{srv.server_address[1]}/"
        page = get(local)[2].decode()
        assert '"readonly": true' in page and '"stop": false' in page  # the banner: tests/test_monitor_browser.py
        assert post(local + "stop", headers={"X-Monitor-Token": srv.token})[0] == 403
        assert post(local + "control", b"{}", headers={"X-Monitor-Token": srv.token})[0] == 403
        assert stops == []
    finally:
        srv.stop()


@pytest.mark.slow  # waits out the 1 s write timeout
def test_a_stalled_client_blocks_neither_the_feeder_nor_other_clients(served, monkeypatch) -> None:
    """A client that opens the stream and never reads fills its socket; the hub's writers go on, a reading
    client keeps receiving before and after the stalled one is dropped at the write timeout."""
    srv, hub, _ = served
    monkeypatch.setattr(server_mod._Handler, "timeout", 1.0)
    monkeypatch.setattr(server_mod, "STREAM_HZ", 50.0)  # 5x the messages: the stalled socket fills sooner
    host, port = srv.server_address[:2]
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    stalled.connect((host, port))
    stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    got: list[int] = []  # the rows of each message the reading client got
    stop = threading.Event()

    def reader() -> None:
        with urllib.request.urlopen(srv.url + "events", timeout=10) as r:
            while not stop.is_set():
                line = r.readline()
                assert line, "the reading client's stream ended"
                if line.startswith(b"data: "):
                    got.append(len(json.loads(line[6:]).get("rows", [])))

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    pushed = [0]

    def feeder() -> None:  # rows, frames and a 100 kB state each time: the stalled socket fills in a second
        k = 0
        while not stop.is_set():
            hub.add_rows(1, [[float(i)] for i in range(k, k + 200)], {})
            hub.publish_frame(os.urandom(20_000), {})
            hub.set_state({"blob": "x" * 100_000, "k": k})
            k += 200
            pushed[0] += 1
            time.sleep(0.005)

    f = threading.Thread(target=feeder, daemon=True)
    f.start()
    try:
        _wait_for(lambda: got, 30)  # both clients are being served (the stalled one was accepted first)
        # the stalled handler gave up (write timeout): its connection slot is free again, the reader's is not
        _wait_for(lambda: srv._clients._value == server_mod.MAX_CLIENTS - 1, 30)
        n_got, n_pushed = len(got), pushed[0]
        _wait_for(lambda: len(got) > n_got + 3, 10)  # the reading client was served all along and still is
        assert t.is_alive() and sum(got) > 0
        _wait_for(lambda: pushed[0] > n_pushed + 10, 10)  # and the feeder never stopped
    finally:
        stop.set()
    t.join(10)
    stalled.close()


# -- the monitor process -------------------------------------------------------------------------------------
def _row(k: int) -> np.ndarray:
    row = np.full(len(COLUMNS), np.nan)
    row[INDEX["t_s"]], row[INDEX["frame"]], row[INDEX["err_max_px"]] = 0.04 * k, k, 100.0 / (k + 1)
    return row


def _features(k: int) -> dict:
    return {"points_px": np.array([[100.0 + k, 200.0], [120.0, 220.0 + k]]), "n_found": 2, "fused": False,
            "target_px": np.array([144.0, 384.0]), "roi": (50, 200, 150, 300), "state": "separated",
            "u_probe": np.array([[0.3, 0.1, 1.0], [-0.2, 0.2, 1.0]]), "scales_m_per_px": np.array([1e-4, 1e-4])}


def _wait_for(fn, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


@pytest.mark.slow  # the monitor's child process
def test_live_monitor_serves_frames_rows_and_state(tmp_path: Path) -> None:
    (tmp_path / "report.html").write_text("r")
    with LiveMonitor("127.0.0.1", 0, tmp_path) as mon:
        img = np.random.default_rng(0).integers(0, 50, (576, 768), dtype=np.uint8)
        mon.campaign("started", {"n_poses": 3, "todo": 3})
        mon.task_started({"kind": "pose", "pose_index": 0, "n_poses": 3, "target_px": [144, 384]})
        for k in range(400):
            mon.frame(img, _row(k), _features(k))
            time.sleep(0.001)
        mon.task_ended({"reason": "converged", "message": "ok", "final_error_px": float("inf")})
        mon.campaign("pose_done", {"pose_index": 0, "outcome": "failed", "time_s": 9.5, "reason": "timeout",
                                   "message": "late", "sample": None})
        mon.campaign("finished", {"outcome": "completed", "message": "", "report": str(tmp_path / "report.html")})
        mon.finish(0, "finished")
        st = _wait_for(lambda: (s := json.loads(get(mon.url + "state.json")[2]))["run"]["status"] == "ended" and s)
        assert st["row"]["frame"] == 399 and st["task"]["result"]["final_error_px"] is None
        assert st["campaign"]["poses"][0]["outcome"] == "failed" and st["campaign"]["poses"][0]["reason"] == "timeout"
        assert st["campaign"]["finished"]["report_url"] == "/run/report.html"
        assert get(mon.url + "run/report.html")[2] == b"r"
        frame = cv2.imdecode(np.frombuffer(get(mon.url + "frame.jpg")[2], np.uint8), cv2.IMREAD_COLOR)
        assert frame.shape == (576, 768, 3)
        assert colour_mask(frame, P1_BGR, 60).sum() > 20 and colour_mask(frame, P2_BGR, 60).sum() > 20
        h = mon._block.header
        assert 0 < h[shm.H_COPIED] < h[shm.H_OFFERED] == 400  # frames in between were dropped, not queued


@pytest.mark.slow  # the monitor's child process
def test_a_stalled_monitor_process_never_blocks_the_hooks(tmp_path: Path) -> None:
    mon = LiveMonitor("127.0.0.1", 0, tmp_path)
    mon.start()
    try:
        img = np.zeros((576, 768), np.uint8)
        os.kill(mon._proc.pid, signal.SIGSTOP)
        done = threading.Event()

        def loop() -> None:  # a whole campaign's worth of hooks while the monitor process is frozen
            for p in range(50):
                mon.task_started({"kind": "pose", "pose_index": p, "n_poses": 50})
                for k in range(100):
                    mon.frame(img, _row(k), _features(k))
                mon.task_ended({"reason": "converged", "message": ""})
                mon.campaign("pose_done", {"pose_index": p, "outcome": "sample", "time_s": 1.0})
            done.set()

        threading.Thread(target=loop, daemon=True).start()
        assert done.wait(30), "the observer hooks waited for a stalled monitor process"
        os.kill(mon._proc.pid, signal.SIGCONT)
        st = _wait_for(lambda: (s := json.loads(get(mon.url + "state.json")[2])).get("campaign")
                       and len(s["campaign"]["poses"]) == 50 and s)
        assert st["task"]["pose_index"] == 49
    finally:
        if mon._proc is not None:
            os.kill(mon._proc.pid, signal.SIGCONT)
        mon.close()


@pytest.mark.slow  # two of the monitor's child processes
def test_a_port_in_use_is_a_usage_error_before_anything_opens(tmp_path: Path, capsys, keep_sigterm) -> None:
    """The command's own entry point in this process (a child interpreter only added 1.8 s of imports: the CLI's
    exit codes and one-line errors as a process are test_cli's)."""
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    try:
        with pytest.raises(ConfigError, match="--monitor"):
            LiveMonitor("127.0.0.1", port, tmp_path).start()
        out = tmp_path / "servo"
        capsys.readouterr()
        rc = cli.main(["servo", str(REPO / "configs" / "sim.yaml"), "--out", str(out), "--monitor", str(port)])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert err.strip().count("\n") == 0 and "config error" in err and "--monitor" in err and "Traceback" not in err
        assert not out.exists()  # nothing ran
    finally:
        busy.close()


@pytest.mark.parametrize(("text", "expected"), [
    ("8080", ("127.0.0.1", 8080)), ("0", ("127.0.0.1", 0)), ("0.0.0.0:80", ("0.0.0.0", 80)),
    ("localhost:9000", ("localhost", 9000)), ("[::1]:8000", ("::1", 8000)),
])  # fmt: skip
def test_parse_address(text: str, expected: tuple[str, int]) -> None:
    assert parse_address(text) == expected


@pytest.mark.parametrize("bad", ["", "x", "host:", ":80", "1:2:3", "70000", "-1", "[::1]"])
def test_parse_address_refuses(bad: str) -> None:
    import argparse

    with pytest.raises(argparse.ArgumentTypeError):
        parse_address(bad)


@WALL_CLOCK
def test_pacer_never_runs_faster_than_asked() -> None:
    pacer = WallClockPacer(speed=5.0)
    pacer.task_started({})
    t0 = time.perf_counter()
    for k in range(26):  # 1 s of simulated frames at 25 fps
        pacer.frame(np.zeros((1, 1), np.uint8), _row(k), {})
    assert time.perf_counter() - t0 >= 1.0 / 5.0 - 1e-3
    with pytest.raises(ValueError):
        WallClockPacer(0)


@pytest.mark.slow
def test_request_stop_is_the_ctrl_c_path(tmp_path: Path) -> None:
    """POST /stop (with the page's token) ends a servo run exactly as Ctrl-C does: interrupted, robot stopped,
    exit code 130, telemetry kept."""
    out = tmp_path / "servo"
    proc = subprocess.Popen([sys.executable, "-m", "usrobot.cli", "servo", str(REPO / "configs" / "sim.yaml"),
                             "--out", str(out), "--no-plots", "--monitor", "0", "--monitor-linger", "0"],
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        line = proc.stderr.readline()
        assert line.startswith("monitor: http://127.0.0.1:"), line
        url = line.split()[1]
        _wait_for(lambda: json.loads(get(url + "state.json")[2])["frame_seq"] > 3)
        token = get(url)[2].decode().split('"token": "')[1].split('"')[0]
        assert post(url + "stop", headers={"X-Monitor-Token": token})[0] == 202
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reason"] == "interrupted" and summary["iterations"] > 3


@pytest.mark.slow  # the monitor's child process
def test_handed_over_frames_are_never_torn(tmp_path: Path) -> None:
    """Uniform frames whose gray level encodes their index, offered as fast as the loop can: every frame the
    monitor shows is whole and is the one its telemetry row names (the writer copies only when asked)."""
    with LiveMonitor("127.0.0.1", 0, tmp_path, max_fps=1000) as mon:
        mon.task_started({"kind": "servo"})
        imgs = [np.full((576, 768), 20 + 10 * v, np.uint8) for v in range(20)]
        checked = 0
        k = 0
        deadline = time.monotonic() + 60
        while checked < 15 and time.monotonic() < deadline:
            for _ in range(200):
                row = _row(k)
                mon.frame(imgs[k % 20], row, _features(0))
                k += 1
            st = json.loads(get(mon.url + "state.json")[2])
            _, hdr, body = get(mon.url + "frame.jpg")
            if int(hdr["X-Frame-Seq"]) != st["frame_seq"] or not st["frame"]:
                continue  # a newer frame came between the two requests
            img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_GRAYSCALE)
            stripe = img[30:540, 600:700]  # clear of the overlays
            expected = 20 + 10 * (int(st["frame"]["frame"]) % 20)
            assert abs(float(np.percentile(stripe, 2)) - expected) <= 3
            assert abs(float(np.percentile(stripe, 98)) - expected) <= 3
            checked += 1
        assert checked >= 15


FAULTS = [
    ("robot", {"kind": "protective_stop", "at_s": 0.6}, "robot_fault"),
    ("image_source", {"kind": "blank_frames", "at_s": 0.6}, "features_lost"),
    ("enable_switch", {"kind": "release", "at_s": 0.6}, "switch_released"),
]


@pytest.mark.slow  # three servo tasks and the monitor's child process
def test_the_page_state_gives_the_stop_reason_of_real_servo_tasks(tmp_path: Path) -> None:
    """Simulated servo tasks with an injected fault each, watched by one monitor (paced at 10x real time): the
    state names why each stopped, and the rows of lost frames reach it."""
    from conftest import apply_edits

    from usrobot.config import parse_config, read_yaml
    from usrobot.runtime import open_devices
    from usrobot.servo.task import ServoTask

    with LiveMonitor("127.0.0.1", 0, tmp_path, max_fps=1000) as mon:
        for block, fault, reason in FAULTS:
            edits = {f"{block}.faults": [fault]}
            if block == "enable_switch":
                edits["enable_switch.driver"] = "sim"
            data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
            cfg = parse_config(data, str(REPO / "configs" / "sim.yaml"))
            with open_devices(cfg) as dev:
                res = ServoTask.from_config(cfg, dev, observer=Tee(mon, WallClockPacer(10.0))).run()
            assert res.reason == reason
            def ended(reason: str = reason) -> dict | None:
                # the result is published at once, the rows as the child reads them from the ring: a loaded
                # machine showed the result with the row of a frame before the lost ones; wait for both
                s = json.loads(get(mon.url + "state.json")[2])
                if s["task"].get("result", {}).get("reason") != reason:
                    return None
                return s if reason != "features_lost" or (s.get("row") or {}).get("n_found") == 0 else None

            st = _wait_for(ended)
            assert st["task"]["result"]["message"] == res.message
            if reason == "features_lost":  # the rows of the frames without sections reached the page
                assert st["row"]["n_found"] == 0 and st["row"]["err_max_px"] is None


class _Recorder(Observer):
    """What the core sends the observer: task kinds, their ends, the features of each kind's frames."""

    def __init__(self) -> None:
        self.tasks: list[dict] = []
        self.ended: list[dict] = []
        self.frames: dict[str, list[dict]] = {}
        self.events: list[tuple[str, dict]] = []

    def task_started(self, info) -> None:
        self.tasks.append(dict(info))

    def frame(self, image, row, features) -> None:
        kind = self.tasks[-1]["kind"]
        if len(self.frames.setdefault(kind, [])) < 2000:
            self.frames[kind].append({**features, "t_s": float(row[INDEX["t_s"]]), "n_found": features["n_found"]})

    def task_ended(self, info) -> None:
        self.ended.append(dict(info))

    def campaign(self, event, info) -> None:
        self.events.append((event, dict(info)))


@pytest.mark.slow
def test_a_campaign_reaches_the_page_state(tmp_path: Path) -> None:
    """A short simulated campaign watched by the monitor: what the core sends (poses, solves of the servo model
    with the calibration so far, verification, validation sweep, the end) is what /state.json carries, with the
    keys the page reads; pose frames carry the wire directions and scales the traces are drawn from."""
    from conftest import SHORT_MONITOR_CAMPAIGN, apply_edits

    from usrobot.campaign import run_campaign
    from usrobot.config import parse_config, read_yaml

    edits = SHORT_MONITOR_CAMPAIGN
    cfg = parse_config(apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits), "short.yaml")
    rec = _Recorder()
    out = tmp_path / "campaign"
    out.mkdir()
    with LiveMonitor("127.0.0.1", 0, out) as mon:
        outcome = run_campaign(cfg, out, progress=False, observer=Tee(mon, rec))
        assert outcome.completed, outcome.message
        st = _wait_for(lambda: (s := json.loads(get(mon.url + "state.json")[2]))["campaign"].get("finished") and s)
    kinds = [t["kind"] for t in rec.tasks]
    n = 7 + cfg.campaign.holdout_poses  # the solve's poses, then the validation (holdout) poses
    assert cfg.campaign.holdout_poses == 5
    assert kinds == ["pose"] * n + ["verification"] * 2 + ["validation sweep"]
    assert [t["pose_index"] for t in rec.tasks[:n]] == list(range(n))
    assert [t["servo_model"] for t in rec.tasks[n:]] == ["rough", "calibrated", "calibrated"]
    assert rec.tasks[6]["servo_model"] == 6  # the 7th pose servoes on the solve of the first six samples
    assert len(rec.ended) == n + 3 and rec.ended[-1]["reason"] == "completed"
    pose_frames = [f for f in rec.frames["pose"] if f["state"] != "lost"]
    assert pose_frames and all(f["u_probe"].shape == (2, 3) and f["scales_m_per_px"].shape == (2,)
                               for f in pose_frames)  # fmt: skip
    assert np.allclose(pose_frames[0]["scales_m_per_px"], cfg.probe.initial_calibration.scales)
    sweep = rec.frames["validation sweep"]
    assert len(sweep) > 50 and sum(f["n_found"] >= 1 for f in sweep) > 0.8 * len(sweep)
    assert np.all(np.diff([f["t_s"] for f in sweep]) > 0)
    # the page's state
    c = st["campaign"]
    assert c["n_poses"] == n and c["todo"] == n
    assert [p["outcome"] for p in c["poses"]] == ["sample"] * n and all(p["pixel"] for p in c["poses"])
    assert [p["holdout"] for p in c["poses"]] == [False] * 7 + [True] * 5
    m = c["model"]
    assert m["n_samples"] == 7 and m["solve"]["used"] and m["rms_residual_mm"] == m["solve"]["rms_residual_mm"]
    truth = json.loads((out / "calibration.json").read_text())["error_vs_truth"]
    assert truth["translation_mm"] < 1.0
    assert set(m["calibration"]) == {"sx_m_per_px", "sy_m_per_px", "translation_m", "euler_xyz_deg"}
    assert c["finished"]["outcome"] == "completed" and c["finished"]["report_url"] == "/run/report.html"
    assert st["task"]["kind"] == "validation sweep" and st["task"]["result"]["reason"] == "completed"
