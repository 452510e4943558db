"""PLUS sequence files: tracked 2-D ultrasound frames with per-frame transforms, read and written as a stream.

Formats (PLUS / IGSIO ``vtkIGSIOMetaImageSequenceIO`` and ``vtkIGSIONrrdSequenceIO``):

- ``.igs.mha`` (header and pixels in one file), ``.igs.mhd`` + ``.raw`` / ``.zraw`` (pixels beside it): a
  MetaImage header, ``ObjectType`` first, ``NDims`` second, ``ElementDataFile`` last; ``DimSize = cols rows
  frames``, ``Kinds = domain domain list``, ``ElementSpacing = 1 1 1`` (the Image frame is in pixels, the
  pixel size lives in ``ImageToProbe``), ``UltrasoundImageOrientation = MF``; one line per frame field,
  ``Seq_FrameNNNN_<Name> = value``: ``<From>To<To>Transform`` (16 numbers, row-major, mm) with its
  ``...TransformStatus`` (``OK`` / ``INVALID``), ``Timestamp`` (s), ``FrameNumber``, ``ImageStatus``. Pixels
  are raw or one zlib stream over all frames (``CompressedData = True``, ``CompressedDataSize``).
- ``.igs.nrrd`` / ``.nhdr`` (read only): NRRD header (``sizes``, ``kinds``, ``type``, ``encoding`` raw or gzip),
  the PLUS fields as ``key:=value`` pairs.

Reading tolerates what real files hold: transforms other than the ones asked for, ``MFA`` orientation, a
missing ``Kinds`` (the last axis is then the frame axis, as PLUS does). Frames are read one at a time: raw
pixels by seeking, compressed ones through a streaming decompressor, so a sequence is never all in memory.
Images are returned in PLUS's memory orientation ``MF``: ``image[row, col]``, row 0 the first (nearest) line,
column 0 the marked side; pixel ``(row, col)`` is the point ``(x=col, y=row, 0)`` of PLUS's Image frame.
"""

from __future__ import annotations

import errno
import math
import os
import shutil
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO

import numpy as np

from usrobot.formats import FormatError

FRAME_PREFIX = "Seq_Frame"
MAX_HEADER_LINE = 1 << 16
_READ_CHUNK = 1 << 16

#: MetaImage element types and their numpy dtypes (byte order added from BinaryDataByteOrderMSB).
MET_TYPES: dict[str, str] = {
    "MET_UCHAR": "u1",
    "MET_CHAR": "i1",
    "MET_USHORT": "u2",
    "MET_SHORT": "i2",
    "MET_UINT": "u4",
    "MET_INT": "i4",
    "MET_ULONG_LONG": "u8",
    "MET_LONG_LONG": "i8",
    "MET_FLOAT": "f4",
    "MET_DOUBLE": "f8",
}
NRRD_TYPES: dict[str, str] = {
    "uchar": "u1", "unsigned char": "u1", "uint8": "u1", "uint8_t": "u1",
    "signed char": "i1", "int8": "i1", "int8_t": "i1", "char": "i1",
    "ushort": "u2", "unsigned short": "u2", "uint16": "u2", "uint16_t": "u2",
    "short": "i2", "signed short": "i2", "int16": "i2", "int16_t": "i2",
    "uint": "u4", "unsigned int": "u4", "uint32": "u4", "uint32_t": "u4",
    "int": "i4", "signed int": "i4", "int32": "i4", "int32_t": "i4",
    "float": "f4", "double": "f8",
}
_DTYPE_TO_MET = {np.dtype(v).str[1:]: k for k, v in MET_TYPES.items()}


def transform_field(name: str) -> str:
    """``"ProbeToReference"`` -> ``"ProbeToReferenceTransform"`` (a name already ending in Transform is kept)."""
    return name if name.endswith("Transform") else name + "Transform"


def format_matrix(T: np.ndarray) -> str:
    """16 numbers, row-major, as PLUS writes them."""
    return " ".join(f"{float(x):.10g}" for x in np.asarray(T, dtype=float).reshape(16))


