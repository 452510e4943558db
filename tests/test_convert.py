"""usrobot convert (recorded session -> PLUS sequence) and the chain session -> sequence -> volume -> string
straightness on the simulated world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot.cli import main
from usrobot.formats.convert import convert_session
from usrobot.formats.export import plus_image_to_probe
from usrobot.formats.plus_xml import CoordinateTransform
from usrobot.formats.sequence import open_sequence
from usrobot.interfaces import ConfigError, Frame
from usrobot.reconstruction.options import ReconstructionOptions
from usrobot.reconstruction.reconstruct import reconstruct_sequence
from usrobot.reconstruction.straightness import string_straightness
from usrobot.recording import Recorder
from usrobot.sim.render import Renderer, RenderParams
from usrobot.sim.world import PhantomModel, SimWorldOptions, StringModel, World
from usrobot.spatial import PAPER_ROUGH, PAPER_TRUE

CENTER = (288.0, 384.0)
SWEEP_SHAPE, SWEEP_CENTER = (240, 320), (120.0, 160.0)


def _session(tmp_path: Path, n: int = 6, with_gap: bool = True) -> tuple[Path, list[np.ndarray | None]]:
    rng = np.random.default_rng(3)
    d = tmp_path / "rec"
    poses: list[np.ndarray | None] = []
    with Recorder(d, frame_period_s=0.04, background=False) as rec:
        for k in range(n):
            T = geo.make_T(geo.euler_xyz_to_matrix(rng.uniform(-0.3, 0.3, 3)), rng.uniform(-0.5, 0.5, 3))
            T = None if with_gap and k == 2 else T
            poses.append(T)
            rec.write(Frame(rng.integers(0, 256, (24, 32), dtype=np.uint8), 5.0 + 0.04 * k, 10 + k), T)
    return d, poses


def test_session_converts_to_a_plus_sequence(tmp_path: Path) -> None:
    d, poses = _session(tmp_path)
    out = tmp_path / "rec.igs.mha"
    M = plus_image_to_probe(PAPER_TRUE, CENTER)
    res = convert_session(d, out, image_to_probe_mm=M)
    assert res["frames"] == 6 and res["without_pose"] == 1
    seq = open_sequence(out)
    from usrobot.recording import read_session

    session = read_session(d)
    for k, image in seq.frames():
        assert np.array_equal(image, session.load_image(k))
        assert seq.timestamp(k) == pytest.approx(5.0 + 0.04 * k, abs=1e-6)
        assert seq.frame_fields[k]["FrameNumber"] == str(10 + k)
        T, ok = seq.transform(k, "ProbeToReference")
        TI, oki = seq.transform(k, "ImageToReference")
        if poses[k] is None:
            assert not ok and not oki
        else:
            expect = poses[k].copy()
            expect[:3, 3] *= 1000  # mm in PLUS files
            assert ok and oki and np.allclose(T, expect, atol=1e-6)
            assert np.allclose(TI, expect @ M, atol=1e-6)


def test_convert_command_and_its_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = _session(tmp_path, with_gap=False)
    assert main(["convert", str(d), "--out", str(tmp_path / "a.igs.mhd"), "--no-compression", "--quiet"]) == 0
    assert "6 frames 32 x 24 px with ProbeToReference" in capsys.readouterr().out
    assert (tmp_path / "a.igs.raw").is_file() and not open_sequence(tmp_path / "a.igs.mhd").compressed
    assert main(["convert", str(tmp_path), "--out", str(tmp_path / "b.igs.mha")]) == 2
    assert "not a recorded session" in capsys.readouterr().err
    assert main(["convert", str(d), "--out", str(tmp_path / "b.avi")]) == 2
    assert main(["convert", str(d), "--out", str(tmp_path / "b.igs.mha"), "--calibration", str(tmp_path)]) == 2
    assert "no calibration.json" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="no frame"):
        Recorder(tmp_path / "empty").close()
        convert_session(tmp_path / "empty", tmp_path / "e.igs.mha")


def _sweep_session(tmp_path: Path, seed: int) -> tuple[Path, World, np.ndarray, np.ndarray]:
    """A robot sweep over a straight string (paper sec. V.C style: forward, lateral and tilt oscillation),
    recorded as a session; returns the session, the world, the string's point and direction (base, mm)."""
    rng = np.random.default_rng(seed)
    base_T_ee0 = SimWorldOptions().start_pose.matrix()
    base_T_probe0 = base_T_ee0 @ PAPER_TRUE.ee_T_probe()
    p_probe = np.array([rng.uniform(0.004, 0.012), rng.uniform(-0.01, 0.01), 0.0])
    d_probe = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0])
    point = geo.transform_points(base_T_probe0, p_probe)
    direction = base_T_probe0[:3, :3] @ (d_probe / np.linalg.norm(d_probe))
    cfg = SimWorldOptions(phantom=PhantomModel(strings=[StringModel(point_m=tuple(point), direction=tuple(direction))]))
    world = World(cfg, image_size_rc=SWEEP_SHAPE, image_center_rc=SWEEP_CENTER)
    renderer = Renderer(SWEEP_SHAPE, RenderParams(radius_px=4, seed=seed))
    d = tmp_path / f"sweep{seed}"
    n = 50
    with Recorder(d, frame_period_s=0.04, background=False) as rec:
        for k in range(n):
            s = k / (n - 1)
            tilt = np.deg2rad(4.0) * np.sin(2 * np.pi * s)
            lateral = 0.002 * np.sin(4 * np.pi * s)
            ee_move = geo.make_T(geo.euler_xyz_to_matrix([tilt, 0.0, 0.0]), [0.0, lateral, 0.0])
            T = base_T_ee0 @ ee_move
            T[:3, 3] += base_T_probe0[:3, 2] * (0.015 * s)  # forward along the probe's normal
            world.set_true_pose(T)
            px = world.line_pixels()[-1:]  # the string only
            rec.write(Frame(renderer.render(px, frame=k), 0.04 * k, k), T)
    return d, world, point * 1000, direction


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 22])
def test_sim_sweep_of_the_validation_string_reconstructs_a_straight_string(tmp_path: Path, seed: int) -> None:
    d, _, point_mm, direction = _sweep_session(tmp_path, seed)
    seq_path = tmp_path / "sweep.igs.mha"
    convert_session(d, seq_path, compress=False)  # ProbeToReference only: ImageToProbe comes from each calibration
    results = {}
    for name, calib in (("true", PAPER_TRUE), ("rough", PAPER_ROUGH)):
        static = [CoordinateTransform("Image", "Probe", plus_image_to_probe(calib, SWEEP_CENTER))]
        # frames 0.3 mm apart, voxels of 0.25 mm: LINEAR fills the gaps nearest-neighbour leaves
        opts = ReconstructionOptions(OutputSpacing=(0.25, 0.25, 0.25), Interpolation="LINEAR")
        vol = reconstruct_sequence(open_sequence(seq_path), opts, static)
        assert vol.frames_pasted == 50
        results[name] = string_straightness(vol)
    true = results["true"]
    assert true["rms_mm"] < 0.08, true["rms_mm"]  # seeds 21-23: 0.03-0.04 mm
    # the fitted line is the world's string, in the robot base frame (mm)
    c, dvec = np.array(true["point_mm"]), np.array(true["direction"])
    angle = np.degrees(np.arccos(min(1.0, abs(float(dvec @ direction)))))
    off = (c - point_mm) - ((c - point_mm) @ direction) * direction
    assert angle < 1.0 and np.linalg.norm(off) < 0.2, (angle, off)
    assert true["length_mm"] > 12
    assert results["rough"]["rms_mm"] > 5 * true["rms_mm"], results["rough"]["rms_mm"]  # 0.75-0.8 mm


