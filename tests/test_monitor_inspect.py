"""``usrobot inspect``: recordings through the extractor, summary and CSV, the stepping page, config reloads."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from usrobot import cli
from usrobot.monitor.hub import Hub
from usrobot.monitor.inspect import COLUMNS, Inspector, run_inspect
from usrobot.monitor.server import MonitorHTTPServer
from usrobot.sim.render import Renderer, RenderParams

N = 30


def _centers(k: int) -> np.ndarray:
    """Two sections approaching, touching (frames ~12-17) and parting again."""
    d = abs(k - 15) * 2.0 + 3.0
    return np.array([[200.0, 300.0 - d], [200.0 + 0.3 * d, 300.0 + d]])


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    r = Renderer((240, 480), RenderParams(radius_px=5.0, seed=1))
    return [r.render(_centers(k)) for k in range(N)]


@pytest.fixture
def folder(tmp_path: Path, frames) -> Path:
    d = tmp_path / "frames"
    d.mkdir()
    for k, img in enumerate(frames):
        cv2.imwrite(str(d / f"img{k}.png"), img)  # natural order: img2 before img10
    return d


def test_summary_and_csv_of_a_folder(folder: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "diag.csv"
    assert cli.main(["inspect", str(folder), "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"(folder, {N} frames)" in text and "threshold level" in text
    rows = list(csv.DictReader(out.open()))
    assert [int(r["frame"]) for r in rows] == list(range(N))
    both = [r for r in rows if r["n_found"] == "2"]
    assert len(both) == N and any(r["fused"] == "1" for r in rows) and any(r["fused"] == "0" for r in rows)
    for r in rows:  # separated frames: P1/P2 where they were drawn (identity kept, either order at the start)
        if r["fused"] == "0":
            got = np.array([[float(r["p1_row"]), float(r["p1_col"])], [float(r["p2_row"]), float(r["p2_col"])]])
            true = _centers(int(r["frame"]))
            err = min(np.abs(got - true).max(), np.abs(got[::-1] - true).max())
            assert err < 1.0, (r["frame"], got, true)


def test_vision_block_from_a_config_and_bad_configs(folder: Path, tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "lab.yaml"
    cfg.write_text("vision: {threshold_mode: fixed, threshold_level: 254}\nrobot: {driver: whatever}\n")
    assert cli.main(["inspect", str(folder), "--config", str(cfg)]) == 0
    assert "both sections: 0" in capsys.readouterr().out  # nothing is brighter than 254
    cfg.write_text("vision: {min_area_px: -1}\n")
    assert cli.main(["inspect", str(folder), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "lab.yaml" in err and "vision.min_area_px" in err
    assert cli.main(["inspect", str(tmp_path / "nothing-here")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_video_file(tmp_path: Path, frames, capsys) -> None:
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (480, 240), isColor=True)
    for img in frames:
        w.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    w.release()
    assert cli.main(["inspect", str(path), "--kind", "video"]) == 0
    out = capsys.readouterr().out
    assert f"(video, {N} frames)" in out and f"both sections: {N}" in out


def _get(url: str) -> bytes:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read()


def test_stepping_page_and_config_reload(folder: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "lab.yaml"
    cfg.write_text("vision: {min_area_px: 10}\n")
    hub = Hub(COLUMNS)
    ins = Inspector(folder, cfg, hub)
    srv = MonitorHTTPServer(("127.0.0.1", 0), hub, on_control=ins.control)
    srv.start()
    try:
        ins.show()
        ins._pass_to_hub()  # the whole recording's plot rows (the command runs this in a thread)
        assert ins.view.count == N
        assert ins.control({"action": "next"})["index"] == 1
        assert ins.control({"action": "last"})["index"] == N - 1
        assert ins.control({"action": "next"})["index"] == N - 1  # no frame after the last
        assert ins.control({"action": "seek", "index": 14})["index"] == 14
        assert ins.control({"action": "prev"})["index"] == 13
        with pytest.raises(ValueError):
            ins.control({"action": "seek", "index": N})
        with pytest.raises(ValueError):
            ins.control({"action": "jump"})
        st = json.loads(_get(srv.url + "state.json"))
        assert st["inspect"]["index"] == 13 and st["inspect"]["count"] == N and st["x"] == "frame"
        assert st["inspect"]["params"]["min_area_px"] == 10 and "threshold" in st["inspect"]["diagnostics"]
        img = cv2.imdecode(np.frombuffer(_get(srv.url + "frame.jpg"), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (240, 480, 3)
        # an edit of the config's vision: block is picked up, and the results are computed afresh
        cfg.write_text("vision: {min_area_px: 2000}\n")
        later = time.time() + 5
        import os

        os.utime(cfg, (later, later))
        assert ins.reload_params() and ins.params.min_area_px == 2000 and not ins.results
        ins.show()
        st = json.loads(_get(srv.url + "state.json"))
        assert st["inspect"]["n_found"] == 0 and st["inspect"]["params"]["min_area_px"] == 2000
        cfg.write_text("vision: {min_area_px: 0}\n")  # invalid: shown, the last good parameters kept
        os.utime(cfg, (later + 5, later + 5))
        assert ins.reload_params() and "vision.min_area_px" in ins.params_error and ins.params.min_area_px == 2000
    finally:
        ins.stop()
        srv.stop()


@pytest.mark.slow  # the command end to end, serving 0.5 s
def test_inspect_command_serves_then_exits(folder: Path) -> None:
    assert run_inspect(folder, monitor=("127.0.0.1", 0), linger_s=0.5) == 0
