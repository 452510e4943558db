"""Issue 13 points 1 and 2 on fixed simulated labs: no servo and no campaign on a single blob without history
(with today's extractor, which calls it two fused sections, and with one that calls it one section), and the
crossing check: a true crossing passes and its sample is moved onto the crossing, a plane off the crossing and a
single section (the issue's false-crossing lab) fail, the probe goes back where it was. Issue 27: with a late
scanner the check measures each end from its still frames as they arrive during the next motion, about as fast as
on time; an end whose still frames were lost is measured again; a fault meanwhile stops the arm."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import OFFSET_KNOWN, REPO, apply_edits
from margins import ACCURATE, assert_calibration_honest, at_least, campaign_truth, within

from usrobot import geometry as geo
from usrobot.campaign.crossing import MEASURE_FRAMES, CrossingChecker
from usrobot.cli import main
from usrobot.config import parse_config, read_yaml
from usrobot.outcome import Outcome
from usrobot.runtime import open_devices
from usrobot.servo.result import ServoResult
from usrobot.servo.task import ServoTask, make_estimators
from usrobot.sim.world import SimWorldOptions, World

pytestmark = [pytest.mark.slow, pytest.mark.closed_loop]  # fixed simulated labs (about 6 s in all)

#: issue 13's lab: the default world with only the truth changed; one section is below the image at the start
ISSUE13_TRUTH = {
    "sx_m_per_px": 9.1e-5,
    "sy_m_per_px": 1.05e-4,
    "translation_m": [0.183, 0.012, -0.004],
    "euler_xyz_deg": [-2.2, 3.1, 1.4],
}


def _data(**edits: Any) -> dict:
    return apply_edits(read_yaml(REPO / "configs" / "sim.yaml"), edits)


def _cfg(data: dict):
    return parse_config(data, str(REPO / "configs" / "sim.yaml"))


def _world(data: dict) -> World:
    size, c = data["probe"]["image_size_px"], data["probe"]["image_center_px"]
    return World(SimWorldOptions(**data["sim"]), (size["rows"], size["cols"]), (c["row"], c["col"]))


def _held(T: np.ndarray, px: np.ndarray) -> ServoResult:
    """A servo task's result as if it had converged and held at ``T`` on pixel ``px``."""
    return ServoResult(Outcome.CONVERGED, "held", True, 1.0, 0.1, 0.1, 10, 0, 0, np.zeros(0), None, None,
                       held_pixel_rc=np.asarray(px, float), held_base_T_ee=np.asarray(T, float))  # fmt: skip


def _at_crossing(data: dict, offset_m: float) -> dict:
    """``data`` with the start pose moved along the true image normal to ``offset_m`` from the crossing."""
    w = _world(data)
    T = w.true_base_T_ee()
    base_T_probe = w.true_base_T_probe()
    q = geo.transform_points(geo.inv(base_T_probe), w.crossing_base_m)
    T[:3, 3] += (q[2] - offset_m) * base_T_probe[:3, 2]
    data["sim"]["start_pose"]["translation_m"] = T[:3, 3].tolist()
    return data


# -- point 1: a single blob without history ----------------------------------------------------------------
def test_the_servo_task_does_not_servo_on_a_single_blob_without_history() -> None:
    """The extractor calls one blob without a history of two sections one section; the task does not servo
    on it (one mechanism: the extractor's history decides, the task stops)."""
    cfg = _cfg(_data(**{"sim.truth": ISSUE13_TRUTH}))
    with open_devices(cfg) as dev:
        res = ServoTask.from_config(cfg, dev).run()
        sent = [tw for _, tw, _ in dev.robot.driver.command_log]
    assert res.reason is Outcome.FEATURES_LOST and not res.converged
    assert "only one wire section is visible (row" in res.message and "never seen apart" in res.message
    assert not any(np.any(tw) for tw in sent)  # the arm was never commanded to move


