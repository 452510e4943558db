"""The block of shared memory between the control process (writer) and the monitor process (reader).

Nothing in it can make the writer wait. The frame slot is a hand-over: the reader sets ``WANT`` when it is
ready for a frame; the writer copies one only then (clearing ``WANT``, bumping ``FRAME_SEQ`` last); every other
frame is dropped at the cost of reading one flag. Telemetry rows go to a ring the reader drains (it skips what
it fell behind on); the run state is a JSON document under a sequence lock (odd while being written).
"""

from __future__ import annotations

import mmap
import os
import tempfile
from pathlib import Path

import numpy as np

MAGIC = 0x5553524F424D4F4E  # "USROBMON"
# header slots (int64)
H_MAGIC, H_FRAME_SEQ, H_WANT, H_ROWS, H_STATE_SEQ, H_STATE_LEN, H_IMG_ROWS, H_IMG_COLS, H_STRIDE = range(9)
H_FRAME_TASK, H_STATE_ACK, H_OFFERED, H_COPIED = range(9, 13)
N_HEADER = 16
# feature slots (float64)
F_POINTS, F_TARGET, F_ROI, F_N_FOUND, F_FUSED, F_STATE, F_HAS_U, F_U, F_SCALES = 0, 4, 6, 10, 11, 12, 13, 14, 20
N_FEATURES = 32
STATES = ("", "separated", "fused", "joined", "lost")
MAX_PIXELS = 2048 * 2048  # larger frames are handed over decimated (stride)
RING_ROWS = 4096
STATE_MAX = 4 << 20


def layout(n_cols: int) -> tuple[dict[str, tuple[int, tuple[int, ...], type]], int]:
    """Offsets, shapes and types of the parts for telemetry rows of ``n_cols`` values; the total size."""
    parts = {
        "header": ((N_HEADER,), np.int64),
        "features": ((N_FEATURES,), np.float64),
        "frame_row": ((n_cols,), np.float64),
        "ring": ((RING_ROWS, n_cols + 1), np.float64),  # last column: the task id the row belongs to
        "image": ((MAX_PIXELS,), np.uint8),
        "state": ((STATE_MAX,), np.uint8),
    }
    out, offset = {}, 0
    for name, (shape, dtype) in parts.items():
        out[name] = (offset, shape, dtype)
        offset += int(np.prod(shape)) * np.dtype(dtype).itemsize
        offset = (offset + 63) // 64 * 64
    return out, offset


class Block:
    """Numpy views on the shared file: ``header``, ``features``, ``frame_row``, ``ring``, ``image``, ``state``.

    ``ring`` holds telemetry rows of ``n_cols`` values: the servo's ``COLUMNS``, which the reader is told and need not
    import."""

    def __init__(self, path: Path, create: bool, n_cols: int) -> None:
        self.path = path
        self.n_cols = n_cols
        self._layout, size = layout(n_cols)
        fd = os.open(path, os.O_RDWR)
        try:
            if create:
                os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        for name, (offset, shape, dtype) in self._layout.items():
            n = int(np.prod(shape))
            setattr(self, name, np.frombuffer(self._mm, dtype, n, offset).reshape(shape))
        if create:
            self.ring[:] = 0.0  # touch every page now, not on the servo loop's first hand-over
            self.image[:] = 0
            self.header[H_MAGIC] = MAGIC
        elif self.header[H_MAGIC] != MAGIC:
            raise ValueError(f"{path} is not a monitor block")

    @classmethod
    def create(cls, n_cols: int) -> Block:
        """A new block in /dev/shm (or the temp folder); the creator unlinks it once the reader has it open."""
        where = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
        fd, name = tempfile.mkstemp(prefix="usrobot-monitor-", dir=where)
        os.close(fd)
        return cls(Path(name), create=True, n_cols=n_cols)

    def close(self) -> None:
        for name in self._layout:
            setattr(self, name, None)
        try:
            self._mm.close()
        except BufferError:  # a view is still alive somewhere: the mapping goes with the process
            pass
