"""Volume reconstruction: agreement with PLUS's regression references, and the semantics of each option checked
against independent computations on synthetic sweeps (varied poses and seeds)."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from usrobot.formats.plus_xml import read_plus_config
from usrobot.formats.sequence import SequenceWriter, open_sequence
from usrobot.interfaces import ConfigError
from usrobot.reconstruction.holes import fill_holes
from usrobot.reconstruction.options import HoleFillingElement, ReconstructionOptions
from usrobot.reconstruction.reconstruct import Reconstructor, Volume, output_grid, reconstruct_sequence
from usrobot.reconstruction.straightness import string_straightness

#: one worker loads the compiled kernels (numba's cache, per process and function)
pytestmark = pytest.mark.xdist_group("numba_kernels")

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "plus-volrec"
needs_plus_data = pytest.mark.skipif(
    not (DATA / "SpinePhantomFreehand.igs.mha").is_file(),
    reason=f"PLUS regression data not found in {DATA} (../shared beside the checkout)",
)


def _rot(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(rng.uniform(-max_deg, max_deg))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def sweep_poses(rng: np.random.Generator, n: int, px_mm: float = 0.3, step_mm: float = 0.4) -> list[np.ndarray]:
    """Reference_T_Image of a tilted linear sweep: pixel size px_mm, frames step_mm apart."""
    R0 = _rot(rng, 40)
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = (R0 @ _rot(rng, 3)) * px_mm
        T[:3, 3] = rng.uniform(-50, 50, 3) * 0 + R0 @ np.array([0.0, 0.0, step_mm * k]) + [10.0, -20.0, 5.0]
        out.append(T)
    return out


def make_rec(opts: ReconstructionOptions, poses: list[np.ndarray], shape: tuple[int, int], dtype=np.uint8):
    origin, extent = output_grid(poses, shape, opts)
    return Reconstructor(opts, shape, origin, extent, dtype)


def voxel_of(rec: Reconstructor, T: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Independent NN mapping (doubles, round half up): (rows, cols, 3) voxel indices (x, y, z) of the pixels."""
    rows, cols = shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    P = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size), np.ones(xx.size)])
    q = (np.linalg.inv(np.diag([*rec.spacing_mm, 1.0])) @ (T @ P - np.r_[rec.origin_mm, 0][:, None]))[:3]
    return np.floor(q + 0.5).astype(int).T.reshape(rows, cols, 3)


# ---------------------------------------------------------------------------------------------------------
@needs_plus_data
@pytest.mark.slow
@pytest.mark.parametrize("config, reference", [
    ("NN_MEAN", "vtkVolumeReconstructorTestNNMEANvolumeRef.mha"),
    ("LN_MAXI", "vtkVolumeReconstructorTestLNMAXIvolumeRef.mha"),
])
def test_agrees_with_plus_regression_references(config: str, reference: str) -> None:
    from usrobot.formats.volume import read_volume

    cfg = read_plus_config(DATA / f"PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_{config}.xml")
    vol = reconstruct_sequence(open_sequence(DATA / "SpinePhantomFreehand.igs.mha"), cfg.reconstruction,
                               cfg.transforms)
    ref, ref_origin, ref_spacing = read_volume(DATA / reference)
    assert vol.data.shape == ref.shape == (105, 106, 147)
    assert np.allclose(vol.origin_mm, ref_origin, rtol=5e-6, atol=0)  # the reference prints 6 digits
    assert np.array_equal(vol.spacing_mm, ref_spacing)
    ours, theirs = vol.data.astype(int), ref.astype(int)
    a, b = ours > 0, theirs > 0  # PLUS's file holds gray levels only: 0 = not filled
    mask_agreement = (a & b).sum() / (a | b).sum()
    both = a & b
    within1 = float(np.mean(np.abs(ours[both] - theirs[both]) <= 1))
    corr = float(np.corrcoef(ours[both], theirs[both])[0, 1])
    print(f"{config}: mask {mask_agreement:.5f}, +-1 {within1:.5f}, corr {corr:.6f}, "
          f"identical voxels {np.mean(ours == theirs):.6f}")
    assert mask_agreement >= 0.99 and within1 >= 0.99 and corr > 0.99
    assert np.mean(ours == theirs) >= 0.999  # today: every voxel identical


# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_grid_is_the_bounding_box_of_the_frame_corners(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (40, 50)
    poses = sweep_poses(rng, 12)
    opts = ReconstructionOptions(OutputSpacing=(0.7, 0.5, 0.9))
    origin, ext = output_grid(poses, shape, opts)
    corners = np.array([[0, 0, 0, 1], [49, 0, 0, 1], [0, 39, 0, 1], [49, 39, 0, 1]], float).T
    pts = np.hstack([(T @ corners)[:3] for T in poses])
    assert np.allclose(origin, pts.min(axis=1))
    span = pts.max(axis=1) - origin
    assert ext[::2] == (0, 0, 0)
    assert list(ext[1::2]) == [math.floor(s / sp + 0.5) for s, sp in zip(span, (0.7, 0.5, 0.9), strict=True)]
    clipped = ReconstructionOptions(OutputSpacing=(0.7, 0.5, 0.9), ClipRectangleOrigin=(10, 5),
                                    ClipRectangleSize=(20, 10))
    o2, _ = output_grid(poses, shape, clipped)
    c2 = np.array([[10, 5, 0, 1], [30, 5, 0, 1], [10, 15, 0, 1], [30, 15, 0, 1]], float).T
    assert np.allclose(o2, np.hstack([(T @ c2)[:3] for T in poses]).min(axis=1))
    fixed = ReconstructionOptions(OutputSpacing=(1, 1, 1), OutputOrigin=(-5, 0, 2), OutputExtent=(0, 9, 2, 5, 0, 3))
    o3, e3 = output_grid(poses, shape, fixed)
    assert o3.tolist() == [-5, 0, 2] and e3 == (0, 9, 2, 5, 0, 3)
    assert make_rec(fixed, poses, shape).data.shape == (4, 4, 10)


@pytest.mark.parametrize("seed", [4, 5])
@pytest.mark.parametrize("optimization", ["FULL", "PARTIAL"])
def test_nearest_latest_and_maximum_match_an_independent_mapping(seed: int, optimization: str) -> None:
    rng = np.random.default_rng(seed)
    shape = (30, 40)
    poses = sweep_poses(rng, 6)
    frames = [rng.integers(1, 256, shape, dtype=np.uint8) for _ in poses]
    for mode in ("LATEST", "MAXIMUM"):
        opts = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode=mode, Optimization=optimization)
        rec = make_rec(opts, poses, shape)
        expect = np.zeros_like(rec.data)
        nz, ny, nx = expect.shape
        for im, T in zip(frames, poses, strict=True):
            rec.add(im, T)
            v = voxel_of(rec, T, shape).reshape(-1, 3)
            ok = np.all((v >= 0) & (v < [nx, ny, nz]), axis=1)
            x, y, z, val = v[ok, 0], v[ok, 1], v[ok, 2], im.reshape(-1)[ok]
            if mode == "LATEST":
                expect[z, y, x] = val  # numpy: the last of repeated indices wins, pixels in raster order
            else:
                np.maximum.at(expect, (z, y, x), val)
        agree = np.mean(rec.data == expect)
        assert agree > (0.999 if optimization == "FULL" else 0.99999), (mode, agree)  # fixed point: near-ties
        assert np.array_equal(rec.accumulation > 0, expect > 0) or optimization == "FULL"


