"""Optional feedback beyond the paper: body posture and heading from the measured attitude.

The paper's gait (CPG -> mapping function -> IK) is open loop. Hobby quadrupeds add two small,
bounded corrections from their IMU; gaitlab offers both, each off while its gains are 0 (the
defaults), so the open loop stays reproducible bit for bit.

**Posture** (``posture_gain`` k_a, ``posture_rate_gain`` k_r, ``posture_max_angle`` c_max). Per
axis (roll, pitch), from the measured tilt θ and the body rate θ̇ (gyro)::

    c = clip(k_a shrink(θ, DEADBAND) + k_r θ̇, -c_max, c_max)      levelling angle [rad]
    z_i' = [Ry(c_pitch) Rx(c_roll) p_i]_z                          foot height, body frame

so every foot (x_i, y_i, z_i) takes the height it would have if the body were turned back by c
about its origin, and keeps its x and y. k_a = 1 levels a static tilt fully (as in OpenCat's
``adjust()`` and the Mini Pupper controller, which uses 0.8); the rate term damps rocking.

*Why heights and not the full rotation* (the Mini Pupper rotates the foot targets by R^T): a
rotation also moves every foot sideways or fore-aft by ~h sin c (h the body height), so planted
feet push the body horizontally and swing feet land on the wrong side of a fall. Measured on the
A1 in PyBullet (issue 10): the bound fell in all 3 runs with the rotation (rate gain 0.05 or
0.1) and in none of 3 with heights only (rate gain 0.05, friction 0.7, 0.8, 0.9); the pace fell
in all 12 runs with the rotation applied to the stance legs. Heights alone level a static tilt
just as well.

**Heading** (``heading_gain`` k_ψ, ``heading_max_rate`` ω_max), as spot_mini_mini's yaw P term::

    ψ_ref += a ω_cmd dt                  commanded heading; ω_cmd = the gait's yaw rate
    e = wrap(ψ - ψ_ref), |e| <= HEADING_MAX_ERROR   (ψ_ref is dragged along: no wind-up)
    δω = clip(-k_ψ e, -ω_max, ω_max)     yaw rate added to the gait [rad/s]

with a the stride amplitude (the runner's ramp). ψ_ref starts at the measured heading and
follows it while k_ψ = 0, so switching the feedback on holds the heading the robot has. δω is
executed like a turn about the body origin: each leg's stride vector S_i gains
``δω T_stance ẑ × p_i`` (p_i its neutral foot), the stride a stance foot needs when the body
yaws at δω (the same rigid-body form as :func:`gaitlab.core.trajectory.stride_vectors`).

No jumps: every gain change is ramped linearly over :data:`GAIN_RAMP_TIME`, and both outputs
are rate limited (:data:`MAX_LEVELLING_RATE`, :data:`MAX_YAW_CORRECTION_ACCEL`). The measured
tilt and rates pass a first-order low-pass of :data:`FILTER_TIME_CONSTANT`.

Angles: roll, pitch, yaw as :func:`gaitlab.backends.base.quat_to_rpy` (R = Rz(yaw) Ry(pitch)
Rx(roll), world from body); rates are the body-frame angular velocity about x and y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaitlab.core.legs import NUM_LEGS
from gaitlab.core.params import GaitParams
from gaitlab.core.trajectory import base_stride
from gaitlab.errors import ParameterError

__all__ = [
    "FILTER_TIME_CONSTANT",
    "GAIN_RAMP_TIME",
    "HEADING_MAX_ERROR",
    "MAX_LEVELLING_RATE",
    "MAX_YAW_CORRECTION_ACCEL",
    "POSTURE_DEADBAND",
    "Attitude",
    "BalanceFeedback",
    "FeedbackOutput",
    "FootCorrection",
    "commanded_yaw_rate",
]

GAIN_RAMP_TIME = 0.5
"""A gain change (switching a feedback on or off included) takes effect linearly over this [s]."""
MAX_LEVELLING_RATE = 10.0
"""The levelling angle changes by at most this [rad/s] (at most 6 mm of foot height per 300 Hz
tick at the A1's hips), so a sensor glitch moves no foot by more. Switching on or off is
smooth anyway (:data:`GAIN_RAMP_TIME`). Not lower: a limit of 4 rad/s clips the bound's 4 Hz
rocking correction; the A1's bound then stayed up in 2 of 6 runs (posture gain 0.3, 0.5, 0.7,
friction 0.7 and 0.9) against 5 of 6 at 20 rad/s."""
MAX_YAW_CORRECTION_ACCEL = 2.0
"""The heading correction δω changes by at most this [rad/s²]."""
POSTURE_DEADBAND = math.radians(1.0)
"""Tilt below this [rad] is not corrected (the tilt term only): a mounting offset or a slight
slope of the IMU does not make the legs fight each other (OpenCat uses 2-3 deg)."""
FILTER_TIME_CONSTANT = 0.005
"""Time constant of the low-pass on the measured tilt and rates [s] (cut-off ~32 Hz): removes
impact spikes, adds under 10 deg of lag at the bound's 4 Hz."""
HEADING_MAX_ERROR = math.radians(30.0)
"""Largest heading error the feedback remembers [rad]: a robot held back longer is not swung
round afterwards."""


