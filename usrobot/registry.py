"""Driver registry: drivers are found by name through entry points, as python-can finds its interfaces.

Groups: ``usrobot.robots``, ``usrobot.image_sources``, ``usrobot.enable_switches``, and ``usrobot.worlds`` for
simulated worlds (the ``sim:`` block names the ``sim`` world). A lab registers its own driver (or world) from
its own package's ``pyproject.toml`` without touching usrobot.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from usrobot.interfaces import ConfigError, Driver, WorldPlugin

GROUPS: dict[str, str] = {
    "robot": "usrobot.robots",
    "image_source": "usrobot.image_sources",
    "enable_switch": "usrobot.enable_switches",
    "world": "usrobot.worlds",
}
#: the base class an entry point of each kind must load
BASES: dict[str, type] = {"world": WorldPlugin}


@dataclass(frozen=True)
class DriverInfo:
    """One registered driver: its kind, name, entry point and (once loaded) class or load error."""

    kind: str
    name: str
    entry_point: EntryPoint

    def load(self) -> type:
        """Import the driver (or world) class; an ImportError means an optional extra is missing."""
        cls = self.entry_point.load()
        base = BASES.get(self.kind, Driver)
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise TypeError(f"entry point {self.entry_point.value} is not a usrobot {base.__name__} class")
        return cls


def available(kind: str) -> dict[str, DriverInfo]:
    """Registered drivers of one kind (``robot``, ``image_source``, ``enable_switch``, ``world``), by name."""
    return {ep.name: DriverInfo(kind, ep.name, ep) for ep in _registered(entry_points, GROUPS[kind])}


@cache
def _registered(lookup: Callable[..., Any], group: str) -> tuple[EntryPoint, ...]:
    """The entry points of a group, read once per process.

    The lookup scans every installed distribution (about 2 ms), and a config load asks several times. Keyed by the
    lookup too, so a replaced one is asked afresh."""
    return tuple(lookup(group=group))


def resolve(kind: str, name: str, key_path: str) -> type:
    """Driver class for ``name``; unknown names and missing extras are config errors at ``key_path``."""
    drivers = available(kind)
    if name not in drivers:
        known = ", ".join(sorted(drivers)) or "none"
        what = "simulated world" if kind == "world" else f"{kind.replace('_', ' ')} driver"
        raise ConfigError(key_path, f"unknown {what} {name!r} (known: {known})")
    try:
        return drivers[name].load()
    except ImportError as exc:
        raise ConfigError(
            key_path, f"driver {name!r} needs a missing package ({exc.name or exc}); install its extra"
        ) from None


def describe(kind: str) -> list[tuple[str, str]]:
    """``(name, one-line description)`` of every registered driver of a kind, loading each to read it."""
    rows = []
    for name, info in sorted(available(kind).items()):
        try:
            desc = info.load().description or "(no description)"
        except Exception as exc:  # a broken or uninstallable third-party driver must not hide the others
            desc = f"(unavailable: {type(exc).__name__}: {exc})"
        rows.append((name, desc))
    return rows
