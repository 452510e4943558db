"""The servo task's steps one by one (acquire, measure, command, convergence / hold, statistics), the control-law
schedule, the stop reasons (one ``reason_of``) and the observer hooks."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import REPO, apply_edits

from usrobot.cli import EXIT_CODES
from usrobot.config import ServoConfig, parse_config, read_yaml
from usrobot.interfaces import (
    DriverError,
    FrameTimeout,
    ImageSourceError,
    Interrupted,
    RobotFault,
    SwitchReleased,
)
from usrobot.journal import JournalError
from usrobot.observer import Observer
from usrobot.outcome import RECOVERABLE, Outcome, reason_of
from usrobot.runtime import open_devices
from usrobot.safety import SafetyViolation
from usrobot.servo.control import DecoupledLaw, GatedSchedule, LawSchedule, ServoLaw, TranslationLaw, make_schedule
from usrobot.servo.result import ConvergenceHold, IterationStats
from usrobot.servo.task import FeaturesLost, LoopState, ServoTask
from usrobot.servo.telemetry import COLUMNS, INDEX
from usrobot.validation import TaskAborted
from usrobot.vision.extract import SectionTracker, extract_points


def _cfg(**edits: Any):
    data = apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)
    return parse_config(data, str(REPO / "configs" / "sim.yaml"))


# -- stop reasons ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("exc", "outcome", "message"),
    [
        (RobotFault("protective stop"), Outcome.ROBOT_FAULT, "robot fault: protective stop"),
        (ImageSourceError("died"), Outcome.IMAGE_SOURCE, "image source: died"),
        (FrameTimeout("no frame"), Outcome.IMAGE_SOURCE, "image source: no frame"),
        (SwitchReleased("released at 3 s"), Outcome.SWITCH_RELEASED, "released at 3 s"),
        (SafetyViolation("tilt 50 deg"), Outcome.SAFETY, "safety envelope: tilt 50 deg"),
        (FeaturesLost("lost for 6 frames"), Outcome.FEATURES_LOST, "lost for 6 frames"),
        (Interrupted("SIGTERM"), Outcome.INTERRUPTED, "interrupted by SIGTERM"),
        (KeyboardInterrupt(), Outcome.INTERRUPTED, "interrupted by SIGINT"),
        (JournalError("cannot write x"), Outcome.JOURNAL, "cannot write x"),
        (TaskAborted(Outcome.ROBOT_FAULT, "verification: x"), Outcome.ROBOT_FAULT, "verification: x"),
        (DriverError("recording: disk full"), Outcome.EXCEPTION, "DriverError: recording: disk full"),
        (RuntimeError("boom"), Outcome.EXCEPTION, "RuntimeError: boom"),
    ],
)  # fmt: skip
def test_reason_of_every_error(exc: BaseException, outcome: Outcome, message: str) -> None:
    assert reason_of(exc) == (outcome, message)


def test_outcomes_are_strings_with_an_exit_code_each() -> None:
    assert set(EXIT_CODES) == set(Outcome)
    assert Outcome.TIMEOUT == "timeout" and f"{Outcome.SAFETY}" == "safety" and str(Outcome.JOURNAL) == "journal"
    assert {o for o in Outcome if o.recoverable} == RECOVERABLE == {
        "timeout", "features_lost", "not_converged", "sample_rejected"
    }
    assert [o for o in Outcome if o.succeeded] == [Outcome.CONVERGED, Outcome.COMPLETED]
    assert all(EXIT_CODES[o] == 0 for o in Outcome if o.succeeded)
    assert all(EXIT_CODES[o] > 0 for o in Outcome if not o.succeeded)


# -- control laws ------------------------------------------------------------------------------------------
def test_the_law_is_chosen_once_from_the_config() -> None:
    E = np.eye(4)
    paper = make_schedule(ServoConfig(secondary_task_gate_px=0), E, 0.02, 0.2)
    assert type(paper) is LawSchedule and type(paper.law) is ServoLaw
    gain = {"kind": "adaptive", "gain_at_zero": 5, "gain_at_infinity": 2, "slope_at_zero": 2000, "secondary": 2.0}
    dec = make_schedule(ServoConfig(law="decoupled", gain=gain, secondary_task_gate_px=0), E, 0.02, 0.2)
    assert type(dec.law) is DecoupledLaw and dec.law.keep_direction
    gated = make_schedule(ServoConfig(secondary_task_gate_px=10), E, 0.02, 0.2)
    assert isinstance(gated, GatedSchedule) and isinstance(gated.translation, TranslationLaw)
    with pytest.raises(ValueError, match="secondary gain"):
        DecoupledLaw(lambda n: 1.0, E, 0.02, 0.2)


def test_translation_phase_hysteresis() -> None:
    """Translations alone from 3 gates of visual error on, the full law again below one gate; in between the
    phase holds (hysteresis), starting in the translation phase."""
    sched = make_schedule(ServoConfig(secondary_task_gate_px=10), np.eye(4), 0.02, 0.2)
    phases = []
    for err in (100, 20, 9, 20, 29, 31, 15, 5):
        law = sched.select(err)
        phases.append(isinstance(law, TranslationLaw))
        assert phases[-1] == sched.translation_only
    assert phases == [True, True, False, False, False, True, True, False]


def test_convergence_hold() -> None:
    hold = ConvergenceHold(tolerance_px=1.0, tolerance_deg=0.5, in_tol_frames=2, hold_samples=3)
    T = np.eye(4)
    pts = np.array([[10.0, 20.0], [12.0, 22.0]])
    seq = [(0.5, 0.1), (2.0, 0.1), (0.5, 0.1), (0.5, 0.1), (0.5, 0.6)] + [(0.5, 0.1)] * 4
    ends = [hold.update(0.04 * k, e, tu, pts, T) for k, (e, tu) in enumerate(seq)]
    # in tolerance twice (frames 2, 3): converged at frame 3, held once; frame 4 out (theta-u): start over;
    # converged again at frame 6, held frames 6, 7, 8
    assert ends[:8] == [None] * 8 and ends[8] == "converged in 0.24 s, held"
    assert hold.converged_at == pytest.approx(0.24) and len(hold.held_px) == 3
    np.testing.assert_allclose(hold.held_px[0], [11.0, 21.0])


def test_a_looser_frame_tolerance_averages_the_jitter_of_fused_fits_out() -> None:
    """Fused B-mode fits jitter ~1 px per frame: with ``frame_tolerance_px`` the frames may stray up to it while
    their mean error stays within the tolerance (the sample is that mean); a frame beyond it starts over, and a
    mean off the target holds nothing."""
    T = np.eye(4)
    pts = np.array([[10.0, 20.0], [12.0, 22.0]])
    jitter = [np.array([[1.3, 0.0], [-1.2, 0.0]]), np.array([[-1.2, 0.0], [1.3, 0.0]])]
    strict = ConvergenceHold(1.0, 0.5, in_tol_frames=2, hold_samples=4)
    loose = ConvergenceHold(1.0, 0.5, in_tol_frames=2, hold_samples=4, frame_tolerance_px=1.5)
    ends = [(h.update(0.04 * k, 1.3, 0.1, pts, T, jitter[k % 2]), h) for k in range(5) for h in (strict, loose)]
    assert all(e is None for e, h in ends if h is strict) and strict.converged_at is None
    assert [e for e, h in ends if h is loose] == [None] * 4 + ["converged in 0.04 s, held"]
    # one frame past the frame tolerance starts over
    hold = ConvergenceHold(1.0, 0.5, in_tol_frames=2, hold_samples=2, frame_tolerance_px=1.5)
    for k, err in enumerate((1.3, 1.6, 1.3, 1.3)):
        assert hold.update(0.04 * k, err, 0.1, pts, T, jitter[k % 2]) is None
    assert hold.converged_at == pytest.approx(0.12)
    # each frame within 1.5 px but the mean 1.2 px off: never converged; the held window slides until it is
    off = np.array([[1.2, 0.0], [1.2, 0.0]])
    hold = ConvergenceHold(1.0, 0.5, in_tol_frames=2, hold_samples=3, frame_tolerance_px=1.5)
    assert all(hold.update(0.04 * k, 1.2, 0.1, pts, T, off) is None for k in range(10))
    assert hold.converged_at is None
    hold = ConvergenceHold(1.0, 0.5, in_tol_frames=1, hold_samples=4, frame_tolerance_px=1.5)
    far = np.array([[1.45, 0.0], [1.45, 0.0]])
    seq = [np.zeros((2, 2)), far, far, far, far / 7.25, np.zeros((2, 2))]
    ends = [hold.update(0.04 * k, float(np.max(np.linalg.norm(d, axis=1))), 0.1, pts, T, d) for k, d in enumerate(seq)]
    # held means: frames 0-3 1.09 px, 1-4 1.14 px (slid), 2-5 0.78 px: held
    assert ends[:5] == [None] * 5 and ends[5] == "converged in 0.00 s, held"
    assert len(hold.held_px) == 4


def test_iteration_statistics() -> None:
    stats = IterationStats(frame_period_s=0.04)
    for idx in (0, 1, 4, 5):
        stats.frame_seen(idx)
    assert stats.skipped == 2
    stats.iteration(1.0), stats.iteration(50.0)
    assert stats.late == 1 and list(stats.compute_ms) == [1.0, 50.0]
    for p in ([[0, 0], [10, 0]], [[3, 4], [10, 5]], [[6, 8], [10, 10]]):
        stats.path(np.array(p, dtype=float))
    assert stats.path_ratio() == pytest.approx(1.0)  # both points on straight lines
    assert IterationStats(0.04).path_ratio() is None


# -- the steps on the simulated world ----------------------------------------------------------------------
def test_acquire_counts_lost_frames_stops_and_ends_after_too_many() -> None:
    cfg = _cfg(**{"image_source.faults": [{"kind": "drop_frames", "at_s": 0.0}]})
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev)
        st = LoopState(t_start=dev.clock.now())
        dev.robot.command(np.array([0.001, 0, 0, 0, 0, 0]), "ee")
        for k in range(1, cfg.servo.max_lost_frames + 1):
            assert task.acquire(st) is None and task.frames.lost == k
            assert not dev.robot.moving and not np.any(dev.robot.driver.command_log[-1][1])
        with pytest.raises(ImageSourceError, match=r"image lost for 6 frames"):
            task.acquire(st)


def test_acquire_ends_the_task_at_its_timeout() -> None:
    cfg = _cfg(**{"servo.timeout_s": 0.1})
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev)
        st = LoopState(t_start=dev.clock.now())
        while st.outcome is None:
            task.acquire(st)
        assert st.outcome is Outcome.TIMEOUT and st.message == "not converged within 0.1 s"
        assert dev.clock.now() > 0.1


def test_measure_finds_the_sections_and_counts_lost_ones() -> None:
    cfg = _cfg()
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev)
        st = LoopState(t_start=dev.clock.now())
        goal = task.goal(dev.robot.pose())
        frame = task.acquire(st)
        res = extract_points(frame.image, None, cfg.vision)
        m = task.measure(st, res, goal)
        truth = dev.context.truth.section_pixels()
        assert m is not None and m.state == "separated" and task.frames.lost == 0
        assert np.max(np.linalg.norm(np.sort(m.pts_px, axis=0) - np.sort(truth, axis=0), axis=1)) < 1.0
        assert m.err_px == pytest.approx(np.max(np.linalg.norm(m.pts_px - task.target_px, axis=1)))
        assert m.rank == 4  # sections far apart
        blank = extract_points(np.zeros_like(frame.image), None, cfg.vision)
        dev.robot.command(np.array([0.001, 0, 0, 0, 0, 0]), "ee")
        for k in range(1, cfg.servo.max_lost_frames + 1):
            assert task.measure(st, blank, goal) is None and task.frames.lost == k and not dev.robot.moving
        with pytest.raises(FeaturesLost, match=r"wire sections lost for 6 frames \(found 0\)"):
            task.measure(st, blank, goal)


def test_command_goes_through_the_guard_and_fills_the_phase() -> None:
    cfg = _cfg(**{"safety.max_linear_acc_m_s2": 0.1})
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev)
        st = LoopState(t_start=dev.clock.now())
        goal = task.goal(dev.robot.pose())
        frame = task.acquire(st)
        m = task.measure(st, extract_points(frame.image, None, cfg.vision), goal)
        row = task.telemetry.new_row()
        out, cmd = task.command(m, goal, row)
        assert row[INDEX["translation_only"]] == 1.0  # far from the target: the translation phase (gate 10 px)
        assert not np.any(out.twist_ee[3:])
        np.testing.assert_array_equal(dev.robot.driver.command_log[-1][1], cmd)
        # from rest: ramped by the guard to one period of acceleration at most
        assert np.linalg.norm(cmd[:3]) <= cfg.safety.max_linear_acc_m_s2 * 0.04 * (1 + 1e-12)
        assert np.linalg.norm(out.twist_ee[:3]) > np.linalg.norm(cmd[:3])


class _Watcher(Observer):
    """Records the hooks; at each frame, what the arm had been sent by then."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot
        self.events: list[tuple[str, Any]] = []

    def task_started(self, info):
        self.events.append(("started", dict(info)))

    def frame(self, image, row, features):
        sent = self.robot.driver.command_log[-1][1] if self.robot.driver.command_log else None
        self.events.append(("frame", (image.shape, row.copy(), dict(features), None if sent is None else sent.copy())))

    def task_ended(self, info):
        self.events.append(("ended", dict(info)))


