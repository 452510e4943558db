"""``usrobot inspect PATH``: a recording through the feature extractor, frame by frame, to tune ``vision:``.

The recording is a folder, a video, a recorded session, or whatever else the ``files`` image source reads; it is shown
with the live view's overlays and the extractor's diagnostics, so a lab can tune the ``vision:`` block for its probe.

Frames are chained as in the servo loop (``extract_points(image, previous)``). Without ``--monitor`` it prints
a summary (and ``--csv`` writes one line per frame); with it, the page steps through the recording and plots
the diagnostics of every frame. With ``--config``, the ``vision:`` block is read from that file, and read again
whenever the file changes."""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import sys
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

from usrobot import registry
from usrobot.config import read_yaml
from usrobot.interfaces import ConfigError, DriverContext, DriverError, EndOfRecording, ImageSource, WallClock
from usrobot.monitor.annotate import Overlay, draw, encode_jpeg
from usrobot.monitor.hub import Hub
from usrobot.vision.extract import PointsResult, extract_points
from usrobot.vision.params import VisionParams

log = logging.getLogger(__name__)

COLUMNS = ("frame", "threshold", "n_blobs", "dropped", "distance_px", "n_found")
PLOTS = [
    {"col": "threshold", "title": "threshold level", "unit": "gray"},
    {"col": "distance_px", "title": "P1-P2 distance", "unit": "px"},
    {"col": "n_blobs", "title": "blobs in the size range", "unit": ""},
    {"col": "dropped", "title": "blobs dropped", "unit": ""},
    {"col": "n_found", "title": "sections found", "unit": ""},
]
#: frames kept decoded for stepping back and forth
CACHE_FRAMES = 256
#: a jump this close after a computed frame is chained from it (as the servo would have), else starts afresh
CHAIN_GAP = 300


def load_vision(config: Path | None) -> VisionParams:
    """The ``vision:`` block of ``config`` (defaults without one); a bad block is a ``ConfigError``."""
    if config is None:
        return VisionParams()
    data = read_yaml(config)
    block = data.get("vision") if isinstance(data, dict) else None
    try:
        return VisionParams(**(block or {}))
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in ("vision", *err["loc"]))
        raise ConfigError(where, err["msg"], str(config)) from None
    except TypeError as exc:
        raise ConfigError("vision", f"must be a mapping ({exc})", str(config)) from None


class Recording:
    """Frames of a recording by index, read through the ``files`` image source.

    Sequential; reopened to go back past its cache."""

    def __init__(self, path: Path, kind: str = "auto") -> None:
        self.path = path
        self.kind = kind
        self.count: int | None = None  # known once the end was read
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._src: ImageSource | None = None
        self._pos = 0
        self._open()

    def _open(self) -> None:
        self.close()
        cls = registry.resolve("image_source", "files", "image_source")
        try:
            opts = cls.Options(path=str(self.path.resolve()), kind=self.kind, realtime=False, loop=False)
        except pydantic.ValidationError as exc:
            raise ConfigError("inspect", exc.errors()[0]["msg"], str(self.path)) from None
        src = cls(opts, DriverContext(clock=WallClock(), config_dir=os.getcwd()))
        try:
            src.open()
        except DriverError as exc:
            raise ConfigError("PATH", str(exc), str(self.path)) from None
        self._src, self._pos = src, 0
        self.source_kind = getattr(src, "kind", "") or self.kind

    def get(self, k: int) -> np.ndarray | None:
        """Frame ``k`` (2-D uint8), or None past the end."""
        if k < 0 or (self.count is not None and k >= self.count):
            return None
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        if k < self._pos:
            self._open()
        assert self._src is not None
        while self._pos <= k:
            try:
                frame = self._src.grab()
            except EndOfRecording:
                self.count = self._pos
                return None
            self._cache[self._pos] = np.array(frame.image, copy=True)
            if len(self._cache) > CACHE_FRAMES:
                self._cache.popitem(last=False)
            self._pos += 1
        return self._cache[k]

    def close(self) -> None:
        if self._src is not None:
            self._src.close()
            self._src = None


