"""Late frames in the simulated world and ``usrobot latency``: a frame at latency L shows the pose at its stamp - L,
jittered frames stay in order, the offset estimate recovers drawn latencies within its stated spread and 2 ms,
motions that cannot do are refused before anything moves, a fault stops the arm, the CLI's errors are one line."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import REPO, apply_edits
from margins import within

from usrobot import geometry as geo
from usrobot.cli import build_parser, main
from usrobot.config import load_config, read_yaml
from usrobot.interfaces import ConfigError, DriverContext
from usrobot.latency import FINE_STEP_S, MIN_SWING_PX, estimate_offset, plan_motion
from usrobot.sim.clock import SimClock
from usrobot.sim.render import RenderParams
from usrobot.sim.robot import SimRobot, SimRobotOptions
from usrobot.sim.synthetic import SyntheticImageSource, SyntheticOptions
from usrobot.sim.world import SimWorldOptions, World
from usrobot.vision.extract import extract_points

PERIOD = 0.04
#: PLUS's accuracy target for a temporal calibration, the command's too
TARGET_S = 0.002


def _devices(latency_s: float, jitter_s: float = 0.0, seed: int = 3) -> tuple[DriverContext, SimRobot,
                                                                             SyntheticImageSource, World]:
    ctx = DriverContext(clock=SimClock())
    world = World(SimWorldOptions())
    ctx.provide(world)
    robot = SimRobot(SimRobotOptions(latency_s=0.0), ctx)
    src = SyntheticImageSource(SyntheticOptions(scanner_latency_s=latency_s, scanner_latency_jitter_s=jitter_s,
                                                render=RenderParams(style="disk", seed=seed)), ctx)
    return ctx, robot, src, world


def test_a_late_frame_shows_the_pose_at_its_stamp_minus_the_latency() -> None:
    """L = 3 frame periods: frame k's sections are where the pose read at frame k - 3 puts them, not frame k's."""
    _ctx, robot, src, world = _devices(3 * PERIOD)
    read: dict[int, np.ndarray] = {}
    shifts = []
    with robot, src:
        for k in range(40):
            frame = src.grab()
            read[frame.index] = robot.pose().copy()  # exact pose (no noise) at the frame's stamp
            robot.send_velocity(np.array([0.0, 0.01 * math.cos(0.3 * k), 0.0, 0.0, 0.0, 0.05]), "ee")
            past = read.get(frame.index - 3)
            if past is None:
                continue
            seen = extract_points(frame.image).points_px
            shown = world.line_pixels(past @ world.ee_T_probe)[:2]
            now = world.line_pixels(read[frame.index] @ world.ee_T_probe)[:2]
            order = np.argsort(seen[:, 1]), np.argsort(shown[:, 1])
            assert np.abs(seen[order[0]] - shown[order[1]]).max() < 1.0
            shifts.append(np.abs(np.sort(now[:, 1]) - np.sort(shown[:, 1])).max())
            stamp, content = src.content_log[-1]
            assert stamp == pytest.approx(frame.timestamp_s) and content == pytest.approx(stamp - 3 * PERIOD)
    assert max(shifts) > 5.0  # the motion made the late frame visibly different from the present


def test_the_interpolated_true_pose_between_steps() -> None:
    """Between two kept poses: translation linear, rotation on the geodesic (slerp)."""
    world = World(SimWorldOptions())
    world.keep_trajectory(1.0)
    a = np.eye(4)
    b = geo.make_T(geo.rotation_from_theta_u(np.array([0.0, 0.0, 0.2])), np.array([0.01, 0.0, 0.0]))
    world.record_pose(0.0, a)
    world.record_pose(1.0, b)
    world.set_true_pose(b)
    T = world.true_base_T_ee_at(0.25)
    assert np.allclose(T[:3, 3], [0.0025, 0.0, 0.0])
    assert np.allclose(geo.theta_u(T[:3, :3]), [0.0, 0.0, 0.05])
    assert np.array_equal(world.true_base_T_ee_at(-1.0), a) and np.array_equal(world.true_base_T_ee_at(2.0), b)


def test_jittered_frames_stay_in_order_and_are_reproducible() -> None:
    """Jitter larger than half a frame period: the content on the scanner's regular clock, the stamps (arrivals)
    jittered but in order and never before the content; the same seed, the same draws."""
    logs = []
    for _ in range(2):
        _ctx, robot, src, _world = _devices(0.05, 0.03)
        with robot, src:
            for _k in range(60):
                src.grab()
        logs.append(np.array(src.content_log))
    stamps, content = logs[0][:, 0], logs[0][:, 1]
    np.testing.assert_allclose(np.diff(content), PERIOD, atol=1e-9)
    assert np.all(np.diff(stamps) > 0)
    lat = stamps - content
    assert lat.min() >= 0.0 and lat.max() <= 0.08 + 1e-9 and lat.std() > 0.005
    np.testing.assert_array_equal(logs[0], logs[1])


def test_latency_zero_keeps_no_trajectory() -> None:
    """The default (latency 0) renders the present as before: nothing kept, nothing drawn."""
    _ctx, robot, src, world = _devices(0.0)
    with robot, src:
        src.grab()
    assert not world.keeps_trajectory and len(src.content_log) == 0


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_estimate_finds_a_known_shift_and_its_sign(sign: float) -> None:
    """A sinusoid seen 0.217 s late through a noisy, inverted or not, image: the offset within a fine step."""
    rng = np.random.default_rng(5)
    t_robot = np.arange(0.0, 14.4, PERIOD) + 0.003
    robot = 0.006 * np.sin(2 * math.pi * t_robot / 2.4)
    t_video = t_robot - 0.001
    video = 300 + sign * 0.006 * np.sin(2 * math.pi * (t_video - 0.217) / 2.4) / 1.27e-4 + rng.normal(0, 0.3,
                                                                                                       len(t_video))
    est = estimate_offset(t_video, video, t_robot, robot, PERIOD, 2.4)
    assert abs(est.offset_s + 0.217) < FINE_STEP_S
    assert est.sign == sign and abs(est.correlation) > 0.99 and len(est.per_period_s) == 6


def _config(tmp_path: Path, **edits: Any) -> Path:
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
    path = tmp_path / "lat.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _no_devices(cfg: Any) -> Any:
    raise AssertionError("the devices were opened: the refusal came too late")


def test_a_too_small_swing_is_refused_before_anything_moves(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _config(tmp_path)
    rc = main(["latency", str(cfg), "--out", str(tmp_path / "o"), "--swing-px", str(MIN_SWING_PX / 3)],
              devices=_no_devices)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--swing-px" in err and "at least" in err


@pytest.mark.parametrize(("args", "edits", "key"), [
    (["--periods", "3"], {}, "--periods"),
    (["--period-s", "5"], {}, "--periods"),  # 6 x 5 s is over 15 s
    (["--period-s", "0.8", "--periods", "6"], {}, "--period-s"),
    ([], {"safety.max_workspace_radius_m": 0.005}, "max_workspace_radius_m"),
    ([], {"safety.max_linear_m_s": 0.005}, "max_linear_m_s"),
])
def test_motions_that_cannot_do_are_refused_up_front(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     args: list[str], edits: dict, key: str) -> None:
    cfg = _config(tmp_path, **edits)
    rc = main(["latency", str(cfg), "--out", str(tmp_path / "o"), *args], devices=_no_devices)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and key in err and "Traceback" not in err


def test_a_missing_config_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["latency", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1


def test_the_command_is_in_the_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    assert "latency" in out and "time offset" in out


def test_the_amplitude_comes_from_the_initial_pixel_scale(tmp_path: Path) -> None:
    cfg = load_config(str(_config(tmp_path)))
    m = plan_motion(cfg, swing_px=40.0)
    assert m.amplitude_m == pytest.approx(20.0 * cfg.probe.initial_calibration.sy_m_per_px)
    assert 5 <= m.periods and m.duration_s <= 15.0
    with pytest.raises(ConfigError):
        plan_motion(cfg, swing_px=10.0)


# -- the whole command, seconds of simulated motion ---------------------------------------------------------------
#: drawn (latency, jitter, seed): L in U(0.03, 0.4) s, jitter in U(0, 0.01) s, from a fixed generator
_RNG = np.random.default_rng(2024)
DRAWN = [(round(float(_RNG.uniform(0.03, 0.4)), 4), round(float(_RNG.uniform(0.0, 0.01)), 4), int(s))
         for s in _RNG.integers(1, 100, 3)]


@pytest.mark.slow
@pytest.mark.parametrize(("latency_s", "jitter_s", "seed"), DRAWN)
def test_drawn_latencies_are_recovered(tmp_path: Path, latency_s: float, jitter_s: float, seed: int) -> None:
    """|offset + L| within 4x the stated spread of one period's estimate (the mean of n periods is sqrt(n) times
    better: 4x is ~10 sigma of the mean) and within PLUS's 2 ms; the motion within 15 s, 5 periods or more."""
    cfg = _config(tmp_path, **{"image_source.scanner_latency_s": latency_s,
                               "image_source.scanner_latency_jitter_s": jitter_s,
                               "image_source.render.seed": seed})
    rc = main(["latency", str(cfg), "--out", str(tmp_path / "o")])
    assert rc == 0
    r = json.loads((tmp_path / "o" / "latency.json").read_text())
    err = abs(r["time_offset_s"] + latency_s)
    within("latency offset error / stated spread", err, 4 * max(r["std_s"], FINE_STEP_S / 4),
           "the per-period spread, floored at a quarter of the fine step")
    within("latency offset error (s)", err, TARGET_S, "PLUS's temporal calibration target")
    assert r["n_periods"] >= 5 and r["motion_s"] <= 15.0 and r["video_swing_px"] >= MIN_SWING_PX
    assert r["time_offset_s"] < 0 and r["sign"] == -1  # late scanner; the column falls as the probe moves +y
    assert (tmp_path / "o" / "latency.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_measured_swing_too_small_is_refused_and_the_probe_stayed_in_the_envelope(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An initial guess of the pixel scale 3x too fine: the requested 60 px are 20 px in the image. Refused, exit 1,
    in one line naming what to change; the guard raised nothing (the envelope held) and the arm was stopped."""
    cfg = _config(tmp_path, **{"image_source.scanner_latency_s": 0.1,
                               "probe.initial_calibration.sy_m_per_px": 1.27e-4 / 3})
    rc = main(["latency", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "--swing-px" in err
    r = json.loads((tmp_path / "o" / "latency.json").read_text())
    assert r["video_swing_px"] < MIN_SWING_PX and r["refused"]


@pytest.mark.slow
def test_a_fault_mid_motion_stops_the_arm(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _config(tmp_path, **{"robot.faults": [{"kind": "protective_stop", "at_s": 3.0}]})
    rc = main(["latency", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 3 and "robot stopped" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o" / "latency.json").exists()


def test_a_swing_that_would_leave_the_image_is_lowered_for_the_campaign_or_refused() -> None:
    """Sections near the image's side (columns 607-696 of 768, a worlds-benchmark lab's start): the command refuses
    a 60 px swing in one line; the campaign's phase lowers it to the largest that stays in view (52 px, the
    amplitude in proportion) while that is still ``MIN_SWING_PX``; closer to the side, it swings to the far side
    only; with no room either way it refuses."""
    from types import SimpleNamespace

    from usrobot.latency import EDGE_MARGIN_PX, _check_view

    cfg = load_config(REPO / "configs" / "sim.yaml")
    motion = plan_motion(cfg, 60.0, 2.4, 6)
    near_side = SimpleNamespace(points_px=np.array([[300.0, 607.0], [310.0, 696.0]]))
    with pytest.raises(ConfigError, match="a swing of 60 px would take the sections"):
        _check_view(cfg, near_side, motion)
    fitted = _check_view(cfg, near_side, motion, fit=True)
    room = 768 - EDGE_MARGIN_PX - 696
    assert fitted.swing_px == room == 52 and fitted.amplitude_m == pytest.approx(motion.amplitude_m * room / 60)
    assert fitted.period_s == motion.period_s and fitted.periods == motion.periods
    centred = SimpleNamespace(points_px=np.array([[300.0, 350.0], [310.0, 420.0]]))
    assert _check_view(cfg, centred, motion, fit=True) is motion  # room enough: unchanged
    at_edge = SimpleNamespace(points_px=np.array([[300.0, 650.0], [310.0, 730.0]]))  # 18 px of room
    assert 768 - EDGE_MARGIN_PX - 730 < MIN_SWING_PX
    one_sided = _check_view(cfg, at_edge, motion, fit=True)  # the whole swing toward the far side instead
    assert one_sided.side == 1.0 and one_sided.swing_px == 60 and one_sided.amplitude_m == motion.amplitude_m
    w = 2 * math.pi / motion.period_s
    ts = np.linspace(0.0, motion.duration_s, 2001)
    y = np.cumsum([one_sided.twist_probe(t)[1] for t in ts]) * (ts[1] - ts[0])  # the probe's y: 0 .. 2A, never < 0
    assert y.min() > -1e-6 and y.max() == pytest.approx(2 * motion.amplitude_m, rel=2e-3)
    assert one_sided.twist_probe(0.25 / w)[1] > 0  # +y: the sections to lower columns, away from the right side
    assert "0 to +" in one_sided.trajectory().description
    left_edge = SimpleNamespace(points_px=np.array([[300.0, 40.0], [310.0, 120.0]]))
    assert _check_view(cfg, left_edge, motion, fit=True).side == -1.0
    spanning = SimpleNamespace(points_px=np.array([[300.0, 25.0], [310.0, 745.0]]))  # no room either way
    with pytest.raises(ConfigError, match="out of the image"):
        _check_view(cfg, spanning, motion, fit=True)
    with pytest.raises(ConfigError, match="out of the image"):
        _check_view(cfg, at_edge, motion)  # the command itself refuses: its --swing-px is what was asked


@pytest.mark.slow  # 14.4 s of motion on the simulated world
def test_a_start_frame_without_both_sections_is_not_yet_a_refusal(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The first frames blank (0.1 s: 2-3 frames): the motion starts from the next one that shows both sections
    (``START_TRIES``) and measures; blank for longer than that, it is refused before anything moves."""
    from usrobot.latency import START_TRIES

    short = _config(tmp_path, **{"image_source.faults": [{"kind": "blank_frames", "at_s": 0.0, "duration_s": 0.1}]})
    assert main(["latency", str(short), "--out", str(tmp_path / "short")]) == 0
    assert json.loads((tmp_path / "short" / "latency.json").read_text())["refused"] is None
    capsys.readouterr()
    long = _config(tmp_path, **{"image_source.faults": [
        {"kind": "blank_frames", "at_s": 0.0, "duration_s": (START_TRIES + 2) * 0.04}]})
    rc = main(["latency", str(long), "--out", str(tmp_path / "long")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "not both in view at the start" in err and len(err.splitlines()) == 1
