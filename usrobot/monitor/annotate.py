"""Overlays of the live and offline views, drawn into the frame with OpenCV before JPEG encoding.

Points arrive in the paper's ``(row, col)`` pixels; OpenCV draws at ``(x=col, y=row)``: ``cv_point`` is the one
place that converts. Coordinates are drawn sub-pixel (``shift``), so a section is marked where it was found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

_SHIFT = 4  # fractional bits of OpenCV's drawing coordinates: 1/16 px
_ONE = 1 << _SHIFT
#: BGR colours of the overlays (the B-mode image is gray, so any saturated colour is an overlay)
P1_BGR = (40, 40, 255)  # red
P2_BGR = (255, 160, 0)  # blue
TARGET_BGR = (0, 230, 255)  # yellow
ROI_BGR = (80, 200, 80)  # green
STATE_BGR = {"separated": (80, 200, 80), "fused": (0, 165, 255), "joined": (0, 165, 255), "lost": (40, 40, 255)}
#: elevation travel (m) over which a wire's trace is drawn: where the section slides when the plane moves +-10 mm
TRACE_ELEVATION_M = 10e-3


def cv_point(rc: np.ndarray | tuple[float, float]) -> tuple[int, int]:
    """``(row, col)`` pixel -> OpenCV ``(x, y)`` in fixed point (``shift=_SHIFT``)."""
    return round(float(rc[1]) * _ONE), round(float(rc[0]) * _ONE)


@dataclass
class Overlay:
    """What is drawn over one frame.

    Pixels are ``(row, col)`` of the full-size frame; ``stride`` is the decimation of the image handed over (1: full
    size), the overlays are scaled to it."""

    points_px: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    n_found: int = 0
    state: str = ""
    target_px: np.ndarray | None = None
    roi: tuple[int, int, int, int] | None = None
    u_probe: np.ndarray | None = None  # (2, 3) estimated wire directions in the probe frame
    scales_m_per_px: np.ndarray | None = None  # (Sx, Sy) the servo uses
    lines: tuple[str, ...] = ()  # text lines at the bottom left
    stride: int = 1


def wire_traces_px(points_px: np.ndarray, u_probe: np.ndarray, scales: np.ndarray, travel_m: float) -> np.ndarray:
    """Segments ``(2, 2, 2)`` [wire][end][row, col] along which each section slides as the plane moves.

    The image plane moves by ``+-travel_m`` along its normal (z): a wire of probe-frame direction ``u`` crosses the
    moved plane ``dz (ux/uz, uy/uz)`` metres away, i.e. ``dz (ux/uz/Sx, uy/uz/Sy)`` pixels (x along the rows)."""
    out = np.full((2, 2, 2), np.nan)
    for k in range(2):
        u = u_probe[k]
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(points_px[k]))) or abs(u[2]) < 1e-3:
            continue
        step = travel_m * np.array([u[0] / u[2] / scales[0], u[1] / u[2] / scales[1]])
        out[k] = points_px[k] - step, points_px[k] + step
    return out


def _text(img: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int], scale: float = 0.5) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def draw(gray: np.ndarray, ov: Overlay) -> np.ndarray:
    """A BGR copy of ``gray`` (2-D uint8) with the overlays: ROI, target, wire traces, P1 / P2, state, text."""
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    s = 1.0 / ov.stride
    aa = cv2.LINE_AA
    if ov.roi is not None and ov.roi[1] > ov.roi[0] and ov.roi[3] > ov.roi[2]:
        r0, r1, c0, c1 = ov.roi
        cv2.rectangle(img, cv_point((r0 * s, c0 * s)), cv_point(((r1 - 1) * s, (c1 - 1) * s)), ROI_BGR, 1, aa, _SHIFT)
    if ov.target_px is not None and np.all(np.isfinite(ov.target_px)):
        t = ov.target_px * s
        for d in ((0, 9), (9, 0)):
            a, b = t - d, t + np.array(d)
            cv2.line(img, cv_point(a), cv_point(b), TARGET_BGR, 1, aa, _SHIFT)
        cv2.circle(img, cv_point(t), 5 * _ONE, TARGET_BGR, 1, aa, _SHIFT)
        _text(img, "target", (round(t[1]) - 54, round(t[0]) + 4), TARGET_BGR, 0.4)
    pts = np.asarray(ov.points_px, dtype=float) * s
    colors = (P1_BGR, P2_BGR)
    if ov.u_probe is not None and ov.scales_m_per_px is not None and ov.state != "lost":
        traces = wire_traces_px(ov.points_px, ov.u_probe, ov.scales_m_per_px, TRACE_ELEVATION_M) * s
        for k in range(2):
            if np.all(np.isfinite(traces[k])):
                cv2.line(img, cv_point(traces[k][0]), cv_point(traces[k][1]), colors[k], 1, aa, _SHIFT)
    if ov.state != "lost":
        same = bool(np.all(np.isfinite(pts)) and math.hypot(*(pts[0] - pts[1])) < 6)
        for k, name in enumerate(("P1", "P2")):
            p = pts[k]
            if not np.all(np.isfinite(p)):
                continue
            radius = 7 if same and k == 0 else 4  # fused: P1's ring around P2's, so both stay visible
            cv2.circle(img, cv_point(p), radius * _ONE, colors[k], 2, aa, _SHIFT)
            dx, dy = (8, -6) if k == 0 or not same else (8, 14)  # fused: the labels one above the other
            _text(img, name, (round(p[1]) + dx, round(p[0]) + dy), colors[k])
    if ov.state:
        _text(img, ov.state.upper(), (8, 20), STATE_BGR.get(ov.state, (255, 255, 255)), 0.6)
    h = img.shape[0]
    for i, line in enumerate(reversed(ov.lines)):
        _text(img, line, (8, h - 10 - 18 * i), (235, 235, 235), 0.45)
    return img


def encode_jpeg(bgr: np.ndarray, quality: int = 80) -> bytes:
    """JPEG bytes of a BGR image (OpenCV's libjpeg)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