def test_a_campaign_with_one_section_in_view_stops_before_any_pose(tmp_path, capsys) -> None:
    """The issue's lab without the start search: exit 1, one line saying what is wrong and what to do, nothing
    moved, nothing recorded (with the search, the second section comes into view: ``test_the_start_search...``)."""
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(_data(**{"sim.truth": ISSUE13_TRUTH, "campaign.start_search_m": 0.0})))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "only one wire section is visible at the start pose (row " in err
    assert "move the probe so that both wire sections are in the image" in err
    assert not (tmp_path / "out" / "samples.jsonl").read_text().strip()
    assert not (tmp_path / "out" / "start.json").exists()  # a resume after moving the probe starts from there


def test_a_campaign_with_no_section_in_view_says_so(tmp_path, capsys) -> None:
    data = _data()
    data["sim"]["phantom"]["crossing_m"][1] += 0.2  # 20 cm to the side: no wire in the image
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "no wire section is visible at the start pose: move the probe over the phantom" in err


# -- point 2: the crossing check ---------------------------------------------------------------------------
def _check(data: dict, held_px: np.ndarray | None = None, hook=None, offset_unset: bool = False):
    """Run the check at the sim's start pose (held there, on ``held_px``; default the sections' true midpoint)
    with the true calibration and the config's wire priors; returns the check, the world and the poses. A world
    whose offset ``data`` does not set has the shipped scanner latency, known (``OFFSET_KNOWN``), as the campaign's
    temporal calibration leaves it. ``hook(dev)``, if given, is called before the check; what it returns, if not
    None, after it. ``offset_unset``: ``data`` as it is, its offset not set."""
    known = "time_offset_s" in data["image_source"] or offset_unset
    cfg = _cfg(data if known else apply_edits(data, dict(OFFSET_KNOWN)))
    truth = cfg.world.options.truth
    servo = cfg.campaign.servo_for_poses(cfg.servo)
    with open_devices(cfg) as dev:
        world = dev.context.service(World)
        T0 = dev.robot.pose()
        px = world.line_pixels()[:2].mean(axis=0) if held_px is None else held_px
        checker = CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc())
        after = hook(dev) if hook is not None else None
        check = checker.check(dev, truth, make_estimators(servo), _held(T0, px), servo)
        if after is not None:
            after()
        T_end = dev.robot.pose()
    return check, world, T0, T_end


#: How precisely the check's ends measure, by render style: the RMS of the measured plane offset's error (um) and
#: the crossing pixel's bound (px). Round disks: the extractor's noise (0.03 px per section). B-mode sections: their
#: speckle texture, which does not average out over still frames (it moves with the probe, as real speckle), shifts
#: each end's centroids by ~0.1 px. Over 6 render seeds x 3 offsets the plane offset was off by 21 um RMS, 36 um at
#: most (disks: 4 um, 10 um): one seed's error is a draw of that, bounded at 3.5 RMS (a normal draw beyond it:
#: p < 5e-4). The check is open loop (same values under every kernel); the render seed is what varies it.
CHECK_NOISE = {"disk": (4.0, 0.08), "bmode": (21.0, 0.3)}
OFFSET_RMS_BOUND = 3.5


