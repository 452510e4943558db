"""A one-line progress display on stderr, only when stderr is a terminal (a log or a pipe gets nothing)."""

from __future__ import annotations

import sys
import time


class ProgressLine:
    """A progress line such as ``reconstruct: 120/10000 frames 1.2 %, 85 frames/s`` on a terminal's stderr.

    Only when stderr is a terminal; ``note`` (optional) is appended to the line."""

    def __init__(self, label: str, stream=None, min_interval_s: float = 0.2) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._open_line = False
        self.min_interval_s = min_interval_s

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if done < total and now - self._last < self.min_interval_s:
            return
        self._last = now
        rate = done / max(now - self.t0, 1e-9)
        pct = 100.0 * done / max(total, 1)
        tail = f", {note}" if note else ""
        self.stream.write(f"\r\x1b[K{self.label}: {done}/{total} frames {pct:5.1f} %, {rate:.0f} frames/s{tail}")
        self._open_line = done < total
        if not self._open_line:
            self.stream.write("\n")
        self.stream.flush()

    def finish(self) -> None:
        """End a line left open by a run that stopped before its total."""
        if self.enabled and self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False
