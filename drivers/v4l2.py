"""``v4l2`` image source: a frame grabber or camera through OpenCV's ``VideoCapture`` (V4L2 backend).

The conversion of what OpenCV hands back (raw GREY, raw YUYV/UYVY, MJPG, BGR) to a 2-D uint8 frame and the
crop of the ultrasound picture inside the grabbed screen is the pure function ``to_gray``. Frame timestamps
come from the driver (``CAP_PROP_POS_MSEC``) mapped onto the run's clock while they increase, else from the
clock; frames missing from the timestamp sequence are counted as dropped.
"""

from __future__ import annotations

import math
import os
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from usrobot.interfaces import (
    DriverContext,
    DriverError,
    DriverOptions,
    Frame,
    FrameTimeout,
    ImageSource,
    ImageSourceError,
)

#: pixel formats OpenCV hands back unconverted when ``CAP_PROP_CONVERT_RGB`` is off
RAW_FORMATS = frozenset({"GREY", "Y800", "YUYV", "YUY2", "UYVY"})
_BACKENDS = {"v4l2": cv2.CAP_V4L2, "any": cv2.CAP_ANY}


class Crop(BaseModel):
    """Rectangle of the ultrasound picture inside the grabbed image, in pixels: ``{row, col, rows, cols}``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    row: int = Field(ge=0)
    col: int = Field(ge=0)
    rows: int = Field(gt=0)
    cols: int = Field(gt=0)


def fourcc_code(fourcc: str) -> int:
    """OpenCV integer of a four-character code."""
    return cv2.VideoWriter_fourcc(*fourcc)


def fourcc_str(code: float) -> str:
    """Four-character code of OpenCV's ``CAP_PROP_FOURCC`` value."""
    return int(code).to_bytes(4, "little").decode("ascii", errors="replace")


