"""Run configuration: YAML (``yaml.safe_load``) into pydantic models, every error as one clear line.

Errors are ``ConfigError`` -> ``config error: FILE: key.path: reason`` (exit code 2). Nothing is opened here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from usrobot import registry
from usrobot.interfaces import ConfigError, DriverOptions
from usrobot.motion import StringMotion, SweepConfig
from usrobot.spatial import PAPER_ROUGH, PixelRC, SpatialCalibration
from usrobot.stamps import MIN_FIT_FRAMES

if TYPE_CHECKING:
    from usrobot.vision.params import VisionParams

MAX_CONFIG_BYTES = 1 << 20
#: deepest nesting of YAML nodes in a config (the root mapping is 1, a value in a section 3; ours reach 5): deeper is
#: refused as soon as the parser gets there: PyYAML's scanner costs time quadratic in the flow depth, and without a
#: limit of its own Python's recursion limit stops it, at a depth set by the caller's stack
MAX_YAML_DEPTH = 100
_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ImageSize(BaseModel):
    """Image size in pixels."""

    model_config = _STRICT
    rows: int = Field(default=576, ge=16, le=8192)
    cols: int = Field(default=768, ge=16, le=8192)


class ProbeConfig(BaseModel):
    """The probe's image geometry and the controller's (initial) spatial calibration."""

    model_config = _STRICT
    image_size_px: ImageSize = Field(default_factory=ImageSize)
    image_center_px: PixelRC | None = Field(
        default=None, description="(u0, v0); default: middle of the image"
    )
    initial_calibration: SpatialCalibration = PAPER_ROUGH
    # imaging settings the calibration is valid for (a calibration is specific to a depth); free text where
    # the scanner's own names are the best description; copied into calibration.json and the exports
    depth_m: float | None = Field(default=None, gt=0, le=0.5, description="imaging depth set on the scanner, m")
    model: str | None = Field(default=None, min_length=1, max_length=200, description="probe model (free text)")
    preset: str | None = Field(default=None, min_length=1, max_length=200, description="scanner preset (free text)")
    notes: str | None = Field(default=None, max_length=2000, description="other imaging settings (free text)")

    def center_rc(self) -> tuple[float, float]:
        if self.image_center_px is not None:
            return (self.image_center_px.row, self.image_center_px.col)
        return (self.image_size_px.rows / 2.0, self.image_size_px.cols / 2.0)



class GainConfig(BaseModel):
    """Control gain: constant lambda (paper) or adaptive (ViSP vpAdaptiveGain)."""

    model_config = _STRICT
    kind: Literal["constant", "adaptive"] = "constant"
    lambda_: float = Field(default=0.2, gt=0, le=50, alias="lambda")
    gain_at_zero: float = Field(default=2.0, gt=0, le=50)
    gain_at_infinity: float = Field(default=0.4, gt=0, le=50)
    slope_at_zero: float = Field(default=30.0, gt=0, le=1e6)
    secondary: float | None = Field(
        default=None, gt=0, le=50,
        description="own gain of the secondary (orientation) task; null = the same lambda as eq. (8)",
    )

    @model_validator(mode="after")
    def _order(self) -> GainConfig:
        if self.kind == "adaptive" and self.gain_at_infinity > self.gain_at_zero:
            raise ValueError("adaptive gain: gain_at_infinity must not exceed gain_at_zero")
        return self


class ConvergenceConfig(BaseModel):
    """When a servo task counts as converged."""

    model_config = _STRICT
    tolerance_px: float = Field(default=1.0, gt=0, le=100)
    theta_u_tolerance_deg: float = Field(default=0.5, gt=0, le=45)
    hold_frames: int = Field(default=5, ge=1, le=10000)
    frame_tolerance_px: float | None = Field(
        default=None, gt=0, le=100,
        description="each frame must be within this (px; default tolerance_px) and the frames' mean within "
        "tolerance_px: the fused fits of B-mode sections jitter by about 1 px per frame",
    )

    @model_validator(mode="after")
    def _frame_tolerance(self) -> ConvergenceConfig:
        if self.frame_tolerance_px is not None and self.frame_tolerance_px < self.tolerance_px:
            raise ValueError("frame_tolerance_px must not be below tolerance_px")
        return self


class EstimatorConfig(BaseModel):
    """Initial values of the on-line wire estimation (sec. III-C)."""

    model_config = _STRICT
    f0: float = Field(default=1000.0, gt=0, le=1e12)
    theta0_wire1: tuple[float, float, float, float] = (0.2, 0.2, 0.0, 0.0)
    theta0_wire2: tuple[float, float, float, float] = (-0.2, -0.2, 0.0, 0.0)
    forgetting: float = Field(default=1.0, gt=0.5, le=1.0)


class ServoConfig(BaseModel):
    """The ``servo:`` block: one visual-servo task (sec. III, V.B)."""

    model_config = _STRICT
    target_px: PixelRC = PixelRC(row=144, col=384)
    theta_u_deg: tuple[float, float, float] = (0.0, 5.0, 15.0)
    gain: GainConfig = Field(default_factory=GainConfig)
    rank3_threshold_px: float = Field(default=5.0, ge=0, le=1000)
    fusion_deadband_px: float = Field(
        default=0.0, ge=0, le=100,
        description="below this P1-P2 distance the control steers their midpoint only (labels unreliable); 0 = off",
    )
    law: Literal["paper", "decoupled"] = Field(
        default="paper",
        description="paper: eqs. (5)-(8); decoupled: rotation from the secondary task only (needs gain.secondary), "
        "translations regulate e1 and cancel the rotation's predicted image motion",
    )
    secondary_task_gate_px: float = Field(
        default=0.0, ge=0, le=10000,
        description="translations only from 3x this visual error (px) until back under it (hysteresis); 0 = off",
    )
    identity_dwell_frames: int = Field(
        default=0, ge=0, le=1000,
        description="frames after a P1/P2 label swap before the next may happen (servo/identity.py); 0 = none",
    )
    predict_features: bool = Field(
        default=True,
        description="tell the extractor where the twist sent moves the sections (eq. (3)) and the wires' separation "
        "direction; off for a replay, where the stand-in arm's motion does not move the recorded frames",
    )
    max_delay_s: float = Field(
        default=0.3, ge=0, le=5,
        description="with no image_source.time_offset_s set: the image delay the gains are kept stable for "
        "(lambda * (this + one frame period) <= 0.5, servo/delay.py); 0 declares the images on time",
    )
    compensate_delay: bool = Field(
        default=True,
        description="with a time offset set: predict the features at the command's instant from the late frame "
        "and the twists sent since (eq. (3), a Smith predictor); off: the gains are bounded by the offset instead",
    )
    delay_uncertainty_s: float = Field(
        default=0.01, ge=0, le=1,
        description="with the predictor: the delay it cannot know (scanner jitter, the offset's error), which "
        "bounds the gains with one frame period",
    )
    convergence: ConvergenceConfig = Field(default_factory=ConvergenceConfig)
    timeout_s: float = Field(default=60.0, gt=0, le=3600)
    max_lost_frames: int = Field(default=5, ge=0, le=1000)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)

    @model_validator(mode="after")
    def _decoupled_needs_secondary(self) -> ServoConfig:
        if self.law == "decoupled" and self.gain.secondary is None:
            raise ValueError("law 'decoupled' needs gain.secondary (the orientation task's own gain)")
        return self

    @field_validator("theta_u_deg")
    @classmethod
    def _angle(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if math.sqrt(sum(x * x for x in v)) >= 90.0:
            raise ValueError("rotation of more than 90 deg requested")
        return v


class WorkspaceBox(BaseModel):
    """Axis-aligned box in the base frame the probe origin must stay in."""

    model_config = _STRICT
    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBox:
        if any(a >= b for a, b in zip(self.min_m, self.max_m, strict=True)):
            raise ValueError("workspace box: every min_m must be below its max_m")
        return self


class SafetyConfig(BaseModel):
    """The ``safety:`` block: limits enforced by the controller whatever the driver."""

    model_config = _STRICT
    max_linear_m_s: float = Field(default=0.02, gt=0, le=0.5)
    max_angular_deg_s: float = Field(default=10.0, gt=0, le=180)
    max_linear_acc_m_s2: float = Field(default=0.5, gt=0, le=10)
    max_angular_acc_deg_s2: float = Field(default=200.0, gt=0, le=3600)
    workspace: WorkspaceBox | None = None
    max_workspace_radius_m: float | None = Field(
        default=0.08, gt=0, description="sphere around the start probe origin; null disables"
    )
    max_tilt_deg: float = Field(default=45.0, gt=0, le=180)


class PoseTarget(BaseModel):
    """One campaign pose: target pixel and orientation relative to the campaign's start orientation."""

    model_config = _STRICT
    target_px: PixelRC
    theta_u_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    holdout: bool = Field(
        default=False, description="a validation pose: recorded like the others, not used in the solve (PRA)"
    )


