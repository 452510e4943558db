"""Control laws of the adaptive ultrasound visual servo, as strategies chosen once from the config.

Redundancy task (eqs. (5)-(7)), velocity (eq. (8)), gains, saturation and the probe-to-end-effector twist (eq.
(9)); the strategies: paper, translation-only phase, decoupled.

Twists are ``(vx, vy, vz, wx, wy, wz)`` (m/s, rad/s). The probe twist is the probe's body twist (velocity of
the probe frame w.r.t. the base, expressed in the probe frame, at its origin): the convention of eq. (3).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from usrobot.geometry import twist_transform
from usrobot.servo.interaction import interaction_matrix, pseudo_inverse

if TYPE_CHECKING:
    from usrobot.config import ServoConfig

#: A gain schedule: lambda as a function of the task norm ``||e||``.
Gain = Callable[[float], float]


def secondary_task_gradient(thetau: np.ndarray) -> np.ndarray:
    """Eq. (7): ``g = (0, 0, 0, theta-u)`` (6,), gradient of ``h = |theta-u|^2 / 2`` (eq. 6).

    ``thetau`` (rad) is the theta-u of ``desired_R_current = base_R_desired^T @ base_R_probe``, so that
    ``w = -lambda * thetau`` (probe frame) reduces it.
    """
    g = np.zeros(6)
    g[3:] = thetau
    return g


def task_function(L_pinv: np.ndarray, L: np.ndarray, e1: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Eq. (5): ``e = L+ e1 + (I6 - L+ L) g`` (6,), computed without forming the 6x6 projector."""
    return L_pinv @ e1 + g - L_pinv @ (L @ g)


def velocity(e: np.ndarray, lam: float) -> np.ndarray:
    """Eq. (8) for a static target (``dg/dt = 0``, eq. 7): probe twist ``v = -lambda e``."""
    return -lam * e


class ConstantGain:
    """Constant lambda, whatever the task norm."""

    def __init__(self, value: float) -> None:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"gain must be a finite number > 0, got {value!r}")
        self.value = float(value)

    def __call__(self, norm: float) -> float:
        return self.value

    def __repr__(self) -> str:
        return f"ConstantGain({self.value:g})"


class AdaptiveGain:
    """ViSP's ``vpAdaptiveGain``: ``lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf``, ``x = ||e||``.

    High gain ``l0`` near zero error, ``linf`` far from it; ``dlambda/dx(0) = -slope_at_zero``.
    (ViSP evaluates it at the infinity norm of its task; here the caller chooses the norm.)
    """

    def __init__(self, gain_at_zero: float, gain_at_infinity: float, slope_at_zero: float) -> None:
        vals = (gain_at_zero, gain_at_infinity, slope_at_zero)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"adaptive gain parameters must be finite, got {vals!r}")
        if not (0 < gain_at_infinity < gain_at_zero):
            raise ValueError(
                f"need 0 < gain_at_infinity < gain_at_zero, got {gain_at_infinity!r}, {gain_at_zero!r}"
                " (use ConstantGain for a constant lambda)"
            )
        if not slope_at_zero > 0:
            raise ValueError(f"slope_at_zero must be > 0, got {slope_at_zero!r}")
        self.gain_at_zero = float(gain_at_zero)
        self.gain_at_infinity = float(gain_at_infinity)
        self.slope_at_zero = float(slope_at_zero)
        self._a = self.gain_at_zero - self.gain_at_infinity
        self._b = self.slope_at_zero / self._a

    def __call__(self, norm: float) -> float:
        return self._a * math.exp(-self._b * norm) + self.gain_at_infinity

    def __repr__(self) -> str:
        return f"AdaptiveGain({self.gain_at_zero:g}, {self.gain_at_infinity:g}, {self.slope_at_zero:g})"


