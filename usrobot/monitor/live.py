"""``--monitor``: the observer on the control thread and the monitor process it starts.

The servo loop's side is a copy into shared memory: each iteration's telemetry row into a ring, and, only when
the monitor process has asked for one (at most ``max_fps`` a second), the frame and its features into the
frame slot (``usrobot.monitor.shm``). Annotation, JPEG encoding and HTTP serving run in another process
(``python -m usrobot.monitor.child``, at a lower priority): they share no interpreter lock with the loop, and
nothing they do (or a client does to them) can make an observer call wait.
"""

from __future__ import annotations

import json
import logging
import math
import os
import select
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.interfaces import ConfigError
from usrobot.monitor import shm
from usrobot.monitor.hub import clean
from usrobot.observer import Observer
from usrobot.servo.telemetry import COLUMNS

log = logging.getLogger(__name__)

#: longest wait for the monitor process to listen (imports numpy and OpenCV first)
START_TIMEOUT_S = 30.0


class LiveMonitor(Observer):
    """Observer feeding a monitor process; ``start()`` before the run, ``finish()`` and ``close()`` after."""

    def __init__(
        self,
        host: str,
        port: int,
        run_dir: Path | None,
        *,
        title: str = "usrobot monitor",
        max_fps: float = 15.0,
        option: str = "--monitor",
    ) -> None:
        self.host, self.port, self.run_dir = host, port, run_dir
        self.title, self.max_fps, self.option = title, max_fps, option
        self.url = ""
        self.readonly = False
        self._block: shm.Block | None = None
        self._proc: subprocess.Popen | None = None
        self._task_id = 0
        self._state: dict[str, Any] = {"mode": "live", "title": title, "run": {"status": "running"}}
        self._broken = False

    # lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> str:
        """Start the monitor process and wait until it listens; ``ConfigError`` (exit 2) if it cannot."""
        block = shm.Block.create(len(COLUMNS))
        try:
            cmd = [
                sys.executable, "-m", "usrobot.monitor.child", str(block.path), self.host, str(self.port),
                str(self.run_dir.resolve()) if self.run_dir is not None else "", str(os.getpid()),
                repr(float(self.max_fps)), self.title, ",".join(COLUMNS),
            ]  # fmt: skip
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            reply = self._read_reply()
        finally:
            os.unlink(block.path)  # the monitor process has it mapped (or failed): nothing is left behind
        if not reply.get("ok"):
            block.close()
            self._reap()
            raise ConfigError(self.option, f"cannot serve on {self.host}:{self.port}: {reply.get('error')}")
        self._block = block
        self.url, self.readonly = reply["url"], bool(reply["readonly"])
        self._publish()
        return self.url

    def _read_reply(self) -> dict[str, Any]:
        assert self._proc is not None and self._proc.stdout is not None
        fd = self._proc.stdout.fileno()
        deadline = time.monotonic() + START_TIMEOUT_S
        buf = b""
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return {"ok": False, "error": f"the monitor process did not start within {START_TIMEOUT_S:g} s"}
            chunk = os.read(fd, 4096)
            if not chunk:
                return {"ok": False, "error": f"the monitor process exited (code {self._proc.wait()})"}
            buf += chunk
        try:
            return json.loads(buf.split(b"\n", 1)[0])
        except ValueError:
            return {"ok": False, "error": f"unexpected answer from the monitor process: {buf[:200]!r}"}

    def finish(self, exit_code: int | None, message: str = "") -> None:
        """The command is over: its exit code and message go on the page."""
        self._state["run"] = {"status": "ended", "exit_code": exit_code, "message": message}
        self._publish()

    def linger(self, seconds: float | None) -> None:
        """Keep serving after the run: ``seconds`` (None: until Ctrl-C); Ctrl-C ends it early."""
        if self._block is None or seconds == 0:
            return
        try:
            end = math.inf if seconds is None else time.monotonic() + seconds
            while time.monotonic() < end and self._proc is not None and self._proc.poll() is None:
                time.sleep(min(0.2, max(end - time.monotonic(), 0.0)))
        except KeyboardInterrupt:
            pass

    def close(self, flush_s: float = 1.0) -> None:
        """Let the monitor process read the final state (up to ``flush_s``), then end it."""
        block = self._block
        if block is not None:
            deadline = time.monotonic() + flush_s
            while block.header[shm.H_STATE_ACK] != block.header[shm.H_STATE_SEQ] and time.monotonic() < deadline:
                if self._proc is None or self._proc.poll() is not None:
                    break
                time.sleep(0.01)
        self._reap()
        if block is not None:
            self._block = None
            block.close()

    def _reap(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        for stream in (proc.stdin, proc.stdout):
            try:
                if stream is not None:
                    stream.close()  # EOF on its stdin: the monitor process ends
            except OSError:
                pass
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def __enter__(self) -> LiveMonitor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # observer hooks (control thread: copy and return) ---------------------------------------------------
    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        b = self._block
        if b is None or self._broken:
            return
        try:
            h = b.header
            k = int(h[shm.H_ROWS])
            slot = b.ring[k % shm.RING_ROWS]
            slot[: b.n_cols] = row
            slot[b.n_cols] = self._task_id
            h[shm.H_ROWS] = k + 1
            h[shm.H_OFFERED] += 1
            if h[shm.H_WANT]:
                self._hand_over(b, image, row, features)
        except Exception:  # never into the loop: the monitor goes dark, the servo goes on
            self._broken = True
            log.exception("monitor: frame hand-over failed; the monitor shows no more frames")

    def _hand_over(self, b: shm.Block, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        h, f = b.header, b.features
        h[shm.H_WANT] = 0
        rows, cols = image.shape[:2]
        stride = 1
        while (rows // stride + (rows % stride > 0)) * (cols // stride + (cols % stride > 0)) > shm.MAX_PIXELS:
            stride += 1
        img = image[::stride, ::stride] if stride > 1 else image
        r, c = img.shape[:2]
        b.image[: r * c].reshape(r, c)[...] = img if img.ndim == 2 else img[..., 0]
        b.frame_row[:] = row
        f[:] = np.nan
        f[shm.F_POINTS : shm.F_POINTS + 4] = np.asarray(features.get("points_px", np.full((2, 2), np.nan))).reshape(4)
        if features.get("target_px") is not None:
            f[shm.F_TARGET : shm.F_TARGET + 2] = features["target_px"]
        if features.get("roi") is not None:
            f[shm.F_ROI : shm.F_ROI + 4] = features["roi"]
        f[shm.F_N_FOUND] = features.get("n_found", 0)
        f[shm.F_FUSED] = bool(features.get("fused", False))
        state = features.get("state", "")
        f[shm.F_STATE] = shm.STATES.index(state) if state in shm.STATES else 0
        u, sc = features.get("u_probe"), features.get("scales_m_per_px")
        f[shm.F_HAS_U] = u is not None and sc is not None
        if u is not None and sc is not None:
            f[shm.F_U : shm.F_U + 6] = np.asarray(u).reshape(6)
            f[shm.F_SCALES : shm.F_SCALES + 2] = sc
        h[shm.H_IMG_ROWS], h[shm.H_IMG_COLS], h[shm.H_STRIDE] = r, c, stride
        h[shm.H_FRAME_TASK] = self._task_id
        h[shm.H_COPIED] += 1
        h[shm.H_FRAME_SEQ] += 1  # last: the reader copies once it sees the new sequence number

    def task_started(self, info: Mapping[str, Any]) -> None:
        self._task_id += 1
        self._state["task"] = {**info, "id": self._task_id, "status": "running"}
        self._publish()

    def task_ended(self, info: Mapping[str, Any]) -> None:
        task = self._state.get("task") or {}
        self._state["task"] = {**task, "status": "ended", "result": dict(info)}
        self._publish()

    def campaign(self, event: str, info: Mapping[str, Any]) -> None:
        c = self._state.setdefault("campaign", {"poses": []})
        if event == "started":
            c.update(info, status="running")
        elif event == "pose_done":  # what the page shows of it (the journaled sample: only its pixel)
            pose = {k: info.get(k) for k in ("pose_index", "outcome", "holdout", "time_s", "reason", "message")}
            sample = info.get("sample")
            if sample:
                pose["pixel"] = sample.get("pixel")
            c["poses"].append(pose)
        elif event == "model":
            c["model"] = dict(info)
        elif event == "finished":
            c.update(status="finished", finished=dict(info))
            report = info.get("report")
            if report and self.run_dir is not None:
                c["finished"]["report_url"] = "/run/" + Path(report).name
        self._publish()

    # state document ------------------------------------------------------------------------------------
    def _publish(self) -> None:
        b = self._block
        if b is None:
            return
        try:
            data = json.dumps(clean(self._state), separators=(",", ":")).encode()
            poses = self._state.get("campaign", {}).get("poses", [])
            while len(data) > shm.STATE_MAX and poses:  # a very long campaign: the oldest poses go first
                del poses[: max(1, len(poses) // 4)]
                data = json.dumps(clean(self._state), separators=(",", ":")).encode()
            h = b.header
            h[shm.H_STATE_SEQ] += 1  # odd: being written
            b.state[: len(data)] = np.frombuffer(data, np.uint8)
            h[shm.H_STATE_LEN] = len(data)
            h[shm.H_STATE_SEQ] += 1
        except Exception:
            log.exception("monitor: could not publish the run state")
