"""The simulator's clock: simulated time, with the periodic threads of simulated hardware run in lockstep.

A ``usrobot.interfaces.Clock`` like the wall clock; the ``sim`` world (``usrobot.sim.world``) gives one to every run
it builds, and tests give one to a driver to run it faster than real time.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import ClassVar

from usrobot.interfaces import Clock

log = logging.getLogger(__name__)


@dataclass(eq=False)
class _Ticker:
    """A periodic thread registered on a ``SimClock``: its next due time and whether it is doing a period.

    Due times are ``start + k period`` (no drift)."""

    start: float
    period: float
    order: int
    thread: threading.Thread
    wake: threading.Condition
    k: int = 0
    running: bool = True

    @property
    def due(self) -> float:
        return self.start + self.k * self.period


class SimClock(Clock):
    """Simulated time: ``sleep_until`` jumps forward at once, so loops run as fast as the CPU allows.

    Periodic threads (``every``) run in lockstep with it, as a simulator steps its plug-ins: time that moves
    past a thread's due time stops there, lets that thread do its period's work and waits until it has (each
    due time in turn, earliest first, ties in registration order), so a driver's control cycle runs at its
    rate of simulated time whatever the speed of the machine. Time also holds while a ``hold_while`` predicate
    is true (simulated hardware still handling frames sent at this instant). Only the run's own thread moves
    time. Simulated hardware answers at the instant it is asked, and ``wait_for`` waits for the answer by that
    rule, not by the wall clock: a loaded machine makes a simulated run slower, never different.
    """

    simulated: ClassVar[bool] = True
    #: wall seconds a periodic thread may take over one period before a warning is logged (and again after as long)
    STALL_WARNING_S: ClassVar[float] = 5.0
    #: wall seconds between two looks at a periodic thread's ``stop`` event while it waits for its due time
    STOP_POLL_S: ClassVar[float] = 0.01
    #: a due time this close after the time slept to counts as reached (sums of frame periods drift by ulps)
    EPS_S: ClassVar[float] = 1e-9
    #: wall seconds between two looks at the ``hold_while`` predicates
    HOLD_POLL_S: ClassVar[float] = 0.0002
    #: wall seconds ``wait_for`` waits before it starts looking at them (an answer ends the wait at once; only one
    #: that never comes costs this)
    ANSWER_WAIT_S: ClassVar[float] = 0.002

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)  #: notified when a periodic thread finished a period
        self._tickers: list[_Ticker] = []
        self._holds: list[Callable[[], bool]] = []
        self._order = itertools.count()

    def now(self) -> float:
        return self._t

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            if any(tk.thread is threading.current_thread() for tk in self._tickers):
                raise RuntimeError("SimClock: a periodic thread cannot move simulated time")
            while True:
                self._wait_idle()
                due = [tk for tk in self._tickers if tk.due <= t_s + self.EPS_S]
                if not due:
                    break
                tk = min(due, key=lambda k: (k.due, k.order))
                self._t = max(self._t, tk.due)
                tk.running = True
                tk.wake.notify()
            if t_s > self._t:
                self._t = float(t_s)

    def _wait_idle(self) -> None:
        """Wait (lock held) until no periodic thread is doing a period and nothing holds time."""
        t0 = time.monotonic()
        warned = 0
        while True:
            busy = [tk.thread.name for tk in self._tickers if tk.running]
            if busy:
                self._idle.wait(self.STALL_WARNING_S)
            elif not self._settled():
                busy = ["hold_while"]
                self._idle.wait(self.HOLD_POLL_S)
            else:
                return
            warned = self._stall_warning(busy, t0, warned)

    def _stall_warning(self, busy: list[str], t0: float, warned: int) -> int:
        """Log each ``STALL_WARNING_S`` of wall time spent waiting for ``busy``; the count of warnings so far."""
        waited = time.monotonic() - t0
        if waited > self.STALL_WARNING_S * (warned + 1):
            warned += 1
            log.warning("SimClock: %s busy for %.0f s of wall time at t = %.3f s", busy, waited, self._t)
        return warned

    def _settled(self) -> bool:
        """Whether nothing holds time: every ``hold_while`` predicate false, twice in a row.

        Twice, because a frame handled by one holder between the two looks may have been sent to another, which the
        first look had found idle."""
        holds = tuple(self._holds)
        return not any(hold() for hold in holds) and not any(hold() for hold in holds)

    def wait_for(self, answered: threading.Event, timeout_s: float) -> bool:
        """Wait until ``answered`` is set or nothing is left in flight; whether it was answered.

        Simulated hardware answers at the instant it is asked, so the wait ends when no ``hold_while`` predicate is
        true, however long that takes on the wall clock. Called by a periodic thread or the run's own thread, so no
        simulated time passes meanwhile and ``timeout_s`` (of simulated time) cannot run out first."""
        if answered.wait(self.ANSWER_WAIT_S):
            return True
        t0 = time.monotonic()
        warned = 0
        while not answered.wait(self.HOLD_POLL_S):
            if self._settled():
                return answered.is_set()
            warned = self._stall_warning(["wait_for"], t0, warned)
        return True

    def hold_while(self, busy: Callable[[], bool]) -> Callable[[], None]:
        with self._lock:
            self._holds.append(busy)

        def release() -> None:
            with self._lock:
                if busy in self._holds:
                    self._holds.remove(busy)
                self._idle.notify_all()

        return release

    def advance(self, dt_s: float) -> None:
        """Move simulated time forward by ``dt_s``."""
        self.sleep_until(self._t + dt_s)

    def every(self, period_s: float, stop: threading.Event) -> Iterator[float]:
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        with self._lock:
            tk = _Ticker(self._t, period_s, next(self._order), threading.current_thread(),
                         threading.Condition(self._lock))  # fmt: skip
            self._tickers.append(tk)
        try:
            while not stop.is_set():
                yield self._t
                with self._lock:
                    tk.k += 1
                    while tk.due <= self._t:  # time moved on without it (it was late registering): no burst
                        tk.k += 1
                    tk.running = False
                    self._idle.notify_all()
                    while not tk.running and not stop.is_set():
                        tk.wake.wait(self.STOP_POLL_S)
        finally:
            with self._lock:
                self._tickers.remove(tk)
                self._idle.notify_all()
