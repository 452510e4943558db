"""OpenIGTLink messages: the header (versions 1 and 2), IMAGE and STATUS bodies, the CRC.

Written from the public specification (openigtlink.org, ``igtl_header.h``, ``igtl_image.h``, ``igtl_status.h``): a
58-byte big-endian header ``version, type[12], device_name[20], timestamp, body_size, crc64``; the timestamp's upper
32 bits are seconds since 1970 (UTC), its lower 32 bits the fraction in 2^-32 s; the CRC is CRC-64/ECMA-182
(polynomial 0x42F0E1EBA9EA3693, no reflection, initial value and final XOR 0) over the body. A version-2 body starts
with an extended header (``ext_header_size, metadata_header_size, metadata_size, message_id``) and ends with the
metadata. An IMAGE body is a 72-byte image header (size, scalar type, the 3x4 matrix of the axes scaled by the
spacing and of the centre's position, mm) and the pixels, i fastest.

Why not pyigtl: its CRC runs in pure Python unless crcmod's C extension is built (and crcmod's C extension, a
byte-table loop, takes 1.6-2.6 ms for an 820x616 image here: over the issue's whole 2 ms budget), it packs a 2-D
array with the wrong axes unless shaped (1, H, W); the codec is small, and the CRC here is anycrc's (slice-by-16,
0.05 ms for the same image, the check value verified). The functions raise ``IgtlError`` for a message they cannot
take.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

HEADER = struct.Struct(">H12s20sQQQ")
HEADER_SIZE = HEADER.size  # 58
EXT_HEADER = struct.Struct(">HHII")
META_COUNT = struct.Struct(">H")  #: the metadata header's first field: its number of entries (8 bytes each)
IMAGE_HEADER = struct.Struct(">HBBBB3H12f3H3H")
IMAGE_HEADER_SIZE = IMAGE_HEADER.size  # 72
STATUS_HEADER = struct.Struct(">Hq20s")
#: IMAGE scalar types (``igtl_image.h``): only 8-bit unsigned pixels are ultrasound video
SCALAR_UINT8 = 3
ENDIAN_BIG, ENDIAN_LITTLE = 1, 2
COORD_RAS, COORD_LPS = 1, 2


class IgtlError(ValueError):
    """A message that breaks the specification (or this reader's bounds)."""


_CRC = None


def crc64(data: bytes | memoryview) -> int:
    """CRC-64/ECMA-182 of ``data``, as OpenIGTLink computes it (``igtl_util.c``)."""
    global _CRC
    if _CRC is None:
        import anycrc

        _CRC = anycrc.Model("CRC64-ECMA-182")
    return int(_CRC.calc(bytes(data)))


@dataclass(frozen=True)
class Header:
    """A message header."""

    version: int
    type: str
    device_name: str
    timestamp_s: float  #: seconds since 1970 (UTC); 0 when the sender gave none
    body_size: int
    crc: int


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


def unpack_header(raw: bytes) -> Header:
    """The header of the first 58 bytes; ``IgtlError`` for an unknown version or a type that is not text."""
    version, mtype, device, stamp, size, crc = HEADER.unpack(raw[:HEADER_SIZE])
    if version not in (1, 2):
        raise IgtlError(f"header version {version} (not 1 or 2)")
    name = _text(mtype)
    if not name or not name.isascii() or not name.isprintable():
        raise IgtlError(f"message type {mtype!r} is not a type name")
    return Header(version, name, _text(device), (stamp >> 32) + (stamp & 0xFFFFFFFF) / 2**32, size, crc)


def pack_message(mtype: str, device_name: str, content: bytes, timestamp_s: float = 0.0, version: int = 1,
                 message_id: int = 0) -> bytes:
    """A whole message: header + body (a version-2 body as the C++ library packs one without metadata)."""
    if version == 2:  # extended header, content, a metadata header of no entries (its count), no metadata
        content = EXT_HEADER.pack(EXT_HEADER.size, META_COUNT.size, 0, message_id) + content + META_COUNT.pack(0)
    seconds = int(timestamp_s)
    stamp = (seconds << 32) | min(round((timestamp_s - seconds) * 2**32), 0xFFFFFFFF)
    head = HEADER.pack(version, mtype.encode("ascii"), device_name.encode("ascii"), stamp, len(content),
                       crc64(content))
    return head + content


def content_of(header: Header, body: bytes) -> bytes:
    """The message's content: the body without a version-2 extended header and metadata."""
    if header.version == 1:
        return body
    if len(body) < EXT_HEADER.size:
        raise IgtlError(f"version-2 body of {len(body)} bytes has no extended header")
    ext_size, meta_header_size, meta_size, _msg_id = EXT_HEADER.unpack_from(body)
    end = len(body) - meta_header_size - meta_size
    if ext_size < EXT_HEADER.size or end < ext_size:
        raise IgtlError(f"version-2 sizes do not fit the body ({ext_size} + {meta_header_size} + {meta_size} "
                        f"of {len(body)} bytes)")
    return body[ext_size:end]


@dataclass(frozen=True)
class Image:
    """An IMAGE message's picture and geometry."""

    pixels: np.ndarray  #: (rows, cols) or (rows, cols, components) uint8
    matrix: np.ndarray  #: 4x4: columns i, j, k the axes scaled by the spacing (mm), the 4th the centre (mm)
    coordinate: int  #: ``COORD_RAS`` or ``COORD_LPS``


def pack_image(pixels: np.ndarray, matrix: np.ndarray | None = None, coordinate: int = COORD_RAS) -> bytes:
    """IMAGE content of a (rows, cols) or (rows, cols, 3) uint8 picture; ``matrix`` as ``Image.matrix``."""
    a = np.ascontiguousarray(pixels, dtype=np.uint8)
    rows, cols = a.shape[:2]
    comps = 1 if a.ndim == 2 else a.shape[2]
    M = np.eye(4) if matrix is None else np.asarray(matrix, dtype=float)
    values = [*M[:3, 0], *M[:3, 1], *M[:3, 2], *M[:3, 3]]
    head = IMAGE_HEADER.pack(1, comps, SCALAR_UINT8, ENDIAN_LITTLE, coordinate, cols, rows, 1, *values,
                             0, 0, 0, cols, rows, 1)
    return head + a.tobytes()


def unpack_image(content: bytes) -> Image:
    """The picture of IMAGE content: 8-bit unsigned, 1 or 3 components, one slice, the whole volume sent.

    ``IgtlError`` for anything else (another scalar type, a sub-volume, pixels missing)."""
    if len(content) < IMAGE_HEADER_SIZE:
        raise IgtlError(f"IMAGE content of {len(content)} bytes is shorter than its header")
    v = IMAGE_HEADER.unpack_from(content)
    _version, comps, scalar, _endian, coordinate = v[:5]
    ri, rj, rk = v[5:8]
    values = np.array(v[8:20], dtype=float)
    offset, sub = v[20:23], v[23:26]
    if scalar != SCALAR_UINT8:
        raise IgtlError(f"IMAGE scalar type {scalar} (only 3, 8-bit unsigned, is ultrasound video)")
    if comps not in (1, 3):
        raise IgtlError(f"IMAGE with {comps} components (1: grey, 3: RGB)")
    if rk != 1:
        raise IgtlError(f"IMAGE of {rk} slices (a 2-D frame has 1)")
    if tuple(offset) != (0, 0, 0) or tuple(sub) != (ri, rj, rk):
        raise IgtlError(f"IMAGE sub-volume {sub} at {offset} of {ri}x{rj}x{rk} (only whole frames)")
    n = ri * rj * comps
    if len(content) - IMAGE_HEADER_SIZE != n:
        raise IgtlError(f"IMAGE of {ri}x{rj}x{comps} needs {n} bytes of pixels, the message has "
                        f"{len(content) - IMAGE_HEADER_SIZE}")
    px = np.frombuffer(content, dtype=np.uint8, count=n, offset=IMAGE_HEADER_SIZE)
    pixels = px.reshape((rj, ri) if comps == 1 else (rj, ri, comps))
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = values[0:3], values[3:6], values[6:9], values[9:12]
    return Image(pixels, M, coordinate)


def pack_status(code: int = 1, subcode: int = 0, error_name: str = "", status: str = "") -> bytes:
    """STATUS content (code 1: OK), as PLUS Server's keep-alives."""
    return STATUS_HEADER.pack(code, subcode, error_name.encode("ascii")) + status.encode("ascii") + b"\0"