@dataclass(frozen=True)
class Attitude:
    """Measured body attitude of one robot."""

    roll: float
    """[rad]"""
    pitch: float
    """[rad]"""
    yaw: float
    """Heading [rad]."""
    roll_rate: float
    """Body-frame angular velocity about x [rad/s]."""
    pitch_rate: float
    """Body-frame angular velocity about y [rad/s]."""

    @classmethod
    def from_measurement(cls, rpy: np.ndarray, angular_velocity_in_world: np.ndarray) -> Attitude:
        """From roll, pitch, yaw (3,) [rad] and the base angular velocity in the world frame
        (3,) [rad/s], as :class:`~gaitlab.backends.base.RobotState` reports them."""
        roll, pitch, yaw = (float(v) for v in rpy)
        wx, wy, wz = (float(v) for v in angular_velocity_in_world)
        # Body rates = R^T ω_world, R = Rz(yaw) Ry(pitch) Rx(roll): undo yaw, then pitch, then roll.
        cy, sy = math.cos(yaw), math.sin(yaw)
        hx, hy = cy * wx + sy * wy, -sy * wx + cy * wy  # heading frame
        cp, sp = math.cos(pitch), math.sin(pitch)
        px, pz = cp * hx - sp * wz, sp * hx + cp * wz  # pitch undone (y unchanged: hy)
        cr, sr = math.cos(roll), math.sin(roll)
        return cls(roll, pitch, yaw, px, cr * hy + sr * pz)


@dataclass(frozen=True)
class FeedbackOutput:
    """What the feedback decided in one tick (one robot); published in the runner's snapshot."""

    levelling: tuple[float, float]
    """Levelling angle (roll, pitch) c [rad] the foot heights are set for."""
    yaw_rate: float
    """Yaw rate δω added to the gait [rad/s]."""
    heading_reference: float
    """The commanded heading ψ_ref [rad]."""
    heading_error: float
    """Measured minus commanded heading, wrapped [rad]."""
    gains: tuple[float, float, float]
    """The gains in force (k_a, k_r, k_ψ) while they ramp [-, s, 1/s]."""
    suspended: str | None = None
    """Why the feedback is fading out although its gains are set (no orientation measured)."""


