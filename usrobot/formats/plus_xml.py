"""PLUS device-set configuration files (XML): ``<CoordinateDefinitions>`` and ``<VolumeReconstruction>``.

Read: the static transforms (``<Transform From= To= Matrix= Error= Date=/>``, mm) and the reconstruction
options, from PLUS's XML or the same structure in YAML (see :mod:`usrobot.reconstruction.options`).
Write: a device set holding usrobot's calibration as PLUS's ``ImageToProbe`` (see :mod:`usrobot.formats.export`).
"""

from __future__ import annotations

import typing
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from usrobot.interfaces import ConfigError
from usrobot.reconstruction.options import ReconstructionOptions

MAX_XML_BYTES = 4 << 20
#: the Id PLUS's shipped device sets and fCal give the ultrasound video device
VIDEO_DEVICE_ID = "VideoDevice"
#: PLUS attributes usrobot reads but does not implement: allowed only with the value that changes nothing.
_NEUTRAL = {
    "EnableFanAnglesAutoDetect": ("FALSE", "OFF", "0"),
    "RecomputeOutputSpacing": ("FALSE", "OFF", "0"),
    "ImportanceMaskFilename": ("",),
    "FanAnglesAutoDetectBrightnessThreshold": None,  # used only with auto-detection
    "FanAnglesAutoDetectFilterRadiusPixel": None,
}
_DEPRECATED = {"FanAngles": "FanAnglesDeg", "FanOrigin": "FanOriginPixel", "FanDepth": "FanRadiusStopPixel"}


@dataclass(frozen=True)
class CoordinateTransform:
    """One ``<Transform>`` of ``<CoordinateDefinitions>``: ``To_T_From`` (4x4, mm)."""

    from_frame: str
    to_frame: str
    matrix: np.ndarray
    error: float | None = None
    date: str | None = None


@dataclass(frozen=True)
class PlusConfig:
    """What usrobot uses of a PLUS device set."""

    path: str
    transforms: list[CoordinateTransform] = field(default_factory=list)
    reconstruction: ReconstructionOptions | None = None

    def transform(self, from_frame: str, to_frame: str) -> CoordinateTransform | None:
        for t in self.transforms:
            if t.from_frame.lower() == from_frame.lower() and t.to_frame.lower() == to_frame.lower():
                return t
        return None


def _tuple_fields(model: type) -> set[str]:
    """Aliases of the model's fields that hold vectors (written space-separated in PLUS XML)."""
    out = set()
    for name, f in model.model_fields.items():
        ann = f.annotation
        args = typing.get_args(ann) if typing.get_origin(ann) is typing.Union else (ann,)
        if any(typing.get_origin(a) is tuple for a in args):
            out.add(f.alias or name)
    return out