@pytest.mark.parametrize("seed", [6, 7])
def test_mean_accumulates_in_integers_like_plus(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (30, 40)
    poses = sweep_poses(rng, 5, px_mm=0.1, step_mm=0.1)  # many pixels per voxel
    opts = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), Optimization="PARTIAL")
    rec = make_rec(opts, poses, shape)
    nz, ny, nx = rec.data.shape
    seq: dict[tuple[int, int, int], list[int]] = {}  # pixel values per voxel, in pasting order
    for T in poses:
        im = rng.integers(0, 256, shape, dtype=np.uint8)
        rec.add(im, T)
        v = voxel_of(rec, T, shape).reshape(-1, 3)
        for (x, y, z), val in zip(v, im.reshape(-1), strict=True):
            if 0 <= x < nx and 0 <= y < ny and 0 <= z < nz:
                seq.setdefault((z, y, x), []).append(int(val))
    worst = 0.0
    for key, vals in seq.items():
        m, a = 0, 0  # PLUS: v = (256 in + v a) // (a + 256), a += 256, in Python integers
        for val in vals:
            m, a = (256 * val + m * a) // (a + 256), a + 256
        assert rec.data[key] == m and rec.accumulation[key] == min(a, 65535), key
        bias = np.mean(vals) - m  # truncation at every step: below the float mean, by at most (n-1)/2
        assert -1e-9 <= bias <= (len(vals) - 1) / 2
        worst = max(worst, bias)
    assert worst > 2 and max(len(v) for v in seq.values()) > 10  # the float mean would differ here
    assert (rec.accumulation > 0).sum() == len(seq)


@pytest.mark.parametrize("interp", ["NEAREST_NEIGHBOR", "LINEAR"])
@pytest.mark.parametrize("mode", ["MEAN", "MAXIMUM", "LATEST"])
def test_constant_frames_give_a_constant_volume(interp: str, mode: str) -> None:
    rng = np.random.default_rng(8)
    shape = (25, 35)
    poses = sweep_poses(rng, 6)
    opts = ReconstructionOptions(OutputSpacing=(0.6, 0.6, 0.6), Interpolation=interp, CompoundingMode=mode)
    rec = make_rec(opts, poses, shape)
    for T in poses:
        rec.add(np.full(shape, 117, np.uint8), T)
    vol = rec.result()
    filled = vol.accumulation > 0
    assert filled.sum() > 100
    assert np.all(vol.data[filled] == 117)
    # LINEAR MEAN, as PLUS: a corner weight under 1/512 rounds to accumulation 0 but still sets the value
    assert set(np.unique(vol.data[~filled])) <= ({0, 117} if (interp, mode) == ("LINEAR", "MEAN") else {0})
    assert vol.frames_pasted == 6


def test_linear_spreads_each_pixel_over_eight_voxels_with_trilinear_weights() -> None:
    opts = ReconstructionOptions(OutputSpacing=(1, 1, 1), Interpolation="LINEAR", CompoundingMode="MEAN",
                                 OutputOrigin=(0, 0, 0), OutputExtent=(0, 4, 0, 4, 0, 4))
    T = np.eye(4)
    T[:3, 3] = [1.25, 2.5, 1.75]  # the single pixel lands between eight voxels
    rec = Reconstructor(opts, (1, 1), np.zeros(3), opts.output_extent)
    rec.add(np.full((1, 1), 200, np.uint8), T)
    acc = rec.accumulation.astype(float) / 256
    w = {(x, y, z): (1 - abs(x - 1.25)) * (1 - abs(y - 2.5)) * (1 - abs(z - 1.75))
         for x in (1, 2) for y in (2, 3) for z in (1, 2)}
    for (x, y, z), wt in w.items():
        assert acc[z, y, x] == pytest.approx(wt, abs=1 / 256)
        assert rec.data[z, y, x] == 200
    assert acc.sum() == pytest.approx(1.0, abs=4 / 256) and (rec.accumulation > 0).sum() == 8


