"""``campaign.temporal_calibration``: the scanner's offset measured as the campaign's first phase when none is set.

On a world 0.2 s late the offset lands in ``latency.json``, ``temporal.jsonl``, ``calibration.json`` and the PLUS
export; ``resume`` after an interrupt reuses it without a second motion; a refused measurement stops the campaign
before any pose; a set offset (even 0) skips the phase.

The late campaign servos its poses with the ``servo:`` block's law (the paper's, sec. V.B: it converges through a
0.3 s delay) instead of the shipped ``campaign.servo`` fast gains, which a 0.2 s late image breaks into limit
cycles until the servo compensates the delay (issue 27, point 4: not on this branch)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import REPO, apply_edits
from margins import within

import usrobot.campaign.runner as campaign
import usrobot.campaign.temporal as temporal
from usrobot.campaign.state import TEMPORAL
from usrobot.cli import main
from usrobot.config import load_config, read_yaml, with_time_offset
from usrobot.frames import FrameReader
from usrobot.interfaces import ConfigError, Interrupted
from usrobot.latency import FINE_STEP_S, MIN_SWING_PX

LATENCY_S = 0.2
#: PLUS's accuracy target for a temporal calibration (``usrobot latency``'s too)
TARGET_S = 0.002
LATE = {
    "image_source.render.style": "disk",
    "image_source.scanner_latency_s": LATENCY_S,
    "image_source.scanner_latency_jitter_s": 0.005,
    "campaign.generate": {"count": 6, "seed": 3, "max_tilt_deg": 10,
                          "region_px": {"row_min": 200, "row_max": 400, "col_min": 250, "col_max": 520}},
    "campaign.hold_frames": 5,
    "campaign.holdout_poses": 0,
    "campaign.verification": {"enabled": False},
    "campaign.validation": {"enabled": False},
    "campaign.temporal_calibration": {"enabled": True},
}


def _write(tmp_path: Path, edits: dict[str, Any], fast_gains: bool = False) -> Path:
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
    if not fast_gains:
        data["campaign"].pop("servo")  # the poses servo with the servo: block (see the module docstring)
    path = tmp_path / "late.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class _Count:
    """``measure_latency`` counted: each call is one motion of the temporal calibration."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls = 0
        real = temporal.measure_latency

        def counted(*args: Any, **kwargs: Any) -> Any:
            self.calls += 1
            return real(*args, **kwargs)

        monkeypatch.setattr(temporal, "measure_latency", counted)


# -- the config ------------------------------------------------------------------------------------------------------
def test_absent_offset_is_not_set_and_a_written_zero_is(tmp_path: Path) -> None:
    cfg = load_config(REPO / "configs" / "sim.yaml")
    assert not cfg.image_source.time_offset_set and cfg.image_source.time_offset_s == 0.0
    assert cfg.campaign.temporal_calibration.enabled  # the shipped config measures its world's latency
    bare = load_config(_write(tmp_path, {"campaign.temporal_calibration": {}}))
    assert not bare.campaign.temporal_calibration.enabled  # off by default
    zero = load_config(_write(tmp_path, {"image_source.time_offset_s": 0.0}))
    assert zero.image_source.time_offset_set and zero.image_source.time_offset_s == 0.0
    measured = with_time_offset(cfg, -0.2)
    assert measured.image_source.time_offset_set and measured.image_source.time_offset_s == -0.2
    assert not cfg.image_source.time_offset_set  # the original untouched


@pytest.mark.parametrize(("block", "key"), [
    ({"enabled": True, "swing_px": 20}, "swing_px"),
    ({"enabled": True, "periods": 4}, "periods"),
    ({"enabled": True, "period_s": 3.0, "periods": 6}, "temporal_calibration"),
])
def test_the_motion_is_bounded_like_the_command(tmp_path: Path, block: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, {"campaign.temporal_calibration": block}))
    assert "campaign.temporal_calibration" in info.value.key_path and key in info.value.one_line()


def test_a_motion_the_guard_would_cut_is_a_config_error_naming_the_campaign_key(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, {**LATE, "campaign.temporal_calibration": {"enabled": True, "period_s": 1.0},
                                        "safety.max_linear_m_s": 0.01}))
    with pytest.raises(ConfigError) as info:
        temporal.planned_motion(cfg)
    assert info.value.key_path == "campaign.temporal_calibration.period_s"