def saturate(
    twist: np.ndarray, max_linear_m_s: float, max_angular_rad_s: float, keep_direction: bool = False
) -> np.ndarray:
    """Copy of ``twist`` scaled down to linear norm <= ``max_linear_m_s``, angular norm <= ``max_angular_rad_s``.

    Each part on its own (each keeps its direction), or with ``keep_direction`` one
    factor for all six components (as ViSP's ``vpRobot::saturateVelocities``), so the twist keeps its
    direction and a rotation slows down together with the translation that compensates its image motion.
    """
    if not (max_linear_m_s > 0 and max_angular_rad_s > 0):
        raise ValueError(f"saturation limits must be > 0, got {max_linear_m_s!r}, {max_angular_rad_s!r}")
    out = np.array(twist, dtype=float)
    k = 1.0
    for sl, lim in ((slice(0, 3), max_linear_m_s), (slice(3, 6), max_angular_rad_s)):
        part = out[sl]
        n = math.sqrt(float(part @ part))
        if n > lim:
            if keep_direction:
                k = min(k, lim / n)
            else:
                part *= lim / n
    if k < 1.0:
        out *= k
    return out


def probe_twist_to_ee(twist_probe: np.ndarray, ee_T_probe: np.ndarray) -> np.ndarray:
    """Eq. (9): the probe body twist as the end-effector body twist (ee frame, at the ee origin)."""
    return twist_transform(ee_T_probe) @ np.asarray(twist_probe, dtype=float)


@dataclass(frozen=True, slots=True)
class ServoOutput:
    """Result of one ``ServoLaw.step``."""

    twist_probe: np.ndarray  #: eq. (8), probe body twist, before saturation
    twist_ee: np.ndarray  #: eq. (9), end-effector body twist (ee frame), saturated: the command to send
    saturated: bool  #: whether the saturation changed ``twist_ee``
    rank: int  #: rank used for ``L+``
    task_norm: float  #: ``||e||`` of eq. (5), the gain's input
    gain: float  #: lambda used
    e1: np.ndarray  #: visual error ``s - s*`` (4,), m


class ServoLaw:
    """The paper's law, one iteration: eq. (3) -> L+ (rank 3/4) -> eqs. (5)-(8) -> eq. (9) -> saturation.

    ``ee_T_probe``: the current spatial calibration (settable); limits (m/s, rad/s) apply to the ee twist.
    Subclasses (``TranslationLaw``, ``DecoupledLaw``) replace the velocity of eqs. (5)-(8): a law is chosen
    once, from the config (``make_schedule``), never per call.
    """

    #: saturate the ee twist with one factor for all six components (else each part on its own)
    keep_direction: bool = False

    def __init__(
        self,
        gain: Gain,
        ee_T_probe: np.ndarray,
        max_linear_m_s: float,
        max_angular_rad_s: float,
        secondary_gain: float | None = None,
    ) -> None:
        if not (max_linear_m_s > 0 and max_angular_rad_s > 0):
            raise ValueError(f"saturation limits must be > 0, got {max_linear_m_s!r}, {max_angular_rad_s!r}")
        if secondary_gain is not None and not secondary_gain > 0:
            raise ValueError(f"secondary_gain must be > 0, got {secondary_gain!r}")
        self.gain = gain
        #: None: one lambda for the whole task, as eq. (8); else the secondary task's own (constant) gain,
        #: and the gain schedule then sees the visual part ``L+ e1`` only
        self.secondary_gain = secondary_gain
        self.max_linear_m_s = float(max_linear_m_s)
        self.max_angular_rad_s = float(max_angular_rad_s)
        self.ee_T_probe = ee_T_probe

    @property
    def ee_T_probe(self) -> np.ndarray:
        """Spatial transform used by eq. (9) (a copy)."""
        return self._ee_T_probe.copy()

    @ee_T_probe.setter
    def ee_T_probe(self, value: np.ndarray) -> None:
        self._ee_T_probe = np.array(value, dtype=float)
        self._W = twist_transform(self._ee_T_probe)

    def step(
        self, points_m: np.ndarray, desired_m: np.ndarray, u_probe: np.ndarray, thetau: np.ndarray, rank: int
    ) -> ServoOutput:
        """Control for one frame.

        ``points_m``, ``desired_m``: (2, 2) measured and desired ``(x, y)`` of P1, P2 in the probe frame (m);
        ``u_probe``: (2, 3) estimated wire directions in the probe frame; ``thetau``: (3,) rad, theta-u of
        ``desired_R_current`` (see ``secondary_task_gradient``); ``rank``: 3 or 4 (``choose_rank``).
        """
        p = np.asarray(points_m, dtype=float)
        e1 = p.reshape(4) - np.asarray(desired_m, dtype=float).reshape(4)
        L = interaction_matrix(p[0], p[1], u_probe[0], u_probe[1])
        v, norm, lam = self._velocity(L, e1, thetau, rank)
        v_ee_raw = self._W @ v
        v_ee = saturate(v_ee_raw, self.max_linear_m_s, self.max_angular_rad_s, keep_direction=self.keep_direction)
        return ServoOutput(
            twist_probe=v,
            twist_ee=v_ee,
            saturated=not np.array_equal(v_ee, v_ee_raw),
            rank=rank,
            task_norm=norm,
            gain=lam,
            e1=e1,
        )

    def _velocity(
        self, L: np.ndarray, e1: np.ndarray, thetau: np.ndarray, rank: int
    ) -> tuple[np.ndarray, float, float]:
        """Eqs. (5)-(8): probe twist, ``||e||`` and lambda.

        With a secondary gain, the gain schedule sees the visual part only."""
        if self.secondary_gain is None:
            e = task_function(pseudo_inverse(L, rank), L, e1, secondary_task_gradient(thetau))
            norm = math.sqrt(float(e @ e))
            lam = float(self.gain(norm))
            return velocity(e, lam), norm, lam
        Lp = pseudo_inverse(L, rank)
        primary = Lp @ e1
        g = secondary_task_gradient(thetau)
        secondary = g - Lp @ (L @ g)
        e = primary + secondary
        norm = math.sqrt(float(e @ e))
        lam = float(self.gain(math.sqrt(float(primary @ primary))))
        return -lam * primary - self.secondary_gain * secondary, norm, lam


