"""Servoing through a late image: the gain bound of a delayed loop, the twist history, the delayed task end to end."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from margins import within

from usrobot.config import ServoConfig
from usrobot.servo.control import AdaptiveGain, BoundedGain, make_gain, make_schedule
from usrobot.servo.delay import PREDICTION_ERROR, STABILITY_MARGIN, TwistHistory, loop_delay_s, max_gain

PERIOD = 0.04


def test_the_gain_bound_keeps_gain_times_delay_under_the_margin() -> None:
    assert max_gain(0.0) == math.inf
    assert max_gain(0.34) == pytest.approx(STABILITY_MARGIN / 0.34)
    # the margin leaves the rough guess's scale error (k = 2.0e-4 / 1.22e-4) below pi/2 and below 1
    k = 2.0e-4 / 1.22e-4
    assert k * STABILITY_MARGIN < 1.0 < math.pi / 2
    with pytest.raises(ValueError):
        max_gain(-0.1)


def test_the_loop_delay_is_what_the_loop_cannot_compensate() -> None:
    cfg = ServoConfig()
    assert loop_delay_s(0.0, PERIOD, cfg, compensated=False) == pytest.approx(0.3 + PERIOD)  # none measured
    assert loop_delay_s(-0.2, PERIOD, cfg, compensated=False) == pytest.approx(0.2 + PERIOD)
    # with the predictor: its jitter and offset error, one period, and the part of the motion eq. (3) may get wrong
    assert loop_delay_s(-0.2, PERIOD, cfg, compensated=True) == pytest.approx(0.01 + PERIOD + PREDICTION_ERROR * 0.2)
    assert loop_delay_s(0.0, PERIOD, ServoConfig(max_delay_s=0.0), compensated=False) == pytest.approx(PERIOD)


def test_the_gain_is_capped_only_where_it_would_exceed_the_bound() -> None:
    cfg = ServoConfig(gain={"kind": "adaptive", "gain_at_zero": 5, "gain_at_infinity": 2, "slope_at_zero": 2000})
    assert isinstance(make_gain(cfg), AdaptiveGain)  # no cap: the configured gain itself
    assert isinstance(make_gain(cfg, 10.0), AdaptiveGain)
    capped = make_gain(cfg, 1.5)
    assert isinstance(capped, BoundedGain)
    assert capped(0.0) == 1.5 and capped(1.0) == 1.5
    assert make_gain(cfg, 3.0)(0.0) == 3.0 and make_gain(cfg, 3.0)(1.0) == pytest.approx(2.0)
    law = make_schedule(cfg, np.eye(4), 0.02, 0.2, max_gain(0.34)).law
    assert law.gain(0.0) <= STABILITY_MARGIN / 0.34


def test_the_twist_history_integrates_what_was_sent() -> None:
    h = TwistHistory(keep_s=1.0)
    assert np.all(h.motion(0.0, 1.0) == 0)  # before the first twist the arm is at rest
    v = np.array([0.01, 0, 0, 0, 0, 0.1])
    h.sent(1.0, v)
    h.sent(1.5, np.zeros(6))  # a stop
    h.sent(2.0, -v)
    np.testing.assert_allclose(h.motion(0.0, 1.25), 0.25 * v)
    np.testing.assert_allclose(h.motion(1.25, 2.5), 0.25 * v - 0.5 * v)  # the last twist held on until t1
    for t in np.arange(2.1, 5.0, 0.1):
        h.sent(float(t), v)
    assert len(h._t) <= 12  # only keep_s of it is kept


# -- end to end -----------------------------------------------------------------------------------------
FAST = {  # the campaign poses' law and fast gains (configs/sim.yaml campaign.servo), the ones a delay breaks
    "servo.law": "decoupled",
    "servo.gain": {"kind": "adaptive", "gain_at_zero": 5, "gain_at_infinity": 2, "slope_at_zero": 2000,
                   "secondary": 2.0},
    "servo.secondary_task_gate_px": 0,
    "servo.identity_dwell_frames": 4,
    "servo.convergence": {"tolerance_px": 1.0, "theta_u_tolerance_deg": 0.5, "hold_frames": 5,
                          "frame_tolerance_px": 1.5},
}
#: a late world; the shipped sim configs declare their on-time frames (servo.max_delay_s 0): here the default a lab
#: keeps, 0.3 s
LATE = {"image_source.scanner_latency_s": 0.2, "image_source.scanner_latency_jitter_s": 0.005,
        "servo.max_delay_s": 0.3}
#: a bang-bang limit cycle flips the saturated twist's sign every half period: behind D = 0.2 s a relay loop cycles
#: with a period of about 4 D, so 10 flips in the 4-5 s these tasks take (the unbounded loop: vz at the 0.02 m/s
#: limit for 60 s); a stable approach saturates while far and may overshoot once each way: 2 flips, measured under
#: every BLAS kernel and OpenCV path. The bound sits between: twice the stable count, under half a cycle's
MAX_SATURATED_FLIPS = 4
#: the error's envelope (max per 1 s window) may rise by the fused fits' jitter (about 1 px per frame) only
ENVELOPE_SLACK_PX = 1.5


def _run(tmp_path, **edits):
    from conftest import REPO, apply_edits

    from usrobot.config import parse_config, read_yaml
    from usrobot.servo.run import run_servo_command

    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), {**FAST, **LATE, **edits})
    res = run_servo_command(parse_config(data, str(REPO / "configs" / "sim.yaml")), tmp_path, plots=False)
    header = (tmp_path / "telemetry.csv").read_text().splitlines()[0].split(",")
    tel = np.loadtxt(tmp_path / "telemetry.csv", delimiter=",", skiprows=1, ndmin=2)
    return res, {h: tel[:, i] for i, h in enumerate(header)}


def _saturated_flips(tel: dict) -> int:
    vz = tel["vz"][tel["saturated"] > 0]
    s = np.sign(vz[vz != 0])
    return int(np.count_nonzero(s[1:] != s[:-1]))


def _envelope_rises(tel: dict) -> list[float]:
    t, err = tel["t_s"], tel["err_max_px"]
    ok = np.isfinite(err)
    t, err = t[ok], err[ok]
    edges = np.arange(t[0], t[-1], 1.0)
    env = [float(np.max(err[(t >= a) & (t < a + 1.0)])) for a in edges if np.any((t >= a) & (t < a + 1.0))]
    return [b - a for a, b in itertools.pairwise(env)]


@pytest.mark.slow
@pytest.mark.closed_loop
def test_a_delayed_task_with_the_known_offset_converges_without_a_limit_cycle(tmp_path) -> None:
    res, tel = _run(tmp_path, **{"image_source.time_offset_s": -0.2})
    assert res.converged, res.message
    within("saturated vz sign flips", _saturated_flips(tel), MAX_SATURATED_FLIPS, "no bang-bang limit cycle")
    within("error envelope rise (px)", max(_envelope_rises(tel), default=0.0), ENVELOPE_SLACK_PX,
           "the error's envelope decreases, up to the fused fits' jitter")


@pytest.mark.slow
@pytest.mark.closed_loop
def test_with_no_offset_max_delay_keeps_it_stable_only_slower(tmp_path) -> None:
    known, _ = _run(tmp_path / "known", **{"image_source.time_offset_s": -0.2})
    unknown, tel = _run(tmp_path / "unknown")
    assert unknown.converged, unknown.message
    within("saturated vz sign flips", _saturated_flips(tel), MAX_SATURATED_FLIPS, "no bang-bang limit cycle")
    assert float(np.max(tel["gain"])) <= STABILITY_MARGIN / (0.3 + PERIOD) + 1e-6  # telemetry: 9 digits
    print(f"converged in {known.time_to_converge_s} s with the offset, {unknown.time_to_converge_s} s without")
    assert unknown.time_to_converge_s >= known.time_to_converge_s
