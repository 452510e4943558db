"""Cheap renderer of simulated B-mode frames: wire sections (disks or B-mode-like blobs) on speckle.

Pixel convention: centers are ``(row, col)`` with pixel ``[r, c]`` centered on integer coordinates.
The speckle background comes from a small bank of textures precomputed at construction; each frame
picks one texture and a sub-window offset from a hash of ``(seed, frame)``, so frame ``k`` of seed ``s``
is always the same and rendering costs one frame copy plus a few small patches.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.special import ndtr

_MASK64 = (1 << 64) - 1
_PAD_PX = 32  # spare texture margin used for the per-frame window offset


def _splitmix64(x: int) -> int:
    """One round of SplitMix64: a cheap, well-mixed integer hash."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


class RenderParams(BaseModel):
    """Appearance of simulated frames; intensities are 8-bit gray levels before ``gain``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius_px: float = Field(5.0, gt=0.0, description="Section radius (bmode: half height).")
    style: Literal["disk", "bmode"] = "disk"
    bmode_aspect: float = Field(2.0, gt=0.0, description="bmode: section width / height.")
    section_level: float = Field(220.0, ge=0.0, le=255.0, description="Peak gray level added by a section.")
    tail_level: float = Field(0.1, ge=0.0, le=1.0, description="bmode: echo tail level / section level.")
    tail_count: int = Field(2, ge=0, le=5, description="bmode: number of echo tails below a section.")
    speckle_mean: float = Field(12.0, ge=0.0, le=255.0, description="Mean gray level of the Rayleigh speckle.")
    speckle_grain_px: float = Field(1.2, ge=0.0, description="Correlation length (Gaussian sigma) of speckle.")
    blur_sigma_px: float = Field(0.8, ge=0.0, description="Gaussian PSF sigma of the sections.")
    gain: float = Field(1.0, gt=0.0, description="Overall gain applied to the whole frame (clipped at 255).")
    bank_size: int = Field(8, ge=1, le=64, description="Number of precomputed speckle textures.")
    seed: int = Field(0, ge=0)


class Renderer:
    """Render uint8 frames of wire sections at sub-pixel centers on a seeded speckle background."""

    def __init__(self, shape: tuple[int, int] = (576, 768), params: RenderParams | None = None) -> None:
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (rows, cols) with both >= 1, got {shape!r}")
        self.shape = (int(shape[0]), int(shape[1]))
        self.params = params or RenderParams()
        self.frame_index = 0
        p = self.params
        self._aspect = p.bmode_aspect if p.style == "bmode" else 1.0
        # Edge softness: PSF blur combined with the pixel footprint (box of std 1/sqrt(12)) for anti-aliasing.
        self._sigma = float(np.hypot(p.blur_sigma_px, 1.0 / np.sqrt(12.0)))
        self._amp = p.gain * p.section_level
        self._tails = (
            [(k, p.tail_level**k) for k in range(1, p.tail_count + 1)]
            if p.style == "bmode" and p.tail_level > 0
            else []
        )
        tail_reach = 1.6 * p.radius_px * len(self._tails)
        half_r = int(np.ceil(p.radius_px + 4.0 * self._sigma))
        half_c = int(np.ceil(p.radius_px * self._aspect + 4.0 * self._sigma * self._aspect))
        self._half = (half_r, half_c, int(np.ceil(tail_reach)))
        self._bank = self._make_bank()
        self._layer = np.zeros(self.shape, np.float32)

    def _make_bank(self) -> np.ndarray:
        """Precompute ``bank_size`` Rayleigh speckle textures (uint8, gain applied), larger than a frame."""
        p = self.params
        rows, cols = self.shape[0] + _PAD_PX, self.shape[1] + _PAD_PX
        if p.speckle_mean <= 0.0:
            return np.zeros((1, rows, cols), np.uint8)
        rng = np.random.default_rng(p.seed)
        bank = np.empty((p.bank_size, rows, cols), np.uint8)
        for i in range(p.bank_size):
            field = rng.standard_normal((2, rows, cols), dtype=np.float32)
            if p.speckle_grain_px > 0:
                for k in range(2):
                    cv2.GaussianBlur(field[k], (0, 0), p.speckle_grain_px, dst=field[k])
            amp = np.hypot(field[0], field[1])
            amp *= p.gain * p.speckle_mean / float(amp.mean())
            np.clip(amp, 0.0, 255.0, out=amp)
            bank[i] = np.rint(amp).astype(np.uint8)
        return bank

    def _window(self, frame: int) -> np.ndarray:
        """Background view for ``frame``: texture and offset picked from a hash of (seed, frame)."""
        h = _splitmix64(_splitmix64(self.params.seed) ^ (frame & _MASK64))
        b = h % self._bank.shape[0]
        dy = (h >> 16) % (_PAD_PX + 1)
        dx = (h >> 32) % (_PAD_PX + 1)
        return self._bank[b, dy : dy + self.shape[0], dx : dx + self.shape[1]]

    def _draw(self, row: float, col: float) -> tuple[int, int, int, int] | None:
        """Max-composite one section's profile into the float layer; return the touched box or None."""
        half_r, half_c, tail = self._half
        r0 = max(int(np.floor(row)) - half_r, 0)
        r1 = min(int(np.floor(row)) + half_r + tail + 2, self.shape[0])
        c0 = max(int(np.floor(col)) - half_c, 0)
        c1 = min(int(np.floor(col)) + half_c + 2, self.shape[1])
        if r0 >= r1 or c0 >= c1:
            return None
        dr = np.arange(r0, r1, dtype=np.float32)[:, None] - np.float32(row)
        dc = (np.arange(c0, c1, dtype=np.float32)[None, :] - np.float32(col)) / np.float32(self._aspect)
        rad = self.params.radius_px
        prof = ndtr((rad - np.sqrt(dr * dr + dc * dc)) / self._sigma)
        for k, level in self._tails:
            # Echo tail: a flatter, dimmer copy of the section some depth below it.
            dt = (dr - 1.6 * rad * k) * 1.6
            np.maximum(prof, level * ndtr((rad - np.sqrt(dt * dt + dc * dc)) / self._sigma), out=prof)
        view = self._layer[r0:r1, c0:c1]
        np.maximum(view, prof, out=view)
        return r0, r1, c0, c1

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
        boxes = [b for row, col in centers if np.isfinite(row) and np.isfinite(col) if (b := self._draw(row, col))]
        for r0, r1, c0, c1 in boxes:
            patch = self._layer[r0:r1, c0:c1] * np.float32(self._amp)
            patch += bg[r0:r1, c0:c1]
            np.clip(patch, 0.0, 255.0, out=patch)
            out[r0:r1, c0:c1] = np.rint(patch)
        for r0, r1, c0, c1 in boxes:
            self._layer[r0:r1, c0:c1] = 0.0
        return out