def test_fan_clip_rectangle_rejection_and_skip_interval() -> None:
    rng = np.random.default_rng(9)
    shape = (60, 80)
    rows, cols = np.mgrid[0:60, 0:80]
    fox, foy = 40.0, -10.0
    angle = np.degrees(np.arctan2(cols - fox, rows - foy))
    radius = np.hypot(cols - fox, rows - foy)
    # PLUS keeps one pixel inside the fan lines and the outer radius, but its inner cut (FanRadiusStart)
    # is one pixel short of the circle: pixels down to radius 19 are pasted
    inside = (np.abs(angle) < 25) & (radius < 60) & (radius > 18.5)
    im = np.where(inside, 50, 200).astype(np.uint8)
    poses = sweep_poses(rng, 4)
    fan = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode="MAXIMUM", FanAnglesDeg=(-25, 25),
                                FanOriginPixel=(fox, foy), FanRadiusStartPixel=20, FanRadiusStopPixel=60)
    rec = make_rec(fan, poses, shape)
    for T in poses:
        rec.add(im, T)
    assert rec.data.max() == 50 and (rec.data == 50).sum() > 200  # nothing from outside the fan
    core = (np.abs(angle) < 22) & (radius < 57) & (radius > 22)
    rec_core = make_rec(fan, poses, shape)
    for T in poses:
        rec_core.add(np.where(core, 80, 0).astype(np.uint8), T)
    nn = make_rec(ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode="MAXIMUM"), poses, shape)
    for T in poses:
        nn.add(np.where(core, 80, 0).astype(np.uint8), T)
    assert np.array_equal(rec_core.data == 80, nn.data == 80)  # everything well inside the fan is pasted
    clip = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode="MAXIMUM",
                                 ClipRectangleOrigin=(20, 10), ClipRectangleSize=(30, 25))
    im2 = np.full(shape, 200, np.uint8)
    im2[10:36, 20:51] = 60  # the clip rectangle, PLUS's inclusive extent [20, 50] x [10, 35]
    rec = make_rec(clip, poses, shape)
    for T in poses:
        rec.add(im2, T)
    assert rec.data.max() == 60 and (rec.data == 60).sum() > 100
    rej = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode="MAXIMUM", PixelRejectionThreshold=100)
    rec = make_rec(rej, poses, shape)
    for T in poses:
        rec.add(np.where(rng.random(shape) < 0.5, 30, 150).astype(np.uint8), T)
    assert set(np.unique(rec.data)) == {0, 150}


def _sequence(tmp_path: Path, poses: list[np.ndarray], frames: list[np.ndarray], valid: list[bool]) -> Path:
    path = tmp_path / "sweep.igs.mha"
    with SequenceWriter(path) as w:
        for k, (T, im, ok) in enumerate(zip(poses, frames, valid, strict=True)):
            w.write(im, timestamp_s=0.1 * k, transforms={"ImageToReference": (T, ok)})
    return path


def test_sequence_reconstruction_skips_invalid_and_every_other_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(10)
    shape = (20, 30)
    poses = sweep_poses(rng, 8, step_mm=3.0)  # frames far apart: each has its own voxels
    frames = [np.full(shape, 10 * (k + 1), np.uint8) for k in range(8)]
    valid = [k != 2 for k in range(8)]
    path = _sequence(tmp_path, poses, frames, valid)
    opts = ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5), CompoundingMode="LATEST", SkipInterval=2)
    vol = reconstruct_sequence(open_sequence(path), opts)
    assert vol.frames_pasted == 3 and vol.frames_skipped_invalid == 1
    assert set(np.unique(vol.data)) == {0, 10, 50, 70}  # frames 0, 4, 6 (2 invalid; odd ones skipped)
    full = reconstruct_sequence(open_sequence(path), ReconstructionOptions(OutputSpacing=(0.5, 0.5, 0.5)))
    assert full.frames_pasted == 7 and 30 not in np.unique(full.data)
    with pytest.raises(ConfigError, match="ImageToReference"):
        reconstruct_sequence(open_sequence(_sequence(tmp_path, poses, frames, [False] * 8)), opts)


