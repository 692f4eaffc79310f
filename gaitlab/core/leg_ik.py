"""The inverse kinematics interface: :class:`LegIKSolver` and its :class:`IKResult`."""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gaitlab.core.leg_chains import (
    JOINT_LABELS,
    LegChains,
    _check_leg_array,
    _wrap_centres,
    forward_kinematics,
)
from gaitlab.core.legs import JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = ["IKResult", "LegIKSolver"]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class IKResult:
    """Joint angles solving foot targets, with per-leg feasibility flags."""

    q: np.ndarray
    """Shape (..., 4, 3): joint angles [rad]; always finite, the closest solution when a target
    is out of reach, wrapped to within pi of the centre of each joint's range."""

    reachable: np.ndarray
    """Shape (..., 4): True when the foot reaches the target (residual < 1e-6 m)."""

    within_limits: np.ndarray
    """Shape (..., 4): True when all three joint angles lie within their limits."""

    residual: np.ndarray
    """Shape (..., 4): distance between the solved foot and the target [m]."""

    targets: np.ndarray = field(repr=False)
    """Shape (..., 4, 3): the requested foot positions [m], body frame."""

    chains: LegChains = field(repr=False)
    """Geometry the result was solved for (used by :meth:`describe_failures`)."""

    @property
    def ok(self) -> np.ndarray:
        """Shape (..., 4): reachable and within the joint limits."""
        return self.reachable & self.within_limits

    def describe_failures(self, joint_names: Sequence[Sequence[str]] | None = None) -> list[str]:
        """One message per problem, for a single-robot result (batch shape ()).

        Args:
            joint_names: optional (4, 3) joint names shown instead of the generic labels
                ("abduction", "hip", "knee").

        Returns:
            Messages such as ``"RF: target out of reach (0.452 m from the hip, max 0.400 m)"``
            or ``"LH: knee joint 2.91 rad outside [-2.70, -0.92]"``; empty when all is well.
        """
        if self.q.shape != (NUM_LEGS, JOINTS_PER_LEG):
            raise KinematicsError(
                f"describe_failures needs a single-robot result, got q of shape {self.q.shape}"
            )
        chains = self.chains
        hips = chains.hip_positions
        feet = forward_kinematics(chains, self.q)
        messages = []
        for leg, name in enumerate(LEG_NAMES):
            if not self.reachable[leg]:
                distance = float(np.linalg.norm(self.targets[leg] - hips[leg]))
                achieved = float(np.linalg.norm(feet[leg] - hips[leg]))
                if distance > achieved:
                    messages.append(
                        f"{name}: target out of reach ({distance:.3f} m from the hip, "
                        f"max {chains.max_hip_distance[leg]:.3f} m)"
                    )
                else:
                    messages.append(
                        f"{name}: target too close to the hip ({distance:.3f} m from the hip, "
                        f"{self.residual[leg]:.3f} m from the nearest reachable point)"
                    )
            for joint in range(JOINTS_PER_LEG):
                value = self.q[leg, joint]
                lo, hi = chains.lower[leg, joint], chains.upper[leg, joint]
                if lo <= value <= hi:
                    continue
                label = (
                    f"joint {joint_names[leg][joint]}"
                    if joint_names is not None
                    else f"{JOINT_LABELS[joint]} joint"
                )
                messages.append(f"{name}: {label} {value:.2f} rad outside [{lo:.2f}, {hi:.2f}]")
        return messages


class LegIKSolver(abc.ABC):
    """Inverse kinematics of the four legs: foot targets in the body frame -> joint angles."""

    def __init__(self, chains: LegChains) -> None:
        if not isinstance(chains, LegChains):
            raise KinematicsError(f"expected LegChains, got {type(chains).__name__}")
        self._chains = chains
        self._centre = _wrap_centres(chains.lower, chains.upper)

    @property
    def chains(self) -> LegChains:
        """The leg geometry this solver was built for."""
        return self._chains

    @property
    def knee_bends(self) -> np.ndarray:
        """Shape (4,): the knee bend of every solution (:data:`KNEE_BACKWARD` or
        :data:`KNEE_FORWARD`), chosen once per leg when the solver was built."""
        return self._knee_bends

    @abc.abstractmethod
    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Joint angles putting each foot on its target.

        Args:
            targets: foot positions, shape (..., 4, 3) [m], body frame.
            q_seed: optional joint angles (..., 4, 3) [rad] to start from (numeric solvers
                use it as a warm start, its knees brought onto the solver's branch; the closed
                form ignores it).

        Returns:
            The solution with reachability and joint-limit flags; never NaN.
        """

    def _wrap(self, q: np.ndarray) -> np.ndarray:
        """Shift each angle by multiples of 2 pi to within pi of its range centre [rad]."""
        return np.mod(q - (self._centre - math.pi), _TWO_PI) + (self._centre - math.pi)

    def _within_limits(self, q_wrapped: np.ndarray) -> np.ndarray:
        return ((q_wrapped >= self._chains.lower) & (q_wrapped <= self._chains.upper)).all(axis=-1)


def _check_targets(targets: object) -> np.ndarray:
    array = _check_leg_array("targets", targets)
    if not np.isfinite(array).all():
        raise KinematicsError("foot targets contain NaN or infinite values")
    return array
