"""Enable switches: the serial one over pyserial's ``loop://`` (heartbeat, CTS, DSR, lost port) and the sim one."""

from __future__ import annotations

import pytest
import serial
from usrobot.drivers.serial_switch import SerialEnableSwitch

from usrobot.interfaces import DriverContext, DriverError, SwitchReleased
from usrobot.sim.clock import SimClock
from usrobot.sim.faults import FaultSpec
from usrobot.sim.switch import SimEnableSwitch


def make(clock: SimClock | None = None, **opts) -> SerialEnableSwitch:
    opts = {"port": "loop://", **opts}
    return SerialEnableSwitch(SerialEnableSwitch.Options(**opts), DriverContext(clock=clock or SimClock(10.0)))


def test_heartbeat_held_then_released_after_timeout_and_latched() -> None:
    clock = SimClock(10.0)
    sw = make(clock, mode="heartbeat", heartbeat_timeout_s=0.2)
    with sw:
        assert not sw.held() and sw.reason is None  # no heartbeat yet: not held, nothing latched
        sw.port.write(b"EN\n")
        assert sw.held()
        for _ in range(3):  # beats every 0.15 s keep it held
            clock.advance(0.15)
            sw.port.write(b"EN\r\n")
            assert sw.held()
        clock.advance(0.19)
        assert sw.held()  # 0.19 s since the last beat: still within the timeout
        clock.advance(0.02)
        assert not sw.held()
        assert "heartbeat 'EN' not seen for 0.2 s" in (sw.reason or "")
        sw.port.write(b"EN\n")  # beats again: still released (latched)
        assert not sw.held()
        with pytest.raises(SwitchReleased, match="released"):
            sw.check()
    with sw:  # reopen re-arms
        sw.port.write(b"EN\n")
        assert sw.held() and sw.reason is None
        sw.check()


def test_heartbeat_ignores_other_lines_and_split_writes() -> None:
    clock = SimClock(0.0)
    with make(clock, mode="heartbeat", heartbeat="OK42") as sw:
        sw.port.write(b"EN\nOK4")
        assert not sw.held()
        sw.port.write(b"2\n")
        assert sw.held()
        clock.advance(0.1)
        sw.port.write(b"noise\n" + b"x" * 1000)  # garbage without newline: bounded, not a beat
        clock.advance(0.2)
        assert not sw.held()


def test_heartbeat_without_latch_rearms_on_next_beat() -> None:
    clock = SimClock(0.0)
    with make(clock, mode="heartbeat", latch=False) as sw:
        sw.port.write(b"EN\n")
        assert sw.held()
        clock.advance(1.0)
        assert not sw.held()
        sw.port.write(b"EN\n")
        assert sw.held()


def test_lost_port_is_latched_until_reopen() -> None:
    with make(mode="heartbeat") as sw:
        sw.port.write(b"EN\n")
        assert sw.held()
        sw.port.close()  # the USB adapter is pulled
        assert not sw.held()
        assert "port loop:// lost" in (sw.reason or "")
        with pytest.raises(SwitchReleased, match="lost"):
            sw.check()
        sw.port.open()
        sw.port.write(b"EN\n")
        assert not sw.held()  # lost stays lost, even with latch off... until close/open


def test_io_error_on_read_is_a_lost_port(monkeypatch) -> None:
    with make(mode="heartbeat", latch=False) as sw:
        sw.port.write(b"EN\n")
        assert sw.held()

        def dead(*a):
            raise serial.SerialException("device reports readiness to read but returned no data")

        sw.port.write(b"EN\n")
        monkeypatch.setattr(sw.port, "read", dead)
        assert not sw.held()
        assert "returned no data" in (sw.reason or "")


@pytest.mark.parametrize(("mode", "line"), [("cts", "rts"), ("dsr", "dtr")])
def test_modem_line_release_latched(mode: str, line: str) -> None:
    """loop:// ties RTS to CTS and DTR to DSR: dropping our output line is the switch contact opening."""
    with make(mode=mode) as sw:
        assert sw.held()  # the driver asserts RTS/DTR at open: contact closed
        setattr(sw.port, line, False)
        assert not sw.held()
        assert f"{mode.upper()} line dropped" in (sw.reason or "")
        setattr(sw.port, line, True)
        assert not sw.held()
    with make(mode=mode, latch=False) as sw:
        setattr(sw.port, line, False)
        assert not sw.held()
        setattr(sw.port, line, True)
        assert sw.held()


def test_cts_mode_port_closed_under_it_is_lost() -> None:
    with make(mode="cts") as sw:
        assert sw.held()
        sw.port.close()
        assert not sw.held() and "lost" in (sw.reason or "")


def test_open_failure_is_a_driver_error() -> None:
    with pytest.raises(DriverError, match=r"cannot open /nonexistent/ttyUSB9"):
        make(port="/nonexistent/ttyUSB9").open()
    with pytest.raises(DriverError, match=r"cannot open nosuchproto://x: ValueError: .*not known"):
        make(port="nosuchproto://x").open()


def test_options_validated() -> None:
    with pytest.raises(ValueError):
        SerialEnableSwitch.Options(port="loop://", mode="rts")
    with pytest.raises(ValueError):
        SerialEnableSwitch.Options(port="loop://", heartbeat=" EN")
    with pytest.raises(ValueError):
        SerialEnableSwitch.Options(port="loop://", heartbeat_timeout_s=float("nan"))


# -- sim switch ------------------------------------------------------------------------------------------
def sim(clock: SimClock, **opts) -> SimEnableSwitch:
    return SimEnableSwitch(SimEnableSwitch.Options(**opts), DriverContext(clock=clock))


def test_sim_press_release_latched() -> None:
    clock = SimClock(0.0)
    with sim(clock) as sw:
        assert sw.held()
        sw.release()
        assert not sw.held() and "release()" in (sw.reason or "")
        sw.press()
        assert not sw.held()
    with sim(clock, latch=False, initially_held=False) as sw:
        assert not sw.held() and sw.reason is None
        sw.press()
        assert sw.held()
        sw.release()
        assert not sw.held()
        sw.press()
        assert sw.held()


def test_sim_faults_relative_to_open() -> None:
    clock = SimClock(100.0)
    faults = [FaultSpec(kind="release", at_s=1.0, duration_s=0.5), FaultSpec(kind="port_lost", at_s=3.0)]
    sw = sim(clock, faults=faults, latch=False)
    clock.advance(5.0)  # time before open does not count
    with sw:
        assert sw.held()
        clock.advance(1.2)
        assert not sw.held() and "injected release" in (sw.reason or "")
        clock.advance(0.5)
        assert sw.held()  # release over, latch off
        clock.advance(1.5)
        assert not sw.held()
        with pytest.raises(SwitchReleased, match=r"line lost at 3\.200 s"):
            sw.check()


def test_sim_exception_fault_and_kinds() -> None:
    clock = SimClock(0.0)
    with sim(clock, faults=[FaultSpec(kind="exception", at_s=0.1)]) as sw:
        assert sw.held()
        clock.advance(0.1)
        with pytest.raises(RuntimeError, match="injected exception"):
            sw.held()
    with pytest.raises(ValueError, match="cannot inject 'protective_stop'"):
        SimEnableSwitch.Options(faults=[{"kind": "protective_stop", "at_s": 0}])
