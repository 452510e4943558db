"""The ``--monitor`` options of ``usrobot servo`` / ``run`` / ``resume`` and running a command under a monitor."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from usrobot.observer import NULL_OBSERVER, Observer

DEFAULT_HOST = "127.0.0.1"


def parse_address(text: str) -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT`` -> (host, port); the host defaults to 127.0.0.1."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host or not host:
        raise argparse.ArgumentTypeError(f"{text!r}: expected [HOST:]PORT (IPv6 as [ADDR]:PORT)")
    try:
        n = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: port {port!r} is not a number") from None
    if not 0 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: port {n} outside 0-65535")
    return host, n


def seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not v >= 0:  # also NaN
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--monitor``, ``--monitor-linger``, ``--monitor-speed``."""
    parser.add_argument(
        "--monitor",
        metavar="[HOST:]PORT",
        type=parse_address,
        help="serve a live view on http://HOST:PORT/ (host 127.0.0.1 unless given; port 0: any free one; "
        "read-only when bound to another address)",
    )
    parser.add_argument(
        "--monitor-linger",
        metavar="S",
        type=seconds,
        help="keep the page up S seconds after the run (default: until Ctrl-C on a terminal, 0 otherwise)",
    )
    parser.add_argument(
        "--monitor-speed",
        metavar="X",
        type=_speed,
        default=1.0,
        help="while monitored, a simulated run is paced to X times real time (default 1)",
    )


def run_monitored(
    args: argparse.Namespace,
    body: Callable[[Observer], int],
    *,
    run_dir: Path,
    simulated: bool,
    title: str,
) -> int:
    """``body(observer)`` under the monitor asked for by ``args`` (or with no observer without ``--monitor``)."""
    if args.monitor is None:
        return body(NULL_OBSERVER)
    from usrobot.monitor.live import LiveMonitor
    from usrobot.monitor.observers import Tee, WallClockPacer

    host, port = args.monitor
    mon = LiveMonitor(host, port, run_dir, title=title)
    url = mon.start()
    print(f"monitor: {url}{' (read-only: non-loopback address)' if mon.readonly else ''}", file=sys.stderr, flush=True)
    observer: Observer = Tee(mon, WallClockPacer(args.monitor_speed)) if simulated else mon
    code: int | None = None
    message = ""
    try:
        code = body(observer)
        message = "finished"
        return code
    except KeyboardInterrupt:
        message = "interrupted by SIGINT"
        raise
    except BaseException as exc:
        message = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        mon.finish(code, message)
        if code is not None:
            linger = args.monitor_linger
            if linger is None:
                linger = None if sys.stdin.isatty() else 0.0
            if linger != 0:
                how = "until Ctrl-C" if linger is None else f"for {linger:g} s (Ctrl-C ends it)"
                print(f"monitor: run ended (exit code {code}); serving {url} {how}", file=sys.stderr, flush=True)
            mon.linger(linger)
        mon.close()
