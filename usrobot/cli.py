"""The ``usrobot`` command line: one subcommand per job, each mapping how it ended to an exit code.

Subcommands: drivers, check, servo, run, resume, solve, latency, export, convert, reconstruct, sweep, inspect,
bench.

Exit codes: 0 success; 1 task or campaign not achieved; 2 usage or config error; 3 robot fault or enable
switch released; 4 image source lost or features lost; 5 safety envelope; 6 journal (disk) error;
7 unexpected internal error; 130 interrupted (SIGINT/SIGTERM)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import signal
import sys
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from usrobot import __version__, registry
from usrobot.interfaces import ConfigError, Interrupted, UsrobotError
from usrobot.monitor.cli import add_arguments as add_monitor_arguments
from usrobot.monitor.cli import parse_address, run_monitored, seconds
from usrobot.outcome import EXIT_CODES, EXIT_USAGE, Outcome, reason_of

if TYPE_CHECKING:
    from usrobot.campaign import CampaignOutcome
    from usrobot.observer import Observer
    from usrobot.runtime import DeviceFactory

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
    world = f" ({cfg.world.name} world)" if cfg.world is not None else ""
    clock = f"simulated{world}" if cfg.simulated else f"wall-clock{world}"
    print(f"  clock: {clock}; initial calibration: {cfg.probe.initial_calibration.model_dump()}")
    return 0


def _cmd_servo(args: argparse.Namespace) -> int:
    from usrobot.servo.run import run_servo_command

    cfg = _load(args.config)

    def body(observer: Observer) -> int:
        res = run_servo_command(cfg, Path(args.out), plots=not args.no_plots, **_inject(args, observer))
        s = res.summary()
        print(
            f"servo: {res.reason}: {res.message}; final error {res.final_error_px:.2f} px, "
            f"theta-u {res.final_theta_u_deg:.2f} deg, {res.iterations} frames, "
            f"compute median {s['compute_ms_median'] or 0:.3f} ms p99 {s['compute_ms_p99'] or 0:.3f} ms"
        )
        print(f"wrote {args.out}/telemetry.csv, summary.json, fig4-6 PNGs")
        return EXIT_CODES[res.reason]

    return run_monitored(args, body, run_dir=Path(args.out), simulated=cfg.simulated,
                         title=f"usrobot servo {args.config}")  # fmt: skip


def _inject(args: argparse.Namespace, monitor: Observer) -> dict:
    """The in-process injections (``main(devices=, observer=)``) with the monitor's observer added."""
    from usrobot.observer import NULL_OBSERVER

    inject = dict(args.inject)
    if monitor is not NULL_OBSERVER:
        from usrobot.monitor.observers import Tee

        inject["observer"] = Tee(monitor, inject["observer"]) if "observer" in inject else monitor
    return inject


def _campaign_ended(outcome: CampaignOutcome) -> int:
    """Print how a campaign ended and return its exit code.

    Its result lines go to stdout (if it got that far); the stop line goes to stderr when it did not complete or its
    calibration is not trusted."""
    if outcome.text:
        print(outcome.text)
    if not outcome.completed:
        print(outcome.stop_line(), file=sys.stderr)
    return EXIT_CODES[outcome.outcome]


def _cmd_run(args: argparse.Namespace) -> int:
    from usrobot.campaign import run_campaign

    cfg = _load(args.config)
    return run_monitored(
        args,
        lambda obs: _campaign_ended(run_campaign(cfg, Path(args.out), progress=not args.quiet, **_inject(args, obs))),
        run_dir=Path(args.out), simulated=cfg.simulated, title=f"usrobot run {args.config}",
    )  # fmt: skip


def _cmd_resume(args: argparse.Namespace) -> int:
    from usrobot.campaign import prepare_resume, resume_campaign

    resumption = prepare_resume(Path(args.dir))
    for note in resumption.notes:
        print(f"resume: {note}", file=sys.stderr)
    return run_monitored(
        args,
        lambda obs: _campaign_ended(resume_campaign(resumption, progress=not args.quiet, **_inject(args, obs))),
        run_dir=Path(args.dir), simulated=resumption.cfg.simulated, title=f"usrobot resume {args.dir}",
    )  # fmt: skip


def _cmd_inspect(args: argparse.Namespace) -> int:
    from usrobot.monitor.inspect import run_inspect

    return run_inspect(
        Path(args.path), Path(args.config) if args.config else None, args.monitor, args.monitor_linger,
        Path(args.csv) if args.csv else None, args.kind,
    )  # fmt: skip