@pytest.mark.slow
def test_convert_and_reconstruct_commands_with_a_calibration(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import json

    d, _, _, _ = _sweep_session(tmp_path, 23)
    camp = tmp_path / "campaign"
    camp.mkdir()
    (camp / "calibration.json").write_text(json.dumps({**PAPER_TRUE.model_dump(), "probe": {
        "image_size_px": {"rows": SWEEP_SHAPE[0], "cols": SWEEP_SHAPE[1]},
        "image_center_px": {"row": SWEEP_CENTER[0], "col": SWEEP_CENTER[1]}}}))
    seq = tmp_path / "sweep.igs.mha"
    assert main(["convert", str(d), "--out", str(seq), "--calibration", str(camp / "calibration.json"),
                 "--quiet"]) == 0
    assert "with ProbeToReference and ImageToReference" in capsys.readouterr().out
    bare = tmp_path / "bare.igs.mha"  # ProbeToReference only: ImageToProbe composed from --calibration
    assert main(["convert", str(d), "--out", str(bare), "--quiet"]) == 0
    rms = []
    for path, how in ((seq, []), (bare, ["--calibration", str(camp)])):
        assert main(["reconstruct", str(path), "--out", str(tmp_path / "v.nrrd"), "--spacing-mm", "0.3",
                     "--straightness", "--quiet", *how]) == 0
        line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("straightness: "))
        rms.append(json.loads(line.removeprefix("straightness: "))["rms_mm"])
    assert rms[0] == pytest.approx(rms[1], rel=0.02) and rms[0] < 0.1, rms
    assert main(["reconstruct", str(bare), "--out", str(tmp_path / "w.nrrd"), "--spacing-mm", "0.3"]) == 2
    assert "ImageToReference" in capsys.readouterr().err  # no calibration: no ImageToProbe
