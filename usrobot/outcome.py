"""How a servo task, a campaign or a command ended: the outcomes, their exit codes, exception -> outcome.

Every error class usrobot raises on purpose carries its outcome (``outcome`` class attribute) and the prefix of its
one-line message (``prefix``); ``reason_of`` reads them, so the servo loop and the campaign map a stop cause the same
way. The exit codes live here, beside the outcomes, so that the command line and the tools that run campaigns without it
(the benchmarks) read the same table without importing ``usrobot.cli``.

This module imports nothing of usrobot: ``usrobot.interfaces`` (the drivers' errors) uses it."""

from __future__ import annotations

from enum import Enum


class Outcome(str, Enum):
    """Why a task, a campaign or a command ended (the value is what the journals and summaries record)."""

    CONVERGED = "converged"  #: servo task reached the target (and held it)
    COMPLETED = "completed"  #: campaign finished: calibration solved, verified, reported
    NOT_CONVERGED = "not_converged"
    TIMEOUT = "timeout"  #: servo task not converged within ``servo.timeout_s``
    SAMPLE_REJECTED = "sample_rejected"  #: a converged pose failed the crossing check: not a sample
    CAMPAIGN_FAILED = "campaign_failed"  #: too many failed poses, or no calibration from the samples
    FEATURES_LOST = "features_lost"  #: wire sections not found for more than ``servo.max_lost_frames`` frames
    IMAGE_SOURCE = "image_source"  #: no frame, or the image source died
    ROBOT_FAULT = "robot_fault"
    SWITCH_RELEASED = "switch_released"
    SAFETY = "safety"  #: the safety guard's envelope was left
    JOURNAL = "journal"  #: a journal could not be written (disk)
    EXCEPTION = "exception"  #: anything unexpected
    INTERRUPTED = "interrupted"  #: SIGINT / SIGTERM

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @property
    def recoverable(self) -> bool:
        """A servo outcome after which a campaign may go on with its next pose; anything else ends it."""
        return self in RECOVERABLE

    @property
    def succeeded(self) -> bool:
        return self in (Outcome.CONVERGED, Outcome.COMPLETED)


#: Servo outcomes after which a campaign may go on with the next pose.
RECOVERABLE = frozenset({Outcome.TIMEOUT, Outcome.FEATURES_LOST, Outcome.NOT_CONVERGED, Outcome.SAMPLE_REJECTED})

#: How a task or a campaign ended -> process exit code (``usrobot --help``, README "Safety").
EXIT_CODES: dict[Outcome, int] = {
    Outcome.CONVERGED: 0,
    Outcome.COMPLETED: 0,
    Outcome.NOT_CONVERGED: 1,
    Outcome.TIMEOUT: 1,
    Outcome.SAMPLE_REJECTED: 1,
    Outcome.CAMPAIGN_FAILED: 1,
    Outcome.FEATURES_LOST: 4,
    Outcome.IMAGE_SOURCE: 4,
    Outcome.ROBOT_FAULT: 3,
    Outcome.SWITCH_RELEASED: 3,
    Outcome.SAFETY: 5,
    Outcome.JOURNAL: 6,
    Outcome.EXCEPTION: 7,
    Outcome.INTERRUPTED: 130,
}
#: Exit code of a usage or config error (nothing opened); not an outcome of a task.
EXIT_USAGE = 2


def reason_of(exc: BaseException) -> tuple[Outcome, str]:
    """The outcome and one-line message of an exception that ended a task or a campaign.

    Errors with an ``outcome`` class attribute give it, their message prefixed with their ``prefix``; Ctrl-C
    (``KeyboardInterrupt``) is "interrupted by SIGINT"; anything else is ``EXCEPTION`` with its type name.
    """
    if isinstance(exc, KeyboardInterrupt):
        return Outcome.INTERRUPTED, "interrupted by SIGINT"
    outcome = getattr(exc, "outcome", None)
    if isinstance(outcome, Outcome):
        return outcome, f"{getattr(exc, 'prefix', '')}{exc}"
    return Outcome.EXCEPTION, f"{type(exc).__name__}: {exc}"
