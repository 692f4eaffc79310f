"""Compiled closed-form leg IK (derivation: :class:`~gaitlab.core.kinematics.ClosedFormLegIK`).

The geometry of the four legs comes as one (4, :data:`IK_COLUMNS`) table built once per robot
model; :func:`ik_block` solves the four legs of a block of robots (:mod:`gaitlab.core.block`)
and is what the generator's fused tick (:mod:`gaitlab.core.kernels`) calls; :func:`ik_solve`
solves a batch of targets for :meth:`ClosedFormLegIK.solve` through it, a block at a time.
The formulas follow the numpy derivation; two pairs of angles are combined into one ``atan2``
each (q0 and q1, see the comments), and atan2 and acos are :mod:`gaitlab.core.fastmath`'s,
which changes the results by rounding only.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core import fastmath
from gaitlab.core.block import (
    BLOCK_ROBOTS,
    CPG_AT,
    LEG_FOOT,
    LEG_Q,
    LEG_RESIDUAL,
    LEG_WITHIN,
    leg_block,
)
from gaitlab.core.jit import kernel, register_entry

__all__ = ["IK_COLUMNS", "REACH_TOLERANCE", "ik_block", "ik_solve"]

REACH_TOLERANCE = 1e-6
"""A target counts as reachable when the solved foot lies closer than this to it [m]."""

_LEGS = 4
B = BLOCK_ROBOTS
_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI

# -- the IK geometry: one row per leg -------------------------------------------------------
IK_T0 = 0  # 3 columns: hip (joint 0) origin [m]
IK_T1X = 3
IK_T1Z = 4
IK_D = 5  # lateral offset of the leg plane [m]
IK_D2 = 6
IK_ABS_D = 7
IK_S0 = 8
IK_MINUS_S1 = 9
IK_S1_PSI_A = 10
IK_Q2_BASE = 11
IK_THIGH = 12
IK_SHANK = 13
IK_LEN_SUM2 = 14
IK_LEN_PROD2 = 15
IK_INV_LEN_PROD2 = 16
IK_CENTRE = 17  # 3 columns: centre of each joint range [rad]
IK_LOWER = 20  # 3 columns [rad]
IK_UPPER = 23  # 3 columns [rad]
IK_COLUMNS = 26


@kernel(inline=True)
def _wrapped(angle, centre):  # pragma: no cover - compiled
    """``angle`` plus a multiple of 2 pi, within pi of ``centre``."""
    angle -= centre
    angle -= np.rint(angle * _INV_TWO_PI) * _TWO_PI
    return angle + centre


@kernel(inline=True)
def _leg_geometry(geo, leg):  # pragma: no cover - compiled
    """Row ``leg`` of the geometry as a tuple of IK_COLUMNS numbers, read before a loop over
    robots: read inside it, from an array the loop's stores might overlap, they would be
    loaded again for every robot and the loop would not vectorise."""
    # fmt: off
    return (
        geo[leg, 0], geo[leg, 1], geo[leg, 2], geo[leg, 3], geo[leg, 4], geo[leg, 5],
        geo[leg, 6], geo[leg, 7], geo[leg, 8], geo[leg, 9], geo[leg, 10], geo[leg, 11],
        geo[leg, 12], geo[leg, 13], geo[leg, 14], geo[leg, 15], geo[leg, 16], geo[leg, 17],
        geo[leg, 18], geo[leg, 19], geo[leg, 20], geo[leg, 21], geo[leg, 22], geo[leg, 23],
        geo[leg, 24], geo[leg, 25],
    )
    # fmt: on


@kernel(inline=True)
def _ik_leg(tx, ty, tz, below, g, knee_sign, hip_sign):  # pragma: no cover - compiled
    """One candidate of the closed-form IK (foot below/above the abduction axis) for target
    (tx, ty, tz) of the leg of geometry ``g`` (:func:`_leg_geometry`): (q0, q1, q2) wrapped,
    within the limits (1.0 or 0.0), residual.

    No jumps and no calls (fastmath's atan2 and acos), so that a loop of them vectorises. The
    square roots of quantities that cannot be negative take ``abs`` of them: it changes no
    value, and lets LLVM use the instruction rather than libm's sqrt (a call, which sets errno
    for a negative argument and stops the vectoriser).
    """
    rx = tx - g[IK_T0]
    ry = ty - g[IK_T0 + 1]
    rz = tz - g[IK_T0 + 2]
    ryz2 = ry * ry + rz * rz
    vz = math.sqrt(max(ryz2 - g[IK_D2], 0.0))
    vz = -vz if below else vz
    # q0 = s0 (angle of r_yz - angle of (d, v_z)), as the angle of one complex quotient (one
    # atan2 instead of two; the result is wrapped below).
    d = g[IK_D]
    q0 = fastmath.atan2(rz * d - ry * vz, ry * d + rz * vz) * g[IK_S0]
    wx = rx - g[IK_T1X]
    wz = vz - g[IK_T1Z]
    dist2 = wx * wx + wz * wz
    cos_knee = (dist2 - g[IK_LEN_SUM2]) * g[IK_INV_LEN_PROD2]
    cos_knee = min(max(cos_knee, -1.0), 1.0)
    span = math.sqrt(max(g[IK_LEN_PROD2] * cos_knee + g[IK_LEN_SUM2], 1e-300))
    q2 = fastmath.acos(cos_knee) * knee_sign + g[IK_Q2_BASE]
    cos_gamma = (g[IK_SHANK] * cos_knee + g[IK_THIGH]) / span
    cos_gamma = max(min(cos_gamma, 1.0), -1.0)
    # q1 = s1 (psi_a - psi_w - sigma gamma): psi_w + sigma gamma is the angle of
    # w exp(j sigma gamma), with sigma = hip_sign / (-s1) (one atan2, no acos).
    sigma_sin = hip_sign * g[IK_MINUS_S1] * math.sqrt(abs(1.0 - cos_gamma * cos_gamma))
    angle_w = fastmath.atan2(wz * cos_gamma + wx * sigma_sin, wx * cos_gamma - wz * sigma_sin)
    q1 = angle_w * g[IK_MINUS_S1] + g[IK_S1_PSI_A]
    q0 = _wrapped(q0, g[IK_CENTRE])
    q1 = _wrapped(q1, g[IK_CENTRE + 1])
    q2 = _wrapped(q2, g[IK_CENTRE + 2])
    within = (g[IK_LOWER] <= q0) & (q0 <= g[IK_UPPER])
    within &= (g[IK_LOWER + 1] <= q1) & (q1 <= g[IK_UPPER + 1])
    within &= (g[IK_LOWER + 2] <= q2) & (q2 <= g[IK_UPPER + 2])
    lateral = max(g[IK_ABS_D] - math.sqrt(abs(ryz2)), 0.0)
    sagittal = math.sqrt(abs(dist2)) - span
    residual = math.sqrt(abs(lateral * lateral + sagittal * sagittal))
    return q0, q1, q2, 1.0 if within else 0.0, residual


@kernel(inline=True)
def _store(v, b, q0, q1, q2, within, residual):  # pragma: no cover - compiled
    """One candidate into robot b's rows of the leg block view ``v``."""
    v[LEG_Q * B + b] = q0
    v[(LEG_Q + 1) * B + b] = q1
    v[(LEG_Q + 2) * B + b] = q2
    v[LEG_WITHIN * B + b] = within
    v[LEG_RESIDUAL * B + b] = residual


