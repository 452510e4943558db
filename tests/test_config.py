"""Config loader: the default config loads; every kind of error is one ConfigError line with its key path."""

from __future__ import annotations

import os
import subprocess
import typing
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import pytest
import yaml

from usrobot import cli, registry
from usrobot import config as config_module
from usrobot.config import (
    MAX_CONFIG_BYTES,
    MAX_YAML_DEPTH,
    ProbeConfig,
    RawConfig,
    RunConfig,
    SafetyConfig,
    ServoConfig,
    load_config,
    parse_config,
    read_yaml,
)
from usrobot.interfaces import ConfigError
from usrobot.sim.robot import SimRobot
from usrobot.sim.synthetic import SyntheticImageSource
from usrobot.spatial import PAPER_ROUGH, PAPER_TRUE

REPO = Path(__file__).resolve().parents[1]

#: The smallest valid config: simulated drivers, every other section from its defaults.
MINIMAL = "robot: {driver: sim}\nimage_source: {driver: synthetic}\nsim: {}\n"


def minimal() -> dict[str, Any]:
    return yaml.safe_load(MINIMAL)


def write(tmp_path: Path, text: str | bytes, name: str = "cfg.yaml") -> Path:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return p


def refused(path: Path) -> ConfigError:
    """The ConfigError of loading ``path``, checked to be one line naming the file."""
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert err.file == str(path)
    line = err.one_line()
    assert "\n" not in line and "\r" not in line
    assert line == f"config error: {path}: {err.key_path or '<root>'}: {err.reason}"
    return err


def test_default_config_loads_with_the_papers_values() -> None:
    cfg = load_config(REPO / "configs" / "sim.yaml")
    assert {k: s.name for k, s in cfg.drivers.items()} == {"robot": "sim", "image_source": "synthetic"}
    assert cfg.drivers["robot"].cls is SimRobot
    assert cfg.drivers["image_source"].cls is SyntheticImageSource
    assert cfg.probe.initial_calibration == PAPER_ROUGH
    assert cfg.simulated and cfg.world is not None and cfg.world.options.truth == PAPER_TRUE
    assert (cfg.servo.target_px.row, cfg.servo.target_px.col) == (144, 384)
    assert cfg.servo.theta_u_deg == (0.0, 5.0, 15.0)
    assert cfg.servo.gain.lambda_ == pytest.approx(0.2)
    assert cfg.servo.estimator.theta0_wire1 == (0.2, 0.2, 0.0, 0.0)
    assert cfg.servo.estimator.theta0_wire2 == (-0.2, -0.2, 0.0, 0.0)
    assert cfg.path.endswith("sim.yaml")


def test_minimal_config_takes_defaults(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, MINIMAL))
    assert (cfg.probe.image_size_px.rows, cfg.probe.image_size_px.cols) == (576, 768)
    assert cfg.probe.center_rc() == (288.0, 384.0)
    assert cfg.drivers["robot"].options == SimRobot.Options()


def test_valid_file_just_under_the_size_limit_loads(tmp_path: Path) -> None:
    pad = MAX_CONFIG_BYTES - len(MINIMAL) - 64
    text = MINIMAL + "recording_dir: " + "r" * pad + "\n"
    p = write(tmp_path, text)
    assert p.stat().st_size <= MAX_CONFIG_BYTES
    assert load_config(p).recording_dir == "r" * pad


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value