class PixelRegion(BaseModel):
    """Rectangle of target pixels."""

    model_config = _STRICT
    row_min: float
    row_max: float
    col_min: float
    col_max: float

    @model_validator(mode="after")
    def _ordered(self) -> PixelRegion:
        if self.row_min >= self.row_max or self.col_min >= self.col_max:
            raise ValueError("region: row_min < row_max and col_min < col_max are required")
        return self


class GeneratedPoses(BaseModel):
    """Poses drawn at random, spread so that every calibration parameter is observable."""

    model_config = _STRICT
    count: int = Field(default=20, ge=6, le=1000)
    seed: int = 1
    region_px: PixelRegion = PixelRegion(row_min=120, row_max=460, col_min=160, col_max=610)
    max_tilt_deg: float = Field(default=20.0, gt=1, le=60)


class VerificationConfig(BaseModel):
    """Re-run the servo task with the new calibration and compare (paper's second experiment)."""

    model_config = _STRICT
    enabled: bool = True


class CrossingCheckConfig(BaseModel):
    """The ``campaign.crossing_check:`` block: how each converged pose is verified before it is recorded.

    A step along the image normal either way must split the blob into two sections that move apart as the estimated
    wires predict (``usrobot/campaign/crossing.py``)."""

    model_config = _STRICT
    enabled: bool = True
    separation_px: float = Field(
        default=15.0, gt=0, le=500,
        description="the step aims at this section separation at either end (px; the sections must be apart)",
    )
    min_step_m: float = Field(default=0.001, gt=0, le=0.02, description="smallest step along the normal, either way")
    max_step_m: float = Field(
        default=0.006, gt=0, le=0.02,
        description="largest step along the normal, either way (B-mode sections, wide and with an echo below, are "
        "apart only some 25 px from each other: on slowly parting wires 4 mm left them one blob)",
    )
    correct: bool = Field(
        default=True,
        description="record the crossing measured by the step (plane on the crossing) instead of the held midpoint",
    )

    @model_validator(mode="after")
    def _ordered(self) -> CrossingCheckConfig:
        if self.min_step_m > self.max_step_m:
            raise ValueError("crossing_check: min_step_m must not exceed max_step_m")
        return self


