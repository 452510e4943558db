"""Stop-time figures of the ur_rtde and v4l2 drivers, measured on the test doubles (not a test; wall clock, so
run it on a quiet machine): ``python tests/doubles/stop_times.py [repeats]``.

UR (``doubles.ur_rtde``, 500 Hz cycle, non-real-time commands 2 cycles):
- stall: the last ``send_velocity`` returns, nothing follows -> the arm stands (the driver's deadline);
- stop(): called from another thread while a servo thread streams twists -> stop() returns / the arm stands;
- frozen process: the driver's threads stop -> the controller's watchdog stops the program.
V4L2 (``doubles.capture``): a stalled grabber -> grab(timeout) returns (overshoot beyond the timeout), and the age
of the frame served after a 0.3 s pause.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from usrobot.drivers.ur_rtde import URRobot
from usrobot.drivers.v4l2 import V4L2ImageSource

from doubles.capture import FakeGrabber
from doubles.ur_rtde import FAST, URController, connector
from usrobot.interfaces import DriverContext, FrameTimeout, WallClock

POSE = [0.40, -0.15, 0.30, 0.3, -2.2, 0.5]


def robot(**opts: object) -> tuple[URRobot, URController]:
    c = URController(POSE, timing=FAST)

    class Doubled(URRobot):
        connector = staticmethod(connector(c))

    r = Doubled(URRobot.Options(host="192.0.2.10", **opts), DriverContext(clock=WallClock()))
    r.open()
    return r, c


def ms(values: list[float]) -> str:
    return f"median {1e3 * statistics.median(values):6.1f} ms, max {1e3 * max(values):6.1f} ms (n={len(values)})"


def ur_stall(speed: float, timeout_s: float, n: int) -> list[float]:
    out = []
    for _ in range(n):
        r, c = robot(command_timeout_s=timeout_s, watchdog_min_hz=2.0)
        for _ in range(10):
            r.send_velocity(np.array([speed, 0, 0, 0, 0, 0]), "base")
            time.sleep(0.01)
        t0 = time.monotonic()
        time.sleep(timeout_s + 0.2)
        out.append(c.stopped_after(t0) - t0)
        r.close()
    return out


def ur_stop(speed: float, n: int) -> tuple[list[float], list[float]]:
    returned, stood = [], []
    r, c = robot(command_timeout_s=1.0, watchdog_min_hz=2.0)
    for _ in range(n):
        done = threading.Event()

        def servo(done: threading.Event = done) -> None:
            while not done.is_set():
                r.send_velocity(np.array([speed, 0, 0, 0, 0, 0]), "base")
                time.sleep(0.005)

        th = threading.Thread(target=servo)
        th.start()
        time.sleep(0.3)
        done.set()  # the servo thread's last twist may follow the stop: measure a stop after it
        th.join()
        t0 = time.monotonic()
        r.stop()
        returned.append(time.monotonic() - t0)
        stood.append(c.stopped_after(t0) - t0)
    r.close()
    return returned, stood


def ur_frozen(n: int) -> list[float]:
    out = []
    for _ in range(n):
        r, c = robot(watchdog_min_hz=10.0)
        r._closing.set()
        r._keepalive.join()
        t0 = time.monotonic()
        time.sleep(0.2)
        c.advance()
        out.append(next(t for t, e in c.events if e == "program stopped: watchdog") - t0)
        r.close()
    return out


def v4l2_grab(timeout_s: float, n: int, tmp: Path) -> list[float]:
    dev = FakeGrabber(tmp / "video0", select_timeout_s=1.0)
    cv2.VideoCapture = dev.open  # the double stands in for OpenCV's capture
    src = V4L2ImageSource(V4L2ImageSource.Options(device=str(dev.path), fourcc="GREY"), DriverContext(WallClock()))
    src.open()
    dev.stall()
    time.sleep(0.05)
    out = []
    for _ in range(n):
        t0 = time.monotonic()
        try:
            src.grab(timeout_s=timeout_s)
        except FrameTimeout:
            out.append(time.monotonic() - t0 - timeout_s)
        except Exception:
            src._timeouts = 0  # max_consecutive_timeouts reached: only the timing is measured here
            out.append(time.monotonic() - t0 - timeout_s)
    src.close()
    dev.path.unlink()
    return out


def v4l2_age(n: int, tmp: Path) -> list[float]:
    dev = FakeGrabber(tmp / "video1", fps=30.0, latency_s=0.004)
    cv2.VideoCapture = dev.open
    src = V4L2ImageSource(V4L2ImageSource.Options(device=str(dev.path), fourcc="GREY"), DriverContext(WallClock()))
    src.open()
    out = []
    for _ in range(n):
        time.sleep(0.3)
        f = src.grab()
        out.append(time.monotonic() - f.timestamp_s)
    src.close()
    return out


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    print("ur_rtde double, 500 Hz, stop_deceleration 10 m/s^2")
    for timeout_s in (0.1, 0.2):
        for speed in (0.02, 0.25):
            figures = ms(ur_stall(speed, timeout_s, n))
            print(f"  stall -> standstill, command_timeout_s {timeout_s}, {speed} m/s: {figures}")
    for speed in (0.02, 0.25):
        returned, stood = ur_stop(speed, n)
        print(f"  stop() from another thread at {speed} m/s: returns {ms(returned)}; stands {ms(stood)}")
    print(f"  frozen process -> program stopped by the 10 Hz watchdog: {ms(ur_frozen(n))}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print("v4l2 double, stalled grabber, OpenCV select timeout 1 s")
        for timeout_s in (0.05, 0.1, 0.2):
            print(f"  grab(timeout_s={timeout_s}) overshoot: {ms(v4l2_grab(timeout_s, 2 * n, tmp))}")
        print(f"  age of the frame served after a 0.3 s pause (30 fps): {ms(v4l2_age(n, tmp))}")


if __name__ == "__main__":
    main()
