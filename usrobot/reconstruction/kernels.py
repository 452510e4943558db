"""Pasting kernels: one frame into the volume, pixel by pixel, in PLUS's order and with PLUS's arithmetic.

Learnt from PLUS / IGSIO (BSD) ``vtkIGSIOPasteSliceIntoVolumeHelperOptimized.h`` and ``...HelperCommon.h``;
written anew for numba. What makes the result agree voxel for voxel with PLUS:

- pixels are visited row by row (``y``), then along the row (``x``), frame after frame, because MEAN
  compounding truncates at every insertion (``v = (256 in + v acc) // (acc + 256)``): the order matters;
- with ``Optimization = FULL`` (PLUS's default) the image-pixel -> volume-index matrix is held in PLUS's
  ``fixed`` type (14 fractional bits, ``from_float`` rounds to the nearest 2^-14, ties to even) and the
  voxel of a pixel is ``(O + y Y + x X + 2^13) >> 14``; the trilinear weights are products of fixed numbers
  rounded the same way (``(a b + 2^13) >> 14``); ``PARTIAL``/``NONE`` use doubles and PLUS's ``Floor`` /
  ``Round`` (adding 103079215104 (.5) and truncating, as vtkImageReslice does on x86-64);
- the accumulation buffer is ``uint16`` in units of 1/256 of a pixel, saturating at 65535, with PLUS's
  overflow rule (after 255 pixels: ``v = in/256 + 255 v/256``);
- the fan (``FanAnglesDeg``, ``FanOriginPixel``, radii) and the clip rectangle cut each row to a span of
  pixels with PLUS's floor/ceil expressions.
"""

from __future__ import annotations

import math

import numba
import numpy as np

NEAREST, LINEAR = 0, 1
MEAN, MAXIMUM, LATEST = 0, 1, 2
OPT_FULL, OPT_PARTIAL, OPT_NONE = 0, 1, 2

ACC_MULT = 256
ACC_MAX = 65535
ACC_THRESHOLD = 65279
FIX_BITS = 14
FIX_ONE = 1 << FIX_BITS
FIX_HALF = 1 << (FIX_BITS - 1)
_FLOOR_OFFSET = 103079215104.0  # igsioMath::Floor/Round (vtkImageReslice's 64-bit trick)
_FLOOR_OFFSET_I = 103079215104


@numba.njit(cache=True, inline="always")
def plus_floor(x: float) -> int:
    """``igsioMath::Floor``: x + 103079215104 (rounded to 2^-16), truncated; its 2^-17 tolerance vanishes."""
    return np.int64(x + _FLOOR_OFFSET) - _FLOOR_OFFSET_I


@numba.njit(cache=True, inline="always")
def plus_round(x: float) -> int:
    """``igsioMath::Round``: x + 103079215104.5 (rounded to 2^-16), truncated."""
    return np.int64(x + (_FLOOR_OFFSET + 0.5)) - _FLOOR_OFFSET_I


@numba.njit(cache=True, inline="always")
def _fix(x: float) -> int:
    """``fixed(double)``: nearest multiple of 2^-14, ties to even (PLUS's from_float)."""
    return np.int64(np.rint(x * FIX_ONE))


@numba.njit(cache=True, inline="always")
def _fmul(a: int, b: int) -> int:
    """``fixed * fixed`` (fast_multiply): (a b + 2^13) >> 14."""
    return (a * b + FIX_HALF) >> FIX_BITS


