"""Signals and crashes during ``usrobot run``: SIGINT / SIGTERM stop the robot and close the journal cleanly
(exit 130); after kill -9 ``usrobot resume`` completes with every pose sampled exactly once, a torn last line
being reported and not used; a full disk (ENOSPC on the journal) stops the robot and says so (exit 6)."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import faults as fm
import numpy as np
import pytest
import yaml

import usrobot.campaign.runner as campaign
import usrobot.journal as journal
from usrobot.cli import main
from usrobot.interfaces import Interrupted

pytestmark = pytest.mark.slow  # end to end: left out of the quick loop (pytest -m 'not slow')

N_POSES = len(fm.CAMPAIGN_POSES)


def _lines(path: Path) -> list[dict[str, Any]]:
    """Every line of a journal as JSON; fails on a torn or invalid line."""
    raw = path.read_bytes()
    assert raw == b"" or raw.endswith(b"\n"), "last line torn"
    return [json.loads(line) for line in raw.splitlines()]


def _ignore_sigint() -> None:
    """What a shell without job control does to a job it starts in the background (``usrobot run ... &`` from a
    script, CI): SIGINT ignored, inherited through exec."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start(tmp_path: Path, d: dict[str, Any], sigint_ignored: bool = False) -> tuple[subprocess.Popen, Path]:
    cfg = tmp_path / "campaign.yaml"
    cfg.write_text(yaml.safe_dump(d, sort_keys=False))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "usrobot.cli", "run", str(cfg), "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_sigint if sigint_ignored else None,
    )
    return proc, out


def _wait_for_samples(proc: subprocess.Popen, out: Path, n: int, timeout_s: float = 120.0) -> None:
    """Until samples.jsonl holds ``n`` complete lines (the run must still be going)."""
    deadline = time.monotonic() + timeout_s
    p = out / "samples.jsonl"
    while time.monotonic() < deadline:
        if p.exists() and p.read_bytes().count(b"\n") >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"the campaign ended (exit {proc.returncode}) before {n} samples: {proc.stderr.read()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail(f"no {n} samples within {timeout_s} s")


def _long_campaign() -> dict[str, Any]:
    """The short campaign twice over: time enough to signal it in the middle."""
    d = fm.base_config()
    d["campaign"]["poses"] = d["campaign"]["poses"] * 2
    d["campaign"]["max_failures"] = 100
    return d


@pytest.mark.parametrize(("sig", "sigint_ignored"), [(signal.SIGINT, False), (signal.SIGTERM, False),
                                                     (signal.SIGINT, True)],
                         ids=["SIGINT", "SIGTERM", "SIGINT-started-ignored"])  # fmt: skip