@pytest.mark.parametrize("style", sorted(CHECK_NOISE))
@pytest.mark.parametrize("offset_um", [0.0, 40.0, -70.0])
def test_a_true_crossing_passes_and_its_sample_is_moved_onto_the_crossing(offset_um, style) -> None:
    """Held like the servo holds it (the plane a few tens of um off the crossing inside the fusion deadband, the
    pixel on the sections' midpoint): the check passes, and its sample has the plane through the crossing and
    the crossing's own pixel, where eq. (2) wants them (within what the frames' look lets the ends measure)."""
    offset_rms_um, pixel_tol_px = CHECK_NOISE[style]
    offset_tol_um = OFFSET_RMS_BOUND * offset_rms_um
    check, world, T0, T_end = _check(_at_crossing(_data(**{"image_source.render.style": style}), offset_um * 1e-6))
    assert check.ok, check.message
    rec = check.record
    within("plane offset error (um)", abs(rec["plane_offset_mm"] * 1e3 - offset_um), offset_tol_um)
    within("held separation (px)", rec["held_separation_px"], 1.0)
    within("held midpoint gap (px)", rec["held_midpoint_gap_px"], pixel_tol_px)  # the ends' pixel precision
    within("direction error (deg)", rec["direction_error_deg"], 45)
    assert 0.2 < rec["rate_ratio"] < 5
    at_least("check separation (px)", min(rec["separation_px"]), 12)  # the sections were apart at both ends
    assert 1.0 <= rec["step_mm"] <= 4.0
    json.dumps(rec)  # journaled as is
    q = geo.transform_points(geo.inv(check.base_T_ee @ world.ee_T_probe), world.crossing_base_m)
    # the corrected pose: the plane holds the crossing (held: up to 70 um off), as well as the offset was measured
    within("corrected plane offset (um)", abs(q[2]) * 1e6, offset_tol_um)
    crossing_px = world.truth.probe_to_pixels(q[None, :2], world.image_center_rc)[0]
    within("corrected pixel error (px)", np.linalg.norm(check.pixel_rc - crossing_px), pixel_tol_px)
    # the pose moved only along the normal, its orientation the held one; the probe ended there
    assert np.linalg.norm(geo.theta_u(T0[:3, :3].T @ check.base_T_ee[:3, :3])) < 1e-6
    assert np.linalg.norm(T_end[:3, 3] - check.base_T_ee[:3, 3]) < 3e-5


def test_a_plane_off_the_crossing_fails_and_the_probe_goes_back() -> None:
    """1 mm off the crossing the sections are apart; holding their midpoint is not a sample."""
    check, _, T0, T_end = _check(_at_crossing(_data(), 1e-3))
    assert not check.ok
    assert "at the held pose the sections are" in check.message or "do not change sides" in check.message
    assert np.linalg.norm(T_end[:3, 3] - T0[:3, 3]) < 3e-5


@pytest.mark.parametrize("late", [False, True])
def test_a_verdict_spoilt_by_a_transient_is_measured_again_and_passes(late) -> None:
    """A bright artefact beside the sections (a bubble, a reverberation) taken for one of them in the first
    measurement's frames: its verdict goes against the ends, the check measures once more once it is gone and
    passes on the second measurement; the first verdict is kept in the record. (The artefact is the extractor's
    answer moved for those frames: where the synthetic third blob lands in the check's window depends on the pose.)"""
    data = _at_crossing(_data(), 0.0)
    if not late:
        data = apply_edits(data, {"image_source.scanner_latency_s": 0.0, "image_source.scanner_latency_jitter_s": 0.0,
                                  "image_source.time_offset_s": 0.0})  # fmt: skip
    cfg = _cfg(data if "time_offset_s" in data["image_source"] else apply_edits(data, dict(OFFSET_KNOWN)))
    servo = cfg.campaign.servo_for_poses(cfg.servo)
    with open_devices(cfg) as dev:
        world = dev.context.service(World)
        checker = CrossingChecker(cfg.campaign.crossing_check, cfg.vision, cfg.probe.center_rc())
        extract, spoilt = checker.extract, [0]

        def artefact(image):
            res = extract(image)
            if spoilt[0] < 2 * MEASURE_FRAMES and res.n_found == 2 and not res.fused:  # the first measurement's
                spoilt[0] += 1
                pts = res.points_px.copy()
                pts[1] += (30.0, 40.0)
                return replace(res, points_px=pts)
            return res

        checker.extract = artefact
        T0 = dev.robot.pose()
        held = _held(T0, world.line_pixels()[:2].mean(axis=0))
        check = checker.check(dev, world.truth, make_estimators(servo), held, servo)
    assert spoilt[0] == 2 * MEASURE_FRAMES
    assert check.ok, check.message
    assert check.record["failed_first"].startswith("crossing check: ")
    bound_um = OFFSET_RMS_BOUND * CHECK_NOISE["bmode"][0]
    within("plane offset error (um)", abs(check.record["plane_offset_mm"] * 1e3), bound_um)


