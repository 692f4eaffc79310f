"""The PyBullet simulation backend: the robot's URDF on a flat plane, joints under position control.

One :class:`PyBulletBackend` owns one PyBullet physics server (a ``BulletClient``), so several
backends can run side by side in one process. ``pybullet`` is imported when a backend is built,
never when :mod:`gaitlab.backends.base` or this module is imported.

The scene: gravity along -z, the ``plane.urdf`` ground of ``pybullet_data``, the robot loaded
with its URDF inertias and no self collision. Each control tick sets the 12 leg joints' position
targets (PyBullet's ``POSITION_CONTROL`` motors, torque capped at the URDF effort limit) and runs
``physics_substeps`` physics steps of ``dt / physics_substeps`` each.

Frames: PyBullet places a multibody's base by its *centre of mass frame* (the URDF inertial origin,
rotated to the principal axes of inertia). :class:`RobotState` reports the *body link origin*, so
positions, orientations and velocities are converted between the two
(:func:`~gaitlab.backends.pybullet_state.body_origin_state`). Quaternions are x, y, z, w in
PyBullet and w, x, y, z in gaitlab.

Friction: Bullet combines the friction of two touching bodies by multiplying them. Every robot link
is given a lateral friction of :data:`ROBOT_LATERAL_FRICTION` = 1, so ``ground_friction`` is the
effective Coulomb coefficient between a foot and the ground.

Contacts: a foot (or the body) touches the ground when one of its contact points with the plane
carries a normal force; :data:`FOOT_CONTACT_MARGIN` explains the one exception.

Nothing is random: the simulation is deterministic (PyBullet DIRECT with deterministic overlapping
pairs), so equal inputs give bit-identical states in two backends.

PyBullet's console output is captured while it loads the robot, and the URDF's meshes are
checked first (:mod:`gaitlab.backends.pybullet_loading`). The readings of a tick become a
:class:`RobotState` in :mod:`gaitlab.backends.pybullet_state`, which converts what most ticks
never read only when it is read.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gaitlab.backends.base import Backend, BackendError, RobotState
from gaitlab.backends.pybullet_loading import (
    check_meshes,
    import_pybullet,
    load_robot_body,
    robot_indices,
    start_server,
)
from gaitlab.backends.pybullet_state import (
    JointReadings,
    LegTables,
    PyBulletState,
    body_origin_pose,
    compose,
    invert,
    joint_arrays,
    points_to_world,
    turned_less_than,
)
from gaitlab.core.jit import ensure_entry
from gaitlab.core.leg_velocity import foot_point_velocities
from gaitlab.core.legs import NUM_LEGS
from gaitlab.robot.model import RobotModel

__all__ = [
    "DEFAULT_FALLBACK_EFFORT",
    "DEFAULT_GROUND_FRICTION",
    "DEFAULT_SERVO_RATE",
    "DEFAULT_VELOCITY_GAIN",
    "PhysicsTime",
    "PyBulletBackend",
]

DEFAULT_CONTROL_PERIOD = 1.0 / 300.0
"""Control period [s]: the paper's 300 Hz."""

GRAVITY = 9.81
"""Magnitude of gravity [m/s²], pointing along -z."""

DEFAULT_GROUND_FRICTION = 0.8
"""Foot-ground Coulomb friction coefficient [-]: rubber feet on a dry floor (0.6 to 1.0)."""

ROBOT_LATERAL_FRICTION = 1.0
"""Lateral friction given to every robot link [-]; Bullet multiplies it with the ground's, so the
effective foot-ground coefficient is ``ground_friction``."""

DEFAULT_SERVO_RATE = 120.0
"""Default joint servo rate [1/s]: the motors ask for a joint velocity of this times the position
error. The default position gain is this times the physics timestep (0.4 at 300 Hz physics), so
the servo is equally stiff for any ``dt`` and ``physics_substeps``."""

DEFAULT_VELOCITY_GAIN = 0.7
"""PyBullet velocity gain ``kd`` [-] of the joint motors (see :class:`PyBulletBackend`)."""

