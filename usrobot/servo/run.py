"""``usrobot servo``: one visual-servo task from a config, with telemetry, summary and plots."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from usrobot.config import RunConfig
from usrobot.observer import NULL_OBSERVER, Observer
from usrobot.runtime import DeviceFactory, open_devices
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask
from usrobot.servo.telemetry import Telemetry

log = logging.getLogger(__name__)


def wire_direction_errors_deg(estimated: np.ndarray, true: np.ndarray) -> list[float]:
    """Angle (deg) between each estimated wire direction and the true one (either sign of a direction)."""
    return [
        float(np.degrees(np.arccos(np.clip(abs(np.dot(e, u)), -1, 1)))) for e, u in zip(estimated, true, strict=True)
    ]


def run_servo_command(
    cfg: RunConfig,
    out_dir: Path,
    plots: bool = True,
    devices: DeviceFactory = open_devices,
    observer: Observer = NULL_OBSERVER,
) -> ServoResult:
    """Open the drivers, run the ``servo:`` task, write telemetry.csv, summary.json and the Fig. 4-6 plots."""
    if not cfg.image_source.time_offset_set and cfg.servo.max_delay_s > 0:
        log.warning("image_source.time_offset_s not set in %s: each frame is paired with the pose at its stamp, the "
                    "gains kept stable for servo.max_delay_s %g s of delay; a late scanner's frames bias the wire "
                    "estimates: measure the offset with 'usrobot latency' and set it", cfg.path, cfg.servo.max_delay_s)
    out_dir.mkdir(parents=True, exist_ok=True)
    tel = Telemetry(out_dir / "telemetry.csv")
    try:
        with devices(cfg) as dev:
            task = ServoTask.from_config(cfg, dev, telemetry=tel, observer=observer)
            result = task.run()
            truth = dev.context.truth
            true_u = truth.wire_directions_base if truth is not None else None
            est = [e.direction_base().tolist() for e in task.estimators]
            result.extras["estimated_u_base"] = est
            if true_u is not None:
                result.extras["wire_direction_error_deg"] = wire_direction_errors_deg(np.array(est), true_u)
            result.extras["simulated_time_s"] = dev.clock.now() if dev.clock.simulated else None
            if task.late is not None:  # the predictor's mismatch as the task measured it (servo/delay.py)
                result.extras["prediction_mismatch"] = task.late.summary()
    finally:
        tel.close()
    (out_dir / "summary.json").write_text(json.dumps(result.summary(), indent=2) + "\n")
    if plots and result.iterations:
        from usrobot.servo.plots import plot_servo  # matplotlib: imported only by a run that plots

        data = np.loadtxt(out_dir / "telemetry.csv", delimiter=",", skiprows=1, ndmin=2)
        plot_servo(data, out_dir, cfg.servo.target_px.as_array(), true_u, "")
    return result