class ModelRefinementConfig(BaseModel):
    """Solve eq. (2) on the samples so far and servo the next poses with that calibration (L_s, eq. 9)."""

    model_config = _STRICT
    enabled: bool = True
    after_samples: int = Field(
        default=6, ge=4, le=10000, description="first solve once this many poses are sampled, then after each"
    )
    max_residual_rms_m: float = Field(
        default=0.001, gt=0, le=0.1, description="a solve with a larger RMS residual is not used"
    )


class VolumeStraightnessConfig(BaseModel):
    """The straightness of the validation string also measured in a reconstructed volume.

    Each frame's window around the string's section is pasted (PLUS's nearest-neighbour MEAN) and the string's
    centreline fitted."""

    model_config = _STRICT
    enabled: bool = True
    voxel_size_m: float = Field(default=2.5e-4, ge=5e-5, le=0.005, description="isotropic voxel size, m")
    window_px: int = Field(default=48, ge=8, le=512, description="side of the square pasted around the string, px")


class ValidationSweepConfig(StringMotion):
    """The validation sweep over a straight string, whose reconstructed straightness is measured (sec. V.C).

    The motion's keys are ``usrobot.motion.StringMotion``'s."""

    enabled: bool = True
    start_offset_m: tuple[float, float, float] = Field(
        default=(0.0, 0.12, 0.0), description="base-frame offset of the sweep's start from the campaign start pose"
    )
    volume: VolumeStraightnessConfig = Field(default_factory=VolumeStraightnessConfig)


