"""Adaptive ultrasound visual servo (paper sec. III): interaction matrix, wire estimator, control laws.

The task (one servo run, in steps) is ``usrobot.servo.task``; ``usrobot servo`` is ``usrobot.servo.run``.
"""

from usrobot.servo.control import (
    AdaptiveGain,
    ConstantGain,
    DecoupledLaw,
    Gain,
    GatedSchedule,
    LawSchedule,
    ServoLaw,
    ServoOutput,
    TranslationLaw,
    make_schedule,
    probe_twist_to_ee,
    saturate,
    secondary_task_gradient,
    task_function,
    velocity,
)
from usrobot.servo.estimator import LineEstimator, points_to_base
from usrobot.servo.interaction import (
    MIN_UZ,
    WireParallelToImageError,
    choose_rank,
    interaction_matrix,
    pseudo_inverse,
)

__all__ = [
    "MIN_UZ",
    "AdaptiveGain",
    "ConstantGain",
    "DecoupledLaw",
    "Gain",
    "GatedSchedule",
    "LawSchedule",
    "LineEstimator",
    "ServoLaw",
    "ServoOutput",
    "TranslationLaw",
    "WireParallelToImageError",
    "choose_rank",
    "interaction_matrix",
    "make_schedule",
    "points_to_base",
    "probe_twist_to_ee",
    "pseudo_inverse",
    "saturate",
    "secondary_task_gradient",
    "task_function",
    "velocity",
]