def _flip_axes(orientation: str, where: str, path: str) -> tuple[bool, bool]:
    """(flip columns, flip rows) that bring a frame of this orientation to MF (PLUS's memory orientation)."""
    o = orientation.strip().upper()
    if o in ("", "XX"):
        return False, False
    if len(o) not in (2, 3) or o[0] not in "MU" or o[1] not in "FN" or (len(o) == 3 and o[2] not in "AD"):
        raise FormatError(where, f"unsupported ultrasound image orientation {orientation!r} (MF, UF, MN, UN)", path)
    return o[0] == "U", o[1] == "N"


class SequenceReader:
    """A PLUS sequence file opened for reading: header fields, per-frame fields and a stream of frames."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        p = str(self.path)
        try:
            with self.path.open("rb") as fh:
                magic = fh.read(4)
                fh.seek(0)
                if magic == b"NRRD":
                    self._read_nrrd_header(fh)
                else:
                    self._read_meta_header(fh)
        except OSError as exc:
            raise FormatError("", f"cannot read: {exc.strerror or exc}", p) from None
        self._check()

    # -- header parsing ------------------------------------------------------------------------------------
    def _add_field(self, name: str, value: str, lineno: int) -> None:
        if name[: len(FRAME_PREFIX)].lower() == FRAME_PREFIX.lower():
            rest = name[len(FRAME_PREFIX):]
            number, _, field = rest.partition("_")
            if not number.isdigit() or not field:
                raise FormatError(f"line {lineno}", f"frame field {name!r} is not Seq_FrameNNNN_Name", str(self.path))
            self._frame_fields.setdefault(int(number), {})[field] = value
        else:
            self.header[name] = value

    def _read_meta_header(self, fh: IO[bytes]) -> None:
        self.header: dict[str, str] = {}
        self._frame_fields: dict[int, dict[str, str]] = {}
        data_file = self._read_meta_lines(fh)
        self._data_offset = fh.tell()
        self._set_data_file(data_file)
        h = {k.lower(): v for k, v in self.header.items()}
        for parse in _META_PARSERS:
            parse(self, h, str(self.path))
        self._wbits = zlib.MAX_WBITS
        self.orientation = self.header.get("UltrasoundImageOrientation", "MF")
        self.image_type = self.header.get("UltrasoundImageType", "BRIGHTNESS")

    def _read_meta_lines(self, fh: IO[bytes]) -> str:
        """Every ``name = value`` line up to ``ElementDataFile`` (returned: its value) into the fields."""
        p = str(self.path)
        lineno = 0
        while True:
            raw = fh.readline(MAX_HEADER_LINE)
            lineno += 1
            if not raw:
                raise FormatError("ElementDataFile", "header ends before ElementDataFile (not a MetaImage file?)", p)
            if len(raw) >= MAX_HEADER_LINE - 1 and not raw.endswith(b"\n"):
                raise FormatError(f"line {lineno}", "header line too long (binary data, not a MetaImage header?)", p)
            line = raw.decode("latin-1").strip()
            if not line:
                continue
            name, eq, value = line.partition("=")
            if not eq:
                raise FormatError(f"line {lineno}", "not a 'name = value' line (not a MetaImage header?)", p)
            name, value = name.strip(), value.strip()
            if lineno == 1 and name.lower() != "objecttype":
                raise FormatError("ObjectType", "must be the first header field (not a MetaImage file?)", p)
            self._add_field(name, value, lineno)
            if name.lower() == "elementdatafile":
                return value

    def _set_data_file(self, data_file: str) -> None:
        """Where the pixels are: after the header (``LOCAL``) or in one file beside it."""
        if data_file.upper() == "LOCAL":
            self.data_path = self.path
        elif data_file.upper() == "LIST" or "%" in data_file or " " in data_file:
            raise FormatError("ElementDataFile", f"{data_file!r}: only LOCAL or one data file is supported",
                              str(self.path))
        else:
            self.data_path = self.path.parent / data_file
            self._data_offset = 0

    def _read_nrrd_header(self, fh: IO[bytes]) -> None:
        import nrrd

        p = str(self.path)
        try:
            hdr = nrrd.read_header(fh)
        except (nrrd.NRRDError, ValueError, UnicodeDecodeError) as exc:
            raise FormatError("", f"not a readable NRRD header: {exc}", p) from None
        self._data_offset = fh.tell()
        self.header = {}
        self._frame_fields = {}
        for k, (name, value) in enumerate(hdr.items()):
            self._add_field(name, value if isinstance(value, str) else str(value), k + 1)
        sizes = [int(x) for x in hdr.get("sizes", [])]
        kinds = list(hdr.get("kinds", [])) or ["domain"] * (len(sizes) - 1) + ["list"]
        if len(kinds) != len(sizes) or not 2 <= len(sizes) <= 4:
            raise FormatError("kinds", f"{kinds} does not match sizes {sizes}", p)
        if kinds and kinds[0].lower() not in ("domain", "space"):  # "vector" first: channels
            self.channels = sizes[0]
            sizes, kinds = sizes[1:], kinds[1:]
        else:
            self.channels = 1
        self._set_geometry(sizes, [("domain" if k.lower() == "space" else k) for k in kinds], "sizes")
        t = str(hdr.get("type", ""))
        if t not in NRRD_TYPES:
            raise FormatError("type", f"{t!r} is not a supported NRRD pixel type", p)
        big = str(hdr.get("endian", "little")) == "big"
        self.dtype = np.dtype(("<", ">")[big] + NRRD_TYPES[t])
        enc = str(hdr.get("encoding", "raw"))
        if enc not in ("raw", "gzip", "gz"):
            raise FormatError("encoding", f"{enc!r}: only raw and gzip NRRD data is supported (as in PLUS)", p)
        self.compressed = enc != "raw"
        self._compressed_size = None
        self._wbits = 32 + zlib.MAX_WBITS  # gzip (or zlib) header, detected
        datafile = hdr.get("data file") or hdr.get("datafile")
        if datafile:
            self.data_path = self.path.parent / str(datafile)
            self._data_offset = 0
        else:
            self.data_path = self.path
        self.orientation = self.header.get("UltrasoundImageOrientation", "MF")
        self.image_type = self.header.get("UltrasoundImageType", "BRIGHTNESS")

    def _set_geometry(self, dims: list[int], kinds: list[str], key: str) -> None:
        p = str(self.path)
        domain = [d for d, k in zip(dims, kinds, strict=True) if k.lower() == "domain"]
        frames = [d for d, k in zip(dims, kinds, strict=True) if k.lower() in ("list", "time")]
        if len(domain) + len(frames) != len(dims) or len(frames) > 1 or len(domain) < 2:
            raise FormatError(key, f"axes {kinds}: expected two image axes (domain) and a frame axis (list/time)", p)
        if len(domain) == 3 and domain[2] > 1:
            raise FormatError(key, f"{dims}: frames of {domain[2]} slices (3-D frames) are not supported", p)
        self.cols, self.rows = domain[0], domain[1]
        self.n_frames = frames[0] if frames else 1
        if self.cols == 0 or self.rows == 0:
            self.n_frames = 0

    def _check(self) -> None:
        p = str(self.path)
        self.flip_cols, self.flip_rows = _flip_axes(self.orientation, "UltrasoundImageOrientation", p)
        if self.n_frames == 0 and self._frame_fields:  # tracking-only sequence: fields, no pixels
            self.n_frames = max(self._frame_fields) + 1
            self.rows = self.cols = 0
        bad = [k for k in self._frame_fields if k >= self.n_frames]
        if bad:
            raise FormatError(f"{FRAME_PREFIX}{bad[0]:04d}", f"frame field beyond the {self.n_frames} frames", p)
        self.frame_fields: list[dict[str, str]] = [self._frame_fields.get(k, {}) for k in range(self.n_frames)]
        self.frame_bytes = self.rows * self.cols * self.channels * self.dtype.itemsize
        if not self.compressed:
            try:
                size = self.data_path.stat().st_size
            except OSError as exc:
                raise FormatError("ElementDataFile", f"cannot read {self.data_path}: {exc.strerror}", p) from None
            need = self._data_offset + self.n_frames * self.frame_bytes
            if size < need:
                raise FormatError(
                    "ElementDataFile", f"pixel data truncated: {size} bytes, {need} needed for {self.n_frames} frames",
                    p,
                )
        elif not self.data_path.is_file():
            raise FormatError("ElementDataFile", f"data file {self.data_path} is missing", p)

    # -- per-frame fields ----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.n_frames

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of every frame."""
        return (self.rows, self.cols)

    def transform_names(self) -> list[str]:
        """Names of the transforms the frames hold, e.g. ``["ProbeToTracker", "ReferenceToTracker"]``."""
        names: dict[str, None] = {}
        for ff in self.frame_fields:
            for k in ff:
                if k.endswith("Transform") and len(k) > len("Transform"):
                    names[k[: -len("Transform")]] = None
        return list(names)

    def transform(self, k: int, name: str) -> tuple[np.ndarray | None, bool]:
        """Frame k's ``name`` transform (4x4, file units: mm) and whether its status is OK (None if absent)."""
        ff = self.frame_fields[k]
        field = transform_field(name)
        value = ff.get(field)
        if value is None:
            low = field.lower()
            field = next((f for f in ff if f.lower() == low), field)
            value = ff.get(field)
        if value is None:
            return None, False
        try:
            nums = [float(x) for x in value.split()]
        except ValueError:
            nums = []
        if len(nums) != 16 or not all(math.isfinite(x) for x in nums):
            raise FormatError(f"{FRAME_PREFIX}{k:04d}_{field}", "must be 16 finite numbers", str(self.path))
        status = ff.get(field + "Status", "OK").strip().upper()
        return np.array(nums).reshape(4, 4), status == "OK"

    def timestamp(self, k: int) -> float | None:
        """Frame k's ``Timestamp`` in s (None if absent)."""
        value = self.frame_fields[k].get("Timestamp")
        if value is None:
            return None
        try:
            t = float(value)
        except ValueError:
            t = math.nan
        if not math.isfinite(t):
            raise FormatError(f"{FRAME_PREFIX}{k:04d}_Timestamp", f"{value!r} is not a finite number", str(self.path))
        return t

    def image_ok(self, k: int) -> bool:
        """Whether frame k holds a valid image (``ImageStatus`` OK or absent)."""
        return self.frame_fields[k].get("ImageStatus", "OK").strip().upper() == "OK"

    # -- pixels --------------------------------------------------------------------------------------------
    def _to_image(self, buf: bytes | memoryview) -> np.ndarray:
        a = np.frombuffer(buf, dtype=self.dtype, count=self.rows * self.cols * self.channels)
        a = a.reshape((self.rows, self.cols, self.channels) if self.channels > 1 else (self.rows, self.cols))
        if self.flip_rows:
            a = a[::-1]
        if self.flip_cols:
            a = a[:, ::-1]
        return np.ascontiguousarray(a.astype(self.dtype.newbyteorder("="), copy=False))

    def frames(self, start: int = 0, step: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        """``(k, image)`` for k = start, start+step, ... : one frame in memory at a time."""
        if step < 1 or start < 0:
            raise ValueError("start >= 0 and step >= 1 are required")
        p = str(self.path)
        if self.frame_bytes == 0 or start >= self.n_frames:
            return
        with self.data_path.open("rb") as fh:
            fh.seek(self._data_offset)
            if not self.compressed:
                for k in range(start, self.n_frames, step):
                    fh.seek(self._data_offset + k * self.frame_bytes)
                    buf = fh.read(self.frame_bytes)
                    if len(buf) != self.frame_bytes:
                        raise FormatError("ElementDataFile", f"pixel data of frame {k} is truncated", p)
                    yield k, self._to_image(buf)
                return
            dec = zlib.decompressobj(self._wbits)
            remaining = self._compressed_size
            fb = self.frame_bytes
            last = start + (self.n_frames - 1 - start) // step * step
            pending = bytearray()
            for k in range(last + 1):
                while len(pending) < fb:
                    data = dec.unconsumed_tail
                    if not data:
                        want = _READ_CHUNK if remaining is None else min(_READ_CHUNK, remaining)
                        data = fh.read(want) if want > 0 else b""
                        if remaining is not None:
                            remaining -= len(data)
                        if not data or dec.eof:
                            raise FormatError(
                                "CompressedData", f"compressed pixel data ends in frame {k} of {self.n_frames}", p
                            )
                    try:
                        pending += dec.decompress(data, fb - len(pending))
                    except zlib.error as exc:
                        raise FormatError("CompressedData", f"corrupt pixel data in frame {k}: {exc}", p) from None
                if k >= start and (k - start) % step == 0:
                    yield k, self._to_image(bytes(pending[:fb]))
                del pending[:fb]


def _meta_geometry(reader: SequenceReader, h: dict[str, str], p: str) -> None:
    """``NDims``, ``DimSize`` and ``Kinds`` (missing: the last axis is the frame axis, as in PLUS)."""
    try:
        ndims = int(h.get("ndims", "3"))
        dims = [int(x) for x in h["dimsize"].split()]
    except KeyError:
        raise FormatError("DimSize", "missing", p) from None
    except ValueError:
        raise FormatError("DimSize", "NDims and DimSize must be integers", p) from None
    if not 2 <= ndims <= 4 or len(dims) != ndims or min(dims) < 0:
        raise FormatError("DimSize", f"{h['dimsize']!r} does not match NDims = {ndims} (2 to 4 axes)", p)
    kinds = h.get("kinds", "").split()
    if not kinds:  # PLUS: "Kinds not found ... Treating the last dimension as time"
        kinds = ["domain"] * (ndims - 1) + ["list"] if ndims > 2 else ["domain", "domain"]
    if len(kinds) != ndims:
        raise FormatError("Kinds", f"{h['kinds']!r} has {len(kinds)} entries for NDims = {ndims}", p)
    reader._set_geometry(dims, kinds, "DimSize")


def _meta_pixel_type(reader: SequenceReader, h: dict[str, str], p: str) -> None:
    """``ElementType`` and its byte order."""
    etype = h.get("elementtype", "")
    if etype not in MET_TYPES:
        raise FormatError("ElementType", f"{etype!r} is not one of {', '.join(MET_TYPES)}", p)
    msb = h.get("binarydatabyteordermsb", h.get("elementbyteordermsb", "False")).lower() == "true"
    reader.dtype = np.dtype(("<", ">")[msb] + MET_TYPES[etype])


def _meta_binary(reader: SequenceReader, h: dict[str, str], p: str) -> None:
    if h.get("binarydata", "True").lower() != "true":
        raise FormatError("BinaryData", "only binary pixel data is supported (as in PLUS)", p)


def _meta_int(field: str, attribute: str, default: int | None) -> Callable[[SequenceReader, dict[str, str], str], None]:
    """A handler setting ``attribute`` from an integer field (``default`` when the field is absent or empty)."""

    def parse(reader: SequenceReader, h: dict[str, str], p: str) -> None:
        text = h.get(field.lower(), "").strip()
        try:
            setattr(reader, attribute, int(text) if text else default)
        except ValueError:
            raise FormatError(field, "must be an integer", p) from None

    return parse


def _meta_compression(reader: SequenceReader, h: dict[str, str], p: str) -> None:
    """``CompressedData`` and, when compressed, ``CompressedDataSize`` (may be absent: read to the end)."""
    reader.compressed = h.get("compresseddata", "False").lower() == "true"
    reader._compressed_size = None
    if reader.compressed:
        _meta_int("CompressedDataSize", "_compressed_size", None)(reader, h, p)


#: The MetaImage header fields a reader understands, one handler each (after the geometry, in this order).
_META_PARSERS: tuple[Callable[[SequenceReader, dict[str, str], str], None], ...] = (
    _meta_geometry,
    _meta_pixel_type,
    _meta_binary,
    _meta_int("ElementNumberOfChannels", "channels", 1),
    _meta_compression,
)


class SequenceWriter:
    """Writes a PLUS sequence file (``.mha`` or ``.mhd`` + ``.raw``/``.zraw``) frame by frame.

    Pixels go to disk as each frame comes (zlib-compressed as one stream, like PLUS, or raw); the per-frame
    fields are kept (small) and the header is written on ``close``, then the file is renamed into place, so a
    half-written file never carries the final name. Leaving a ``with`` block through an exception still
    closes the file with the frames written so far: nothing recorded is lost.

    ``durable=True`` (a ``.mhd`` with raw pixels: a recording that must survive a crash, ``kill -9`` or a power
    cut) writes the pixels under their final name and rewrites the header in place (written beside it,
    fsync'ed, renamed over it) at the first frame, every ``checkpoint_s`` and on ``close``, after the pixels
    it lists are fsync'ed: at every instant the ``.mhd`` on disk is a valid sequence of the frames up to its
    last checkpoint (the ``.raw`` may hold a few frames more, which readers ignore).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        compress: bool = True,
        orientation: str = "MF",
        image_type: str = "BRIGHTNESS",
        fields: Mapping[str, str] | None = None,
        durable: bool = False,
        checkpoint_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".mha", ".mhd"):
            raise FormatError("", "a sequence file to write must end in .mha or .mhd (e.g. sweep.igs.mha)", str(path))
        if durable and (suffix != ".mhd" or compress):
            raise ValueError("a durable sequence is a .mhd with raw pixels (compress=False)")
        _flip_axes(orientation, "orientation", str(path))
        self.compress = compress
        self.orientation = orientation
        self.image_type = image_type
        self.fields = dict(fields or {})
        self.durable = durable
        self.checkpoint_s = float(checkpoint_s)
        #: frames the header on disk lists (durable mode)
        self.frames_on_disk = 0
        self._last_checkpoint = -math.inf
        self._frames: list[list[tuple[str, str]]] = []
        self._image_ok: list[bool] = []
        self._shape: tuple[int, ...] | None = None
        self._dtype: np.dtype | None = None
        self._closed = False
        if suffix == ".mha":
            self._data_path = self.path.with_name(self.path.name + ".pixels.partial")
            self._data_name = "LOCAL"
        else:
            stem = self.path.name[: -len(self.path.suffix)]
            self._data_name = stem + (".zraw" if compress else ".raw")
            self._data_path = self.path.with_name(self._data_name + ("" if durable else ".partial"))
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if durable and self.path.exists():
                raise FileExistsError(errno.EEXIST, "already exists", str(self.path))
            self._data = self._data_path.open("xb" if durable else "wb")
        except OSError as exc:
            raise FormatError("", f"cannot create: {exc.strerror or exc}", str(self.path)) from None
        self._zip = zlib.compressobj(6) if compress else None
        self._compressed_bytes = 0

    def __len__(self) -> int:
        return len(self._frames)

    def write(
        self,
        image: np.ndarray,
        *,
        timestamp_s: float,
        transforms: Mapping[str, np.ndarray | tuple[np.ndarray | None, bool] | None] | None = None,
        frame_number: int | None = None,
        fields: Mapping[str, str] | None = None,
        image_ok: bool = True,
    ) -> None:
        """Append one frame (MF orientation, 2-D) with its transforms, timestamp, number and extra fields.

        Transforms are 4x4 in mm (None or status False: written as INVALID); the timestamp in s."""
        if not math.isfinite(timestamp_s):
            raise ValueError("timestamp_s must be finite")
        ff: list[tuple[str, str]] = []
        for name, value in (transforms or {}).items():
            T, ok = value if isinstance(value, tuple) else (value, value is not None)
            if T is None:
                T, ok = np.eye(4), False
            T = np.asarray(T, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"transform {name} must be a finite 4x4 matrix")
            ff.append((transform_field(name), format_matrix(T)))
            ff.append((transform_field(name) + "Status", "OK" if ok else "INVALID"))
        ff.append(("Timestamp", f"{timestamp_s:.6f}"))
        if frame_number is not None:
            ff.append(("FrameNumber", str(int(frame_number))))
        self.write_fields(image, [*ff, *(fields or {}).items()], image_ok)

    def write_fields(self, image: np.ndarray, frame_fields: Iterable[tuple[str, str]], image_ok: bool = True) -> None:
        """Append one frame with its fields as they are to be written, e.g. copied from another sequence.

        Fields are (``Name``, ``value``): the ``Seq_FrameNNNN_`` lines but ``ImageStatus``."""
        if self._closed:
            raise ValueError(f"{self.path} is closed")
        img = np.asarray(image)
        if img.ndim not in (2, 3) or img.dtype.str[1:] not in _DTYPE_TO_MET:
            raise ValueError("a frame must be a 2-D (or rows x cols x channels) array of a MetaImage pixel type")
        if self._shape is None:
            self._shape, self._dtype = img.shape, img.dtype
        elif img.shape != self._shape or img.dtype != self._dtype:
            raise ValueError(f"frame {len(self._frames)} is {img.shape} {img.dtype}, not {self._shape} {self._dtype}")
        ff = [(str(k), str(v)) for k, v in frame_fields]
        for k, v in ff:
            if "\n" in v or "=" in k or k == "ImageStatus":
                raise ValueError(f"frame field {k!r} must be one line without '=' in its name (not ImageStatus)")
        data = np.ascontiguousarray(img, dtype=img.dtype.newbyteorder("<")).tobytes()
        try:
            if self._zip is not None:
                out = self._zip.compress(data)
                self._compressed_bytes += len(out)
                self._data.write(out)
            else:
                self._data.write(data)
        except OSError as exc:
            raise FormatError("", f"cannot write pixels: {exc.strerror or exc}", str(self.path)) from None
        self._frames.append(ff)
        self._image_ok.append(bool(image_ok))
        if self.durable and time.monotonic() - self._last_checkpoint >= self.checkpoint_s:
            self.checkpoint()

    def _header(self) -> str:
        rows, cols = (self._shape or (0, 0))[:2]
        channels = self._shape[2] if self._shape is not None and len(self._shape) == 3 else 1
        n = len(self._frames)
        etype = _DTYPE_TO_MET[(self._dtype or np.dtype("u1")).str[1:]]
        fields: list[tuple[str, str]] = [
            ("ObjectType", "Image"),
            ("NDims", "3"),
            ("AnatomicalOrientation", "RAI"),
            ("BinaryData", "True"),
            ("BinaryDataByteOrderMSB", "False"),
            ("CenterOfRotation", "0 0 0"),
            ("CompressedData", "True" if self.compress else "False"),
        ]
        if self.compress:
            fields.append(("CompressedDataSize", str(self._compressed_bytes)))
        fields += [
            ("DimSize", f"{cols} {rows} {n}"),
            ("ElementNumberOfChannels", str(channels)),
            ("ElementSpacing", "1 1 1"),
            ("ElementType", etype),
            ("Kinds", "domain domain list"),
            ("Offset", "0 0 0"),
            ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
            ("UltrasoundImageOrientation", self.orientation),
            ("UltrasoundImageType", self.image_type),
        ]
        known = {k.lower() for k, _ in fields} | {"elementdatafile"}
        fields += [(k, str(v)) for k, v in self.fields.items() if k.lower() not in known]
        lines = [f"{k} = {v}" for k, v in fields]
        for i, ff in enumerate(self._frames):
            lines += [f"{FRAME_PREFIX}{i:04d}_{k} = {v}" for k, v in ff]
            lines.append(f"{FRAME_PREFIX}{i:04d}_ImageStatus = {'OK' if self._image_ok[i] else 'INVALID'}")
        lines.append(f"ElementDataFile = {self._data_name}")
        return "\n".join(lines) + "\n"

    def checkpoint(self) -> None:
        """Durable mode: fsync the pixels, then replace the header on disk by one listing every frame so far."""
        if not self.durable:
            raise ValueError("checkpoint() is for durable sequences")
        try:
            self._data.flush()
            os.fsync(self._data.fileno())
            tmp = self.path.with_name(self.path.name + ".partial")
            with tmp.open("wb") as out:
                out.write(self._header().encode("latin-1"))
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, self.path)
            _fsync_dir(self.path.parent)
        except OSError as exc:
            raise FormatError("", f"cannot write: {exc.strerror or exc}", str(self.path)) from None
        self.frames_on_disk = len(self._frames)
        self._last_checkpoint = time.monotonic()

    def close(self) -> None:
        """Finish the pixel stream, write the header, move the file(s) into place (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.durable:
            try:
                self.checkpoint()
            finally:
                self._data.close()
            return
        p = str(self.path)
        try:
            if self._zip is not None:
                tail = self._zip.flush()
                self._compressed_bytes += len(tail)
                self._data.write(tail)
            self._data.close()
            header = self._header().encode("latin-1")
            final_tmp = self.path.with_name(self.path.name + ".partial")
            with final_tmp.open("wb") as out:
                out.write(header)
                if self._data_name == "LOCAL":
                    with self._data_path.open("rb") as src:
                        shutil.copyfileobj(src, out, _READ_CHUNK)
                out.flush()
                os.fsync(out.fileno())
            if self._data_name == "LOCAL":
                self._data_path.unlink()
            else:
                os.replace(self._data_path, self.path.with_name(self._data_name))
            os.replace(final_tmp, self.path)
        except OSError as exc:
            raise FormatError("", f"cannot write: {exc.strerror or exc}", p) from None

    def abort(self) -> None:
        """Give up a (non-durable) file: its partial files are removed, nothing appears under its name."""
        if self._closed:
            return
        self._closed = True
        self._data.close()
        if not self.durable:
            self._data_path.unlink(missing_ok=True)

    @property
    def data_path(self) -> Path:
        """Where the pixels are being written."""
        return self._data_path

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (where the platform allows opening a folder)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def copy_sequence(
    source: SequenceReader,
    out: str | Path,
    *,
    compress: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write ``source`` again as ``out``, frame by frame, with every header and frame field; returns ``out``.

    E.g. a durable ``.igs.mhd`` packed into one ``.igs.mha``."""
    w = SequenceWriter(out, compress=compress, image_type=source.image_type, fields=source.header)
    try:
        n = len(source)
        for k, image in source.frames():
            ff = [(name, value) for name, value in source.frame_fields[k].items() if name.lower() != "imagestatus"]
            w.write_fields(image, ff, source.image_ok(k))
            if progress is not None:
                progress(k + 1, n)
    except BaseException:
        w.abort()  # an incomplete copy never carries the final name
        raise
    w.close()
    return Path(out)


def open_sequence(path: str | Path) -> SequenceReader:
    """Open a PLUS sequence file (.igs.mha, .igs.mhd, .igs.nrrd, .nhdr) for streaming."""
    return SequenceReader(path)


def is_sequence_file(path: str | Path) -> bool:
    """True for the names of PLUS sequence files (``.mha``, ``.mhd``, ``.nrrd``, ``.nhdr``)."""
    return Path(path).suffix.lower() in (".mha", ".mhd", ".nrrd", ".nhdr")
