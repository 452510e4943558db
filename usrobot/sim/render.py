"""Cheap renderer of simulated B-mode frames: wire sections (disks or B-mode-like blobs) on speckle.

Pixel convention: centers are ``(row, col)`` with pixel ``[r, c]`` centered on integer coordinates.
The speckle background comes from a small bank of textures precomputed at construction; each frame
picks one texture and a sub-window offset from a hash of ``(seed, frame)``, so frame ``k`` of seed ``s``
is always the same and rendering costs one frame copy plus a few small patches. The bank, the bmode texture
tiles and the bmode placement offset depend on the parameters only: they are computed once per process for each
set of them and shared, read-only, by every renderer that uses it (a test run or a benchmark builds hundreds).

``style: bmode`` draws what the real B-mode crops of ``../shared/data/plus-nwire-pairs`` show (measured by
``tools/bmode_calibration.py``): a section blurred more laterally than axially (Gaussian lateral profile,
axial profile with a sharp top edge and a slower decay below it), a multiplicative texture inside the
section, and a dimmer reverberation echo below it. Its center is placed so that the centroid of the part
above 20 % of its peak (what a thresholding extractor measures) is the wire's true pixel.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
from cachetools import LRUCache, cached
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import ndtr

_MASK64 = (1 << 64) - 1
_PAD_PX = 32  # spare texture margin used for the per-frame window offset
_TEXTURE_PAD_PX = 64  # bmode: texture tiles are this much larger than a section's box
_LN2 = math.log(2.0)
_PLACE_LEVEL = 0.2  # bmode: the centroid of the section above this share of its peak is its true pixel


def _splitmix64(x: int) -> int:
    """One round of SplitMix64: a cheap, well-mixed integer hash."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


