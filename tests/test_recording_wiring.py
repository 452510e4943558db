"""``recording_dir``: a run records every grabbed frame with the robot pose at grab time; ``files`` replays it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from usrobot import cli
from usrobot.config import load_config, parse_config
from usrobot.interfaces import DriverError, Frame, ImageSourceError
from usrobot.recording import read_session
from usrobot.runtime import open_devices
from usrobot.servo.run import run_servo_command
from usrobot.sim.synthetic import SyntheticImageSource
from usrobot.sim.world import World
from usrobot.stamps import filter_stamps

pytestmark = pytest.mark.slow  # end to end: left out of the quick loop (pytest -m 'not slow')

REPO = Path(__file__).resolve().parents[1]
SIM_YAML = REPO / "configs" / "sim.yaml"
REPLAY_YAML = REPO / "configs" / "replay.yaml"


def _short_sim(folder: Path, recording_dir: str) -> Path:
    """configs/sim.yaml cut to 2 s of servoing, recording into ``recording_dir``, written into ``folder``."""
    data = yaml.safe_load(SIM_YAML.read_text())
    data["servo"]["timeout_s"] = 2.0
    # the extractor on the images alone, as configs/replay.yaml runs it (the stand-in arm's motion does not move
    # recorded frames): then the replay can find the very pixels the recorded run found
    data["servo"]["predict_features"] = False
    data["recording_dir"] = recording_dir
    path = folder / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A short ``usrobot servo`` run with ``recording_dir`` set; what the source delivered, seen from outside."""
    folder = tmp_path_factory.mktemp("rec")
    cfg_path = _short_sim(folder, "session")  # relative: to the config's folder
    grabbed: list[tuple[Frame, np.ndarray]] = []
    real_grab = SyntheticImageSource.grab

    def spy(self: SyntheticImageSource, timeout_s: float = 1.0) -> Frame:
        frame = real_grab(self, timeout_s)
        grabbed.append((frame, self.context.service(World).true_base_T_ee().copy()))
        return frame

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SyntheticImageSource, "grab", spy)
        cfg = load_config(cfg_path)
        result = run_servo_command(cfg, folder / "out", plots=False)
    return {"folder": folder, "cfg_path": cfg_path, "grabbed": grabbed, "result": result}


def test_every_grabbed_frame_is_recorded_with_its_pose(recorded: dict[str, Any]) -> None:
    grabbed = recorded["grabbed"]
    assert recorded["result"].reason == "timeout" and recorded["result"].iterations > 20
    session = read_session(recorded["folder"] / "session")
    assert not session.torn_tail and session.frame_period_s == pytest.approx(0.04)
    assert len(session) == len(grabbed) == len(list((recorded["folder"] / "session").glob("*.png")))
    for k, (rec, (frame, true_T)) in enumerate(zip(session.frames, grabbed, strict=True)):
        assert rec.index == frame.index and rec.timestamp_s == frame.timestamp_s
        assert np.array_equal(session.load_image(k), frame.image)
        # the sim arm (no pose noise) reports its true pose: the one recorded is the pose at grab time
        np.testing.assert_allclose(rec.base_T_ee, true_T, atol=1e-12)
    moved = np.linalg.norm(session.frames[-1].base_T_ee[:3, 3] - session.frames[0].base_T_ee[:3, 3])
    assert moved > 1e-3  # the poses follow the arm, they are not one pose repeated


def test_replay_serves_the_recorded_frames_identically(recorded: dict[str, Any]) -> None:
    data = yaml.safe_load(REPLAY_YAML.read_text())
    data["image_source"]["path"] = str(recorded["folder"] / "session")
    cfg = parse_config(data, str(REPLAY_YAML))
    grabbed = recorded["grabbed"]
    session = read_session(recorded["folder"] / "session")
    assert session.stamp_filter_frames == cfg.image_source.stamp_filter_frames == 50
    raw = np.array([frame.timestamp_s for frame, _ in grabbed])
    run = filter_stamps(raw, session.frame_period_s, session.stamp_filter_frames)  # the stamps the run used
    with open_devices(cfg) as dev:
        assert dev.source.kind == "session"
        t0 = None
        for k, (frame, true_T) in enumerate(grabbed):
            replayed = dev.source.grab(timeout_s=1.0)
            assert replayed.index == k and np.array_equal(replayed.image, frame.image)
            t0 = replayed.timestamp_s - run[0] if t0 is None else t0
            # realtime: at the recorded pace on the run's clock, filtered as the recorded run was
            assert replayed.timestamp_s - t0 == pytest.approx(run[k], abs=1e-9)
            assert dev.clock.now() == pytest.approx(raw[k] + t0, abs=1e-9)
            np.testing.assert_allclose(dev.source.pose_at(replayed.index), true_T, atol=1e-12)
        with pytest.raises(ImageSourceError, match="end of recording"):
            dev.source.grab(timeout_s=1.0)


def _sections(telemetry: np.ndarray) -> np.ndarray:
    """(N, 2, 2) section pixels per frame, in (row, col) order: their P1/P2 labels depend on the servo."""
    p = np.nan_to_num(np.stack([telemetry[c] for c in ("u1", "v1", "u2", "v2")], axis=1), nan=-1.0).reshape(-1, 2, 2)
    swap = (p[:, 0, 0] > p[:, 1, 0]) | ((p[:, 0, 0] == p[:, 1, 0]) & (p[:, 0, 1] > p[:, 1, 1]))
    p[swap] = p[swap][:, ::-1]
    return p


def test_replayed_run_sees_what_the_recorded_run_saw(recorded: dict[str, Any], tmp_path: Path) -> None:
    """``usrobot servo configs/replay.yaml``: the extractor finds the same pixels in every replayed frame."""
    data = yaml.safe_load(REPLAY_YAML.read_text())
    data["image_source"]["path"] = str(recorded["folder"] / "session")
    cfg_file = tmp_path / "replay.yaml"
    cfg_file.write_text(yaml.safe_dump(data))
    assert cli.main(["servo", str(cfg_file), "--out", str(tmp_path / "out"), "--no-plots"]) == 4  # source ended
    original, replay = (
        np.genfromtxt(d / "telemetry.csv", delimiter=",", names=True)
        for d in (recorded["folder"] / "out", tmp_path / "out")
    )
    assert len(replay) == len(original) == len(recorded["grabbed"])
    np.testing.assert_array_equal(replay["n_found"], original["n_found"])
    assert np.isfinite(original["u1"]).sum() > 20
    np.testing.assert_array_equal(_sections(replay), _sections(original))


def test_an_existing_recording_is_refused_before_anything_opens(recorded: dict[str, Any]) -> None:
    cfg = parse_config(yaml.safe_load(recorded["cfg_path"].read_text()), str(recorded["cfg_path"]))
    before = len(read_session(recorded["folder"] / "session"))
    opened: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SyntheticImageSource, "_open", lambda self: opened.append("source"))
        with pytest.raises(DriverError, match="already holds a recording"), open_devices(cfg):
            pass
    assert opened == [] and len(read_session(recorded["folder"] / "session")) == before
