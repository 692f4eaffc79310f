"""The mapping function: oscillator phases -> foot positions (paper eqs. 6-16, corrected).

Per leg, with phase φ in [-π, π] and body frame x forward, y left, z up:

* stance, φ in [-π, 0) (eqs. 6-8): the foot moves in a straight line from +S_L/2 to -S_L/2
  along the stride direction, at constant speed, on the ground (z = 0);
* swing, φ in [0, π] (eq. 9 corrected, eq. 10): it returns along
  ``x0 = S_L (φ/π - sin(2φ)/(2π)) - S_L/2`` with zero velocity at lift-off and touch-down (the
  printed eq. 9 jumps by S_L at lift-off and ends at 1.5 S_L), and rises on the two-piece cycloid
  ``z0 = S_H (u - sin(2πu)/(2π))`` with u = 1 - |1 - 2φ/π|, apex S_H at φ = π/2, zero slope at
  0, π/2 and π (eq. 10 written as one expression).

The stride line is then rotated about z by the sidewalk direction ψ (eqs. 12-13) and by the
turning angle σ of eq. 14-15: γ = d atan2(h, 2r + d b) for the right legs, ξ = d atan2(h, 2r - d b)
for the left legs, with +σ for the front legs and -σ for the hind legs (left out of the print:
with one sign for all legs the robot crabs instead of turning). Rz(σ) Rz(ψ) = Rz(ψ + σ), so each
leg's stride runs along the unit vector (cos(ψ+σ), sin(ψ+σ), 0). Finally P = P_2 + P_idle (eq. 16).

d = +1 turns counter-clockwise seen from above (positive yaw, centre of the turn on the left):
the stance feet then sweep backwards along the tangent of a circle about (0, +r).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaitlab.core.legs import IS_FRONT, IS_LEFT, NUM_LEGS
from gaitlab.errors import ParameterError

__all__ = ["FootTrajectory", "stride_angles", "base_stride"]

_FRONT_SIGN = np.where(IS_FRONT, 1.0, -1.0)


def _as_column(value: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name}: expected finite values, scalar or shape ({n},)")
    return arr.reshape(n, 1)


def stride_angles(
    direction: object,
    turn_radius: object,
    turn_direction: object,
    *,
    hip_length: float,
    foot_width: float,
    num_robots: int = 1,
) -> np.ndarray:
    """Per-leg stride direction ψ + σ_leg [rad], shape (N, 4) (eqs. 12-15, corrected).

    Args:
        direction: sidewalk direction ψ [rad], scalar or (N,).
        turn_radius: turning radius r [m], scalar or (N,), >= 0.
        turn_direction: d in {-1, 0, 1}, scalar or (N,).
        hip_length: h, distance between the front and hind hips [m].
        foot_width: b, lateral distance between the left and right feet [m].
        num_robots: N.
    """
    n = int(num_robots)
    psi = _as_column(direction, n, "direction")
    r = _as_column(turn_radius, n, "turn_radius")
    d = _as_column(turn_direction, n, "turn_direction")
    if np.any(r < 0):
        raise ParameterError("turn_radius: must be >= 0")
    if not np.all(np.isin(d, (-1.0, 0.0, 1.0))):
        raise ParameterError("turn_direction: must be -1, 0 or 1")
    if not (hip_length > 0 and foot_width > 0):
        raise ParameterError("hip_length and foot_width must be positive")
    gamma = d * np.arctan2(hip_length, 2.0 * r + d * foot_width)  # right legs
    xi = d * np.arctan2(hip_length, 2.0 * r - d * foot_width)  # left legs
    sigma = np.where(IS_LEFT, xi, gamma) * _FRONT_SIGN
    return psi + sigma


def base_stride(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-stride trajectory of eqs. 6-10 for S_L = S_H = 1.

    Returns ``(x0, z0)``, each with the shape of ``phase``: x0 in [-1/2, 1/2] along the stride,
    z0 in [0, 1] up.
    """
    swing = phase >= 0.0
    abs_phase = np.abs(phase)
    x0 = abs_phase / math.pi - 0.5 - swing * (np.sin(2.0 * phase) / (2.0 * math.pi))
    u = 1.0 - np.abs(1.0 - abs_phase * (2.0 / math.pi))
    z0 = swing * (u - np.sin((2.0 * math.pi) * u) / (2.0 * math.pi))
    return x0, z0


@dataclass(frozen=True)
class FootTrajectory:
    """Per-robot mapping-function coefficients; :meth:`feet` evaluates eqs. 6-16.

    Immutable, built with :meth:`from_params` whenever a mapping parameter changes.
    """

    num_robots: int
    stride_vectors: np.ndarray
    """(N, 4, 3): S_L times the unit stride direction of each leg [m]."""
    stride_height: np.ndarray
    """(N, 1): S_H [m]."""
    p_idle: np.ndarray
    """(N, 4, 3): neutral foot positions in the body frame [m] (eq. 16)."""

    @classmethod
    def from_params(
        cls,
        *,
        stride_length: object,
        stride_height: object,
        direction: object,
        turn_radius: object,
        turn_direction: object,
        hip_length: float,
        foot_width: float,
        p_idle: np.ndarray,
        num_robots: int = 1,
    ) -> FootTrajectory:
        """Coefficients for N robots; scalars broadcast. ``p_idle`` is (4, 3) or (N, 4, 3) [m]."""
        n = int(num_robots)
        sl = _as_column(stride_length, n, "stride_length")
        sh = _as_column(stride_height, n, "stride_height")
        if np.any(sl < 0) or np.any(sh < 0):
            raise ParameterError("stride_length and stride_height must be >= 0")
        angles = stride_angles(
            direction,
            turn_radius,
            turn_direction,
            hip_length=hip_length,
            foot_width=foot_width,
            num_robots=n,
        )
        vectors = np.zeros((n, NUM_LEGS, 3))
        vectors[..., 0] = sl * np.cos(angles)
        vectors[..., 1] = sl * np.sin(angles)
        idle = np.broadcast_to(np.asarray(p_idle, dtype=float), (n, NUM_LEGS, 3)).copy()
        if not np.all(np.isfinite(idle)):
            raise ParameterError("p_idle: values must be finite")
        for arr in (vectors, sh, idle):
            arr.setflags(write=False)
        return cls(num_robots=n, stride_vectors=vectors, stride_height=sh, p_idle=idle)

    def feet(self, phase: np.ndarray, amplitude: np.ndarray | float = 1.0) -> np.ndarray:
        """Foot positions [m] in the body frame, shape (N, 4, 3), for phases (N, 4) [rad].

        ``amplitude`` (scalar or (N, 1), in [0, 1]) scales the whole stride, length and
        height: 0 holds every foot at P_idle, so a gait can start from and stop at a standing
        pose without a jump.
        """
        x0, z0 = base_stride(phase)
        if not (isinstance(amplitude, float) and amplitude == 1.0):
            x0 = x0 * amplitude
            z0 = z0 * amplitude
        feet = x0[..., None] * self.stride_vectors + self.p_idle
        feet[..., 2] += self.stride_height * z0
        return feet