def test_observer_sees_every_iteration_after_its_command() -> None:
    cfg = _cfg(**{"servo.timeout_s": 3.0, "image_source.faults": [{"kind": "blank_frames", "at_s": 1.0,
                                                                   "duration_s": 0.1}]})  # fmt: skip
    with open_devices(cfg) as dev:
        watcher = _Watcher(dev.robot)
        res = ServoTask.from_config(cfg, dev, observer=watcher, info={"kind": "pose", "pose_index": 3}).run()
    kinds = [k for k, _ in watcher.events]
    assert kinds[0] == "started" and kinds[-1] == "ended" and set(kinds[1:-1]) == {"frame"}
    started = watcher.events[0][1]
    assert started["kind"] == "pose" and started["pose_index"] == 3 and started["target_px"] == [144.0, 384.0]
    assert started["theta_u_deg"] == [0.0, 5.0, 15.0]
    frames = [v for k, v in watcher.events if k == "frame"]
    lost = [f for f in frames if f[2]["state"] == "lost"]
    moving = [f for f in frames if f[2]["state"] != "lost"]
    assert len(moving) == res.iterations and 1 <= len(lost) <= 3
    for shape, row, features, sent in moving:
        assert shape == (576, 768) and row.shape == (len(COLUMNS),)
        np.testing.assert_array_equal(row[INDEX["vx"] : INDEX["wz"] + 1], sent)  # the command was already sent
        np.testing.assert_array_equal(row[INDEX["u1"] : INDEX["v2"] + 1], features["points_px"].reshape(4))
        assert set(features) == {"points_px", "n_found", "fused", "target_px", "roi", "state", "u_probe",
                                 "scales_m_per_px"}  # fmt: skip
        assert len(features["roi"]) == 4
        assert np.allclose(np.linalg.norm(features["u_probe"], axis=1), 1.0)  # the wire directions, probe frame
        np.testing.assert_array_equal(features["scales_m_per_px"], cfg.probe.initial_calibration.scales)
    for _, _, features, sent in lost:
        assert features["n_found"] == 0 and not np.any(sent)  # stopped before the observer saw it
        assert features["u_probe"] is None
    ended = watcher.events[-1][1]
    assert ended["reason"] == res.reason == "timeout" and ended["iterations"] == res.iterations


def test_the_task_leaves_its_tracker_at_rest_where_it_ends() -> None:
    """A tracker given to a task (the campaign's, carried from pose to pose) is the one the task follows the
    sections with; it ends with both sections known and no motion memory (the arm is stopped)."""
    cfg = _cfg(**{"servo.timeout_s": 1.0})
    tracker = SectionTracker(cfg.vision)
    with open_devices(cfg) as dev:
        task = ServoTask.from_config(cfg, dev, tracker=tracker)
        assert task.tracker is tracker
        res = task.run()
    assert res.iterations > 0 and tracker.tracking
    assert not np.any(tracker.state.velocity_px) and not np.any(tracker.state.track[1])
