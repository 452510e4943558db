"""Freehand (or robotized) volume reconstruction from tracked 2-D frames, as PLUS's VolumeReconstructor does.

Learnt from PLUS / IGSIO (BSD) ``vtkIGSIOVolumeReconstructor`` and ``vtkIGSIOPasteSliceIntoVolume``:

- the output grid (unless ``OutputOrigin`` and ``OutputExtent`` are given) is the bounding box of the four
  corners of every frame with a valid ``ImageToReference`` (clipped by the clip rectangle), in the Reference
  frame: origin = the minimum corner, ``extent_max = round((max - origin) / spacing)``, so the dimensions are
  ``extent_max + 1``;
- each valid frame (every ``SkipInterval``-th) is pasted pixel by pixel (:mod:`.kernels`), then holes are
  filled when ``FillHoles`` is ON (:mod:`.holes`).

Frames are streamed: one frame, the volume and its uint16 accumulation buffer are in memory, never the
sequence. The grid needs every frame's pose first; sequence files hold the poses in their header.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from usrobot.formats.plus_xml import CoordinateTransform
from usrobot.formats.sequence import SequenceReader
from usrobot.formats.transforms import TransformGraph
from usrobot.interfaces import ConfigError
from usrobot.reconstruction import kernels as K
from usrobot.reconstruction.holes import fill_holes
from usrobot.reconstruction.options import ReconstructionOptions

_INTERP = {"NEAREST_NEIGHBOR": K.NEAREST, "LINEAR": K.LINEAR}
_COMPOUND = {"MEAN": K.MEAN, "MAXIMUM": K.MAXIMUM, "LATEST": K.LATEST}
_OPT = {"FULL": K.OPT_FULL, "PARTIAL": K.OPT_PARTIAL, "NONE": K.OPT_NONE}
_VTK_DOUBLE_MIN = -1.0e299


@dataclass
class Volume:
    """A reconstructed volume: gray levels and accumulation ``[z, y, x]``, grid in the Reference frame (mm)."""

    data: np.ndarray
    accumulation: np.ndarray
    origin_mm: np.ndarray
    spacing_mm: np.ndarray
    frames_pasted: int = 0
    frames_skipped_invalid: int = 0
    accumulation_overflows: int = 0
    holes_filled: bool = False
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def filled(self) -> np.ndarray:
        """Voxels some pixel reached (before hole filling)."""
        return self.accumulation > 0

    def index_to_mm(self, zyx: np.ndarray) -> np.ndarray:
        """(N, 3) voxel indices ``[z, y, x]`` -> (N, 3) points ``(x, y, z)`` in the Reference frame, mm."""
        zyx = np.asarray(zyx, dtype=float).reshape(-1, 3)
        return self.origin_mm + zyx[:, ::-1] * self.spacing_mm


def frame_corners(shape_rc: tuple[int, int], options: ReconstructionOptions) -> np.ndarray:
    """(4, 4) homogeneous Image-frame corners PLUS uses for the grid (``AddImageToExtent``), as columns."""
    rows, cols = shape_rc
    min_x, max_x, min_y, max_y = 0.0, float(cols - 1), 0.0, float(rows - 1)
    (ox, oy), (sx, sy) = options.clip_rectangle_origin, options.clip_rectangle_size
    if sx > 0 and sy > 0:
        min_x, max_x = max(min_x, ox), min(max_x, ox + sx)
        min_y, max_y = max(min_y, oy), min(max_y, oy + sy)
    return np.array([[min_x, min_x, max_x, max_x], [min_y, max_y, min_y, max_y], [0, 0, 0, 0], [1, 1, 1, 1]])


def output_grid(
    poses: Iterable[np.ndarray | None], shape_rc: tuple[int, int], options: ReconstructionOptions
) -> tuple[np.ndarray, tuple[int, int, int, int, int, int]]:
    """(origin mm, extent) of the output volume, from the options or from the frames' corners (PLUS's rule)."""
    if options.output_origin is not None and options.output_extent is not None:
        return np.array(options.output_origin, float), tuple(options.output_extent)
    corners = frame_corners(shape_rc, options)
    lo = np.full(3, np.finfo(float).max)
    hi = np.full(3, _VTK_DOUBLE_MIN)
    n = 0
    for T in poses:
        if T is None:
            continue
        c = (T @ corners)[:3]
        lo = np.minimum(lo, c.min(axis=1))
        hi = np.maximum(hi, c.max(axis=1))
        n += 1
    if n == 0:
        raise ConfigError("ImageToReference", "no frame has a valid ImageToReference transform: nothing to reconstruct")
    origin = lo if options.output_origin is None else np.array(options.output_origin, float)
    spacing = np.array(options.output_spacing, float)
    ext = [0, 0, 0, 0, 0, 0]
    for d in range(3):
        ext[2 * d + 1] = math.floor((hi[d] - origin[d]) / spacing[d] + 0.5)  # std::round, non-negative
    return origin, tuple(ext)


def _clip_extent(shape_rc: tuple[int, int], options: ReconstructionOptions) -> np.ndarray:
    """PLUS ``GetClipExtent``: the clip rectangle as an inclusive pixel extent [x0, x1, y0, y1]."""
    rows, cols = shape_rc
    (ox, oy), (sx, sy) = options.clip_rectangle_origin, options.clip_rectangle_size
    if not (sx > 0 and sy > 0):
        ox, oy, sx, sy = 0, 0, cols - 1, rows - 1
    out = []
    for o, s, n in ((ox, sx, cols), (oy, sy, rows)):
        a, b = math.ceil(o), math.floor(o + s)
        a, b = min(a, b), max(a, b)
        a, b = max(a, 0), min(b, n - 1)
        if a > b:
            a, b = 0, -1
        out += [a, b]
    return np.array(out, dtype=np.int64)


def _fan(options: ReconstructionOptions) -> np.ndarray:
    """Fan parameters for :func:`kernels.row_spans` (Image spacing 1: pixels)."""
    if not options.fan_clipping:
        return np.zeros(9)
    left, right = (math.tan(a * (math.pi / 180.0)) for a in options.fan_angles_deg)
    left, right = min(left, right), max(left, right)
    fx, fy = options.fan_origin_pixel
    return np.array([1.0, left, right, fx, fy, options.fan_radius_start_pixel ** 2,
                     options.fan_radius_stop_pixel ** 2, 1.0, 1.0])


class Reconstructor:
    """Pastes frames one at a time into a volume on a fixed grid (see the module docstring)."""

    def __init__(
        self,
        options: ReconstructionOptions,
        shape_rc: tuple[int, int],
        origin_mm: np.ndarray,
        extent: tuple[int, int, int, int, int, int],
        dtype: np.dtype | type = np.uint8,
    ) -> None:
        self.options = options
        self.shape_rc = (int(shape_rc[0]), int(shape_rc[1]))
        self.origin_mm = np.asarray(origin_mm, dtype=float)
        self.extent = tuple(int(e) for e in extent)
        self.spacing_mm = np.array(options.output_spacing, float)
        dims = [self.extent[2 * d + 1] - self.extent[2 * d] + 1 for d in range(3)]
        voxels = dims[0] * dims[1] * dims[2]
        if voxels > 1_000_000_000:  # 3 GB with the accumulation buffer
            raise ConfigError("OutputSpacing", f"the volume would have {voxels:.3g} voxels; use a larger spacing")
        self.dtype = np.dtype(dtype)
        if self.dtype.kind not in "uif" or (self.dtype.itemsize > 4 and self.dtype.kind != "f"):
            raise ConfigError("ElementType", f"frames of {self.dtype} cannot be reconstructed (8/16/32-bit or float)")
        self.data = np.zeros(dims[::-1], dtype=self.dtype)
        self.accumulation = np.zeros(dims[::-1], dtype=np.uint16)
        rows, cols = self.shape_rc
        self._spans = K.row_spans(rows, cols, _clip_extent(self.shape_rc, options), _fan(options))
        self._interp = _INTERP[options.interpolation]
        self._comp = _COMPOUND[options.compounding_mode]
        self._opt = _OPT[options.optimization]
        thr = options.pixel_rejection_threshold
        self._reject = -math.inf if thr is None else float(thr)
        # VolumePixFromRef = inverse(Translate(origin) Scale(spacing)), as vtkTransform builds it
        inv = np.eye(4)
        inv[:3, :3] = np.diag(1.0 / self.spacing_mm)
        inv[:3, 3] = -self.origin_mm / self.spacing_mm - np.array(self.extent[::2], float)
        self._vol_from_ref = inv
        self._is_float = self.dtype.kind == "f"
        #: the kernels' mode: (optimization, compounding, PixelRejectionThreshold, float voxels)
        self._mode = (self._opt, self._comp, self._reject, self._is_float)
        self.frames_pasted = 0
        self.overflows = 0
        self.paste_s = 0.0

    def voxel_matrix(self, ref_T_image: np.ndarray) -> np.ndarray:
        """3x4: Image pixel (x=col, y=row, 0, 1) -> voxel index (x, y, z) of this volume."""
        return np.ascontiguousarray((self._vol_from_ref @ np.asarray(ref_T_image, dtype=float))[:3])

    def add(self, image: np.ndarray, ref_T_image: np.ndarray) -> None:
        """Paste one frame (2-D, MF orientation) at ``ref_T_image`` (Reference_T_Image, mm per pixel)."""
        img = np.asarray(image)
        if img.shape != self.shape_rc:
            raise ValueError(f"frame is {img.shape}, the reconstruction {self.shape_rc}")
        if img.dtype != self.dtype:
            raise ValueError(f"frame is {img.dtype}, the volume {self.dtype} (PLUS pastes like into like)")
        if not img.flags.c_contiguous:
            img = np.ascontiguousarray(img)
        M = self.voxel_matrix(ref_T_image)
        t0 = time.perf_counter()
        kernel = K.paste_nearest if self._interp == K.NEAREST else K.paste_linear
        self.overflows += kernel(img, self.data, self.accumulation, M, self._spans, self._mode)
        self.paste_s += time.perf_counter() - t0
        self.frames_pasted += 1

    def result(self, invalid_frames: int = 0) -> Volume:
        """The volume, holes filled when the options say so.

        The position of voxel [0,0,0] is the grid origin moved by the extent's minimum."""
        data = self.data
        if self.options.fill_holes:
            data = fill_holes(self.data, self.accumulation, self.options.hole_filling)
        origin = self.origin_mm + np.array(self.extent[::2], float) * self.spacing_mm
        return Volume(
            data=data, accumulation=self.accumulation, origin_mm=origin, spacing_mm=self.spacing_mm.copy(),
            frames_pasted=self.frames_pasted, frames_skipped_invalid=invalid_frames,
            accumulation_overflows=self.overflows, holes_filled=self.options.fill_holes,
            stats={"paste_s": self.paste_s},
        )


