"""The ``usrobot`` command line: drivers, check, --help everywhere, config errors as exit 2 and one line."""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from subprocess import PIPE

import pytest

from usrobot import cli

REPO = Path(__file__).resolve().parents[1]
CORPUS = REPO / "tests" / "data" / "bad_configs"
SIM_YAML = REPO / "configs" / "sim.yaml"


def usrobot_cmd() -> list[str]:
    """The installed console script next to the interpreter, else ``python -m usrobot.cli``."""
    script = Path(sys.executable).parent / "usrobot"
    return [str(script)] if script.exists() else [sys.executable, "-m", "usrobot.cli"]


@dataclass
class Done:
    """A finished ``usrobot`` process and the folder it ran in."""

    args: list[str]
    returncode: int
    stdout: str
    stderr: str
    cwd: Path


#: A few corpus files run through the real console script (test_bad_configs runs them all in-process).
SUBPROCESS_CASES = {
    "tabs_indent.yaml": "line 3",
    "unknown_robot_driver.yaml": "robot.driver",
    "tag_python_object_apply.yaml": "line 5",
}


@pytest.fixture(scope="module")
def procs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Done]:
    """Every subprocess of this module, started at once (each costs an interpreter start) and awaited."""
    jobs: dict[str, list[str]] = {
        "drivers": ["drivers"],
        "check": ["check", str(SIM_YAML)],
        "run_bad": ["run", str(CORPUS / "gain_negative.yaml"), "--out", "out", "--quiet"],
    }
    jobs.update({name: ["check", str(CORPUS / name)] for name in SUBPROCESS_CASES})
    started = {}
    for key, args in jobs.items():
        cwd = tmp_path_factory.mktemp("cwd")
        p = subprocess.Popen([*usrobot_cmd(), *args], cwd=cwd, stdout=PIPE, stderr=PIPE, text=True)
        started[key] = (p, cwd)
    done = {}
    for key, (p, cwd) in started.items():
        out, err = p.communicate(timeout=120)
        done[key] = Done(jobs[key], p.returncode, out, err, cwd)
    return done


pytestmark = pytest.mark.usefixtures("keep_sigterm")


def _subcommands() -> list[str]:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(sub.choices)


@pytest.mark.slow  # a process per command
def test_drivers_lists_sim_and_synthetic_with_descriptions(procs: dict[str, Done]) -> None:
    res = procs["drivers"]
    assert res.returncode == 0, res.stderr
    rows = {}
    for line in res.stdout.splitlines():
        if line.startswith("  "):
            name, _, desc = line.strip().partition(" ")
            rows.setdefault(name, desc.strip())
    for name in ("sim", "synthetic"):
        assert name in rows, res.stdout
        assert rows[name] and not rows[name].startswith("(unavailable"), rows[name]
    assert "usrobot.robots" in res.stdout and "usrobot.image_sources" in res.stdout


@pytest.mark.slow  # a process per command
def test_check_default_config_names_its_drivers(procs: dict[str, Done]) -> None:
    res = procs["check"]
    assert res.returncode == 0, res.stderr
    assert f"{SIM_YAML}: OK" in res.stdout
    assert "would open robot: sim" in res.stdout
    assert "would open image_source: synthetic" in res.stdout
    assert "Traceback" not in res.stderr


def test_top_level_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--help"])
    assert info.value.code in (0, None)
    out = capsys.readouterr().out
    assert out.startswith("usage: usrobot")
    for name in _subcommands():
        assert name in out
    assert "--log-level" in out


def test_the_required_subcommands_exist() -> None:
    assert {"drivers", "check", "servo", "run", "resume", "solve"} <= set(_subcommands())


@pytest.mark.parametrize("name", _subcommands())
def test_help_on_every_subcommand(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = cli.main([name, "--help"])
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    assert rc in (0, None), f"usrobot {name} --help: exit {rc}, stderr {out.err!r}"
    assert "usage:" in out.out and name in out.out


def _one_config_error(stderr: str, file: str) -> str:
    """The key path of the single ``config error: FILE: key.path: reason`` line of ``stderr``."""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    prefix = f"config error: {file}: "
    assert lines[0].startswith(prefix), lines[0]
    key_path, sep, reason = lines[0][len(prefix) :].partition(": ")
    assert sep and reason.strip(), lines[0]
    return key_path


@pytest.mark.slow  # a process per command
@pytest.mark.parametrize("name", sorted(SUBPROCESS_CASES))
def test_bad_config_in_a_subprocess(name: str, procs: dict[str, Done]) -> None:
    res = procs[name]
    assert res.returncode == 2, res.stderr
    assert SUBPROCESS_CASES[name] in _one_config_error(res.stderr, str(CORPUS / name))
    assert res.stdout == ""
    assert list(res.cwd.iterdir()) == [], "something was created (a YAML tag ran?)"


@pytest.mark.slow  # a process per command
def test_run_with_a_bad_config_starts_nothing(procs: dict[str, Done]) -> None:
    res = procs["run_bad"]
    assert res.returncode == 2, res.stderr
    assert _one_config_error(res.stderr, str(CORPUS / "gain_negative.yaml")) == "servo.gain.lambda"
    assert not (res.cwd / "out").exists()


@pytest.mark.parametrize("what", ["folder", "missing file", "binary garbage", "empty file", "huge file"])
def test_unreadable_configs(tmp_path: Path, capsys: pytest.CaptureFixture[str], what: str) -> None:
    target = tmp_path / "lab.yaml"
    if what == "folder":
        target.mkdir()
    elif what == "binary garbage":
        target.write_bytes(bytes(range(256)))
    elif what == "empty file":
        target.write_bytes(b"")
    elif what == "huge file":
        target.write_text("robot: {driver: sim}\n" + "# padding line\n" * 80_000)
        assert target.stat().st_size > 1 << 20
    for argv in (["check", str(target)], ["run", str(target), "--out", str(tmp_path / "out")]):
        assert cli.main(argv) == 2
        assert _one_config_error(capsys.readouterr().err, str(target)) == "<root>"
    assert not (tmp_path / "out").exists()