# (what, key to set, value, expected key path, words expected in the reason)
MUTATIONS: list[tuple[str, str, Any, str, tuple[str, ...]]] = [
    ("unknown top-level key", "servos", {}, "servos", ("unknown key",)),
    ("unknown driver option", "robot.max_speed_m_s", 0.1, "robot.max_speed_m_s", ("unknown key",)),
    ("unknown nested driver option", "image_source.render.radius", 5, "image_source.render.radius", ()),
    ("unknown gain key", "servo.gain.lamda", 0.2, "servo.gain.lamda", ("unknown key",)),
    ("unknown generate key", "campaign.generate.cnt", 20, "campaign.generate.cnt", ("unknown key",)),
    ("missing key", "servo.target_px", {"row": 144}, "servo.target_px.col", ("missing",)),
    ("wrong type: word for a number", "servo.timeout_s", "sixty", "servo.timeout_s", ("sixty",)),
    ("wrong type: list for a section", "servo", [1, 2], "servo", ()),
    ("wrong type: fraction for an int", "servo.convergence.hold_frames", 2.5, "servo.convergence.hold_frames", ()),
    ("wrong type: driver name", "robot.driver", 5, "robot.driver", ()),
    ("out of range: negative gain", "servo.gain.lambda", -0.2, "servo.gain.lambda", ("greater than 0",)),
    ("out of range: zero gain", "servo.gain.lambda", 0, "servo.gain.lambda", ("greater than 0",)),
    ("out of range: negative f0", "servo.estimator.f0", -1.0, "servo.estimator.f0", ()),
    ("out of range: 0 rows", "probe.image_size_px.rows", 0, "probe.image_size_px.rows", ()),
    ("out of range: 100000 cols", "probe.image_size_px.cols", 100000, "probe.image_size_px.cols", ()),
    ("out of range: driver option", "robot.latency_s", 5.0, "robot.latency_s", ()),
    ("too few generated poses", "campaign.generate.count", 3, "campaign.generate.count", ()),
    ("target outside the image", "servo.target_px", {"row": 600, "col": 10}, "servo.target_px", ("outside",)),
    ("fault the driver cannot inject", "robot.faults", [{"kind": "blank_frames", "at_s": 1}], "robot.faults", ()),
]


@pytest.mark.parametrize(("what", "key", "value", "key_path", "words"), MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_parse_config_error_names_the_key(
    what: str, key: str, value: Any, key_path: str, words: tuple[str, ...]
) -> None:
    data = minimal()
    _set(data, key, value)
    with pytest.raises(ConfigError) as info:
        parse_config(data, "lab.yaml")
    err = info.value
    assert (err.file, err.key_path) == ("lab.yaml", key_path), err.one_line()
    assert "\n" not in err.one_line()
    for w in words:
        assert w in err.reason


@pytest.mark.parametrize(
    ("section", "key_path"),
    [("robot", "robot"), ("image_source", "image_source"), ("sim", "sim")],
    ids=["no robot", "no image_source", "sim drivers without sim block"],
)
def test_missing_section(section: str, key_path: str) -> None:
    data = minimal()
    del data[section]
    with pytest.raises(ConfigError) as info:
        parse_config(data, "lab.yaml")
    assert info.value.key_path == key_path


@pytest.mark.parametrize("kind", ["robot", "image_source", "enable_switch"])
def test_unknown_driver_lists_every_known_one(kind: str) -> None:
    data = minimal()
    data[kind] = {"driver": "no_such_driver"}
    with pytest.raises(ConfigError) as info:
        parse_config(data, "lab.yaml")
    err = info.value
    assert err.key_path == f"{kind}.driver"
    assert "no_such_driver" in err.reason
    known = registry.available(kind)
    assert known, f"no {kind} driver registered"
    for name in known:
        assert name in err.reason


def test_campaign_with_both_poses_and_generate() -> None:
    data = minimal()
    data["campaign"] = {"generate": {"count": 6}, "poses": [{"target_px": {"row": 100, "col": 100}}] * 6}
    with pytest.raises(ConfigError) as info:
        parse_config(data, "lab.yaml")
    assert info.value.key_path.startswith("campaign")
    assert "poses" in info.value.reason and "generate" in info.value.reason


@pytest.mark.parametrize(
    ("yaml_text", "key_path"),
    [
        ("servo: {gain: {lambda: .nan}}", "servo.gain.lambda"),
        ("servo: {timeout_s: .inf}", "servo.timeout_s"),
        ("servo: {timeout_s: -.Inf}", "servo.timeout_s"),
        ("servo: {target_px: {row: .NaN, col: 3}}", "servo.target_px.row"),
        ("servo: {estimator: {theta0_wire1: [.nan, 0, 0, 0]}}", "servo.estimator.theta0_wire1"),
        ("sim: {phantom: {crossing_m: [.inf, 0, 0]}}", "sim.phantom.crossing_m"),
        ("robot: {driver: sim, latency_s: .nan}", "robot.latency_s"),
        ("robot: {driver: sim, max_linear_m_s: .inf}", "robot.max_linear_m_s"),
    ],
)
def test_nan_and_inf_are_refused(tmp_path: Path, yaml_text: str, key_path: str) -> None:
    data = minimal()
    data.update(yaml.safe_load(yaml_text))
    err = refused(write(tmp_path, yaml.safe_dump(data)))
    assert err.key_path.startswith(key_path), err.one_line()


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("robot: {driver: sim\nimage_source: {driver: synthetic}\n", 2),
        ("robot:\n  driver: sim\n   latency_s: 0.1\n", 3),
        ("robot:\n\tdriver: sim\n", 2),
        (MINIMAL + "servo:\n  gain:\n  \tlambda: 0.2\n", 6),
        (MINIMAL + "recording_dir: 'unterminated\n", 5),
    ],
    ids=["unclosed flow", "bad indent", "tab indent", "tab in nested block", "unterminated quote"],
)
def test_bad_yaml_gives_its_line(tmp_path: Path, text: str, line: int) -> None:
    err = refused(write(tmp_path, text))
    assert err.key_path.startswith(f"line {line} "), err.one_line()
    assert "YAML" in err.reason
    if "\t" in text:
        assert "\\t" in err.reason


