"""Shared fixtures: paths to the repo's configs and to ../shared reference data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"../shared not found at {SHARED}: reference data absent on this machine")
    return SHARED


def apply_edits(data: dict, edits: dict) -> dict:
    """Set dotted keys (``"servo.timeout_s": 1.0``) in a loaded config mapping, creating sections; returns it."""
    for dotted, value in edits.items():
        node = data
        keys = dotted.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return data
