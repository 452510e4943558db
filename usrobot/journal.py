"""Append-only JSON-lines journal, fsync'ed per record, with torn-tail detection for crash recovery."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

from usrobot.outcome import Outcome


class JournalError(Exception):
    """The journal could not be written (disk full, I/O error): the run must stop."""

    outcome: ClassVar[Outcome] = Outcome.JOURNAL


class Journal:
    """One JSON object per line; each ``append`` is written, flushed and fsync'ed before it returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None

    def open(self) -> None:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def append(self, record: dict[str, Any]) -> None:
        """Write one record durably; raises ``JournalError`` (e.g. ENOSPC) after which nothing is assumed."""
        if self._fd is None:
            self.open()
        line = (json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n").encode()
        start: int | None = None
        try:
            start = os.lseek(self._fd, 0, os.SEEK_END)
            view = memoryview(line)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError as exc:
            self._cut(start)
            raise JournalError(f"cannot write {self.path}: {exc.strerror or exc}") from exc

    def _cut(self, size: int | None) -> None:
        """Undo a partial write (e.g. half a line before ENOSPC) so the journal keeps only whole records."""
        if size is None or self._fd is None:
            return
        try:
            os.ftruncate(self._fd, size)
        except OSError:
            pass  # the torn tail is then detected (and set aside) by ``resume``

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Journal:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_journal(path: str | Path) -> tuple[list[dict[str, Any]], str | None, int]:
    """Records of a journal, the torn last line (if any, text) and the byte length of the good part.

    Only the last line may be torn (a crash mid-write); a bad line elsewhere is corruption -> ValueError.
    """
    p = Path(path)
    if not p.exists():
        return [], None, 0
    raw = p.read_bytes()
    records: list[dict[str, Any]] = []
    good = 0
    lines = raw.split(b"\n")
    for i, line in enumerate(lines):
        last = i == len(lines) - 1
        if last and line == b"":
            break
        try:
            if last:
                raise ValueError("no newline at end")
            obj = json.loads(line.decode("utf-8"))
            if not isinstance(obj, dict):
                raise ValueError("not a JSON object")
        except (ValueError, UnicodeDecodeError) as exc:
            if last:
                return records, line.decode("utf-8", "replace"), good
            raise ValueError(f"{p}: line {i + 1}: corrupt record ({exc})") from None
        records.append(obj)
        good += len(line) + 1
    return records, None, good


def cut_torn_tail(path: str | Path) -> str | None:
    """Remove a torn last line in place (kept aside in ``<name>.torn``); returns it, or None if intact."""
    p = Path(path)
    _, torn, good = read_journal(p)
    if torn is None:
        return None
    with open(p.with_suffix(p.suffix + ".torn"), "a", encoding="utf-8") as fh:
        fh.write(torn + "\n")
    with open(p, "r+b") as fh:
        fh.truncate(good)
        fh.flush()
        os.fsync(fh.fileno())
    return torn