@pytest.mark.parametrize(
    "tag",
    [
        "!!python/object/apply:os.system ['touch {marker}']",
        "!!python/object/apply:subprocess.call [['touch', '{marker}']]",
        "!!python/object/new:subprocess.Popen [['touch', '{marker}']]",
        "!!python/name:os.system",
        "!!python/module:os",
    ],
)
def test_python_tags_are_refused_and_nothing_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, tag: str) -> None:
    marker = tmp_path / "executed"
    calls: list[object] = []
    monkeypatch.setattr(os, "system", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(subprocess, "call", lambda *a, **k: calls.append(a))
    p = write(tmp_path, MINIMAL + "servo: " + tag.format(marker=marker) + "\n")
    err = refused(p)
    assert err.key_path.startswith("line 4 ")
    assert "python/" in err.reason
    assert calls == [] and not marker.exists()


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"", ("empty",)),
        (b"# only a comment\n", ("empty",)),
        (b"~\n", ("empty",)),
        (bytes((i * 151 + 89) % 256 for i in range(700)), ("UTF-8",)),
        (MINIMAL.encode() + b"# \x00\x01\x02\n", ("NUL",)),
        (MINIMAL.encode("utf-16"), ("UTF-8",)),
        (b"- robot\n- image_source\n", ("mapping", "list")),
        (b"42\n", ("mapping", "int")),
    ],
    ids=["empty", "comments only", "null", "binary garbage", "NUL bytes", "UTF-16", "top-level list", "scalar"],
)
def test_whole_file_problems(tmp_path: Path, content: bytes, words: tuple[str, ...]) -> None:
    err = refused(write(tmp_path, content))
    assert err.key_path == ""
    for w in words:
        assert w in err.reason