def overlay_for(res: PointsResult, lines: tuple[str, ...] = ()) -> Overlay:
    state = "lost" if res.n_found == 0 else "fused" if res.fused else "separated" if res.n_found == 2 else "single"
    return Overlay(points_px=res.points_px, n_found=res.n_found, state=state, roi=res.diagnostics.roi, lines=lines)


def row_of(k: int, res: PointsResult) -> list[float]:
    d = res.diagnostics
    dist = float(np.hypot(*(res.points_px[1] - res.points_px[0]))) if res.n_found == 2 else math.nan
    return [k, d.threshold, d.n_blobs, d.dropped, dist, res.n_found]


class Inspector:
    """The chained extraction of a recording, the frame on show, the player; the monitor's controls."""

    def __init__(self, path: Path, config: Path | None, hub: Hub | None, kind: str = "auto") -> None:
        self.path, self.config, self.hub, self.kind = path, config, hub, kind
        self.params = load_vision(config)
        self.params_error = ""
        self._mtime = self._config_mtime()
        self.view = Recording(path, kind)
        self.results: dict[int, PointsResult] = {}
        self.index = 0
        self.playing = False
        self.generation = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        if hub is not None:
            hub.set_state({"mode": "inspect", "title": f"usrobot inspect {path.name}", "run": {"status": "inspecting"},
                           "plots": PLOTS, "x": "frame"})  # fmt: skip

    def _config_mtime(self) -> float | None:
        try:
            return self.config.stat().st_mtime if self.config is not None else None
        except OSError:
            return None

    # extraction ------------------------------------------------------------------------------------------
    def result(self, k: int, rec: Recording) -> PointsResult | None:
        """Frame ``k``'s result, chained from the nearest computed frame before it (within CHAIN_GAP)."""
        if k in self.results:
            return self.results[k]
        j = max((i for i in range(max(k - CHAIN_GAP, 0), k) if i in self.results), default=None)
        start = k if j is None else j + 1
        res = None
        for i in range(start, k + 1):
            img = rec.get(i)
            if img is None:
                return None
            res = extract_points(img, self.results.get(i - 1), self.params)
            self.results[i] = res
        return res

    def run_pass(self, on_row=None, stop: threading.Event | None = None) -> int:
        """Extract every frame in order (a separate reader); ``on_row(k, row)`` per frame. Frames done."""
        gen = self.generation
        rec = Recording(self.path, self.kind)
        k = 0
        try:
            while not (stop is not None and stop.is_set()) and gen == self.generation:
                img = rec.get(k)
                if img is None:
                    break
                with self._lock:
                    if gen != self.generation:
                        break
                    res = self.results.get(k) or extract_points(img, self.results.get(k - 1), self.params)
                    self.results[k] = res
                if on_row is not None:
                    on_row(k, row_of(k, res))
                k += 1
            if rec.count is not None:
                self.view.count = rec.count
        finally:
            rec.close()
        return k

    # the page ---------------------------------------------------------------------------------------------
    def reload_params(self) -> bool:
        """Re-read ``--config`` if it changed; True if the parameters changed."""
        m = self._config_mtime()
        if m == self._mtime:
            return False
        self._mtime = m
        try:
            params = load_vision(self.config)
        except (ConfigError, OSError) as exc:
            self.params_error = str(exc)
            return True
        self.params_error = ""
        if params == self.params:
            return False
        with self._lock:
            self.params = params
            self.results.clear()
            self.generation += 1
        return True

    def show(self) -> None:
        """Render frame ``index`` into the hub, with its diagnostics in the state."""
        if self.hub is None:
            return
        with self._lock:
            k = self.index
            res = self.result(k, self.view)
            img = self.view.get(k)
            count = self.view.count
            end = count is not None and k >= count - 1
            if res is None or img is None:
                return
            d = res.diagnostics
            lines = (f"frame {k}{'' if count is None else f' / {count}'}  {res.method}",
                     f"threshold {d.threshold:.0f}  blobs {d.n_blobs} (dropped {d.dropped})")
            jpeg = encode_jpeg(draw(img, overlay_for(res, lines)))
            info = {
                "index": k, "count": count, "end": end, "playing": self.playing, "source": f"{self.path} "
                f"({self.view.source_kind})", "method": res.method, "n_found": res.n_found, "fused": res.fused,
                "points_px": res.points_px, "distance_px": res.distance_px, "diagnostics": dataclasses.asdict(d),
                "params": self.params.model_dump(),
                "params_source": str(self.config) if self.config else "defaults (no --config)",
                "params_error": self.params_error,
            }  # fmt: skip
        self.hub.publish_frame(jpeg, {"index": k, "points_px": res.points_px, "state": res.method})
        self.hub.update_state(inspect=info)

    def control(self, req: dict[str, Any]) -> dict[str, Any]:
        """``POST /control``: first, prev, next, last, seek (index), play, pause. Nothing here moves hardware."""
        act = req.get("action")
        with self._lock:
            last = (self.view.count - 1) if self.view.count is not None else max(self.results, default=0)
            if act == "first":
                self.index = 0
            elif act == "prev":
                self.index = max(self.index - 1, 0)
            elif act == "next":
                self.index = self.index + 1 if self.view.get(self.index + 1) is not None else self.index
            elif act == "last":
                self.index = max(last, 0)
            elif act == "seek":
                try:
                    k = int(req.get("index"))
                except (TypeError, ValueError):
                    raise ValueError("seek needs an integer 'index'") from None
                if self.view.get(k) is None:
                    raise ValueError(f"no frame {k}")
                self.index = k
            elif act in ("play", "pause"):
                self.playing = act == "play"
            else:
                raise ValueError(f"unknown action {act!r}")
        self.show()
        return {"ok": True, "index": self.index}

    def player(self, period_s: float) -> None:
        """Advance while playing; pick up config edits (then re-run the pass)."""
        while not self._stop.wait(period_s):
            if self.reload_params():
                threading.Thread(target=self._pass_to_hub, daemon=True).start()
                self.show()
            if self.playing:
                with self._lock:
                    if self.view.get(self.index + 1) is None:
                        self.playing = False
                    else:
                        self.index += 1
                self.show()

    def _pass_to_hub(self) -> None:
        assert self.hub is not None
        gen = self.generation
        batch: list[list[float]] = []
        task = gen + 1  # a new plot per parameter set

        def on_row(k: int, row: list[float]) -> None:
            batch.append(row)
            if len(batch) >= 50:
                self.hub.add_rows(task, batch, dict(zip(COLUMNS, row, strict=True)))
                batch.clear()

        self.run_pass(on_row, self._stop)
        if batch and gen == self.generation:
            self.hub.add_rows(task, batch, dict(zip(COLUMNS, batch[-1], strict=True)))
        if gen == self.generation:
            self.show()  # the frame count is known now

    def stop(self) -> None:
        self._stop.set()
        self.view.close()


