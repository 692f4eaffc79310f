"""The mapping function: oscillator phases -> foot positions (paper eqs. 6-16, corrected).

Per leg, with phase φ in [-π, π] and body frame x forward, y left, z up:

* stance, φ in [-π, 0) (eqs. 6-8): the foot moves in a straight line from +S_L/2 to -S_L/2
  along the stride direction, at constant speed, on the ground (z = 0);
* swing, φ in [0, π] (eq. 9 corrected, eq. 10): it returns along
  ``x0 = S_L (φ/π - sin(2φ)/(2π)) - S_L/2`` with zero velocity at lift-off and touch-down (the
  printed eq. 9 jumps by S_L at lift-off and ends at 1.5 S_L), and rises on the two-piece cycloid
  ``z0 = S_H (u - sin(2πu)/(2π))`` with u = 1 - |1 - 2φ/π|, apex S_H at φ = π/2, zero slope at
  0, π/2 and π (eq. 10 written as one expression).

Sidewalk and turning set each leg's *stride vector* S_i, the body's displacement over one stance
as seen from that foot: in stance the foot moves from +S_i/2 to -S_i/2 (relative to P_idle),
in swing it returns. Straight (d = 0), every leg uses the body stride of eqs. 12-13,
S_i = S_L (cos ψ, sin ψ, 0), ψ the sidewalk direction.

Turning (d = ±1) replaces the per-leg rotation of eqs. 14-15 by one rigid rotation of the body
about the turning centre, so that every stance foot stays put on the ground:

    u = (cos ψ, sin ψ)                      direction of travel of the body centre (eq. 12)
    c = d r (-sin ψ, cos ψ)                  turning centre, r to the left of u for d = +1
    Δθ = d S_L / max(r, ρ)                   body yaw per stance [rad]
    S_i = Δθ ẑ × (p_i - c)                   stride vector of leg i (replaces eqs. 13-15)

with p_i the (x, y) of leg i's neutral foot P_idle (eq. 16) and ρ the mean distance of the
neutral feet from the body centre (the body frame origin). A foot fixed on the ground then moves
in the body frame at -ω ẑ × (p_i - c), ω = Δθ / T_stance: the velocity the ground point under it
has in a body that turns at ω about c, so |S_i| = |Δθ| |p_i - c| and S_i ⊥ (p_i - c).

What S_L means. For r >= ρ, S_L is the stride of the body centre (its chord per stance on the
circle of radius r about c): the body centre has S_0 = S_L u, as when walking straight, and
travels at the straight-line speed. For r < ρ (down to r = 0, turning on the spot about the body
centre) the yaw per stance is capped at S_L / ρ, so the feet stride about S_L on average (at
r = 0 exactly S_L on average; on a body whose feet lie on a circle, each foot strides S_L) instead
of growing without bound as r -> 0; the body centre then strides S_L r / ρ. At r = 0 there is no
translation, so ψ has no effect.

Relation to the paper (ERRATA, eqs. 14-15). For ψ = 0 and the feet on a rectangle (±h/2, ±b/2),
the direction of S_i is exactly the corrected eq. 14-15 angle, +σ for the front legs and -σ for
the hind legs with σ = γ = d atan2(h, 2r + d b) on the right and σ = ξ = d atan2(h, 2r - d b) on
the left (:func:`stride_angles`); the printed single sign crabs instead of turning. Two things
differ from eqs. 13-15: the stride length is scaled by |p_i - c| / r (the refinement ERRATA
mentions; with one S_L for every leg the outer feet stride too short and the inner ones too
long, and the A1 in PyBullet turned on circles 14 % too wide at r = 0.5 m and 25 % at r = 1 m),
and with sidewalk the centre turns with ψ (``Rz(σ) Rz(ψ)`` of eqs. 13 and 15 turns each leg's
stride to ψ + σ, which is not a rigid motion when ψ ≠ 0; the body centre's motion is the same
in both). Finally P = P_2 + P_idle (eq. 16).

d = +1 turns counter-clockwise seen from above (positive yaw, centre of the turn on the left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaitlab.core import kernels
from gaitlab.core.jit import ensure_compiled
from gaitlab.core.legs import IS_FRONT, IS_LEFT, NUM_LEGS
from gaitlab.errors import ParameterError

__all__ = ["FootTrajectory", "base_stride", "stride_angles", "stride_vectors"]

_FRONT_SIGN = np.where(IS_FRONT, 1.0, -1.0)


def _as_column(value: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name}: expected finite values, scalar or shape ({n},)")
    return arr.reshape(n, 1)


def _check_turn(r: np.ndarray, d: np.ndarray) -> None:
    if np.any(r < 0):
        raise ParameterError("turn_radius: must be >= 0")
    if not np.all(np.isin(d, (-1.0, 0.0, 1.0))):
        raise ParameterError("turn_direction: must be -1, 0 or 1")


def stride_angles(
    direction: object,
    turn_radius: object,
    turn_direction: object,
    *,
    hip_length: float,
    foot_width: float,
    num_robots: int = 1,
) -> np.ndarray:
    """Per-leg stride direction ψ + σ_leg of the paper [rad], shape (N, 4) (eqs. 12-15, corrected).

    The paper's form, with the hind legs negated (ERRATA). The mapping function itself uses
    :func:`stride_vectors`: for ψ = 0 and feet on the h × b rectangle its directions are these
    angles; for ψ ≠ 0 it turns the turning centre with ψ instead of adding ψ to every leg.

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
    _check_turn(r, d)
    if not (hip_length > 0 and foot_width > 0):
        raise ParameterError("hip_length and foot_width must be positive")
    gamma = d * np.arctan2(hip_length, 2.0 * r + d * foot_width)  # right legs
    xi = d * np.arctan2(hip_length, 2.0 * r - d * foot_width)  # left legs
    sigma = np.where(IS_LEFT, xi, gamma) * _FRONT_SIGN
    return psi + sigma