class TranslationLaw(ServoLaw):
    """The visual task on the three translations alone (least squares of the 4x3 block of L), no rotation.

    Far from the target translations can join the sections on it (3 constraints), while rotating with an uncertain
    L_s there only couples the tasks and tilts the probe."""

    def _velocity(
        self, L: np.ndarray, e1: np.ndarray, thetau: np.ndarray, rank: int
    ) -> tuple[np.ndarray, float, float]:
        e = np.zeros(6)
        e[:3] = np.linalg.pinv(L[:, :3]) @ e1
        norm = math.sqrt(float(e @ e))
        lam = float(self.gain(norm))
        return velocity(e, lam), norm, lam


class DecoupledLaw(ServoLaw):
    """Rotation from the secondary task alone; translations regulate e1 and cancel the rotation's image motion.

    ``v_t = -L_t+ (lambda e1 + L_w w)``, ``w = -lambda_s thetau``: the image motion the rotation is predicted to
    cause.

    The twist is saturated with one factor: scaled part by part, the translation that cancels the rotation's
    image motion would be cut while the rotation went on (the sections then drifted apart by up to 90 px in
    campaign poses).
    """

    keep_direction = True

    def __init__(
        self, gain: Gain, ee_T_probe: np.ndarray, max_linear_m_s: float, max_angular_rad_s: float,
        secondary_gain: float | None = None,
    ) -> None:  # fmt: skip
        if secondary_gain is None:
            raise ValueError("the decoupled law needs a secondary gain (the orientation task's own)")
        super().__init__(gain, ee_T_probe, max_linear_m_s, max_angular_rad_s, secondary_gain)

    def _velocity(
        self, L: np.ndarray, e1: np.ndarray, thetau: np.ndarray, rank: int
    ) -> tuple[np.ndarray, float, float]:
        Lt_pinv = np.linalg.pinv(L[:, :3])
        w = -self.secondary_gain * np.asarray(thetau, dtype=float)
        primary = Lt_pinv @ e1
        norm = math.sqrt(float(primary @ primary))
        lam = float(self.gain(norm))
        v = np.zeros(6)
        v[:3] = -lam * primary - Lt_pinv @ (L[:, 3:] @ w)
        v[3:] = w
        return v, norm, lam


