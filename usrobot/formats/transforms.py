"""A small transform repository, as PLUS's ``vtkIGSIOTransformRepository``.

Named frames, static transforms (from a device set) and per-frame ones (from a sequence); any ``From -> To`` is found by
walking the graph.

``A_T_B`` maps points of frame B to frame A; PLUS names it ``BToATransform``. A composed transform is valid
only if every transform on its path is."""

from __future__ import annotations

from collections import deque

import numpy as np


class TransformGraph:
    """Frames connected by 4x4 transforms (each also usable inverted)."""

    def __init__(self) -> None:
        self._edges: dict[str, dict[str, tuple[np.ndarray, bool]]] = {}
        self._names: dict[str, str] = {}

    def _key(self, frame: str) -> str:
        k = frame.lower()
        self._names.setdefault(k, frame)
        return k

    def set(self, from_frame: str, to_frame: str, to_T_from: np.ndarray, valid: bool = True) -> None:
        """Add or replace ``from -> to`` (and its inverse)."""
        a, b = self._key(from_frame), self._key(to_frame)
        T = np.asarray(to_T_from, dtype=float)
        self._edges.setdefault(a, {})[b] = (T, valid)
        self._edges.setdefault(b, {})[a] = (np.linalg.inv(T), valid)

    def get(self, from_frame: str, to_frame: str) -> tuple[np.ndarray | None, bool]:
        """``to_T_from`` and whether it is valid; (None, False) if the frames are not connected."""
        a, b = from_frame.lower(), to_frame.lower()
        if a == b:
            return np.eye(4), True
        if a not in self._edges or b not in self._edges:
            return None, False
        prev: dict[str, str] = {a: a}
        queue = deque([a])
        while queue:
            n = queue.popleft()
            if n == b:
                break
            for m in self._edges[n]:
                if m not in prev:
                    prev[m] = n
                    queue.append(m)
        if b not in prev:
            return None, False
        T = np.eye(4)
        valid = True
        n = b
        while n != a:
            p = prev[n]
            E, ok = self._edges[p][n]
            T = T @ E  # n_T_p applied after the path so far (walking back from b)
            valid = valid and ok
            n = p
        return T, valid


def split_name(name: str) -> tuple[str, str]:
    """``"ImageToReference"`` (or ``...Transform``) -> ``("Image", "Reference")``."""
    base = name[: -len("Transform")] if name.endswith("Transform") and name != "Transform" else name
    i = base.find("To", 1)
    while i > 0:
        if i + 2 < len(base) and base[i + 2].isupper():
            return base[:i], base[i + 2:]
        i = base.find("To", i + 1)
    raise ValueError(f"{name!r} is not a transform name like ImageToReference")