@dataclass(frozen=True)
class FootCorrection:
    """One tick's feedback as foot-target changes for N robots (see the module docstring).

    Built with :meth:`build`; :meth:`apply` is what the gait generator calls on the mapping
    function's output before the IK.
    """

    level: np.ndarray
    """(N, 3): z row of Ry(c_pitch) Rx(c_roll): a foot's corrected height is ``level · p``."""
    stride_delta: np.ndarray
    """(N, 4, 3): added to each leg's stride vector [m] (the heading correction), z = 0."""
    levels: bool
    """Any levelling angle is non-zero (else the heights are left alone)."""
    turns: bool
    """Any heading correction is non-zero (else the strides are left alone)."""

    @classmethod
    def build(
        cls,
        levelling: np.ndarray,
        yaw_rate: np.ndarray,
        *,
        p_idle: np.ndarray,
        stance_time: np.ndarray,
    ) -> FootCorrection:
        """From levelling angles (N, 2) (roll, pitch) [rad], yaw rates (N,) [rad/s], the
        neutral feet (N, 4, 3) [m] and the stance durations π/ω_sw (N,) [s].

        Raises:
            ParameterError: wrong shapes or non-finite values.
        """
        angles = np.asarray(levelling, dtype=float)
        rate = np.asarray(yaw_rate, dtype=float)
        n = len(angles)
        feet = np.asarray(p_idle, dtype=float)
        stance = np.asarray(stance_time, dtype=float)
        if (
            angles.shape != (n, 2)
            or rate.shape != (n,)
            or feet.shape != (n, NUM_LEGS, 3)
            or stance.shape != (n,)
        ):
            raise ParameterError(
                "foot correction: expected levelling (N, 2), yaw_rate (N,), p_idle (N, 4, 3) "
                "and stance_time (N,)"
            )
        roll, pitch = angles[:, 0], angles[:, 1]
        cos_pitch = np.cos(pitch)
        level = np.empty((n, 3))
        level[:, 0] = -np.sin(pitch)
        level[:, 1] = cos_pitch * np.sin(roll)
        level[:, 2] = cos_pitch * np.cos(roll)
        sweep = (rate * stance)[:, None]  # body yaw per stance [rad]
        delta = np.zeros((n, NUM_LEGS, 3))
        delta[..., 0] = -sweep * feet[..., 1]  # ẑ × (x, y) = (-y, x)
        delta[..., 1] = sweep * feet[..., 0]
        if not (np.isfinite(level).all() and np.isfinite(delta).all()):
            raise ParameterError("foot correction: values must be finite")
        level.setflags(write=False)
        delta.setflags(write=False)
        return cls(level, delta, bool(np.any(angles != 0.0)), bool(np.any(rate != 0.0)))

    @property
    def num_robots(self) -> int:
        return len(self.level)

    def apply(
        self, feet: np.ndarray, phase: np.ndarray, amplitude: np.ndarray | float = 1.0
    ) -> np.ndarray:
        """Corrected foot targets (N, 4, 3) [m] for the mapping function's ``feet`` (N, 4, 3) at
        ``phase`` (N, 4) [rad] and stride ``amplitude`` (scalar or (N, 1))."""
        out = feet
        if self.turns:
            x0, _ = base_stride(phase)  # the stride coordinate the mapping function used
            out = out + (x0 * amplitude)[..., None] * self.stride_delta
        if self.levels:
            out = out.copy() if out is feet else out
            out[..., 2] = np.einsum("nlk,nk->nl", out, self.level)
        return out


def commanded_yaw_rate(stride_vectors: np.ndarray, p_idle: np.ndarray, stance_time: float) -> float:
    """The yaw rate [rad/s] a gait's stride vectors ask for (one robot).

    The least-squares rigid-body fit of ``S_i = T (v + ω ẑ × p_i)`` over the four legs
    (stride vectors (4, 3) [m], neutral feet (4, 3) [m], stance time T [s]): exact for the
    rigid turn of :func:`~gaitlab.core.trajectory.stride_vectors` (ω = d S_L / (max(r, ρ) T)),
    0 for equal strides (walking straight or sideways).
    """
    s = np.asarray(stride_vectors, dtype=float)[:, :2]
    p = np.asarray(p_idle, dtype=float)[:, :2]
    if np.all(s == s[0]):
        return 0.0  # one stride for every leg: no rotation, exactly
    arm = p - p.mean(axis=0)
    tangent = np.stack([-arm[:, 1], arm[:, 0]], axis=-1)  # ẑ × arm
    return float(np.sum(tangent * s) / (stance_time * np.sum(arm * arm)))


def _shrink(value: float, band: float) -> float:
    """Soft dead band: 0 inside ±band, continuous outside."""
    if value > band:
        return value - band
    if value < -band:
        return value + band
    return 0.0


def _clip(value: float, bound: float) -> float:
    return bound if value > bound else -bound if value < -bound else value


