"""Compiled closed-form leg IK (derivation: :class:`~gaitlab.core.kinematics.ClosedFormLegIK`).

The geometry of the four legs comes as one (4, :data:`IK_COLUMNS`) table built once per robot
model; :func:`ik_robot` solves one robot's four legs and is what the generator's fused tick
(:mod:`gaitlab.core.kernels`) inlines; :func:`ik_solve` solves a batch of targets for
:meth:`ClosedFormLegIK.solve`. The formulas follow the numpy derivation; two pairs of angles are
combined into one ``atan2`` each (q0 and q1, see the comments), which changes the results by
rounding only.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core.jit import kernel, register_entry

__all__ = ["IK_COLUMNS", "REACH_TOLERANCE", "ik_robot", "ik_solve"]

REACH_TOLERANCE = 1e-6
"""A target counts as reachable when the solved foot lies closer than this to it [m]."""

_LEGS = 4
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
def _ik_leg(tx, ty, tz, below, geo, leg, knee_sign, hip_sign, q, n):  # pragma: no cover
    """One candidate of the closed-form IK (foot below/above the abduction axis) for target
    (tx, ty, tz) of ``leg``; q[n, leg] gets the wrapped angles. Returns (within, residual)."""
    rx = tx - geo[leg, IK_T0]
    ry = ty - geo[leg, IK_T0 + 1]
    rz = tz - geo[leg, IK_T0 + 2]
    ryz2 = ry * ry + rz * rz
    vz = math.sqrt(max(ryz2 - geo[leg, IK_D2], 0.0))
    if below:
        vz = -vz
    # q0 = s0 (angle of r_yz - angle of (d, v_z)), as the angle of one complex quotient (one
    # atan2 instead of two; the result is wrapped below).
    d = geo[leg, IK_D]
    q0 = math.atan2(rz * d - ry * vz, ry * d + rz * vz) * geo[leg, IK_S0]
    wx = rx - geo[leg, IK_T1X]
    wz = vz - geo[leg, IK_T1Z]
    dist2 = wx * wx + wz * wz
    cos_knee = (dist2 - geo[leg, IK_LEN_SUM2]) * geo[leg, IK_INV_LEN_PROD2]
    cos_knee = min(max(cos_knee, -1.0), 1.0)
    span = math.sqrt(max(geo[leg, IK_LEN_PROD2] * cos_knee + geo[leg, IK_LEN_SUM2], 1e-300))
    q2 = math.acos(cos_knee) * knee_sign + geo[leg, IK_Q2_BASE]
    cos_gamma = (geo[leg, IK_SHANK] * cos_knee + geo[leg, IK_THIGH]) / span
    cos_gamma = max(min(cos_gamma, 1.0), -1.0)
    # q1 = s1 (psi_a - psi_w - sigma gamma): psi_w + sigma gamma is the angle of
    # w exp(j sigma gamma), with sigma = hip_sign / (-s1) (one atan2, no acos).
    sigma_sin = hip_sign * geo[leg, IK_MINUS_S1] * math.sqrt(1.0 - cos_gamma * cos_gamma)
    angle_w = math.atan2(wz * cos_gamma + wx * sigma_sin, wx * cos_gamma - wz * sigma_sin)
    q1 = angle_w * geo[leg, IK_MINUS_S1] + geo[leg, IK_S1_PSI_A]
    within = True
    for k in range(3):
        angle = q0 if k == 0 else (q1 if k == 1 else q2)
        centre = geo[leg, IK_CENTRE + k]
        angle -= centre
        angle -= np.rint(angle * _INV_TWO_PI) * _TWO_PI
        angle += centre
        q[n, leg, k] = angle
        within = within and geo[leg, IK_LOWER + k] <= angle <= geo[leg, IK_UPPER + k]
    lateral = max(geo[leg, IK_ABS_D] - math.sqrt(ryz2), 0.0)
    sagittal = math.sqrt(dist2) - span
    return within, math.sqrt(lateral * lateral + sagittal * sagittal)


@kernel(inline=True)
def ik_robot(targets, offset, n, geo, signs, q, within, residual, m, scratch):  # pragma: no cover
    """Closed-form IK of robot n into row m of q, within, residual: the foot below the
    abduction axis, else above where only that is within the limits (``ClosedFormLegIK``'s
    rule). The target of robot n's leg is targets[n, leg, offset:offset + 3] (targets (N, 4, 3)
    with offset 0, or a tick's output block); ``scratch`` (1, 4, 3) holds the second candidate.
    """
    for leg in range(_LEGS):
        tx = targets[n, leg, offset]
        ty = targets[n, leg, offset + 1]
        tz = targets[n, leg, offset + 2]
        knee_sign = signs[0, leg]
        hip_sign = signs[1, leg]
        ok, res = _ik_leg(tx, ty, tz, True, geo, leg, knee_sign, hip_sign, q, m)
        if not ok:
            ok_c, res_c = _ik_leg(tx, ty, tz, False, geo, leg, knee_sign, hip_sign, scratch, 0)
            if ok_c:
                ok = True
                res = res_c
                for k in range(3):
                    q[m, leg, k] = scratch[0, leg, k]
        within[m, leg] = ok
        residual[m, leg] = res


def _ik_solve(targets, geo, signs, candidate, q, within, residual):  # pragma: no cover
    """Closed-form IK for targets (B, 4, 3) into q (B, 4, 3), within (B, 4), residual (B, 4).

    ``candidate`` 0 applies the solver's rule (foot below, else above); 1 computes the
    foot-below candidate alone, -1 the foot-above one (the knee-branch choice uses them).
    """
    scratch = np.empty((1, _LEGS, 3))
    for n in range(targets.shape[0]):
        if candidate == 0:
            ik_robot(targets, 0, n, geo, signs, q, within, residual, n, scratch)
            continue
        for leg in range(_LEGS):
            ok, res = _ik_leg(
                targets[n, leg, 0],
                targets[n, leg, 1],
                targets[n, leg, 2],
                candidate > 0,
                geo,
                leg,
                signs[0, leg],
                signs[1, leg],
                q,
                n,
            )
            within[n, leg] = ok
            residual[n, leg] = res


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
