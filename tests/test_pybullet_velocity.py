"""The simulation's base velocities, derived from two poses instead of queried: equal to what
PyBullet reports in the same tick, through a trot, impacts, a fall, resets, bare physics steps,
fast spins and physics substeps."""

from __future__ import annotations

import numpy as np
import pytest

from gaitlab.backends.base import RobotState
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

pytest.importorskip("pybullet")

from gaitlab.backends.pybullet_backend import PyBulletBackend  # noqa: E402
from gaitlab.backends.pybullet_state import body_origin_state  # noqa: E402

STAND_HEIGHT = 0.27  # [m]


@pytest.fixture(scope="module")
def a1() -> RobotModel:
    return load_robot("a1")


def _queried(backend: PyBulletBackend) -> np.ndarray:
    """(6,) the body origin's linear and angular velocity from PyBullet's own getBaseVelocity,
    now (the independent value the derived one must equal)."""
    pb, cid, robot = backend._pb, backend._cid, backend._robot
    pose = pb.getBasePositionAndOrientation(robot, physicsClientId=cid)
    velocity = pb.getBaseVelocity(robot, physicsClientId=cid)
    return np.array(body_origin_state(pose, velocity, backend._com_to_link)[7:13])


def _velocities(state: RobotState) -> np.ndarray:
    return np.concatenate([state.base_linear_velocity, state.base_angular_velocity])


def _check(backend: PyBulletBackend, state: RobotState) -> float:
    np.testing.assert_allclose(_velocities(state), _queried(backend), rtol=0, atol=1e-11)
    return float(np.abs(_velocities(state)).max())


def test_derived_base_velocities_equal_pybullets_through_a_trot_a_fall_and_resets(
    a1: RobotModel,
):
    """Read after later ticks (lazily), each state's base velocities are the ones PyBullet
    reported in its own tick: while trotting, while the legs fold and the body hits the
    ground, after a reset and after bare physics steps."""
    generator = GaitGenerator(a1, GaitParams())
    q0 = a1.ik.solve(a1.neutral_feet(STAND_HEIGHT)).q
    with PyBulletBackend(a1) as backend:
        states, expected = [backend.reset(q0, base_height=STAND_HEIGHT)], [_queried(backend)]

        def step(target: np.ndarray) -> None:
            states.append(backend.step(target))
            expected.append(_queried(backend))

        for _ in range(300):
            step(generator.step().q[0])
        kneel = states[-1].q.copy()
        kneel[:, 1], kneel[:, 2] = 0.0, -2.6  # legs folded: the body drops onto the knees
        for _ in range(150):
            step(kneel)
        backend.step_physics_only(7)
        step(kneel)
        backend.reset(q0, base_height=STAND_HEIGHT + 0.05)  # placed, then dropped
        for _ in range(60):
            step(q0)
    fastest = 0.0
    for k, (state, value) in enumerate(zip(states, expected, strict=True)):
        np.testing.assert_allclose(_velocities(state), value, rtol=0, atol=1e-11, err_msg=k)
        fastest = max(fastest, float(np.abs(value).max()))
    assert fastest > 0.5  # [m/s or rad/s]: the base did move
    assert states[451].body_contact  # the fall happened


def test_a_fast_spin_and_physics_substeps_still_give_pybullets_velocities(a1: RobotModel):
    """A spin of 100 rad/s (PyBullet's cap) at 100 Hz physics turns the base 1 rad per step,
    more than Bullet integrates exactly (pi/4): the velocity is PyBullet's all the same. So it
    is with two physics steps per tick."""
    q0 = a1.ik.solve(a1.neutral_feet(STAND_HEIGHT)).q
    with PyBulletBackend(a1, dt=0.01, position_gain=0.5) as backend:
        backend.reset(q0, base_height=1.0)
        backend.step(q0)
        backend._pb.resetBaseVelocity(
            backend._robot, (0.0, 0.0, 0.0), (0.0, 0.0, 100.0), physicsClientId=backend._cid
        )
        assert _check(backend, backend.step(q0)) > 90.0  # [rad/s]
        assert _check(backend, backend.step(q0)) > 90.0
    with PyBulletBackend(a1, physics_substeps=2) as backend:
        backend.reset(q0, base_height=STAND_HEIGHT)
        generator = GaitGenerator(a1, GaitParams())
        assert max(_check(backend, backend.step(generator.step().q[0])) for _ in range(60)) > 0
