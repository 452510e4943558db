"""Convert a recorded session (``session.json``, ``frames.jsonl``, PNGs) to a PLUS sequence file.

Each frame keeps its timestamp and source frame number; the robot pose recorded with it becomes
``ProbeToReferenceTransform`` (Probe = the flange, Reference = the robot base, mm), INVALID where the session
has no pose. With a calibration, ``ImageToReferenceTransform`` (= ProbeToReference @ ImageToProbe) is written
too, so PLUS's VolumeReconstructor and 3D Slicer reconstruct the file without a device set. Frames are read
and written one at a time.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from usrobot.formats.sequence import SequenceWriter
from usrobot.interfaces import ConfigError, DriverError


def flange_pose_mm(base_T_ee: np.ndarray) -> np.ndarray:
    """``base_T_ee`` (m) as PLUS's ProbeToReference (mm)."""
    T = np.array(base_T_ee, dtype=float)
    T[:3, 3] *= 1000.0
    return T


def convert_session(
    session_dir: str | Path,
    out: str | Path,
    *,
    image_to_probe_mm: np.ndarray | None = None,
    compress: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Write the session as ``out`` (.igs.mha / .igs.mhd); returns counts for the summary line."""
    from usrobot.recording import is_session, read_session

    d = Path(session_dir)
    if not is_session(d):
        raise ConfigError("", "not a recorded session (no frames.jsonl)", str(d))
    try:
        session = read_session(d)
    except DriverError as exc:
        raise ConfigError("frames.jsonl", str(exc), str(d)) from None
    if not len(session):
        raise ConfigError("frames.jsonl", "the session holds no frame", str(d))
    fields = {"UsrobotSession": d.name}
    if session.frame_period_s:
        fields["UsrobotFramePeriodS"] = f"{session.frame_period_s:.9g}"
    n, no_pose = len(session), 0
    with SequenceWriter(out, compress=compress, fields=fields) as w:
        for k, rec in enumerate(session.frames):
            try:
                image = session.load_image(k)
            except DriverError as exc:
                raise ConfigError(rec.path.name, str(exc), str(d)) from None
            transforms: dict[str, Any] = {}
            if rec.base_T_ee is None:
                no_pose += 1
                transforms["ProbeToReference"] = None
                if image_to_probe_mm is not None:
                    transforms["ImageToReference"] = None
            else:
                probe = flange_pose_mm(rec.base_T_ee)
                transforms["ProbeToReference"] = probe
                if image_to_probe_mm is not None:
                    transforms["ImageToReference"] = probe @ image_to_probe_mm
            w.write(image, timestamp_s=rec.timestamp_s, frame_number=rec.index, transforms=transforms)
            if progress is not None:
                progress(k + 1, n)
    return {"frames": n, "without_pose": no_pose, "torn_tail": session.torn_tail, "shape_rc": image.shape}
