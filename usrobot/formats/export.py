"""Export a campaign's calibration for PLUS and 3D Slicer (``usrobot export DIR``).

usrobot's calibration (``calibration.json``): pixel ``(u, v) = (row, col)`` is the point
``((u - u0) Sx, (v - v0) Sy, 0)`` of the probe (image-plane) frame, in m, and ``ee_T_probe`` maps it to the
robot's flange frame. PLUS's Image frame: unit pixels, origin at the centre of the first pixel of the MF image,
+x along the columns (toward the marked side), +y down the rows (deeper), so pixel ``(row, col)`` is
``(x=col, y=row, 0)``. Hence PLUS's ImageToProbe (mm per pixel, "Probe" = the robot flange here) is::

    flange_T_image = 1000 * ee_T_probe @ [[0,  Sx, 0,  -u0 Sx],
                                          [Sy, 0,  0,  -v0 Sy],
                                          [0,  0, -s,   0    ],
                                          [0,  0,  0,   1    ]]

with ``s = (Sx + Sy) / 2``: the third column is the cross product of the first two, scaled by the mean pixel
size, as PLUS's fCal completes its ImageToProbe (the image plane swaps x and y, so z flips to keep a proper
rotation). Slicer gets the same matrix as an ITK transform (:mod:`usrobot.formats.slicer`).
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from usrobot import __version__
from usrobot.formats.plus_xml import CoordinateTransform, device_set_xml
from usrobot.interfaces import ConfigError
from usrobot.spatial import SpatialCalibration

FORMATS = ("plus", "slicer", "all")
PLUS_FILE = "PlusDeviceSet_usrobot_ImageToProbe.xml"
SLICER_FILES = ("ImageToProbe.h5", "ImageToProbe.tfm")
FCAL_DATE = "%m%d%y_%H%M%S"


def probe_record(probe: Any) -> dict[str, Any]:
    """The ``probe`` block of calibration.json: image geometry (u0, v0) and the imaging settings."""
    u0, v0 = probe.center_rc()
    return {
        "image_size_px": {"rows": probe.image_size_px.rows, "cols": probe.image_size_px.cols},
        "image_center_px": {"row": u0, "col": v0},
        "depth_m": probe.depth_m,
        "model": probe.model,
        "preset": probe.preset,
        "notes": probe.notes,
    }


def plus_image_to_probe(calib: SpatialCalibration, center_rc: tuple[float, float]) -> np.ndarray:
    """PLUS's ImageToProbe (4x4, mm per pixel; Probe = the flange) from usrobot's calibration."""
    sx, sy = calib.sx_m_per_px, calib.sy_m_per_px
    u0, v0 = center_rc
    probe_T_image = np.array([
        [0.0, sx, 0.0, -u0 * sx],
        [sy, 0.0, 0.0, -v0 * sy],
        [0.0, 0.0, -(sx + sy) / 2, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ])
    T = calib.ee_T_probe() @ probe_T_image
    T[:3] *= 1000.0
    return T


def pixel_to_flange_m(calib: SpatialCalibration, center_rc: tuple[float, float], rc: np.ndarray) -> np.ndarray:
    """(N, 2) pixels ``(row, col)`` -> (N, 3) points of the flange frame (m), by usrobot's own convention."""
    xy = calib.pixels_to_probe(np.atleast_2d(rc), np.asarray(center_rc))
    p = np.c_[xy, np.zeros(len(xy)), np.ones(len(xy))]
    return (calib.ee_T_probe() @ p.T).T[:, :3]


def _probe_block(directory: Path, calib_json: dict[str, Any]) -> dict[str, Any]:
    """The probe block from calibration.json, else from the campaign's campaign.yaml."""
    from usrobot.config import ProbeConfig, read_yaml

    block = calib_json.get("probe")
    if block is not None:
        return block
    cfg = directory / "campaign.yaml"
    if not cfg.is_file():
        raise ConfigError("probe", "calibration.json has no probe block (image centre) and there is no "
                          "campaign.yaml beside it", str(directory / "calibration.json"))
    data = read_yaml(cfg).get("probe") or {}
    try:
        return probe_record(ProbeConfig.model_validate(data))
    except ValidationError as exc:
        from usrobot.config import validation_to_config_error

        raise validation_to_config_error(exc, str(cfg), "probe") from None


