"""The conversion of PyBullet's readings (no PyBullet needed): the body origin's pose and motion
from the centre-of-mass frame, and the pose as floats a control loop reads."""

from __future__ import annotations

import numpy as np

from gaitlab.backends.base import RobotState
from gaitlab.backends.pybullet_state import body_origin_pose, body_origin_state, compose


def _random_pose(rng: np.random.Generator) -> tuple[tuple[float, ...], tuple[float, ...]]:
    quaternion = rng.normal(size=4)
    quaternion /= np.linalg.norm(quaternion)
    return tuple(rng.normal(scale=0.3, size=3).tolist()), tuple(quaternion.tolist())


def test_the_body_origin_pose_is_the_composed_transform():
    """body_origin_pose (written out for speed) equals T_com * T_link of compose(), reordered to
    w, x, y, z; body_origin_state starts with the same 7 values."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        com, link = _random_pose(rng), _random_pose(rng)
        velocity = (tuple(rng.normal(size=3).tolist()), tuple(rng.normal(size=3).tolist()))
        position, (x, y, z, w) = compose(*com, *link)
        pose = body_origin_pose(com, link)
        np.testing.assert_allclose(pose, (*position, w, x, y, z), rtol=0, atol=1e-15)
        assert body_origin_state(com, velocity, link)[:7] == pose


def test_the_body_origin_moves_as_a_point_of_the_rigid_base():
    """Origin velocity = centre-of-mass velocity + omega x (origin - centre of mass); the angular
    velocity is the base's."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        com, link = _random_pose(rng), _random_pose(rng)
        v_com, omega = rng.normal(size=3), rng.normal(size=3)
        state = body_origin_state(com, (tuple(v_com), tuple(omega)), link)
        lever = np.array(state[0:3]) - np.array(com[0])
        np.testing.assert_allclose(state[7:10], v_com + np.cross(omega, lever), atol=1e-14)
        np.testing.assert_array_equal(state[10:13], omega)


def test_a_plain_state_gives_its_pose_as_floats():
    """RobotState.base_pose_floats: position then w, x, y, z quaternion, Python floats."""
    state = RobotState(
        t=0.0,
        q=np.zeros((4, 3)),
        base_position=np.array([0.1, -0.2, 0.3]),
        base_orientation=np.array([0.5, 0.5, -0.5, 0.5]),
    )
    floats = state.base_pose_floats
    assert floats == (0.1, -0.2, 0.3, 0.5, 0.5, -0.5, 0.5)
    assert all(type(v) is float for v in floats)