class BalanceFeedback:
    """Posture and heading feedback for one robot: its filters, heading reference and ramps.

    Call :meth:`update` once per control tick with the newest measurement; it returns the
    levelling angles and the yaw-rate correction (see the module docstring). Pure: time comes
    from the caller's ``dt``; nothing here knows of backends.

    Args:
        dt: control period [s].
    """

    def __init__(self, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ParameterError(f"dt: must be positive, got {dt}")
        self.dt = float(dt)
        self._alpha = self.dt / (FILTER_TIME_CONSTANT + self.dt)
        self.reset()

    def reset(self) -> None:
        """Forget everything: gains back to 0 (they ramp up again), heading reference unset."""
        # Plain floats: one robot, a handful of numbers; numpy would cost more than the math.
        self._gains = (0.0, 0.0, 0.0)  # in force (k_a, k_r, k_ψ)
        self._ramp_from = (0.0, 0.0, 0.0)
        self._ramp_to = (0.0, 0.0, 0.0)
        self._ramp = 1.0  # progress of the gain ramp, 0..1
        self._filtered: tuple[float, float, float, float] | None = None  # θr, θp, θ̇r, θ̇p
        self._levelling = (0.0, 0.0)
        self._yaw_rate = 0.0
        self._reference: float | None = None

    @property
    def active(self) -> bool:
        """Some gain is in force or some output is still non-zero: keep calling :meth:`update`.
        False once a feedback switched off has faded out completely."""
        return (
            any(self._gains) or any(self._ramp_to) or any(self._levelling) or bool(self._yaw_rate)
        )

    def update(
        self,
        params: GaitParams,
        attitude: Attitude,
        *,
        commanded_yaw_rate: float = 0.0,
        amplitude: float = 1.0,
        suspended: str | None = None,
    ) -> FeedbackOutput:
        """One tick: the corrections for the measured ``attitude`` under ``params``' gains.

        Args:
            params: the gains and bounds in force (``posture_*``, ``heading_*``).
            attitude: the newest measurement.
            commanded_yaw_rate: the gait's own yaw rate ω_cmd [rad/s] (:func:`commanded_yaw_rate`).
            amplitude: stride amplitude in force, 0..1 (scales ω_cmd).
            suspended: a reason to fade out as if every gain were 0 (no orientation measured);
                reported in the output.
        """
        if suspended is None:
            target = (params.posture_gain, params.posture_rate_gain, params.heading_gain)
        else:
            target = (0.0, 0.0, 0.0)
        self._ramp_gains(target)
        k_tilt, k_rate, k_heading = self._gains

        measured = (attitude.roll, attitude.pitch, attitude.roll_rate, attitude.pitch_rate)
        if self._filtered is None:
            self._filtered = measured
        else:
            a = self._alpha
            f = self._filtered
            self._filtered = (
                f[0] + a * (measured[0] - f[0]),
                f[1] + a * (measured[1] - f[1]),
                f[2] + a * (measured[2] - f[2]),
                f[3] + a * (measured[3] - f[3]),
            )
        roll, pitch, roll_rate, pitch_rate = self._filtered

        bound = params.posture_max_angle
        step = MAX_LEVELLING_RATE * self.dt
        want_roll = _clip(k_tilt * _shrink(roll, POSTURE_DEADBAND) + k_rate * roll_rate, bound)
        want_pitch = _clip(k_tilt * _shrink(pitch, POSTURE_DEADBAND) + k_rate * pitch_rate, bound)
        c_roll, c_pitch = self._levelling
        self._levelling = (
            c_roll + _clip(want_roll - c_roll, step),
            c_pitch + _clip(want_pitch - c_pitch, step),
        )

        yaw = attitude.yaw
        reference = yaw if self._reference is None or k_heading == 0.0 else self._reference
        error = math.remainder(yaw - reference, 2.0 * math.pi)
        if abs(error) > HEADING_MAX_ERROR:
            error = math.copysign(HEADING_MAX_ERROR, error)
        reference = math.remainder(yaw - error, 2.0 * math.pi)
        # The reference for the next measurement, one tick on.
        self._reference = reference + amplitude * commanded_yaw_rate * self.dt
        wanted_rate = _clip(-k_heading * error, params.heading_max_rate)
        accel = MAX_YAW_CORRECTION_ACCEL * self.dt
        self._yaw_rate += _clip(wanted_rate - self._yaw_rate, accel)

        return FeedbackOutput(
            levelling=self._levelling,
            yaw_rate=self._yaw_rate,
            heading_reference=reference,
            heading_error=error,
            gains=self._gains,
            suspended=suspended,
        )

    def _ramp_gains(self, target: tuple[float, float, float]) -> None:
        if target != self._ramp_to:
            self._ramp_from, self._ramp_to, self._ramp = self._gains, target, 0.0
        if self._ramp < 1.0:
            self._ramp = min(1.0, self._ramp + self.dt / GAIN_RAMP_TIME)
            f, t, s = self._ramp_from, self._ramp_to, self._ramp
            self._gains = (
                f[0] + (t[0] - f[0]) * s,
                f[1] + (t[1] - f[1]) * s,
                f[2] + (t[2] - f[2]) * s,
            )