# ---------------------------------------------------------------------------------------------------------
def summary_text(ins: Inspector, n: int) -> str:
    res = [ins.results[k] for k in range(n)]
    both = [r for r in res if r.n_found == 2]
    fused = sum(r.fused for r in both)
    methods: dict[str, int] = {}
    notes: dict[str, int] = {}
    for r in res:
        methods[r.method] = methods.get(r.method, 0) + 1
        if r.diagnostics.note:
            key = r.diagnostics.note.split(";")[0]
            notes[key] = notes.get(key, 0) + 1
    thr = np.array([r.diagnostics.threshold for r in res], dtype=float)
    thr = thr[np.isfinite(thr)]
    blobs = np.array([r.diagnostics.n_blobs for r in res])
    lines = [
        f"inspect: {ins.path} ({ins.view.source_kind}, {n} frames); vision from "
        f"{ins.config if ins.config else 'defaults'}",
        f"  both sections: {len(both)} ({len(both) - fused} separated, {fused} fused); "
        f"one: {sum(r.n_found == 1 for r in res)}; none: {sum(r.n_found == 0 for r in res)}",
        "  methods: " + ", ".join(f"{k} {v}" for k, v in sorted(methods.items())),
    ]
    if thr.size:
        lines.append(f"  threshold level: min {thr.min():.0f}, median {np.median(thr):.0f}, max {thr.max():.0f}")
    if blobs.size:
        lines.append(f"  blobs in the size range: median {np.median(blobs):.0f}, max {blobs.max()}; frames with blobs "
                     f"dropped: {sum(r.diagnostics.dropped > 0 for r in res)}")  # fmt: skip
    for k, v in sorted(notes.items(), key=lambda kv: -kv[1]):
        lines.append(f"  note in {v} frames: {k}")
    return "\n".join(lines)


