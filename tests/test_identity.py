"""The P1/P2 label-swap detector (usrobot/servo/identity.py) on scripted separations and predictions."""

from __future__ import annotations

import numpy as np

from usrobot.servo.identity import SectionIdentity, wire_labels

#: eq. (3) stand-in: P1 moves with (vx, vy), P2 does not, so (L1 - L2) v dt = (vx, vy) dt; px = m here
L_SEP = np.zeros((4, 6))
L_SEP[0, 0] = L_SEP[1, 1] = 1.0
UNIT = np.ones(2)


def _run(
    det: SectionIdentity, seps: np.ndarray, bounce_at: int | None, contradicting: bool = False
) -> tuple[list[bool], list[bool]]:
    """Feed the detector the frames of a separation trajectory ``seps`` (n, 2) (P2 fixed at the origin).

    The extractor follows the detector's last order (as the loop passes it back) except at ``bounce_at``,
    where it mislabels (nearest-previous matching through a crossing). The prediction after each frame is
    the true next change of wire 1 - wire 2 (the estimators, hence L_s, follow the wires, not the labels);
    ``contradicting``: instead, minus the next change in the current labels, which no labelling can satisfy.
    Returns per frame whether the output labels were right and whether the detector swapped.
    """
    ext_flipped = False
    right, swapped = [], []
    for k, sep in enumerate(seps):
        if k == bounce_at:
            ext_flipped = not ext_flipped
        raw = np.array([sep, [0.0, 0.0]]) if not ext_flipped else np.array([[0.0, 0.0], sep])
        out = det.order(raw)
        did = not np.array_equal(out, raw)
        if did:
            ext_flipped = not ext_flipped  # the extractor follows the corrected order from now on
        right.append(not ext_flipped)
        swapped.append(did)
        if k + 1 < len(seps):
            labels = 1.0 if not ext_flipped else -1.0
            step = (seps[k + 1] - sep) * (-labels if contradicting else 1.0)
            det.predict(L_SEP, np.r_[step, 0.0, 0.0, 0.0, 0.0], 1.0, UNIT)
    return right, swapped


def test_a_bounce_at_a_crossing_is_undone_within_a_few_frames() -> None:
    """The plane passes through the crossing; the tracker calls it a bounce; the model's prediction (the
    separation keeps its course) disagrees with the measured reversal and the labels are swapped back."""
    seps = np.array([[-10.0 + k, 0.5 * (-10.0 + k)] for k in range(25)])  # through zero at frame 10
    det = SectionIdentity()
    right, swapped = _run(det, seps, bounce_at=11)
    assert sum(swapped) == 1
    assert all(right[:11])
    assert not right[11]
    first_right_again = next(k for k in range(11, 25) if right[k])
    # the evidence of the agreeing frames before decays (0.9 per frame) before the disagreement wins
    assert first_right_again <= 11 + 8
    assert all(right[first_right_again:])


def test_agreeing_predictions_never_swap() -> None:
    seps = np.array([[3.0 + 0.7 * k, -2.0 + 0.3 * k] for k in range(60)])
    det = SectionIdentity()
    right, swapped = _run(det, seps, bounce_at=None)
    assert all(right) and not any(swapped)


def test_dwell_bounds_the_swap_rate_when_the_model_contradicts_both_labellings() -> None:
    """A model wrong in sign (as a rough calibration's L_s can be under rotation) makes every labelling look
    swapped. Without a dwell the labels (and the command) flipped every other frame; with it, at most one
    swap per ``min_dwell_frames``."""
    seps = np.array([[2.0 + 0.8 * k, 1.0 + 0.4 * k] for k in range(60)])
    fast = SectionIdentity(min_dwell_frames=0)
    _, swapped_fast = _run(fast, seps, bounce_at=None, contradicting=True)
    slow = SectionIdentity(min_dwell_frames=5)
    _, swapped_slow = _run(slow, seps, bounce_at=None, contradicting=True)
    assert sum(swapped_fast) >= 25
    idx = np.flatnonzero(swapped_slow)
    assert len(idx) >= 2  # the detector still acts, only not faster than the dwell
    assert np.min(np.diff(idx)) >= 5
    assert sum(swapped_slow) <= 60 // 5 + 1


