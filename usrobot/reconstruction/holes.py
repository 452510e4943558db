"""Hole filling after pasting: voxels no pixel reached (accumulation 0) get a value from their neighbours.

Learnt from PLUS / IGSIO (BSD) ``vtkIGSIOFillHolesInVolume``, written anew for numba. The elements are tried
in order until one succeeds; a hole none can fill stays 0. Neighbours are read from the pasted volume (not
from holes filled before), so the result does not depend on the visiting order. Kernels:

- ``STICK``: 13 directions; along each, the nearest filled voxel forwards and backwards within
  ``StickLengthLimit``; the value interpolated between them (truncated to the voxel type), weighted by
  1/length; the ``NumberOfSticksToUse`` shortest sticks (ties all used) are averaged;
- ``GAUSSIAN`` (``Size``, ``Stdev``) and ``GAUSSIAN_ACCUMULATION`` (weights times the accumulation),
  ``DISTANCE_WEIGHT_INVERSE`` (1/distance) over a ``Size``^3 cube, and ``NEAREST_NEIGHBOR`` (mean of the
  filled voxels of the smallest cube holding any); a kernel succeeds only when more than
  ``MinimumKnownVoxelsRatio`` of its cube is filled.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from usrobot.reconstruction.options import HoleFillingElement

STICK, GAUSSIAN, GAUSSIAN_ACCUMULATION, NEAREST_NEIGHBOR, DISTANCE_WEIGHT_INVERSE = range(5)
_TYPES = {"STICK": STICK, "GAUSSIAN": GAUSSIAN, "GAUSSIAN_ACCUMULATION": GAUSSIAN_ACCUMULATION,
          "NEAREST_NEIGHBOR": NEAREST_NEIGHBOR, "DISTANCE_WEIGHT_INVERSE": DISTANCE_WEIGHT_INVERSE}
#: the 13 stick directions (x, y, z), in PLUS's order
STICKS = np.array([
    [1, 0, 0], [0, 1, 0], [0, 0, 1],
    [1, 1, 0], [1, 0, 1], [0, 1, 1],
    [1, -1, 0], [1, 0, -1], [0, 1, -1],
    [1, 1, 1],
    [-1, 1, 1], [1, -1, 1], [-1, -1, 1],
], dtype=np.int64)


def gaussian_kernel(size: int, stdev: float) -> np.ndarray:
    """PLUS's Gaussian weights (float32, index ``[z, y, x]``)."""
    f32 = np.float32
    rng = f32((size - 1) / 2.0)
    divisor = f32(f32(stdev) * f32(stdev) * 2.0)
    term = f32(math.pow(2 * math.pi, 1.5) * math.pow(f32(stdev), 3))
    k = np.empty((size, size, size), np.float32)
    for z in range(size):
        for y in range(size):
            for x in range(size):
                e = -((x - float(rng)) ** 2 / float(divisor) + (y - float(rng)) ** 2 / float(divisor)
                      + (z - float(rng)) ** 2 / float(divisor))
                k[z, y, x] = f32(float(f32(1.0) / term) * math.exp(e))
    return k


def inverse_distance_kernel(size: int) -> np.ndarray:
    """PLUS's 1/distance weights (float32, centre 0)."""
    rng = np.float32((size - 1) / 2.0)
    k = np.zeros((size, size, size), np.float32)
    for z in range(size):
        for y in range(size):
            for x in range(size):
                d = np.float32(math.sqrt(float(np.float32(x - rng) ** 2 + np.float32(y - rng) ** 2
                                               + np.float32(z - rng) ** 2)))
                k[z, y, x] = np.float32(1.0) / d if d else 0.0
    return k


@numba.njit(cache=True, inline="always")
def _shortest_mean(weights, values, nuse) -> tuple[bool, float]:
    """The weighted mean of the ``nuse`` heaviest (shortest) sticks, ties all used; (False, 0) without one."""
    used = 0
    sw = 0.0
    swv = 0.0
    while used < nuse:
        wmax = 0.0
        for w in weights:
            if w > wmax:
                wmax = w
        if wmax == 0:
            break
        for i in range(weights.size):
            if weights[i] == wmax:
                swv += values[i] * weights[i]
                sw += weights[i]
                used += 1
                weights[i] = 0.0
    if sw != 0:
        return True, swv / sw
    return False, 0.0


