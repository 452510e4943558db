"""``usrobot reconstruct``: a PLUS sequence file -> a volume (.mha / .nrrd), with PLUS's options."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from usrobot.formats.plus_xml import CoordinateTransform, PlusConfig, read_plus_config
from usrobot.formats.transforms import split_name
from usrobot.formats.volume import VOLUME_SUFFIXES
from usrobot.interfaces import ConfigError
from usrobot.reconstruction.options import ReconstructionOptions


def build_options(
    config: str | None, calibration: str | None, spacing_mm: float | None, image_to_reference: str | None
) -> tuple[ReconstructionOptions, list[CoordinateTransform]]:
    """Options and static transforms from a PLUS device set / YAML and/or a usrobot calibration.json."""
    cfg = read_plus_config(config) if config else PlusConfig("<defaults>")
    opts = cfg.reconstruction
    if opts is None:
        if spacing_mm is None:
            raise ConfigError("VolumeReconstruction", "no reconstruction options: give --config (a PLUS device set "
                              "with <VolumeReconstruction>, or YAML) or --spacing-mm", config or "command line")
        opts = ReconstructionOptions(OutputSpacing=(spacing_mm,) * 3)
    elif spacing_mm is not None:
        opts = opts.model_copy(update={"output_spacing": (spacing_mm,) * 3})
    if image_to_reference:
        try:
            frm, to = split_name(image_to_reference)
        except ValueError as exc:
            raise ConfigError("--image-to-reference", str(exc), "command line") from None
        opts = opts.model_copy(update={"image_coordinate_frame": frm, "reference_coordinate_frame": to})
    static = list(cfg.transforms)
    if calibration:
        from usrobot.formats.export import load_calibration, plus_image_to_probe

        cal = Path(calibration)
        if cal.is_file() and cal.name != "calibration.json":
            raise ConfigError("--calibration", "give a campaign's calibration.json (or its folder)", calibration)
        info = load_calibration(cal.parent if cal.name == "calibration.json" else cal)
        M = plus_image_to_probe(info["calibration"], info["center_rc"])
        static = [t for t in static if not (t.from_frame.lower() == "image" and t.to_frame.lower() == "probe")]
        static.append(CoordinateTransform("Image", "Probe", M, info["pra_mean_mm"], info["date"]))
    return opts, static


@dataclass(frozen=True)
class ReconstructJob:
    """What ``usrobot reconstruct`` is asked: the sequence, the volume to write and the command's options."""

    sequence: str
    out: str
    config: str | None = None  #: PLUS device set or YAML (VolumeReconstruction, CoordinateDefinitions)
    calibration: str | None = None  #: usrobot calibration.json: ImageToProbe
    spacing_mm: float | None = None  #: isotropic OutputSpacing, overrides the config's
    image_to_reference: str | None = None  #: the transform to reconstruct in (PLUS's name)
    accumulation_out: str | None = None  #: also write the accumulation buffer here
    straightness: bool = False  #: fit the string in the volume and print its straightness
    progress: bool = True  #: progress bar on a terminal


def run_reconstruct(job: ReconstructJob) -> int:
    """The command: reconstruct, write the volume (and accumulation), print a summary line."""
    from usrobot.formats.sequence import open_sequence
    from usrobot.formats.volume import write_volume
    from usrobot.progress import ProgressLine
    from usrobot.reconstruction.reconstruct import reconstruct_sequence

    out, accumulation_out = job.out, job.accumulation_out
    for path, what in ((out, "--out"), (accumulation_out, "--accumulation")):
        if path is not None and Path(path).suffix.lower() not in VOLUME_SUFFIXES:
            raise ConfigError(what, f"{path}: a volume file ends in {', '.join(VOLUME_SUFFIXES)}", "command line")
    opts, static = build_options(job.config, job.calibration, job.spacing_mm, job.image_to_reference)
    seq = open_sequence(job.sequence)
    t0 = time.perf_counter()
    vol = reconstruct_sequence(seq, opts, static, ProgressLine("reconstruct") if job.progress else None)
    elapsed = time.perf_counter() - t0
    write_volume(out, vol.data, vol.origin_mm, vol.spacing_mm)
    if accumulation_out:
        write_volume(accumulation_out, vol.accumulation, vol.origin_mm, vol.spacing_mm)
    nz, ny, nx = vol.data.shape
    origin = [round(x, 6) for x in vol.origin_mm.tolist()]
    print(f"reconstructed {vol.frames_pasted} frames of {seq.path.name} ({vol.frames_skipped_invalid} without a valid "
          f"{opts.image_coordinate_frame}To{opts.reference_coordinate_frame}) into {nx} x {ny} x {nz} voxels of "
          f"{' x '.join(f'{s:g}' for s in vol.spacing_mm)} mm at {origin} mm ({100 * vol.filled.mean():.1f} % "
          f"filled, {opts.interpolation}, {opts.compounding_mode}{', holes filled' if opts.fill_holes else ''}) "
          f"in {elapsed:.2f} s: wrote {out}")
    if vol.accumulation_overflows:
        print(f"warning: {vol.accumulation_overflows} voxels received more than 255 pixels; use a finer "
              "OutputSpacing", file=sys.stderr)
    if job.straightness:
        from usrobot.reconstruction.straightness import string_straightness

        try:
            res = string_straightness(vol)
        except ValueError as exc:
            print(f"straightness: no string found ({exc})")
            return 1
        line = {k: v for k, v in res.items() if k != "centreline_mm"}
        print("straightness: " + json.dumps(line))
    return 0

