"""Cross-wire feature extraction of paper section IV: the two wire-section points P1, P2 of a B-mode frame.

Threshold -> binary closing -> connected components -> two blobs give their centers of mass. One blob is
two fused sections only when two sections were seen apart and tracked into it (``previous`` holds both);
without that history one blob is one section (``n_found`` 1). Fused sections are fitted with the templates
of the two sections learnt while they were apart (``shape``), or, before any template is learnt, split by
k-means and corrected with the truncated-disk model of the paper (``fusion``). Points are ``(row, col)``
pixels, pixel centers on integer coordinates. Identity and the learnt shapes are kept across frames in a
``TrackState`` (a ``SectionTracker`` holds it; ``res = extract_points(img, previous=res)`` chains results); a
servo adds what it predicts for the frame (``prediction``: eq. (3) motion of the points, direction of the
separation from the wire estimates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from usrobot.vision import shape
from usrobot.vision.fusion import solve_fused
from usrobot.vision.params import VisionParams
from usrobot.vision.shape import FitSetup, SectionTemplate
from usrobot.vision.tracking import (
    LEARN_SEP_PX,
    SectionPrediction,
    Tracking,
    fit_direction,
    start_tracking,
    update_direction,
    update_track,
)

_NAN2 = np.full((2, 2), np.nan)
_ZERO2 = np.zeros((2, 2))
_DEGENERATE_SEP_PX = 0.25  # below this the two points are one: the velocity memory is carried over
_ASPECT_EMA = 0.3  # weight of a new separated-frame observation in the learnt section aspect
_VELOCITY_EMA = 0.3  # weight of the newest displacement in the velocity: a noisy fused frame must not fake a crossing
_LEARN_GAP_PX = 5  # templates are learnt while the two blobs are at least this far apart
_RHO_START_PX = 0.3  # template fit: |P2 - P1| starts at least here (from ~0 it can stay on the kink at 0)
_RHO_PRIOR_SIGMA_PX = 5.0  # template fit: weak prior of |P2 - P1| at the tracker's prediction (a hidden section)
_Templates = tuple[SectionTemplate | None, SectionTemplate | None]
_RING = np.ones((3, 3), np.uint8)
#: A separated section's centre is measured at the peak-fraction level, this far around its blob (px), where
#: detection needed a higher level to stay above the speckle (the echo below a section starts ~3 px beyond its
#: blob); a centre that moves more than ``_CENTROID_MAX_SHIFT_PX`` reached something else (an echo, speckle)
#: and is not used: the level's lift it corrects is under 0.4 px
_CENTROID_GROW_PX = 2
_CENTROID_MAX_SHIFT_PX = 1.0


@dataclass(frozen=True, slots=True)
class Diagnostics:
    """What the extractor saw and did; fused-model lengths are in row pixels with columns divided by aspect."""

    threshold: float = math.nan
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)  # searched region (row0, row1, col0, col1), end exclusive
    n_blobs: int = 0  # blobs within [min_area_px, max_area_px]
    dropped: int = 0  # blobs seen but not used as sections
    areas_px: tuple[float, ...] = ()  # areas of the kept blobs, or of the two k-means halves when fused
    r_px: float = math.nan
    d_c_px: float = math.nan
    d_m_px: float = math.nan
    aspect: float = 1.0  # section width / height used for the fused model
    solver: str = ""  # fused: "template" or the k-means + d_c solver's status
    fit_rms: float = math.nan  # template fit: RMS of the soft-mask residual
    fit_iterations: int = 0
    full_frame_retry: bool = False
    note: str = ""


@dataclass(frozen=True, slots=True)
class TrackState:
    """What the extractor knows of the two sections before a frame.

    Where they were (``points_px``, P1 and P2), their velocity (px per frame), the learnt section aspect, the
    templates (the learnt look of wire 1 and wire 2), the direction of P2 - P1 seen while apart (unit (row, col),
    sign free) and the track (filtered P2 - P1 and its per-frame drift, rows)."""

    points_px: np.ndarray
    velocity_px: np.ndarray
    learnt_aspect: float = math.nan
    templates: _Templates = (None, None)
    direction: np.ndarray | None = None
    track: np.ndarray | None = None

    def at_rest(self) -> TrackState:
        """The same state with its motion memory cleared (the probe stopped, or moved away and back)."""
        track = None if self.track is None else np.stack([self.track[0], np.zeros(2)])
        return replace(self, velocity_px=np.zeros((2, 2)), track=track)

    def swapped(self) -> TrackState:
        """The same state with P1 and P2 (and what is known of each) exchanged."""
        return replace(
            self,
            points_px=self.points_px[::-1].copy(),
            velocity_px=self.velocity_px[::-1].copy(),
            templates=(self.templates[1], self.templates[0]),
            track=None if self.track is None else -self.track,
        )


@dataclass(frozen=True, slots=True)
class PointsResult:
    """Extracted P1, P2 and diagnostics, with the state the next frame's extraction would start from.

    ``points_px``: P1 and P2 as rows, each ``(row, col)``, NaN when not found; ``state``: what the next frame's
    extraction starts from, when it follows this one."""

    points_px: np.ndarray
    n_found: int
    fused: bool
    method: str  # "components", "template" / "kmeans_dc" / "kmeans" / "centroid" (fused), "single", "none", ...
    diagnostics: Diagnostics
    state: TrackState

    @property
    def distance_px(self) -> float:
        """Distance between P1 and P2 in pixels (NaN unless both are found)."""
        return float(np.hypot(*(self.points_px[1] - self.points_px[0]))) if self.n_found == 2 else math.nan


@dataclass(slots=True)
class _Blob:
    label: int
    area: int
    center: np.ndarray  # binary center of mass (row, col), full-image coordinates
    box: tuple[int, int, int, int]  # (row0, row1, col0, col1) in region coordinates, end exclusive


@dataclass(slots=True)
class _Previous:
    points: np.ndarray  # (2, 2), NaN rows for unknown
    predicted: np.ndarray  # the caller's prediction when given, else constant velocity
    velocity: np.ndarray
    learnt_aspect: float
    valid: np.ndarray  # (2,) bool: which previous points are known
    both: bool
    templates: _Templates
    tracking: Tracking
    chained: bool = True  # the caller passes whole results (a (2, 2) array cannot carry templates)


@dataclass(slots=True)
class _Region:
    """The searched part of the frame with its labels and threshold."""

    image: np.ndarray
    labels: np.ndarray  # 0 away from the foreground's box, where nothing is labelled
    origin: tuple[int, int]
    frame_shape: tuple[int, int]
    level: float
    #: where separated sections' centres are measured (<= ``level``): the peak-fraction level of ``auto``
    centroid_level: float

    def touches_cut_edge(self, blob: _Blob) -> bool:
        """The blob reaches an ROI edge that is not also an image edge (so it may be cut)."""
        r0, r1, c0, c1 = blob.box
        h, w = self.labels.shape
        o_r, o_c = self.origin
        return (
            (r0 == 0 and o_r > 0)
            or (c0 == 0 and o_c > 0)
            or (r1 == h and o_r + h < self.frame_shape[0])
            or (c1 == w and o_c + w < self.frame_shape[1])
        )


def _frame_coords(rows: np.ndarray, cols: np.ndarray, row0: int, col0: int) -> np.ndarray:
    """(N, 2) float64 frame coordinates (row, col) of window pixels ``rows``, ``cols`` at offset (row0, col0)."""
    xy = np.empty((rows.size, 2))
    np.add(rows, row0, out=xy[:, 0])
    np.add(cols, col0, out=xy[:, 1])
    return xy


def _clip01(wts: np.ndarray) -> None:
    """``np.clip(wts, 0, 1)`` in place, without its per-call overhead (no NaN here: the same values)."""
    np.maximum(wts, 0.0, out=wts)
    np.minimum(wts, 1.0, out=wts)


def _gap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> int:
    """Pixels between two boxes (row0, row1, col0, col1) along the axis they are apart on; 0 if they overlap."""
    return max(b[0] - a[1], a[0] - b[1], b[2] - a[3], a[2] - b[3], 0)


def _check_image(image: object) -> np.ndarray:
    """Reject what OpenCV would choke on, with a message that says what to pass instead."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        hint = " (convert color frames with cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))" if image.ndim == 3 else ""
        raise ValueError(f"image must be 2-D grayscale, got shape {image.shape}{hint}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.size == 0:
        raise ValueError(f"image is empty, shape {image.shape}")
    return image


def _check_prediction(prediction: SectionPrediction | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The caller's predicted points ((2, 2) or None) and unit separation direction ((2,) or None)."""
    if prediction is None:
        return None, None
    points = direction = None
    if prediction.points_px is not None:
        points = np.asarray(prediction.points_px, dtype=np.float64)
        if points.shape != (2, 2):
            raise ValueError(f"prediction.points_px must be a (2, 2) array of (row, col), got {points.shape}")
    if prediction.separation_dir_px is not None:
        d = np.asarray(prediction.separation_dir_px, dtype=np.float64).reshape(-1)
        n = float(np.hypot(*d)) if d.shape == (2,) else math.nan
        if not (n > 0.0 and math.isfinite(n)):
            raise ValueError(f"prediction.separation_dir_px must be a finite nonzero (2,) vector, got {d.tolist()}")
        direction = d / n
    return points, direction


def _unpack_previous(
    previous: PointsResult | TrackState | np.ndarray | None,
    predict: bool,
    pred_points: np.ndarray | None,
    pred_direction: np.ndarray | None,
) -> _Previous | None:
    """Normalize ``previous`` (a result, a (2, 2) array or None) and predict this frame's points."""
    if previous is None:
        return None
    templates: _Templates = (None, None)
    direction = track = None
    chained = isinstance(previous, PointsResult | TrackState)
    if isinstance(previous, PointsResult):
        previous = previous.state
    if isinstance(previous, TrackState):
        pts, vel, aspect = previous.points_px, previous.velocity_px, previous.learnt_aspect
        templates, direction, track = previous.templates, previous.direction, previous.track
    else:
        pts = np.asarray(previous, dtype=np.float64)
        if pts.shape != (2, 2):
            raise ValueError(f"previous must be a PointsResult or a (2, 2) array of (row, col), got {pts.shape}")
        vel, aspect = _ZERO2, math.nan
    finite = np.isfinite(pts)
    valid = finite.all(axis=1)
    both = bool(valid.all())
    if not both:
        if not finite.any():
            return None
        pts = np.where(valid[:, None], pts, np.nan)
    vel = vel if predict and np.isfinite(vel).all() else _ZERO2
    predicted = pts + vel
    control = None
    if pred_points is not None:
        use = valid & np.isfinite(pred_points).all(axis=1)
        predicted = np.where(use[:, None], pred_points, predicted)
        if both and use.all():
            control = (pred_points[1] - pred_points[0]) - (pts[1] - pts[0])
    state = Tracking(direction=direction, prior_direction=pred_direction)
    if both:
        state = start_tracking(state, track, pts[1] - pts[0], vel[1] - vel[0], control)
    return _Previous(pts, predicted, vel, aspect, valid, both, templates, state, chained)


def _empty(prev: _Previous | None, info: dict, method: str, note: str) -> PointsResult:
    diag = Diagnostics(**info, note=note)
    pts = _NAN2.copy()
    if prev is None:
        return PointsResult(pts, 0, False, method, diag, TrackState(pts, _ZERO2.copy()))
    state = TrackState(pts, _ZERO2.copy(), prev.learnt_aspect, prev.templates, prev.tracking.direction,
                       prev.tracking.track)  # fmt: skip
    return PointsResult(pts, 0, False, method, diag, state)

def _peak(blob: _Blob, region: _Region) -> float:
    """Highest gray level on the blob's pixels."""
    r0, r1, c0, c1 = blob.box
    mask = (region.labels[r0:r1, c0:c1] == blob.label).view(np.uint8)
    return float(cv2.minMaxLoc(region.image[r0:r1, c0:c1], mask)[1])

def _without(region: _Region, box: tuple[int, int, int, int], other: _Blob) -> np.ndarray:
    """The gray window ``box`` with the other section's pixels (and a ring of MARGIN_PX) blacked out."""
    r0, r1, c0, c1 = box
    gray = region.image[r0:r1, c0:c1]
    o = other.box
    if o[0] >= r1 + shape.MARGIN_PX or o[1] + shape.MARGIN_PX <= r0 or o[2] >= c1 + shape.MARGIN_PX or (
        o[3] + shape.MARGIN_PX <= c0
    ):
        return gray  # the other section is not near this window
    mask = (region.labels[r0:r1, c0:c1] == other.label).view(np.uint8)
    k = 2 * shape.MARGIN_PX + 1
    mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
    return np.where(mask > 0, np.uint8(0), gray)

def _covers(blob: _Blob, region: _Region, pts: np.ndarray) -> bool:
    """Both predicted points fall on this blob's pixels: the sections are (still) fused."""
    h, w = region.labels.shape
    for row, col in pts:
        r, c = round(row) - region.origin[0], round(col) - region.origin[1]
        if not (0 <= r < h and 0 <= c < w) or region.labels[r, c] != blob.label:
            return False
    return True

def _both_at(mid: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Both points at ``mid`` (given in aspect-scaled coordinates)."""
    return np.array([mid, mid]) / scale

def _initial_labels(xy: np.ndarray, prev: _Previous | None, scale: np.ndarray) -> np.ndarray | None:
    """Deterministic k-means seed: nearest predicted point, else the sign along the blob's major axis."""
    if xy.shape[0] < 2:
        return None
    if prev is not None and prev.both:
        s0, s1 = (prev.predicted * scale).astype(np.float32)
        lab = ((xy - 0.5 * (s0 + s1)) @ (s1 - s0) > 0.0).astype(np.int32)  # nearer s1 than s0
        if 0 < lab.sum() < lab.size:
            return lab.reshape(-1, 1)
    centered = xy - xy.mean(axis=0)
    _, vecs = np.linalg.eigh(centered.T @ centered)
    axis = vecs[:, -1] if (vecs[1, -1], vecs[0, -1]) > (0.0, 0.0) else -vecs[:, -1]  # toward +col, then +row
    lab = (centered @ axis > 0).astype(np.int32)
    if not 0 < lab.sum() < lab.size:
        lab = (np.arange(lab.size) >= lab.size // 2).astype(np.int32)
    return lab.reshape(-1, 1)

def _order(
    pts: np.ndarray, n_found: int, prev: _Previous | None, keep_order: bool
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Order the points so P1 stays wire 1 (nearest its predicted position); the new velocity; swapped?

    For two points only the sign of (P2 - P1) . (predicted P2 - predicted P1) matters, so a constant
    velocity (or the caller's) prediction carries the identity through a crossing where both coincide.
    ``keep_order``: the points come labelled already (the template fit takes the side from the prediction).
    """
    vel = _ZERO2.copy()
    if n_found == 1:
        out = _NAN2.copy()
        k = 0
        if prev is not None:
            d = np.hypot(*(prev.predicted - pts[0]).T)
            k = int(np.nanargmin(d)) if np.isfinite(d).any() else 0
        out[k] = pts[0]
        if prev is not None and prev.valid[k]:
            vel[k] = _VELOCITY_EMA * (out[k] - prev.points[k]) + (1 - _VELOCITY_EMA) * prev.velocity[k]
        return out, vel, False
    a, b = pts
    if keep_order:
        swap = False
    elif prev is not None and prev.both:
        swap = float(np.dot(b - a, prev.tracking.sep_predicted)) < 0.0
    elif prev is not None:
        k = int(np.flatnonzero(prev.valid)[0])
        b_closer = np.hypot(*(b - prev.points[k])) < np.hypot(*(a - prev.points[k]))
        swap = b_closer if k == 0 else not b_closer
    else:
        swap = (b[1], b[0]) < (a[1], a[0])  # no history: P1 is the left-most (then upper) section
    out = np.array([b, a]) if swap else np.array([a, b])
    if prev is not None and prev.both:
        s_old = math.hypot(*(prev.points[1] - prev.points[0]).tolist())
        s_new = math.hypot(*(out[1] - out[0]).tolist())
        if s_old < _DEGENERATE_SEP_PX and s_new < _DEGENERATE_SEP_PX:
            vel = prev.velocity.copy()  # both frames fully overlapped: keep the motion memory
        else:
            vel = _VELOCITY_EMA * (out - prev.points) + (1 - _VELOCITY_EMA) * prev.velocity
    return out, vel, swap


def _fit_templates(
    blob: _Blob, region: _Region, prev: _Previous, info: dict, direction_sigma_px: float
) -> np.ndarray | None:
    """Fit the two learnt templates to the fused blob; None when the fit does not hold.

    ``fused_direction_sigma_px``: the prior's spread of the separation's direction."""
    t1, t2 = prev.templates
    assert t1 is not None and t2 is not None
    pred_s = prev.tracking.sep_predicted
    e, sigma = fit_direction(prev.tracking, direction_sigma_px)
    along = float(e @ pred_s)
    sign = 1.0 if along >= 0.0 else -1.0
    h, w = region.labels.shape
    o_r, o_c = region.origin
    m = shape.MARGIN_PX
    box = [blob.box[0] - m, blob.box[1] + m, blob.box[2] - m, blob.box[3] + m]
    mid = prev.predicted.mean(axis=0)
    for t, point in ((t1, mid - 0.5 * along * e), (t2, mid + 0.5 * along * e)):
        # the templates where they are expected: their echoes and wings are in the window too
        wr0, wr1, wc0, wc1 = shape.window(point, t.shape)
        box = [min(box[0], wr0 - o_r), max(box[1], wr1 - o_r), min(box[2], wc0 - o_c), max(box[3], wc1 - o_c)]
    r0, r1, c0, c1 = max(box[0], 0), min(box[1], h), max(box[2], 0), min(box[3], w)
    obs = shape.soft_weights(region.image[r0:r1, c0:c1], 0.5 * (t1.level + t2.level), 0.5 * (t1.ramp + t2.ramp))
    total = float(obs.sum())
    if total <= 0.0:
        return None
    rows = float(obs.sum(axis=1) @ np.arange(r0, r1)) / total + o_r
    cols = float(obs.sum(axis=0) @ np.arange(c0, c1)) / total + o_c
    mid = np.array([rows, cols]) - 0.5 * (t1.mass_offset + t2.mass_offset)
    # start |s| at least _RHO_START_PX: from ~0 the fit can stay on the kink of max(T1, T2) at s = 0
    setup = FitSetup((t1, t2), mid, max(abs(along), _RHO_START_PX), sign, e, sigma, _RHO_PRIOR_SIGMA_PX, abs(along))
    fit = shape.fit_pair(obs, (r0 + o_r, c0 + o_c), setup)
    info.update(areas_px=(total,), solver="template", fit_rms=fit.rms, fit_iterations=fit.iterations)
    if not np.isfinite(fit.points).all():
        return None
    return fit.points


class PointExtractor:
    """Reusable extractor holding its work buffers, for the per-frame hot path of the servo loop."""

    def __init__(self, params: VisionParams | None = None) -> None:
        self.params = params or VisionParams()
        p = self.params
        k = p.close_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) if k > 1 else None
        self._criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, p.kmeans_max_iter, p.kmeans_eps_px)
        # the closing of a mask reaches at most this far beyond the mask's box (dilation, then erosion)
        self._close_pad = k + 2 if self._kernel is not None else 0
        self._capacity = 0
        self._dirty: tuple[int, int, int, int, int, int] | None = None  # labels written last: (h, w, box)
        self._ensure(576 * 768)

    def _ensure(self, n: int) -> None:
        if n > self._capacity:
            self._bin = np.empty(n, np.uint8)
            self._closed = np.empty(n, np.uint8)
            self._labels = np.zeros(n, np.int32)  # kept 0 outside the box last labelled (``_dirty``)
            self._dirty = None
            self._capacity = n

    def _labels_view(self, h: int, w: int) -> np.ndarray:
        """The (h, w) label buffer, all 0: the box the previous frame labelled is cleared (not the whole frame)."""
        if self._dirty is not None:
            dh, dw, r0, r1, c0, c1 = self._dirty
            self._labels[: dh * dw].reshape(dh, dw)[r0:r1, c0:c1] = 0
            self._dirty = None
        return self._labels[: h * w].reshape(h, w)

    def _closed_box(self, bin_img: np.ndarray) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
        """The box of the 0/1 mask ``bin_img`` that holds its closed foreground, and the closed mask on it.

        The box is (row0, row1, col0, col1); None when nothing is on.

        The closing and the labelling need only that box (a few percent of a frame): the foreground's box
        grown by what the closing can add (it dilates, then erodes) and started on even rows and columns, so
        that labelling it gives the labels of the whole mask (OpenCV's 8-connected labelling scans 2 x 2
        blocks and numbers the components in that scan order; 4-connected, in pixel order)."""
        nz = cv2.findNonZero(bin_img)
        if nz is None:
            return None
        h, w = bin_img.shape
        x, y, bw, bh = cv2.boundingRect(nz)
        pad = self._close_pad
        r0, c0 = max(y - pad, 0), max(x - pad, 0)
        r0, r1, c0, c1 = box = r0 - r0 % 2, min(y + bh + pad, h), c0 - c0 % 2, min(x + bw + pad, w)
        work = bin_img[r0:r1, c0:c1]
        if self._kernel is not None:
            closed = self._closed[: (r1 - r0) * (c1 - c0)].reshape(r1 - r0, c1 - c0)
            work = cv2.morphologyEx(work, cv2.MORPH_CLOSE, self._kernel, dst=closed)
        return box, work

    def __call__(
        self,
        image: np.ndarray,
        previous: PointsResult | TrackState | np.ndarray | None = None,
        prediction: SectionPrediction | None = None,
    ) -> PointsResult:
        """Extract P1, P2 from ``image`` (2-D uint8).

        ``previous`` keeps identity and the learnt shapes and places the ROI; ``prediction`` (optional) is what the
        servo expects of this frame."""
        image = _check_image(image)
        prev = _unpack_previous(previous, self.params.identity_predict, *_check_prediction(prediction))
        roi = self._roi(image.shape, prev)
        res, cut_edge = self._extract(image, roi, prev)
        if roi is not None and (res.n_found < 2 or cut_edge):
            res, _ = self._extract(image, None, prev, retry=True)  # lost or cut in the ROI: the whole frame
        return res

    def _roi(self, shape: tuple[int, ...], prev: _Previous | None) -> tuple[int, int, int, int] | None:
        """Box around the previous and predicted points plus the margin, or None for the full frame."""
        m = self.params.roi_margin_px
        if prev is None or m == 0 or not prev.both:
            return None  # nothing to follow, or a section is missing: search the whole frame
        (a, b), (c, d) = prev.points.tolist()  # both known, so the prediction is finite too
        (e, f), (g, h) = prev.predicted.tolist()
        r0 = max(math.floor(min(a, c, e, g)) - m, 0)
        r1 = min(math.ceil(max(a, c, e, g)) + m + 1, shape[0])
        c0 = max(math.floor(min(b, d, f, h)) - m, 0)
        c1 = min(math.ceil(max(b, d, f, h)) + m + 1, shape[1])
        if r1 - r0 < 2 or c1 - c0 < 2 or (r1 - r0) * (c1 - c0) >= shape[0] * shape[1]:
            return None
        return r0, r1, c0, c1

    def _threshold(self, region: np.ndarray, bin_img: np.ndarray) -> tuple[float, float]:
        """Binarize ``region`` into ``bin_img`` (0/1); the detection level and the centre level.

        The detection level: pixels above it are on; the centre level: where separated sections' centres are
        measured.

        ``auto``: the centre level is the peak-fraction term alone. Where the speckle term raised the detection
        level, a centroid at that level would move with the speckle: the sections' echo decays slower below the
        peak than above, so a higher cut lifts the centroid, which the calibration takes as a depth offset."""
        p = self.params
        if p.threshold_mode == "otsu":
            level, _ = cv2.threshold(region, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU, dst=bin_img)
            return float(level), float(level)
        if p.threshold_mode == "fixed":
            level = centre = float(p.threshold_level)
        else:
            hist = cv2.calcHist([region], [0], None, [256], [0, 256]).ravel()
            cum = np.cumsum(hist)
            n = float(cum[-1])
            # median, 90th percentile, and the peak: the highest level with peak_rank_px pixels at or above it
            # (cum[peak - 1] <= n - rank < cum[peak]; counts are integers, hence the + 0.5)
            p50, p90, peak = np.searchsorted(cum, (0.5 * n, 0.9 * n, n - min(p.peak_rank_px, n) + 0.5)).tolist()
            peak_term = max(p50 + p.threshold_peak_fraction * (peak - p50), float(p.threshold_min_level))
            level = float(min(math.floor(max(peak_term, p50 + p.threshold_noise_k * (p90 - p50))), 255))
            centre = float(min(math.floor(peak_term), 255))
        cv2.threshold(region, level, 1, cv2.THRESH_BINARY, dst=bin_img)
        return level, min(centre, level)

    def _extract(
        self,
        image: np.ndarray,
        roi: tuple[int, int, int, int] | None,
        prev: _Previous | None,
        retry: bool = False,
    ) -> tuple[PointsResult, bool]:
        """The points found in ``roi`` (None: the whole frame), and whether a kept blob touches a cut ROI edge."""
        p = self.params
        r0, r1, c0, c1 = roi if roi is not None else (0, image.shape[0], 0, image.shape[1])
        sub = image[r0:r1, c0:c1]
        h, w = sub.shape
        self._ensure(h * w)
        bin_img = self._bin[: h * w].reshape(h, w)
        level, centre_level = self._threshold(sub, bin_img)
        info: dict = {"threshold": level, "roi": (r0, r1, c0, c1), "full_frame_retry": retry}
        labels = self._labels_view(h, w)
        closed = self._closed_box(bin_img)
        if closed is None:  # nothing above the threshold
            blobs, n_blobs, n_big = [], 0, 0
        else:
            box, work = closed
            if cv2.countNonZero(work) > p.max_foreground_fraction * h * w:
                why = "too many pixels above threshold (noise or saturation)"
                return _empty(prev, info, "rejected", why), False
            blobs, n_blobs, n_big = self._components(work, labels, box, (r0, c0))
        info["n_blobs"] = n_blobs
        if not blobs:
            note = f"{n_big} blob(s) above max_area_px" if n_big else "no blob of min_area_px"
            return _empty(prev, info, "none", note), False
        region = _Region(sub, labels, (r0, c0), (image.shape[0], image.shape[1]), level, centre_level)
        return self._interpret(blobs, n_blobs, region, prev, info)

    def _components(
        self, work: np.ndarray, labels: np.ndarray, box: tuple[int, int, int, int], origin: tuple[int, int]
    ) -> tuple[list[_Blob], int, int]:
        """The two largest blobs within the area limits, their count, and the number of too-large blobs.

        ``work`` (the mask's ``box`` of the region, which holds all of its foreground) is labelled into
        ``labels`` (the region's): the labels and statistics of ``cv2.connectedComponentsWithStats`` on the whole
        region, at the cost of the box."""
        p = self.params
        b0, b1, b2, b3 = box
        self._dirty = (*labels.shape, *box)
        n, _, stats, centroids = cv2.connectedComponentsWithStats(
            work, labels=labels[b0:b1, b2:b3], connectivity=p.connectivity, ltype=cv2.CV_32S
        )
        if n < 2:
            return [], 0, 0
        areas = stats[:, cv2.CC_STAT_AREA].copy()
        areas[0] = 0
        ok = (areas >= p.min_area_px) & (areas <= p.max_area_px)
        n_blobs, n_big = int(np.count_nonzero(ok)), int(np.count_nonzero(areas > p.max_area_px))
        top = np.flatnonzero(ok)
        top = top[np.argsort(-areas[top], kind="stable")[:2]]
        blobs = []
        for i in top.tolist():
            x, y, w, h, area = stats[i].tolist()
            # OpenCV's centroid is the box coordinates' (integer) sum / area: the sum back, exactly, then the
            # mean of the region coordinates as the pixels' own (x + b2) would give it
            sum_c, sum_r = (round(v * area) for v in centroids[i].tolist())
            mean_c, mean_r = (sum_c + area * b2) / area, (sum_r + area * b0) / area
            center = np.array([mean_r + origin[0], mean_c + origin[1]])
            blobs.append(_Blob(i, area, center, (y + b0, y + b0 + h, x + b2, x + b2 + w)))
        return blobs, n_blobs, n_big

    def _interpret(
        self, blobs: list[_Blob], n_blobs: int, region: _Region, prev: _Previous | None, info: dict
    ) -> tuple[PointsResult, bool]:
        """Two separated sections, two fused ones or a single one; whether a kept blob touches a cut ROI edge."""
        p = self.params
        largest = blobs[0]
        tracked = prev is not None and prev.both  # two sections seen and followed up to the last frame
        fused_by_prev = tracked and _covers(largest, region, prev.predicted)
        learnt = prev.learnt_aspect if prev is not None else math.nan
        keep_order = False
        note = ""
        if len(blobs) > 1 and blobs[1].area >= p.min_area_ratio * largest.area and not fused_by_prev:
            kept = blobs[:2]
            pts, learnt = self._centers(kept, region, learnt)
            n_found, fused, method = 2, False, "components"
            info["areas_px"] = tuple(float(b.area) for b in kept)
        elif tracked and (fused_by_prev or self._near_both(largest, region, prev)):
            kept = [largest]
            pts, method, keep_order = self._fused(largest, region, prev, learnt, info)
            n_found, fused = 2, True
        else:
            kept = [largest]  # one section: the other left the plane or the frame, or it was never seen apart
            pts = np.repeat(self._centers(kept, region, learnt)[0], 2, axis=0)
            n_found, fused, method = 1, False, "single"
            info["areas_px"] = (float(largest.area),)
            if prev is None:
                note = "one blob and no history of two sections: one section"
        dropped = n_blobs - len(kept)
        if dropped:
            note = f"kept {len(kept)} largest of {n_blobs} blobs" + (f"; {note}" if note else "")
        cut_edge = any(region.touches_cut_edge(b) for b in kept)
        if cut_edge:
            note = "edge: a kept blob touches the ROI edge" + (f"; {note}" if note else "")
        diag = Diagnostics(**info, dropped=dropped, note=note)
        out, vel, swap = _order(pts, n_found, prev, keep_order)
        templates = prev.templates if prev is not None else (None, None)
        state = prev.tracking if prev is not None else None
        direction = state.direction if state is not None else None
        track = update_track(state, out) if n_found == 2 else (state.track if state is not None else None)
        if method == "components" and (prev is None or prev.chained):  # points-only callers would drop them
            ordered = kept[::-1] if swap else kept
            templates = self._learn(ordered, out, region, templates)
        if n_found == 2 and (method == "components" or float(np.hypot(*(out[1] - out[0]))) >= LEARN_SEP_PX):
            direction = update_direction(direction, out[1] - out[0])
        state = TrackState(out, vel, learnt, templates, direction, track)
        return PointsResult(out, n_found, fused, method, diag, state), cut_edge

    def _fused(
        self, blob: _Blob, region: _Region, prev: _Previous, learnt: float, info: dict
    ) -> tuple[np.ndarray, str, bool]:
        """Points of two fused sections, the method used, and whether they are already labelled."""
        p = self.params
        if p.fused_model == "template" and prev.templates[0] is not None and prev.templates[1] is not None:
            pts = _fit_templates(blob, region, prev, info, p.fused_direction_sigma_px)
            if pts is not None:
                return pts, "template", True
        aspect = p.section_aspect if p.section_aspect != "auto" else (learnt if math.isfinite(learnt) else 1.0)
        method = p.fused_model if p.fused_model != "template" else "kmeans_dc"
        return self._split_fused(blob, region, prev, aspect, info, method), method, False

    def _learn(self, ordered: list[_Blob], points: np.ndarray, region: _Region, old: _Templates) -> _Templates:
        """Update each wire's template from a separated frame (sections wholly in view, apart)."""
        out = list(old)
        h, w = region.labels.shape
        o_r, o_c = region.origin
        peak = 0.5 * (_peak(ordered[0], region) + _peak(ordered[1], region))
        ramp = self.params.subpixel_edge * max(peak - region.level, 1.0)
        for i, blob in enumerate(ordered):
            r0, r1, c0, c1 = blob.box
            size = shape.template_size((r1 - r0, c1 - c0), points[i] - (o_r + r0, o_c + c0))
            prior = old[i]
            if prior is not None and not shape.fits_template(prior, size):
                kept = shape.misfit(prior)
                if kept is not None:
                    out[i] = kept
                    continue
                prior = None  # a young template, or one that has not fitted for a while: start again
            win = shape.window(points[i], prior.shape if prior is not None else size)
            wr0, wr1, wc0, wc1 = win[0] - o_r, win[1] - o_r, win[2] - o_c, win[3] - o_c
            inside = wr0 >= 0 and wc0 >= 0 and wr1 <= h and wc1 <= w
            if inside and _gap(blob.box, ordered[1 - i].box) > _LEARN_GAP_PX and not region.touches_cut_edge(blob):
                ref = shape.reference(old[1 - i] if prior is None else prior, region.level, ramp)
                gray = _without(region, (wr0, wr1, wc0, wc1), ordered[1 - i])
                out[i] = shape.learn(prior, gray, (win[0], win[2]), points[i], ref)
        return out[0], out[1]

    def _near_both(self, blob: _Blob, region: _Region, prev: _Previous) -> bool:
        """Both predicted points lie within ``max_jump_px`` of the blob's box (fusion, not a lost section)."""
        r0, r1, c0, c1 = blob.box
        lo = np.array([r0 + region.origin[0], c0 + region.origin[1]], float)
        hi = np.array([r1 - 1 + region.origin[0], c1 - 1 + region.origin[1]], float)
        gap = np.maximum(np.maximum(lo - prev.predicted, prev.predicted - hi), 0.0)
        return bool((np.hypot(gap[:, 0], gap[:, 1]) <= self.params.max_jump_px).all())

    def _pixels(self, blob: _Blob, region: _Region) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Blob pixel coordinates (N, 2) in the frame, their weights, and the binary-mask flag per pixel.

        With ``subpixel_edge`` > 0 the pixels of the blob grown by one pixel count by a linear ramp of
        their gray level around the threshold, which makes area and centroids sub-pixel; else 1 each.
        """
        h, w = region.labels.shape
        grow = 1 if self.params.subpixel_edge > 0.0 else 0
        r0, r1 = max(blob.box[0] - grow, 0), min(blob.box[1] + grow, h)
        c0, c1 = max(blob.box[2] - grow, 0), min(blob.box[3] + grow, w)
        mask = region.labels[r0:r1, c0:c1] == blob.label
        if grow:
            vals = region.image[r0:r1, c0:c1]
            peak = cv2.minMaxLoc(vals, mask.view(np.uint8))[1]
            wts = self._ramp(vals, mask, region.level, peak)
        else:
            wts = mask.astype(np.float32)
        rows, cols = np.nonzero(wts)
        xy = _frame_coords(rows, cols, r0 + region.origin[0], c0 + region.origin[1])
        return xy, wts[rows, cols].astype(np.float64), mask[rows, cols]

    def _ramp(self, vals: np.ndarray, mask: np.ndarray, level: float, peak: float) -> np.ndarray:
        """Sub-pixel weights of ``mask`` grown by one pixel: ``0.5 + (vals - level) / ramp``, clipped to [0, 1].

        The ramp is ``subpixel_edge`` times the blob's height above the level."""
        ramp = self.params.subpixel_edge * max(peak - level, 1.0)
        wts = vals.astype(np.float32)  # in place from here
        wts -= level
        wts /= ramp
        wts += 0.5
        _clip01(wts)
        wts *= cv2.dilate(mask.view(np.uint8), _RING)
        return wts

    def _centers(self, kept: list[_Blob], region: _Region, learnt: float) -> tuple[np.ndarray, float]:
        """Centers of mass of separated sections, and the learnt section aspect updated from their shape."""
        centers, obs = [], []
        for b in kept:
            xy, wts, _ = self._pixels(b, region)
            total = wts.sum()
            center = (wts @ xy) / total if self.params.subpixel_edge > 0.0 else b.center
            if self.params.subpixel_edge > 0.0 and region.centroid_level < region.level:
                center = self._centre_at_peak_fraction(b, kept, region, center)
            var_r, var_c = (wts @ (xy - center) ** 2) / total
            centers.append(center)
            if var_r > 0.0 and var_c > 0.0:
                obs.append(math.sqrt(var_c / var_r))
        if self.params.section_aspect == "auto" and obs:
            value = sum(obs) / len(obs)
            learnt = value if not math.isfinite(learnt) else (1 - _ASPECT_EMA) * learnt + _ASPECT_EMA * value
        return np.array(centers), learnt

    def _centre_at_peak_fraction(
        self, blob: _Blob, kept: list[_Blob], region: _Region, center: np.ndarray
    ) -> np.ndarray:
        """The blob's centre of mass at ``region.centroid_level`` (ramp-weighted as in ``_pixels``).

        Its part above that level connected to it within ``_CENTROID_GROW_PX``; ``center`` (the detection level's) where
        that part reaches another kept blob or moves the centre beyond ``_CENTROID_MAX_SHIFT_PX`` (it is then
        not this section alone)."""
        h, w = region.labels.shape
        g = _CENTROID_GROW_PX
        r0, r1 = max(blob.box[0] - g, 0), min(blob.box[1] + g, h)
        c0, c1 = max(blob.box[2] - g, 0), min(blob.box[3] + g, w)
        vals = region.image[r0:r1, c0:c1]
        labels = region.labels[r0:r1, c0:c1]
        own = labels == blob.label
        n, comp = cv2.connectedComponents((vals > region.centroid_level).view(np.uint8), connectivity=8)
        mine = np.zeros(n, bool)  # the components of the level's mask that overlap the blob
        mine[comp[own]] = True
        mine[0] = False
        part = mine[comp]
        on_part = labels[part]
        if n <= 1 or any((on_part == b.label).any() for b in kept if b is not blob):
            return center
        wts = self._ramp(vals, part, region.centroid_level, cv2.minMaxLoc(vals, own.view(np.uint8))[1])
        rows, cols = np.nonzero(wts)
        wv = wts[rows, cols].astype(np.float64)
        xy = _frame_coords(rows, cols, r0 + region.origin[0], c0 + region.origin[1])
        moved = (wv @ xy) / wv.sum()
        return moved if float(np.hypot(*(moved - center))) <= _CENTROID_MAX_SHIFT_PX else center

    def _split_fused(
        self, blob: _Blob, region: _Region, prev: _Previous | None, aspect: float, info: dict, method: str
    ) -> np.ndarray:
        """k-means split of a fused blob (columns scaled by 1/aspect) and the d_c correction of section IV.

        k-means runs on the binary pixel list; area A and the half centroids M1, M2 are then measured on
        both sides of the k-means bisector with the (sub-pixel) weights of ``_pixels``.
        """
        scale = np.array([1.0, 1.0 / aspect])
        xy, wts, on = self._pixels(blob, region)
        xy *= scale
        total = float(wts.sum())
        moment = wts @ xy
        mid = moment / total
        info["aspect"] = aspect
        samples = xy[on].astype(np.float32)
        init = _initial_labels(samples, prev, scale) if method != "centroid" else None
        if init is None:
            info.update(areas_px=(total,), solver="centroid")
            return _both_at(mid, scale)
        _, _, centers = cv2.kmeans(samples, 2, init, self._criteria, 1, cv2.KMEANS_USE_INITIAL_LABELS)
        sep = centers[1].astype(np.float64) - centers[0]
        norm = float(np.hypot(*sep))
        u = sep / norm if norm > 0.0 else np.array([0.0, 1.0])
        w_pos = wts * (xy @ u > float((0.5 * (centers[0] + centers[1])) @ u))  # weights on the + side of the bisector
        pos = float(w_pos.sum())
        halves = (total - pos, pos)
        if min(halves) == 0.0 or norm == 0.0:
            info.update(areas_px=halves, d_c_px=0.0, solver="degenerate")
            return _both_at(mid, scale)
        moment_pos = w_pos @ xy
        m_neg = (moment - moment_pos) / halves[0]
        m_pos = moment_pos / halves[1]
        d_m = max(0.5 * float((m_pos - m_neg) @ u), 0.0)
        if method == "kmeans":
            r, d_c, solver = math.nan, d_m, "kmeans"
        else:
            sol = solve_fused(0.5 * sum(halves) / aspect, d_m)
            r, d_c, solver = sol.r_px, sol.d_c_px, sol.status
        pts = np.array([mid - d_c * u, mid + d_c * u]) / scale
        info.update(areas_px=halves, r_px=r, d_c_px=d_c, d_m_px=d_m, solver=solver)
        return pts


class SectionTracker:
    """The two wire sections followed from frame to frame.

    What is known of them (``state``; None until a frame with both was kept) and the extractor that reads each
    frame from it, with its work buffers. The owner decides what is kept: ``keep`` a result with both sections
    (``swapped`` when it relabels them), ``reset`` when they are lost for good, ``at_rest`` when the probe stopped.
    A tracker can be carried from one task to the next (the sections where the last one left them).
    """

    def __init__(self, params: VisionParams | None = None) -> None:
        self.extractor = PointExtractor(params)
        self.state: TrackState | None = None

    @property
    def tracking(self) -> bool:
        """Both sections are known (one blob is then two fused sections, not one)."""
        return self.state is not None

    def extract(self, image: np.ndarray, prediction: SectionPrediction | None = None) -> PointsResult:
        """P1, P2 of ``image`` from what is known (the state is not changed: ``keep`` does that)."""
        return self.extractor(image, self.state, prediction)

    def keep(self, res: PointsResult, swapped: bool = False) -> None:
        """Follow the sections from ``res`` on (both found; ``swapped``: the owner exchanged P1 and P2)."""
        assert res.n_found == 2, "only a result with both sections is tracked"
        self.state = res.state.swapped() if swapped else res.state

    def reset(self) -> None:
        self.state = None

    def at_rest(self) -> None:
        """The probe stopped: no motion is carried into the next frame."""
        if self.state is not None:
            self.state = self.state.at_rest()


def extract_points(
    image: np.ndarray,
    previous: PointsResult | TrackState | np.ndarray | None = None,
    params: VisionParams | None = None,
    prediction: SectionPrediction | None = None,
) -> PointsResult:
    """Extract P1, P2 of the cross-wire phantom from one 2-D uint8 frame (paper section IV).

    ``previous`` (the last result or its ``state``, or a (2, 2) array of (row, col) points) keeps P1/P2
    identity, tells that two sections were being tracked (without it one blob is one section), carries the
    learnt section templates (a result or state only) and places the ROI. ``prediction`` is the servo's
    knowledge of this frame (``SectionPrediction``). One call, one set of work buffers: a stream of frames is
    read by a ``PointExtractor`` or a ``SectionTracker``, which keep theirs.
    """
    return PointExtractor(params)(image, previous, prediction)