def load_calibration(directory: str | Path) -> dict[str, Any]:
    """What the exports need from a campaign folder: calibration, probe block, accuracy, date, paths."""
    d = Path(directory)
    path = d / "calibration.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError("", "no calibration.json here (run or solve a campaign first)", str(d)) from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError("", f"not a readable calibration.json: {exc}", str(path)) from None
    if not isinstance(data, dict):
        raise ConfigError("", "not a calibration (a JSON object is expected)", str(path))
    fields = {k: data.get(k) for k in ("sx_m_per_px", "sy_m_per_px", "translation_m", "euler_xyz_deg")}
    try:
        calib = SpatialCalibration.model_validate(fields)
    except ValidationError as exc:
        from usrobot.config import validation_to_config_error

        raise validation_to_config_error(exc, str(path)) from None
    probe = _probe_block(d, data)
    try:
        c = probe["image_center_px"]
        center = (float(c["row"]), float(c["col"]))
    except (KeyError, TypeError, ValueError):
        raise ConfigError("probe.image_center_px", "needs {row, col}", str(path)) from None
    if not all(math.isfinite(x) for x in center):
        raise ConfigError("probe.image_center_px", "must be finite", str(path))
    pra = (data.get("accuracy") or {}).get("pra_mean_mm") if isinstance(data.get("accuracy"), dict) else None
    if pra is not None and not (isinstance(pra, (int, float)) and math.isfinite(pra) and pra >= 0):
        raise ConfigError("accuracy.pra_mean_mm", "must be a non-negative number", str(path))
    offset = data.get("time_offset_s", 0.0)  # older campaigns: none recorded, no offset
    if isinstance(offset, bool) or not (isinstance(offset, (int, float)) and math.isfinite(offset)):
        raise ConfigError("time_offset_s", "must be a finite number of seconds", str(path))
    date = dt.datetime.fromtimestamp(path.stat().st_mtime).strftime(FCAL_DATE)
    return {"calibration": calib, "center_rc": center, "probe": probe, "pra_mean_mm": pra, "date": date,
            "path": path, "rms_residual_mm": data.get("rms_residual_mm"), "n_samples": data.get("n_samples"),
            "time_offset_s": float(offset)}


def _imaging_text(probe: dict[str, Any]) -> str:
    parts = []
    if probe.get("model"):
        parts.append(f"probe {probe['model']}")
    if probe.get("depth_m") is not None:
        parts.append(f"depth {probe['depth_m'] * 1000:g} mm")
    if probe.get("preset"):
        parts.append(f"preset {probe['preset']}")
    if probe.get("notes"):
        parts.append(str(probe["notes"]))
    if not parts:
        parts.append("depth, probe model and preset not recorded")
    size = probe.get("image_size_px") or {}
    if size:
        parts.append(f"image {size.get('cols')} x {size.get('rows')} px")
    return ", ".join(parts)


def export_calibration(directory: str | Path, fmt: str = "all", out_dir: str | Path | None = None) -> list[Path]:
    """Write the calibration of campaign folder ``directory`` for PLUS and/or 3D Slicer; returns the files.

    ``fmt``: ``plus`` (a device set with ``<Transform From="Image" To="Probe">``), ``slicer`` (ImageToProbe as
    ITK ``.h5`` and ``.tfm``) or ``all``; files go to ``out_dir`` (default ``directory/export``).
    """
    if fmt not in FORMATS:
        raise ConfigError("--format", f"{fmt!r} is not one of {', '.join(FORMATS)}")
    info = load_calibration(directory)
    out = Path(out_dir) if out_dir is not None else Path(directory) / "export"
    M = plus_image_to_probe(info["calibration"], info["center_rc"])
    imaging = _imaging_text(info["probe"])
    written: list[Path] = []
    if fmt in ("plus", "all"):
        comments = [
            f"Written by usrobot {__version__} from {info['path']}.",
            "ImageToProbe: Probe is the flange (tool flange) frame of the robot holding the probe, not a tracked",
            "marker. Image is PLUS's Image frame: pixels, origin at the centre of the first pixel, x along the",
            "columns (toward the marked side), y down the rows (deeper). Matrix in mm, pixel size folded in.",
            f"Valid for: {imaging}. A calibration is specific to the imaging depth.",
            "Error: mean point reconstruction accuracy of the campaign (mm), when it was measured.",
        ]
        offset = info["time_offset_s"]
        if offset != 0.0:  # as PLUS writes a device's offset: only when it is not 0
            comments += [
                f"VideoDevice: LocalTimeOffsetSec {offset:.6g} s, the ultrasound image source's time offset the",
                "campaign ran with (time of the image content = frame timestamp + offset). Copy the attribute",
                "onto the <Device> of your ultrasound video source; the element here carries no Type.",
            ]
        xml = device_set_xml(
            [CoordinateTransform("Image", "Probe", M, info["pra_mean_mm"], info["date"])],
            name="usrobot calibration: ImageToProbe",
            description=f"Robot flange to ultrasound image calibration ({imaging})",
            comments=comments,
            video_time_offset_s=offset,
        )
        path = out / PLUS_FILE
        try:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(xml, encoding="utf-8")
        except OSError as exc:
            raise ConfigError("", f"cannot write: {exc.strerror or exc}", str(path)) from None
        written.append(path)
    if fmt in ("slicer", "all"):
        from usrobot.formats.slicer import write_transform

        for name in SLICER_FILES:
            write_transform(out / name, M)
            written.append(out / name)
    return written