DEFAULT_FALLBACK_EFFORT = 20.0
"""Joint torque cap [N m] used where the URDF gives no effort limit (or 0): the order of the
Mini Cheetah's actuators (17 N m peak), enough for robots of about 10 kg to stand and trot."""

MIN_CONTACT_FORCE = 0.0
"""A contact point counts as touching when its normal force exceeds this [N]. Bullet also reports
points a fraction of a millimetre apart (within its contact margin) that carry no load, such as
the Mini Cheetah's shank mesh beside its foot sphere; those are not contacts."""

FOOT_CONTACT_MARGIN = 0.01
"""A touching point on a link other than a foot link still counts as that foot's contact when it
lies within the foot radius plus this [m] of the foot centre: some URDFs (the Mini Cheetah's)
give the shank a collision mesh that reaches down beside the foot sphere."""

PLANE_URDF = "plane.urdf"
"""The ground, from ``pybullet_data``."""

_ANY_LINK = -2  # getContactPoints' linkIndexA and linkIndexB: contacts of every link (its default)
_CONTACT_LINK_A = 3  # index of linkIndexA in a getContactPoints() tuple
_CONTACT_POSITION_ON_A = 5  # index of positionOnA in a getContactPoints() tuple
_CONTACT_NORMAL_FORCE = 9  # index of normalForce in a getContactPoints() tuple
_INERTIAL_POSITION = 3  # index of the local inertial position in a getDynamicsInfo() tuple
_INERTIAL_ORIENTATION = 4  # index of the local inertial orientation in a getDynamicsInfo() tuple


@dataclass
class PhysicsTime:
    """Wall time spent in physics steps, as :meth:`PyBulletBackend.physics_timed` counts it."""

    seconds: float = 0.0
    """Total [s]."""
    steps: int = 0
    """Physics steps timed."""


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise BackendError(f"{name}: must be a positive finite number, got {value}")
    return value


def _fraction(name: str, value: float) -> float:
    value = _positive(name, value)
    if value > 1:
        raise BackendError(f"{name}: must be in (0, 1], got {value}")
    return value


