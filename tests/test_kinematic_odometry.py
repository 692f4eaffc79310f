"""The kinematic backend moves the body as the no-slip gait would carry it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaitlab.app.runner import Runner
from gaitlab.backends.kinematic import KinematicBackend, planar_motion
from gaitlab.core.metrics import commanded_velocity
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator


def test_planar_motion_recovers_a_rigid_motion_exactly():
    rng = np.random.default_rng(3)
    before = rng.uniform(-0.3, 0.3, (3, 2))
    dyaw, dxy = 0.07, np.array([0.012, -0.004])
    c, s = math.cos(dyaw), math.sin(dyaw)
    rotation = np.array([[c, -s], [s, c]])
    after = (before - dxy) @ rotation  # R @ after + dxy == before
    got_yaw, got_xy = planar_motion(before, after)
    assert got_yaw == pytest.approx(dyaw, abs=1e-12)
    np.testing.assert_allclose(got_xy, dxy, atol=1e-12)
    assert planar_motion(before[:1], after[:1])[0] == 0.0
    assert planar_motion(before[:0], after[:0])[1].tolist() == [0.0, 0.0]


@pytest.mark.parametrize(
    "params",
    [
        GaitParams(),
        GaitParams(gait="walk", direction=math.pi / 2),
        GaitParams(gait="pace", stride_length=0.1),
        GaitParams(gait="gallop", direction=math.radians(-135)),
    ],
    ids=["trot", "walk-sideways", "pace", "bound-back-right"],
)
def test_the_body_walks_the_no_slip_distance(params):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model, params), KinematicBackend(model))
    start = runner.run_for(2.0)  # stand-up and stride ramp done
    seconds = 10 * params.cycle_period
    end = runner.run_for(seconds)
    moved = end.state.base_position[:2] - start.state.base_position[:2]
    expected = commanded_velocity(params) * seconds  # heading frame = world: no turn
    assert np.linalg.norm(moved) == pytest.approx(np.linalg.norm(expected), rel=0.05)
    assert np.dot(moved, expected) / np.linalg.norm(moved) / np.linalg.norm(expected) > 0.995
    assert end.path_length - start.path_length == pytest.approx(np.linalg.norm(moved), rel=0.02)
    assert end.state.base_position[2] == pytest.approx(params.body_height, abs=1e-9)


@pytest.mark.parametrize("d", [1, -1])
def test_turning_turns_the_body_the_commanded_way(d):
    model = load_robot("a1")
    params = GaitParams(turn_direction=d, turn_radius=0.5)
    runner = Runner(GaitGenerator(model, params), KinematicBackend(model))
    start = runner.run_for(2.0)
    end = runner.run_for(2.0)
    turned = math.remainder(end.heading - start.heading, 2 * math.pi)
    assert d * turned > math.radians(20)


def test_without_odometry_the_body_stays_at_the_origin():
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model, odometry=False))
    snap = runner.run_for(3.0)
    assert snap.state.base_position[:2].tolist() == [0.0, 0.0] and snap.path_length == 0.0
