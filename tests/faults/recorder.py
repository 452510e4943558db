"""Running ``usrobot`` in-process on a config with its drivers recorded: every ``grab`` / ``pose`` /
``send_velocity`` / ``check`` call the loop's drivers got (under the safety guard), with its simulated time and
whether it raised; the samples the campaign journaled (from its observer); stdout, stderr and the exit code."""

from __future__ import annotations

import contextlib
import io
import json
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from faults.catalog import HEARTBEAT_THROTTLE_S, Fault
from usrobot.observer import Observer
from usrobot.wrappers import DriverWrapper, RobotWrapper, SourceWrapper, SwitchWrapper


@dataclass
class Event:
    """One driver call as the loop made it: simulated time it returned or raised, and what it gave."""

    t: float
    who: str
    method: str
    error: str | None = None
    frame_ts: float | None = None
    pose: np.ndarray | None = None


class _Recording(DriverWrapper):
    """Logs the calls in ``CALLS`` (simulated time, what they gave or raised) into a shared event list."""

    CALLS = frozenset({"grab", "pose", "send_velocity", "check"})

    def __init__(self, driver: Any, who: str, events: list[Event], throttle: tuple[float, float] | None = None):
        super().__init__(driver)
        self.who, self.events, self.throttle = who, events, throttle

    def call(self, name: str, method: Any, *args: Any, **kwargs: Any) -> Any:
        if name not in self.CALLS:
            return method(*args, **kwargs)
        clock = self.inner.context.clock
        if self.throttle is not None and name == "grab" and clock.now() >= self.throttle[0]:
            time.sleep(self.throttle[1])
        try:
            out = method(*args, **kwargs)
        except BaseException as exc:
            self.events.append(Event(clock.now(), self.who, name, f"{type(exc).__name__}: {exc}"))
            raise
        ev = Event(clock.now(), self.who, name, None, getattr(out, "timestamp_s", None))
        if name == "pose":
            ev.pose = np.array(out)
        self.events.append(ev)
        return out


class RecordedRobot(_Recording, RobotWrapper):
    """The robot driver with its calls logged (under the guard: what the arm itself was told)."""


class RecordedSource(_Recording, SourceWrapper):
    """The image source with its calls logged (and, for a heartbeat loss, slowed down in wall time)."""


class RecordedSwitch(_Recording, SwitchWrapper):
    """The enable switch with its calls logged."""


class _FarEnd:
    """A ``loop://`` port whose far end acts at a simulated time: the switch contact opens (CTS drops) or
    the USB adapter is pulled (the port closes)."""

    def __init__(self, port: Any, clock: Any, at_s: float, action: str) -> None:
        self.__dict__.update(_port=port, _clock=clock, _at=at_s, _action=action, _done=False)

    def __getattr__(self, name: str) -> Any:
        if not self._done and self._clock.now() >= self._at:
            self.__dict__["_done"] = True
            if self._action == "release":
                self._port.rts = False  # loop:// ties RTS to CTS
            else:
                self._port.close()
        return getattr(self._port, name)


def recorders(events: list[Event], fault: Fault | None = None, at_s: float = 0.0) -> Any:
    """An ``open_devices`` wrap: the opened drivers behind recorders, under the safety guard; for a serial fault
    the switch's port gets a far end that releases / is lost at ``at_s``; for a CAN heartbeat loss the grabs are
    slowed from ``at_s`` on (the heartbeat timeout runs on wall time)."""
    throttle = (at_s, HEARTBEAT_THROTTLE_S) if fault is not None and fault.spec["kind"] == "heartbeat_loss" else None

    def wrap(robot: Any, source: Any, switch: Any) -> tuple[Any, Any, Any]:
        if switch is not None and fault is not None and fault.where == "serial":
            switch.port = _FarEnd(switch.port, switch.context.clock, at_s, fault.spec["kind"])
        sw = None if switch is None else RecordedSwitch(switch, "switch", events)
        return RecordedRobot(robot, "robot", events), RecordedSource(source, "source", events, throttle), sw

    return wrap


class _Samples(Observer):
    """Collects every sample the campaign reports journaled (``pose_done``), as JSON would read it back."""

    def __init__(self) -> None:
        self.appended: list[dict[str, Any]] = []

    def campaign(self, event: str, info: Any) -> None:
        if event == "pose_done" and info.get("sample") is not None:
            self.appended.append(json.loads(json.dumps(info["sample"])))


@dataclass
class Run:
    """One ``usrobot`` command run in-process through ``usrobot.cli.main``, its drivers recorded."""

    code: int
    stderr: str
    stdout: str
    out: Path
    dev: Any
    events: list[Event]
    appended: list[dict[str, Any]]

    @property
    def robot(self) -> Any:
        """The robot driver as recorded under the safety guard (its test aids: stop_times, command_log)."""
        return self.dev.robot.driver


def run_cli(command: str, d: dict[str, Any], out: Path, fault: Fault | None = None, at_s: float = 0.0) -> Run:
    """``usrobot servo`` / ``usrobot run`` on config ``d`` (written beside ``out``) through ``usrobot.cli.main``,
    with the devices opened by a recording factory and the campaign watched by an observer; stdout/stderr
    captured, the SIGTERM handler the CLI installs put back afterwards."""
    from usrobot.cli import main
    from usrobot.runtime import open_devices

    out.parent.mkdir(parents=True, exist_ok=True)
    cfg_path = out.parent / f"{out.name}.yaml"
    cfg_path.write_text(yaml.safe_dump(d, sort_keys=False))
    events: list[Event] = []
    captured: list[Any] = []
    samples = _Samples()

    @contextlib.contextmanager
    def recorded(cfg: Any) -> Iterator[Any]:
        with open_devices(cfg, wrap=recorders(events, fault, at_s)) as dev:
            captured.append(dev)
            yield dev

    argv = ["servo", str(cfg_path), "--out", str(out), "--no-plots"]
    if command == "run":
        argv = ["run", str(cfg_path), "--out", str(out), "--quiet"]
    err, std = io.StringIO(), io.StringIO()
    old_term = signal.getsignal(signal.SIGTERM)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            code = main(argv, devices=recorded, observer=samples)
    finally:
        signal.signal(signal.SIGTERM, old_term)
    dev = captured[0] if captured else None
    return Run(code, err.getvalue(), std.getvalue(), out, dev, events, samples.appended)