@numba.njit(cache=True)
def _sticks(vol, acc, pos, limit, nuse, is_float) -> tuple[bool, float]:
    """PLUS's STICK filler at ``pos``: the shortest sticks' values averaged.

    Per direction, the nearest filled voxel ahead and behind within the limit (probed inline: as a helper the filler ran
    20 % slower), the value interpolated between them, weighted by 1 / length."""
    nz, ny, nx = vol.shape
    x, y, z = pos
    weights = np.zeros(13)
    values = np.zeros(13)
    for i in range(13):
        dx, dy, dz = STICKS[i, 0], STICKS[i, 1], STICKS[i, 2]
        xt, yt, zt = x, y, z
        fwd = -1
        fval = 0.0
        for j in range(1, limit):
            xt += dx
            yt += dy
            zt += dz
            if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                break
            if acc[zt, yt, xt] != 0:
                fwd = j
                fval = float(vol[zt, yt, xt])
                break
        if fwd < 0:
            continue
        xt, yt, zt = x, y, z
        rvs = -1
        rval = 0.0
        for j in range(1, limit - fwd):
            xt -= dx
            yt -= dy
            zt -= dz
            if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                break
            if acc[zt, yt, xt] != 0:
                rvs = j
                rval = float(vol[zt, yt, xt])
                break
        if rvs < 0:
            continue
        total = float(fwd + rvs + 1)
        wf = (rvs + 1) / total
        wr = 1.0 - wf
        weights[i] = 1.0 / (total * math.sqrt(float(dx * dx + dy * dy + dz * dz)))
        v = wr * rval + wf * fval
        values[i] = v if is_float else math.floor(v)  # stored in the voxel type: truncated
    return _shortest_mean(weights, values, nuse)


@numba.njit(cache=True)
def _cube(vol, acc, pos, size, kernel, kind, min_ratio) -> tuple[bool, float]:
    """A weighted kernel (Gaussian, accumulation-weighted Gaussian, inverse distance) over the cube at ``pos``."""
    nz, ny, nx = vol.shape
    x, y, z = pos
    r = (size - 1) // 2
    si = 0.0
    sa = 0.0
    known = 0
    for xx in range(x - r, x + r + 1):
        for yy in range(y - r, y + r + 1):
            for zz in range(z - r, z + r + 1):
                if 0 <= xx < nx and 0 <= yy < ny and 0 <= zz < nz:
                    a = acc[zz, yy, xx]
                    if a:
                        w = float(kernel[zz - z + r, yy - y + r, xx - x + r])
                        if kind == GAUSSIAN_ACCUMULATION:
                            w = a * w
                        si += float(vol[zz, yy, xx]) * w
                        sa += w
                        known += 1
    if sa == 0:
        return False, 0.0
    if known / float(size * size * size) > min_ratio:
        return True, si / sa
    return False, 0.0


@numba.njit(cache=True)
def _nearest(vol, acc, pos, size, min_ratio) -> tuple[bool, float]:
    """The mean of the filled voxels of the smallest cube around ``pos`` that holds any."""
    nz, ny, nx = vol.shape
    x, y, z = pos
    s = 0.0
    count = 0
    found = False
    rng = 1
    while rng <= (size - 1) // 2 and not found:
        for xx in range(x - rng, x + rng + 1):
            for yy in range(y - rng, y + rng + 1):
                for zz in range(z - rng, z + rng + 1):
                    if 0 <= xx < nx and 0 <= yy < ny and 0 <= zz < nz and acc[zz, yy, xx]:
                        s += float(vol[zz, yy, xx])
                        count += 1
                        found = True
        rng += 1
    if count == 0:
        return False, 0.0
    if count / float(size * size * size) > min_ratio:
        return True, s / count
    return False, 0.0


@numba.njit(cache=True)
def _fill(vol, acc, out, kinds, params, kernels, is_float) -> int:
    nz, ny, nx = vol.shape
    filled = 0
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if acc[z, y, x] != 0:
                    out[z, y, x] = vol[z, y, x]
                    continue
                out[z, y, x] = 0
                for k in range(kinds.shape[0]):
                    kind = kinds[k]
                    pos = (x, y, z)
                    if kind == STICK:
                        ok, v = _sticks(vol, acc, pos, np.int64(params[k, 0]), np.int64(params[k, 1]), is_float)
                    elif kind == NEAREST_NEIGHBOR:
                        ok, v = _nearest(vol, acc, pos, np.int64(params[k, 0]), params[k, 2])
                    else:
                        ok, v = _cube(vol, acc, pos, np.int64(params[k, 0]), kernels[k], kind, params[k, 2])
                    if ok:
                        out[z, y, x] = v if is_float else math.floor(v)
                        filled += 1
                        break
    return filled


def fill_holes(volume: np.ndarray, accumulation: np.ndarray, elements: tuple[HoleFillingElement, ...]) -> np.ndarray:
    """The volume with its holes filled (a new array); see the module docstring."""
    if not elements:
        return volume.copy()
    kinds = np.array([_TYPES[e.type] for e in elements], dtype=np.int64)
    params = np.zeros((len(elements), 3))
    kmax = max([e.size or 1 for e in elements])
    kernels = np.zeros((len(elements), kmax, kmax, kmax), np.float32)
    for i, e in enumerate(elements):
        if e.type == "STICK":
            params[i, :2] = (e.stick_length_limit, e.number_of_sticks_to_use)
            continue
        params[i, 0] = e.size
        params[i, 2] = float(np.float32(e.minimum_known_voxels_ratio))
        if e.type in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION"):
            kernels[i, : e.size, : e.size, : e.size] = gaussian_kernel(e.size, e.stdev)
        elif e.type == "DISTANCE_WEIGHT_INVERSE":
            kernels[i, : e.size, : e.size, : e.size] = inverse_distance_kernel(e.size)
    out = np.empty_like(volume)
    _fill(volume, accumulation, out, kinds, params, kernels, volume.dtype.kind == "f")
    return out