def test_reconstruction_streams_its_frames(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    shape = (100, 120)
    poses = sweep_poses(rng, 20, step_mm=0.5)
    peaks = []
    for n in (40, 200):  # the same grid (poses repeat), five times the frames
        path = tmp_path / f"long{n}.igs.mha"
        with SequenceWriter(path) as w:
            for k in range(n):
                w.write(rng.integers(0, 256, shape, dtype=np.uint8), timestamp_s=0.04 * k,
                        transforms={"ImageToReference": poses[k % len(poses)]})
        seq = open_sequence(path)
        tracemalloc.start()
        vol = reconstruct_sequence(seq, ReconstructionOptions(OutputSpacing=(1.0, 1.0, 1.0)))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert vol.frames_pasted == n
    frame = shape[0] * shape[1]
    assert peaks[1] < peaks[0] + 10 * frame, peaks  # 160 more frames (1.9 MB) cost no memory


def test_hole_filling_kernels() -> None:
    rng = np.random.default_rng(13)
    x = np.mgrid[0:12, 0:14, 0:16][2]
    ramp = (10 * x + 3).astype(np.uint8)
    acc = np.full(ramp.shape, 256, np.uint16)
    holes = rng.random(ramp.shape) < 0.15
    holes[:, :, [0, 15]] = False
    acc[holes] = 0
    vol = np.where(holes, 0, ramp).astype(np.uint8)
    stick = fill_holes(vol, acc, (HoleFillingElement(Type="STICK", StickLengthLimit=9, NumberOfSticksToUse=1),))
    assert np.array_equal(stick[~holes], ramp[~holes])
    assert np.all(np.abs(stick[holes].astype(int) - ramp[holes]) <= 10)  # between the stick's ends
    line = np.zeros((1, 1, 5), np.uint8)
    line[0, 0, [0, 4]] = [20, 100]
    lacc = np.zeros((1, 1, 5), np.uint16)
    lacc[0, 0, [0, 4]] = 256
    one = fill_holes(line, lacc, (HoleFillingElement(Type="STICK", StickLengthLimit=9, NumberOfSticksToUse=1),))
    # PLUS's stick weights: total = fwd + rvs + 1, value = rvs_val (1 - w) + fwd_val w, w = (rvs + 1) / total,
    # truncated: x=1 (fwd 3, rvs 1) -> 20*3/5 + 100*2/5 = 52; x=2 (2, 2) -> 68; x=3 (1, 3) -> 20/5 + 100*4/5 = 84
    assert one[0, 0].tolist() == [20, 52, 68, 84, 100]
    const = np.where(holes, 0, 90).astype(np.uint8)
    for el in (HoleFillingElement(Type="GAUSSIAN", Size=3, Stdev=1, MinimumKnownVoxelsRatio=0.5),
               HoleFillingElement(Type="GAUSSIAN_ACCUMULATION", Size=3, Stdev=1, MinimumKnownVoxelsRatio=0.5),
               HoleFillingElement(Type="DISTANCE_WEIGHT_INVERSE", Size=3, MinimumKnownVoxelsRatio=0.5),
               HoleFillingElement(Type="NEAREST_NEIGHBOR", Size=3, MinimumKnownVoxelsRatio=0.1)):
        out = fill_holes(const, acc, (el,))
        inner = holes.copy()
        inner[[0, -1]], inner[:, [0, -1]] = False, False  # PLUS counts the cube's voxels outside the volume
        assert set(np.unique(out[holes])) <= {0, 90} and np.mean(out[inner] == 90) > 0.97, el.type
        assert np.array_equal(out[~holes], const[~holes])
    lonely = np.zeros((9, 9, 9), np.uint8)
    lacc = np.zeros((9, 9, 9), np.uint16)
    lonely[4, 4, 4], lacc[4, 4, 4] = 200, 256
    g = fill_holes(lonely, lacc, (HoleFillingElement(Type="GAUSSIAN", Size=3, Stdev=1, MinimumKnownVoxelsRatio=0.2),
                                  HoleFillingElement(Type="NEAREST_NEIGHBOR", Size=5, MinimumKnownVoxelsRatio=0.0)))
    # the Gaussian (1 of 27 known) refuses; NEAREST_NEIGHBOR (Size 5) fills within 2 voxels, not beyond
    assert g[4, 4, 5] == 200 and g[4, 6, 6] == 200 and g[4, 4, 7] == 0 and g[0, 0, 0] == 0


def test_options_from_xml_yaml_and_their_errors(tmp_path: Path) -> None:
    xml = tmp_path / "plus.xml"
    xml.write_text("""<PlusConfiguration version="2.1">
  <CoordinateDefinitions>
    <Transform From="Image" To="Probe" Matrix="0 0.1 0 1  0.1 0 0 2  0 0 -0.1 3  0 0 0 1"
      Error="0.5" Date="010125_101010"/>
  </CoordinateDefinitions>
  <VolumeReconstruction OutputSpacing="0.5 0.5 0.5" ClipRectangleOrigin="1 2" ClipRectangleSize="30 40"
    FanAngles="-20 20" FanOrigin="10 -5" FanDepth="300" Interpolation="LINEAR" CompoundingMode="LATEST"
    FillHoles="ON" SkipInterval="3" PixelRejectionThreshold="5" EnableFanAnglesAutoDetect="FALSE">
    <HoleFilling><HoleFillingElement Type="GAUSSIAN" Size="5" Stdev="1.5" MinimumKnownVoxelsRatio="0.3"/></HoleFilling>
  </VolumeReconstruction>
</PlusConfiguration>""")
    cfg = read_plus_config(xml)
    o = cfg.reconstruction
    assert o.fan_angles_deg == (-20, 20) and o.fan_origin_pixel == (10, -5) and o.fan_radius_stop_pixel == 300
    assert o.interpolation == "LINEAR" and o.compounding_mode == "LATEST" and o.fill_holes and o.skip_interval == 3
    assert o.hole_filling[0].type == "GAUSSIAN" and o.hole_filling[0].size == 5 and o.pixel_rejection_threshold == 5
    t = cfg.transform("image", "probe")
    assert t.error == 0.5 and t.date == "010125_101010" and t.matrix[0, 3] == 1
    yml = tmp_path / "recon.yaml"
    yml.write_text("VolumeReconstruction:\n  OutputSpacing: [0.5, 0.5, 0.5]\n  ClipRectangleOrigin: [1, 2]\n"
                   "  ClipRectangleSize: [30, 40]\n  FanAnglesDeg: [-20, 20]\n  FanOriginPixel: [10, -5]\n"
                   "  FanRadiusStopPixel: 300\n  Interpolation: LINEAR\n  CompoundingMode: LATEST\n  FillHoles: ON\n"
                   "  SkipInterval: 3\n  PixelRejectionThreshold: 5\n"
                   "  HoleFilling: [{Type: GAUSSIAN, Size: 5, Stdev: 1.5, MinimumKnownVoxelsRatio: 0.3}]\n")
    assert read_plus_config(yml).reconstruction == o
    bad = [
        ('OutputSpacing="0.5 0.5"', "OutputSpacing"),
        ('OutputSpacing="0.5 0.5 0.5" Interpolation="CUBIC"', "Interpolation"),
        ('OutputSpacing="0.5 0.5 0.5" Compunding="MEAN"', "Compunding.*unknown key"),
        ('OutputSpacing="0.5 0.5 0.5" FillHoles="ON"', "HoleFilling"),
        ('OutputSpacing="0.5 0.5 0.5" EnableFanAnglesAutoDetect="TRUE"', "EnableFanAnglesAutoDetect.*not supported"),
        ('OutputSpacing="0 0.5 0.5"', "OutputSpacing"),
    ]
    for attrs, match in bad:
        xml.write_text(f"<PlusConfiguration><VolumeReconstruction {attrs}/></PlusConfiguration>")
        with pytest.raises(ConfigError, match=match) as e:
            read_plus_config(xml)
        assert str(xml) in e.value.one_line()
    xml.write_text("<PlusConfiguration><VolumeReconstruction")
    with pytest.raises(ConfigError, match="XML syntax error"):
        read_plus_config(xml)


def _tube_volume(rng: np.random.Generator, direction: np.ndarray, bend_mm: float) -> tuple[Volume, float]:
    """A bright 1 mm string (straight, or bowed by bend_mm at its middle) in speckle; expected RMS (mm)."""
    spacing = np.array([0.4, 0.4, 0.4])
    shape = (70, 80, 90)
    origin = np.array([-18.0, -16.0, -14.0])
    z, y, x = np.mgrid[0 : shape[0], 0 : shape[1], 0 : shape[2]]
    P = np.stack([x, y, z], -1) * spacing + origin
    d = direction / np.linalg.norm(direction)
    n = np.cross(d, [0.3, 1, 0.1])
    n /= np.linalg.norm(n)
    t = P @ d
    half = 12.0
    off = bend_mm * (1 - (t / half) ** 2)  # parabola through the ends, bend_mm at the middle
    r = np.linalg.norm(P - np.outer(t, d).reshape(P.shape) - off[..., None] * n, axis=-1)
    data = np.where((r < 1.0) & (np.abs(t) < half), 220, rng.integers(0, 60, shape)).astype(np.uint8)
    vol = Volume(data, np.full(shape, 256, np.uint16), origin, spacing)
    ts = np.linspace(-half, half, 2001)
    c = np.outer(ts, d) + np.outer(bend_mm * (1 - (ts / half) ** 2), n)
    from usrobot.reconstruction.straightness import fit_line

    return vol, float(np.sqrt(np.mean(fit_line(c)[2] ** 2)))


@pytest.mark.parametrize("seed", [14, 15])
def test_straightness_of_a_string_in_a_volume(seed: int) -> None:
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=3)
    straight, _ = _tube_volume(rng, direction, 0.0)
    res = string_straightness(straight)
    assert res["rms_mm"] < 0.1 and res["length_mm"] > 20  # voxels of 0.4 mm
    assert abs(abs(np.dot(res["direction"], direction / np.linalg.norm(direction))) - 1) < 1e-3
    bent, expected = _tube_volume(rng, direction, 2.0)
    got = string_straightness(bent)["rms_mm"]
    assert expected > 0.5 and got == pytest.approx(expected, rel=0.15)


