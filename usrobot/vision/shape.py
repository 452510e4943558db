"""Fused sections of any shape: a learnt template of each wire section, and the two-template fit.

While the sections are apart, each one's soft mask (the sub-pixel weights the extractor gives its pixels)
is resampled on a grid centred on its measured centroid and averaged over frames: the template holds the
section's size, aspect, tails and wings as they are, so nothing assumes a disk. When the sections fuse, the
fused blob's soft mask is fitted by ``max(T1(x - p1), T2(x - p2))`` (the union of the two sections, which
is what thresholding a max- or near-max-composite image gives) by Gauss-Newton. The unknowns are the
midpoint ``m`` and the separation ``s = p2 - p1 = sign * rho * e + tau * e_perp``: ``e`` is the direction
along which the separation lies near the crossing (from the servo's wire estimates, else learnt while
apart), ``tau`` has a Gaussian prior of ``direction_sigma_px``, ``rho`` a weak one about its predicted
value (it decides only where the image does not: a small section hidden inside a large one), and
``sign`` (which section is wire 1) is given by the caller from the predicted motion: the image of two
like sections cannot tell it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

MARGIN_PX = 3  # template and fit windows: this much around the blob's box
_EMA_MIN = 0.2  # newest observation's weight in a template once it has seen 5 frames
_ECHO_ROOM = 0.75  # template window below the blob: this share of its height more (reverberation echo)
_MATURE_FRAMES = 5  # a template seen in this many frames outlives as many odd frames in a row
_RHO_MIN_PX = 0.02  # |s| is kept above this so the side (the labels) stays defined
_STEP_TOL_PX = 0.01  # Gauss-Newton stops when no parameter moves more than this
_MAX_STEP_PX = 2.0  # and never moves one more than this in an iteration (trust region)
_RING = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, slots=True)
class SectionTemplate:
    """Learnt soft mask of one section (float32 weights in [0, 1]).

    Grid pixel ``(i, j)`` is at ``centroid + (i - ci, j - cj)`` with ``(ci, cj) = ((h - 1) / 2, (w - 1) / 2)``.
    """

    weights: np.ndarray  # (h, w) float32
    frames: int
    level: float  # gray level and ramp of the soft weights (``soft_weights``) the template was learnt with
    ramp: float
    misfits: int = 0  # separated frames in a row whose section did not fit the grid

    @property
    def shape(self) -> tuple[int, int]:
        return self.weights.shape[0], self.weights.shape[1]

    @property
    def mass_offset(self) -> np.ndarray:
        """Centroid of the template's weights relative to its reference point (tails pull it down)."""
        t = self.weights
        total = float(t.sum())
        h, w = t.shape
        rows = float(t.sum(axis=1) @ np.arange(h)) / total - (h - 1) / 2
        cols = float(t.sum(axis=0) @ np.arange(w)) / total - (w - 1) / 2
        return np.array([rows, cols])


def soft_weights(gray: np.ndarray, level: float, ramp: float) -> np.ndarray:
    """Sub-pixel weights of a gray window (float32; ``ramp`` 0: binary).

    ``clip(0.5 + (v - level) / ramp, 0, 1)`` on the pixels above ``level`` and their 8 neighbours, 0 elsewhere."""
    on = (gray > level).view(np.uint8)
    if ramp <= 0.0:
        return on.astype(np.float32)
    wts = gray.astype(np.float32)
    wts -= np.float32(level)
    wts /= np.float32(ramp)
    wts += np.float32(0.5)
    np.maximum(wts, 0.0, out=wts)  # np.clip(wts, 0, 1) without its per-call overhead (no NaN here)
    np.minimum(wts, 1.0, out=wts)
    wts *= cv2.dilate(on, _RING)
    return wts


def reference(old: SectionTemplate | None, level: float, ramp: float) -> tuple[float, float]:
    """Soft-weight level and ramp of a template update: this frame's, averaged with the template's."""
    if old is None:
        return level, ramp
    a = max(1.0 / (old.frames + 1), _EMA_MIN)
    return (1.0 - a) * old.level + a * level, (1.0 - a) * old.ramp + a * ramp