def test_huge_file_is_refused_before_parsing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "huge.yaml"
    with p.open("w") as f:
        f.write(MINIMAL)
        f.write("# padding\n" * (MAX_CONFIG_BYTES // 10 + 10))
    assert p.stat().st_size > 1 << 20
    monkeypatch.setattr(yaml, "safe_load", lambda *a, **k: pytest.fail("a huge file was parsed"))
    err = refused(p)
    assert err.key_path == "" and "too large" in err.reason and str(MAX_CONFIG_BYTES) in err.reason


def test_folder_instead_of_a_file(tmp_path: Path) -> None:
    err = refused(tmp_path)
    assert err.key_path == "" and "folder" in err.reason


def test_missing_file(tmp_path: Path) -> None:
    err = refused(tmp_path / "nope.yaml")
    assert err.key_path == "" and "cannot read" in err.reason


def test_read_yaml_returns_the_mapping(tmp_path: Path) -> None:
    assert read_yaml(write(tmp_path, MINIMAL)) == minimal()


def test_huge_integer_is_a_config_error(tmp_path: Path) -> None:
    """PyYAML raises a bare ValueError on integers above Python's 4300-digit limit; that is still bad input."""
    refused(write(tmp_path, MINIMAL + "probe: {image_size_px: {rows: 1" + "0" * 5000 + "}}\n"))


@pytest.mark.parametrize("style", ["flow", "block"])
def test_nesting_deeper_than_the_limit_is_refused_at_the_limit(tmp_path: Path, style: str) -> None:
    """``MAX_YAML_DEPTH`` nodes from the root to the leaf load; one more is refused (in flow style before the scanner
    reads the rest of the line: a file nested 1000 deep is refused in milliseconds, tests/data/bad_configs)."""

    def nested(levels: int) -> str:  # the root mapping, then ``levels`` sequences, then the scalar leaf
        if style == "flow":
            return "x: " + "[" * levels + "1" + "]" * levels + "\n"
        return "x:\n" + "".join("  " * i + "-\n" for i in range(1, levels)) + "  " * levels + "- 1\n"

    assert read_yaml(write(tmp_path, nested(MAX_YAML_DEPTH - 2)))["x"] is not None
    err = refused(write(tmp_path, nested(MAX_YAML_DEPTH - 1)))
    assert err.key_path == "" and err.reason == "YAML nested too deeply"


YAML_FORMS = [
    "a: &base {x: 1, y: [1, 2.5, -3e-2]}\nb:\n  <<: *base\n  y: null\n",
    "ints: [0x1f, 0o17, 017, 1_000, +12, -0]\nfloats: [.inf, -.Inf, .nan, 1e3, 6.8523015e+5]\n",
    "flags: [yes, No, on, OFF, true, False, ~, null, '', 'yes']\nwhen: 2026-12-15\nat: 2001-12-14t21:59:43.10-05:00\n",
    'text: |\n  two\n  lines\nfolded: >\n  one\n  line\nq: "tab\\there \\u00e9"\n',
    "set: !!set {a, b}\nbin: !!binary aGVsbG8=\nstr: !!str 12\nlist:\n- - 1\n  - {k: v}\n- []\n",
    "k: v  # comment\n? complex key\n: value\n'single ''quoted''': 1\n",
]


@pytest.mark.parametrize(
    "text", [*YAML_FORMS, *(p.read_text() for p in sorted((REPO / "configs").glob("*.yaml")))]
)
def test_libyaml_reads_what_the_pure_python_loader_reads(text: str) -> None:
    """Configs are parsed by libyaml (10x faster) with the pure-Python loader as the reference: the same data, and
    libyaml really used (a document it refused would silently fall back to the slow path)."""
    reference = yaml.load(text, Loader=config_module._StrictLoader)
    fast = yaml.load(text, Loader=config_module._CStrictLoader)
    assert repr(fast) == repr(reference)  # repr: NaN == NaN, and int, float and bool told apart
    assert repr(config_module._load_strict(text)) == repr(reference)


@pytest.mark.parametrize(
    "tail", ["probe: {image_size_px: [1, 2}\n", "robot: {driver: sim}\n", "probe:\n  a: 1\n   b: 2\n"]
)
def test_refusals_are_the_pure_python_loaders(tmp_path: Path, tail: str) -> None:
    """Whatever libyaml refuses, the error reported is the pure-Python loader's, with its line and column."""
    text = MINIMAL + tail
    with pytest.raises(yaml.MarkedYAMLError) as reference:
        yaml.load(text, Loader=config_module._StrictLoader)
    err = refused(write(tmp_path, text))
    mark = reference.value.problem_mark
    assert err.key_path == f"line {mark.line + 1} col {mark.column + 1}"
    assert reference.value.problem.replace("\n", " ") in err.reason


def test_duplicate_keys_are_refused(tmp_path: Path) -> None:
    """A second ``robot:`` block would silently replace the first one (safe_load keeps the last)."""
    err = refused(write(tmp_path, MINIMAL + "robot: {driver: sim, latency_s: 0.5}\n"))
    assert "duplicate" in err.reason.lower() and "robot" in err.one_line()


def _can_config() -> dict[str, Any]:
    return yaml.safe_load((REPO / "configs" / "sim_can.yaml").read_text())


@pytest.mark.parametrize(
    ("edit", "key_path", "words"),
    [
        (lambda d: d["sim"]["can_drives"].update(pdo=2), "sim.can_drives.pdo", ("unknown key",)),
        (lambda d: d["sim"]["can_drives"].update(initial_joints_deg=[0.0] * 6), "sim.can_drives",
         ("is outside the limits of node",)),
        (lambda d: d["sim"]["can_drives"]["faults"].append({"kind": "emcy", "at_s": 1, "node_id": 9}),
         "sim.can_drives", ("not one of the drives",)),
        (lambda d: d["sim"]["can_drives"]["faults"].append({"kind": "exception", "at_s": 1}),
         "sim.can_drives.faults.0.kind", ()),
        (lambda d: d.update(sim=[1, 2]), "sim", ("must be a mapping",)),
        (lambda d: d.pop("sim"), "sim", ("needs a simulated world", "'sim:' block")),
        (lambda d: d["robot"].update(simulate_drives=True), "robot.simulate_drives", ("unknown key",)),
        (lambda d: d["robot"].update(joints=[{**d["robot"]["joints"][0], "velocity_unit": "rad_per_s"}]),
         "robot.joints.0.velocity_unit", ()),  # the robot's own copy (the anchor shares one list with the world)
        (lambda d: d["robot"].update(quick_stop_option=0), "robot.quick_stop_option", ()),
        (lambda d: d["robot"].update(master_node_id=3), "robot", ("also a joint's node id",)),
        (lambda d: d["robot"].update(master_heartbeat_timeout_ms=20), "robot", ("1.5 x master_heartbeat_period",)),
    ],
    ids=["unknown can_drives key", "initial joints outside", "fault on a missing node", "driver fault kind",
         "world block not a mapping", "sim driver without world", "no simulator switch", "unknown unit",
         "coasting quick stop", "master id clash", "consumer time too short"],
)  # fmt: skip
def test_the_world_and_can_blocks_are_validated(tmp_path: Path, edit: Any, key_path: str, words: tuple) -> None:
    """The sim world (a plug-in) validates its own block, with the same one-line errors as every block."""
    d = _can_config()
    if key_path == "sim":  # a sim driver needs the sim world
        d = {**minimal(), **({"sim": d["sim"]} if "sim" in d else {})}
    edit(d)
    err = refused(write(tmp_path, yaml.safe_dump(d)))
    assert err.key_path == key_path, err.one_line()
    assert all(w in err.reason for w in words), err.one_line()


def test_worlds_are_found_by_name_like_drivers() -> None:
    assert "sim" in registry.available("world")
    cfg = parse_config(_can_config(), str(REPO / "configs" / "sim_can.yaml"))
    assert cfg.world is not None and cfg.world.name == "sim" and cfg.simulated
    can = cfg.world.options.can_drives
    assert can is not None and can.channel == cfg.drivers["robot"].options.channel
    hw = load_config(REPO / "configs" / "can_arm_v4l2.yaml")
    assert hw.world is None and not hw.simulated


def test_run_config_sections_are_typed_attributes() -> None:
    """Every top-level section is a declared, typed attribute (no forwarding by name); a world block is reached
    through ``cfg.world``, not as an attribute named after it."""
    from usrobot.vision.params import VisionParams

    assert "__getattr__" not in vars(RunConfig)
    sections = [name for name in RawConfig.model_fields if name != "vision"]  # vision: validated further, a field
    hints = {name: typing.get_type_hints(getattr(RunConfig, name).fget)["return"] for name in sections}
    assert hints["servo"] is ServoConfig and hints["safety"] is SafetyConfig and hints["probe"] is ProbeConfig
    assert typing.get_type_hints(RunConfig, localns={"VisionParams": VisionParams})["vision"] is VisionParams
    cfg = load_config(REPO / "configs" / "sim.yaml")
    for name in sections:
        assert getattr(cfg, name) is getattr(cfg.raw, name), name
    assert isinstance(cfg.vision, VisionParams)
    with pytest.raises(AttributeError):
        cfg.sim  # noqa: B018


LAB_WORLDS = '''
from usrobot.interfaces import DriverContext, WallClock, WorldPlugin


class LabTwin(WorldPlugin):
    description = "a lab's own simulated world"

    def context(self, config_dir, image_size_rc, image_center_rc):
        return DriverContext(clock=WallClock(), config_dir=config_dir)


class LabOnTheWallClock(LabTwin):
    description = "a lab's world that runs in real time"
    simulated = False
'''


@pytest.fixture
def lab_worlds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Two third-party world plug-ins registered in ``usrobot.worlds`` (as a lab's package would): ``lab_twin``
    (simulated, the default) and ``lab_live`` (says it is not); a config on hardware drivers with a ``lab_twin:``
    block, written in ``tmp_path``."""
    (tmp_path / "labworlds.py").write_text(LAB_WORLDS)
    monkeypatch.syspath_prepend(str(tmp_path))
    real = registry.entry_points
    labs = [
        EntryPoint(name="lab_twin", value="labworlds:LabTwin", group="usrobot.worlds"),
        EntryPoint(name="lab_live", value="labworlds:LabOnTheWallClock", group="usrobot.worlds"),
    ]
    monkeypatch.setattr(
        registry, "entry_points",
        lambda group: [*real(group=group), *(labs if group == "usrobot.worlds" else [])],
    )  # fmt: skip
    return write(tmp_path, "robot: {driver: ur_rtde, host: 127.0.0.1}\nimage_source: {driver: files, path: rec}\n"
                 "lab_twin: {}\n")  # fmt: skip


def test_a_third_party_world_under_another_name_is_simulated(lab_worlds: Path) -> None:
    """Whether a run is simulated comes from its world plug-in (``WorldPlugin.simulated``), not the block's name."""
    cfg = load_config(lab_worlds)
    assert cfg.world is not None and cfg.world.name == "lab_twin" and cfg.simulated
    live = load_config(write(lab_worlds.parent, lab_worlds.read_text().replace("lab_twin:", "lab_live:"), "l.yaml"))
    assert live.world is not None and live.world.name == "lab_live" and not live.simulated


def test_check_names_the_clock_from_the_world_plugin(lab_worlds: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["check", str(lab_worlds)]) == 0
    assert "  clock: simulated (lab_twin world); " in capsys.readouterr().out
    live = write(lab_worlds.parent, lab_worlds.read_text().replace("lab_twin:", "lab_live:"), "l.yaml")
    assert cli.main(["check", str(live)]) == 0
    assert "  clock: wall-clock (lab_live world); " in capsys.readouterr().out


@pytest.mark.parametrize("command", ["servo", "run", "sweep"])
def test_the_monitor_paces_a_third_party_simulated_world(
    lab_worlds: Path, monkeypatch: pytest.MonkeyPatch, command: str
) -> None:
    """The commands tell the monitor a run is simulated (it paces those) from the config's world plug-in."""
    seen: dict[str, Any] = {}

    def monitored(args: Any, body: Any, *, run_dir: Path, simulated: bool, title: str) -> int:
        seen.update(simulated=simulated, title=title)
        return 0

    monkeypatch.setattr(cli, "run_monitored", monitored)
    assert cli.main([command, str(lab_worlds), "--out", str(lab_worlds.parent / "out")]) == 0
    assert seen == {"simulated": True, "title": f"usrobot {command} {lab_worlds}"}
    hardware = write(lab_worlds.parent, "\n".join(lab_worlds.read_text().splitlines()[:2]) + "\n", "hw.yaml")
    assert cli.main([command, str(hardware), "--out", str(lab_worlds.parent / "out")]) == 0
    assert seen["simulated"] is False


def test_campaign_trust_keys() -> None:
    """Issue 13's keys: defaults, and the errors that name them."""
    cfg = parse_config(minimal(), "lab.yaml")
    c = cfg.campaign
    assert c.holdout_poses == 5 and c.max_residual_rms_m == 0.0005 and c.crossing_check.enabled
    assert c.crossing_check.min_step_m <= c.crossing_check.max_step_m and c.crossing_check.correct
    listed = [{"target_px": {"row": 100 + i, "col": 100}, "holdout": i < 3} for i in range(8)]
    for campaign, key in (
        ({"poses": listed}, "campaign.poses"),  # 5 poses left to solve on
        ({"crossing_check": {"min_step_m": 0.003, "max_step_m": 0.002}}, "campaign.crossing_check"),
        ({"max_residual_rms_m": 0}, "campaign.max_residual_rms_m"),
        ({"holdout_poses": -1}, "campaign.holdout_poses"),
    ):
        data = minimal()
        data["campaign"] = campaign
        with pytest.raises(ConfigError) as info:
            parse_config(data, "lab.yaml")
        assert info.value.key_path.startswith(key), info.value.key_path