CSV_FIELDS = (
    "frame", "n_found", "fused", "method", "p1_row", "p1_col", "p2_row", "p2_col", "distance_px", "threshold",
    "n_blobs", "dropped", "areas_px", "roi", "r_px", "d_c_px", "d_m_px", "aspect", "solver", "full_frame_retry",
    "note",
)  # fmt: skip


def write_csv(path: Path, ins: Inspector, n: int) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        for k in range(n):
            r = ins.results[k]
            d = r.diagnostics
            p = r.points_px.reshape(4).tolist()
            w.writerow([k, r.n_found, int(r.fused), r.method, *(f"{x:.3f}" for x in p), f"{r.distance_px:.3f}",
                        d.threshold, d.n_blobs, d.dropped, " ".join(f"{a:g}" for a in d.areas_px),
                        " ".join(str(x) for x in d.roi), f"{d.r_px:.3f}", f"{d.d_c_px:.3f}", f"{d.d_m_px:.3f}",
                        f"{d.aspect:.3f}", d.solver, int(d.full_frame_retry), d.note])  # fmt: skip


def run_inspect(
    path: Path,
    config: Path | None = None,
    monitor: tuple[str, int] | None = None,
    linger_s: float | None = None,
    csv_path: Path | None = None,
    kind: str = "auto",
) -> int:
    """``usrobot inspect``: summary (and CSV) of the whole recording, or the page until Ctrl-C / ``linger_s``."""
    if monitor is None:
        ins = Inspector(path, config, None, kind)
        try:
            n = ins.run_pass()
        finally:
            ins.stop()
        if n == 0:
            raise ConfigError("PATH", "no frame could be read", str(path))
        print(summary_text(ins, n))
        if csv_path is not None:
            write_csv(csv_path, ins, n)
            print(f"wrote {csv_path}")
        return 0
    from usrobot.monitor.server import MonitorHTTPServer

    hub = Hub(COLUMNS)
    ins = Inspector(path, config, hub, kind)
    try:
        server = MonitorHTTPServer(monitor, hub, run_dir=None, on_control=ins.control,
                                   title=f"usrobot inspect {path.name}")  # fmt: skip
    except OSError as exc:
        ins.stop()
        raise ConfigError("--monitor", f"cannot serve on {monitor[0]}:{monitor[1]}: {exc.strerror or exc}") from None
    server.start()
    how = "until Ctrl-C" if linger_s is None else f"for {linger_s:g} s"
    ro = " (read-only: non-loopback address)" if server.readonly else ""
    print(f"monitor: {server.url}{ro} ({path}, serving {how})", file=sys.stderr, flush=True)
    ins.show()
    threading.Thread(target=ins._pass_to_hub, name="inspect-pass", daemon=True).start()
    period = ins.view._src.frame_period_s if ins.view._src is not None else 0.04
    threading.Thread(target=ins.player, args=(period,), name="inspect-player", daemon=True).start()
    try:
        end = math.inf if linger_s is None else time.monotonic() + linger_s
        while time.monotonic() < end:
            time.sleep(min(0.2, max(end - time.monotonic(), 0.0)))
    except KeyboardInterrupt:
        pass
    finally:
        ins.stop()
        server.stop()
    return 0