def _cmd_solve(args: argparse.Namespace) -> int:
    from usrobot.campaign import solve_offline

    solved = solve_offline(Path(args.dir))
    print(solved.text)
    for w in solved.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if solved.untrusted is not None:
        print(f"calibration not trusted: {solved.untrusted}", file=sys.stderr)
        return EXIT_CODES[Outcome.CAMPAIGN_FAILED]
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from usrobot.formats.export import export_calibration

    for path in export_calibration(Path(args.dir), args.format, args.out):
        print(f"wrote {path}")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from usrobot.formats.convert import convert_session
    from usrobot.progress import ProgressLine

    M = None
    if args.calibration:
        from usrobot.formats.export import load_calibration, plus_image_to_probe

        cal = Path(args.calibration)
        info = load_calibration(cal.parent if cal.name == "calibration.json" else cal)
        M = plus_image_to_probe(info["calibration"], info["center_rc"])
    res = convert_session(args.session, args.out, image_to_probe_mm=M, compress=not args.no_compression,
                          progress=None if args.quiet else ProgressLine("convert"))
    extra = f", {res['without_pose']} without a pose (INVALID)" if res["without_pose"] else ""
    with_ir = " and ImageToReference" if M is not None else ""
    print(f"wrote {args.out}: {res['frames']} frames {res['shape_rc'][1]} x {res['shape_rc'][0]} px with "
          f"ProbeToReference{with_ir}{extra}")
    return 0


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from usrobot.reconstruction.command import ReconstructJob, run_reconstruct

    return run_reconstruct(ReconstructJob(
        args.sequence, args.out, config=args.config, calibration=args.calibration, spacing_mm=args.spacing_mm,
        image_to_reference=args.image_to_reference, accumulation_out=args.accumulation,
        straightness=args.straightness, progress=not args.quiet,
    ))


def _cmd_sweep(args: argparse.Namespace) -> int:
    from usrobot.sweep import run_sweep

    cfg = _load(args.config)

    def body(observer: Observer) -> int:
        res = run_sweep(cfg, Path(args.out), calibration=args.calibration, compress=args.compress,
                        progress=not args.quiet, **_inject(args, observer))
        if res.completed:
            print(res.text())
        else:
            print(res.stop_line(), file=sys.stderr)
        return EXIT_CODES[res.outcome]

    return run_monitored(args, body, run_dir=Path(args.out), simulated=cfg.simulated,
                         title=f"usrobot sweep {args.config}")  # fmt: skip


def _cmd_latency(args: argparse.Namespace) -> int:
    from usrobot.latency import RESULT_FILE, run_latency

    cfg = _load(args.config)
    res = run_latency(cfg, Path(args.out), swing_px=args.swing_px, period_s=args.period_s, periods=args.periods,
                      **{k: v for k, v in args.inject.items() if k == "devices"})
    if res.completed:
        print(res.text())
        print(f"wrote {args.out}/{RESULT_FILE}, latency.png")
    else:
        print(f"latency refused: {res.outcome}: {res.message}; robot stopped", file=sys.stderr)
    return EXIT_CODES[res.outcome]


#: what ``usrobot bench`` says outside a checkout (one line, exit 2)
BENCH_ABSENT = (
    "usrobot bench: the benchmarks are not part of the installed package; run `usrobot bench` (or "
    "`python -m benchmarks.bench`) in a checkout of usrobot"
)


def checkout_root() -> Path | None:
    """The checkout holding ``benchmarks/bench.py``: an editable install's, else the current folder; or None."""
    for root in (Path(__file__).resolve().parents[1], Path.cwd()):
        if (root / "benchmarks" / "bench.py").is_file():
            return root
    return None


def checkout_benchmarks(root: Path) -> ModuleType:
    """The checkout's ``benchmarks.bench`` module, imported from its folder.

    The checkout is not put on ``sys.path``: there its ``usrobot/`` would shadow the installed package (which alone has
    ``usrobot.drivers``). A ``benchmarks`` package already imported (the tests import it) is the one used."""
    if "benchmarks" not in sys.modules:
        folder = root / "benchmarks"
        spec = importlib.util.spec_from_file_location(
            "benchmarks", folder / "__init__.py", submodule_search_locations=[str(folder)]
        )
        assert spec is not None and spec.loader is not None
        package = importlib.util.module_from_spec(spec)
        sys.modules["benchmarks"] = package
        try:
            spec.loader.exec_module(package)
        except BaseException:
            del sys.modules["benchmarks"]
            raise
    return importlib.import_module("benchmarks.bench")


