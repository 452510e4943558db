"""usrobot export: a pixel maps to the same millimetre point through calibration.json, the PLUS device-set XML
and the 3D Slicer transform files (each read back independently), for varied calibrations."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot.cli import main
from usrobot.formats.export import SLICER_FILES, export_calibration, pixel_to_flange_m, plus_image_to_probe
from usrobot.formats.plus_xml import read_plus_config
from usrobot.formats.slicer import F_RAS_LPS, read_transform
from usrobot.interfaces import ConfigError
from usrobot.sim.world import SimWorldOptions, World
from usrobot.spatial import PAPER_TRUE, SpatialCalibration


def _calibration(rng: np.random.Generator) -> SpatialCalibration:
    return SpatialCalibration(
        sx_m_per_px=rng.uniform(0.5e-4, 3e-4), sy_m_per_px=rng.uniform(0.5e-4, 3e-4),
        translation_m=tuple(rng.uniform(-0.25, 0.25, 3)), euler_xyz_deg=tuple(rng.uniform(-180, 180, 3)),
    )


def _campaign(tmp_path: Path, calib: SpatialCalibration, center: tuple[float, float], **extra: object) -> Path:
    d = tmp_path / "campaign"
    d.mkdir(exist_ok=True)
    data = {**calib.model_dump(), "ee_T_probe": calib.ee_T_probe().tolist(), "rms_residual_mm": 0.03,
            "probe": {"image_size_px": {"rows": 600, "cols": 800}, "image_center_px": {"row": center[0],
                      "col": center[1]}, "depth_m": 0.045, "model": "L14-5/38", "preset": "Vascular", "notes": None},
            **extra}
    (d / "calibration.json").write_text(json.dumps(data))
    return d


def _tfm_matrix(path: Path) -> np.ndarray:
    """The 4x4 an ITK text transform file holds, parsed by hand (an independent reader)."""
    text = path.read_text()
    assert "AffineTransform_double_3_3" in text
    params = [float(x) for x in re.search(r"^Parameters: (.*)$", text, re.M).group(1).split()]
    center = [float(x) for x in re.search(r"^FixedParameters: (.*)$", text, re.M).group(1).split()]
    A, t, c = np.array(params[:9]).reshape(3, 3), np.array(params[9:]), np.array(center)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = A, t + c - A @ c
    return M


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_a_pixel_maps_to_the_same_point_through_json_plus_and_slicer(tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    calib = _calibration(rng)
    center = (rng.uniform(100, 500), rng.uniform(100, 700))
    d = _campaign(tmp_path, calib, center, accuracy={"pra_mean_mm": 0.42})
    files = export_calibration(d)
    assert [f.name for f in files] == ["PlusDeviceSet_usrobot_ImageToProbe.xml", *SLICER_FILES]
    pixels = np.c_[rng.uniform(0, 600, 20), rng.uniform(0, 800, 20)]  # (row, col)
    via_json = pixel_to_flange_m(calib, center, pixels) * 1000  # mm
    plus_xy = np.c_[pixels[:, 1], pixels[:, 0], np.zeros(20), np.ones(20)]  # PLUS Image: x = col, y = row
    # PLUS XML, read with ElementTree (not with usrobot's reader)
    root = ET.parse(files[0]).getroot()
    t = root.find("CoordinateDefinitions/Transform")
    assert (t.get("From"), t.get("To")) == ("Image", "Probe")
    M_xml = np.array([float(x) for x in t.get("Matrix").split()]).reshape(4, 4)
    assert np.allclose((M_xml @ plus_xy.T).T[:, :3], via_json, atol=1e-6)
    assert float(t.get("Error")) == pytest.approx(0.42) and re.fullmatch(r"\d{6}_\d{6}", t.get("Date"))
    # Slicer: the file holds F M^-1 F (LPS, resampling direction); undo it and map the pixels
    for f in files[1:]:
        M_file = _tfm_matrix(f) if f.suffix == ".tfm" else None
        if M_file is not None:
            M_slicer = F_RAS_LPS @ np.linalg.inv(M_file) @ F_RAS_LPS
            assert np.allclose((M_slicer @ plus_xy.T).T[:, :3], via_json, atol=1e-6)
        assert np.allclose((read_transform(f) @ plus_xy.T).T[:, :3], via_json, atol=1e-6)  # SimpleITK read-back
    # PLUS's conventions for ImageToProbe: proper rotation, z = x cross y scaled by the mean pixel size (mm)
    R = M_xml[:3, :3]
    sx_mm, sy_mm = np.linalg.norm(R[:, 1]), np.linalg.norm(R[:, 0])
    assert sx_mm == pytest.approx(calib.sx_m_per_px * 1000) and sy_mm == pytest.approx(calib.sy_m_per_px * 1000)
    z = np.cross(R[:, 0], R[:, 1])
    assert np.allclose(R[:, 2], z / np.linalg.norm(z) * (sx_mm + sy_mm) / 2)
    assert np.linalg.det(R) > 0
    cfg = read_plus_config(files[0])  # and PLUS's reader of usrobot reads it back
    assert np.allclose(cfg.transform("Image", "Probe").matrix, M_xml)


def test_plus_image_frame_matches_the_simulated_world(tmp_path: Path) -> None:
    """Where the world's string cuts the image plane: its pixel, through PLUS's ImageToProbe and the flange
    pose, lands on the string (mm, robot base)."""
    rng = np.random.default_rng(7)
    world = World(SimWorldOptions(), image_size_rc=(576, 768), image_center_rc=(300.0, 370.0))
    M = plus_image_to_probe(PAPER_TRUE, (300.0, 370.0))
    for _ in range(5):
        T = SimWorldOptions().start_pose.matrix() @ geo.make_T(geo.euler_xyz_to_matrix(rng.uniform(-0.2, 0.2, 3)),
                                                             rng.uniform(-0.005, 0.005, 3))
        world.set_true_pose(T)
        px = world.line_pixels()  # (row, col) of each wire
        truth = geo.transform_points(T @ PAPER_TRUE.ee_T_probe(), world.line_intersections_probe())
        base_T_ee_mm = T.copy()
        base_T_ee_mm[:3, 3] *= 1000
        got = (base_T_ee_mm @ M @ np.c_[px[:, 1], px[:, 0], np.zeros(len(px)), np.ones(len(px))].T).T[:, :3]
        assert np.allclose(got, truth * 1000, atol=1e-6)


def test_export_formats_fallbacks_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(9)
    calib = _calibration(rng)
    d = _campaign(tmp_path, calib, (288.0, 384.0))
    assert main(["export", str(d), "--format", "plus", "--out", str(tmp_path / "x")]) == 0
    out = capsys.readouterr().out
    assert out.count("wrote") == 1 and (tmp_path / "x" / "PlusDeviceSet_usrobot_ImageToProbe.xml").is_file()
    xml = (tmp_path / "x" / "PlusDeviceSet_usrobot_ImageToProbe.xml").read_text()
    assert "Error=" not in xml  # no PRA in this calibration.json
    assert "probe L14-5/38, depth 45 mm, preset Vascular" in xml and "flange" in xml
    assert main(["export", str(d), "--format", "slicer"]) == 0
    assert sorted(p.name for p in (d / "export").iterdir()) == sorted(SLICER_FILES)
    # an older calibration.json without the probe block: the image centre comes from campaign.yaml
    data = json.loads((d / "calibration.json").read_text())
    del data["probe"]
    (d / "calibration.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="no probe block"):
        export_calibration(d)
    (d / "campaign.yaml").write_text("probe:\n  image_size_px: {rows: 500, cols: 700}\n  depth_m: 0.07\n")
    files = export_calibration(d, "plus")
    M = read_plus_config(files[0]).transform("Image", "Probe").matrix
    assert np.allclose(M, plus_image_to_probe(calib, (250.0, 350.0)))
    assert "depth 70 mm" in files[0].read_text()
    assert main(["export", str(tmp_path / "nothing")]) == 2
    assert "no calibration.json" in capsys.readouterr().err
    (d / "calibration.json").write_text(json.dumps({**data, "sx_m_per_px": -1}))
    assert main(["export", str(d)]) == 2
    assert "sx_m_per_px" in capsys.readouterr().err