class PyBulletBackend(Backend):
    """The robot simulated by PyBullet on flat ground.

    The joint motors are PyBullet's ``POSITION_CONTROL`` motors. Each physics step of length
    ``h`` they drive the joint towards the velocity ``kp * (q_target - q) / h + (1 - kd) * v``
    (``v`` the current joint velocity), a constraint whose torque is capped at the joint's effort
    limit: ``kp`` is the fraction of the position error removed per physics step, ``kd`` the
    fraction of the joint velocity that is damped away. The defaults, kp = 0.4 at 300 Hz physics
    and kd = 0.7, lie in the middle of the range where the open-loop Table 2 trot is stable on the
    A1, Aliengo and Mini Cheetah (kp 0.3 to 0.6 with kd 0.6 to 0.8; kp = 1, or kd = 0.3 with
    kp >= 0.4, makes the A1 stumble and turn over). They track the A1 trot targets within
    0.03 rad (95th percentile of the worst joint; 0.08 rad with kp 0.3, kd 1).

    Args:
        model: the robot; its :attr:`~RobotModel.urdf_path` is loaded.
        dt: control period [s], the time one :meth:`step` advances.
        gui: open PyBullet's window (one per process) instead of the headless DIRECT server.
        ground_friction: foot-ground Coulomb friction coefficient [-].
        physics_substeps: physics steps per control period; the physics timestep is
            ``dt / physics_substeps`` [s].
        position_gain: motor position gain ``kp`` [-] in (0, 1]; by default
            :data:`DEFAULT_SERVO_RATE` times the physics timestep.
        velocity_gain: motor velocity gain ``kd`` [-], in (0, 1].
        fallback_effort: torque cap [N m] for joints whose URDF effort limit is missing or 0.

    Raises:
        BackendError: PyBullet is missing, an option is out of range, the URDF does not load in
            PyBullet, or a joint or foot link of the model is not found in it.
    """

    name = "sim"
    has_physics = True

    def __init__(
        self,
        model: RobotModel,
        *,
        dt: float = DEFAULT_CONTROL_PERIOD,
        gui: bool = False,
        ground_friction: float = DEFAULT_GROUND_FRICTION,
        physics_substeps: int = 1,
        position_gain: float | None = None,
        velocity_gain: float = DEFAULT_VELOCITY_GAIN,
        fallback_effort: float = DEFAULT_FALLBACK_EFFORT,
    ) -> None:
        super().__init__(model, dt=dt)
        if isinstance(physics_substeps, bool) or not isinstance(physics_substeps, int):
            raise BackendError(f"physics_substeps: expected an integer, got {physics_substeps!r}")
        if physics_substeps < 1:
            raise BackendError(f"physics_substeps: must be at least 1, got {physics_substeps}")
        self.physics_substeps = physics_substeps
        self.physics_timestep = self.dt / physics_substeps
        """Length of one physics step [s]."""
        self.ground_friction = self._check_friction(ground_friction)
        if position_gain is None:
            position_gain = DEFAULT_SERVO_RATE * self.physics_timestep
            if position_gain > 1:
                raise BackendError(
                    f"physics timestep {self.physics_timestep} s is too long for the default "
                    f"servo; use physics_substeps >= {math.ceil(position_gain * physics_substeps)}"
                )
        self.position_gain = _fraction("position_gain", position_gain)
        """PyBullet position gain ``kp`` of the joint motors [-]."""
        self.velocity_gain = _fraction("velocity_gain", velocity_gain)
        """PyBullet velocity gain ``kd`` of the joint motors [-]."""
        fallback = _positive("fallback_effort", fallback_effort)
        if model.urdf_path is None:
            raise BackendError(f"{model.name}: the robot model has no URDF file to simulate")

        limits = np.asarray(model.effort_limits, dtype=float)
        usable = np.isfinite(limits) & (limits > 0)
        self.effort_limits = np.where(usable, limits, fallback)
        """(4, 3) torque cap of each joint motor [N m] (URDF limit, or the fallback)."""
        self.effort_limits.setflags(write=False)

        check_meshes(model.urdf_path)
        pybullet, pybullet_data, bullet_client = import_pybullet()
        self._pb = pybullet
        client, printed = start_server(pybullet, bullet_client, gui=gui)
        self.load_messages: tuple[str, ...] = printed
        """What PyBullet printed while it started and loaded the robot (its b3Warning lines
        about the URDF, for instance), one string per line."""
        self._client: Any = client
        self._cid: int = client._client
        try:
            self._build_scene(Path(pybullet_data.getDataPath()) / PLANE_URDF)
        except BaseException:
            self.close()
            raise
        self._physics_steps = 0
        self._state: RobotState | None = None
        self._com_pose_before: tuple[Any, Any] | None = None
        """PyBullet's base pose one physics step before the world as it is now, or None when
        not known (the base velocity is then queried instead of derived from two poses): after
        a reset (the robot was placed), bare physics steps, or with several physics substeps."""

    # ------------------------------------------------------------------ scene

    def _build_scene(self, plane_path: Path) -> None:
        pb, cid, model = self._pb, self._cid, self.model
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_timestep,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=cid)
        try:
            self._plane = pb.loadURDF(str(plane_path), physicsClientId=cid)
        except pb.error as exc:
            raise BackendError(f"PyBullet cannot load the ground {plane_path}: {exc}") from exc
        robot, printed = load_robot_body(pb, cid, model)
        self._robot = robot
        self.load_messages += printed

        indices = robot_indices(pb, cid, robot, model)
        self._joint_indices = indices.joints
        self._foot_of_link = indices.foot_of_link
        links = indices.links
        movable = indices.movable
        self._foot_reach = np.asarray(model.foot_radius) + FOOT_CONTACT_MARGIN

        # Movable joints outside the legs would otherwise be held by PyBullet's default
        # velocity motors; let them move freely.
        others = [index for index in movable if index not in self._joint_indices]
        if others:
            pb.setJointMotorControlArray(
                robot,
                others,
                pb.VELOCITY_CONTROL,
                forces=[0.0] * len(others),
                physicsClientId=cid,
            )
        for link in links.values():
            pb.changeDynamics(
                robot, link, lateralFriction=ROBOT_LATERAL_FRICTION, physicsClientId=cid
            )
        self.set_ground_friction(self.ground_friction)

        # Base: body link frame <-> PyBullet's centre-of-mass frame.
        dynamics = pb.getDynamicsInfo(robot, -1, physicsClientId=cid)
        self._link_to_com = (
            tuple(dynamics[_INERTIAL_POSITION]),
            tuple(dynamics[_INERTIAL_ORIENTATION]),
        )
        self._com_to_link = invert(*self._link_to_com)

        # The hot path: bound once (BulletClient would build a partial on every call), every
        # argument positional (keywords cost a dictionary per call and a slower parse: 1.2 us of
        # the motor command, 0.4 to 1 us of each query, measured in the loop), in the order of
        # PyBullet's keyword lists.
        bind = functools.partial
        count = len(self._joint_indices)
        self._set_motors = bind(
            pb.setJointMotorControlArray, robot, self._joint_indices, pb.POSITION_CONTROL
        )
        """Called with the 12 target positions and :attr:`_motor_settings`."""
        self._motor_settings = (
            [0.0] * count,  # target velocities: PyBullet's default, 0
            self.effort_limits.ravel().tolist(),  # forces
            [self.position_gain] * count,  # position gains
            [self.velocity_gain] * count,  # velocity gains
            cid,
        )
        self._step_simulation = bind(pb.stepSimulation, cid)
        self._get_base_pose = bind(pb.getBasePositionAndOrientation, robot, cid)
        self._get_base_velocity = bind(pb.getBaseVelocity, robot, cid)
        self._get_joint_states = bind(pb.getJointStates, robot, self._joint_indices, cid)
        self._get_contacts = bind(
            pb.getContactPoints, robot, self._plane, _ANY_LINK, _ANY_LINK, cid
        )
        ensure_entry(foot_point_velocities)
        self._legs = LegTables.of(model.chains, np.asarray(model.foot_radius))

    # ------------------------------------------------------------------ public API

    @property
    def state(self) -> RobotState:
        """The state measured by the last :meth:`reset` or :meth:`step`.

        Raises:
            BackendError: before the first :meth:`reset`.
        """
        if self._state is None:
            raise BackendError("the simulation has no state yet: call reset() first")
        return self._state

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self._client is None

    def reset(self, q: np.ndarray, *, base_height: float) -> RobotState:
        """Put the robot at rest in pose ``q`` (4, 3) [rad], body origin at (0, 0, base_height)
        [m], identity orientation, every velocity zero; simulated time restarts at 0.

        The joint targets are set to ``q`` as well. Contact forces only exist after a physics
        step, so the returned state reports no contacts.

        Raises:
            BackendError: NaN/inf or wrongly shaped ``q``, a non-finite height, a closed backend
                or a lost physics server.
        """
        q = self._check_target(q)
        height = float(base_height)
        if not math.isfinite(height):
            raise BackendError(f"base_height: must be a finite length in m, got {base_height}")
        pb = self._live()
        try:
            self._state = self._reset(pb, q, height)
        except pb.error as exc:
            raise BackendError(f"PyBullet lost the simulation: {exc}") from exc
        return self._state

    def _reset(self, pb: Any, q: np.ndarray, height: float) -> RobotState:
        cid, robot = self._cid, self._robot
        com_position, com_orientation = compose(
            (0.0, 0.0, height), (0.0, 0.0, 0.0, 1.0), *self._link_to_com
        )
        pb.resetBasePositionAndOrientation(
            robot, com_position, com_orientation, physicsClientId=cid
        )
        pb.resetBaseVelocity(robot, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=cid)
        for index, angle in zip(self._joint_indices, q.ravel().tolist(), strict=True):
            pb.resetJointState(robot, index, angle, 0.0, physicsClientId=cid)
        self._set_motors(q.ravel().tolist(), *self._motor_settings)
        pb.performCollisionDetection(physicsClientId=cid)  # drop the old pose's contacts
        self._physics_steps = 0
        self._com_pose_before = None  # the robot was placed, not moved by a step
        return self._read_state()

    def step(self, q_target: np.ndarray) -> RobotState:
        """Command ``q_target`` (4, 3) [rad], simulate one control period, return the state.

        Raises:
            BackendError: NaN/inf or wrongly shaped targets (nothing is applied), a closed
                backend, or no :meth:`reset` yet.
        """
        targets = self._checked_target_values(q_target)
        if self._client is None or self._state is None:  # one test on the common path
            self._live()  # raises if closed
            raise BackendError("call reset() before step()")
        try:
            self._set_motors(targets, *self._motor_settings)
            for _ in range(self.physics_substeps):
                self._step_simulation()
            self._physics_steps += self.physics_substeps
            self._state = self._read_state()
        except self._pb.error as exc:
            raise BackendError(f"PyBullet lost the simulation: {exc}") from exc
        return self._state

    def step_physics_only(self, n: int, *, undo: bool = False) -> float:
        """Run ``n`` bare physics steps with the current motor targets, reading nothing back;
        return the wall time of the steps alone [s].

        For benchmarks that compare raw PyBullet speed with :meth:`step`. Simulated time
        advances by ``n`` physics timesteps; :attr:`state` is not refreshed. ``undo``: put the
        world (and the time) back as it was afterwards, so that a benchmark can interleave bare
        and full steps on one scene without the bare ones moving the robot. Saving and
        restoring the world are not in the time returned: they cost about 2.5 ms, a seventh of
        a 150-step block's stepping.
        """
        pb = self._live()
        saved = pb.saveState(physicsClientId=self._cid) if undo else None
        step = self._step_simulation
        clock = time.perf_counter
        start = clock()
        for _ in range(int(n)):
            step()
        elapsed = clock() - start
        self._com_pose_before = None  # the last reading is no longer one step ago
        if saved is None:
            self._physics_steps += int(n)
        else:
            pb.restoreState(saved, physicsClientId=self._cid)
            pb.removeState(saved, physicsClientId=self._cid)
        return elapsed

    @contextlib.contextmanager
    def physics_timed(self) -> Iterator[PhysicsTime]:
        """For benchmarks: within the block, the physics steps that :meth:`step` runs are timed
        one by one into the :class:`PhysicsTime` yielded (a clock call pair per step, about
        0.2 us, which the timed loop carries), so that the loop's own work can be told from
        PyBullet's on exactly the steps it ran."""
        timer = PhysicsTime()
        step = self._step_simulation
        clock = time.perf_counter

        def timed_step() -> None:
            start = clock()
            step()
            timer.seconds += clock() - start
            timer.steps += 1

        self._step_simulation = timed_step
        try:
            yield timer
        finally:
            self._step_simulation = step

    def set_ground_friction(self, mu: float) -> None:
        """Set the foot-ground Coulomb friction coefficient [-] (takes effect at the next step)."""
        mu = self._check_friction(mu)
        self._live().changeDynamics(self._plane, -1, lateralFriction=mu, physicsClientId=self._cid)
        self.ground_friction = mu

    def close(self) -> None:
        """Disconnect from the physics server. Idempotent."""
        client, self._client = getattr(self, "_client", None), None
        if client is not None:
            # The server may be gone already (e.g. the GUI window was closed).
            with contextlib.suppress(self._pb.error):
                client.disconnect()

    # ------------------------------------------------------------------ helpers

    def _live(self) -> Any:
        if self._client is None:
            raise BackendError("the simulation backend is closed")
        return self._pb

    @staticmethod
    def _check_friction(mu: float) -> float:
        mu = float(mu)
        if not (math.isfinite(mu) and mu >= 0):
            raise BackendError(f"ground_friction: must be a finite number >= 0, got {mu}")
        return mu

    def _read_state(self) -> RobotState:
        """The state now: three or four PyBullet queries (every one in this tick: a reading is
        never deferred to a later state of the world), converted as little as the tick needs
        (the base pose and the contacts here, the rest when read: PyBulletState).

        The base velocity is the fourth: after one physics step from a known pose it follows
        from the two poses, exactly as Bullet integrated it
        (:func:`~gaitlab.backends.pybullet_state.com_velocity_from_poses`), and is derived
        when read instead of queried.

        One flat function, the joint and contact conversions included: it runs right after a
        physics step, whose memory traffic has evicted this code and its objects from the
        caches, and there every call and every intermediate container costs several times what
        it costs in a warm loop (measured: the helpers it replaced cost about 1.5 us a tick, of
        the loop's 50 on top of its physics).
        """
        com_pose = self._get_base_pose()
        before = self._com_pose_before
        com_velocity = None
        if before is None or not turned_less_than(before[1], com_pose[1]):
            com_velocity = self._get_base_velocity()
        # Only one physics step per tick makes this tick's pose the next one's "before".
        self._com_pose_before = com_pose if self.physics_substeps == 1 else None
        # A joint reading is (position, velocity, reaction forces (6), applied torque): 133
        # objects for 12 joints, the reaction forces (never read) the larger part. Kept whole,
        # they would be freed one tick later, after a physics step has evicted them from the
        # caches (each a miss); dropped here, they are freed while still cached.
        position, velocity, _, torque = zip(*self._get_joint_states(), strict=True)
        joints = (position, velocity, torque)
        # Contacts between the robot and the plane that carry a load: a foot's, or another
        # link's (then located: see _contacts_elsewhere).
        foot_contact = [False] * NUM_LEGS
        elsewhere: list[tuple[float, float, float]] = []
        foot_of_link = self._foot_of_link
        for point in self._get_contacts():
            if point[_CONTACT_NORMAL_FORCE] > MIN_CONTACT_FORCE:
                leg = foot_of_link.get(point[_CONTACT_LINK_A])
                if leg is None:
                    elsewhere.append(point[_CONTACT_POSITION_ON_A])
                else:
                    foot_contact[leg] = True
        body_contact = False
        if elsewhere:  # rare on most robots
            body_contact = self._contacts_elsewhere(elsewhere, com_pose, joints, foot_contact)
        return PyBulletState.from_readings(
            t=self._physics_steps * self.physics_timestep,
            com_pose=com_pose,
            com_velocity=com_velocity,
            link_in_com=self._com_to_link,
            com_pose_before=before,
            timestep=self.physics_timestep,
            foot_contact=foot_contact,
            body_contact=body_contact,
            joints=joints,
            legs=self._legs,
        )

    def _contacts_elsewhere(
        self,
        points: list[tuple[float, float, float]],
        com_pose: tuple[Any, Any],
        joints: JointReadings,
        foot_contact: list[bool],
    ) -> bool:
        """Whether contact ``points`` (world) on links other than a foot's are the body's:
        a point within :data:`FOOT_CONTACT_MARGIN` of a foot's reach is that foot's contact
        (set in ``foot_contact``), any other is the body touching the ground (``com_pose``:
        PyBullet's base pose, ``joints`` the joint readings, to locate the feet)."""
        q = joint_arrays(joints)[0]
        base = body_origin_pose(com_pose, self._com_to_link)
        feet = points_to_world(self.model.forward_kinematics(q), base[0:3], base[3:7])
        body_contact = False
        for point in points:
            distance = np.linalg.norm(feet - np.asarray(point), axis=1)
            leg = int(np.argmin(distance))
            if distance[leg] <= self._foot_reach[leg]:
                foot_contact[leg] = True
            else:
                body_contact = True
        return body_contact
