"""Recording of image streams (with the robot pose of each frame) to disk, for replay and offline work.

A session folder holds ``session.json`` (format, version, nominal frame period, ``time_offset_s``: the image
source's offset of the run, 0 when none; ``stamp_filter_frames``: the run's stamp filter, ``usrobot.stamps``),
one lossless PNG per frame and the append-only ``frames.jsonl``: one line per frame, ``{"index", "timestamp_s",
"file", "base_T_ee"}`` (the source's own stamp, without the offset and the filter; the robot pose read when the
frame was delivered, a 4x4 nested list or null), written after its PNG and flushed, so a crash loses at most the
frames still queued for the writer thread (none with ``background=False``), never a line's integrity beyond a
torn last line. ``read_session`` reads it back (the ``files`` image source replays it). The time of a frame's
content is its stamp, filtered as the run filtered it, + ``time_offset_s`` (``usrobot convert`` pairs it with the
recorded poses there).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from usrobot.interfaces import DriverError, Frame, ImageSource
from usrobot.stamps import MIN_FIT_FRAMES, window_for
from usrobot.wrappers import SourceWrapper

FRAMES_FILE = "frames.jsonl"
META_FILE = "session.json"
FORMAT = "usrobot-recording"
VERSION = 1


def _check_pose(base_T_ee: np.ndarray | None) -> list[list[float]] | None:
    if base_T_ee is None:
        return None
    T = np.asarray(base_T_ee, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"base_T_ee must be a finite 4x4 transform, got shape {T.shape}")
    return T.tolist()


class Recorder:
    """Writes frames (PNG, compression level 1 by default) and their poses into a new session folder.

    With ``background=True`` (default) a writer thread encodes and stores the frames in order, so the caller
    pays a copy, not the PNG encoding (5-15 ms for 576x768); when its queue is full ``write`` waits rather
    than drop a frame. A writer error is raised by the next ``write``, ``flush`` or ``close``.
    """

    def __init__(
        self,
        directory: str | Path,
        frame_period_s: float | None = None,
        png_compression: int = 1,
        background: bool = True,
        queue_frames: int = 64,
        time_offset_s: float = 0.0,
        stamp_filter_frames: int = 0,
    ) -> None:
        self.directory = Path(directory)
        if (self.directory / FRAMES_FILE).exists():
            raise DriverError(f"recording: {self.directory} already holds a recording; record into a new folder")
        if not 0 <= png_compression <= 9:
            raise ValueError("png_compression must be 0..9")
        if frame_period_s is not None and not 0 < frame_period_s < math.inf:
            raise ValueError("frame_period_s must be positive and finite")
        if not math.isfinite(time_offset_s):
            raise ValueError("time_offset_s must be finite")
        self._params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._meta = {"format": FORMAT, "version": VERSION, "frame_period_s": frame_period_s,
                          "time_offset_s": float(time_offset_s), "stamp_filter_frames": int(stamp_filter_frames)}
            (self.directory / META_FILE).write_text(json.dumps(self._meta) + "\n", encoding="utf-8")
            self._journal = (self.directory / FRAMES_FILE).open("a", encoding="utf-8")
        except OSError as exc:
            raise DriverError(f"recording: cannot create {self.directory}: {exc}") from exc
        #: frames stored on disk (PNG and journal line)
        self.frames_written = 0
        self._accepted = 0
        self._closed = False
        self._error: DriverError | None = None
        self._queue: queue.Queue[tuple[np.ndarray, str, dict] | None] | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, queue_frames))
            self._thread = threading.Thread(target=self._run, name="usrobot-recorder", daemon=True)
            self._thread.start()

    def set_time_offset(self, time_offset_s: float) -> None:
        """The session's offset measured during the run (a campaign's temporal calibration): ``session.json`` rewritten.

        One offset holds for every frame of a session (the scanner's latency), those recorded before it was known
        too: the frames keep their own stamps."""
        if not math.isfinite(time_offset_s):
            raise ValueError("time_offset_s must be finite")
        self._rewrite(time_offset_s=float(time_offset_s))

    def opened(self, source: ImageSource) -> None:
        """The opened source's frame period and stamp filter window, in ``session.json``.

        A grabber learns its device's rate once open, and a replayed session says its own window
        (``usrobot.stamps.window_for``): a replay and ``usrobot convert`` then filter the recorded stamps as the
        run did."""
        period = source.frame_period_s
        if not 0 < period < math.inf:
            raise ValueError("frame_period_s must be positive and finite")
        self._rewrite(frame_period_s=float(period),
                      stamp_filter_frames=window_for(source, self._meta["stamp_filter_frames"]))

    def _rewrite(self, **keys: Any) -> None:
        self._meta = {**self._meta, **keys}
        tmp = self.directory / (META_FILE + ".tmp")
        try:
            tmp.write_text(json.dumps(self._meta) + "\n", encoding="utf-8")
            os.replace(tmp, self.directory / META_FILE)
        except OSError as exc:
            raise DriverError(f"recording: cannot rewrite {self.directory / META_FILE}: {exc}") from exc

    def write(self, frame: Frame, base_T_ee: np.ndarray | None = None) -> Path:
        """Record one frame (2-D uint8) and the pose it was grabbed at; returns the path its PNG gets."""
        if self._closed:
            raise DriverError(f"recording: {self.directory} is closed")
        self._raise_error()
        img = frame.image
        if not (isinstance(img, np.ndarray) and img.ndim == 2 and img.dtype == np.uint8):
            raise ValueError("recording: a frame must be a 2-D uint8 array")
        if not math.isfinite(frame.timestamp_s):
            raise ValueError("recording: frame timestamp is not finite")
        pose = _check_pose(base_T_ee)
        name = f"frame_{self._accepted:07d}.png"
        line = {"index": int(frame.index), "timestamp_s": float(frame.timestamp_s), "file": name, "base_T_ee": pose}
        self._accepted += 1
        if self._queue is None:
            try:
                self._store(img, name, line)
            except DriverError as exc:
                self._error = exc
                raise
        else:
            self._queue.put((img.copy(), name, line))
        return self.directory / name

    def _store(self, img: np.ndarray, name: str, line: dict) -> None:
        """PNG first, then its journal line (flushed): a line always names a complete file."""
        path = self.directory / name
        try:
            ok = cv2.imwrite(str(path), img, self._params)
        except cv2.error as exc:
            raise DriverError(f"recording: cannot write {path}: {exc}") from exc
        if not ok:
            raise DriverError(f"recording: cannot write {path} (disk full or not writable?)")
        try:
            self._journal.write(json.dumps(line) + "\n")
            self._journal.flush()
        except OSError as exc:
            raise DriverError(f"recording: cannot append to {self.directory / FRAMES_FILE}: {exc}") from exc
        self.frames_written += 1

    def _run(self) -> None:
        """Writer thread: store queued frames in order; after an error, store nothing more."""
        assert self._queue is not None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    try:
                        self._store(*item)
                    except Exception as exc:  # the thread must survive, or write() would block forever
                        self._error = (
                            exc
                            if isinstance(exc, DriverError)
                            else DriverError(f"recording: writer failed: {type(exc).__name__}: {exc}")
                        )
            finally:
                self._queue.task_done()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise DriverError(str(self._error)) from self._error

    def flush(self) -> None:
        """Wait until every accepted frame is on disk; raises the writer's error, if any."""
        if self._queue is not None:
            self._queue.join()
        self._raise_error()

    def close(self) -> None:
        """Store what is queued, close the journal (idempotent); raises the writer's error, if any."""
        if self._closed:
            return
        self._closed = True
        if self._queue is not None:
            self._queue.put(None)
            self._thread.join()
        self._journal.close()
        self._raise_error()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RecordingSource(SourceWrapper):
    """Wraps any image source and records every frame it delivers (with ``pose_fn()``'s pose, when given)."""

    description = "records the frames of another image source to a session folder"

    def __init__(
        self,
        source: ImageSource,
        recorder: Recorder,
        pose_fn: Callable[[], np.ndarray | None] | None = None,
    ) -> None:
        super().__init__(source)
        self.recorder = recorder
        self.pose_fn = pose_fn

    def open(self) -> None:
        super().open()
        self.recorder.opened(self.inner)

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            self.recorder.close()

    def grab(self, timeout_s: float = 1.0) -> Frame:
        frame = self.inner.grab(timeout_s)
        self.recorder.write(frame, self.pose_fn() if self.pose_fn else None)
        return frame


@dataclass(frozen=True)
class RecordedFrame:
    """One line of ``frames.jsonl``: the source's frame index, its timestamp, its PNG, its pose (or None)."""

    index: int
    timestamp_s: float
    path: Path
    base_T_ee: np.ndarray | None


@dataclass(frozen=True)
class Session:
    """A recorded session read back: its frames in order, nominal period, and whether a torn line was dropped.

    A torn last line is what a crash while writing leaves."""

    directory: Path
    frames: list[RecordedFrame]
    frame_period_s: float | None
    torn_tail: bool
    time_offset_s: float = 0.0  #: the run's image-source offset: content time = stamp + this (0 in older sessions)
    #: the run's ``image_source.stamp_filter_frames`` (0 in older sessions): the stamps the run used are the
    #: recorded ones filtered so (``usrobot.stamps.filter_stamps``)
    stamp_filter_frames: int = 0

    def __len__(self) -> int:
        return len(self.frames)

    def load_image(self, k: int) -> np.ndarray:
        """The k-th recorded picture as 2-D uint8; ``DriverError`` naming the file if it is unreadable."""
        path = self.frames[k].path
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DriverError(f"recording: {path} is not a readable image")
        return img


def is_session(path: str | Path) -> bool:
    """True if ``path`` is a folder written by ``Recorder``."""
    return (Path(path) / FRAMES_FILE).is_file()


def _parse(directory: Path, lineno: int, text: str) -> RecordedFrame:
    where = f"{directory / FRAMES_FILE}:{lineno}"
    try:
        d = json.loads(text)
        index, ts, name, pose = d["index"], d["timestamp_s"], d["file"], d["base_T_ee"]
    except (ValueError, KeyError, TypeError) as exc:
        raise DriverError(f"recording: {where}: not a frame record ({exc})") from None
    if not isinstance(index, int) or isinstance(index, bool):
        raise DriverError(f"recording: {where}: index must be an integer")
    if not isinstance(ts, (int, float)) or not math.isfinite(ts):
        raise DriverError(f"recording: {where}: timestamp_s must be a finite number")
    if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
        raise DriverError(f"recording: {where}: file must be a plain file name in the session folder")
    try:
        T = None if pose is None else np.array(_check_pose(np.asarray(pose, dtype=float)))
    except (ValueError, TypeError) as exc:
        raise DriverError(f"recording: {where}: base_T_ee: {exc}") from None
    path = directory / name
    if not path.is_file():
        raise DriverError(f"recording: {where}: frame file {path} is missing")
    return RecordedFrame(index=index, timestamp_s=float(ts), path=path, base_T_ee=T)


def read_session(directory: str | Path) -> Session:
    """Read a session folder; a torn last line is dropped, any other bad line is a ``DriverError``."""
    directory = Path(directory)
    journal = directory / FRAMES_FILE
    try:
        text = journal.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DriverError(f"recording: cannot read {journal}: {exc}") from exc
    period, offset, filter_frames = None, 0.0, 0
    meta_path = directory / META_FILE
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if meta.get("format") != FORMAT or meta.get("version") != VERSION:
                raise ValueError(f"format {meta.get('format')!r} version {meta.get('version')!r}")
            period = meta.get("frame_period_s")
            if period is not None and not (isinstance(period, (int, float)) and 0 < period < math.inf):
                raise ValueError(f"frame_period_s {period!r}")
            offset = meta.get("time_offset_s", 0.0)
            if isinstance(offset, bool) or not (isinstance(offset, (int, float)) and math.isfinite(offset)):
                raise ValueError(f"time_offset_s {offset!r}")
            filter_frames = meta.get("stamp_filter_frames", 0)
            if isinstance(filter_frames, bool) or not isinstance(filter_frames, int) or not (
                    filter_frames == 0 or filter_frames >= MIN_FIT_FRAMES):
                raise ValueError(f"stamp_filter_frames {filter_frames!r} (0 or at least {MIN_FIT_FRAMES})")
            if filter_frames and period is None:
                raise ValueError("stamp_filter_frames without frame_period_s")
        except (OSError, ValueError, AttributeError) as exc:
            raise DriverError(f"recording: {meta_path}: not a usrobot recording header ({exc})") from None
    lines = text.split("\n")
    torn = lines[-1] != ""  # the writer always ends a record with a newline
    complete = lines[:-1]
    frames = [_parse(directory, k + 1, ln) for k, ln in enumerate(complete)]
    for a, b in itertools.pairwise(frames):
        if b.timestamp_s < a.timestamp_s:
            raise DriverError(f"recording: {journal}: timestamps go backwards at frame index {b.index}")
    return Session(directory=directory, frames=frames, frame_period_s=period, torn_tail=torn,
                   time_offset_s=float(offset), stamp_filter_frames=filter_frames)
