"""``usrobot servo``: one visual-servo task from a config, with telemetry, summary and plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from usrobot.config import RunConfig
from usrobot.runtime import open_devices
from usrobot.servo.loop import ServoResult, ServoTask
from usrobot.servo.plots import plot_servo
from usrobot.servo.telemetry import Telemetry


def run_servo_command(cfg: RunConfig, out_dir: Path, plots: bool = True) -> ServoResult:
    """Open the drivers, run the ``servo:`` task, write telemetry.csv, summary.json and the Fig. 4-6 plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tel = Telemetry(out_dir / "telemetry.csv")
    try:
        with open_devices(cfg) as dev:
            task = ServoTask(
                dev.robot,
                dev.source,
                cfg.servo,
                cfg.safety,
                cfg.vision,
                cfg.probe.initial_calibration,
                cfg.probe.center_rc(),
                switch=dev.switch,
                telemetry=tel,
                world=dev.truth,
            )
            result = task.run()
            true_u = dev.truth.wire_directions_base if dev.truth is not None else None
            est = [e.direction_base().tolist() for e in task.estimators]
            result.extras["estimated_u_base"] = est
            if true_u is not None:
                ang = [
                    float(np.degrees(np.arccos(np.clip(abs(np.dot(e, u)), -1, 1))))
                    for e, u in zip(np.array(est), true_u, strict=True)
                ]
                result.extras["wire_direction_error_deg"] = ang
            result.extras["simulated_time_s"] = dev.clock.now() if dev.clock.simulated else None
    finally:
        tel.close()
    (out_dir / "summary.json").write_text(json.dumps(result.summary(), indent=2) + "\n")
    if plots and result.iterations:
        data = np.loadtxt(out_dir / "telemetry.csv", delimiter=",", skiprows=1, ndmin=2)
        plot_servo(data, out_dir, cfg.servo.target_px.as_array(), true_u, "")
    return result