def to_gray(raw: np.ndarray, fourcc: str | None, crop: Crop | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """2-D uint8 picture from a grabbed buffer, cropped.

    ``raw`` is what ``VideoCapture.read`` returned: BGR/BGRA (converted by OpenCV), 2-D (raw GREY),
    ``(h, w, 2)`` (raw YUYV or UYVY: the luma is taken as is), or a flat byte buffer (MJPG, or raw GREY /
    YUYV when ``shape=(rows, cols)`` is given). Raises ``ImageSourceError`` for anything else.
    """
    a = np.asarray(raw)
    if a.dtype != np.uint8:
        raise ImageSourceError(f"grabbed buffer has dtype {a.dtype}, expected uint8")
    fmt = (fourcc or "").upper()
    flat = a.ndim == 1 or (a.ndim == 2 and a.shape[0] == 1)
    if flat:
        buf = a.reshape(-1)
        if fmt in ("MJPG", "JPEG"):
            gray = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise ImageSourceError(f"corrupt {fmt} frame ({buf.size} bytes)")
        elif shape is None:
            raise ImageSourceError(f"flat {buf.size}-byte buffer of format {fmt or '?'} and no frame size")
        else:
            h, w = shape
            if buf.size == h * w:
                gray = buf.reshape(h, w)
            elif buf.size == 2 * h * w and fmt in ("YUYV", "YUY2", "UYVY"):
                gray = buf.reshape(h, w, 2)[:, :, 1 if fmt == "UYVY" else 0]
            elif buf.size == 3 * h * w:
                gray = cv2.cvtColor(buf.reshape(h, w, 3), cv2.COLOR_BGR2GRAY)
            else:
                raise ImageSourceError(f"{buf.size}-byte buffer does not fit a {h}x{w} {fmt or '?'} frame")
    elif a.ndim == 2:
        gray = a
    elif a.ndim == 3 and a.shape[2] == 3:
        gray = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    elif a.ndim == 3 and a.shape[2] == 4:
        gray = cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    elif a.ndim == 3 and a.shape[2] == 2:
        gray = a[:, :, 1 if fmt == "UYVY" else 0]
    elif a.ndim == 3 and a.shape[2] == 1:
        gray = a[:, :, 0]
    else:
        raise ImageSourceError(f"grabbed buffer of shape {a.shape} is not an image")
    if crop is not None:
        h, w = gray.shape
        if crop.row + crop.rows > h or crop.col + crop.cols > w:
            raise ImageSourceError(
                f"crop rows {crop.row}..{crop.row + crop.rows}, cols {crop.col}..{crop.col + crop.cols} "
                f"does not fit in the {h}x{w} grabbed image"
            )
        gray = gray[crop.row : crop.row + crop.rows, crop.col : crop.col + crop.cols]
    return np.ascontiguousarray(gray)


class FrameTimer:
    """Frame timestamps on the run's clock from driver timestamps, with a permanent fallback to the clock
    once the driver's stop increasing; counts frames missing from the sequence (gaps > 1.5 periods)."""

    def __init__(self, period_s: float, use_driver: bool = True) -> None:
        self.period_s = period_s
        self.use_driver = use_driver
        self.dropped = 0
        self._offset: float | None = None
        self._last_driver: float | None = None
        self._last: float | None = None

    @property
    def source(self) -> str:
        """``"driver"`` while driver timestamps are used, else ``"clock"``."""
        return "driver" if self.use_driver else "clock"

    def stamp(self, driver_s: float | None, now_s: float) -> float:
        """Timestamp of a frame whose driver timestamp is ``driver_s`` (None: none), grabbed at ``now_s``."""
        t = now_s
        if self.use_driver:
            ok = driver_s is not None and math.isfinite(driver_s) and driver_s >= 0.0
            if ok and (self._last_driver is None or driver_s > self._last_driver):
                if self._offset is None:
                    self._offset = now_s - driver_s
                self._last_driver = driver_s
                t = driver_s + self._offset
            else:
                self.use_driver = False
        if self._last is not None:
            t = max(t, self._last)
            gap = t - self._last
            if gap > 1.5 * self.period_s:
                self.dropped += round(gap / self.period_s) - 1
        self._last = t
        return t


class V4L2Options(DriverOptions):
    """Options of the V4L2 grabber (keys of the ``image_source:`` block)."""

    model_config = ConfigDict(allow_inf_nan=False)

    device: str | int = "/dev/video0"
    backend: Literal["v4l2", "any"] = "v4l2"
    width_px: int | None = Field(default=None, gt=0, le=16384)
    height_px: int | None = Field(default=None, gt=0, le=16384)
    fps_hz: float | None = Field(default=None, gt=0, le=1000)
    fourcc: str | None = Field(default=None, min_length=4, max_length=4)
    convert_rgb: bool | None = None
    buffer_size: int = Field(default=1, ge=1, le=32)
    crop: Crop | None = None
    timestamps: Literal["driver", "clock"] = "driver"
    max_consecutive_timeouts: int = Field(default=3, ge=1)

    @field_validator("fourcc")
    @classmethod
    def _ascii(cls, v: str | None) -> str | None:
        if v is not None and not (v.isascii() and v.isprintable()):
            raise ValueError("fourcc must be four printable ASCII characters, e.g. GREY, YUYV, MJPG")
        return v


class V4L2ImageSource(ImageSource):
    """Frame grabber / camera by OpenCV ``VideoCapture`` (V4L2), grayscale, cropped, driver-timestamped."""

    description = "V4L2 frame grabber or camera via OpenCV (GREY/YUYV/MJPG, crop, driver timestamps)"
    Options = V4L2Options

    def __init__(self, options: V4L2Options, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: V4L2Options = options
        self._cap: cv2.VideoCapture | None = None
        self._timer = FrameTimer(1.0 / (options.fps_hz or 25.0), options.timestamps == "driver")
        self._shape: tuple[int, int] | None = None
        self._index = 0
        self._timeouts = 0
        self._read_timeout_ms: float | None = None

    def _device(self) -> str | int:
        dev = self.options.device
        if isinstance(dev, str) and dev.isdigit():
            return int(dev)
        if isinstance(dev, str) and self.options.backend == "any" and not os.path.isabs(dev):
            return os.path.join(self.context.config_dir, dev)
        return dev

    def _open(self) -> None:
        o = self.options
        dev = self._device()
        if isinstance(dev, str) and "://" not in dev and not os.path.exists(dev):
            raise DriverError(f"v4l2: device {dev} does not exist (grabber unplugged? see `v4l2-ctl --list-devices`)")
        cap = cv2.VideoCapture(dev, _BACKENDS[o.backend])
        if not cap.isOpened():
            cap.release()
            raise DriverError(f"v4l2: cannot open {dev} with the {o.backend} backend (busy, or not a capture device?)")
        try:
            self._configure(cap, dev)
        except Exception:
            cap.release()
            raise
        self._cap = cap

    def _configure(self, cap: cv2.VideoCapture, dev: str | int) -> None:
        """Ask for the configured format, check the device took it, and grab a first frame."""
        o = self.options
        if o.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(o.fourcc))
        if o.width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, o.width_px)
        if o.height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, o.height_px)
        if o.fps_hz:
            cap.set(cv2.CAP_PROP_FPS, o.fps_hz)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, o.buffer_size)
        fmt = o.fourcc.upper() if o.fourcc else None
        convert = o.convert_rgb if o.convert_rgb is not None else fmt not in RAW_FORMATS
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 1.0 if convert else 0.0)

        got_fourcc = fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        refused = []
        if fmt and got_fourcc.upper() != fmt:
            refused.append(f"fourcc {o.fourcc} (it gives {got_fourcc!r})")
        if (o.width_px and w != o.width_px) or (o.height_px and h != o.height_px):
            refused.append(f"size {o.width_px or w}x{o.height_px or h} (it gives {w}x{h})")
        if o.fps_hz and fps > 0 and abs(fps - o.fps_hz) > 0.05 * o.fps_hz:
            refused.append(f"fps {o.fps_hz:g} (it gives {fps:g})")
        if refused:
            raise DriverError(f"v4l2: {dev} refused the format: {'; '.join(refused)}")
        if fps > 0 and math.isfinite(fps):
            self._timer.period_s = 1.0 / fps
        self._shape = (h, w) if w > 0 and h > 0 else None
        try:  # a first frame proves the format converts and the crop fits; it is not served (stale)
            self._read(cap, timeout_s=2.0)
        except ImageSourceError as exc:
            raise DriverError(f"v4l2: {dev} opened but gave no usable frame: {exc}") from exc
        self._timer = FrameTimer(self._timer.period_s, self.options.timestamps == "driver")
        self._index = 0

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def frame_period_s(self) -> float:
        return self._timer.period_s

    @property
    def dropped_frames(self) -> int:
        return self._timer.dropped

    @property
    def timestamp_source(self) -> str:
        """Where timestamps currently come from: ``"driver"`` or ``"clock"``."""
        return self._timer.source

    def _read(self, cap: cv2.VideoCapture, timeout_s: float) -> Frame:
        """Read, convert and timestamp one frame; a failed read is a timeout, repeated failures a dead source."""
        ms = 1000.0 * timeout_s
        if ms != self._read_timeout_ms:
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms)
            self._read_timeout_ms = ms
        ok, raw = cap.read()
        now = self.context.clock.now()
        if not ok or raw is None:
            self._timeouts += 1
            if self._timeouts >= self.options.max_consecutive_timeouts:
                raise ImageSourceError(
                    f"v4l2: {self.options.device} gave no frame {self._timeouts} times in a row (device lost?)"
                )
            raise FrameTimeout(f"v4l2: no frame from {self.options.device} within {timeout_s:g} s")
        self._timeouts = 0
        image = to_gray(raw, self.options.fourcc, self.options.crop, self._shape)
        ts = self._timer.stamp(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, now)
        frame = Frame(image=image, timestamp_s=ts, index=self._index)
        self._index += 1
        return frame

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self._cap is None:
            raise ImageSourceError("v4l2: grab() on a closed source")
        return self._read(self._cap, timeout_s)