def _matrix(value: Any, where: str, file: str) -> np.ndarray:
    nums = value.split() if isinstance(value, str) else list(np.asarray(value, dtype=object).ravel())
    try:
        M = np.array([float(x) for x in nums], dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(where, "Matrix must be 16 numbers", file) from None
    if M.size != 16 or not np.all(np.isfinite(M)):
        raise ConfigError(where, f"Matrix must be 16 finite numbers (row-major 4x4), got {M.size}", file)
    M = M.reshape(4, 4)
    if not np.allclose(M[3], [0, 0, 0, 1]):
        raise ConfigError(where, "Matrix: the last row must be 0 0 0 1", file)
    return M


def _transforms(
    items: list[dict[str, Any]], file: str, where: str = "CoordinateDefinitions"
) -> list[CoordinateTransform]:
    out = []
    for i, t in enumerate(items):
        w = f"{where}.Transform[{i}]"
        if not isinstance(t, dict):
            raise ConfigError(w, "must be a mapping with From, To, Matrix", file)
        if not t.get("From") or not t.get("To") or "Matrix" not in t:
            raise ConfigError(w, "From, To and Matrix are required", file)
        err = t.get("Error")
        try:
            err = None if err in (None, "") else float(err)
        except (TypeError, ValueError):
            raise ConfigError(f"{w}.Error", "must be a number", file) from None
        out.append(CoordinateTransform(str(t["From"]), str(t["To"]), _matrix(t["Matrix"], f"{w}.Matrix", file), err,
                                       None if t.get("Date") is None else str(t["Date"])))
    return out


def reconstruction_options(
    attrs: dict[str, Any], file: str, where: str = "VolumeReconstruction"
) -> ReconstructionOptions:
    """Validate ``<VolumeReconstruction>`` attributes (strings from XML or values from YAML)."""
    attrs = dict(attrs)
    for old, new in _DEPRECATED.items():
        if old in attrs:
            attrs.setdefault(new, attrs.pop(old))
    for key, neutral in _NEUTRAL.items():
        if key in attrs:
            value = attrs.pop(key)
            if neutral is not None and str(value).strip().upper() not in neutral:
                raise ConfigError(f"{where}.{key}", f"{value!r} is not supported by usrobot (PLUS-only feature)", file)
    vectors = _tuple_fields(ReconstructionOptions)
    data: dict[str, Any] = {}
    for k, v in attrs.items():
        data[k] = v.split() if k in vectors and isinstance(v, str) else v
    if isinstance(data.get("HoleFilling"), dict):
        data["HoleFilling"] = [data["HoleFilling"]]
    try:
        return ReconstructionOptions.model_validate(data)
    except ValidationError as exc:
        from usrobot.config import validation_to_config_error

        raise validation_to_config_error(exc, file, where) from None


def _read_xml(path: Path) -> PlusConfig:
    file = str(path)
    try:
        size = path.stat().st_size
        if size > MAX_XML_BYTES:
            raise ConfigError("", f"file too large ({size} bytes)", file)
        root = ET.fromstring(path.read_bytes())
    except OSError as exc:
        raise ConfigError("", f"cannot read file: {exc.strerror or exc}", file) from None
    except ET.ParseError as exc:
        raise ConfigError(f"line {exc.position[0]}", f"XML syntax error: {exc}", file) from None
    if root.tag != "PlusConfiguration":
        raise ConfigError("", f"root element is <{root.tag}>, not <PlusConfiguration> (a PLUS device set)", file)
    cd = root.find("CoordinateDefinitions")
    transforms = _transforms([dict(t.attrib) for t in cd.findall("Transform")], file) if cd is not None else []
    vr = root.find("VolumeReconstruction")
    recon = None
    if vr is not None:
        attrs: dict[str, Any] = dict(vr.attrib)
        hf = vr.find("HoleFilling")
        if hf is not None:
            attrs["HoleFilling"] = [dict(e.attrib) for e in hf.findall("HoleFillingElement")]
            for e in attrs["HoleFilling"]:
                for k in ("Size", "StickLengthLimit", "NumberOfSticksToUse"):
                    if k in e:
                        e[k] = e[k].strip()
        recon = reconstruction_options(attrs, file)
    return PlusConfig(file, transforms, recon)


def _read_yaml(path: Path) -> PlusConfig:
    from usrobot.config import read_yaml

    file = str(path)
    data = read_yaml(path)
    unknown = set(data) - {"VolumeReconstruction", "CoordinateDefinitions"}
    if unknown:
        raise ConfigError(sorted(unknown)[0], "unknown key (VolumeReconstruction, CoordinateDefinitions)", file)
    cd = data.get("CoordinateDefinitions") or []
    if not isinstance(cd, list):
        raise ConfigError("CoordinateDefinitions", "must be a list of {From, To, Matrix}", file)
    vr = data.get("VolumeReconstruction")
    if vr is not None and not isinstance(vr, dict):
        raise ConfigError("VolumeReconstruction", "must be a mapping of PLUS attribute names", file)
    return PlusConfig(file, _transforms(cd, file), None if vr is None else reconstruction_options(vr, file))


def read_plus_config(path: str | Path) -> PlusConfig:
    """A PLUS device set (.xml) or the same keys in YAML (.yaml/.yml)."""
    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):
        return _read_yaml(p)
    return _read_xml(p)


def format_matrix_rows(M: np.ndarray, indent: str) -> str:
    """A 4x4 matrix as PLUS writes it in ``Matrix=``: four rows of four numbers."""
    rows = [" ".join(f"{float(x):.10g}" for x in r) for r in np.asarray(M, dtype=float)]
    return ("\n" + indent).join(rows)


def device_set_xml(
    transforms: list[CoordinateTransform],
    *,
    name: str,
    description: str,
    comments: list[str],
    video_time_offset_s: float = 0.0,
) -> str:
    """A PLUS device set: name and description, ``<CoordinateDefinitions>``, and the video time offset.

    With a video time offset, the video device's ``LocalTimeOffsetSec`` (as PLUS writes it: on
    ``<Device Id="VideoDevice">``, only when not 0); the device element holds the offset alone, for a lab to copy
    onto its own video device."""
    esc = _escape
    out = ['<?xml version="1.0" encoding="UTF-8"?>', "<!--"]
    out += [f"  {esc(c, comment=True)}" for c in comments]
    out += ["-->", '<PlusConfiguration version="2.1">',
            '  <DataCollection StartupDelaySec="1.0">',
            f'    <DeviceSet Name="{esc(name)}" Description="{esc(description)}"/>']
    if video_time_offset_s != 0.0:
        out.append(f'    <Device Id="{VIDEO_DEVICE_ID}" LocalTimeOffsetSec="{video_time_offset_s:.6g}"/>')
    out += ["  </DataCollection>",
            "  <CoordinateDefinitions>"]
    for t in transforms:
        attrs = f'From="{esc(t.from_frame)}" To="{esc(t.to_frame)}"'
        extra = ""
        if t.error is not None:
            extra += f' Error="{t.error:.6g}"'
        if t.date is not None:
            extra += f' Date="{esc(t.date)}"'
        indent = " " * 14
        out.append(f'    <Transform {attrs}\n      Matrix="{format_matrix_rows(t.matrix, indent)}"{extra}/>')
    out.append("  </CoordinateDefinitions>")
    out.append("</PlusConfiguration>")
    return "\n".join(out) + "\n"


def _escape(s: str, comment: bool = False) -> str:
    if comment:
        return s.replace("--", "- -")
    return s.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;")