def _cmd_bench(args: argparse.Namespace) -> int:
    root = checkout_root()
    if root is None:
        print(BENCH_ABSENT, file=sys.stderr)
        return EXIT_USAGE
    return int(checkout_benchmarks(root).main(args.bench_args))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (``--help`` on every subcommand)."""
    p = argparse.ArgumentParser(
        prog="usrobot",
        description="Automatic spatial calibration of a robotized 3D ultrasound probe by visual servoing.",
        epilog=__doc__.rsplit("\n\n", 1)[1],  # the exit codes
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"usrobot {__version__}")
    p.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    _add_run_commands(sub)
    _add_file_commands(sub)
    _add_tool_commands(sub)
    return p


def _add_run_commands(sub: argparse._SubParsersAction) -> None:
    """The subcommands that look at drivers and configs or run a task or a campaign."""
    s = sub.add_parser("drivers", help="list every registered driver with its description")
    s.set_defaults(func=_cmd_drivers)
    s = sub.add_parser("check", help="validate a config and say which drivers it would open")
    s.add_argument("config")
    s.set_defaults(func=_cmd_check)
    s = sub.add_parser("servo", help="run the config's servo: task once (telemetry, summary, plots)")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_monitor_arguments(s)
    s.set_defaults(func=_cmd_servo)
    s = sub.add_parser("run", help="run the whole calibration campaign of a config")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder (must not hold another campaign)")
    s.add_argument("--quiet", action="store_true", help="no live progress line")
    add_monitor_arguments(s)
    s.set_defaults(func=_cmd_run)
    s = sub.add_parser("resume", help="continue a crashed or interrupted campaign from its folder")
    s.add_argument("dir")
    s.add_argument("--quiet", action="store_true", help="no live progress line")
    add_monitor_arguments(s)
    s.set_defaults(func=_cmd_resume)
    _add_latency_command(sub)
    s = sub.add_parser("solve", help="re-solve the calibration offline from DIR/samples.jsonl")
    s.add_argument("dir")
    s.set_defaults(func=_cmd_solve)


def _add_latency_command(sub: argparse._SubParsersAction) -> None:
    """``usrobot latency``: the scanner's time offset measured with the robot."""
    from usrobot.latency import DEFAULT_PERIOD_S, DEFAULT_PERIODS, DEFAULT_SWING_PX

    s = sub.add_parser("latency", help="measure the scanner's time offset with the robot (periodic motion over the "
                       "phantom; DIR/latency.json, latency.png)")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--swing-px", type=float, default=DEFAULT_SWING_PX,
                   help=f"peak-to-peak swing of the sections in probe.initial_calibration pixels "
                   f"(default {DEFAULT_SWING_PX:g})")
    s.add_argument("--period-s", type=float, default=DEFAULT_PERIOD_S,
                   help=f"period of the motion (default {DEFAULT_PERIOD_S:g})")
    s.add_argument("--periods", type=int, default=DEFAULT_PERIODS, help=f"periods (default {DEFAULT_PERIODS})")
    s.set_defaults(func=_cmd_latency)


