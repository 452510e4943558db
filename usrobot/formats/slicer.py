"""3D Slicer linear transforms as ITK transform files (``.h5``, ``.tfm``), through SimpleITK.

Slicer works in RAS; ITK files are in LPS and hold the *resampling* direction (from the parent frame to the
child), so a Slicer transform node whose to-parent matrix is ``M`` (RAS, mm) is stored as ``F M^-1 F`` with
``F = diag(-1, -1, 1, 1)`` (what Slicer itself writes when it saves a linear transform). :func:`write_transform`
does that; :func:`read_transform` undoes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from usrobot.formats import FormatError

F_RAS_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
SUFFIXES = (".h5", ".hdf5", ".tfm", ".txt")


def to_itk_file_matrix(to_parent_ras: np.ndarray) -> np.ndarray:
    """Slicer's to-parent matrix (RAS) -> the matrix an ITK transform file holds (LPS, resampling)."""
    return F_RAS_LPS @ np.linalg.inv(np.asarray(to_parent_ras, dtype=float)) @ F_RAS_LPS


def from_itk_file_matrix(file_matrix: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_itk_file_matrix`."""
    return np.linalg.inv(F_RAS_LPS @ np.asarray(file_matrix, dtype=float) @ F_RAS_LPS)


def write_transform(path: str | Path, to_parent_ras: np.ndarray) -> None:
    """Write ``to_parent_ras`` (4x4 affine, mm) as a Slicer-loadable ITK AffineTransform file."""
    import SimpleITK as sitk

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise FormatError("", f"an ITK transform file ends in {', '.join(SUFFIXES)}", str(p))
    M = to_itk_file_matrix(to_parent_ras)
    if not np.allclose(M[3], [0, 0, 0, 1]):
        raise ValueError("not an affine transform (last row must be 0 0 0 1)")
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(tuple(float(x) for x in M[:3, :3].ravel()))
    tx.SetTranslation(tuple(float(x) for x in M[:3, 3]))
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        sitk.WriteTransform(tx, str(p))
    except RuntimeError as exc:
        raise FormatError("", f"cannot write the transform: {str(exc).strip().splitlines()[-1]}", str(p)) from None


def read_transform(path: str | Path) -> np.ndarray:
    """The Slicer to-parent matrix (RAS, 4x4) of an ITK linear transform file."""
    import SimpleITK as sitk

    p = Path(path)
    try:
        tx = sitk.ReadTransform(str(p))
    except RuntimeError as exc:
        raise FormatError("", f"not a readable ITK transform: {str(exc).strip().splitlines()[-1]}", str(p)) from None
    if tx.GetDimension() != 3:
        raise FormatError("", "not a 3-D transform", str(p))
    if tx.GetName() == "CompositeTransform":  # some ITK versions wrap what they read from .h5
        composite = sitk.CompositeTransform(tx)
        if composite.GetNumberOfTransforms() != 1:
            raise FormatError("", "a composite of several transforms, not one linear transform", str(p))
        tx = composite.GetNthTransform(0)
    try:
        affine = sitk.AffineTransform(tx)
    except (RuntimeError, TypeError):
        raise FormatError("", f"{tx.GetName()} is not a linear transform", str(p)) from None
    A = np.array(affine.GetMatrix()).reshape(3, 3)
    c = np.array(affine.GetCenter())
    t = np.array(affine.GetTranslation())
    M = np.eye(4)
    M[:3, :3] = A
    M[:3, 3] = t + c - A @ c  # ITK: y = A (x - c) + t + c
    return from_itk_file_matrix(M)