def test_a_set_offset_skips_the_phase(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An offset in the config (0 too) is used as it is: nothing measured, nothing opened for it."""
    count = _Count(monkeypatch)
    for offset in (-0.2, 0.0):
        cfg = load_config(_write(tmp_path, {**LATE, "image_source.time_offset_s": offset}))
        assert not temporal.wanted(cfg)
        ctx = campaign.CampaignContext.new(cfg, tmp_path, campaign.CampaignState(), False, campaign.NULL_OBSERVER)
        temporal.TemporalStage(ctx).run()  # the devices are not even open: it must not need them
        state = campaign.CampaignState(temporal={"time_offset_s": -0.1})
        assert temporal.resumed_config(cfg, state).image_source.time_offset_s == offset  # the config's wins
    assert count.calls == 0


# -- the campaign ----------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_offset_is_measured_once_and_used_through_an_interrupt_and_resume(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Interrupted as pose 2 starts (after the phase and pose 1), resumed: one motion, one journal line, the offset
    within PLUS's 2 ms of -L and 4x the stated spread (as ``usrobot latency``'s tests) everywhere it is written."""
    count = _Count(monkeypatch)
    real = campaign.Progress.show
    fired: list[str] = []

    def show(self: Any, text: str) -> None:
        if text.startswith("pose 2/") and not fired:  # the first run only
            fired.append(text)
            raise Interrupted("SIGTERM")
        real(self, text)

    monkeypatch.setattr(campaign.Progress, "show", show)
    readers: list[float] = []  # each frame reader's offset, in the order they were made
    init = FrameReader.__init__

    def reader(self: FrameReader, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        readers.append(self.time_offset_s)

    monkeypatch.setattr(FrameReader, "__init__", reader)
    out = tmp_path / "out"
    assert main(["run", str(_write(tmp_path, LATE)), "--out", str(out), "--quiet"]) == 130
    first, readers[:] = list(readers), []
    journal = (out / TEMPORAL).read_text().splitlines()
    assert len(journal) == 1 and count.calls == 1
    assert len((out / "samples.jsonl").read_text().splitlines()) == 1
    capsys.readouterr()
    assert main(["resume", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "from the campaign's temporal calibration (temporal.jsonl), not measured again" in err
    assert count.calls == 1 and (out / TEMPORAL).read_text().splitlines() == journal  # no second motion
    lat = json.loads((out / "latency.json").read_text())
    offset = lat["time_offset_s"]
    assert lat["refused"] is None and lat["n_periods"] >= 5 and lat["video_swing_px"] >= MIN_SWING_PX
    assert json.loads(journal[0])["time_offset_s"] == offset
    # the start check and the motion read at the stamps (no offset yet), every later frame at the measured offset
    k = first.index(offset)
    assert set(first[:k]) == {0.0} and set(first[k:]) == {offset} and set(readers) == {offset}
    err_s = abs(offset + LATENCY_S)
    within("campaign's offset error (s)", err_s, TARGET_S, "PLUS's temporal calibration target")
    within("campaign's offset error / stated spread", err_s, 4 * max(lat["std_s"], FINE_STEP_S / 4),
           "the per-period spread, floored at a quarter of the fine step")
    calib = json.loads((out / "calibration.json").read_text())
    assert calib["time_offset_s"] == offset and calib["trusted"]
    assert len((out / "samples.jsonl").read_text().splitlines()) == 6
    root = ET.parse(next((out / "export").glob("PlusDeviceSet*.xml"))).getroot()
    (video,) = root.findall("DataCollection/Device")
    assert float(video.get("LocalTimeOffsetSec")) == pytest.approx(offset, abs=1e-6)


@pytest.mark.slow
def test_a_refused_measurement_stops_the_campaign_before_any_pose(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """An initial pixel scale 3x too fine: the requested 60 px swing 20 px in the image. Exit 1 (campaign_failed),
    one line naming the campaign's key to raise; no pose servoed, nothing journaled as the offset."""
    count = _Count(monkeypatch)
    cfg = _write(tmp_path, {**LATE, "probe.initial_calibration.sy_m_per_px": 1.27e-4 / 3})
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert count.calls == 1
    assert "temporal calibration refused" in err[-1] and "campaign.temporal_calibration.swing_px" in err[-1], err
    assert "image_source.time_offset_s" in err[-1]
    assert json.loads((out / "latency.json").read_text())["refused"]
    assert not (out / TEMPORAL).exists() or not (out / TEMPORAL).read_text()
    assert (out / "samples.jsonl").read_text() == "" and (out / "failures.jsonl").read_text() == ""
    assert not list((out / "poses").glob("*"))


def test_a_recording_is_told_the_measured_offset(tmp_path: Path) -> None:
    """One offset holds for a whole session: measured mid-run, ``session.json`` says it (the stamps unchanged)."""
    import numpy as np

    from usrobot.interfaces import Frame
    from usrobot.recording import Recorder, read_session
    from usrobot.runtime import Devices

    d = tmp_path / "session"
    with Recorder(d, frame_period_s=0.04, background=False) as rec:
        rec.write(Frame(np.zeros((8, 8), np.uint8), 5.0, 0), np.eye(4))
        dev = Devices(None, None, None, None, offset_listeners=[rec.set_time_offset])  # type: ignore[arg-type]
        dev.set_time_offset(-0.2)
        rec.write(Frame(np.zeros((8, 8), np.uint8), 5.04, 1), np.eye(4))
    s = read_session(d)
    assert dev.time_offset_s == -0.2 and s.time_offset_s == -0.2
    assert [f.timestamp_s for f in s.frames] == [5.0, 5.04]


@pytest.mark.slow
def test_interrupted_during_the_motion_resume_measures_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A signal 2 s into the motion: the arm stopped, nothing journaled, no pose; ``resume`` measures and goes on."""
    calls: list[float] = []
    real = temporal.measure_latency

    def interrupted(dev: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(dev.clock.now())
        if len(calls) > 1:
            return real(dev, *args, **kwargs)
        command, sent = dev.robot.command, []

        def command_then_signal(*a: Any, **k: Any) -> Any:
            sent.append(1)
            if len(sent) == 50:  # 2 s of 25 Hz frames
                raise Interrupted("SIGTERM")
            return command(*a, **k)

        dev.robot.command = command_then_signal
        try:
            return real(dev, *args, **kwargs)
        finally:
            del dev.robot.command

    monkeypatch.setattr(temporal, "measure_latency", interrupted)
    out = tmp_path / "out"
    assert main(["run", str(_write(tmp_path, LATE)), "--out", str(out), "--quiet"]) == 130
    assert len(calls) == 1 and not (out / "latency.json").exists()
    assert not (out / TEMPORAL).exists() and (out / "samples.jsonl").read_text() == ""
    assert main(["resume", str(out), "--quiet"]) == 0
    assert len(calls) == 2 and len((out / TEMPORAL).read_text().splitlines()) == 1
    offset = json.loads((out / "calibration.json").read_text())["time_offset_s"]
    within("resumed campaign's offset error (s)", abs(offset + LATENCY_S), TARGET_S, "PLUS's temporal calibration")


def test_the_result_says_which_offset_paired_the_frames_and_where_it_came_from(tmp_path: Path) -> None:
    """Measured (this campaign's journal, its spread and correlation), the config's, or none set."""
    from usrobot.campaign.results import _offset_line
    from usrobot.campaign.temporal import offset_record

    unset = load_config(REPO / "configs" / "sim.yaml")
    assert offset_record(unset, tmp_path) == {"time_offset_s": 0.0, "source": "not set"}
    assert "not set" in _offset_line(offset_record(unset, tmp_path))
    (tmp_path / TEMPORAL).write_text(json.dumps({"time_offset_s": -0.1499, "std_s": 0.0006, "n_periods": 6,
                                                 "correlation": 0.99996}) + "\n")  # fmt: skip
    measured = offset_record(with_time_offset(unset, -0.1499), tmp_path)
    assert measured["source"] == "measured" and measured["std_s"] == 0.0006
    assert _offset_line(measured) == ("scanner time offset: -0.1499 s, measured by the campaign's temporal "
                                      "calibration (6 periods, std 0.6 ms, correlation 1.0000)")
    given = offset_record(with_time_offset(unset, -0.2), tmp_path)  # not the journal's: the config's own
    assert given == {"time_offset_s": -0.2, "source": "config"}
    assert _offset_line(given) == "scanner time offset: -0.2000 s (image_source.time_offset_s)"
