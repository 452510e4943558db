"""``usrobot.runtime``: what opening the devices does to the process while they run."""

from __future__ import annotations

import gc
from collections.abc import Callable

import pytest
from conftest import REPO

from usrobot.config import load_config
from usrobot.runtime import NO_FULL_COLLECTION, no_full_collections, open_devices


def _generations_collected(work: Callable[[], object]) -> list[int]:
    """The generations the cyclic collector collected (by itself) while ``work`` ran."""
    seen: list[int] = []

    def callback(phase: str, info: dict) -> None:
        if phase == "start":
            seen.append(info["generation"])

    gc.callbacks.append(callback)
    try:
        work()
    finally:
        gc.callbacks.remove(callback)
    return seen


def _long_lived_containers() -> list[list[int]]:
    """Enough containers kept alive to make the collector want a full collection: CPython runs one after ten
    young collections of the middle generation (7000 new containers each) once they have promoted a quarter as
    many objects as the last full collection left (the test process's are frozen, see conftest)."""
    return [[i] for i in range(max(len(gc.get_objects()) // 2, 100_000))]


def test_no_full_collection_while_the_devices_run() -> None:
    """A full collection stops every thread for hundreds of ms (a CANopen master's heartbeats, the guard's
    watchdog): none while the devices are open, young ones as usual, the collector's settings back after."""
    before = gc.get_threshold()
    gc.freeze()  # what the test process holds (a full collection then walks only what is new, and finds little)
    gc.collect()
    outside = _generations_collected(_long_lived_containers)
    assert 2 in outside  # the same work makes a full collection without the devices (the check can fail)
    gc.collect()
    with open_devices(load_config(REPO / "configs" / "sim.yaml")) as dev:
        dev.robot.pose()
        assert gc.get_threshold() == (*before[:2], NO_FULL_COLLECTION)
        inside = _generations_collected(_long_lived_containers)
    assert 2 not in inside and 1 in inside and 0 in inside
    assert gc.get_threshold() == before and gc.isenabled()


def test_the_collector_is_restored_after_an_error_and_when_nested() -> None:
    before = gc.get_threshold()
    with pytest.raises(RuntimeError), no_full_collections():
        with no_full_collections():
            pass
        assert gc.get_threshold() == (*before[:2], NO_FULL_COLLECTION)  # still inside the outer
        raise RuntimeError("a fault in the run")
    assert gc.get_threshold() == before
