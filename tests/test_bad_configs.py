"""The bad-input corpus (issue 8 point 5): every broken config gives exit 2, one line naming file and key path.

Each file in ``tests/data/bad_configs/`` is run in-process through ``usrobot.cli.main`` (``check`` and ``run``)
with every driver's ``open`` replaced by a recorder, so "no driver opened" is shown, not assumed.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from usrobot import cli
from usrobot.interfaces import Driver
from usrobot.sim.robot import SimRobot
from usrobot.sim.synthetic import SyntheticImageSource

CORPUS = Path(__file__).resolve().parent / "data" / "bad_configs"
REPO = Path(__file__).resolve().parents[1]

#: Corpus file -> substring expected in the key path of ``config error: FILE: KEY.PATH: reason``.
#: ``<root>`` is the key path of whole-file problems; ``line N`` the location of YAML syntax errors;
#: ``a|b`` accepts either.
EXPECTED_KEY: dict[str, str] = {
    # YAML syntax, tabs, several documents
    "syntax_unclosed_flow.yaml": "line 3",
    "syntax_bad_indent.yaml": "line 4",
    "syntax_unterminated_quote.yaml": "line 6",
    "syntax_two_documents.yaml": "line 5",
    "syntax_colon_in_value.yaml": "line 2",
    "tabs_indent.yaml": "line 3",
    "tabs_in_nested_block.yaml": "line 7",
    "duplicate_section.yaml": "line 5|robot",  # the second 'robot:' must not silently replace the first
    "deep_nesting.yaml": "<root>",
    "huge_integer.yaml": "",  # any key path or location, but a config error, not a crash
    # YAML tags: safe_load refuses them, nothing is constructed or run
    "tag_python_object_apply.yaml": "line 5",
    "tag_python_name.yaml": "line 5",
    "tag_python_object_new.yaml": "line 2",
    "tag_custom_include.yaml": "line 5",
    "alias_bomb.yaml": "campaign.poses.0",
    # not a YAML mapping at all
    "empty.yaml": "<root>",
    "only_comments.yaml": "<root>",
    "binary_garbage.bin": "<root>",
    "nul_bytes.yaml": "<root>",
    "latin1_text.yaml": "<root>",
    "utf16_text.yaml": "<root>",
    "control_character.yaml": "<root>",
    "top_level_list.yaml": "<root>",
    "top_level_scalar.yaml": "<root>",
    # unknown keys at several depths
    "unknown_top_level_key.yaml": "servos",
    "unknown_robot_option.yaml": "robot.max_speed_m_s",
    "unknown_render_option.yaml": "image_source.render.radius",
    "unknown_gain_key.yaml": "servo.gain.lamda",
    "unknown_generate_key.yaml": "campaign.generate.cnt",
    "unknown_phantom_key.yaml": "sim.phantom.crossing",
    "unknown_vision_key.yaml": "vision.threshhold_mode",
    # missing sections and keys
    "missing_robot.yaml": "robot",
    "missing_image_source.yaml": "image_source",
    "missing_driver_name.yaml": "robot.driver",
    "missing_target_col.yaml": "servo.target_px.col",
    "null_section.yaml": "robot",
    "sim_driver_without_sim_block.yaml": "sim",
    # wrong types
    "string_for_number.yaml": "servo.timeout_s",
    "number_with_unit_string.yaml": "robot.latency_s",
    "date_for_number.yaml": "servo.timeout_s",
    "fraction_for_integer.yaml": "servo.convergence.hold_frames",
    "list_for_section.yaml": "servo",
    "wrong_tuple_length.yaml": "servo.theta_u_deg",
    "number_for_driver_name.yaml": "robot.driver",
    "string_for_driver_block.yaml": "robot",
    # out of range
    "gain_negative.yaml": "servo.gain.lambda",
    "gain_zero.yaml": "servo.gain.gain_at_zero",
    "adaptive_gain_inverted.yaml": "servo.gain",
    "estimator_f0_negative.yaml": "servo.estimator.f0",
    "negative_scale.yaml": "probe.initial_calibration.sx_m_per_px",
    "rotation_too_large.yaml": "servo.theta_u_deg",
    "safety_negative_speed.yaml": "safety.max_linear_m_s",
    "safety_workspace_inverted.yaml": "safety.workspace",
    "zero_wire_direction.yaml": "sim.phantom.wire1_direction",
    # NaN / inf
    "nan_gain.yaml": "servo.gain.lambda",
    "inf_timeout.yaml": "servo.timeout_s",
    "neg_inf_translation.yaml": "probe.initial_calibration.translation_m",
    "nan_target_row.yaml": "servo.target_px.row",
    "inf_robot_option.yaml": "robot.max_linear_m_s",
    "inf_vision_option.yaml": "vision.max_jump_px",
    # image geometry
    "image_zero_rows.yaml": "probe.image_size_px.rows",
    "image_huge_cols.yaml": "probe.image_size_px.cols",
    "target_outside_image.yaml": "servo.target_px",
    "image_center_outside.yaml": "probe.image_center_px",
    # drivers
    "unknown_robot_driver.yaml": "robot.driver",
    "unknown_image_driver.yaml": "image_source.driver",
    "unknown_switch_driver.yaml": "enable_switch.driver",
    "fault_kind_wrong_for_driver.yaml": "robot.faults",
    "fault_kind_unknown.yaml": "image_source.faults.0.kind",
    # campaign
    "campaign_poses_and_generate.yaml": "campaign",
    "campaign_five_poses.yaml": "campaign.poses",
    "campaign_generate_count_too_small.yaml": "campaign.generate.count",
    "campaign_pose_target_outside.yaml": "campaign.poses.6.target_px",
    "campaign_region_outside_image.yaml": "campaign.generate.region_px",
    "campaign_bad_on_failure.yaml": "campaign.on_failure",
    "campaign_servo_unknown_key.yaml": "campaign.servo.fusion_deadband",
    "campaign_servo_decoupled_without_secondary.yaml": "campaign.servo",
    "campaign_servo_bad_gain.yaml": "campaign.servo.gain.lambda",
    "campaign_refine_too_few_samples.yaml": "campaign.refine_model.after_samples",
    "convergence_frame_tolerance_below.yaml": "servo.convergence",
}

#: Reasons that must name what is known or allowed, so the user can fix the file without reading code.
EXPECTED_REASON: dict[str, tuple[str, ...]] = {
    "unknown_robot_driver.yaml": ("kuka_iiwa", "sim"),
    "unknown_image_driver.yaml": ("epiphan", "synthetic"),
    "fault_kind_wrong_for_driver.yaml": ("blank_frames", "protective_stop"),
    "unknown_top_level_key.yaml": ("unknown key",),
    "missing_robot.yaml": ("missing",),
    "tag_python_object_apply.yaml": ("python/object/apply",),
    "campaign_servo_decoupled_without_secondary.yaml": ("gain.secondary",),
}


def split_config_error(line: str, file: str) -> tuple[str, str]:
    """``(key_path, reason)`` of a ``config error: FILE: key.path: reason`` line; asserts the prefix."""
    prefix = f"config error: {file}: "
    assert line.startswith(prefix), f"not a config error line for {file}: {line!r}"
    key_path, sep, reason = line[len(prefix) :].partition(": ")
    assert sep and key_path and reason.strip(), f"no key path or reason in {line!r}"
    return key_path, reason


@pytest.fixture
def driver_opens(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Every driver construction or open is recorded; an open raises so a run cannot go on."""
    events: list[str] = []
    init = Driver.__init__

    def record_init(self: Driver, *args: object, **kwargs: object) -> None:
        events.append(f"constructed {type(self).__name__}")
        init(self, *args, **kwargs)

    def refuse_open(self: Driver) -> None:
        events.append(f"opened {type(self).__name__}")
        raise RuntimeError("a driver was opened")

    monkeypatch.setattr(Driver, "__init__", record_init)
    monkeypatch.setattr(Driver, "open", refuse_open)
    monkeypatch.setattr(SimRobot, "_open", refuse_open)
    monkeypatch.setattr(SyntheticImageSource, "_open", refuse_open)
    return events


