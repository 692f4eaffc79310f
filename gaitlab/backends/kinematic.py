"""The kinematic backend: no physics, joints go exactly where they are told.

For instant tuning in the browser and as a dry run before hardware. The body stays where it was
put (fixed base); measured joint angles equal the last target; a foot counts as in contact when
its height above the ground, from forward kinematics, is within :data:`CONTACT_TOLERANCE`.
"""

from __future__ import annotations

import numpy as np

from gaitlab.backends.base import Backend, RobotState
from gaitlab.robot.model import RobotModel

__all__ = ["CONTACT_TOLERANCE", "KinematicBackend"]

CONTACT_TOLERANCE = 2e-3
"""A foot within this height [m] of the ground is reported in contact."""


class KinematicBackend(Backend):
    """Executes targets instantly, with the body fixed in the world."""

    name = "kinematic"
    has_physics = False

    def __init__(self, model: RobotModel, *, dt: float = 1.0 / 300.0) -> None:
        super().__init__(model, dt=dt)
        self._t = 0.0
        self._base_height = 0.0
        self._state: RobotState | None = None

    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        self._t = 0.0
        self._base_height = float(base_height)
        return self._measure(self._check_target(q))

    def step(self, q_target: np.ndarray) -> RobotState:
        q = self._check_target(q_target)
        self._t += self.dt
        return self._measure(q)

    @property
    def state(self) -> RobotState | None:
        """The last measured state."""
        return self._state

    def _measure(self, q: np.ndarray) -> RobotState:
        feet = self.model.forward_kinematics(q)
        clearance = feet[:, 2] + self._base_height - self.model.foot_radius
        self._state = RobotState(
            t=self._t,
            q=q.copy(),
            base_position=np.array([0.0, 0.0, self._base_height]),
            foot_contact=clearance <= CONTACT_TOLERANCE,
        )
        return self._state
