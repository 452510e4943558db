"""Adaptive ultrasound visual servo (paper sec. III): interaction matrix, wire estimator, control law."""

from usrobot.servo.control import (
    AdaptiveGain,
    ConstantGain,
    Gain,
    ServoLaw,
    ServoOutput,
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
    "Gain",
    "LineEstimator",
    "ServoLaw",
    "ServoOutput",
    "WireParallelToImageError",
    "choose_rank",
    "interaction_matrix",
    "points_to_base",
    "probe_twist_to_ee",
    "pseudo_inverse",
    "saturate",
    "secondary_task_gradient",
    "task_function",
    "velocity",
]
