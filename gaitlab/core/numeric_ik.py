"""Damped least squares leg IK for any chain of three revolute joints."""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core.ik_kernels import REACH_TOLERANCE
from gaitlab.core.knee_branch import (
    KNEE_BACKWARD,
    KNEE_FORWARD,
    _check_stance,
    _first_feasible,
    choose_knee_bends,
    knee_bend,
    knee_straight_angles,
)
from gaitlab.core.leg_chains import LegChains, _chain_pass, _check_leg_array, _frozen
from gaitlab.core.leg_ik import IKResult, LegIKSolver, _check_targets
from gaitlab.core.legs import JOINTS_PER_LEG, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = ["NumericLegIK"]

_TWO_PI = 2.0 * math.pi


class NumericLegIK(LegIKSolver):
    """Damped least squares (Levenberg-Marquardt) IK for any chain of three revolute joints.

    Each iteration evaluates the forward kinematics and the analytic Jacobian (column k =
    world axis k x (foot - joint k origin)), solves ``(J^T J + lambda^2 I) dq = J^T e`` per leg
    and accepts the step only if it reduces the error and keeps the knee on the leg's branch;
    the damping ``lambda`` [m] shrinks by ``damping_decrease`` on success and grows by
    ``damping_increase`` on failure. A step is at most ``max_step`` rad (a trust region, not a
    clip of the result). Legs stop when the residual falls below ``tolerance`` or when the
    damping exceeds ``max_damping`` (no further progress: the closest point of an unreachable
    target). All legs of all robots are solved together, for at most ``max_iterations``
    iterations.

    Knee branch. The knee angle ``q2*`` of the straight leg (:func:`knee_straight_angles`)
    splits the knee's turn into two half-turns, one per branch: ``wrap(q2 - q2*)`` in (0, pi) or
    in (-pi, 0). The branch of each leg is chosen once, here: the standing pose ``stance`` is
    solved on both half-turns, and :func:`choose_knee_bends` picks from the solutions that lie
    within the joint limits (mirrored legs alike, backward knee first). Every solve then starts
    on that half-turn (a seed on the other one has its knee reflected about ``q2*``, which
    keeps the hip-to-foot distance) and rejects any step that would leave it, so a solution
    on the other branch is never returned, whatever the seed. Without a ``q_seed`` the solve
    starts from the standing solution (:attr:`q_default`); warm-start from the previous
    solution for speed.

    Joint limits are not enforced during the iteration; the result is wrapped to within pi of
    each range centre and flagged ``within_limits``.
    """

    def __init__(
        self,
        chains: LegChains,
        *,
        max_iterations: int = 60,
        tolerance: float = 1e-10,
        initial_damping: float = 1e-2,
        damping_decrease: float = 0.3,
        damping_increase: float = 5.0,
        max_damping: float = 1e2,
        max_step: float = 0.5,
        q_default: np.ndarray | None = None,
        stance: np.ndarray | None = None,
    ) -> None:
        """Args:
        chains: leg geometry.
        max_iterations: iteration cap per solve.
        tolerance: residual below which a leg is converged [m].
        initial_damping: starting lambda [m].
        damping_decrease: factor applied to lambda after an accepted step (< 1).
        damping_increase: factor applied to lambda after a rejected step (> 1).
        max_damping: lambda above which a leg is considered stalled [m].
        max_step: largest joint step per iteration (infinity norm) [rad].
        q_default: seed (4, 3) [rad] used when ``solve`` gets no ``q_seed`` (its knees are
            brought onto the chosen branch); by default the solution at the standing pose.
        stance: standing foot positions (4, 3) or several candidates (K, 4, 3) [m], body frame,
            at which the knee branch of each leg is chosen (each leg uses the first candidate
            it can stand at); by default :func:`default_stance`.
        """
        super().__init__(chains)
        if max_iterations < 1:
            raise KinematicsError(f"max_iterations must be >= 1, got {max_iterations}")
        for name, value in (
            ("tolerance", tolerance),
            ("initial_damping", initial_damping),
            ("max_damping", max_damping),
            ("max_step", max_step),
        ):
            if not (math.isfinite(value) and value > 0):
                raise KinematicsError(f"{name} must be a positive number, got {value}")
        if not 0 < damping_decrease < 1 < damping_increase:
            raise KinematicsError("need 0 < damping_decrease < 1 < damping_increase")
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.initial_damping = float(initial_damping)
        self.damping_decrease = float(damping_decrease)
        self.damping_increase = float(damping_increase)
        self.max_damping = float(max_damping)
        self.max_step = float(max_step)
        straight, effective = knee_straight_angles(chains)
        self.knee_straight_angle = _frozen(straight)
        """Shape (4,): knee angle of the straight leg [rad] (the branches' boundary)."""
        self._knee_shift = math.pi - straight
        self._knee_free = _frozen(~effective)
        self._any_knee_free = bool(self._knee_free.any())
        stances = _check_stance(stance, chains)
        standing = self._choose_branches(stances, effective)
        if q_default is None:
            q_default = standing
        else:
            q_default = _check_leg_array("q_default", q_default)
            if q_default.shape != (NUM_LEGS, JOINTS_PER_LEG):
                raise KinematicsError(f"q_default must have shape (4, 3), got {q_default.shape}")
            if not np.isfinite(q_default).all():
                raise KinematicsError("q_default contains NaN or infinite values")
        self.q_default = _frozen(self._onto_branch(np.array(q_default, dtype=float)))

    # -- the knee branch --------------------------------------------------------------------

    def _on_branch(self, q: np.ndarray) -> np.ndarray:
        """(..., 4): the knee lies strictly inside the leg's half-turn (always true for a knee
        that does not change the leg's length)."""
        inside = self._knee_side * self._knee_offset(q) > 0.0
        return inside | self._knee_free if self._any_knee_free else inside

    def _knee_offset(self, q: np.ndarray) -> np.ndarray:
        """(..., 4): knee angle relative to the straight leg, wrapped to [-pi, pi) [rad]."""
        return np.mod(q[..., 2] + self._knee_shift, _TWO_PI) - math.pi

    def _onto_branch(self, q: np.ndarray) -> np.ndarray:
        """``q`` with every knee on its branch: reflected about the straight leg if it was on
        the other one, moved 0.3 rad off a straight or folded knee. A copy."""
        q = np.array(q, dtype=float)
        offset = self._knee_offset(q)
        side = np.broadcast_to(self._knee_side, offset.shape)
        size = np.abs(offset)
        # On the boundary itself (a straight or folded leg: singular), step into the branch.
        size = np.where(size < 1e-6, 0.3, np.where(size > math.pi - 1e-6, math.pi - 0.3, size))
        q[..., 2] += np.where(side != 0, side * size - offset, 0.0)
        return q

    def _choose_branches(self, stances: np.ndarray, effective: np.ndarray) -> np.ndarray:
        """Pick each leg's branch at the standing poses (K, 4, 3); returns the standing q (4, 3).

        Sets ``_knee_side`` (the sign of ``wrap(q2 - q2*)`` on the branch, 0 where the knee
        does not change the leg's length) and ``_knee_bends``.
        """
        # Seeds: 0 (or the range centre when 0 is outside the limits) for the abduction and
        # the hip, or the hip's range centre; the knee a third or two thirds of the way round
        # its half-turn.
        lower, upper = self._chains.lower, self._chains.upper
        base = np.where((lower <= 0.0) & (upper >= 0.0), 0.0, self._centre)
        seeds = []
        for hip in (base[:, 1], self._centre[:, 1]):
            for fraction in (1.0 / 3.0, 2.0 / 3.0):
                seed = base.copy()
                seed[:, 1] = hip
                seed[:, 2] = fraction * math.pi  # offset from the straight knee
                seeds.append(seed)
        offsets = np.array(seeds)  # (S, 4, 3)
        count, legs = len(stances), np.arange(NUM_LEGS)
        targets = np.broadcast_to(stances[:, None], (count, len(seeds), NUM_LEGS, 3))
        ok = np.zeros((count, NUM_LEGS, 2), dtype=bool)
        q_found, bend_found = [], []
        for side in (1.0, -1.0):
            self._knee_side = np.where(effective, side, 0.0)
            seed = offsets.copy()
            seed[..., 2] = self.knee_straight_angle + side * offsets[..., 2]
            result = self._solve_from(targets, np.broadcast_to(seed, targets.shape).copy())
            # Per stance and leg the best seed: within the limits first, then the residual.
            score = result.residual + np.where(result.ok, 0.0, 1e3)
            best = np.argmin(score, axis=1)[:, None]  # (K, 1, 4)
            q = np.take_along_axis(result.q, best[..., None], axis=1)[:, 0]  # (K, 4, 3)
            good = np.take_along_axis(result.ok, best, axis=1)[:, 0]  # (K, 4)
            bend = knee_bend(self._chains, q)
            ok[..., 0] |= good & (bend == KNEE_BACKWARD)
            ok[..., 1] |= good & (bend == KNEE_FORWARD)
            q_found.append(q)
            bend_found.append(bend)
        first, feasible = _first_feasible(ok)
        bends = choose_knee_bends(feasible)
        # The half-turn that gives the chosen bend at that stance (the first if both do).
        plus_bend, minus_bend = bend_found[0][first, legs], bend_found[1][first, legs]
        minus = (minus_bend == bends) & (plus_bend != bends)
        self._knee_side = np.where(effective, np.where(minus, -1.0, 1.0), 0.0)
        # A leg that stands with neither bend keeps the one its half-turn actually gives.
        unmatched = ~minus & (plus_bend != bends) & (plus_bend != 0)
        self._knee_bends = _frozen(np.where(unmatched, plus_bend, bends))
        return np.where(minus[:, None], q_found[1][first, legs], q_found[0][first, legs])

    # -- solving ----------------------------------------------------------------------------

    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Iterative solution from ``q_seed`` (or :attr:`q_default`), on each leg's knee branch.

        See the class docstring.
        """
        targets = _check_targets(targets)
        if q_seed is None:
            q = np.broadcast_to(self.q_default, targets.shape).copy()
        else:
            q_seed = _check_leg_array("q_seed", q_seed)
            if not np.isfinite(q_seed).all():
                raise KinematicsError("q_seed contains NaN or infinite values")
            try:
                q = np.broadcast_to(q_seed, targets.shape).copy()
            except ValueError as exc:
                raise KinematicsError(
                    f"q_seed shape {q_seed.shape} does not match targets {targets.shape}"
                ) from exc
            if not self._on_branch(q).all():
                q = self._onto_branch(q)
        return self._solve_from(targets, q)

    def _solve_from(self, targets: np.ndarray, q: np.ndarray) -> IKResult:
        """Levenberg-Marquardt from ``q`` (on the branch) for targets (..., 4, 3)."""
        batch = targets.shape[:-2]
        chains = self._chains
        eye = np.eye(3)
        tol2 = self.tolerance**2
        foot, jac, _ = _chain_pass(chains, q, jacobian=True)  # jac: (..., 4, joint, xyz)
        error = targets - foot
        err2 = np.einsum("...i,...i->...", error, error)
        damping = np.full(batch + (NUM_LEGS,), self.initial_damping)
        active = err2 > tol2
        for _ in range(self.max_iterations):
            if not active.any():
                break
            # jac[..., k, :] is column k of the Jacobian, so J^T J = jac @ jac^T.
            jtj = jac @ np.swapaxes(jac, -1, -2) + (damping**2)[..., None, None] * eye
            grad = (jac @ error[..., None])[..., 0]
            step = np.linalg.solve(jtj, grad[..., None])[..., 0]
            biggest = np.abs(step).max(axis=-1)
            step *= np.minimum(1.0, self.max_step / np.maximum(biggest, 1e-300))[..., None]
            q_try = q + step * active[..., None]
            foot_t, jac_t, _ = _chain_pass(chains, q_try, jacobian=True)
            error_t = targets - foot_t
            err2_t = np.einsum("...i,...i->...", error_t, error_t)
            # Accept only real progress (guards against endless rounding-level "improvements")
            # that keeps the knee on its branch.
            accept = active & (err2_t < err2 * (1.0 - 1e-12)) & self._on_branch(q_try)
            acc3 = accept[..., None]
            q = np.where(acc3, q_try, q)
            error = np.where(acc3, error_t, error)
            err2 = np.where(accept, err2_t, err2)
            jac = np.where(accept[..., None, None], jac_t, jac)
            damping = np.where(
                accept,
                damping * self.damping_decrease,
                np.where(active, damping * self.damping_increase, damping),
            )
            active = active & (err2 > tol2) & (damping <= self.max_damping)
        q = self._wrap(q)
        residual = np.sqrt(err2)
        return IKResult(
            q=q,
            reachable=residual < REACH_TOLERANCE,
            within_limits=self._within_limits(q),
            residual=residual,
            targets=targets,
            chains=chains,
        )
