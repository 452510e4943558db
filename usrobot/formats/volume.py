"""Image volumes (.mha, .mhd, .nrrd, .nhdr) with origin and spacing, through SimpleITK (read by 3D Slicer).

Arrays are indexed ``[z, y, x]`` (SimpleITK's and numpy's order); ``origin_mm`` is the position of voxel
``[0, 0, 0]`` and the axes are those of the reconstruction's Reference frame (identity direction), as in the
volumes PLUS writes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from usrobot.formats import FormatError

VOLUME_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")


def write_volume(
    path: str | Path, data: np.ndarray, origin_mm: np.ndarray, spacing_mm: np.ndarray, compress: bool = True
) -> None:
    """Write a 3-D array ``[z, y, x]`` as an image volume (format from the file name)."""
    import SimpleITK as sitk

    p = Path(path)
    if p.suffix.lower() not in VOLUME_SUFFIXES:
        raise FormatError("", f"a volume must be written as {', '.join(VOLUME_SUFFIXES)}", str(p))
    img = sitk.GetImageFromArray(np.ascontiguousarray(data))
    img.SetOrigin(tuple(float(x) for x in origin_mm))
    img.SetSpacing(tuple(float(x) for x in spacing_mm))
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        sitk.WriteImage(img, str(p), useCompression=compress)
    except (RuntimeError, OSError) as exc:
        raise FormatError("", f"cannot write the volume: {str(exc).strip().splitlines()[-1]}", str(p)) from None


def read_volume(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(data[z, y, x], origin_mm, spacing_mm)`` of a volume file; its direction must be the identity."""
    import SimpleITK as sitk

    p = Path(path)
    try:
        img = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FormatError("", f"not a readable image volume: {str(exc).strip().splitlines()[-1]}", str(p)) from None
    if img.GetDimension() != 3:
        raise FormatError("NDims", f"a volume has 3 dimensions, this image {img.GetDimension()}", str(p))
    if not np.allclose(np.array(img.GetDirection()).reshape(3, 3), np.eye(3)):
        raise FormatError("TransformMatrix", "only axis-aligned volumes (identity direction) are supported", str(p))
    return sitk.GetArrayFromImage(img), np.array(img.GetOrigin()), np.array(img.GetSpacing())