def sequence_poses(
    seq: SequenceReader,
    static: Iterable[CoordinateTransform] = (),
    image_frame: str = "Image",
    reference_frame: str = "Reference",
) -> list[np.ndarray | None]:
    """Per frame, ``Reference_T_Image`` (mm per pixel) when valid, else None.

    The sequence's own transforms plus the device set's static ones (e.g. ImageToProbe), composed like PLUS's transform
    repository."""
    static = list(static)
    names = seq.transform_names()
    out: list[np.ndarray | None] = []
    from usrobot.formats.transforms import split_name

    pairs = []
    for n in names:
        try:
            pairs.append((n, *split_name(n)))
        except ValueError:
            continue  # a field ending in Transform that is not From-To named: not a pose
    for k in range(len(seq)):
        g = TransformGraph()
        for t in static:
            g.set(t.from_frame, t.to_frame, t.matrix, True)
        for name, frm, to in pairs:
            T, ok = seq.transform(k, name)
            if T is not None:
                g.set(frm, to, T, ok)
        T, ok = g.get(image_frame, reference_frame)
        out.append(T if ok and seq.image_ok(k) else None)
    if not any(T is not None for T in out) and len(seq):
        have = ", ".join(names) or "none"
        raise ConfigError(
            f"{image_frame}To{reference_frame}",
            f"no frame gives a valid {image_frame}To{reference_frame} transform (frame transforms: {have}; static: "
            f"{', '.join(f'{t.from_frame}To{t.to_frame}' for t in static) or 'none'}; a device set or "
            "--calibration gives ImageToProbe)",
            str(seq.path),
        )
    return out


def reconstruct_sequence(
    seq: SequenceReader,
    options: ReconstructionOptions,
    static: Iterable[CoordinateTransform] = (),
    progress: Callable[[int, int], None] | None = None,
) -> Volume:
    """Reconstruct a PLUS sequence file, streaming its frames."""
    poses = sequence_poses(seq, static, options.image_coordinate_frame, options.reference_coordinate_frame)
    origin, extent = output_grid(poses, seq.shape, options)
    rec = Reconstructor(options, seq.shape, origin, extent, seq.dtype)
    step = options.skip_interval
    total = (len(seq) + step - 1) // step
    invalid = 0
    t0 = time.perf_counter()
    for i, (k, image) in enumerate(seq.frames(step=step)):
        T = poses[k]
        if T is None:
            invalid += 1
        else:
            if image.ndim != 2:
                raise ConfigError(
                    "ElementNumberOfChannels", "only single-channel frames are reconstructed", str(seq.path)
                )
            rec.add(image, T)
        if progress is not None:
            progress(i + 1, total)
    vol = rec.result(invalid)
    vol.stats["total_s"] = time.perf_counter() - t0
    return vol
