"""Slider ranges and the default body height fit each built-in robot."""

from __future__ import annotations

import numpy as np
import pytest

from gaitlab.app.web.ranges import robot_ranges
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import preview_cycle

ROBOTS = ("a1", "aliengo", "mini_cheetah")


def stands(model, height) -> bool:
    try:
        model.check_body_height(height)
    except GaitlabError:
        return False
    return True


@pytest.mark.parametrize(
    "robot,height", [("a1", 0.320), ("aliengo", 0.4015), ("mini_cheetah", 0.30675)]
)
def test_the_default_body_height_is_three_quarters_of_the_legs_reach(robot, height):
    model = load_robot(robot)
    r = robot_ranges(model)
    assert r.standing_height == pytest.approx(height, abs=1e-6)
    # Independently, from the leg's own forward kinematics: at the standing pose the foot of
    # the tightest leg is 75 % of the leg's reach from its hip pitch joint.
    q = model.ik.solve(model.neutral_feet(r.standing_height)).q
    joints = model.joint_positions(q)  # (4, 4, 3): hip, hip pitch, knee, foot
    spread = np.linalg.norm(joints[:, 3] - joints[:, 1], axis=-1) / model.max_leg_reach
    assert spread.max() == pytest.approx(0.75, abs=1e-6)
    lo, hi = r.body_height
    assert lo < r.standing_height < hi


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_body_height_range_is_where_the_robot_can_stand(robot):
    model = load_robot(robot)
    lo, hi = robot_ranges(model).body_height
    assert stands(model, lo) and stands(model, hi) and stands(model, 0.5 * (lo + hi))
    assert not stands(model, hi + 0.01)
    if lo > 0.05 + 1e-9:  # the table's lowest value is the floor of the range otherwise
        assert not stands(model, lo - 0.01)


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_stride_sliders_end_where_the_cycle_is_still_reachable(robot):
    model = load_robot(robot)
    r = robot_ranges(model)
    base = GaitParams(body_height=r.standing_height)
    for name in ("stride_length", "stride_height"):
        top = getattr(r, name)[1]
        assert preview_cycle(model, base.replace(**{name: top})).ok.all()


@pytest.mark.slow
@pytest.mark.parametrize("robot", ROBOTS)
def test_the_default_trot_walks_in_pybullet_at_the_standing_height(robot):
    """Measured for the three robots: trot and walk at 75 % of the reach run 6 s without a fall
    (pace and the bound fall on the A1 at every height tried, 60-75 %: not a height matter)."""
    from gaitlab.app.runner import RunMode, Runner
    from gaitlab.backends.pybullet_backend import PyBulletBackend
    from gaitlab.robot.generator import GaitGenerator

    model = load_robot(robot)
    params = GaitParams(body_height=robot_ranges(model).standing_height)
    with PyBulletBackend(model) as backend:
        snap = Runner(GaitGenerator(model, params), backend).run_for(4.0)
    assert snap.mode == RunMode.RUNNING and snap.fall is None
    assert snap.distance > 0.3
