"""The monitor process: drains the shared block, annotates and encodes the newest frame, serves the page.

The shared block is ``usrobot.monitor.shm``'s. Started by ``LiveMonitor``; ends when its stdin closes (the run ended or
died).

    python -m usrobot.monitor.child BLOCK HOST PORT RUN_DIR PARENT_PID MAX_FPS TITLE COLUMNS

It imports neither the servo nor scipy (COLUMNS, the telemetry's column names, come on the command line): it
listens within a fraction of a second."""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from pathlib import Path

import numpy as np

from usrobot.monitor import shm
from usrobot.monitor.annotate import Overlay, draw, encode_jpeg
from usrobot.monitor.hub import Hub
from usrobot.monitor.server import MonitorHTTPServer

#: what the live page plots (x: t_s)
PLOT_COLUMNS = ("t_s", "err_max_px", "theta_u_deg", "gain", "rank", "compute_ms", "n_found")
PLOTS = [
    {"col": "err_max_px", "title": "visual error", "unit": "px", "log": True},
    {"col": "theta_u_deg", "title": "theta-u", "unit": "deg"},
    {"col": "gain", "title": "gain", "unit": ""},
    {"col": "rank", "title": "rank", "unit": ""},
    {"col": "compute_ms", "title": "iteration compute time", "unit": "ms"},
]
POLL_S = 0.005


