"""The knee branch of a leg: which way its knee bends, and how a solver picks one per leg.

See "Knee branch" in :mod:`gaitlab.core.kinematics`.
"""

from __future__ import annotations

import numpy as np

from gaitlab.core.leg_chains import LegChains, default_stance, joint_positions
from gaitlab.core.legs import IS_FRONT, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = [
    "KNEE_BACKWARD",
    "KNEE_FORWARD",
    "choose_knee_bends",
    "knee_bend",
    "knee_straight_angles",
]

KNEE_BACKWARD = -1
"""Knee bend: the knee lies behind the line from the hip pitch joint to the foot (A1, Aliengo)."""

KNEE_FORWARD = 1
"""Knee bend: the knee lies in front of the hip-pitch-to-foot line."""


def knee_bend(chains: LegChains, q: np.ndarray) -> np.ndarray:
    """Which way each knee is bent, measured from the joint positions.

    The sign of ``line_x rel_z - line_z rel_x`` in the body's sagittal (x, z) plane, with ``line``
    the vector from the hip pitch joint (joint 1) to the foot and ``rel`` the one from the hip
    pitch joint to the knee (joint 2).

    Args:
        chains: leg geometry.
        q: joint angles, shape (..., 4, 3) [rad].

    Returns:
        Shape (..., 4): :data:`KNEE_BACKWARD` (-1, knee behind the line), :data:`KNEE_FORWARD`
        (+1) or 0 (straight or folded leg).
    """
    points = joint_positions(chains, q)
    hip, knee, foot = points[..., 1, :], points[..., 2, :], points[..., 3, :]
    line, rel = foot - hip, knee - hip
    return np.sign(line[..., 0] * rel[..., 2] - line[..., 2] * rel[..., 0]).astype(int)


def knee_straight_angles(chains: LegChains) -> tuple[np.ndarray, np.ndarray]:
    """The knee angle of the straight leg, and whether the knee changes the leg's length.

    The distance from the hip pitch joint to the foot depends on the knee angle only:
    ``|t2 + O2 R(a2, q2) f|^2 = |t2|^2 + |f|^2 + 2 g.R(a2, q2) f`` with ``g = O2^T t2``. By
    Rodrigues ``g.R f = g.f + sin(q2) P + (1 - cos(q2)) Q`` with ``P = g.(a2 x f)`` and
    ``Q = g.(a2 x (a2 x f))``, so the length is largest (the straight leg) at
    ``q2* = atan2(P, -Q)`` and smallest (folded) at ``q2* + pi``. The two knee branches are the
    half-turns on either side: ``wrap(q2 - q2*)`` in (0, pi) or in (-pi, 0).

    Returns:
        ``(angle, effective)``: shape (4,) [rad] and (4,) bool; False where the knee does not
        change the hip-to-foot distance (its axis along the thigh or the shank).
    """
    t2 = chains.joint_origins[:, 2, :3, 3]
    o2 = chains.joint_origins[:, 2, :3, :3]
    g = np.einsum("lji,lj->li", o2, t2)  # O2^T t2
    a = chains.joint_axes[:, 2]
    f = chains.foot_offset
    a_x_f = np.cross(a, f)
    p = np.einsum("li,li->l", g, a_x_f)
    q = np.einsum("li,li->l", g, np.cross(a, a_x_f))
    scale = np.linalg.norm(t2, axis=-1) * np.linalg.norm(f, axis=-1)
    effective = np.hypot(p, q) > 1e-9 * np.maximum(scale, 1e-300)
    return np.arctan2(p, -q), effective


def choose_knee_bends(feasible: np.ndarray) -> np.ndarray:
    """The knee bend of each leg, from which bends can stand within the joint limits.

    Rule: the two legs at each end of the body (a mirrored pair) bend alike; the backward knee
    wins when both legs can stand with it, else the forward knee when both can; a pair that has
    no bend in common lets each leg take its own (backward first); a leg that can stand with
    neither bends backward (and its failures are then reported by every solve).

    Args:
        feasible: shape (4, 2) bool, per leg ``[backward works, forward works]``.

    Returns:
        Shape (4,): :data:`KNEE_BACKWARD` or :data:`KNEE_FORWARD` per leg.
    """
    feasible = np.asarray(feasible, dtype=bool)
    if feasible.shape != (NUM_LEGS, 2):
        raise KinematicsError(f"feasible must have shape (4, 2), got {feasible.shape}")
    bends = np.full(NUM_LEGS, KNEE_BACKWARD)
    for front in (True, False):
        pair = np.flatnonzero(IS_FRONT if front else ~IS_FRONT)
        common = feasible[pair].all(axis=0)
        if common[0]:
            bends[pair] = KNEE_BACKWARD
        elif common[1]:
            bends[pair] = KNEE_FORWARD
        else:
            for leg in pair:
                own = feasible[leg, 1] and not feasible[leg, 0]
                bends[leg] = KNEE_FORWARD if own else KNEE_BACKWARD
    return bends


def _check_stance(stance: np.ndarray | None, chains: LegChains) -> np.ndarray:
    """Standing poses as (K, 4, 3) [m]: the caller's (4, 3) or (K, 4, 3), or the default."""
    if stance is None:
        return default_stance(chains)[None]
    array = np.asarray(stance, dtype=float)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (NUM_LEGS, 3) or len(array) == 0:
        raise KinematicsError(f"stance must have shape (4, 3) or (K, 4, 3), got {array.shape}")
    if not np.isfinite(array).all():
        raise KinematicsError("stance contains NaN or infinite values")
    return array


def _first_feasible(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per leg, the first standing pose where some bend works, and what works there.

    Args:
        ok: shape (K, 4, 2) bool, per stance, leg and bend (backward, forward).

    Returns:
        ``(first, feasible)``: stance index per leg (4,) (0 where none works) and (4, 2).
    """
    any_ok = ok.any(axis=-1)  # (K, 4)
    first = np.where(any_ok.any(axis=0), np.argmax(any_ok, axis=0), 0)
    return first, ok[first, np.arange(NUM_LEGS)]
