"""Per-iteration telemetry of the servo loop: preallocated numpy rows, written to CSV in buffered blocks."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

COLUMNS = (
    "t_s", "frame", "u1", "v1", "u2", "v2", "n_found", "fused", "err_norm_px", "err_max_px",
    "theta_u_deg", "rank", "gain", "task_norm", "vx", "vy", "vz", "wx", "wy", "wz", "saturated",
    "compute_ms", "u1_base_x", "u1_base_y", "u1_base_z", "u2_base_x", "u2_base_y", "u2_base_z",
    "true_u1", "true_v1", "true_u2", "true_v2", "translation_only",
)  # fmt: skip
INDEX = {name: i for i, name in enumerate(COLUMNS)}
_ROW_FORMAT = ",".join(["%.9g"] * len(COLUMNS)) + "\n"  # what np.savetxt(fmt="%.9g", delimiter=",") writes


class Telemetry:
    """Growable table of iterations; optionally streamed to a CSV file every ``flush_every`` rows.

    When streaming, memory stays bounded: a full buffer is written out and reused instead of growing.
    """

    def __init__(self, path: str | Path | None = None, flush_every: int = 500, capacity: int = 4096) -> None:
        self._data = np.full((capacity, len(COLUMNS)), np.nan)
        self._n = 0
        self._flushed = 0
        self._flush_every = flush_every
        self._fh: io.TextIOBase | None = None
        if path is not None:
            self._fh = open(path, "w", encoding="utf-8", newline="")
            self._fh.write(",".join(COLUMNS) + "\n")

    def new_row(self) -> np.ndarray:
        """A fresh NaN row (a view into the table) for the caller to fill."""
        if self._n == self._data.shape[0]:
            if self._fh is not None:  # every row so far is complete: write them all, then reuse the buffer
                self._write(self._n)
                self._data[:] = np.nan
                self._n = self._flushed = 0
            else:
                grown = np.full((self._data.shape[0] * 2, len(COLUMNS)), np.nan)
                grown[: self._n] = self._data[: self._n]
                self._data = grown
        row = self._data[self._n]
        self._n += 1
        if self._fh is not None and self._n - self._flushed >= self._flush_every:
            self.flush()
        return row

    def flush(self) -> None:
        """Write the rows not yet written (all but the row being filled)."""
        if self._fh is not None:
            self._write(self._n - 1 if self._n > self._flushed else self._n)

    def _write(self, end: int) -> None:
        """Append rows ``[flushed, end)`` to the file as CSV lines, one ``write`` for the whole block."""
        if end > self._flushed:
            rows = self._data[self._flushed : end].tolist()
            self._fh.write("".join([_ROW_FORMAT % tuple(r) for r in rows]))
            self._flushed = end
            self._fh.flush()

    def close(self) -> None:
        """Write everything and close the file."""
        if self._fh is not None:
            self._write(self._n)
            self._fh.close()
            self._fh = None

    @property
    def array(self) -> np.ndarray:
        """The rows still held in memory (all of them unless streaming to a file recycled the buffer)."""
        return self._data[: self._n]

    def column(self, name: str) -> np.ndarray:
        return self.array[:, INDEX[name]]


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Load a telemetry CSV as columns (empty columns for a file with the header only)."""
    with open(path, encoding="utf-8") as fh:
        fh.readline()
        rows = fh.read()
    data = np.loadtxt(io.StringIO(rows), delimiter=",", ndmin=2) if rows.strip() else np.empty((0, len(COLUMNS)))
    return {name: data[:, i] for i, name in enumerate(COLUMNS)}