class Feeder:
    """Copies what the control process left in the block into the hub."""

    def __init__(self, block: shm.Block, hub: Hub, max_fps: float, columns: list[str]) -> None:
        self.b, self.hub = block, hub
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self.min_period = 1.0 / max_fps
        self.rows_seen = 0
        self.state_seq = 0
        self.frame_seq = 0
        self.next_want = 0.0
        self.state: dict = {}
        self._plot_idx = [self.index[c] for c in PLOT_COLUMNS]
        self.requested = True  # WANT is ours to set only after we took the frame it brought
        self.b.header[shm.H_WANT] = 1

    def poll(self) -> None:
        """State first: rows written before a state change are then read in the same poll (seen with it)."""
        self._state()
        self._rows()
        self._frame()

    def _rows(self) -> None:
        h = self.b.header
        n = int(h[shm.H_ROWS])
        if n == self.rows_seen:
            return
        start = max(self.rows_seen, n - shm.RING_ROWS)
        idx = np.arange(start, n) % shm.RING_ROWS
        rows = self.b.ring[idx].copy()
        n2 = int(h[shm.H_ROWS])
        keep = np.arange(start, n) > n2 - shm.RING_ROWS  # not (being) overwritten while copying
        rows = rows[keep]
        self.rows_seen = n
        if not len(rows):
            return
        # one hub call per task (a task change resets the plots)
        tasks = rows[:, self.b.n_cols].astype(int)
        for t in np.unique(tasks):  # in order: task ids only grow
            part = rows[tasks == t]
            last = part[-1, : self.b.n_cols]
            latest = dict(zip(self.columns, last.tolist(), strict=True))
            self.hub.add_rows(int(t), part[:, self._plot_idx].tolist(), latest)

    def _state(self) -> None:
        h = self.b.header
        s1 = int(h[shm.H_STATE_SEQ])
        if s1 == self.state_seq or s1 % 2:
            return
        n = int(h[shm.H_STATE_LEN])
        data = self.b.state[:n].tobytes()
        if int(h[shm.H_STATE_SEQ]) != s1:
            return  # rewritten while copying: next poll
        self.state_seq = s1
        try:
            self.state = json.loads(data)
        except ValueError:
            return
        self.state["plots"] = PLOTS
        self.state["x"] = "t_s"
        self.hub.set_state(self.state)
        h[shm.H_STATE_ACK] = s1

    def _frame(self) -> None:
        b, h = self.b, self.b.header
        now = time.monotonic()
        seq = int(h[shm.H_FRAME_SEQ])
        if seq != self.frame_seq:
            self.frame_seq = seq
            r, c, stride = int(h[shm.H_IMG_ROWS]), int(h[shm.H_IMG_COLS]), int(h[shm.H_STRIDE])
            img = b.image[: r * c].reshape(r, c).copy()
            f = b.features.copy()
            row = b.frame_row.copy()
            self.next_want = now + self.min_period
            self.requested = False
            self._publish(img, f, row, stride)
        if not self.requested and now >= self.next_want:
            self.requested = True
            h[shm.H_WANT] = 1  # ready for the next frame; everything in between was dropped by the writer

    def _publish(self, img: np.ndarray, f: np.ndarray, row: np.ndarray, stride: int) -> None:
        state = shm.STATES[int(f[shm.F_STATE])] if np.isfinite(f[shm.F_STATE]) else ""
        has_u = bool(f[shm.F_HAS_U] == 1)
        roi = f[shm.F_ROI : shm.F_ROI + 4]
        ix = self.index
        t, err, tu = row[ix["t_s"]], row[ix["err_max_px"]], row[ix["theta_u_deg"]]
        task = self.state.get("task") or {}
        head = []
        if task.get("pose_index") is not None:
            head.append(f"pose {task['pose_index'] + 1}/{task.get('n_poses')}")
        elif task.get("kind") not in (None, "servo"):  # verification (rough / calibrated), validation sweep
            model = task.get("servo_model")
            head.append(task["kind"] + (f" ({model})" if task["kind"] == "verification" and model else ""))
        head.append(f"frame {row[ix['frame']]:.0f}  t {t:.2f} s")
        lines = ["  ".join(head)]
        if np.isfinite(err):
            lines.append(f"error {err:.2f} px  theta-u {tu:.2f} deg  gain {row[ix['gain']]:.3g}")
        ov = Overlay(
            points_px=f[shm.F_POINTS : shm.F_POINTS + 4].reshape(2, 2),
            n_found=int(f[shm.F_N_FOUND]) if np.isfinite(f[shm.F_N_FOUND]) else 0,
            state=state,
            target_px=f[shm.F_TARGET : shm.F_TARGET + 2],
            roi=tuple(int(x) for x in roi) if np.all(np.isfinite(roi)) else None,
            u_probe=f[shm.F_U : shm.F_U + 6].reshape(2, 3) if has_u else None,
            scales_m_per_px=f[shm.F_SCALES : shm.F_SCALES + 2] if has_u else None,
            lines=tuple(lines),
            stride=stride,
        )
        info = {
            "points_px": ov.points_px,
            "target_px": ov.target_px,
            "roi": ov.roi,
            "state": state,
            "n_found": ov.n_found,
            "frame": row[ix["frame"]],
            "t_s": t,
            "stride": stride,
        }
        self.hub.publish_frame(encode_jpeg(draw(img, ov)), info)


def main(argv: list[str]) -> int:
    path, host, port, run_dir, parent_pid, max_fps, title, columns = argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the run's; the run ends this process
    try:
        os.nice(10)  # the servo comes first when the CPUs are busy
    except OSError:
        pass
    cols = columns.split(",")
    block = shm.Block(Path(path), create=False, n_cols=len(cols))
    hub = Hub(PLOT_COLUMNS)
    pid = int(parent_pid)
    try:
        server = MonitorHTTPServer(
            (host, int(port)),
            hub,
            run_dir=Path(run_dir) if run_dir else None,
            on_stop=lambda: os.kill(pid, signal.SIGINT),  # the very path of Ctrl-C
            title=title,
        )
    except OSError as exc:
        print(json.dumps({"ok": False, "error": exc.strerror or str(exc)}), flush=True)
        return 1
    print(json.dumps({"ok": True, "url": server.url, "readonly": server.readonly}), flush=True)
    server.start()
    feeder = Feeder(block, hub, float(max_fps), cols)
    stdin = sys.stdin.fileno()
    try:
        while True:
            if select.select([stdin], [], [], POLL_S)[0] and not os.read(stdin, 4096):
                break  # the run closed our stdin, or died
            feeder.poll()
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