pytestmark = pytest.mark.usefixtures("keep_sigterm")


def test_corpus_is_complete() -> None:
    on_disk = {p.name for p in CORPUS.iterdir() if p.is_file()}
    assert len(on_disk) >= 30
    assert on_disk == set(EXPECTED_KEY), (
        f"files without expectation: {sorted(on_disk - set(EXPECTED_KEY))}, "
        f"expectations without file: {sorted(set(EXPECTED_KEY) - on_disk)}"
    )


def test_driver_recorder_sees_a_real_run(
    driver_opens: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Positive control: on a valid config ``run`` does reach the patched ``open`` (so its absence means something)."""
    rc = cli.main(["run", str(REPO / "configs" / "sim.yaml"), "--out", str(tmp_path / "out"), "--quiet"])
    assert rc != 0
    assert any(e.startswith("opened ") for e in driver_opens), driver_opens
    assert "config error" not in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(EXPECTED_KEY))
def test_bad_config_is_refused_in_one_line(
    name: str,
    driver_opens: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)  # a tag that ran a command would leave its marker here
    path = str(CORPUS / name)
    out = tmp_path / "out"
    for argv in (["check", path], ["run", path, "--out", str(out), "--quiet"]):
        rc = cli.main(argv)
        captured = capsys.readouterr()
        lines = captured.err.splitlines()
        assert rc == 2, f"{argv}: exit {rc}, stderr {captured.err!r}"
        assert len(lines) == 1, f"{argv}: not one line: {captured.err!r}"
        assert "Traceback" not in captured.err + captured.out
        key_path, reason = split_config_error(lines[0], path)
        want = EXPECTED_KEY[name]
        assert any(w in key_path for w in want.split("|")), f"{argv}: key path {key_path!r}, want {want!r}"
        for word in EXPECTED_REASON.get(name, ()):
            assert word in reason, f"{argv}: {word!r} not in reason {reason!r}"
    assert driver_opens == []
    assert not out.exists(), "run created its output folder for a config it refused"
    assert list(tmp_path.iterdir()) == []