class RenderParams(BaseModel):
    """Appearance of simulated frames; intensities are 8-bit gray levels before ``gain``.

    The ``bmode_*``, ``texture_*`` and ``tail_*`` keys act on ``style: bmode`` only; their defaults are the
    figures measured on the real crops (``tools/bmode_calibration.py``). The real crops have a black
    background (99 % of the pixels away from the sections are 0): ``speckle_mean: 0`` gives that look.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius_px: float = Field(5.0, gt=0.0, description="Section radius (bmode: half of the axial FWHM).")
    style: Literal["disk", "bmode"] = "disk"
    bmode_aspect: float = Field(1.75, gt=0.0, description="bmode: lateral FWHM / axial FWHM.")
    bmode_axial_skew: float = Field(
        2.2, gt=0.0, description="bmode: axial half-max distance below the peak / above it (>1: a decay below)."
    )
    bmode_power: float = Field(
        3.0, ge=1.0, le=8.0, description="bmode: profile exp(-ln2 |d/r|^power); 2 = Gaussian, larger = flatter top."
    )
    texture_cv: float = Field(0.15, ge=0.0, le=1.0, description="bmode: relative spread of the section texture.")
    texture_grain_px: float = Field(
        0.8, ge=0.0, description="bmode: axial correlation length (Gaussian sigma) of the texture; lateral x aspect."
    )
    section_level: float = Field(220.0, ge=0.0, le=255.0, description="Peak gray level added by a section.")
    tail_level: float = Field(0.2, ge=0.0, le=1.0, description="bmode: echo tail peak / section peak.")
    tail_count: int = Field(1, ge=0, le=5, description="bmode: number of echo tails below a section.")
    tail_spacing: float = Field(
        2.6, gt=0.0, description="bmode: depth of the k-th echo below the section peak, k x this x radius_px."
    )
    speckle_mean: float = Field(12.0, ge=0.0, le=255.0, description="Mean gray level of the Rayleigh speckle.")
    speckle_grain_px: float = Field(1.2, ge=0.0, description="Correlation length (Gaussian sigma) of speckle.")
    blur_sigma_px: float = Field(0.8, ge=0.0, description="disk: Gaussian PSF sigma of the sections.")
    gain: float = Field(1.0, gt=0.0, description="Overall gain applied to the whole frame (clipped at 255).")
    bank_size: int = Field(8, ge=1, le=64, description="Number of precomputed speckle textures.")
    seed: int = Field(0, ge=0)


class _BmodeShape:
    """Peak-normalized B-mode section profile: separable Gaussian laterally, two-sided Gaussian axially."""

    def __init__(self, p: RenderParams) -> None:
        r = p.radius_px
        self.r_top = 2.0 * r / (1.0 + p.bmode_axial_skew)  # half-max distances above / below the peak
        self.r_bottom = 2.0 * r - self.r_top
        self.r_lateral = p.bmode_aspect * r
        self.power = p.bmode_power
        self.tails = [(k * p.tail_spacing * r, p.tail_level**k) for k in range(1, p.tail_count + 1) if p.tail_level > 0]
        self.r_tail = 0.4 * r  # an echo is thinner than the section (measured about 4 px at r = 5)
        # peak above the true pixel by this much
        self.peak_offset = -_threshold_centroid_row(self.r_top, self.r_bottom, self.r_lateral, self.power)
        reach = (math.log(1.0 / 2e-3) / _LN2) ** (1.0 / self.power)  # profile below 0.2 % of the peak is left out
        self.half = (
            math.ceil(self.r_top * reach + abs(self.peak_offset)) + 1,
            math.ceil(max([self.r_bottom * reach] + [d + self.r_tail * reach for d, _ in self.tails])) + 1,
            math.ceil(self.r_lateral * reach) + 1,
        )

    def profile(self, dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
        """Profile at row offsets ``dr`` (column vector) and column offsets ``dc`` (row vector) from the pixel."""
        a = dr - np.float32(self.peak_offset)
        scale = np.where(a < 0, np.float32(self.r_top), np.float32(self.r_bottom))
        axial = self._bell(a / scale)
        for depth, level in self.tails:
            np.maximum(axial, level * self._bell((a - depth) / np.float32(self.r_tail)), out=axial)
        return axial * self._bell(dc / np.float32(self.r_lateral))

    def _bell(self, x: np.ndarray) -> np.ndarray:
        """exp(-ln2 |x|^power): 1 at 0, 1/2 at |x| = 1."""
        return _bell(x, self.power)


def _bell(x: np.ndarray, power: float) -> np.ndarray:
    """exp(-ln2 |x|^power): 1 at 0, 1/2 at |x| = 1."""
    return np.exp(np.float32(-_LN2) * np.abs(x) ** np.float32(power))


@lru_cache(maxsize=16)
def _threshold_centroid_row(r_top: float, r_bottom: float, r_lateral: float, power: float) -> float:
    """Row centroid above ``_PLACE_LEVEL`` of the untextured bmode section (no echo), peak at offset 0.

    On a 0.02 px grid: 7 M samples at radius 5, hence computed once per shape."""
    step = 0.02
    dr = np.arange(-4.0 * r_top, 4.0 * r_bottom, step)[:, None]
    dc = np.arange(-4.0 * r_lateral, 4.0 * r_lateral, step)[None, :]
    scale = np.where(dr < 0, r_top, r_bottom)
    axial, lateral = _bell(dr / scale, power), _bell(dc / r_lateral, power)
    # (on * dr) for on = axial * lateral > _PLACE_LEVEL, a block of rows at a time (in cache, no full-size
    # profile): the same array, hence the same sum, as in one go
    weighted = np.empty((dr.shape[0], dc.shape[1]))
    count = 0
    for r0 in range(0, dr.shape[0], 64):
        on = axial[r0 : r0 + 64] * lateral > _PLACE_LEVEL
        np.multiply(on, dr[r0 : r0 + 64], out=weighted[r0 : r0 + 64])
        count += int(np.count_nonzero(on))
    return float(weighted.sum() / count)


#: the speckle banks kept, by size: the 8 full-frame banks ``lru_cache(8)`` held, without the banks of small
#: frames (crops, speckle off: a few kB) pushing them out
_SPECKLE_CACHE_BYTES = 32 << 20


@cached(LRUCache(maxsize=_SPECKLE_CACHE_BYTES, getsizeof=lambda bank: bank.nbytes), lock=threading.Lock())
def _speckle_bank(
    shape: tuple[int, int], seed: int, bank_size: int, speckle_mean: float, speckle_grain_px: float, gain: float
) -> np.ndarray:
    """``bank_size`` Rayleigh speckle textures (uint8, gain applied), ``_PAD_PX`` larger than a frame; read-only."""
    rows, cols = shape[0] + _PAD_PX, shape[1] + _PAD_PX
    if speckle_mean <= 0.0:
        bank = np.zeros((1, rows, cols), np.uint8)
    else:
        rng = np.random.default_rng(seed)
        bank = np.empty((bank_size, rows, cols), np.uint8)
        field = np.empty((2, rows, cols), np.float32)  # work buffers, reused for every texture
        amp = np.empty((rows, cols), np.float32)
        for i in range(bank_size):
            rng.standard_normal(dtype=np.float32, out=field)
            if speckle_grain_px > 0:
                for k in range(2):
                    cv2.GaussianBlur(field[k], (0, 0), speckle_grain_px, dst=field[k])
            np.hypot(field[0], field[1], out=amp)
            amp *= gain * speckle_mean / float(amp.mean())
            np.clip(amp, 0.0, 255.0, out=amp)
            np.rint(amp, out=amp)
            bank[i] = amp  # integral values in [0, 255]: the uint8 cast is exact
    bank.flags.writeable = False
    return bank


@lru_cache(maxsize=8)
def _texture_tiles(
    half: tuple[int, int, int], seed: int, bank_size: int, texture_cv: float, texture_grain_px: float, aspect: float
) -> np.ndarray:
    """bmode: ``bank_size`` read-only tiles of a log-normal multiplicative texture.

    Mean 1 and spread ``texture_cv``; each tile ``_TEXTURE_PAD_PX`` larger than a section's box."""
    up, down, side = half
    rng = np.random.default_rng(seed + 0x5EC7)
    size = (bank_size, up + down + 2 + _TEXTURE_PAD_PX, 2 * side + 2 + _TEXTURE_PAD_PX)
    tiles = rng.standard_normal(size, dtype=np.float32)
    s = math.sqrt(math.log1p(texture_cv**2))
    for t in tiles:
        if texture_grain_px > 0:
            cv2.GaussianBlur(t, (0, 0), sigmaX=texture_grain_px * aspect, sigmaY=texture_grain_px, dst=t)
        t *= np.float32(s / float(t.std()))
        t -= np.float32(0.5 * s * s)
        np.exp(t, out=t)
    tiles.flags.writeable = False
    return tiles