@numba.njit(cache=True)
def row_spans(
    rows: int, cols: int, clip: np.ndarray, fan: np.ndarray
) -> np.ndarray:
    """Per image row, the pixel span(s) PLUS pastes: (rows, 4) ``[x0, x1, skip0, skip1]``, x0 > x1 = none.

    ``clip`` = [x0, x1, y0, y1] (inclusive pixel extent); ``fan`` = [enabled, tanL, tanR, fan_x, fan_y,
    r_start^2, r_stop^2, spacing_x^2, spacing_y^2] (``enabled`` 0/1); the skip span (near the transducer,
    inside FanRadiusStart) is excluded when skip0 <= skip1.
    """
    out = np.empty((rows, 4), dtype=np.int64)
    enabled = fan[0] != 0.0
    for idy in range(rows):
        xs = np.int64(0)
        xe = np.int64(cols - 1)
        s0 = np.int64(1)
        s1 = np.int64(0)
        y = idy - fan[4]
        if enabled:
            lo = -plus_floor(-(fan[1] * y + fan[3] + 1.0))
            if xs < lo:
                xs = lo
            hi = plus_floor(fan[2] * y + fan[3] - 1.0)
            if xe > hi:
                xe = hi
            depth2 = (y * y) * fan[8]
            dx_stop = fan[6] - depth2
            if dx_stop < 0:
                xs = np.int64(0)
                xe = np.int64(-1)
            else:
                dx_stop = math.sqrt(dx_stop / fan[7])
                lo = -plus_floor(-(fan[3] - dx_stop + 1.0))
                if xs < lo:
                    xs = lo
                hi = plus_floor(fan[3] + dx_stop - 1.0)
                if xe > hi:
                    xe = hi
                dx_start = fan[5] - depth2
                if dx_start > 0:
                    dx_start = math.sqrt(dx_start / fan[7])
                    s0 = -plus_floor(-(fan[3] - dx_start + 1.0))
                    s1 = plus_floor(fan[3] + dx_start - 1.0)
        if xs < clip[0]:
            xs = clip[0]
        if xe > clip[1]:
            xe = clip[1]
        if xs > xe or idy < clip[2] or idy > clip[3]:
            xs = np.int64(0)
            xe = np.int64(-1)
        out[idy, 0] = xs
        out[idy, 1] = xe
        out[idy, 2] = s0
        out[idy, 3] = s1
    return out


@numba.njit(cache=True, inline="always")
def _mean_nn(vol, acc, z, y, x, value, is_float):
    a = np.int64(acc[z, y, x])
    if a <= ACC_THRESHOLD:
        newa = a + ACC_MULT
        if is_float:
            vol[z, y, x] = (value * ACC_MULT + vol[z, y, x] * a) / newa
        else:
            vol[z, y, x] = (np.int64(value) * ACC_MULT + np.int64(vol[z, y, x]) * a) // newa
        acc[z, y, x] = newa if newa < ACC_MAX else ACC_MAX
        return 1 if newa > ACC_THRESHOLD else 0
    vol[z, y, x] = value * (1.0 / 256) + vol[z, y, x] * (255.0 / 256)
    return 0


@numba.njit(cache=True)
def fixed_matrix(matrix: np.ndarray) -> np.ndarray:
    """The 3x4 pixel -> voxel matrix in PLUS's fixed type, row-major (12 int64; once per frame)."""
    mx = np.empty(12, dtype=np.int64)
    for i in range(3):
        for j in range(4):
            mx[4 * i + j] = _fix(matrix[i, j])
    return mx


@numba.njit(cache=True)
def paste_nearest(image, vol, acc, matrix, spans, mode) -> int:
    """Nearest-neighbour pasting of one frame; returns the number of accumulation overflows.

    ``matrix``: 3x4 image pixel (x=col, y=row, z=0) -> volume index (x, y, z), double; ``vol``/``acc``
    indexed ``[z, y, x]``; ``spans``: :func:`row_spans`; ``mode`` = (optimization, compounding, reject,
    is_float): ``reject`` = PixelRejectionThreshold (-inf: off), ``is_float``: float voxels (no integer
    truncation). One loop with the compounding written inline: measured, a helper taking the arrays made it 5x
    slower (numba keeps the reference counts of inlined array arguments there) and a scalar helper 15-20 %.
    """
    optimization, compounding, reject, is_float = mode
    nz, ny, nx = vol.shape
    rows = image.shape[0]
    overflows = 0
    fixed = optimization == OPT_FULL
    mx = fixed_matrix(matrix)
    for idy in range(rows):
        xs, xe, s0, s1 = spans[idy, 0], spans[idy, 1], spans[idy, 2], spans[idy, 3]
        if xs > xe:
            continue
        if fixed:
            b0 = mx[3] + idy * mx[1]
            b1 = mx[7] + idy * mx[5]
            b2 = mx[11] + idy * mx[9]
        else:
            d0 = (matrix[0, 3] + 0.0) + idy * matrix[0, 1]
            d1 = (matrix[1, 3] + 0.0) + idy * matrix[1, 1]
            d2 = (matrix[2, 3] + 0.0) + idy * matrix[2, 1]
        for idx in range(xs, xe + 1):
            if s0 <= idx <= s1:
                continue
            value = image[idy, idx]
            if value < reject:
                continue
            if fixed:
                ox = (b0 + idx * mx[0] + FIX_HALF) >> FIX_BITS
                oy = (b1 + idx * mx[4] + FIX_HALF) >> FIX_BITS
                oz = (b2 + idx * mx[8] + FIX_HALF) >> FIX_BITS
            else:
                ox = plus_round(d0 + idx * matrix[0, 0])
                oy = plus_round(d1 + idx * matrix[1, 0])
                oz = plus_round(d2 + idx * matrix[2, 0])
            if ox < 0 or oy < 0 or oz < 0 or ox >= nx or oy >= ny or oz >= nz:
                continue
            if compounding == MEAN:
                overflows += _mean_nn(vol, acc, oz, oy, ox, value, is_float)
            elif compounding == MAXIMUM:
                if vol[oz, oy, ox] < value:
                    vol[oz, oy, ox] = value
                if optimization == OPT_NONE:
                    a = np.int64(acc[oz, oy, ox]) + ACC_MULT
                    acc[oz, oy, ox] = a if a < ACC_MAX else ACC_MAX
                else:
                    acc[oz, oy, ox] = ACC_MULT
            else:
                vol[oz, oy, ox] = value
                if optimization == OPT_NONE:
                    a = np.int64(acc[oz, oy, ox]) + ACC_MULT
                    acc[oz, oy, ox] = a if a < ACC_MAX else ACC_MAX
                else:
                    acc[oz, oy, ox] = ACC_MULT
    return overflows