class TemporalCalibrationConfig(BaseModel):
    """The ``campaign.temporal_calibration:`` block: the scanner's time offset measured as the campaign's first phase.

    Only when ``image_source.time_offset_s`` is not set; the motion is ``usrobot latency``'s (its flags, same
    defaults and bounds: ``usrobot/latency.py``)."""

    model_config = _STRICT
    enabled: bool = False
    swing_px: float = Field(default=60.0, ge=30.0, le=1000.0, description="peak-to-peak swing of the sections (px of "
                            "probe.initial_calibration), as --swing-px")
    period_s: float = Field(default=2.4, ge=1.0, le=15.0, description="period of the motion (s), as --period-s")
    periods: int = Field(default=6, ge=5, le=15, description="periods of the motion, as --periods")

    @model_validator(mode="after")
    def _within(self) -> TemporalCalibrationConfig:
        if self.period_s * self.periods > 15.0 + 1e-9:
            raise ValueError(f"temporal_calibration: {self.periods} periods of {self.period_s:g} s are over 15 s of "
                             "motion")
        return self


class CampaignConfig(BaseModel):
    """The ``campaign:`` block: the poses and what to do with each."""

    model_config = _STRICT
    poses: list[PoseTarget] | None = None
    generate: GeneratedPoses | None = None
    hold_frames: int = Field(default=10, ge=1, le=1000)
    on_failure: Literal["continue", "abort"] = "continue"
    max_failures: int = Field(default=5, ge=0)
    verification: VerificationConfig = Field(default_factory=VerificationConfig)
    validation: ValidationSweepConfig = Field(default_factory=ValidationSweepConfig)
    robust_loss: Literal["linear", "soft_l1", "huber", "cauchy"] = "linear"
    servo: dict[str, Any] | None = Field(
        default=None,
        description="keys of the servo: block replaced for the campaign poses (law, gain, ...); the "
        "verification run keeps servo:",
    )
    refine_model: ModelRefinementConfig = Field(default_factory=ModelRefinementConfig)
    crossing_check: CrossingCheckConfig = Field(default_factory=CrossingCheckConfig)
    temporal_calibration: TemporalCalibrationConfig = Field(default_factory=TemporalCalibrationConfig)
    start_search_m: float = Field(
        default=0.0, ge=0.0, le=0.02,
        description="one blob at the start (two sections touching, or one): step the probe along its normal up to "
        "this far each way, looking for the two sections apart; 0 = no motion, refuse at once",
    )
    start_search_step_m: float = Field(default=0.002, gt=0.0, le=0.01)
    holdout_poses: int = Field(
        default=5, ge=0, le=100,
        description="validation poses generated like the others, not used in the solve (PRA); listed poses: "
        "those with holdout: true",
    )
    max_residual_rms_m: float = Field(
        default=0.0005, gt=0, le=0.1,
        description="a final solve (or the validation poses' PRA) with a larger RMS is not trusted: exit 1",
    )

    def servo_for_poses(self, servo: ServoConfig) -> ServoConfig:
        """The ``servo:`` block with this campaign's ``servo:`` keys replacing its own (pydantic-validated)."""
        if not self.servo:
            return servo
        return ServoConfig.model_validate({**servo.model_dump(by_alias=True), **self.servo})

    @field_validator("poses")
    @classmethod
    def _enough(cls, v: list[PoseTarget] | None) -> list[PoseTarget] | None:
        if v is not None and len(v) < 6:
            raise ValueError(f"at least 6 poses are needed to calibrate, {len(v)} given")
        if v is not None and sum(not p.holdout for p in v) < 6:
            raise ValueError(f"at least 6 poses without holdout are needed to calibrate, "
                             f"{sum(not p.holdout for p in v)} given")
        return v

    @model_validator(mode="after")
    def _one_source(self) -> CampaignConfig:
        if self.poses is not None and self.generate is not None:
            raise ValueError("give either 'poses' or 'generate', not both")
        return self

    def pose_list(self, n_default: int = 20) -> GeneratedPoses | list[PoseTarget]:
        """The listed poses, or the generator spec (default generator when neither is given)."""
        if self.poses is not None:
            return self.poses
        return self.generate or GeneratedPoses(count=n_default)


