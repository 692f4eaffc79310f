"""Closed-form leg IK for the standard layout (abduction about x, hip and knee about y)."""

from __future__ import annotations

import numpy as np

from gaitlab.core import ik_kernels as kernels
from gaitlab.core.ik_kernels import REACH_TOLERANCE
from gaitlab.core.jit import ensure_compiled
from gaitlab.core.knee_branch import (
    KNEE_BACKWARD,
    KNEE_FORWARD,
    _check_stance,
    _first_feasible,
    choose_knee_bends,
)
from gaitlab.core.leg_chains import LegChains, _frozen
from gaitlab.core.leg_ik import IKResult, LegIKSolver, _check_targets
from gaitlab.core.legs import LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = ["ClosedFormLegIK"]


class ClosedFormLegIK(LegIKSolver):
    """Analytic IK for the standard layout (abduction about x, then hip and knee about y).

    Derivation, per leg, with ``t_k`` the origin translations, ``f`` the foot offset and
    ``s_k = +-1`` the axis signs. Rotations about y keep the y coordinate, so in the frame after
    the abduction joint the foot lies in the plane ``y = d = t1_y + t2_y + f_y`` (the leg plane's
    lateral offset). With ``r = target - t0``, the abduction rotation maps ``(d, v_z)`` onto
    ``(r_y, r_z)``: ``v_z = -+sqrt(r_y^2 + r_z^2 - d^2)`` and
    ``q0 = s0 (atan2(r_z, r_y) - atan2(v_z, d))``. In the sagittal (x, z) plane the thigh
    ``a = (t2_x, t2_z)`` and the shank ``b = (f_x, f_z)`` must reach
    ``w = (r_x - t1_x, v_z - t1_z)`` from the hip pitch joint. With ``psi(.) = atan2(z, x)``
    and ``Ry(theta)`` turning ``psi`` into ``psi - theta``, the law of cosines gives
    ``cos(alpha) = (|w|^2 - |a|^2 - |b|^2) / (2 |a| |b|)``, the knee
    ``s2 q2 = psi_b - psi_a + sigma alpha`` and the hip
    ``s1 q1 = psi_a - psi_w - sigma gamma`` where ``gamma`` is the angle between the thigh and
    the hip-foot line, ``cos(gamma) = (|a| + |b| cos(alpha)) / |u|``, ``|u|^2 = |a|^2 + |b|^2
    + 2 |a| |b| cos(alpha)``.

    Branch rule. ``sigma = -1`` puts the knee behind the hip-foot line (the knee points
    backward), ``sigma = +1`` in front; ``v_z < 0`` puts the foot below the abduction axis. The
    knee branch sigma of each leg is chosen once, when the solver is built: at the standing pose
    ``stance`` (:func:`choose_knee_bends`: mirrored legs alike, backward unless only the forward
    knee stands within the limits). Every solve then keeps it: each leg takes the foot-below
    candidate, or the foot-above one when only that is within the joint limits, or the
    foot-below one flagged. The foot-above candidate is only computed for robots with a leg
    out of its limits, so the usual case costs one evaluation.

    Out of reach, ``cos(alpha)`` is limited to [-1, 1] and ``v_z`` to 0 inside the abduction
    cylinder ``r_y^2 + r_z^2 < d^2``: the leg stretches (or folds) toward the target in the leg
    plane through it. That is the closest point of that plane; the true closest point in 3-D
    can be slightly closer (a few mm for a target 0.2 m out of reach; :class:`NumericLegIK`
    finds it). The result is flagged ``reachable=False`` with its true residual; q stays finite.

    Speed: the arithmetic runs in the compiled kernel :func:`gaitlab.core.kernels.ik_solve` (and
    fused into the generator's tick), one code path for one robot and for batches.
    """

    def __init__(self, chains: LegChains, *, stance: np.ndarray | None = None) -> None:
        """Args:
        chains: leg geometry (the standard layout).
        stance: standing foot positions (4, 3) or several candidates (K, 4, 3) [m], body frame,
            at which the knee branch of each leg is chosen (each leg uses the first candidate
            it can stand at); by default :func:`default_stance`.
        """
        super().__init__(chains)
        if not chains.is_standard_layout:
            raise KinematicsError(
                "ClosedFormLegIK needs the standard layout (identity joint origin rotations, "
                "abduction axis +-x, hip and knee axes +-y); use NumericLegIK"
            )
        t = chains.joint_origins[:, :, :3, 3]
        f = chains.foot_offset
        axes = chains.joint_axes
        s0, s1, s2 = np.sign(axes[:, 0, 0]), np.sign(axes[:, 1, 1]), np.sign(axes[:, 2, 1])
        thigh = np.hypot(t[:, 2, 0], t[:, 2, 2])
        shank = np.hypot(f[:, 0], f[:, 2])
        for leg in range(NUM_LEGS):
            for length, part in ((thigh[leg], "thigh"), (shank[leg], "shank")):
                if length < 1e-9:
                    raise KinematicsError(
                        f"{LEG_NAMES[leg]}: {part} has zero length in the leg plane"
                    )
        psi_a = np.arctan2(t[:, 2, 2], t[:, 2, 0])
        psi_b = np.arctan2(f[:, 2], f[:, 0])
        d = t[:, 1, 1] + t[:, 2, 1] + f[:, 1]
        q2_base = s2 * (psi_b - psi_a)

        # Everything that depends on the geometry only, one row per leg, for the kernel.
        geo = np.empty((NUM_LEGS, kernels.IK_COLUMNS))
        geo[:, kernels.IK_T0 : kernels.IK_T0 + 3] = t[:, 0]
        geo[:, kernels.IK_T1X], geo[:, kernels.IK_T1Z] = t[:, 1, 0], t[:, 1, 2]
        geo[:, kernels.IK_D], geo[:, kernels.IK_D2], geo[:, kernels.IK_ABS_D] = d, d * d, abs(d)
        geo[:, kernels.IK_S0], geo[:, kernels.IK_MINUS_S1] = s0, -s1
        geo[:, kernels.IK_S1_PSI_A], geo[:, kernels.IK_Q2_BASE] = s1 * psi_a, q2_base
        geo[:, kernels.IK_THIGH], geo[:, kernels.IK_SHANK] = thigh, shank
        geo[:, kernels.IK_LEN_SUM2] = thigh**2 + shank**2
        geo[:, kernels.IK_LEN_PROD2] = 2.0 * thigh * shank
        geo[:, kernels.IK_INV_LEN_PROD2] = 1.0 / (2.0 * thigh * shank)
        geo[:, kernels.IK_CENTRE : kernels.IK_CENTRE + 3] = self._centre
        geo[:, kernels.IK_LOWER : kernels.IK_LOWER + 3] = chains.lower
        geo[:, kernels.IK_UPPER : kernels.IK_UPPER + 3] = chains.upper
        self._geometry = _frozen(geo)

        # The knee branch, once: per leg sigma = the bend; its signs (s2 sigma, -s1 sigma) are
        # those of alpha in q2 and gamma in q1.
        self._s1, self._s2 = s1, s2
        ensure_compiled()
        stances = _check_stance(stance, chains)
        ok = np.zeros((len(stances), NUM_LEGS, 2), dtype=bool)
        for column_index, bend in enumerate((KNEE_BACKWARD, KNEE_FORWARD)):
            signs = self._branch_signs(np.full(NUM_LEGS, float(bend)))
            for candidate in (1, -1):  # foot below, then above the abduction axis
                _, within, residual = self._run(stances, signs, candidate)
                ok[..., column_index] |= within & (residual < REACH_TOLERANCE)
        self._knee_bends = _frozen(choose_knee_bends(_first_feasible(ok)[1]))
        self._signs = self._branch_signs(self._knee_bends.astype(float))

    @property
    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``(geometry, signs)`` for :func:`gaitlab.core.kernels.generator_tick`: the
        (4, IK_COLUMNS) geometry and the (2, 4) knee and hip signs of the chosen knee branches;
        read-only."""
        return self._geometry, self._signs

    def _branch_signs(self, sigma: np.ndarray) -> np.ndarray:
        """(2, 4): rows s2 sigma and -s1 sigma for a knee branch sigma per leg, shape (4,)."""
        return _frozen(np.stack([self._s2 * sigma, -self._s1 * sigma]))

    def _run(
        self, flat: np.ndarray, signs: np.ndarray, candidate: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kernel on targets (B, 4, 3): ``(q, within_limits, residual)``."""
        q = np.empty(flat.shape)
        within = np.empty(flat.shape[:-1], dtype=bool)
        residual = np.empty(flat.shape[:-1])
        kernels.ik_solve(flat, self._geometry, signs, candidate, q, within, residual)
        return q, within, residual

    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Closed-form solution; ``q_seed`` is ignored. See the class docstring."""
        targets = np.asarray(targets, dtype=float)
        shape = targets.shape
        if shape[-2:] != (NUM_LEGS, 3):
            raise KinematicsError(f"targets must have shape (..., 4, 3), got {shape}")
        flat = np.ascontiguousarray(targets.reshape(-1, NUM_LEGS, 3))
        _check_targets(flat)
        q, within, residual = self._run(flat, self._signs, 0)
        return IKResult(
            q=q.reshape(shape),
            reachable=(residual < REACH_TOLERANCE).reshape(shape[:-1]),
            within_limits=within.reshape(shape[:-1]),
            residual=residual.reshape(shape[:-1]),
            targets=targets,
            chains=self._chains,
        )
