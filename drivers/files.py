"""``files`` image source: a folder of images, a video, a recorded session or a PLUS sequence, replayed.

PLUS sequence files are ``.igs.mha``, ``.igs.mhd``, ``.igs.nrrd``; every kind is replayed on the run's clock.

Frames are served at their own pace (the session's or sequence's timestamps, or the folder's / video's frame
rate) with ``realtime: true``, or as fast as they are asked for with ``realtime: false``; ``loop`` starts over
at the end, else the end is an ``EndOfRecording`` (an ``ImageSourceError``). A recorded session, and a sequence
holding the probe pose (``pose_transform``, default ``ProbeToReference``: the flange in the robot base, mm),
also give the pose recorded with each frame (``pose_at``, ``base_T_ee`` in m), for offline work. Sequence
frames are read one at a time (:mod:`usrobot.formats.sequence`); frames whose ImageStatus is not OK are
skipped and counted as dropped."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import ConfigDict, Field
from usrobot.drivers.v4l2 import Crop, to_gray

from usrobot.formats import FormatError
from usrobot.formats.sequence import SequenceReader, is_sequence_file, open_sequence
from usrobot.interfaces import (
    DriverContext,
    DriverError,
    DriverOptions,
    EndOfRecording,
    Frame,
    FrameTimeout,
    ImageSource,
    ImageSourceError,
)
from usrobot.recording import Session, is_session, read_session

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"})
DEFAULT_FPS_HZ = 25.0


def _natural_key(path: Path) -> list[object]:
    """Sort key putting ``img2`` before ``img10``."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageSourceError(f"files: {path} is not a readable image")
    return img