#: The translation-only phase starts at this many gates of visual error (and ends below one gate).
FAR_GATES = 3.0


class LawSchedule:
    """Which law runs on a frame: here always the same one (``make_schedule`` picks the schedule once)."""

    translation_only = False

    def __init__(self, law: ServoLaw) -> None:
        self.law = law

    def select(self, err_px: float) -> ServoLaw:
        """The law for a frame with visual error ``err_px`` (max over P1, P2)."""
        return self.law

    def laws(self) -> list[ServoLaw]:
        """Every law the schedule may select."""
        return [self.law]

    def cap_gain(self, cap: float) -> float:
        """Cap the visual gain of every law at ``cap`` from now on (the delay's bound as it is measured); ``cap``."""
        for law in self.laws():
            gain = law.gain.gain if isinstance(law.gain, BoundedGain) else law.gain
            if not isinstance(law.gain, BoundedGain) or law.gain.cap != cap:
                law.gain = BoundedGain(gain, cap) if peak_gain(gain) > cap else gain
        return cap


class GatedSchedule(LawSchedule):
    """The translation-only phase, with hysteresis; it starts in the translation phase.

    ``TranslationLaw`` from ``FAR_GATES`` gates of visual error on, the full law again once below one gate."""

    def __init__(self, law: ServoLaw, translation: TranslationLaw, gate_px: float) -> None:
        super().__init__(law)
        self.translation = translation
        self.gate_px = gate_px
        self.translation_only = True

    def laws(self) -> list[ServoLaw]:
        return [self.law, self.translation]

    def select(self, err_px: float) -> ServoLaw:
        if err_px > FAR_GATES * self.gate_px:
            self.translation_only = True
        elif err_px < self.gate_px:
            self.translation_only = False
        return self.translation if self.translation_only else self.law


class BoundedGain:
    """A gain schedule capped at ``cap``: ``min(gain(norm), cap)`` (the delay's stability bound, servo/delay.py)."""

    def __init__(self, gain: Gain, cap: float) -> None:
        if not cap > 0:
            raise ValueError(f"gain cap must be > 0, got {cap!r}")
        self.gain = gain
        self.cap = float(cap)

    def __call__(self, norm: float) -> float:
        return min(float(self.gain(norm)), self.cap)

    def __repr__(self) -> str:
        return f"BoundedGain({self.gain!r}, {self.cap:g})"


def peak_gain(gain: ConstantGain | AdaptiveGain) -> float:
    """The largest lambda a gain schedule gives (at zero error for the adaptive one)."""
    return gain.gain_at_zero if isinstance(gain, AdaptiveGain) else gain.value


def make_gain(cfg: ServoConfig, cap: float = math.inf) -> Gain:
    """Constant lambda or adaptive gain from the config, capped at ``cap`` where it would exceed it."""
    g = cfg.gain
    gain = AdaptiveGain(g.gain_at_zero, g.gain_at_infinity, g.slope_at_zero) if g.kind == "adaptive" else (
        ConstantGain(g.lambda_)
    )
    return BoundedGain(gain, cap) if peak_gain(gain) > cap else gain


def make_schedule(
    cfg: ServoConfig, ee_T_probe: np.ndarray, max_linear_m_s: float, max_angular_rad_s: float,
    max_gain: float = math.inf,
) -> LawSchedule:  # fmt: skip
    """The laws of ``servo:``: ``law`` (paper / decoupled), behind the translation-only phase when gated.

    Gated: ``secondary_task_gate_px`` > 0. ``max_gain``: the visual task's lambda is capped there (the delay's
    stability bound); the orientation task's gain, fed by the pose the robot reads now, is not."""
    args = (make_gain(cfg, max_gain), ee_T_probe, max_linear_m_s, max_angular_rad_s, cfg.gain.secondary)
    law = DecoupledLaw(*args) if cfg.law == "decoupled" else ServoLaw(*args)
    if cfg.secondary_task_gate_px > 0:
        return GatedSchedule(law, TranslationLaw(*args), cfg.secondary_task_gate_px)
    return LawSchedule(law)