@kernel()
def ik_block(w, count, geo, signs, candidate):  # pragma: no cover - compiled
    """Closed-form IK of a block's robots (:mod:`gaitlab.core.block`): from each leg's FOOT
    rows into its Q, WITHIN and RESIDUAL rows.

    ``candidate`` 0 applies ``ClosedFormLegIK``'s rule: the foot below the abduction axis,
    else above where only that is within the limits (a second, scalar pass over the robots
    the first left outside; rare on a walking gait); 1 computes the foot-below candidate
    alone, -1 the foot-above one (the knee-branch choice uses them).
    """
    below = candidate >= 0
    for leg in range(geo.shape[0]):  # a run-time count: four copies would compile 4x longer
        v = leg_block(w, leg)
        g = _leg_geometry(geo, leg)
        knee_sign = signs[0, leg]
        hip_sign = signs[1, leg]
        for b in range(count):
            tx = v[LEG_FOOT * B + b]
            ty = v[(LEG_FOOT + 1) * B + b]
            tz = v[(LEG_FOOT + 2) * B + b]
            q0, q1, q2, ok, res = _ik_leg(tx, ty, tz, below, g, knee_sign, hip_sign)
            _store(v, b, q0, q1, q2, ok, res)
        if candidate != 0:
            continue
        for b in range(count):
            if v[LEG_WITHIN * B + b] != 0.0:
                continue
            tx = v[LEG_FOOT * B + b]
            ty = v[(LEG_FOOT + 1) * B + b]
            tz = v[(LEG_FOOT + 2) * B + b]
            q0, q1, q2, ok, res = _ik_leg(tx, ty, tz, False, g, knee_sign, hip_sign)
            if ok != 0.0:
                _store(v, b, q0, q1, q2, ok, res)


def _ik_solve(targets, geo, signs, candidate, q, within, residual):  # pragma: no cover
    """Closed-form IK for targets (N, 4, 3) into q (N, 4, 3), within (N, 4), residual (N, 4),
    a block of robots at a time (``candidate``: see :func:`ik_block`)."""
    w = np.empty(CPG_AT * B)  # the block's rows up to the CPG's
    count = targets.shape[0]
    for first in range(0, count, B):
        robots = min(B, count - first)
        for leg in range(_LEGS):
            v = leg_block(w, leg)
            for b in range(robots):
                for k in range(3):
                    v[(LEG_FOOT + k) * B + b] = targets[first + b, leg, k]
        ik_block(w, robots, geo, signs, candidate)
        for leg in range(_LEGS):
            v = leg_block(w, leg)
            for b in range(robots):
                n = first + b
                for k in range(3):
                    q[n, leg, k] = v[(LEG_Q + k) * B + b]
                within[n, leg] = v[LEG_WITHIN * B + b] != 0.0
                residual[n, leg] = v[LEG_RESIDUAL * B + b]


ik_solve = kernel()(_ik_solve)
"""The closed-form IK kernel for a batch of targets."""


def _ik_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    f2 = t.Array(t.float64, 2, "C", readonly=True)
    return t.void(
        t.Array(t.float64, 3, "C", readonly=True),
        f2,
        f2,
        t.int64,
        t.Array(t.float64, 3, "C"),
        t.Array(t.boolean, 2, "C"),
        t.Array(t.float64, 2, "C"),
    )


register_entry(ik_solve, _ik_signature)
