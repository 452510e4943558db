"""Convert a recorded session (``session.json``, ``frames.jsonl``, PNGs) to a PLUS sequence file.

Each frame keeps its source frame number; its timestamp is the time of its content (the recorded stamp, filtered
as the run did, + the session's ``time_offset_s``, PLUS's convention) and the flange pose at that time becomes
``ProbeToReferenceTransform`` (Probe = the flange, Reference = the robot base, mm): the pose recorded with the
frame when the offset is 0, else the recorded poses (each at its frame's stamp) interpolated at the content time;
INVALID where the session has no pose there. With a calibration, ``ImageToReferenceTransform``
(= ProbeToReference @ ImageToProbe) is written too, so PLUS's VolumeReconstructor and 3D Slicer reconstruct the
file without a device set. Frames are read and written one at a time.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from usrobot.formats.sequence import SequenceWriter
from usrobot.interfaces import ConfigError, DriverError

if TYPE_CHECKING:
    from usrobot.recording import Session


def flange_pose_mm(base_T_ee: np.ndarray) -> np.ndarray:
    """``base_T_ee`` (m) as PLUS's ProbeToReference (mm)."""
    T = np.array(base_T_ee, dtype=float)
    T[:3, 3] *= 1000.0
    return T


def content_poses(session: Session) -> list[tuple[float, np.ndarray | None]]:
    """Each recorded frame's content time and the flange pose then (None where a pose around it is missing).

    The content time is the stamp as the run's filter gave it (``usrobot.stamps.filter_stamps``) + the offset.
    The recorded poses were read as the frames were delivered: each stands at its frame's own stamp. A frame whose
    content time is its stamp (no offset, no filtering) keeps its own pose, bit for bit."""
    from usrobot.frames import interpolate_pose
    from usrobot.stamps import filter_stamps

    off = session.time_offset_s
    stamps = np.array([rec.timestamp_s for rec in session.frames], dtype=float)
    content = filter_stamps(stamps, session.frame_period_s or 0.0, session.stamp_filter_frames) + off
    out: list[tuple[float, np.ndarray | None]] = []
    for rec, t in zip(session.frames, content, strict=True):
        t = float(t)
        if t == rec.timestamp_s:
            out.append((t, rec.base_T_ee))
            continue
        k = int(np.searchsorted(stamps, t, side="right"))  # stamps[k-1] <= t < stamps[k]
        if k == 0 or k == len(stamps):
            out.append((t, session.frames[0 if k == 0 else -1].base_T_ee))  # outside: the nearest reading
            continue
        a, b = session.frames[k - 1], session.frames[k]
        if a.base_T_ee is None or b.base_T_ee is None:
            out.append((t, None))
            continue
        span = b.timestamp_s - a.timestamp_s
        out.append((t, interpolate_pose(a.base_T_ee, b.base_T_ee, (t - a.timestamp_s) / span if span > 0 else 1.0)))
    return out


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
    if session.time_offset_s:
        fields["UsrobotTimeOffsetSec"] = f"{session.time_offset_s:.9g}"
    n, no_pose = len(session), 0
    timed = content_poses(session)
    with SequenceWriter(out, compress=compress, fields=fields) as w:
        for k, rec in enumerate(session.frames):
            try:
                image = session.load_image(k)
            except DriverError as exc:
                raise ConfigError(rec.path.name, str(exc), str(d)) from None
            transforms: dict[str, Any] = {}
            t, pose = timed[k]
            if pose is None:
                no_pose += 1
                transforms["ProbeToReference"] = None
                if image_to_probe_mm is not None:
                    transforms["ImageToReference"] = None
            else:
                probe = flange_pose_mm(pose)
                transforms["ProbeToReference"] = probe
                if image_to_probe_mm is not None:
                    transforms["ImageToReference"] = probe @ image_to_probe_mm
            w.write(image, timestamp_s=t, frame_number=rec.index, transforms=transforms)
            if progress is not None:
                progress(k + 1, n)
    return {"frames": n, "without_pose": no_pose, "torn_tail": session.torn_tail, "shape_rc": image.shape}
