"""Observers the monitor composes: a fan-out (``Tee``) and wall-clock pacing of a simulated run."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from usrobot.observer import Observer
from usrobot.servo.telemetry import INDEX


class Tee(Observer):
    """Every hook to each observer in turn."""

    def __init__(self, *observers: Observer) -> None:
        self.observers = observers

    def task_started(self, info: Mapping[str, Any]) -> None:
        for o in self.observers:
            o.task_started(info)

    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        for o in self.observers:
            o.frame(image, row, features)

    def task_ended(self, info: Mapping[str, Any]) -> None:
        for o in self.observers:
            o.task_ended(info)

    def campaign(self, event: str, info: Mapping[str, Any]) -> None:
        for o in self.observers:
            o.campaign(event, info)


class WallClockPacer(Observer):
    """Paces a run on the simulated clock to the wall clock (``speed`` times real time), so a person can watch.

    The one observer that waits on purpose: after each iteration's command (where a real grabber would wait for
    the next frame) it sleeps until the wall clock has caught up with the frame's simulated time. It never
    speeds anything up; a task that falls behind (a slow machine) is re-anchored instead of rushed. Only
    servo tasks and the validation sweep are paced: moves between them call no hook. Never install it on a
    wall-clock run.
    """

    #: behind by more than this, the pacing starts over from now instead of running fast to catch up
    MAX_LAG_S = 0.5

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = speed
        self._wall0: float | None = None
        self._sim0 = 0.0
        self.slept_s = 0.0

    def task_started(self, info: Mapping[str, Any]) -> None:
        self._wall0 = None

    def frame(self, image: np.ndarray, row: np.ndarray, features: Mapping[str, Any]) -> None:
        t = float(row[INDEX["t_s"]])
        now = time.perf_counter()
        if self._wall0 is None or not t == t:  # first frame of a task (or no time): anchor here
            self._wall0, self._sim0 = now, t if t == t else 0.0
            return
        due = self._wall0 + (t - self._sim0) / self.speed
        if due > now:
            time.sleep(due - now)
            self.slept_s += due - now
        elif now - due > self.MAX_LAG_S:
            self._wall0, self._sim0 = now, t
