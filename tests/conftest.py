"""Shared fixtures: paths to the repo's configs and to ../shared reference data."""

from __future__ import annotations

import ast
import gc
import os
import signal
import sys
from pathlib import Path

import pytest

# hypothesis loads the plug-ins other packages register with it; trio's (installed for selenium) costs 0.12 s of
# import in every test process and nothing here runs trio
os.environ.setdefault("HYPOTHESIS_NO_PLUGINS", "1")


def pytest_configure(config: pytest.Config) -> None:
    """Settings of the processes that run tests (not of pytest-xdist's controller, which runs none: it would
    import OpenCV and hypothesis, 0.6 s, before it starts the workers)."""
    if getattr(config.option, "numprocesses", None) and not hasattr(config, "workerinput"):
        return
    # the cyclic collector is off while the test modules are imported: what they import (300-500k objects) lives
    # until the session ends, and the full collections on the growing heap cost 0.3-0.4 s per worker; it is
    # switched on again once collection has ended (pytest_collection_finish)
    gc.disable()
    import cv2
    from hypothesis import HealthCheck, settings

    # property tests check values, never speed: hypothesis' timing health check (data generation "too slow") is
    # the one check here that depends on the machine's load (a property test failed once in a full run and did
    # not reproduce in 20,000 examples or 150 seeds run alone)
    settings.register_profile("usrobot", suppress_health_check=[HealthCheck.too_slow])
    settings.load_profile("usrobot")
    # one test process per core (pytest-xdist): OpenCV's own worker threads would only compete with the other
    # process (same results: the extractor's output is bitwise the same on a 7288-frame corpus either way)
    cv2.setNumThreads(1)
    # USROBOT_TEST_CV_UNOPTIMIZED=1: OpenCV's SIMD paths off, which changes the extractor's last bits as another
    # CPU would (with OPENBLAS_CORETYPE, the check that the closed-loop tests' margins hold on any machine)
    if os.environ.get("USROBOT_TEST_CV_UNOPTIMIZED") == "1":
        cv2.setUseOptimized(False)


#: xdist group of the tests that mostly wait on the wall clock (see pytest_xdist_auto_num_workers)
WALL_CLOCK = pytest.mark.xdist_group("wall_clock")


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one test process per core and one more. The tests of xdist group ``wall_clock`` (device doubles
    that keep wall-clock time: the UR's RTDE, V4L2, the monitor's pacing, CAN and the guard on the wall clock) spend
    most of their time waiting; they share that one process (``--dist loadgroup``) while the others compute."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return cores + 1


def pytest_collection_finish(session: pytest.Session) -> None:
    """What collection left alive (every module of the package and its libraries, the collected tests: 250-470k
    objects per worker) lives until the session ends: frozen out of the cyclic collector, whose full collections
    otherwise walk it 11-14 times per worker (2-4 s of CPU each in the quick loop). The collector, off during
    collection (pytest_configure), runs from here on."""
    gc.collect()
    gc.freeze()
    gc.enable()


REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
# the checkout's developer tools (benchmarks/) are not installed: the tests import them from here. Appended, not
# prepended: the checkout's usrobot/ has no drivers/ (setuptools maps it in), so it must not shadow the installed one
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))


def parsed_source(path: Path) -> ast.Module:
    """The syntax tree of a source file. Not kept: the architecture checks keep what they find in it (trees of the
    whole checkout kept for the session are 250k objects that every full collection walks, 0.4 s each)."""
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"../shared not found at {SHARED}: reference data absent on this machine")
    return SHARED


#: A short campaign of the default world for the live monitor's tests (7 poses, a 4 s validation sweep)
SHORT_MONITOR_CAMPAIGN = {
    "campaign.generate": {"count": 7, "seed": 5, "max_tilt_deg": 12,
                          "region_px": {"row_min": 140, "row_max": 440, "col_min": 180, "col_max": 590}},
    "campaign.hold_frames": 5,
    "campaign.validation": {"enabled": True, "duration_s": 4, "period_s": 2, "start_offset_m": [0.0, 0.12, 0.0]},
}  # fmt: skip


def _shipped_latency_s() -> float:
    import yaml

    return float(yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())["image_source"]["scanner_latency_s"])


#: The shipped sim configs' scanner latency (their world's, not told to the campaign: its temporal calibration
#: measures it), and the edit that gives a run that offset as a lab's measurement would (``usrobot latency``):
#: for the tests whose subject is not the latency and that open the devices without the campaign's temporal phase
#: (a servo task, a crossing check, a sweep), or whose timeline must not hold it (the fault matrix).
SHIPPED_LATENCY_S = _shipped_latency_s()
OFFSET_KNOWN = {"image_source.time_offset_s": -SHIPPED_LATENCY_S}


def apply_edits(data: dict, edits: dict) -> dict:
    """Set dotted keys (``"servo.timeout_s": 1.0``) in a loaded config mapping, creating sections; returns it."""
    for dotted, value in edits.items():
        node = data
        keys = dotted.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return data


@pytest.fixture
def keep_sigterm():
    """``cli.main`` installs SIGTERM and SIGINT handlers; give pytest its own back."""
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    yield
    for sig, handler in old.items():
        signal.signal(sig, handler)