class DriverBlock(BaseModel):
    """A driver block: ``driver: NAME`` plus that driver's own options."""

    model_config = ConfigDict(extra="allow", frozen=True)
    driver: str


#: bound of ``image_source.time_offset_s`` (s): scanners measured by PLUS labs are within 0.3 s
MAX_TIME_OFFSET_S = 2.0


class ImageSourceBlock(DriverBlock):
    """The ``image_source`` block: the driver and its options, plus the core's ``time_offset_s``.

    Any driver's frames get the offset, so it is a key of the core, not a driver option."""

    time_offset_s: float = Field(
        default=0.0,
        ge=-MAX_TIME_OFFSET_S,
        le=MAX_TIME_OFFSET_S,
        allow_inf_nan=False,
        description="time of the image content = frame stamp + this (s; PLUS's LocalTimeOffsetSec of the video "
        "device: negative for a late scanner); absent = not set (used as 0, and measured by "
        "campaign.temporal_calibration when enabled)",
    )

    stamp_filter_frames: int = Field(
        default=50,
        ge=0,
        le=1000,
        description="frames each frame's stamp is fitted over on the source's frame clock (PLUS's "
        "AveragedItemsForFiltering: the grabber's arrival jitter taken out); 0 = the driver's stamps as they are",
    )

    @field_validator("stamp_filter_frames")
    @classmethod
    def _filter_frames(cls, v: int) -> int:
        if 0 < v < MIN_FIT_FRAMES:
            raise ValueError(f"0 (off) or at least {MIN_FIT_FRAMES} frames, not {v}")
        return v

    @property
    def time_offset_set(self) -> bool:
        """Whether ``time_offset_s`` was given (or measured): absent, it is 0 and a campaign may measure it."""
        return "time_offset_s" in self.model_fields_set


