"""Simulated world: the sim robot follows commanded twists; rendered wires sit at the analytic pixels."""

from __future__ import annotations

import numpy as np
import pytest

from usrobot import geometry as geo
from usrobot.interfaces import DriverContext, RobotFault, checked_twist
from usrobot.sim.clock import SimClock
from usrobot.sim.robot import SimRobot, SimRobotOptions
from usrobot.sim.synthetic import SyntheticImageSource, SyntheticOptions
from usrobot.sim.world import SimWorldOptions, World


def _ctx() -> DriverContext:
    ctx = DriverContext(clock=SimClock())
    ctx.provide(World(SimWorldOptions()))
    return ctx


def test_sim_robot_follows_ee_twist():
    ctx = _ctx()
    with SimRobot(SimRobotOptions(latency_s=0.0, max_linear_acc_m_s2=100, max_angular_acc_deg_s2=1e5), ctx) as r:
        T0 = r.pose()
        tw = np.array([0.01, -0.02, 0.005, 0.05, -0.1, 0.2])
        r.send_velocity(tw, "ee")
        ctx.clock.advance(1.0)
        T1 = r.pose()
    expected = geo.integrate_body_twist(T0, tw, 1.0)
    assert np.allclose(T1[:3, 3], expected[:3, 3], atol=2e-4)
    assert np.degrees(np.linalg.norm(geo.theta_u(expected[:3, :3].T @ T1[:3, :3]))) < 0.05


def test_bad_twist_arguments_are_refused_before_motion():
    """A frame other than ee/base, or a NaN/inf component, is a caller bug: ValueError, nothing commanded."""
    ctx = _ctx()
    with SimRobot(SimRobotOptions(latency_s=0.0), ctx) as r:
        T0 = r.pose()
        for twist, frame, msg in (
            (np.zeros(6), "tool", "frame must be 'ee' or 'base'"),
            (np.array([0.01, np.nan, 0, 0, 0, 0]), "ee", "NaN or inf"),
            (np.array([0, 0, 0, np.inf, 0, 0]), "base", "NaN or inf"),
        ):
            with pytest.raises(ValueError, match=msg):
                r.send_velocity(twist, frame)
        ctx.clock.advance(0.5)
        np.testing.assert_array_equal(r.pose(), T0)
    tw = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.1])
    out = checked_twist(tw, "ee")
    np.testing.assert_array_equal(out, tw)
    out[0] = 5.0
    assert tw[0] == 0.01  # a copy: the driver may scale it without touching the caller's array


def test_sim_robot_base_twist_latency_and_saturation():
    ctx = _ctx()
    opts = SimRobotOptions(latency_s=0.1, max_linear_m_s=0.05, max_linear_acc_m_s2=1000)
    with SimRobot(opts, ctx) as r:
        p0 = r.pose()[:3, 3].copy()
        r.send_velocity(np.array([1.0, 0, 0, 0, 0, 0]), "base")  # 1 m/s asked, 0.05 allowed
        ctx.clock.advance(0.1)
        assert np.allclose(r.pose()[:3, 3], p0, atol=1e-9)  # nothing moved during the latency
        ctx.clock.advance(1.0)
        assert np.isclose(r.pose()[0, 3] - p0[0], 0.05, atol=1e-3)
        r.stop()
        p1 = r.pose()[:3, 3].copy()
        ctx.clock.advance(1.0)
        assert np.linalg.norm(r.pose()[:3, 3] - p1) < 1e-3  # stops within the deceleration distance


def test_sim_robot_acceleration_limit():
    ctx = _ctx()
    with SimRobot(SimRobotOptions(latency_s=0.0, max_linear_acc_m_s2=0.1), ctx) as r:
        x0 = r.pose()[0, 3]
        r.send_velocity(np.array([0.05, 0, 0, 0, 0, 0]), "base")
        ctx.clock.advance(0.2)
        # v ramps at 0.1 m/s^2: x = 0.5 a t^2 = 0.002 m after 0.2 s
        assert np.isclose(r.pose()[0, 3] - x0, 0.002, atol=1e-4)


def test_sim_robot_injected_fault():
    ctx = _ctx()
    opts = SimRobotOptions.model_validate({"faults": [{"kind": "protective_stop", "at_s": 0.5}]})
    with SimRobot(opts, ctx) as r:
        r.send_velocity(np.zeros(6))
        ctx.clock.advance(0.6)
        assert "protective stop" in r.fault()
        with pytest.raises(RobotFault):
            r.send_velocity(np.zeros(6))


def test_rendered_wire_centres_match_analytic_intersection():
    """The intensity centroid of each rendered section lies within 0.5 px of the line/plane intersection."""
    ctx = _ctx()
    world = ctx.service(World)
    src = SyntheticImageSource(SyntheticOptions(), ctx)
    with SimRobot(SimRobotOptions(), ctx) as robot, src:
        robot.send_velocity(np.array([0.003, 0.002, 0.004, 0.02, -0.03, 0.05]), "ee")
        for _ in range(5):
            frame = src.grab()
            truth = world.line_pixels()[:2]
            img = frame.image.astype(float)
            bg = np.median(img)
            for r, c in truth:
                r0, c0 = round(r), round(c)
                win = img[r0 - 9 : r0 + 10, c0 - 9 : c0 + 10] - bg
                win[win < 60] = 0
                rr, cc = np.mgrid[r0 - 9 : r0 + 10, c0 - 9 : c0 + 10]
                cen = np.array([(win * rr).sum(), (win * cc).sum()]) / win.sum()
                assert np.linalg.norm(cen - [r, c]) < 0.5


def test_world_truth_is_consistent():
    """Pixel of a line = projection of the analytic intersection point; directions are unit."""
    world = World(SimWorldOptions())
    T = world.true_base_T_probe()
    q = world.line_intersections_probe(T)
    assert np.allclose(q[:, 2], 0, atol=1e-12)
    # each intersection lies on its base-frame line
    pb = geo.transform_points(T, q)
    for k in range(len(pb)):
        d = pb[k] - world.line_points[k]
        assert np.linalg.norm(np.cross(d, world.line_dirs[k])) < 1e-12


def test_synthetic_source_serves_the_newest_frame_after_the_caller_fell_behind():
    """Like a grabber keeping the newest frame: after a 1 s gap the next frame is stamped within one period of
    now (not a second in the past while drawn at the present pose), the frames passed over count as dropped,
    and then frames come at the frame rate again."""
    ctx = _ctx()
    src = SyntheticImageSource(SyntheticOptions(fps_hz=25.0), ctx)
    with src:
        f0 = src.grab()
        ctx.clock.sleep(1.0)
        f1 = src.grab()
        assert 0.0 <= ctx.clock.now() - f1.timestamp_s < src.frame_period_s
        assert f1.index - f0.index - 1 == src.dropped_frames == 24
        f2 = src.grab()
        assert f2.index == f1.index + 1 and f2.timestamp_s == pytest.approx(f1.timestamp_s + 0.04)
        assert src.dropped_frames == 24


def test_the_simulated_clock_lives_in_the_simulator() -> None:
    """The driver contract (``usrobot.interfaces``) holds the clock's ABC; the lockstep scheduler is the simulator's."""
    import usrobot.interfaces as contract

    assert not hasattr(contract, "SimClock") and not hasattr(contract, "_Ticker")
    assert issubclass(SimClock, contract.Clock) and SimClock.simulated and not contract.WallClock.simulated
    assert SimClock.__module__ == "usrobot.sim.clock"
