"""PLUS sequence files (.igs.mha, .igs.mhd + .raw/.zraw, .igs.nrrd): PLUS's own files, round trips, tolerance,
streaming and refusals."""

from __future__ import annotations

import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from usrobot.formats import FormatError
from usrobot.formats.sequence import SequenceWriter, open_sequence

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "plus-volrec"
SPINE = DATA / "SpinePhantomFreehand.igs.mha"
NWIRE = DATA / "NwirePhantomFreehand.igs.mha"
needs_plus_data = pytest.mark.skipif(
    not SPINE.is_file() or not NWIRE.is_file(),
    reason=f"PLUS test data not found in {DATA} (../shared beside the checkout)",
)
RNG = np.random.default_rng(11)


def _header_lines(path: Path) -> list[str]:
    out = []
    with path.open("rb") as fh:
        for raw in fh:
            line = raw.decode("latin-1").rstrip("\n")
            out.append(line)
            if line.startswith("ElementDataFile"):
                return out
    return out


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-300, 300, 3)
    return T


@needs_plus_data
@pytest.mark.parametrize("name, n, invalid_stylus", [(SPINE, 21, False), (NWIRE, 97, True)])
def test_plus_files_read_like_simpleitk_reads_the_pixels(name: Path, n: int, invalid_stylus: bool) -> None:
    sitk = pytest.importorskip("SimpleITK")
    ref = sitk.GetArrayFromImage(sitk.ReadImage(str(name)))  # (frames, rows, cols), an independent reader
    seq = open_sequence(name)
    assert len(seq) == n and seq.shape == (616, 820) and seq.compressed and seq.orientation == "MFA"
    assert seq.transform_names() == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]
    got = 0
    for k, image in seq.frames():
        assert image.dtype == np.uint8 and np.array_equal(image, ref[k])
        got += 1
    assert got == n
    T, ok = seq.transform(0, "ProbeToTracker")
    assert ok and T[3].tolist() == [0, 0, 0, 1] and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
    assert seq.transform(0, "StylusToTracker")[1] is (not invalid_stylus)
    assert seq.transform(0, "NoSuchToTracker") == (None, False)
    ts = np.array([seq.timestamp(k) for k in range(n)])
    assert np.all(np.diff(ts) > 0)
    assert all(seq.image_ok(k) for k in range(n))


@needs_plus_data
def test_real_file_round_trips_through_every_written_form(tmp_path: Path) -> None:
    src = open_sequence(SPINE)
    frames = dict(src.frames(step=4))
    names = src.transform_names()
    for fname, compress in [("a.igs.mha", True), ("b.igs.mha", False), ("c.igs.mhd", True), ("d.igs.mhd", False)]:
        with SequenceWriter(tmp_path / fname, compress=compress, orientation="MFA") as w:
            for k, image in frames.items():
                w.write(image, timestamp_s=src.timestamp(k), transforms={n: src.transform(k, n) for n in names},
                        frame_number=k)
        back = open_sequence(tmp_path / fname)
        assert len(back) == len(frames) and back.compressed is compress
        for i, (_, image) in enumerate(back.frames()):
            src_k = list(frames)[i]
            assert np.array_equal(image, frames[src_k])
            for n in names:
                Ta, oka = back.transform(i, n)
                Tb, okb = src.transform(src_k, n)
                assert oka == okb and np.allclose(Ta, Tb, rtol=1e-9, atol=1e-9)
            assert back.timestamp(i) == pytest.approx(src.timestamp(src_k), abs=1e-6)
            assert back.frame_fields[i]["FrameNumber"] == str(src_k)
    assert (tmp_path / "c.igs.zraw").is_file() and (tmp_path / "d.igs.raw").is_file()  # as PLUS names them
    assert not list(tmp_path.glob("*.partial"))


def test_written_header_has_plus_field_order_and_fields(tmp_path: Path) -> None:
    path = tmp_path / "sweep.igs.mha"
    imgs = [RNG.integers(0, 256, (30, 40), dtype=np.uint8) for _ in range(3)]
    poses = [_random_pose(RNG) for _ in imgs]
    with SequenceWriter(path, fields={"Comment": "robot sweep"}) as w:
        for k, (im, T) in enumerate(zip(imgs, poses, strict=True)):
            w.write(im, timestamp_s=10.0 + 0.04 * k, frame_number=k + 100,
                    transforms={"ProbeToReference": T, "ImageToReference": (T, k != 1)}, image_ok=k != 2)
    lines = _header_lines(path)
    assert lines[0] == "ObjectType = Image" and lines[1] == "NDims = 3"
    assert lines[-1] == "ElementDataFile = LOCAL"
    head = dict(line.split(" = ", 1) for line in lines)
    assert head["DimSize"] == "40 30 3" and head["Kinds"] == "domain domain list"
    assert head["ElementType"] == "MET_UCHAR" and head["ElementSpacing"] == "1 1 1"
    assert head["UltrasoundImageOrientation"] == "MF" and head["UltrasoundImageType"] == "BRIGHTNESS"
    assert head["CompressedData"] == "True" and int(head["CompressedDataSize"]) == path.stat().st_size - sum(
        len(x) + 1 for x in lines)
    assert head["Comment"] == "robot sweep"
    assert head["Seq_Frame0001_ImageToReferenceTransformStatus"] == "INVALID"
    assert head["Seq_Frame0001_ProbeToReferenceTransformStatus"] == "OK"
    assert head["Seq_Frame0002_ImageStatus"] == "INVALID" and head["Seq_Frame0000_ImageStatus"] == "OK"
    assert head["Seq_Frame0002_FrameNumber"] == "102" and head["Seq_Frame0001_Timestamp"] == "10.040000"
    seq = open_sequence(path)
    assert np.allclose(seq.transform(2, "ProbeToReference")[0], poses[2], atol=1e-7)
    assert seq.transform(1, "ImageToReference")[1] is False and not seq.image_ok(2)
    assert all(np.array_equal(a, b) for (_, a), b in zip(seq.frames(), imgs, strict=True))
    sitk = pytest.importorskip("SimpleITK")  # an independent reader sees the same pixels
    assert np.array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(path))), np.stack(imgs))


