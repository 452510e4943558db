"""The simulated world, a plug-in like the drivers (``usrobot.worlds`` entry point ``sim``, the ``sim:`` block).

``SimWorld`` builds the run's context: a simulated clock, the ``World`` (true spatial calibration, cross-wire
phantom, true flange pose) as a service the ``sim`` drivers find with ``context.service(World)``, the ground
truth for the core (``context.truth``), and, with ``can_drives``, simulated CiA 402 drives started on
python-can's virtual bus for the ``canopen402`` driver. The ``sim`` robot (or the simulated drives) write the
true pose, the ``synthetic`` source reads it, so the image follows the arm.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial.transform import Rotation, Slerp

from usrobot import geometry as geo
from usrobot.interfaces import DriverContext, DriverOptions, GroundTruth, WorldPlugin
from usrobot.sim.can_options import SimCanDrivesOptions
from usrobot.sim.clock import SimClock
from usrobot.spatial import PAPER_TRUE, PoseModel, SpatialCalibration

_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class StringModel(BaseModel):
    """A straight string of the phantom: a point on it and its direction, in the base frame."""

    model_config = _STRICT

    point_m: tuple[float, float, float]
    direction: tuple[float, float, float]

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if float(np.linalg.norm(v)) < 1e-9:
            raise ValueError("direction must be a non-zero vector")
        return v


#: Start pose of the flange in the default scenario (base frame z roughly along the probe's z axis).
DEFAULT_START = PoseModel(translation_m=(0.30, 0.0, 0.20), euler_xyz_deg=(0.0, 0.0, 0.0))
#: Where the wires cross, in the probe frame at the start pose: pixel ~ (300, 420), 8 mm in front of the plane.
_CROSSING_IN_START_PROBE = np.array([0.00146, 0.00457, 0.008])


def _default_crossing() -> tuple[float, float, float]:
    base_T_probe = DEFAULT_START.matrix() @ PAPER_TRUE.ee_T_probe()
    return tuple(round(float(x), 6) for x in geo.transform_points(base_T_probe, _CROSSING_IN_START_PROBE))


class PhantomModel(BaseModel):
    """Two wires crossing at ``crossing_m`` (base frame), plus optional extra straight strings."""

    model_config = _STRICT

    crossing_m: tuple[float, float, float] = Field(default_factory=_default_crossing)
    wire1_direction: tuple[float, float, float] = (0.35, 0.15, 1.0)
    wire2_direction: tuple[float, float, float] = (-0.30, -0.25, 1.0)
    strings: list[StringModel] = Field(default_factory=list)

    @field_validator("wire1_direction", "wire2_direction")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if float(np.linalg.norm(v)) < 1e-9:
            raise ValueError("direction must be a non-zero vector")
        return v


class SimWorldOptions(DriverOptions):
    """The ``sim:`` block: truth of the simulated world, and the simulated hardware it starts."""

    seed: int = 1
    truth: SpatialCalibration = PAPER_TRUE
    phantom: PhantomModel = Field(default_factory=PhantomModel)
    start_pose: PoseModel = DEFAULT_START
    can_drives: SimCanDrivesOptions | None = Field(
        default=None, description="simulated CiA 402 drives on python-can's virtual bus (for canopen402)"
    )

    @field_validator("can_drives")
    @classmethod
    def _can_extra(cls, v: SimCanDrivesOptions | None) -> SimCanDrivesOptions | None:
        if v is not None:
            try:
                import can  # noqa: F401
                import canopen  # noqa: F401
            except ImportError as exc:
                raise ValueError(f"simulated CAN drives need the 'can' extra ({exc.name} is missing)") from None
        return v


class World:
    """Truth shared by the simulated drivers: calibration, image geometry, lines of the phantom, probe pose."""

    def __init__(
        self,
        config: SimWorldOptions,
        image_size_rc: tuple[int, int] = (576, 768),
        image_center_rc: tuple[float, float] = (288.0, 384.0),
    ) -> None:
        self.config = config
        self.truth = config.truth
        self.ee_T_probe = config.truth.ee_T_probe()
        self.image_size_rc = (int(image_size_rc[0]), int(image_size_rc[1]))
        self.image_center_rc = np.asarray(image_center_rc, dtype=float)
        ph = config.phantom
        crossing = np.asarray(ph.crossing_m, dtype=float)
        lines = [(crossing, np.asarray(ph.wire1_direction)), (crossing, np.asarray(ph.wire2_direction))]
        lines += [(np.asarray(s.point_m, float), np.asarray(s.direction, float)) for s in ph.strings]
        self.line_points = np.array([p for p, _ in lines], dtype=float)
        d = np.array([u for _, u in lines], dtype=float)
        self.line_dirs = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.crossing_base_m = crossing
        self._base_T_ee = config.start_pose.matrix()
        self._sync: Callable[[], None] | None = None
        self._history_s = 0.0  # how far back the true trajectory is kept (0: not kept)
        self._hist_t: deque[float] = deque()
        self._hist_T: deque[np.ndarray] = deque()

    def attach_robot(self, sync: Callable[[], None]) -> None:
        """Called by the simulated robot: ``sync()`` brings the true pose up to the clock's time."""
        self._sync = sync

    def set_true_pose(self, base_T_ee: np.ndarray) -> None:
        """Set the true flange pose (written by the simulated robot)."""
        self._base_T_ee = base_T_ee

    def keep_trajectory(self, seconds: float) -> None:
        """Keep the true flange poses of the last ``seconds`` (at least 1 s), for a late scanner to render from.

        Asked for by the synthetic source when it shows the past; the simulated robot then records every
        control step (``record_pose``)."""
        self._history_s = max(self._history_s, float(seconds), 1.0)

    @property
    def keeps_trajectory(self) -> bool:
        return self._history_s > 0.0

    def record_pose(self, t_s: float, base_T_ee: np.ndarray) -> None:
        """Add the true flange pose at ``t_s`` to the kept trajectory (a no-op unless it is kept)."""
        if not self._history_s:
            return
        if self._hist_t and t_s <= self._hist_t[-1]:
            if t_s < self._hist_t[-1] - 1e-12:
                return
            self._hist_t.pop()
            self._hist_T.pop()
        self._hist_t.append(float(t_s))
        self._hist_T.append(np.array(base_T_ee, dtype=float))
        while len(self._hist_t) > 2 and self._hist_t[1] < t_s - self._history_s:
            self._hist_t.popleft()
            self._hist_T.popleft()

    def true_base_T_ee_at(self, t_s: float) -> np.ndarray:
        """True flange pose at the past time ``t_s``, interpolated in the kept trajectory.

        Translation linear, rotation slerp between the two kept poses around ``t_s``; before the oldest kept pose
        the oldest, after the newest the current pose."""
        now = self.true_base_T_ee()
        ts = self._hist_t
        if not ts or t_s >= ts[-1]:
            return now
        if t_s <= ts[0]:
            return self._hist_T[0]
        i = bisect.bisect_right(ts, t_s)  # ts[i-1] <= t_s < ts[i]
        t0, t1 = ts[i - 1], ts[i]
        a, b = self._hist_T[i - 1], self._hist_T[i]
        s = (t_s - t0) / (t1 - t0)
        T = np.eye(4)
        T[:3, 3] = (1.0 - s) * a[:3, 3] + s * b[:3, 3]
        T[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))(s).as_matrix()
        return T

    def true_base_T_ee(self) -> np.ndarray:
        """True flange pose now (after letting the robot integrate up to the current time)."""
        if self._sync is not None:
            self._sync()
        return self._base_T_ee

    def true_base_T_probe(self) -> np.ndarray:
        return self.true_base_T_ee() @ self.ee_T_probe

    def line_intersections_probe(self, base_T_probe: np.ndarray | None = None) -> np.ndarray:
        """(K, 3) intersection of each line with the image plane z=0, in the probe frame (NaN if parallel)."""
        T = self.true_base_T_probe() if base_T_probe is None else base_T_probe
        probe_T_base = geo.inv(T)
        p = self.line_points @ probe_T_base[:3, :3].T + probe_T_base[:3, 3]
        u = self.line_dirs @ probe_T_base[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.where(np.abs(u[:, 2]) > 1e-9, -p[:, 2] / u[:, 2], np.nan)
        return p + lam[:, None] * u

    def line_pixels(self, base_T_probe: np.ndarray | None = None) -> np.ndarray:
        """(K, 2) true pixel ``(row, col)`` where each line cuts the image plane (NaN if it does not)."""
        q = self.line_intersections_probe(base_T_probe)
        return self.truth.probe_to_pixels(q[:, :2], self.image_center_rc)

    def ground_truth(self) -> GroundTruth:
        """What the core may know of this world (telemetry, reports): calibration, wire sections, directions."""
        return GroundTruth(
            calibration=self.truth,
            section_pixels=lambda: self.line_pixels()[:2],
            wire_directions_base=self.line_dirs[:2].copy(),
        )


class SimWorld(WorldPlugin):
    """The ``sim`` world plug-in: simulated clock, the ``World`` service, ground truth, simulated CAN drives."""

    description = "simulated world: simulated clock, phantom, true calibration (and CiA 402 drives on a virtual bus)"
    Options = SimWorldOptions

    def context(
        self, config_dir: str, image_size_rc: tuple[int, int], image_center_rc: tuple[float, float]
    ) -> DriverContext:
        opts: SimWorldOptions = self.options  # type: ignore[assignment]
        clock = SimClock()
        world = World(opts, image_size_rc, image_center_rc)
        ctx = DriverContext(clock=clock, config_dir=config_dir, truth=world.ground_truth())
        ctx.provide(world)
        if opts.can_drives is not None:
            from usrobot.sim.can_drives import SimulatedCiA402Drives

            drives = SimulatedCiA402Drives(opts.can_drives, clock, world)
            drives.start()
            ctx.on_close(drives.stop)
            ctx.provide(drives)
        return ctx
