"""Every shipped config passes ``usrobot check`` without its devices; the README's driver table is complete."""

from __future__ import annotations

import re
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import yaml

from usrobot import cli, registry
from usrobot.config import load_config, parse_config
from usrobot.interfaces import Driver, DriverContext, Robot, WallClock

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))
#: configs naming real hardware: validated here, never opened
HARDWARE = {"ur5e_v4l2.yaml": ("ur_rtde", "v4l2", "serial"), "can_arm_v4l2.yaml": ("canopen402", "v4l2", None),
            "ur5e_igtl.yaml": ("ur_rtde", "igtl", "serial")}


def test_the_shipped_configs_are_there() -> None:
    names = {p.name for p in CONFIGS}
    assert {"sim.yaml", "sim_can.yaml", "ur5e_v4l2.yaml", "can_arm_v4l2.yaml", "replay.yaml"} <= names


@pytest.fixture
def nothing_opens(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any driver construction or open fails the test: ``check`` must validate without devices."""

    def refuse(self: Driver, *args: object, **kwargs: object) -> None:
        raise AssertionError(f"usrobot check constructed or opened {type(self).__name__}")

    monkeypatch.setattr(Driver, "__init__", refuse)
    monkeypatch.setattr(Driver, "open", refuse)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_passes_check_without_devices(path: Path, nothing_opens: None, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{path}: OK")
    cfg = load_config(path)
    assert path.read_text().startswith("#")  # commented for a lab to copy
    for spec in cfg.drivers.values():
        assert f"would open {spec.key}: {spec.name} " in out
    uses_sim = any(spec.cls.__module__.startswith("usrobot.sim") for spec in cfg.drivers.values())
    has_sim = cfg.world is not None and cfg.world.name == "sim"
    assert has_sim == uses_sim == cfg.simulated, "a sim: block only with a simulated driver (it sets the sim clock)"
    if path.name in HARDWARE:
        robot, source, switch = HARDWARE[path.name]
        assert cfg.drivers["robot"].name == robot and cfg.drivers["image_source"].name == source
        assert (cfg.drivers["enable_switch"].name if "enable_switch" in cfg.drivers else None) == switch
        assert "clock: wall-clock" in out


def test_the_readme_driver_table_lists_every_registered_driver() -> None:
    readme = (REPO / "README.md").read_text()
    section = readme.split("\n## Drivers\n", 1)[1].split("\n## ", 1)[0]
    rows = set(re.findall(r"^\| (robot|image source|enable switch) \| `(\w+)` \|", section, flags=re.M))
    kinds = {"robot": "robot", "image_source": "image source", "enable_switch": "enable switch"}
    registered = {(kinds[kind], name) for kind in kinds for name, _ in registry.describe(kind)}
    assert registered <= rows
    assert "docs/drivers_io.md" in section and "docs/drivers_can.md" in section


def _readme_example() -> tuple[str, str]:
    """The toml and python blocks of README's "Adding a lab's own driver"."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("\n### Adding a lab's own driver\n", 1)[1].split("\n## ", 1)[0]
    toml = re.search(r"```toml\n(.*?)```", section, flags=re.S)
    code = re.search(r"```python\n(.*?)```", section, flags=re.S)
    assert toml and code
    return toml.group(1), code.group(1)


def test_the_readme_example_driver_registers_and_validates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """The lab's package of the README, installed as its entry point says, is listed and selectable by name."""
    toml, code = _readme_example()
    group = re.search(r'^\[project\.entry-points\."([\w.]+)"\]$', toml, flags=re.M)
    entry = re.search(r'^(\w+) = "([\w.]+):(\w+)"$', toml, flags=re.M)
    assert group and entry and group.group(1) == registry.GROUPS["robot"]
    name, module, cls_name = entry.groups()
    package = tmp_path / module.split(".")[0]
    package.mkdir()
    (package / "__init__.py").write_text("")
    (tmp_path / (module.replace(".", "/") + ".py")).write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    real = registry.entry_points
    lab = EntryPoint(name=name, value=f"{module}:{cls_name}", group=group.group(1))
    monkeypatch.setattr(
        registry, "entry_points", lambda group: [*real(group=group), *([lab] if group == lab.group else [])]
    )
    assert cli.main(["drivers"]) == 0
    assert re.search(rf"^  {name} +MyLab arm over its UDP velocity interface$", capsys.readouterr().out, re.M)
    config = (REPO / "configs" / "sim.yaml").read_text()
    robot_block = config[config.index("robot:\n") : config.index("image_source:")]
    cfg_file = tmp_path / "lab.yaml"
    cfg_file.write_text(config.replace(robot_block, f"robot: {{driver: {name}, host: 10.0.0.2}}\n\n"))
    assert cli.main(["check", str(cfg_file)]) == 0
    assert f"would open robot: {name} " in capsys.readouterr().out
    cfg = load_config(cfg_file)
    arm = cfg.drivers["robot"].cls(cfg.drivers["robot"].options, DriverContext(clock=WallClock()))
    assert isinstance(arm, Robot) and arm.control_period_s == pytest.approx(1 / 250)
    bad = cfg_file.read_text().replace("host: 10.0.0.2", "host: 10.0.0.2, rate_hz: 5")
    cfg_file.write_text(bad)
    assert cli.main(["check", str(cfg_file)]) == 2  # its options are validated like the built-in drivers'
    assert "robot.rate_hz: unknown key" in capsys.readouterr().err


def test_the_readme_config_example_is_a_valid_config() -> None:
    """The short config of README's "Configuration" passes the same validation as a config file."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("\n## Configuration\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```yaml\n(.*?)```", section, flags=re.S)
    assert block
    cfg = parse_config(yaml.safe_load(block.group(1)), "README.md")
    assert cfg.simulated and cfg.drivers["robot"].name == "sim" and cfg.campaign.generate is not None
