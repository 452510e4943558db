"""The monitor's store: newest JPEG, plot rows, run state.

Feeders write, HTTP handlers read, each under one short lock; nobody holds it while encoding or writing to a socket, so
a slow client cannot hold up a feeder."""

from __future__ import annotations

import itertools
import math
import threading
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

#: rows kept for the plots (the current task's; older rows are dropped first)
MAX_ROWS = 20_000
#: rows per stream message at most (a client that fell behind catches up over a few messages)
MAX_ROWS_PER_MESSAGE = 2_000


def finite_or_none(x: float) -> float | None:
    """JSON has no NaN / inf: they travel as null."""
    x = float(x)
    return x if math.isfinite(x) else None


def clean(obj: Any) -> Any:
    """``obj`` with NaN / inf as None and numpy values as Python ones, ready for strict JSON."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return clean(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    return str(obj)


@dataclass
class Cursor:
    """What one client has seen so far."""

    row_serial: int = 0  # serial of the next row it needs
    task_id: int = -1
    state_version: int = -1
    frame_seq: int = -1


class Hub:
    """Thread-safe newest-value store with a condition the stream handlers wait on."""

    def __init__(self, columns: Sequence[str]) -> None:
        self._cond = threading.Condition()
        self.columns = list(columns)
        self._rows: deque[tuple[int, list[float | None]]] = deque(maxlen=MAX_ROWS)
        self._serial = 0
        self._task_id = 0
        self._latest_row: dict[str, float | None] = {}
        self._jpeg = b""
        self._frame_seq = 0
        self._frame_info: dict[str, Any] = {}
        self._state: dict[str, Any] = {}
        self._state_version = 0
        self.closed = False

    # writers ------------------------------------------------------------------------------------------
    def add_rows(self, task_id: int, rows: Iterable[Sequence[float]], latest: dict[str, float | None]) -> None:
        """Append plot rows (values in ``columns`` order) of task ``task_id``; a new task starts a new plot."""
        with self._cond:
            if task_id != self._task_id:
                self._task_id = task_id
                self._rows.clear()
            for r in rows:
                self._rows.append((self._serial, [finite_or_none(x) for x in r]))
                self._serial += 1
            self._latest_row = clean(latest)
            self._cond.notify_all()

    def publish_frame(self, jpeg: bytes, info: dict[str, Any]) -> None:
        with self._cond:
            self._jpeg, self._frame_info = jpeg, clean(info)
            self._frame_seq += 1
            self._cond.notify_all()

    def set_state(self, state: dict[str, Any]) -> None:
        with self._cond:
            self._state = clean(state)
            self._state_version += 1
            self._cond.notify_all()

    def update_state(self, **parts: Any) -> None:
        with self._cond:
            self._state = {**self._state, **clean(parts)}
            self._state_version += 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    # readers ------------------------------------------------------------------------------------------
    def jpeg(self, after: int | None = None, timeout_s: float = 0.0) -> tuple[bytes, int]:
        """The newest JPEG and its sequence number; with ``after``, first wait for a newer one than that.

        The wait lasts up to ``timeout_s``: a long poll, the page asks for the next frame as soon as it has shown
        one."""
        with self._cond:
            if after is not None:
                self._cond.wait_for(lambda: self.closed or self._frame_seq > after, timeout_s)
            return self._jpeg, self._frame_seq

    def snapshot(self) -> dict[str, Any]:
        """``/state.json``: the latest telemetry row, the frame's overlay data, task / campaign / run state."""
        with self._cond:
            return {
                "row": self._latest_row,
                "frame_seq": self._frame_seq,
                "frame": self._frame_info,
                "task_id": self._task_id,
                **self._state,
            }

    def wait_message(self, cur: Cursor, timeout_s: float) -> dict[str, Any] | None:
        """The stream message for the next thing ``cur`` has not seen, ``cur`` advanced.

        Waits for it up to ``timeout_s``; ``{}`` on timeout (a heartbeat); None once the hub is closed."""
        with self._cond:
            self._cond.wait_for(lambda: self.closed or self._changed(cur), timeout_s)
            if self.closed:
                return None
            msg: dict[str, Any] = {}
            if cur.task_id != self._task_id:
                msg["reset"] = True
                cur.task_id = self._task_id
                cur.row_serial = 0
            first = self._rows[0][0] if self._rows else self._serial
            start = max(cur.row_serial, first)
            if start < self._serial:
                k0 = start - first
                k1 = min(len(self._rows), k0 + MAX_ROWS_PER_MESSAGE)
                msg["rows"] = [r for _, r in itertools.islice(self._rows, k0, k1)]
                cur.row_serial = first + k1
            if cur.state_version != self._state_version:
                msg["state"] = self._state
                msg["columns"] = self.columns
                cur.state_version = self._state_version
            if cur.frame_seq != self._frame_seq:
                msg["frame_seq"] = cur.frame_seq = self._frame_seq
                msg["frame"] = self._frame_info
            return msg

    def _changed(self, cur: Cursor) -> bool:
        return (
            cur.task_id != self._task_id
            or cur.row_serial < self._serial
            or cur.state_version != self._state_version
            or cur.frame_seq != self._frame_seq
        )
