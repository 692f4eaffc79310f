"""The kinematic backend: no physics, joints go exactly where they are told.

For instant tuning in the browser and as a dry run before hardware. Measured joint angles equal
the last target; a foot counts as in contact when its height above the ground, from forward
kinematics, is within :data:`CONTACT_TOLERANCE`.

Odometry (on by default): the body moves as the gait would carry it if no foot slipped. Each
tick, the feet in contact both before and after the tick are taken as fixed on the ground, and
the body's planar motion (forward, sideways, yaw) is the rigid motion that keeps them where
they were, in the least-squares sense (2-D Kabsch). With fewer than two such feet, one foot
fixes the translation only; none (a flight phase) leaves the body where it is. The body rests
on its lowest foot (so it rises during the stand-up); roll and pitch stay 0. So trajectories,
trails and turning can be judged without a simulator; ``odometry=False`` keeps the body fixed
at the origin, at the height given to :meth:`KinematicBackend.reset`.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.backends.base import Backend, RobotState
from gaitlab.robot.model import RobotModel

__all__ = ["CONTACT_TOLERANCE", "KinematicBackend", "planar_motion"]

CONTACT_TOLERANCE = 2e-3
"""A foot within this height [m] of the ground is reported in contact."""
ODOMETRY_TOLERANCE = 1e-5
"""A foot within this height [m] of the ground is taken as fixed by the odometry. Tighter than
:data:`CONTACT_TOLERANCE`: a swing foot 2 mm up already moves forward fast, and counting it as
fixed would pull the body back (measured: 4 % of the stride lost on the A1 trot)."""


def planar_motion(before: np.ndarray, after: np.ndarray) -> tuple[float, np.ndarray]:
    """The rigid planar body motion that keeps feet fixed on the ground.

    Args:
        before, after: (K, 2) positions of the same K feet in the body frame (x, y) [m] before
            and after a tick.

    Returns:
        ``(dyaw, dxy)``: the body's rotation [rad] and translation (2,) [m], both in the body
        frame at the start of the tick, such that ``R(dyaw) @ after + dxy ≈ before`` (a foot
        that stays on the ground has the same world position). K = 1 gives a translation only;
        K = 0 no motion.
    """
    if len(before) == 0:
        return 0.0, np.zeros(2)
    if len(before) == 1:
        return 0.0, before[0] - after[0]
    cb, ca = before.mean(axis=0), after.mean(axis=0)
    b, a = before - cb, after - ca
    # Rotation angle maximising sum b . R a (2-D Procrustes): atan2(sum a x b, sum a . b).
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = float(np.sum(a * b))
    dyaw = math.atan2(cross, dot)
    c, s = math.cos(dyaw), math.sin(dyaw)
    rotation = np.array([[c, -s], [s, c]])
    return dyaw, cb - rotation @ ca


class KinematicBackend(Backend):
    """Executes targets instantly; the body moves by no-slip odometry (or stays fixed).

    Args:
        model: the robot.
        dt: control period [s].
        odometry: move the body as the feet in contact would carry it (module docstring);
            False keeps it fixed at the origin.
    """

    name = "kinematic"
    has_physics = False

    def __init__(
        self, model: RobotModel, *, dt: float = 1.0 / 300.0, odometry: bool = True
    ) -> None:
        super().__init__(model, dt=dt)
        self.odometry = bool(odometry)
        self._t = 0.0
        self._base_height = 0.0
        self._xy = np.zeros(2)
        self._yaw = 0.0
        self._feet: np.ndarray | None = None
        self._contact: np.ndarray | None = None
        self._state: RobotState | None = None

    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        self._t = 0.0
        self._base_height = float(base_height)
        self._xy = np.zeros(2)
        self._yaw = 0.0
        self._feet = None
        self._contact = None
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
        if self.odometry:
            # The body rests on its lowest foot: it rises as the legs extend (stand-up).
            self._base_height = -float(np.min(feet[:, 2] - self.model.foot_radius))
        clearance = feet[:, 2] + self._base_height - self.model.foot_radius
        contact = clearance <= CONTACT_TOLERANCE
        planted = clearance <= ODOMETRY_TOLERANCE
        if self.odometry and self._feet is not None and self._contact is not None:
            fixed = planted & self._contact
            dyaw, dxy = planar_motion(self._feet[fixed, :2], feet[fixed, :2])
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            self._xy = self._xy + np.array([c * dxy[0] - s * dxy[1], s * dxy[0] + c * dxy[1]])
            self._yaw = math.remainder(self._yaw + dyaw, 2 * math.pi)
        self._feet, self._contact = feet, planted
        half = 0.5 * self._yaw
        self._state = RobotState(
            t=self._t,
            q=q.copy(),
            base_position=np.array([self._xy[0], self._xy[1], self._base_height]),
            base_orientation=np.array([math.cos(half), 0.0, 0.0, math.sin(half)]),
            foot_contact=contact,
        )
        return self._state