def test_reset_forgets_history_and_dwell() -> None:
    seps = np.array([[2.0 + 0.8 * k, 1.0 + 0.4 * k] for k in range(8)])
    det = SectionIdentity(min_dwell_frames=5)
    _run(det, seps, bounce_at=None, contradicting=True)
    det.reset()
    assert det._prev_sep is None and det._pred is None
    # right after a reset the first frame only sets the reference: no swap on it
    out = det.order(np.array([[5.0, 5.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(out, [[5.0, 5.0], [0.0, 0.0]])


def test_wire_lines_decide_decisive_frames_only() -> None:
    """P1 is the section next to where wire 1's estimated line cuts the plane, when the lines say so clearly."""
    q = (np.array([0.0, 0.0]), np.array([0.004, 0.0]))  # where the lines cut the plane (m)
    apart = np.array([[0.0002, 0.0001], [0.0041, -0.0002]])
    assert wire_labels(apart, q) is False
    assert wire_labels(apart[::-1], q) is True
    # the lines place neither labelling within a quarter of the separation: they say nothing
    off = np.array([[0.0, 0.003], [0.004, 0.003]])
    assert wire_labels(off[::-1], q) is None
    # near the crossing both labellings fit as well: nothing is decided
    near = (np.array([0.0, 0.0]), np.array([0.0001, 0.0]))
    assert wire_labels(np.array([[0.00015, 0.0], [0.0, 0.0]]), near) is None
    assert wire_labels(apart[::-1], (None, q[1])) is None


def _feed(det: SectionIdentity, seps: np.ndarray, true: np.ndarray, fused: bool) -> None:
    """Frames of separations ``seps`` (P2 at the origin), each predicted by the true change of ``true``."""
    for k, sep in enumerate(seps):
        det.order(np.array([sep, [0.0, 0.0]]), fused=fused)
        if k + 1 < len(seps):
            det.predict(L_SEP, np.r_[true[k + 1] - true[k], 0.0, 0.0, 0.0, 0.0], 1.0, UNIT)


def test_fused_jitter_is_no_evidence_of_a_swap() -> None:
    """Fused B-mode sections: the fitted separation jitters ~1 px per frame while it moves ~0.03 px. Taken as
    evidence, that jitter swapped the labels at random (worlds poses that never converged); as fused frames it
    must stand out of the noise first, and does not."""
    rng = np.random.default_rng(3)
    true = np.array([[1.5 - 0.02 * k, 0.8 - 0.01 * k] for k in range(200)])
    seps = true + rng.normal(0.0, 1.0, true.shape)
    fused = SectionIdentity(min_dwell_frames=4)
    _feed(fused, seps, true, fused=True)
    apart = SectionIdentity(min_dwell_frames=4)
    _feed(apart, seps, true, fused=False)
    assert fused.swaps == 0
    assert apart.swaps >= 5  # what the same jitter did when it counted as a separated frame's


def test_a_clear_swap_in_fused_frames_is_still_undone() -> None:
    """A crossing taken for a bounce while fused, at a motion well above the fit's noise (0.3 px std here): the
    disagreement grows out of the noise and the labels are swapped back within a few frames."""
    rng = np.random.default_rng(4)
    seps = np.array([[-10.0 + 0.8 * k, 0.5 * (-10.0 + 0.8 * k)] for k in range(30)])
    det = SectionIdentity(min_dwell_frames=4)
    flipped, right = False, []
    for k, sep in enumerate(seps):
        if k == 14:
            flipped = True  # through zero at frame 12.5: the extractor calls it a bounce
        meas = sep + rng.normal(0.0, 0.3, 2)
        raw = np.array([meas, [0.0, 0.0]]) if not flipped else np.array([[0.0, 0.0], meas])
        out = det.order(raw, fused=True)
        if not np.array_equal(out, raw):
            flipped = not flipped
        right.append(not flipped)
        if k + 1 < len(seps):
            det.predict(L_SEP, np.r_[seps[k + 1] - sep, 0.0, 0.0, 0.0, 0.0], 1.0, UNIT)
    assert not right[14]
    assert all(right[14 + 8 :])


def test_the_lines_verdict_stands_and_restarts_the_evidence() -> None:
    """Where the learnt lines decide, their labels stand (whatever the motion evidence says) and the evidence
    starts again from that frame."""
    det = SectionIdentity()
    a = np.array([[4.0, 1.0], [0.0, 0.0]])
    assert np.array_equal(det.order(a, lines=True), a[::-1]) and det.swaps == 1
    assert np.array_equal(det.order(a, lines=False), a) and det.swaps == 1
    assert det._corr == det._energy == det._spread == 0.0