class RawConfig(BaseModel):
    """Top level of a run config, before the driver options are validated by each driver."""

    model_config = _STRICT
    robot: DriverBlock
    image_source: ImageSourceBlock
    enable_switch: DriverBlock | None = None
    probe: ProbeConfig = Field(default_factory=ProbeConfig)
    vision: dict[str, Any] = Field(default_factory=dict)
    servo: ServoConfig = Field(default_factory=ServoConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    campaign: CampaignConfig = Field(default_factory=CampaignConfig)
    sweep: SweepConfig | None = Field(default=None, description="the trajectory of usrobot sweep")
    recording_dir: str | None = Field(
        default=None,
        min_length=1,
        description="record every grabbed frame with its robot pose into this new folder (relative to the config)",
    )



class DriverSpec:
    """A validated driver choice: class, options, and where it came from in the config."""

    def __init__(self, kind: str, name: str, cls: type, options: DriverOptions, key: str) -> None:
        self.kind, self.name, self.cls, self.options, self.key = kind, name, cls, options, key

    def __repr__(self) -> str:
        return f"{self.key}: {self.name} ({self.cls.__module__}.{self.cls.__qualname__})"


class WorldSpec:
    """A validated simulated world: its top-level block (= entry point name), plug-in class and options."""

    def __init__(self, name: str, cls: type, options: DriverOptions) -> None:
        self.name, self.cls, self.options = name, cls, options

    def __repr__(self) -> str:
        return f"{self.name}: ({self.cls.__module__}.{self.cls.__qualname__})"


@dataclass(frozen=True, eq=False)
class RunConfig:
    """A fully validated run configuration: the sections as typed attributes, the drivers chosen, the world.

    ``simulated`` says whether the run is on a simulated world's clock; it comes from the world plug-in
    (``WorldPlugin.simulated``), whatever the name of its block.
    """

    raw: RawConfig  #: the top-level sections, validated (driver blocks not yet by their drivers)
    data: dict[str, Any]  #: the YAML mapping as read
    path: str  #: the config file (relative paths in it are relative to its folder)
    drivers: dict[str, DriverSpec]  #: ``robot``, ``image_source`` and, if configured, ``enable_switch``
    vision: VisionParams  #: the ``vision:`` block, validated
    world: WorldSpec | None = None  #: the world block (a ``usrobot.worlds`` plug-in), None on hardware

    @property
    def simulated(self) -> bool:
        """Whether the run is in a simulated world (its own clock, faster than real time), e.g. for pacing."""
        return self.world is not None and bool(self.world.cls.simulated)

    @property
    def robot(self) -> DriverBlock:
        return self.raw.robot

    @property
    def image_source(self) -> ImageSourceBlock:
        return self.raw.image_source

    @property
    def enable_switch(self) -> DriverBlock | None:
        return self.raw.enable_switch

    @property
    def probe(self) -> ProbeConfig:
        return self.raw.probe

    @property
    def servo(self) -> ServoConfig:
        return self.raw.servo

    @property
    def safety(self) -> SafetyConfig:
        return self.raw.safety

    @property
    def campaign(self) -> CampaignConfig:
        return self.raw.campaign

    @property
    def sweep(self) -> SweepConfig | None:
        return self.raw.sweep

    @property
    def recording_dir(self) -> str | None:
        return self.raw.recording_dir


def _loc(err: dict[str, Any], prefix: str = "") -> str:
    parts = [str(p) for p in err.get("loc", ()) if not (isinstance(p, str) and p.startswith("function-"))]
    if parts and parts[-1] in ("[key]",):
        parts.pop()
    out = ".".join(parts)
    return f"{prefix}.{out}" if prefix and out else (prefix or out)


def _reason(err: dict[str, Any]) -> str:
    msg = str(err.get("msg", "invalid value"))
    msg = msg.removeprefix("Value error, ")
    if err.get("type") == "extra_forbidden":
        msg = "unknown key"
    elif err.get("type") == "missing":
        msg = "missing required key"
    inp = err.get("input")
    if err.get("type") not in ("missing", "extra_forbidden") and isinstance(inp, (int, float, str, bool)):
        s = repr(inp)
        msg += f" (got {s[:40]})"
    return msg.replace("\n", " ")


def validation_to_config_error(exc: ValidationError, file: str, prefix: str = "") -> ConfigError:
    """First pydantic error as a ConfigError with its dotted key path."""
    err = exc.errors()[0]
    return ConfigError(_loc(err, prefix), _reason(err), file)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping with ``yaml.safe_load``; every problem is a ConfigError naming the file."""
    p = Path(path)
    f = str(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise ConfigError("", f"cannot read file: {exc.strerror or exc}", f) from None
    if p.is_dir():
        raise ConfigError("", "is a folder, not a YAML file", f)
    if size > MAX_CONFIG_BYTES:
        raise ConfigError("", f"file too large ({size} bytes, limit {MAX_CONFIG_BYTES})", f)
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"not UTF-8 text (byte {exc.start})", f) from None
    except OSError as exc:
        raise ConfigError("", f"cannot read file: {exc.strerror or exc}", f) from None
    if "\x00" in text:
        raise ConfigError("", "binary data (NUL byte) in a YAML file", f)
    try:
        data = _load_strict(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1} col {mark.column + 1}" if mark else "yaml"
        problem = (exc.problem or str(exc)).replace("\n", " ")
        raise ConfigError(where, f"YAML syntax error: {problem}", f) from None
    except yaml.YAMLError as exc:
        raise ConfigError("", f"YAML error: {str(exc).splitlines()[0]}", f) from None
    except (RecursionError, _NestedTooDeeply):
        raise ConfigError("", "YAML nested too deeply", f) from None
    if data is None:
        raise ConfigError("", "empty config", f)
    if not isinstance(data, dict):
        raise ConfigError("", f"top level must be a mapping of sections, not a {type(data).__name__}", f)
    return data


def _driver_spec(kind: str, key: str, block: DriverBlock, file: str) -> DriverSpec:
    try:
        cls = registry.resolve(kind, block.driver, f"{key}.driver")
    except ConfigError as exc:
        exc.file = file
        raise ConfigError(exc.key_path, exc.reason, file) from None
    opts = {k: v for k, v in (block.model_extra or {}).items()}
    try:
        options = cls.Options(**opts)
    except ValidationError as exc:
        raise validation_to_config_error(exc, file, key) from None
    return DriverSpec(kind, block.driver, cls, options, key)


def _check_target(target: PixelRC, size: ImageSize, key: str, file: str) -> None:
    if not (0 <= target.row < size.rows and 0 <= target.col < size.cols):
        raise ConfigError(
            key, f"pixel ({target.row}, {target.col}) lies outside the {size.rows}x{size.cols} image", file
        )


def _non_finite(node: Any, path: str, seen: set[int]) -> str | None:
    """Dotted path of the first NaN/inf number in a YAML tree (aliases visited once)."""
    if isinstance(node, float):
        return None if math.isfinite(node) else path
    if id(node) in seen or not isinstance(node, (dict, list)):
        return None
    seen.add(id(node))
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        found = _non_finite(v, f"{path}.{k}" if path else str(k), seen)
        if found:
            return found
    return None


class _NestedTooDeeply(Exception):
    """A YAML node deeper than ``MAX_YAML_DEPTH``."""


class _Strict:
    """Constructor rules of both loaders: duplicate keys refused, absurd integers reported at their line."""

    def construct_mapping(self, node, deep=False):  # type: ignore[no-untyped-def]
        keys = set()
        for k_node, _ in node.value:
            if k_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(k_node, deep=True)
            try:
                dup = key in keys
            except TypeError:
                dup = False
            if dup:
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", k_node.start_mark)
            try:
                keys.add(key)
            except TypeError:
                pass
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node):  # type: ignore[no-untyped-def]
        try:
            return super().construct_yaml_int(node)
        except ValueError as exc:
            raise yaml.constructor.ConstructorError(None, None, f"bad integer ({exc})", node.start_mark) from None


class _StrictLoader(_Strict, yaml.SafeLoader):
    """The pure-Python SafeLoader with the strict rules and a nesting limit checked while it reads.

    Its errors are the ones reported."""

    _depth = 0

    def compose_node(self, parent, index):  # type: ignore[override]
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise _NestedTooDeeply
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def fetch_flow_collection_start(self, token_class):  # type: ignore[override]
        """Refuse a flow collection nested deeper than ``MAX_YAML_DEPTH``.

        The scanner reads ahead of the composer through a line of ``[[[[`` (each could start a key), at a cost per token
        growing with the depth: refused here already."""
        if self.flow_level >= MAX_YAML_DEPTH:
            raise _NestedTooDeeply
        super().fetch_flow_collection_start(token_class)


_CSAFE_LOADER = getattr(yaml, "CSafeLoader", None)  # libyaml, bundled with the wheels of PyYAML


def _load_strict(text: str) -> Any:
    """The document of ``text`` as the strict loader builds it.

    libyaml parses it first (10x faster than the pure-Python parser; the same constructor and resolver, hence the same
    data); a document libyaml refuses, or one nested too deeply (checked on its event stream, before the recursive
    composer), goes through the pure-Python loader, whose result or error is the one returned."""
    if _CSAFE_LOADER is not None:
        try:
            if _max_depth(text) <= MAX_YAML_DEPTH:
                return yaml.load(text, Loader=_CStrictLoader)
        except yaml.YAMLError:
            pass
    return yaml.load(text, Loader=_StrictLoader)


def _max_depth(text: str) -> int:
    """Depth of the deepest node of ``text``, counted as the pure-Python loader counts it.

    The root is 1, a node inside ``k`` collections ``k + 1``; read from libyaml's event stream (no recursion)."""
    open_ = deepest = 0
    for event in yaml.parse(text, Loader=_CSAFE_LOADER):
        if isinstance(event, yaml.NodeEvent):
            deepest = max(deepest, open_ + 1)
            if isinstance(event, yaml.CollectionStartEvent):
                open_ += 1
        elif isinstance(event, yaml.CollectionEndEvent):
            open_ -= 1
    return deepest


_LOADERS: list[type] = [_StrictLoader]
if _CSAFE_LOADER is not None:

    class _CStrictLoader(_Strict, _CSAFE_LOADER):
        """libyaml's parser and composer with the strict rules."""

    _LOADERS.append(_CStrictLoader)
for _loader in _LOADERS:
    _loader.add_constructor("tag:yaml.org,2002:int", _loader.construct_yaml_int)
    _loader.add_constructor("tag:yaml.org,2002:map", _loader.construct_mapping)


def _world_spec(data: dict[str, Any], file: str) -> tuple[dict[str, Any], WorldSpec | None]:
    """Split the world block off a config mapping and validate it with its plug-in's options model.

    The world block is a top-level key naming a ``usrobot.worlds`` plug-in; two world blocks, or one that is not a
    mapping, are errors."""
    worlds = registry.available("world")
    keys = [k for k in data if k in worlds]
    if len(keys) > 1:
        raise ConfigError(keys[1], f"one simulated world per run (also {keys[0]!r})", file)
    if not keys or data[keys[0]] is None:
        return {k: v for k, v in data.items() if k not in keys}, None
    name = keys[0]
    block = data[name]
    if not isinstance(block, dict):
        raise ConfigError(name, f"must be a mapping of the world's keys, not a {type(block).__name__}", file)
    try:
        cls = registry.resolve("world", name, name)
        options = cls.Options(**block)
    except ConfigError as exc:
        raise ConfigError(exc.key_path, exc.reason, file) from None
    except ValidationError as exc:
        raise validation_to_config_error(exc, file, name) from None
    return {k: v for k, v in data.items() if k != name}, WorldSpec(name, cls, options)


def parse_config(data: dict[str, Any], file: str = "<config>") -> RunConfig:
    """Validate a config mapping: sections, driver names, driver options, cross-field checks."""
    bad = _non_finite(data, "", set())
    if bad:
        raise ConfigError(bad, "must be a finite number (got NaN or inf)", file)
    rest, world = _world_spec(data, file)
    try:
        raw = RawConfig.model_validate(rest)
    except ValidationError as exc:
        raise validation_to_config_error(exc, file) from None
    drivers = {
        "robot": _driver_spec("robot", "robot", raw.robot, file),
        "image_source": _driver_spec("image_source", "image_source", raw.image_source, file),
    }
    if raw.enable_switch is not None:
        drivers["enable_switch"] = _driver_spec("enable_switch", "enable_switch", raw.enable_switch, file)
    from usrobot.vision.params import VisionParams

    try:
        vision = VisionParams.model_validate(raw.vision)
    except ValidationError as exc:
        raise validation_to_config_error(exc, file, "vision") from None
    size = raw.probe.image_size_px
    if raw.probe.image_center_px is not None:
        _check_target(raw.probe.image_center_px, size, "probe.image_center_px", file)
    _check_target(raw.servo.target_px, size, "servo.target_px", file)
    for i, pose in enumerate(raw.campaign.poses or []):
        _check_target(pose.target_px, size, f"campaign.poses.{i}.target_px", file)
    pivot = getattr(raw.sweep, "pivot_px", None)
    if pivot is not None:
        _check_target(pivot, size, "sweep.pivot_px", file)
    gen = raw.campaign.generate
    if gen is not None:
        r = gen.region_px
        if r.row_min < 0 or r.col_min < 0 or r.row_max >= size.rows or r.col_max >= size.cols:
            raise ConfigError("campaign.generate.region_px", "region extends outside the image", file)
    try:
        raw.campaign.servo_for_poses(raw.servo)
    except ValidationError as exc:
        raise validation_to_config_error(exc, file, "campaign.servo") from None
    for spec in drivers.values():
        need = getattr(spec.cls, "requires_world", None)
        if need is not None and (world is None or world.name != need):
            raise ConfigError(
                need, f"the simulated {spec.key} driver {spec.name!r} needs a simulated world: add a '{need}:' block",
                file,
            )
    return RunConfig(raw, data, file, drivers, vision, world)


def with_time_offset(cfg: RunConfig, offset_s: float) -> RunConfig:
    """``cfg`` with ``image_source.time_offset_s`` set to ``offset_s`` (a measured offset; ``data`` as read)."""
    source = cfg.raw.image_source.model_copy(update={"time_offset_s": float(offset_s)})
    return replace(cfg, raw=cfg.raw.model_copy(update={"image_source": source}))


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a YAML run config."""
    return parse_config(read_yaml(path), str(path))