def _add_file_commands(sub: argparse._SubParsersAction) -> None:
    """The subcommands that write PLUS and Slicer files (a sweep records one)."""
    s = sub.add_parser("export", help="write DIR's calibration for PLUS (device-set XML) and 3D Slicer (.h5, .tfm)")
    s.add_argument("dir", help="campaign folder holding calibration.json")
    s.add_argument("--format", default="all", choices=["plus", "slicer", "all"])
    s.add_argument("--out", default=None, help="output folder (default DIR/export)")
    s.set_defaults(func=_cmd_export)
    s = sub.add_parser("convert", help="convert a recorded session to a PLUS sequence file (.igs.mha)")
    s.add_argument("session", help="session folder (session.json, frames.jsonl, PNGs)")
    s.add_argument("--out", required=True, help="sequence file to write (.igs.mha or .igs.mhd)")
    s.add_argument("--calibration", help="calibration.json: also write ImageToReference per frame")
    s.add_argument("--no-compression", action="store_true", help="raw pixels (default: zlib, as PLUS)")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    s.set_defaults(func=_cmd_convert)
    s = sub.add_parser("reconstruct", help="reconstruct a volume from a PLUS sequence file (PLUS's algorithm)")
    s.add_argument("sequence", help="PLUS sequence file (.igs.mha, .igs.mhd, .igs.nrrd)")
    s.add_argument("--out", required=True, help="volume to write (.mha, .mhd, .nrrd, .nhdr)")
    s.add_argument("--config", help="PLUS device set (.xml) or YAML with VolumeReconstruction (and "
                   "CoordinateDefinitions)")
    s.add_argument("--calibration", help="usrobot calibration.json: ImageToProbe (Probe = the flange)")
    s.add_argument("--spacing-mm", type=float, default=None, help="isotropic OutputSpacing (overrides the config)")
    s.add_argument("--image-to-reference", default=None,
                   help="transform to reconstruct in, as PLUS's --image-to-reference-transform (ImageToReference)")
    s.add_argument("--accumulation", default=None, help="also write the accumulation buffer to this volume file")
    s.add_argument("--straightness", action="store_true", help="fit the string in the volume, print its straightness")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_reconstruct)
    s = sub.add_parser("sweep", help="move the probe along the config's sweep: trajectory, recording every frame with "
                       "its pose into DIR/sweep.igs.mha")
    s.add_argument("config")
    s.add_argument("--out", required=True, help="output folder (must not hold another sweep)")
    s.add_argument("--calibration", help="calibration.json (or its campaign folder) for ImageToReference; default "
                   "the config's probe.initial_calibration")
    s.add_argument("--compress", action="store_true", help="zlib-compress the pixels of sweep.igs.mha (slower)")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    add_monitor_arguments(s)
    s.set_defaults(func=_cmd_sweep)


def _add_tool_commands(sub: argparse._SubParsersAction) -> None:
    """The developer's and the lab's tools: the recording inspector and the benchmark."""
    s = sub.add_parser("inspect", help="play a recording through the feature extractor (overlays, diagnostics)")
    s.add_argument("path", help="folder of images, video file, recorded session or PLUS sequence (what the files "
                   "source reads)")
    s.add_argument("--config", help="take the vision: block from this config (re-read when the file changes)")
    s.add_argument("--kind", default="auto", help="what PATH is: the files source's 'kind' (default auto)")
    s.add_argument("--csv", help="write the per-frame diagnostics to this CSV file (without --monitor)")
    s.add_argument("--monitor", metavar="[HOST:]PORT", type=parse_address,
                   help="step through the recording on http://HOST:PORT/ instead of printing a summary")
    s.add_argument("--monitor-linger", metavar="S", type=seconds,
                   help="serve S seconds, then exit (default: until Ctrl-C)")  # fmt: skip
    s.set_defaults(func=_cmd_inspect)
    s = sub.add_parser("bench", help="performance benchmark from the checkout (benchmarks/bench.py; see usrobot bench "
                       "--help)", add_help=False)
    s.set_defaults(func=_cmd_bench, bench_args=[])


def _on_sigterm(signum: int, frame: object) -> None:
    raise Interrupted("SIGTERM")


def main(
    argv: list[str] | None = None, *, devices: DeviceFactory | None = None, observer: Observer | None = None
) -> int:
    """Entry point of the ``usrobot`` console script.

    ``devices`` (how drivers are opened) and ``observer`` (who watches the tasks) are for in-process callers: the fault
    matrix, a live view."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.inject = {k: v for k, v in (("devices", devices), ("observer", observer)) if v is not None}
    if args.command == "bench":
        args.bench_args = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _on_sigterm)
    # Ctrl-C's path stops the robot even where the run inherited SIGINT ignored (a shell without job control
    # starts its background jobs so: a script's `usrobot run ... &`, CI): the live page's stop button sends it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(exc.one_line(), file=sys.stderr)
        return EXIT_USAGE
    except (KeyboardInterrupt, Interrupted) as exc:
        print(reason_of(exc)[1], file=sys.stderr)
        return EXIT_CODES[Outcome.INTERRUPTED]
    except UsrobotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CODES[Outcome.EXCEPTION]
    except Exception as exc:
        if args.log_level == "debug":
            raise
        print(
            f"internal error: {type(exc).__name__}: {exc} (rerun with --log-level debug for details)",
            file=sys.stderr,
        )
        return EXIT_CODES[Outcome.EXCEPTION]


if __name__ == "__main__":
    sys.exit(main())
