"""``synthetic`` image source: B-mode-like frames of the simulated phantom seen through the true calibration."""

from __future__ import annotations

import math
from collections import deque
from typing import NoReturn

import numpy as np
from pydantic import Field, field_validator

from usrobot.interfaces import DriverContext, DriverOptions, Frame, FrameTimeout, ImageSource, ImageSourceError
from usrobot.sim.faults import IMAGE_FAULTS, FaultSpec, active_faults, check_kinds
from usrobot.sim.render import Renderer, RenderParams
from usrobot.sim.world import World


class SyntheticOptions(DriverOptions):
    """Options of the synthetic source: frame rate, look of the image, injected faults."""

    fps_hz: float = Field(default=25.0, gt=0, le=1000)
    scanner_latency_s: float = Field(
        default=0.0, ge=0, le=1.0,
        description="a frame stamped t shows the world as it was at t - latency (the scanner's processing delay)",
    )
    scanner_latency_jitter_s: float = Field(
        default=0.0, ge=0, le=0.1,
        description="each frame arrives (and is stamped) within +- this of its regular time, the scanner imaging "
        "on its own regular clock (seeded; never before it was imaged; frames stay in order)",
    )
    render: RenderParams = Field(default_factory=RenderParams)
    faults: list[FaultSpec] = Field(default_factory=list)

    @field_validator("faults")
    @classmethod
    def _kinds(cls, v: list[FaultSpec]) -> list[FaultSpec]:
        return check_kinds(v, IMAGE_FAULTS, "the synthetic source")


class SyntheticImageSource(ImageSource):
    """Renders each wire crossing the beam as a bright section at its true pixel, over speckle."""

    description = "simulated B-mode frames of the sim world's phantom (speckle, blur, gain, faults)"
    Options = SyntheticOptions
    requires_world = "sim"

    def __init__(self, options: SyntheticOptions, context: DriverContext) -> None:
        super().__init__(options, context)
        world = context.service(World)
        if world is None:
            raise ImageSourceError("synthetic source: the config has no simulated world (add a 'sim:' block)")
        self.world: World = world
        self.clock = context.clock
        self._period = 1.0 / options.fps_hz
        self._renderer = Renderer(world.image_size_rc, options.render)
        self._index = -1
        self._t0 = 0.0
        self._dropped = 0
        self._rng = np.random.default_rng(options.render.seed + 1)
        self._late = options.scanner_latency_s > 0 or options.scanner_latency_jitter_s > 0
        self._jitter_rng = np.random.default_rng([options.render.seed, 0x1A7E])
        self._stamp_t = -math.inf  # stamp of the last frame served (they increase strictly)
        #: (frame stamp, content time) of the latest frames served, for tests and benchmarks
        self.content_log: deque[tuple[float, float]] = deque(maxlen=4096)
        if self._late:
            held = max((self._hold_s(f) for f in options.faults if f.kind == "late_frames"), default=0.0)
            world.keep_trajectory(options.scanner_latency_s + options.scanner_latency_jitter_s + held + 0.25)

    @property
    def frame_period_s(self) -> float:
        return self._period

    @property
    def dropped_frames(self) -> int:
        return self._dropped

    def _open(self) -> None:
        self._t0 = self.clock.now()
        self._index = -1

    def _close(self) -> None:
        pass

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if not self.is_open:
            raise ImageSourceError("synthetic source: grab() before open()")
        self._catch_up()
        t = self._t0 + self._index * self._period
        rel = t - self._t0
        faults = active_faults(self.options.faults, rel)
        if "source_dies" in faults:
            raise ImageSourceError("synthetic source: image source died (injected)")
        if "exception" in faults:
            raise RuntimeError("synthetic source: injected exception in grab()")
        deadline = self.clock.now() + timeout_s
        while "drop_frames" in faults:
            if t > deadline:
                self._timeout(deadline, timeout_s, "dropped frames")
            self._dropped += 1
            self._index += 1
            t = self._t0 + self._index * self._period
            faults = active_faults(self.options.faults, t - self._t0)
        delay = self._arrival_s(t)
        for f in self.options.faults:
            if f.kind == "late_frames" and f.active(t - self._t0):
                delay += self._hold_s(f)
        stamp = max(t + delay, self._stamp_t + 1e-6)  # in order, behind a held frame too
        if stamp > deadline:
            self._timeout(deadline, timeout_s, "late frame" if delay > 0 else "no frame")
        self.clock.sleep_until(max(self.clock.now(), stamp))
        self._stamp_t = stamp
        if "blank_frames" in faults:
            image = self._renderer.render(np.empty((0, 2)))
        else:
            centers = self.world.line_pixels(self._content_pose(t, stamp) if self._late else None)
            if "third_blob" in faults:
                centers = np.vstack([centers, np.nanmean(centers[:2], axis=0) + np.array([40.0, 60.0])])
            image = self._renderer.render(centers)
        if "noise_burst" in faults:
            mask = self._rng.random(image.shape) < 0.02
            image = image.copy()
            image[mask] = 255
        return Frame(image=image, timestamp_s=stamp, index=self._index)

    def _hold_s(self, fault: FaultSpec) -> float:
        """How long a ``late_frames`` fault holds a frame up (its magnitude, by default two periods)."""
        return fault.magnitude or 2 * self._period

    def _arrival_s(self, tick_s: float) -> float:
        """When the frame of the scanner's tick ``tick_s`` reaches the grabber, after ``tick_s``: its jitter.

        U(-jitter, +jitter), never before the frame was imaged (``tick_s - latency``); ``grab`` keeps the stamps in
        order (a scanner sends its images in order)."""
        o = self.options
        if o.scanner_latency_jitter_s == 0:
            return 0.0
        j = float(self._jitter_rng.uniform(-o.scanner_latency_jitter_s, o.scanner_latency_jitter_s))
        return max(j, -o.scanner_latency_s)

    def _content_pose(self, tick_s: float, stamp_s: float) -> np.ndarray:
        """True probe pose the frame of tick ``tick_s``, stamped ``stamp_s``, shows: the world at ``tick_s - L``.

        The scanner images on its own regular clock, ``latency_s`` before the ticks; the arrival and any hold-up
        (a late frame) move the stamp only."""
        content = tick_s - self.options.scanner_latency_s
        self.content_log.append((stamp_s, content))
        return self.world.true_base_T_ee_at(content) @ self.world.ee_T_probe

    def _catch_up(self) -> None:
        """Index of the frame to serve: the next one, or the newest already captured when the caller fell behind.

        Like a grabber that keeps the newest frame: a frame is never served stamped in the past yet drawn at the present
        pose. The frames passed over count as dropped."""
        newest = math.floor((self.clock.now() - self._t0) / self._period + 1e-9)
        if newest > self._index + 1:
            self._dropped += newest - self._index - 1
            self._index = newest
        else:
            self._index += 1

    def _timeout(self, deadline: float, timeout_s: float, why: str) -> NoReturn:
        """Wait out the grab's timeout like a real grabber; the pending frame stays the next one."""
        self.clock.sleep_until(max(self.clock.now(), deadline))
        self._index -= 1
        raise FrameTimeout(f"synthetic source: no frame within {timeout_s:.3f} s ({why})")