def stride_vectors(
    stride_length: object,
    direction: object,
    turn_radius: object,
    turn_direction: object,
    *,
    feet: np.ndarray,
    num_robots: int = 1,
) -> np.ndarray:
    """Stride vector S_i of every leg [m], shape (N, 4, 3), z = 0 (see the module docstring).

    Straight (d = 0): ``S_i = S_L (cos ψ, sin ψ, 0)`` for every leg (eqs. 12-13), bit for bit.
    Turning (d = ±1): one rigid rotation about ``c = d r (-sin ψ, cos ψ)``,
    ``S_i = Δθ ẑ × (p_i - c)`` with ``Δθ = d S_L / max(r, ρ)``, ρ the mean distance of the feet
    from the body origin: S_L is the body centre's stride for r >= ρ.

    Args:
        stride_length: S_L [m], scalar or (N,), >= 0.
        direction: sidewalk direction ψ [rad], scalar or (N,).
        turn_radius: turning radius r [m], scalar or (N,), >= 0.
        turn_direction: d in {-1, 0, 1}, scalar or (N,).
        feet: neutral foot positions P_idle, (4, 3) or (N, 4, 3) [m], body frame; only x and y
            are used.
        num_robots: N.
    """
    n = int(num_robots)
    sl = _as_column(stride_length, n, "stride_length")
    psi = _as_column(direction, n, "direction")
    r = _as_column(turn_radius, n, "turn_radius")
    d = _as_column(turn_direction, n, "turn_direction")
    _check_turn(r, d)
    if np.any(sl < 0):
        raise ParameterError("stride_length: must be >= 0")
    xy = np.asarray(feet, dtype=float)[..., :2]
    if xy.shape[-2:] != (NUM_LEGS, 2) or not np.all(np.isfinite(xy)):
        raise ParameterError("feet: expected finite foot positions of shape (4, 3) or (N, 4, 3)")
    xy = np.broadcast_to(xy, (n, NUM_LEGS, 2))
    cos_psi, sin_psi = np.cos(psi), np.sin(psi)
    vectors = np.zeros((n, NUM_LEGS, 3))
    vectors[..., 0] = sl * cos_psi
    vectors[..., 1] = sl * sin_psi
    turning = d[:, 0] != 0.0
    if turning.any():
        rho = np.linalg.norm(xy, axis=-1).mean(axis=-1, keepdims=True)  # (N, 1)
        if not np.all(rho[turning] > 0):
            raise ParameterError("feet: turning needs feet away from the body origin")
        dtheta = d * sl / np.maximum(r, rho)  # (N, 1), yaw per stance [rad]
        arm_x = xy[..., 0] + d * r * sin_psi  # p_i - c, c = d r (-sin ψ, cos ψ)
        arm_y = xy[..., 1] - d * r * cos_psi
        # ẑ × (x, y) = (-y, x)
        vectors[turning, :, 0] = (-dtheta * arm_y)[turning]
        vectors[turning, :, 1] = (dtheta * arm_x)[turning]
    return vectors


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
    """(N, 4, 3): stride vector S_i of each leg [m], z = 0 (:func:`stride_vectors`)."""
    stride_height: np.ndarray
    """(N, 1): S_H [m]."""
    p_idle: np.ndarray
    """(N, 4, 3): neutral foot positions in the body frame [m] (eq. 16)."""
    table: np.ndarray
    """(N, 25): the same, packed for the compiled kernels (:mod:`gaitlab.core.kernels`, columns
    ``MAP_*``), read-only."""

    @classmethod
    def from_params(
        cls,
        *,
        stride_length: object,
        stride_height: object,
        direction: object,
        turn_radius: object,
        turn_direction: object,
        p_idle: np.ndarray,
        num_robots: int = 1,
        hip_length: float | None = None,
        foot_width: float | None = None,
    ) -> FootTrajectory:
        """Coefficients for N robots; scalars broadcast. ``p_idle`` is (4, 3) or (N, 4, 3) [m].

        The turning geometry comes from the feet in ``p_idle`` (:func:`stride_vectors`);
        ``hip_length`` and ``foot_width`` (h and b of eq. 14) are accepted for callers written
        for :func:`stride_angles` and only checked to be positive.
        """
        n = int(num_robots)
        sl = _as_column(stride_length, n, "stride_length")
        sh = _as_column(stride_height, n, "stride_height")
        if np.any(sl < 0) or np.any(sh < 0):
            raise ParameterError("stride_length and stride_height must be >= 0")
        for name, value in (("hip_length", hip_length), ("foot_width", foot_width)):
            if value is not None and not value > 0:
                raise ParameterError(f"{name}: must be positive, got {value}")
        idle = np.broadcast_to(np.asarray(p_idle, dtype=float), (n, NUM_LEGS, 3)).copy()
        if not np.all(np.isfinite(idle)):
            raise ParameterError("p_idle: values must be finite")
        vectors = stride_vectors(
            sl[:, 0], direction, turn_radius, turn_direction, feet=idle, num_robots=n
        )
        table = np.empty((n, kernels.MAP_COLUMNS))
        table[:, kernels.MAP_STRIDE : kernels.MAP_STRIDE + 3 * NUM_LEGS] = vectors.reshape(n, -1)
        table[:, kernels.MAP_P_IDLE : kernels.MAP_P_IDLE + 3 * NUM_LEGS] = idle.reshape(n, -1)
        table[:, kernels.MAP_HEIGHT] = sh[:, 0]
        for arr in (vectors, sh, idle, table):
            arr.setflags(write=False)
        ensure_compiled()
        return cls(num_robots=n, stride_vectors=vectors, stride_height=sh, p_idle=idle, table=table)

    def feet(self, phase: np.ndarray, amplitude: np.ndarray | float = 1.0) -> np.ndarray:
        """Foot positions [m] in the body frame, shape (N, 4, 3), for phases (N, 4) [rad].

        ``amplitude`` (scalar or (N, 1), in [0, 1]) scales the whole stride, length and
        height: 0 holds every foot at P_idle, so a gait can start from and stop at a standing
        pose without a jump. For one robot (N = 1) ``phase`` may have any number of rows B
        (a cycle preview): the result then has B rows.
        """
        phase = np.ascontiguousarray(phase, dtype=float)
        rows = len(phase)
        if phase.ndim != 2 or phase.shape[1] != NUM_LEGS:
            raise ParameterError(f"phase: expected shape (N, 4), got {phase.shape}")
        if self.num_robots != 1 and rows != self.num_robots:
            raise ParameterError(f"phase: expected {self.num_robots} rows, got {rows}")
        amp = np.ascontiguousarray(np.broadcast_to(amplitude, (rows, 1))[:, 0], dtype=float)
        feet = np.empty((rows, NUM_LEGS, 3))
        kernels.map_feet(phase, self.table, amp, feet)
        return feet
