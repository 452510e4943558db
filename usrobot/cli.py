"""``usrobot`` command line: drivers, check, servo, run, resume, solve, bench.

Exit codes: 0 success; 1 task or campaign not achieved; 2 usage or config error; 3 robot fault or enable
switch released; 4 image source lost or features lost; 5 safety envelope; 6 journal (disk) error;
7 unexpected internal error; 130 interrupted (SIGINT/SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from usrobot import __version__, registry
from usrobot.interfaces import ConfigError, UsrobotError

log = logging.getLogger("usrobot")


def _cmd_drivers(args: argparse.Namespace) -> int:
    for kind, title in (
        ("robot", "robots"),
        ("image_source", "image sources"),
        ("enable_switch", "enable switches"),
        ("world", "simulated worlds"),
    ):
        print(f"{title} (entry point group {registry.GROUPS[kind]}):")
        for name, desc in registry.describe(kind):
            print(f"  {name:<12} {desc}")
    return 0


def _load(path: str):
    from usrobot.config import load_config

    return load_config(path)


def _cmd_check(args: argparse.Namespace) -> int:
    cfg = _load(args.config)
    print(f"{args.config}: OK")
    for spec in cfg.drivers.values():
        print(f"  would open {spec.key}: {spec.name} ({spec.cls.description})")
    clock = f"simulated ({cfg.world.name} world)" if cfg.world is not None else "wall-clock"
    print(f"  clock: {clock}; initial calibration: {cfg.probe.initial_calibration.model_dump()}")
    return 0


def _cmd_servo(args: argparse.Namespace) -> int:
    from usrobot.servo.loop import EXIT_CODES
    from usrobot.servo.task import run_servo_command

    cfg = _load(args.config)
    res = run_servo_command(cfg, Path(args.out), plots=not args.no_plots)
    s = res.summary()
    print(
        f"servo: {res.reason}: {res.message}; final error {res.final_error_px:.2f} px, "
        f"theta-u {res.final_theta_u_deg:.2f} deg, {res.iterations} frames, "
        f"compute median {s['compute_ms_median'] or 0:.3f} ms p99 {s['compute_ms_p99'] or 0:.3f} ms"
    )
    print(f"wrote {args.out}/telemetry.csv, summary.json, fig4-6 PNGs")
    return EXIT_CODES.get(res.reason, 7)


def _cmd_run(args: argparse.Namespace) -> int:
    from usrobot.campaign import run_campaign

    cfg = _load(args.config)
    return run_campaign(cfg, Path(args.out), progress=not args.quiet)


def _cmd_resume(args: argparse.Namespace) -> int:
    from usrobot.campaign import resume_campaign

    return resume_campaign(Path(args.dir), progress=not args.quiet)


def _cmd_solve(args: argparse.Namespace) -> int:
    from usrobot.campaign import solve_offline

    return solve_offline(Path(args.dir))


def _cmd_bench(args: argparse.Namespace) -> int:
    from usrobot.bench import main as bench_main

    return bench_main(args.bench_args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (``--help`` on every subcommand)."""
    p = argparse.ArgumentParser(
        prog="usrobot",
        description="Automatic spatial calibration of a robotized 3D ultrasound probe by visual servoing.",
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"usrobot {__version__}")
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("drivers", help="list every registered driver with its description")
    s.set_defaults(func=_cmd_drivers)
    s = sub.add_parser("check", help="validate a config and say which drivers it would open")
    s.add_argument("config")
    s.set_defaults(func=_cmd_check)
    s = sub.add_parser("servo", help="run the config's servo: task once (telemetry, summary, plots)")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    s.set_defaults(func=_cmd_servo)
    s = sub.add_parser("run", help="run the whole calibration campaign of a config")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder (must not hold another campaign)")
    s.add_argument("--quiet", action="store_true", help="no live progress line")
    s.set_defaults(func=_cmd_run)
    s = sub.add_parser("resume", help="continue a crashed or interrupted campaign from its folder")
    s.add_argument("dir")
    s.add_argument("--quiet", action="store_true", help="no live progress line")
    s.set_defaults(func=_cmd_resume)
    s = sub.add_parser("solve", help="re-solve the calibration offline from DIR/samples.jsonl")
    s.add_argument("dir")
    s.set_defaults(func=_cmd_solve)
    s = sub.add_parser("bench", help="performance benchmark (same as tools/bench.py; see usrobot bench --help)",
                       add_help=False)
    s.set_defaults(func=_cmd_bench, bench_args=[])
    return p


def _on_sigterm(signum: int, frame: object) -> None:
    from usrobot.servo.loop import Interrupted

    raise Interrupted("SIGTERM")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``usrobot`` console script."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "bench":
        args.bench_args = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(exc.one_line(), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted by SIGINT", file=sys.stderr)
        return 130
    except UsrobotError as exc:
        from usrobot.servo.loop import Interrupted

        if isinstance(exc, Interrupted):
            print(str(exc), file=sys.stderr)
            return 130
        print(f"error: {exc}", file=sys.stderr)
        return 7
    except Exception as exc:
        if args.log_level == "debug":
            raise
        print(
            f"internal error: {type(exc).__name__}: {exc} (rerun with --log-level debug for details)",
            file=sys.stderr,
        )
        return 7


if __name__ == "__main__":
    sys.exit(main())