class Renderer:
    """Render uint8 frames of wire sections at sub-pixel centers on a seeded speckle background."""

    def __init__(self, shape: tuple[int, int] = (576, 768), params: RenderParams | None = None) -> None:
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (rows, cols) with both >= 1, got {shape!r}")
        self.shape = (int(shape[0]), int(shape[1]))
        self.params = params or RenderParams()
        self.frame_index = 0
        p = self.params
        self._amp = p.gain * p.section_level
        self._bmode = _BmodeShape(p) if p.style == "bmode" else None
        if self._bmode is None:
            # Edge softness: PSF blur combined with the pixel footprint (box of std 1/sqrt(12)) for anti-aliasing.
            self._sigma = float(np.hypot(p.blur_sigma_px, 1.0 / np.sqrt(12.0)))
            half = int(np.ceil(p.radius_px + 4.0 * self._sigma))
            self._half = (half, half, half)
        else:
            self._half = self._bmode.half
        self._bank = self._make_bank()
        self._texture = self._make_texture() if self._bmode is not None and p.texture_cv > 0 else None
        self._layer = np.zeros(self.shape, np.float32)

    def _make_bank(self) -> np.ndarray:
        """The ``bank_size`` speckle textures of these parameters (shared, read-only)."""
        p = self.params
        return _speckle_bank(self.shape, p.seed, p.bank_size, p.speckle_mean, p.speckle_grain_px, p.gain)

    def _make_texture(self) -> np.ndarray:
        """bmode: the texture tiles of these parameters (shared, read-only)."""
        p = self.params
        return _texture_tiles(self._half, p.seed, p.bank_size, p.texture_cv, p.texture_grain_px, p.bmode_aspect)

    def _window(self, frame: int) -> np.ndarray:
        """Background view for ``frame``: texture and offset picked from a hash of (seed, frame)."""
        h = _splitmix64(_splitmix64(self.params.seed) ^ (frame & _MASK64))
        b = h % self._bank.shape[0]
        dy = (h >> 16) % (_PAD_PX + 1)
        dx = (h >> 32) % (_PAD_PX + 1)
        return self._bank[b, dy : dy + self.shape[0], dx : dx + self.shape[1]]

    def _box(self, row: float, col: float) -> tuple[int, int, int, int] | None:
        """Frame box (row0, row1, col0, col1) a section at (row, col) can touch, or None if off the frame."""
        up, down, side = self._half
        r0 = max(int(np.floor(row)) - up, 0)
        r1 = min(int(np.floor(row)) + down + 2, self.shape[0])
        c0 = max(int(np.floor(col)) - side, 0)
        c1 = min(int(np.floor(col)) + side + 2, self.shape[1])
        return (r0, r1, c0, c1) if r0 < r1 and c0 < c1 else None

    def _draw(self, row: float, col: float, frame: int, k: int) -> tuple[int, int, int, int] | None:
        """Max-composite the ``k``-th section's profile into the float layer; return the touched box or None."""
        box = self._box(row, col)
        if box is None:
            return None
        r0, r1, c0, c1 = box
        dr = np.arange(r0, r1, dtype=np.float32)[:, None] - np.float32(row)
        dc = np.arange(c0, c1, dtype=np.float32)[None, :] - np.float32(col)
        if self._bmode is None:
            prof = ndtr((self.params.radius_px - np.sqrt(dr * dr + dc * dc)) / self._sigma)
        else:
            prof = self._bmode.profile(dr, dc)
            if self._texture is not None:
                prof *= self._texture_patch(frame, k, r1 - r0, c1 - c0)
        view = self._layer[r0:r1, c0:c1]
        np.maximum(view, prof, out=view)
        return box

    def _texture_patch(self, frame: int, k: int, h: int, w: int) -> np.ndarray:
        """A ``(h, w)`` texture window for section ``k`` of ``frame`` (a fresh draw per section and frame)."""
        t = self._texture
        hsh = _splitmix64(_splitmix64(self.params.seed ^ 0x7E57) ^ (((frame << 3) + k) & _MASK64))
        dy = (hsh >> 8) % (t.shape[1] - h + 1)
        dx = (hsh >> 24) % (t.shape[2] - w + 1)
        return t[hsh % t.shape[0], dy : dy + h, dx : dx + w]

    def render(self, centers_px: np.ndarray, out: np.ndarray | None = None, *, frame: int | None = None) -> np.ndarray:
        """Render one frame with sections at ``centers_px`` (K, 2) rows ``(row, col)``; NaN/off-image skipped.

        ``frame`` selects the background of that frame index; by default the renderer's own counter is
        used and advanced, so successive calls give the reproducible sequence 0, 1, 2, ...
        """
        centers = np.asarray(centers_px, dtype=np.float64).reshape(-1, 2)
        if frame is None:
            frame = self.frame_index
            self.frame_index += 1
        if out is None:
            out = np.empty(self.shape, np.uint8)
        elif out.shape != self.shape or out.dtype != np.uint8:
            raise ValueError(f"out must be uint8 of shape {self.shape}, got {out.dtype} {out.shape}")
        bg = self._window(int(frame))
        np.copyto(out, bg)
        boxes = [
            b
            for k, (row, col) in enumerate(centers)
            if np.isfinite(row) and np.isfinite(col)
            if (b := self._draw(row, col, int(frame), k))
        ]
        for r0, r1, c0, c1 in boxes:
            patch = self._layer[r0:r1, c0:c1] * np.float32(self._amp)
            patch += bg[r0:r1, c0:c1]
            np.clip(patch, 0.0, 255.0, out=patch)
            out[r0:r1, c0:c1] = np.rint(patch)
        for r0, r1, c0, c1 in boxes:
            self._layer[r0:r1, c0:c1] = 0.0
        return out