def test_signal_stops_the_robot_and_closes_the_journal(tmp_path, sig, sigint_ignored) -> None:
    """Ctrl-C, SIGTERM, and SIGINT too where the run was started with it ignored (a background job of a
    script: the live page's stop button and ``kill -INT`` must still stop the robot)."""
    proc, out = _start(tmp_path, _long_campaign(), sigint_ignored)
    _wait_for_samples(proc, out, 1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    name = signal.Signals(sig).name
    assert "Traceback" not in err
    assert f"interrupted by {name}; robot stopped (samples kept: " in err, err
    recs = _lines(out / "samples.jsonl")  # every line whole: the journal was closed cleanly
    _lines(out / "failures.jsonl")
    assert len(recs) >= 1 and f"samples kept: {len(recs)} in" in err
    assert [r["pose_index"] for r in recs] == list(range(len(recs)))
    assert not (out / "calibration.json").exists()


def test_interrupt_between_two_poses(tmp_path, monkeypatch) -> None:
    """A signal outside a servo task (here: as the second pose starts) ends the run the same way."""
    real = campaign.Progress.show

    def show(self: Any, text: str) -> None:
        if text.startswith("pose 2/"):
            raise Interrupted("SIGTERM")
        real(self, text)

    monkeypatch.setattr(campaign.Progress, "show", show)
    row = fm.run_campaign(None, tmp_path / "out")
    assert row.exit_code == 130
    assert "campaign stopped: interrupted: interrupted by SIGTERM; robot stopped (samples kept: 1 in" in row.message
    robot = row.extra["run"].robot
    assert not np.any(robot.command_log[-1][1])
    assert row.samples_kept == 1 and row.samples_intact


def test_kill_9_then_resume_completes_every_pose_once(tmp_path, capsys, keep_sigterm) -> None:
    proc, out = _start(tmp_path, fm.base_config())
    _wait_for_samples(proc, out, 2)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    before = _lines(out / "samples.jsonl")  # what was fsync'ed is whole
    assert 2 <= len(before) < N_POSES
    # a sample cut short by the crash: the next pose's record, half written, no newline
    nxt = dict(before[-1], pose_index=before[-1]["pose_index"] + 1)
    partial = json.dumps(nxt, separators=(",", ":"))[:150]
    with open(out / "samples.jsonl", "a") as fh:
        fh.write(partial)
    code = main(["resume", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"resume: samples.jsonl: torn last line ({len(partial)} bytes) from an interrupted write, not used" in err
    assert f"resume: {len(before)} samples and 0 failed poses already recorded" in err
    after = _lines(out / "samples.jsonl")
    assert sorted(r["pose_index"] for r in after) == list(range(N_POSES))  # each pose exactly once
    assert after[: len(before)] == before  # the recorded samples untouched
    assert (out / "samples.jsonl.torn").read_text() == partial + "\n"  # set aside, not used
    assert json.loads((out / "calibration.json").read_text())["n_samples"] == N_POSES


class _FullDisk:
    """``os`` for ``usrobot.journal`` whose ``write`` fails with ENOSPC from call ``fail_at`` on; with
    ``partial``, that call first writes half of its bytes (a record cut short on disk)."""

    def __init__(self, fail_at: int, partial: bool) -> None:
        self.calls = 0
        self.fail_at, self.partial = fail_at, partial

    def __getattr__(self, name: str) -> Any:
        return getattr(os, name)

    def write(self, fd: int, data: Any) -> int:
        self.calls += 1
        if self.calls >= self.fail_at:
            if self.partial and self.calls == self.fail_at:
                return os.write(fd, bytes(data[: len(data) // 2]))
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return os.write(fd, data)


@pytest.mark.parametrize("partial", [False, True], ids=["no-space", "half-written"])
def test_full_disk_stops_the_robot_and_says_so(tmp_path, monkeypatch, partial) -> None:
    monkeypatch.setattr(journal, "os", _FullDisk(fail_at=2, partial=partial))
    row = fm.run_campaign(None, tmp_path / "out")
    assert row.exit_code == 6, row.message
    path = tmp_path / "out" / "samples.jsonl"
    assert f"campaign stopped: journal: cannot write {path}: No space left on device; robot stopped" in row.message
    robot = row.extra["run"].robot
    assert not np.any(robot.command_log[-1][1])
    # the stop came right when the write failed: after the second pose converged, its crossing check moved the
    # probe back onto the crossing (ending on a zero twist), the sample's write failed, and the arm was stopped
    # there and then: no time passed and nothing moved after the motion's end
    log = list(robot.command_log)
    t_fail = max(t for t, tw, _ in log if np.any(tw))
    t_end = min(t for t, _, _ in log if t > t_fail)
    jitter = fm.base_config()["image_source"]["scanner_latency_jitter_s"]  # a frame's arrival: its tick +- this
    assert t_end - t_fail <= 0.04 + 2 * jitter + 1e-9  # the crossing check's last twist, its zero one a frame later
    assert all(0 <= t - t_end <= robot.control_period_s for t in robot.stop_times[-2:])
    # the first sample is there, whole; the failed one left nothing behind (half a line is cut off again)
    assert row.samples_kept == 1 and row.samples_intact
    assert _lines(path)[0]["pose_index"] == 0