class _Folder:
    """Image files of a folder in natural order, at a fixed rate."""

    def __init__(self, directory: Path, period_s: float) -> None:
        self.paths = sorted(
            (p for p in directory.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")),
            key=_natural_key,
        )
        if not self.paths:
            raise DriverError(f"files: no image files ({', '.join(sorted(IMAGE_EXTENSIONS))}) in {directory}")
        self.period_s = period_s
        self.k = 0

    def next(self) -> tuple[np.ndarray, float, int] | None:
        if self.k >= len(self.paths):
            return None
        k, self.k = self.k, self.k + 1
        return _read_image(self.paths[k]), k * self.period_s, k

    def rewind(self) -> None:
        self.k = 0

    def close(self) -> None:
        pass


class _Video:
    """Frames of a video file read by OpenCV, at the file's (or the configured) rate."""

    def __init__(self, path: Path, fps_hz: float | None) -> None:
        self.path = path
        self.cap = self._capture()
        fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.period_s = 1.0 / (fps_hz or (fps if 0 < fps < 1e4 else DEFAULT_FPS_HZ))
        self.k = 0

    def _capture(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_ANY)
        if not cap.isOpened():
            cap.release()
            raise DriverError(f"files: {self.path} is not a video file OpenCV can read")
        return cap

    def next(self) -> tuple[np.ndarray, float, int] | None:
        ok, raw = self.cap.read()
        if not ok or raw is None:
            return None
        k, self.k = self.k, self.k + 1
        return to_gray(raw, None, None), k * self.period_s, k

    def rewind(self) -> None:
        self.cap.release()
        self.cap = self._capture()
        self.k = 0

    def close(self) -> None:
        self.cap.release()


class _Recorded:
    """Frames of a recorded session at their recorded timestamps."""

    def __init__(self, session: Session, fps_hz: float | None) -> None:
        if not len(session):
            raise DriverError(f"files: the recorded session {session.directory} holds no frame")
        self.session = session
        ts = np.array([f.timestamp_s for f in session.frames])
        diffs = np.diff(ts)
        measured = float(np.median(diffs)) if diffs.size and np.median(diffs) > 0 else None
        self.period_s = 1.0 / fps_hz if fps_hz else (session.frame_period_s or measured or 1.0 / DEFAULT_FPS_HZ)
        self.t0 = float(ts[0])
        self.k = 0

    def next(self) -> tuple[np.ndarray, float, int] | None:
        if self.k >= len(self.session):
            return None
        k, self.k = self.k, self.k + 1
        try:
            image = self.session.load_image(k)
        except DriverError as exc:
            raise ImageSourceError(str(exc)) from None
        rec = self.session.frames[k]
        return image, rec.timestamp_s - self.t0, rec.index

    def rewind(self) -> None:
        self.k = 0

    def close(self) -> None:
        pass


class _Sequence:
    """Frames of a PLUS sequence file at their timestamps, with the probe pose of each (when present)."""

    def __init__(self, path: Path, fps_hz: float | None, pose_transform: str) -> None:
        try:
            self.seq: SequenceReader = open_sequence(path)
        except FormatError as exc:
            raise DriverError(f"files: {exc.one_line()}") from None
        if self.seq.dtype != np.uint8 or self.seq.channels not in (1, 3, 4):
            raise DriverError(f"files: {path} holds {self.seq.dtype} x {self.seq.channels} pixels, not 8-bit frames")
        n = len(self.seq)
        try:
            ts = [self.seq.timestamp(k) for k in range(n)]
            self.poses = [self._pose(k, pose_transform) for k in range(n)]
        except FormatError as exc:
            raise DriverError(f"files: {exc.one_line()}") from None
        known = np.array([t for t in ts if t is not None], dtype=float)
        diffs = np.diff(known)
        measured = float(np.median(diffs)) if diffs.size and np.median(diffs) > 0 else None
        self.period_s = 1.0 / fps_hz if fps_hz else (measured or 1.0 / DEFAULT_FPS_HZ)
        if known.size and np.any(diffs < 0):
            raise DriverError(f"files: {path}: frame timestamps go backwards")
        self.times = [(t - known[0]) if t is not None and known.size == n else k * self.period_s
                      for k, t in enumerate(ts)]
        self.valid = [k for k in range(n) if self.seq.image_ok(k)]
        if not self.valid:
            raise DriverError(f"files: {path} holds no valid frame")
        self._it = None
        self.rewind()

    def _pose(self, k: int, name: str) -> np.ndarray | None:
        T, ok = self.seq.transform(k, name)
        if T is None or not ok:
            return None
        base_T_ee = T.copy()
        base_T_ee[:3, 3] *= 1e-3  # PLUS files are in mm
        return base_T_ee

    def next(self) -> tuple[np.ndarray, float, int] | None:
        for k, image in self._it:
            if self.seq.image_ok(k):
                return image, self.times[k], k
        return None

    def rewind(self) -> None:
        self._it = self.seq.frames()

    def close(self) -> None:
        self._it = None


class FilesOptions(DriverOptions):
    """Options of the files source (keys of the ``image_source:`` block)."""

    model_config = ConfigDict(allow_inf_nan=False)

    path: str = Field(min_length=1)
    kind: Literal["auto", "folder", "video", "session", "sequence"] = "auto"
    realtime: bool = True
    loop: bool = False
    fps_hz: float | None = Field(default=None, gt=0, le=1000)
    crop: Crop | None = None
    pose_transform: str = Field(
        default="ProbeToReference", min_length=1,
        description="sequence files: the transform holding the flange pose in the robot base (mm)",
    )


class FilesImageSource(ImageSource):
    """Replays a folder of images, a video, a recorded session or a PLUS sequence file on the run's clock.

    With their poses, where the recording has them."""

    description = "replays images, a video, a recorded session or a PLUS sequence file (realtime or fast, loop)"
    Options = FilesOptions

    def __init__(self, options: FilesOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        self.options: FilesOptions = options
        self.path = Path(context.config_dir, os.path.expanduser(options.path))
        self._reader: _Folder | _Video | _Recorded | _Sequence | None = None
        self._pending: tuple[np.ndarray, float, int] | None = None
        self._shape: tuple[int, int] | None = None
        self._served = 0
        self._dropped = 0
        self._last_rec_index: int | None = None
        self._t_start: float | None = None
        self._t_base = 0.0
        self._last_t_rel = 0.0
        self._kind_name = ""

    def _kind(self) -> str:
        kind = self.options.kind
        if not self.path.exists():
            raise DriverError(f"files: {self.path} does not exist")
        if kind == "auto":
            if self.path.is_dir():
                return "session" if is_session(self.path) else "folder"
            return "sequence" if is_sequence_file(self.path) else "video"
        if (kind in ("video", "sequence")) == self.path.is_dir():
            raise DriverError(f"files: {self.path} is {'a folder' if self.path.is_dir() else 'a file'}, not a {kind}")
        return kind

    def _open(self) -> None:
        o = self.options
        kind = self._kind()
        if kind == "folder":
            self._reader = _Folder(self.path, 1.0 / (o.fps_hz or DEFAULT_FPS_HZ))
        elif kind == "video":
            self._reader = _Video(self.path, o.fps_hz)
        elif kind == "sequence":
            self._reader = _Sequence(self.path, o.fps_hz, o.pose_transform)
        else:
            self._reader = _Recorded(read_session(self.path), o.fps_hz)
        self._served = self._dropped = 0
        self._last_rec_index = self._t_start = None
        self._t_base = self._last_t_rel = 0.0
        self._kind_name = kind
        try:  # errors in the first frame (unreadable file, crop outside) are errors at open
            self._pending = self._next_item()
        except DriverError as exc:
            self._reader.close()
            self._reader = None
            if isinstance(exc, EndOfRecording):
                raise DriverError(f"files: {self.path} holds no frame") from None
            raise

    def _close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        self._pending = None

    @property
    def kind(self) -> str:
        """``"folder"``, ``"video"``, ``"session"`` or ``"sequence"`` once opened, ``""`` before."""
        return self._kind_name

    @property
    def frame_period_s(self) -> float:
        if self._reader is None:
            return 1.0 / (self.options.fps_hz or DEFAULT_FPS_HZ)
        return self._reader.period_s

    @property
    def dropped_frames(self) -> int:
        return self._dropped

    @property
    def stamp_filter_frames(self) -> int | None:
        """The stamp filter's window for what is replayed (``ImageSource.stamp_filter_frames``).

        A session's stamps are its driver's: filtered with its run's window; a sequence's were filtered by the run
        that wrote it (usrobot or PLUS), and ``realtime: false`` stamps are the clock's at each grab: neither is
        filtered again; a folder's or a video's follow the config."""
        if not self.options.realtime or self._kind_name == "sequence":
            return 0
        if isinstance(self._reader, _Recorded):
            return self._reader.session.stamp_filter_frames
        return None

    @property
    def session(self) -> Session:
        """The recorded session being replayed (for offline work); ``DriverError`` for other kinds."""
        if not isinstance(self._reader, _Recorded):
            raise DriverError(f"files: {self.path} is not a recorded session or a sequence file with poses")
        return self._reader.session

    def pose_at(self, index: int) -> np.ndarray | None:
        """Pose recorded with the frame served as ``Frame.index == index``, or None.

        ``base_T_ee`` in m, from a recorded session or from a sequence file's ``pose_transform``."""
        if index < 0:
            raise IndexError(f"frame index {index} < 0")
        if isinstance(self._reader, _Sequence):
            valid = self._reader.valid
            T = self._reader.poses[valid[index % len(valid)]]
            return None if T is None else T.copy()
        session = self.session
        T = session.frames[index % len(session)].base_T_ee
        return None if T is None else T.copy()

    def _next_item(self) -> tuple[np.ndarray, float, int]:
        """Next (image, time from the start of the data, recorded index), looping or ending as configured."""
        assert self._reader is not None
        item = self._reader.next()
        if item is None:
            if not self.options.loop:
                raise EndOfRecording(f"files: end of recording {self.path}")
            self._t_base += self._last_t_rel + self._reader.period_s
            self._reader.rewind()
            item = self._reader.next()
            if item is None:
                raise EndOfRecording(f"files: end of recording {self.path} (empty on replay)")
        image = to_gray(item[0], None, self.options.crop)
        if self._shape is None:
            self._shape = image.shape
        elif image.shape != self._shape:
            raise ImageSourceError(f"files: frame {item[2]} of {self.path} is {image.shape}, not {self._shape}")
        self._last_t_rel = item[1]
        return image, self._t_base + item[1], item[2]

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self._reader is None:
            raise ImageSourceError("files: grab() on a closed source")
        clock = self.context.clock
        item = self._pending if self._pending is not None else self._next_item()
        self._pending = None
        image, t_rel, rec_index = item
        now = clock.now()
        if self.options.realtime:
            if self._t_start is None:
                self._t_start = now - t_rel
            due = self._t_start + t_rel
            if due > now + timeout_s:
                clock.sleep_until(now + timeout_s)
                self._pending = item
                raise FrameTimeout(f"files: next frame of {self.path} is {due - now:.3f} s away")
            clock.sleep_until(due)
            ts = due
        else:
            ts = now
        if self._last_rec_index is not None and rec_index > self._last_rec_index + 1:
            self._dropped += rec_index - self._last_rec_index - 1
        self._last_rec_index = rec_index
        frame = Frame(image=image, timestamp_s=ts, index=self._served)
        self._served += 1
        return frame