@numba.njit(cache=True)
def _splat_fixed(vol, acc, p0, p1, p2, value, compounding, is_float) -> int:  # noqa: C901 (one unrolled block: split, LINEAR ran 40 % slower)
    """PLUS's reverse trilinear interpolation in fixed point (``vtkTrilinearInterpolation<fixed, T>``)."""
    nz, ny, nx = vol.shape
    x0 = p0 >> FIX_BITS
    y0 = p1 >> FIX_BITS
    z0 = p2 >> FIX_BITS
    fx = p0 - (x0 << FIX_BITS)
    fy = p1 - (y0 << FIX_BITS)
    fz = p2 - (z0 << FIX_BITS)
    x1 = x0 + (1 if fx != 0 else 0)
    y1 = y0 + (1 if fy != 0 else 0)
    z1 = z0 + (1 if fz != 0 else 0)
    if x0 < 0 or y0 < 0 or z0 < 0 or x1 > nx - 1 or y1 > ny - 1 or z1 > nz - 1:
        return 0
    rx = FIX_ONE - fx
    ry = FIX_ONE - fy
    rz = FIX_ONE - fz
    ryrz = _fmul(ry, rz)
    ryfz = _fmul(ry, fz)
    fyrz = _fmul(fy, rz)
    fyfz = _fmul(fy, fz)
    overflows = 0
    for j in range(7, -1, -1):
        if j == 0:
            w, X, Y, Z = _fmul(rx, ryrz), x0, y0, z0
        elif j == 1:
            w, X, Y, Z = _fmul(rx, ryfz), x0, y0, z1
        elif j == 2:
            w, X, Y, Z = _fmul(rx, fyrz), x0, y1, z0
        elif j == 3:
            w, X, Y, Z = _fmul(rx, fyfz), x0, y1, z1
        elif j == 4:
            w, X, Y, Z = _fmul(fx, ryrz), x1, y0, z0
        elif j == 5:
            w, X, Y, Z = _fmul(fx, ryfz), x1, y0, z1
        elif j == 6:
            w, X, Y, Z = _fmul(fx, fyrz), x1, y1, z0
        else:
            w, X, Y, Z = _fmul(fx, fyfz), x1, y1, z1
        if w == 0:
            continue
        old_acc = np.int64(acc[Z, Y, X])
        a = old_acc << FIX_BITS
        if compounding == MAXIMUM:
            if w >= FIX_ONE // 8 and value > vol[Z, Y, X]:
                vol[Z, Y, X] = value
                a = w * ACC_MULT
        elif compounding == LATEST:
            if w >= FIX_ONE // 8:
                vol[Z, Y, X] = value
                a = w * ACC_MULT
        else:
            r = old_acc * (FIX_ONE // ACC_MULT)  # fixed(acc / 256.0), exact
            a = w + r
            if is_float:
                num = w * value + r * vol[Z, Y, X]
                vol[Z, Y, X] = _fix(num / a) / FIX_ONE
            else:
                num = w * np.int64(value) + r * np.int64(vol[Z, Y, X])
                q = _fix(num / a)
                vol[Z, Y, X] = (q + FIX_HALF) >> FIX_BITS
            a = a * ACC_MULT
        if a > (ACC_THRESHOLD << FIX_BITS) and old_acc <= ACC_THRESHOLD:
            overflows += 1
        acc[Z, Y, X] = ACC_MAX if a >= (ACC_MAX << FIX_BITS) else (a + FIX_HALF) >> FIX_BITS
    return overflows


@numba.njit(cache=True)
def _splat_float(vol, acc, p0, p1, p2, value, compounding, is_float) -> int:  # noqa: C901 (one unrolled block: split, LINEAR ran 40 % slower)
    """The same in doubles (``vtkTrilinearInterpolation<double, T>``, Optimization PARTIAL / NONE)."""
    nz, ny, nx = vol.shape
    x0 = plus_floor(p0)
    y0 = plus_floor(p1)
    z0 = plus_floor(p2)
    fx = p0 - x0
    fy = p1 - y0
    fz = p2 - z0
    x1 = x0 + (1 if fx != 0 else 0)
    y1 = y0 + (1 if fy != 0 else 0)
    z1 = z0 + (1 if fz != 0 else 0)
    if x0 < 0 or y0 < 0 or z0 < 0 or x1 > nx - 1 or y1 > ny - 1 or z1 > nz - 1:
        return 0
    rx = 1.0 - fx
    ry = 1.0 - fy
    rz = 1.0 - fz
    ryrz = ry * rz
    ryfz = ry * fz
    fyrz = fy * rz
    fyfz = fy * fz
    overflows = 0
    for j in range(7, -1, -1):
        if j == 0:
            w, X, Y, Z = rx * ryrz, x0, y0, z0
        elif j == 1:
            w, X, Y, Z = rx * ryfz, x0, y0, z1
        elif j == 2:
            w, X, Y, Z = rx * fyrz, x0, y1, z0
        elif j == 3:
            w, X, Y, Z = rx * fyfz, x0, y1, z1
        elif j == 4:
            w, X, Y, Z = fx * ryrz, x1, y0, z0
        elif j == 5:
            w, X, Y, Z = fx * ryfz, x1, y0, z1
        elif j == 6:
            w, X, Y, Z = fx * fyrz, x1, y1, z0
        else:
            w, X, Y, Z = fx * fyfz, x1, y1, z1
        if w == 0:
            continue
        old_acc = np.int64(acc[Z, Y, X])
        a = float(old_acc)
        if compounding == MAXIMUM:
            if w >= 0.125 and value > vol[Z, Y, X]:
                vol[Z, Y, X] = value
                a = w * ACC_MULT
        elif compounding == LATEST:
            if w >= 0.125:
                vol[Z, Y, X] = value
                a = w * ACC_MULT
        else:
            r = old_acc / float(ACC_MULT)
            a = w + r
            v = (w * value + r * vol[Z, Y, X]) / a
            if is_float:
                vol[Z, Y, X] = v
            else:
                vol[Z, Y, X] = plus_round(v)
            a = a * ACC_MULT
        if a > ACC_THRESHOLD and old_acc <= ACC_THRESHOLD:
            overflows += 1
        acc[Z, Y, X] = ACC_MAX if a >= ACC_MAX else plus_round(a)
    return overflows


@numba.njit(cache=True)
def paste_linear(image, vol, acc, matrix, spans, mode) -> int:
    """Trilinear ("LINEAR") pasting of one frame; arguments as :func:`paste_nearest`."""
    optimization, compounding, reject, is_float = mode
    rows = image.shape[0]
    overflows = 0
    fixed = optimization == OPT_FULL
    mx = fixed_matrix(matrix)
    for idy in range(rows):
        xs, xe, s0, s1 = spans[idy, 0], spans[idy, 1], spans[idy, 2], spans[idy, 3]
        if xs > xe:
            continue
        if fixed:
            b0 = mx[3] + idy * mx[1]
            b1 = mx[7] + idy * mx[5]
            b2 = mx[11] + idy * mx[9]
        else:
            d0 = (matrix[0, 3] + 0.0) + idy * matrix[0, 1]
            d1 = (matrix[1, 3] + 0.0) + idy * matrix[1, 1]
            d2 = (matrix[2, 3] + 0.0) + idy * matrix[2, 1]
        for idx in range(xs, xe + 1):
            if s0 <= idx <= s1:
                continue
            value = image[idy, idx]
            if value < reject:
                continue
            if fixed:
                overflows += _splat_fixed(
                    vol, acc, b0 + idx * mx[0], b1 + idx * mx[4], b2 + idx * mx[8], value, compounding, is_float
                )
            else:
                overflows += _splat_float(
                    vol, acc, d0 + idx * matrix[0, 0], d1 + idx * matrix[1, 0], d2 + idx * matrix[2, 0], value,
                    compounding, is_float,
                )
    return overflows