def test_the_issue_false_crossing_fails_the_check() -> None:
    """Issue 13's pose 0: one section in view, the plane 8 mm from the crossing, the servo 'converged' on it
    (as it did before point 1): the step either way never splits the blob."""
    data = _data(**{"sim.truth": ISSUE13_TRUTH})
    world = _world(data)
    px = world.line_pixels()[:2]
    visible = px[np.flatnonzero(np.all(np.isfinite(px), axis=1) & (px[:, 0] < 575))[0]]
    check, _, T0, T_end = _check(data, held_px=visible)
    assert not check.ok
    max_step_mm = _cfg(data).campaign.crossing_check.max_step_m * 1e3  # grown to the largest step, still one blob
    assert "one blob, not two separate sections" in check.message and f"{max_step_mm:.2f} mm" in check.message
    assert check.record["step_mm"] == pytest.approx(max_step_mm)
    assert np.linalg.norm(T_end[:3, 3] - T0[:3, 3]) < 3e-5


# -- a late scanner (issue 27): the check does not wait at its ends -------------------------------------------
#: the scanner's latency jitter of issue 27's late worlds (the offset known: what the temporal calibration finds)
JITTER_S = 0.005


def _late(data: dict, latency_s: float) -> dict:
    """``data`` with its frames ``latency_s`` late (jitter ``JITTER_S``) and that offset declared."""
    data["image_source"].update(scanner_latency_s=latency_s, scanner_latency_jitter_s=JITTER_S,
                                time_offset_s=-latency_s)  # fmt: skip
    return data


def _on_time(data: dict) -> dict:
    """``data`` with its frames on time (the shipped world's are late) and declared so."""
    data["image_source"].update(scanner_latency_s=0.0, scanner_latency_jitter_s=0.0, time_offset_s=0.0)
    return data


def _content_of(content: dict[float, float], stamp_s: float) -> float:
    """The true content time of the frame a run stamped ``stamp_s`` (the source's ``content_log``, by its own
    stamp: the core's stamp filter moves a stamp by a few ms, frames are a period apart)."""
    near = min(content, key=lambda s: abs(s - stamp_s))
    assert abs(near - stamp_s) < np.diff(sorted(content)).min() / 2, (stamp_s, near)  # not the neighbour's
    return content[near]