def test_reconstruct_command_writes_a_volume_slicer_can_read(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from usrobot.cli import main
    from usrobot.formats.volume import read_volume

    rng = np.random.default_rng(16)
    shape = (20, 30)
    poses = sweep_poses(rng, 6)
    seq = _sequence(tmp_path, poses, [np.full(shape, 90, np.uint8)] * 6, [True] * 6)
    cfg = tmp_path / "recon.yaml"
    cfg.write_text("VolumeReconstruction:\n  OutputSpacing: [0.6, 0.6, 0.6]\n  CompoundingMode: MAXIMUM\n")
    for out in ("v.mha", "v.nrrd"):
        assert main(["reconstruct", str(seq), "--config", str(cfg), "--out", str(tmp_path / out),
                     "--accumulation", str(tmp_path / ("acc_" + out)), "--quiet"]) == 0
        data, origin, spacing = read_volume(tmp_path / out)
        acc = read_volume(tmp_path / ("acc_" + out))[0]
        grid_origin, _ = output_grid(poses, shape, ReconstructionOptions(OutputSpacing=(0.6, 0.6, 0.6)))
        assert np.allclose(origin, grid_origin) and np.allclose(spacing, 0.6)
        assert set(np.unique(data)) == {0, 90} and np.array_equal(acc > 0, data > 0)
    assert "reconstructed 6 frames" in capsys.readouterr().out
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "x.mha"), "--spacing-mm", "1", "--quiet",
                 "--image-to-reference", "ImageToReference"]) == 0
    cfg.write_text("VolumeReconstruction:\n  OutputSpacing: [0.6, 0.6]\n")
    assert main(["reconstruct", str(seq), "--config", str(cfg), "--out", str(tmp_path / "y.mha")]) == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and "OutputSpacing" in err and len(err.strip().splitlines()) == 1
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "y.mha")]) == 2  # no options at all
    assert main(["reconstruct", str(tmp_path / "none.mha"), "--spacing-mm", "1", "--out", str(tmp_path / "y.mha")]) == 2
    assert "cannot read" in capsys.readouterr().err and not (tmp_path / "y.mha").exists()


def test_progress_line_only_on_a_terminal() -> None:
    import io

    from usrobot.progress import ProgressLine

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    plain, tty = io.StringIO(), Tty()
    for stream in (plain, tty):
        p = ProgressLine("reconstruct", stream=stream, min_interval_s=0.0)
        for k in range(1, 4):
            p(k, 3)
    assert plain.getvalue() == ""
    assert "reconstruct: 3/3 frames 100.0 %" in tty.getvalue() and tty.getvalue().endswith("\n")