def _write_raw(path: Path, header: list[str], pixels: bytes) -> None:
    path.write_bytes(("\n".join(header) + "\n").encode() + pixels)


def test_tolerates_missing_kinds_extra_fields_and_flips_other_orientations(tmp_path: Path) -> None:
    img = RNG.integers(0, 256, (2, 5, 7), dtype=np.uint8)  # 2 frames of 5 rows x 7 cols, stored as UN
    stored = img[:, ::-1, ::-1]
    header = ["ObjectType = Image", "NDims = 3", "DimSize = 7 5 2", "ElementType = MET_UCHAR",
              "BinaryData = True", "UltrasoundImageOrientation = UN", "SomeVendorField = 42",
              "Seq_Frame0000_StylusToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
              "Seq_Frame0001_Timestamp = 1.5", "ElementDataFile = LOCAL"]
    path = tmp_path / "x.igs.mha"
    _write_raw(path, header, stored.tobytes())
    seq = open_sequence(path)
    assert len(seq) == 2 and seq.shape == (5, 7) and seq.header["SomeVendorField"] == "42"
    assert [np.array_equal(im, img[k]) for k, im in seq.frames()] == [True, True]
    assert seq.transform(0, "StylusToTracker")[1] is True and seq.transform(1, "StylusToTracker")[0] is None
    assert seq.timestamp(0) is None and seq.timestamp(1) == 1.5


def test_nrrd_sequences_raw_and_gzip(tmp_path: Path) -> None:
    nrrd = pytest.importorskip("nrrd")
    img = RNG.integers(0, 256, (3, 6, 9), dtype=np.uint8)
    T = _random_pose(RNG)
    for enc in ("raw", "gzip"):
        path = tmp_path / f"s_{enc}.igs.nrrd"
        header = {"kinds": ["domain", "domain", "list"], "encoding": enc, "UltrasoundImageOrientation": "MF",
                  "Seq_Frame0001_ProbeToTrackerTransform": " ".join(f"{x:.12g}" for x in T.ravel()),
                  "Seq_Frame0001_ProbeToTrackerTransformStatus": "OK", "Seq_Frame0002_Timestamp": "7.25"}
        nrrd.write(str(path), img.transpose(2, 1, 0), header)  # NRRD's first axis runs fastest (columns)
        seq = open_sequence(path)
        assert len(seq) == 3 and seq.shape == (6, 9) and seq.compressed is (enc == "gzip")
        assert all(np.array_equal(im, img[k]) for k, im in seq.frames())
        assert np.allclose(seq.transform(1, "ProbeToTracker")[0], T) and seq.timestamp(2) == 7.25


def test_reading_streams_one_frame_at_a_time(tmp_path: Path) -> None:
    rows, cols, n = 120, 160, 150  # 2.9 MB of pixels in all
    path = tmp_path / "long.igs.mha"
    with SequenceWriter(path) as w:
        for k in range(n):
            w.write(np.full((rows, cols), k % 251, np.uint8), timestamp_s=0.04 * k)
    seq = open_sequence(path)
    tracemalloc.start()
    total = 0
    for k, image in seq.frames():
        assert image[0, 0] == k % 251
        total += 1
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert total == n
    assert peak < 10 * rows * cols, f"peak {peak} bytes while streaming {n} frames of {rows * cols}"


def test_bad_files_are_one_line_errors_naming_file_and_field(tmp_path: Path) -> None:
    ok_head = ["ObjectType = Image", "NDims = 3", "DimSize = 4 3 2", "ElementType = MET_UCHAR",
               "ElementDataFile = LOCAL"]
    cases = [
        (ok_head, bytes(23), "ElementDataFile.*truncated"),
        ([*ok_head[:2], "DimSize = 4 3", *ok_head[3:]], bytes(24), "DimSize"),
        ([*ok_head[:3], "ElementType = MET_WEIRD", ok_head[-1]], bytes(24), "ElementType"),
        (ok_head[:-1], b"", "ElementDataFile.*header ends"),
        (["just some text"], b"", "line 1"),
        ([*ok_head[:4], "CompressedData = True", ok_head[-1]], b"not zlib data at all", "CompressedData.*corrupt"),
        ([*ok_head[:4], "Seq_Frame0005_Timestamp = 1", ok_head[-1]], bytes(24), "Seq_Frame0005"),
        ([*ok_head[:4], "UltrasoundImageOrientation = AMF", ok_head[-1]], bytes(24), "orientation"),
    ]
    for i, (head, pixels, match) in enumerate(cases):
        path = tmp_path / f"bad{i}.mha"
        _write_raw(path, head, pixels)
        with pytest.raises(FormatError, match=match) as e:
            seq = open_sequence(path)
            list(seq.frames())
        assert str(path) in e.value.one_line() and "\n" not in e.value.one_line()
    short = tmp_path / "short.mha"
    _write_raw(short, [*ok_head[:4], "CompressedData = True", ok_head[-1]], zlib.compress(bytes(12)))
    with pytest.raises(FormatError, match="ends in frame 1"):
        list(open_sequence(short).frames())
    with pytest.raises(FormatError, match=r"must end in \.mha or \.mhd"):
        SequenceWriter(tmp_path / "x.png")
    with pytest.raises(FormatError, match="cannot read"):
        open_sequence(tmp_path / "missing.mha")