def _spied_check(data: dict, hook=None, offset_unset: bool = False):
    """``_check`` keeping every end the check measures, the source's (stamp, true content time) pairs and the
    arm's commands (``hook`` as ``_check``'s, before the check)."""
    from usrobot.campaign import crossing

    ends: list[crossing._PendingEnd] = []
    init = crossing._PendingEnd.__init__

    def spy(self, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        ends.append(self)

    logs: dict[str, list] = {}

    def keep(dev) -> Any:
        if hook is not None:
            hook(dev)

        def done() -> None:
            logs["content"] = list(dev.source.content_log)
            logs["commands"] = list(dev.robot.driver.command_log)

        return done

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(crossing._PendingEnd, "__init__", spy)
        check, *_ = _check(data, hook=keep, offset_unset=offset_unset)
    return check, ends, logs


#: The plane offset's error (um RMS) of a check on disk frames whose sections vanish for 0.1 s at 0.1 or 0.5 s, on
#: time and 0.15 s late: 6.9 over 8 render seeds each (mean +3.8, 15.4 at most; uninterrupted: CHECK_NOISE's 4). On
#: the B-mode look the speckle's 21 um (25-36 um RMS over 12 seeds late and interrupted, 82 at most) would hide what
#: the interruption does to the measurement, which is what these tests are about.
INTERRUPTED_NOISE_UM = 6.9
#: The same on the B-mode look (the default world's): 28.0 um RMS over 36 draws (12 render seeds x 0 / 0.15 /
#: 0.30 s late, the sections gone at 0.1 s; mean +5.1, 82 at most: the default seed 0.15 s late), against 21 for an
#: uninterrupted check (CHECK_NOISE): the speckle decides, the interruption adds little.
INTERRUPTED_BMODE_NOISE_UM = 28.0


@pytest.mark.parametrize("latency_s", [0.0, 0.15])
@pytest.mark.parametrize("at_s", [0.1, 0.5])
def test_sections_gone_for_a_moment_stop_the_check_at_once_and_it_measures_again(latency_s, at_s) -> None:
    """Frames without any section for 0.1 s (blank frames) during the check's motion or rest: features lost. The
    arm is commanded to stop with the first such frame read (as the servo stops on lost features), waits for the
    sections to come back, measures both ends again and passes, as precisely as an interrupted check on disks does."""
    data = _at_crossing(_data(**{"image_source.render.style": "disk"}), 20e-6)
    data["image_source"]["faults"] = [{"kind": "blank_frames", "at_s": at_s, "duration_s": 0.1}]
    opened: list[float] = []
    check, _, logs = _spied_check(_late(data, latency_s) if latency_s else _on_time(data),
                                  hook=lambda dev: opened.append(dev.source._t0))  # fmt: skip
    assert check.ok, check.message
    period = 1.0 / data["image_source"]["fps_hz"]
    first_blank = opened[0] + math.ceil(at_s / period - 1e-9) * period  # its tick: it arrives (is read) within
    jitter = data["image_source"]["scanner_latency_jitter_s"]  # the jitter of it
    moving = [(t, v) for t, v, *_ in logs["commands"] if first_blank - jitter <= t < first_blank + period]
    assert moving and not np.any(moving[0][1]), moving[:2]  # the first command after it: stop
    within("plane offset error (um)", abs(check.record["plane_offset_mm"] * 1e3 - 20.0),
           OFFSET_RMS_BOUND * INTERRUPTED_NOISE_UM)


def test_on_the_default_look_a_late_check_whose_sections_vanish_measures_again() -> None:
    """The default world's B-mode frames, 0.15 s late, the sections gone for 0.1 s at 0.1 s: stopped, measured
    again, passed, as precisely as an interrupted check on B-mode frames is."""
    data = _at_crossing(_data(), 20e-6)
    data["image_source"]["faults"] = [{"kind": "blank_frames", "at_s": 0.1, "duration_s": 0.1}]
    check, *_ = _spied_check(_late(data, 0.15))
    assert check.ok, check.message
    within("plane offset error, B-mode (um)", abs(check.record["plane_offset_mm"] * 1e3 - 20.0),
           OFFSET_RMS_BOUND * INTERRUPTED_BMODE_NOISE_UM)


@pytest.mark.parametrize("latency_s", [0.15, 0.30])
def test_a_late_scanner_costs_the_check_no_wait_at_its_ends(latency_s) -> None:
    """Frames ``latency_s`` late: each end's still frames arrive during the next motion and are measured then; the
    check passes, its frames were imaged while the arm rested at the end, and it takes about the time of a check on
    frames on time, not the ``2 L`` more of a check that waits at each end for its still frames.

    The bound, from the mechanism: each rest lasts at most one period longer (until the frames still needed, and
    half a period more, are imaged, against three frames read on time), and one more, +- the jitter, for the settle
    in content time (``crossing.settle_s``: the still frames start at the next frame imaged half a period after the
    stop); the way back starts when the last rest
    ends and takes at least what the step law allows (full speed down to ``v / k`` from the target, then the
    approach by 0.8 per period to the return tolerance); the last end's frames arrive ``L`` (+ jitter, + a period
    of reading, + a period of settling) after the rest, so the arm waits at most what they still owe then, and then
    steps onto the crossing
    (a few periods). A check that waits pays at each end ``L`` less the at most two periods its rest took on time."""
    from usrobot.campaign.crossing import RETURN_TOLERANCE_M, STEP_GAIN_PER_PERIOD

    data = _at_crossing(_data(**{"image_source.render.style": "disk"}), 40e-6)  # disks: the same frames pass
    on_time, *_ = _check(_on_time(copy.deepcopy(data)))
    check, ends, logs = _spied_check(_late(data, latency_s))
    assert on_time.ok and check.ok, (on_time.message, check.message)
    assert check.record["step_mm"] == on_time.record["step_mm"]  # the same step: the times compare
    cfg = _cfg(data)
    P, v = 1.0 / data["image_source"]["fps_hz"], cfg.safety.max_linear_m_s
    k, h = STEP_GAIN_PER_PERIOD / P, check.record["step_mm"] * 1e-3
    way_back = max(h - v / k, 0.0) / v + math.log(v / k / RETURN_TOLERANCE_M) / k
    owed = latency_s + JITTER_S + P + P - way_back  # + P: the settle (the first still frame is the first imaged
    # half a period after the stop, one period after it on the frame grid)
    settle = 2 * (P + JITTER_S)  # at each end, in content time: its still frames one period later, +- the jitter
    extra = 2 * P + settle + (owed + 3 * P if owed > 0 else 0.0)
    waits = 2 * (latency_s - 2 * P) + settle  # a check that waits for still frames settles as well
    assert extra < waits  # the bound tells the pipelined check from one that waits
    within("late check time (s)", check.record["time_s"], on_time.record["time_s"] + extra)
    # each measured frame: its content time in its end's rest window, and the arm commanded still when it was imaged
    content = dict(logs["content"])
    measured = [e for e in ends if e.times]
    assert len(measured) == 2 and all(len(e.times) == MEASURE_FRAMES for e in measured)
    for end in measured:
        for t in end.times:
            assert end.at_rest_s <= t <= end.rest_end_s
            true_t = _content_of(content, t + latency_s)
            last = [tw for when, tw, _ in logs["commands"] if when <= true_t][-1]
            moved = [when for when, tw, _ in logs["commands"] if end.at_rest_s <= when <= true_t and np.any(tw)]
            assert not np.any(last) and not moved, (t, true_t)
        assert end.rest_end_s < end.times[-1] + latency_s  # it was measured after the arm had left the end


def test_a_late_end_whose_still_frames_are_lost_is_measured_again() -> None:
    """Frames 0.3 s late, and every frame imaged while the arm rested at the first end lost on the way (the source
    times out on them while the arm goes to the other end): that end cannot be measured any more once a frame imaged
    after its rest arrives; both ends are measured again, at the same step, and the check passes."""
    from usrobot.interfaces import FrameTimeout

    latency_s = 0.3
    data = _late(_at_crossing(_data(**{"image_source.render.style": "disk"}), 40e-6), latency_s)
    lost: list[float] = []

    def drop_first_rest(dev) -> None:
        robot, grab = dev.robot.driver, dev.source.grab
        stops = len(robot.stop_times)

        def dropping(timeout_s: float = 1.0):
            frame = grab(timeout_s=timeout_s)
            content = frame.timestamp_s - latency_s
            if len(robot.stop_times) > stops:  # imaged from the first stop until the arm moved again
                stop = robot.stop_times[stops]
                moves = [t for t, tw, _ in robot.command_log if t > stop and np.any(tw)]
                if stop <= content <= (moves[0] if moves else math.inf):
                    lost.append(content)
                    raise FrameTimeout("lost on the way (test)")
            return frame

        dev.source.grab = dropping

    check, ends, _ = _spied_check(data, hook=drop_first_rest)
    assert len(lost) >= MEASURE_FRAMES + 1  # the whole rest window: no still frame of the first end arrived
    assert check.ok, check.message
    first, *later = [e for e in ends if e.along_m > 0]
    assert first.result is not None and first.result.lost and not first.times
    assert [len(e.times) for e in later] == [MEASURE_FRAMES]  # measured again, once
    assert check.record["step_mm"] == pytest.approx(first.along_m * 1e3)  # at the same step


def test_a_fault_while_a_late_end_is_measured_stops_the_arm() -> None:
    """Frames 0.3 s late and the arm faulting while the first end's frames are measured during the motion to the
    other end: the check stops with the fault and the arm is commanded to stop at it."""
    from usrobot.campaign import crossing

    data = _late(_at_crossing(_data(**{"image_source.render.style": "disk"}), 40e-6), 0.3)
    feed = crossing._PendingEnd.feed
    first_measured: list[float] = []  # when, in a run without the fault, the first end's first frame was measured

    def first(self, frames, frame) -> None:
        feed(self, frames, frame)
        if self.times and not first_measured:
            first_measured.append(frames.clock.now())

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(crossing._PendingEnd, "feed", first)
        assert _check(copy.deepcopy(data))[0].ok
    period = 1.0 / data["image_source"]["fps_hz"]
    fault_s = first_measured[0] + period / 2  # the first end (its rest about 0.20-0.32 s) measured, the arm moving on
    data["robot"] = {"driver": "faulty", "wraps": data["robot"], "faults": [{"kind": "exception", "at_s": fault_s}]}
    stops: list[float] = []
    measured: list[int] = []

    def count(dev) -> None:
        stop = dev.robot.stop

        def counted() -> None:
            stops.append(dev.clock.now())
            stop()

        dev.robot.stop = counted

    def spy(self, frames, frame) -> None:
        feed(self, frames, frame)
        measured.append(len(self.times))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(crossing._PendingEnd, "feed", spy)
        with pytest.raises(RuntimeError, match="injected exception"):
            _check(data, hook=count)
    assert max(measured) >= 1  # the first end was being measured when the fault hit
    assert any(fault_s <= t <= fault_s + period for t in stops)  # at the next frame's step, where the call raised


# -- the start search: touching sections parted by a motion along the probe's normal -------------------------
def _recording_devices(poses: list[np.ndarray]):
    """``open_devices`` that keeps every measured flange pose (the last one: where the run left the arm)."""
    from contextlib import contextmanager

    @contextmanager
    def factory(cfg):
        with open_devices(cfg) as dev:
            measure = dev.robot.pose

            def pose() -> np.ndarray:
                T = measure()
                poses.append(T.copy())
                return T

            dev.robot.pose = pose
            yield dev

    return factory


def _start_check_only(data: dict) -> dict:
    data["campaign"]["generate"]["count"] = 6
    data["campaign"].update(holdout_poses=0, verification={"enabled": False}, validation={"enabled": False})
    return data


#: The start-search campaigns' generated poses: the search is the subject; 12 poses (of the default 20) state the
#: calibration to within ``ACCURATE`` (stated 0.054-0.062 mm, 0.044-0.061 deg here: 0.62 of the bound at most) in
#: half the time
SEARCH_CAMPAIGN_POSES = 12


def test_touching_sections_at_the_start_are_parted_by_a_search_along_the_normal(tmp_path, capsys) -> None:
    """The plane 1 mm from the crossing: the two B-mode sections touch (one blob; nothing tells it from one
    section). Without a search the campaign stops at once; with one it steps the probe along its normal, finds the
    sections apart and runs from there: accurate, trusted, its start one step or more from where it was."""
    data = _at_crossing(_data(), 0.001)
    data["campaign"].update(verification={"enabled": False}, validation={"enabled": False}, start_search_m=0.0)
    data["campaign"]["generate"]["count"] = SEARCH_CAMPAIGN_POSES
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--out", str(tmp_path / "off"), "--quiet"]) == 1
    assert "only one wire section is visible at the start pose (row " in capsys.readouterr().err
    data["campaign"]["start_search_m"] = 0.006
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--out", str(tmp_path / "on"), "--quiet"]) == 0
    calib = json.loads((tmp_path / "on" / "calibration.json").read_text())
    assert calib["trusted"]
    assert_calibration_honest(calib, campaign_truth(tmp_path / "on"), ACCURATE)
    start = np.array(json.loads((tmp_path / "on" / "start.json").read_text())["base_T_ee"])
    T0 = _world(data).true_base_T_ee()
    moved = start[:3, 3] - T0[:3, 3]
    assert np.linalg.norm(moved) >= 0.0019  # one 2 mm step at least, along the normal of the rough calibration
    normal = T0[:3, :3] @ _cfg(data).probe.initial_calibration.ee_T_probe()[:3, 2]
    assert abs(abs(float(moved @ normal)) - np.linalg.norm(moved)) < 1e-4


def test_a_search_that_finds_nothing_ends_where_it_started(tmp_path, capsys) -> None:
    """The plane through the crossing (one blob) and a search of 2 mm, too short to part the sections there: the
    probe goes 2 mm either way along its normal, comes back to where the user put it, and the campaign stops
    saying what it tried; nothing recorded."""
    data = _start_check_only(_at_crossing(_data(), 0.0))
    data["campaign"].update(start_search_m=0.002, start_search_step_m=0.002)
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    poses: list[np.ndarray] = []
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"], devices=_recording_devices(poses)) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "only one wire section is visible at the start pose (row " in err
    assert "nor 2 mm either way along the probe's normal: move the probe so that both wire sections" in err
    assert not (tmp_path / "out" / "start.json").exists()
    reach = max(np.linalg.norm(T[:3, 3] - poses[0][:3, 3]) for T in poses)
    assert 0.0018 < reach < 0.0025  # it went as far as configured, no farther
    np.testing.assert_allclose(poses[-1][:3, 3], poses[0][:3, 3], atol=3e-4)  # and came back


def test_the_start_search_brings_issue13s_hidden_section_into_view(tmp_path) -> None:
    """Issue 13's lab (a section below the image at the start) with the default config's search: the second
    section comes into view along the probe's normal and the campaign runs from there, accurate and trusted (before
    the search: refused at the start; before issue 13: exit 0 and 3.7 mm off)."""
    data = _data(**{"sim.truth": ISSUE13_TRUTH, "campaign.generate.count": SEARCH_CAMPAIGN_POSES})
    data["campaign"].update(verification={"enabled": False}, validation={"enabled": False})
    assert data["campaign"]["start_search_m"] > 0.0
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    calib = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert calib["trusted"]
    assert_calibration_honest(calib, campaign_truth(tmp_path / "out"), ACCURATE)


def test_a_fault_during_the_start_search_stops_the_campaign_and_the_arm(tmp_path, capsys) -> None:
    """The arm faults while the search moves it: the campaign stops naming the search and the fault, the arm is
    commanded to stop, nothing recorded."""
    data = _start_check_only(_at_crossing(_data(), 0.001))
    data["robot"] = {"driver": "faulty", "wraps": data["robot"], "faults": [{"kind": "exception", "at_s": 0.25}]}
    data["campaign"]["start_search_m"] = 0.006
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    stops: list[float] = []
    from contextlib import contextmanager

    @contextmanager
    def devices(cfg):
        with open_devices(cfg) as dev:
            stop = dev.robot.stop

            def counted() -> None:
                stops.append(dev.clock.now())
                stop()

            dev.robot.stop = counted
            yield dev

    code = main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"], devices=devices)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code != 0
    assert "searching for both wire sections at the start pose: " in err and "injected exception" in err
    assert stops and min(stops) >= 0.25  # stopped when the fault hit the search motion
    assert not (tmp_path / "out" / "start.json").exists()
    assert not (tmp_path / "out" / "samples.jsonl").read_text().strip()


def test_with_no_offset_set_the_check_takes_still_frames_max_delay_after_each_stop() -> None:
    """A late scanner whose offset is not set (no temporal calibration): the check allows ``servo.max_delay_s``
    after each stop (``frames.unknown_delay_s``), so the frames it measures were imaged at rest, and the plane
    offset it measures is as precise as with the offset known."""
    from usrobot.frames import unknown_delay_s

    data = _at_crossing(_data(**{"image_source.render.style": "disk"}), 40e-6)
    delay = unknown_delay_s(False, _cfg(data).servo.max_delay_s)
    assert delay == 0.3 and unknown_delay_s(True, 0.3) == 0.0
    check, ends, logs = _spied_check(data, offset_unset=True)  # the check derives that delay from the devices
    assert check.ok, check.message
    within("plane offset error (um)", abs(check.record["plane_offset_mm"] * 1e3 - 40.0),
           OFFSET_RMS_BOUND * CHECK_NOISE["disk"][0])
    imaged = dict(logs["content"])  # stamp -> the time the frame's content was imaged
    for end in ends:
        assert end.times and all(t >= end.at_rest_s for t in end.times)  # stamps a delay after the stop
        assert all(_content_of(imaged, t) >= end.at_rest_s - delay for t in end.times)  # imaged after the stop