def window(center_rc: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer window (row0, row1, col0, col1) of ``size`` whose grid center is nearest ``center_rc``."""
    h, w = size
    r0 = round(float(center_rc[0]) - (h - 1) / 2)
    c0 = round(float(center_rc[1]) - (w - 1) / 2)
    return r0, r0 + h, c0, c0 + w


def template_size(box_hw: tuple[int, int], center_in_box: np.ndarray) -> tuple[int, int]:
    """Odd template size covering a blob box of ``box_hw`` around its centroid, plus the margin.

    Below it, three quarters of its height more: room for a reverberation echo, attached or not."""
    h, w = box_hw
    half_r = max(center_in_box[0], h - 1 - center_in_box[0] + _ECHO_ROOM * h) + MARGIN_PX
    half_c = max(center_in_box[1], w - 1 - center_in_box[1]) + MARGIN_PX
    return 2 * math.ceil(half_r) + 1, 2 * math.ceil(half_c) + 1


def learn(
    old: SectionTemplate | None,
    gray: np.ndarray,
    origin: tuple[int, int],
    centroid: np.ndarray,
    ref: tuple[float, float],
) -> SectionTemplate:
    """Update (or start) a template from one separated frame.

    ``gray`` is a window of the frame starting at pixel ``origin`` (row, col) that holds the section and
    nothing of the other one; ``centroid`` is the section's measured point in frame pixels; ``ref`` the
    (level, ramp) of the soft weights (``reference``), the same for the fused frames it will be fitted to.
    """
    weights = soft_weights(gray, *ref)
    size = old.shape if old is not None else weights.shape
    ci, cj = (size[0] - 1) / 2, (size[1] - 1) / 2
    # grid (i, j) samples the window at centroid - origin + (i - ci, j - cj)
    shift = np.float32(centroid[1] - origin[1] - cj), np.float32(centroid[0] - origin[0] - ci)
    m = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]], np.float32)
    obs = cv2.warpAffine(
        weights, m, (size[1], size[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0.0
    )
    if old is None:
        t, frames = obs, 1
    else:
        frames = old.frames + 1
        a = max(1.0 / frames, _EMA_MIN)
        t = (1.0 - a) * old.weights + a * obs
    return SectionTemplate(t, frames, ref[0], ref[1])


def fits_template(old: SectionTemplate | None, size: tuple[int, int]) -> bool:
    """The current template's grid still holds a section that needs ``size``.

    Noise-grown boxes are not a new section: 15 % and the margin of slack."""
    return old is not None and all(o >= n - MARGIN_PX - 0.15 * n for o, n in zip(old.shape, size, strict=True))


def misfit(old: SectionTemplate) -> SectionTemplate | None:
    """A separated frame whose section does not fit ``old``: keep ``old``, or drop it when that persists.

    One odd frame, such as a box grown by a touching echo, must not replace what many frames learnt."""
    if old.frames < _MATURE_FRAMES or old.misfits + 1 >= _MATURE_FRAMES:
        return None
    return replace(old, misfits=old.misfits + 1)


@dataclass(frozen=True, slots=True)
class PairFit:
    """Result of the two-template fit: the points (wire 1, wire 2), the residual and the work done."""

    points: np.ndarray  # (2, 2) frame pixels (row, col)
    rms: float  # RMS of the soft-mask residual over the fit window
    iterations: int


@dataclass(frozen=True, slots=True)
class FitSetup:
    """Inputs of ``fit_pair`` besides the observation: templates, start point and the separation prior."""

    templates: tuple[SectionTemplate, SectionTemplate]
    mid: np.ndarray  # start midpoint (row, col), frame pixels
    rho: float  # start |s| along ``direction``
    sign: float  # +1: P2 - P1 points along ``direction``; -1: against it
    direction: np.ndarray  # unit (row, col)
    direction_sigma_px: float  # prior std of the separation across ``direction``; inf = free
    rho_sigma_px: float = math.inf  # prior std of ``rho`` about ``rho_prior``: what holds a hidden section
    rho_prior: float = 0.0
    max_iter: int = 8


def fit_pair(obs: np.ndarray, origin: tuple[int, int], setup: FitSetup) -> PairFit:
    """Gauss-Newton fit of ``max(T1(x - p1), T2(x - p2))`` to the soft weights ``obs`` (window at ``origin``).

    Unknowns ``theta = (m_row, m_col, rho, tau)``; ``p1,2 = m -+ s / 2``, ``s = sign rho e + tau f``.
    """
    e = (float(setup.direction[0]), float(setup.direction[1]))
    f = (-e[1], e[0])
    theta = np.array([setup.mid[0], setup.mid[1], max(setup.rho, _RHO_MIN_PX), 0.0])
    prior = 0.0 if not math.isfinite(setup.direction_sigma_px) else 1.0 / setup.direction_sigma_px**2
    rho_prior = 0.0 if not math.isfinite(setup.rho_sigma_px) else 1.0 / setup.rho_sigma_px**2
    rho0 = setup.rho_prior
    planes = np.empty((5, *obs.shape), np.float32)  # q_row, q_col, h q_row, h q_col, residual
    flat = planes.reshape(5, -1)
    rms, done = math.inf, 0
    last = theta.copy()
    step = np.zeros(4)
    while done < setup.max_iter:
        done += 1
        _model(theta, setup, obs, origin, planes)
        new_rms = math.sqrt(max(float(flat[4] @ flat[4]), 0.0) / flat.shape[1])
        if new_rms > rms * (1.0 + 1e-4) and done < setup.max_iter:
            theta = last + 0.5 * (theta - last)  # the step made it worse: go half as far and look again
            step *= 0.5
            if float(np.abs(step).max()) < _STEP_TOL_PX:
                theta = last
                break
            continue
        rms = new_rms
        gram = (flat[:4] @ flat.T).tolist()  # (4, 5): rows q_r, q_c, h q_r, h q_c against all five
        hess, rhs = _normal_equations(gram, e, f, setup.sign)
        hess[3, 3] += prior
        rhs[3] -= prior * theta[3]
        hess[2, 2] += rho_prior
        rhs[2] -= rho_prior * (theta[2] - rho0)
        try:
            step = np.linalg.solve(hess, rhs)
        except np.linalg.LinAlgError:
            break
        n = float(np.abs(step).max())
        if n > _MAX_STEP_PX:  # a trust region: a near-singular direction must not throw a template away
            step *= _MAX_STEP_PX / n
        last = theta.copy()
        theta = theta + step
        theta[2] = max(theta[2], _RHO_MIN_PX)
        if n < _STEP_TOL_PX:
            break
    s = setup.sign * theta[2] * np.asarray(e) + theta[3] * np.asarray(f)
    return PairFit(np.array([theta[:2] - 0.5 * s, theta[:2] + 0.5 * s]), rms, done)


def _normal_equations(
    gram: list[list[float]], e: tuple[float, float], f: tuple[float, float], sign: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton normal equations from the Gram rows of (q, h q) against (q, h q, residual).

    ``q`` is the model's gradient at a pixel (that of the section winning the max) and ``h`` -1/2 where
    section 1 wins, +1/2 where section 2 does: dM/dm = -q, dM/drho = -sign h (q . e), dM/dtau = -h (q . f).
    As h^2 = 1/4 everywhere, the (rho, tau) block needs only q's own Gram matrix.
    """
    (qrr, qrc, hrr, hrc, rr), (_, qcc, hcr, hcc, rc), (_, _, _, _, hr), (_, _, _, _, hc) = gram
    er, ec = e
    fr, fc = f

    def quad(a: tuple[float, float], b: tuple[float, float]) -> float:
        return a[0] * b[0] * qrr + (a[0] * b[1] + a[1] * b[0]) * qrc + a[1] * b[1] * qcc

    m_rho = (sign * (hrr * er + hrc * ec), sign * (hcr * er + hcc * ec))
    m_tau = (hrr * fr + hrc * fc, hcr * fr + hcc * fc)
    rho_tau = 0.25 * sign * quad(e, f)
    d = 1e-6  # on the diagonal: keeps the system solvable where the image does not fix a parameter
    hess = np.array(
        [
            [qrr + d, qrc, m_rho[0], m_tau[0]],
            [qrc, qcc + d, m_rho[1], m_tau[1]],
            [m_rho[0], m_rho[1], 0.25 * quad(e, e) + d, rho_tau],
            [m_tau[0], m_tau[1], rho_tau, 0.25 * quad(f, f) + d],
        ]
    )
    rhs = np.array([-rr, -rc, -sign * (er * hr + ec * hc), -(fr * hr + fc * hc)])
    return hess, rhs


def _model(
    theta: np.ndarray, setup: FitSetup, obs: np.ndarray, origin: tuple[int, int], planes: np.ndarray
) -> None:
    """Fill ``planes`` with the model's gradient, its weighted gradient and the residual, per window pixel.

    The gradient ``q`` of the model ``max(T1, T2)``, ``h q`` (h = -1/2 where section 1 wins, +1/2 where section 2
    does) and the residual ``obs - max``."""
    er, ec = float(setup.direction[0]), float(setup.direction[1])
    m_r, m_c, rho, tau = theta.tolist()
    k = setup.sign * rho
    s_r, s_c = k * er + tau * -ec, k * ec + tau * er  # s = sign rho e + tau f, f = (-e_col, e_row)
    a = _place(setup.templates[0], (m_r - 0.5 * s_r, m_c - 0.5 * s_c), obs.shape, origin)
    b = _place(setup.templates[1], (m_r + 0.5 * s_r, m_c + 0.5 * s_c), obs.shape, origin)
    model = np.maximum(a, b)
    cv2.Sobel(model, cv2.CV_32F, 0, 1, dst=planes[0], ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    cv2.Sobel(model, cv2.CV_32F, 1, 0, dst=planes[1], ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    half = (b > a).astype(np.float32)  # np.where with scalars is ~20x slower here
    half -= np.float32(0.5)
    np.multiply(planes[0], half, out=planes[2])
    np.multiply(planes[1], half, out=planes[3])
    np.subtract(obs, model, out=planes[4])


def _place(
    t: SectionTemplate, point: tuple[float, float], shape: tuple[int, int], origin: tuple[int, int]
) -> np.ndarray:
    """The template's weights with its reference point at frame ``point``, sampled on the window's pixels."""
    h, w = t.shape
    # window pixel (r, c) samples the template grid at (r + origin - point + center)
    m = np.array(
        [
            [1.0, 0.0, origin[1] - point[1] + (w - 1) / 2],
            [0.0, 1.0, origin[0] - point[0] + (h - 1) / 2],
        ],
        np.float32,
    )
    return cv2.warpAffine(
        t.weights, m, (shape[1], shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0.0
    )
