"""One knee branch per leg: chosen once from the robot, kept on every tick of every gait.

The robots are synthetic URDFs written the way CAD exporters write them: every joint turns about
its own z axis, each joint frame rotated (and twisted about that axis) so that the leg still has
the usual geometry (abduction about body x, hip and knee about body y), the right legs' frames
mirrored (their knees turn the other way round), and finite knee limits. gaitlab then uses the
numeric IK. The bend is measured geometrically, from the joint positions: the knee lies behind
(-1) or in front of (+1) the line from the hip pitch joint to the foot, in the body's sagittal
x-z plane.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gaitlab.core.kinematics import ClosedFormLegIK, NumericLegIK, knee_straight_angles
from gaitlab.core.params import GaitParams
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

RF, LF, RH, LH = range(4)
GAITS = ("walk", "trot", "pace", "gallop")
CORNERS = {"FR": (0.19, -0.05), "FL": (0.19, 0.05), "RR": (-0.19, -0.05), "RL": (-0.19, 0.05)}
BODY_X, BODY_Y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def rpy_of(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.asin(-max(-1.0, min(1.0, r[2, 0])))
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


def frame_with_z_along(direction: np.ndarray, twist: float) -> np.ndarray:
    """A rotation whose z axis is ``direction``, twisted by ``twist`` [rad] about it."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, direction)
    s, c = float(np.linalg.norm(v)), float(z @ direction)
    base = rotation(v, math.atan2(s, c)) if s > 1e-12 else np.eye(3)
    if s <= 1e-12 and c < 0:
        base = rotation(np.array([1.0, 0.0, 0.0]), math.pi)
    return base @ rotation(z, twist)


def vector(values: object) -> str:
    return " ".join(f"{float(v):.15g}" for v in values)  # type: ignore[attr-defined]


def z_axis_leg(
    prefix: str,
    x: float,
    y: float,
    *,
    knee_limits: tuple[float, float],
    hip_limits: tuple[float, float] = (-1.0, 3.0),
    twists: tuple[float, float, float] = (0.4, -1.1, 2.0),
    mirror: bool = True,
) -> str:
    """One A1-like leg with z-axis joints in rotated frames.

    ``knee_limits`` and ``hip_limits`` are given for a rotation about +body y (A1's convention,
    negative knee = knee backward); a leg whose joint z axis points along -y (the right legs when
    ``mirror``) gets them negated and swapped, as a mirrored URDF would.
    """
    side = 1.0 if y > 0 else -1.0
    flip = -1.0 if (mirror and side < 0) else 1.0
    points = [
        np.array([x, y, 0.0]),
        np.array([x, y + side * 0.08, 0.0]),
        np.array([x, y + side * 0.08, -0.2]),
    ]
    foot = points[2] + np.array([0.0, 0.0, -0.2])
    axes = [flip * BODY_X, flip * BODY_Y, flip * BODY_Y]
    frames = [frame_with_z_along(a, t) for a, t in zip(axes, twists, strict=True)]

    def limits(lo_hi: tuple[float, float]) -> tuple[float, float]:
        lo, hi = lo_hi
        return (lo, hi) if flip > 0 else (-hi, -lo)

    limit_pairs = [limits((-0.8, 0.8)), limits(hip_limits), limits(knee_limits)]
    names = ["hip", "thigh", "calf"]
    parent, parent_frame, parent_point = "base", np.eye(3), np.zeros(3)
    text = ""
    for k in range(3):
        local = parent_frame.T @ frames[k]
        xyz = parent_frame.T @ (points[k] - parent_point)
        lo, hi = limit_pairs[k]
        child = f"{prefix}_{names[k]}"
        text += f"""
  <joint name="{prefix}_{names[k]}_joint" type="revolute">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{vector(xyz)}" rpy="{vector(rpy_of(local))}"/>
    <axis xyz="0 0 1"/>
    <limit lower="{lo:.12g}" upper="{hi:.12g}" effort="30" velocity="20"/>
  </joint>
  <link name="{child}"/>"""
        parent, parent_frame, parent_point = child, frames[k], points[k]
    xyz = parent_frame.T @ (foot - parent_point)
    text += f"""
  <joint name="{prefix}_foot_fixed" type="fixed">
    <parent link="{parent}"/><child link="{prefix}_foot"/>
    <origin xyz="{vector(xyz)}"/>
  </joint>
  <link name="{prefix}_foot">
    <collision><geometry><sphere radius="0.02"/></geometry></collision>
  </link>"""
    return text


def z_axis_robot(
    tmp_path: Path,
    name: str = "zrobot",
    *,
    hind: dict[str, object] | None = None,
    **leg_options: object,
) -> Path:
    """Four :func:`z_axis_leg` legs; ``hind`` overrides options for the hind legs."""
    legs = ""
    for prefix, (x, y) in CORNERS.items():
        options = {**leg_options, **(hind or {})} if x < 0 else leg_options
        legs += z_axis_leg(prefix, x, y, **options)  # type: ignore[arg-type]
    path = tmp_path / f"{name}.urdf"
    path.write_text(
        f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="base"/>{legs}\n</robot>\n'
    )
    return path


def knee_bend(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """(..., 4): -1 knee behind the hip-pitch-to-foot line, +1 in front (body x-z plane)."""
    points = model.joint_positions(q)
    hip, knee, foot = points[..., 1, :], points[..., 2, :], points[..., 3, :]
    line, rel = foot - hip, knee - hip
    return np.sign(line[..., 0] * rel[..., 2] - line[..., 2] * rel[..., 0])


def knee_side(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """(..., 4): the side of the straight leg the knee joint is on, sign(wrap(q2 - q2*))."""
    straight, _ = knee_straight_angles(model.chains)
    return np.sign(np.angle(np.exp(1j * (q[..., 2] - straight))))


def run_gait(model: RobotModel, gait: str, cycles: float = 2.5, **params: object):
    p = GaitParams(gait=gait, body_height=0.3, **params)  # type: ignore[arg-type]
    generator = GaitGenerator(model, p)
    samples = [generator.step() for _ in range(round(cycles * p.cycle_period / generator.dt))]
    q = np.array([s.q[0] for s in samples])
    ok = np.array([s.ok[0] for s in samples])
    return q, ok


# Knee limits about +body y, A1's convention (negative = knee backward):
WIDE = (-2.4, 2.6)  # both bends allowed (centre +0.1: forward); the rule decides
MOSTLY_BACKWARD = (-2.6, 0.35)  # the straight leg is allowed, a forward knee a little
A1_LIKE = (-2.7, -0.9)  # backward only


@pytest.mark.parametrize("knee_limits", [WIDE, MOSTLY_BACKWARD, A1_LIKE], ids=str)
def test_every_leg_keeps_its_knee_bend_on_every_tick_of_every_gait(
    tmp_path: Path, knee_limits: tuple[float, float]
) -> None:
    model = RobotModel.from_urdf(z_axis_robot(tmp_path, knee_limits=knee_limits))
    assert isinstance(model.ik, NumericLegIK)
    expected = np.full(4, -1.0)  # backward, mirrored legs alike
    np.testing.assert_array_equal(model.knee_bends, expected)
    for gait in GAITS:
        q, ok = run_gait(model, gait)
        assert ok.all(), f"{gait}: false IK failures {np.argwhere(~ok)[:3]}"
        bend = knee_bend(model, q)
        wrong = np.argwhere(bend != expected)
        assert wrong.size == 0, f"{gait}: knee flipped at (tick, leg) {wrong[:5].tolist()}"
        sides = knee_side(model, q)
        assert (sides == sides[0]).all()  # the knee joint never passes through straight


def test_hind_knees_forward_when_only_their_limits_allow_it(tmp_path: Path) -> None:
    """An 'X' layout: front knees backward, hind knees forward, chosen from the limits; the
    mirrored legs of each pair agree."""
    hind = {"knee_limits": (0.9, 2.7), "hip_limits": (-3.0, 1.0)}
    path = z_axis_robot(tmp_path, knee_limits=A1_LIKE, hind=hind)
    model = RobotModel.from_urdf(path)
    expected = np.array([-1.0, -1.0, 1.0, 1.0])
    np.testing.assert_array_equal(model.knee_bends, expected)
    for gait in ("trot", "gallop"):
        q, ok = run_gait(model, gait)
        assert ok.all()
        assert (knee_bend(model, q) == expected).all()


def test_the_branch_survives_parameter_changes_and_resets(tmp_path: Path) -> None:
    """Gait switches, stride and height changes, sidewalk, turning on the spot and a reset with
    random oscillators: the generator's warm start never takes a knee across."""
    model = RobotModel.from_urdf(z_axis_robot(tmp_path, knee_limits=WIDE))
    generator = GaitGenerator(model, GaitParams(gait="walk", body_height=0.3))
    changes = [
        dict(gait="trot"),
        dict(gait="pace", stride_length=0.1, stride_height=0.08),
        dict(gait="gallop", body_height=0.25, direction=1.5),
        dict(gait="trot", turn_direction=1, turn_radius=0.0),
        dict(gait="walk", turn_direction=-1, turn_radius=0.4, direction=-2.0),
    ]
    bends = []
    for k, change in enumerate(changes):
        generator.set_params(GaitParams(**{"body_height": 0.3, **change}))  # type: ignore[arg-type]
        if k == 3:
            generator.reset(initial="random", seed=4)
        for _ in range(120):
            sample = generator.step()
            assert sample.ok.all()
            bends.append(knee_bend(model, sample.q[0]))
    assert (np.array(bends) == -1).all()


def test_a_seed_on_the_other_branch_is_brought_back(tmp_path: Path) -> None:
    """Whatever seed a caller passes (here the forward-knee solution itself), the numeric solver
    returns the robot's branch: it never converges onto the other one."""
    model = RobotModel.from_urdf(z_axis_robot(tmp_path, knee_limits=WIDE))
    targets = model.neutral_feet(0.3)
    good = model.ik.solve(targets)
    assert good.ok.all() and (knee_bend(model, good.q) == -1).all()
    # The other solution: each foot stands straight below its hip pitch joint, and every joint
    # angle is 0 for the straight leg pointing down, so negating hip and knee mirrors the leg.
    forward = good.q * np.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(model.forward_kinematics(forward), targets, atol=1e-9)
    assert (knee_bend(model, forward) == 1).all()
    again = model.ik.solve(targets, q_seed=forward)
    assert again.ok.all()
    assert (knee_bend(model, again.q) == -1).all()
    np.testing.assert_allclose(again.q, good.q, atol=1e-6)


def test_out_of_reach_targets_stay_on_the_branch(tmp_path: Path) -> None:
    """A target beyond the leg's reach: the closest point is the straight leg, approached from
    the robot's side, flagged unreachable (and the knee never flips past straight)."""
    model = RobotModel.from_urdf(z_axis_robot(tmp_path, knee_limits=WIDE))
    targets = model.neutral_feet(0.3)
    targets[:, 2] = -0.6
    result = model.ik.solve(targets)
    assert not result.reachable.any()
    assert (knee_bend(model, result.q) <= 0).all()


def test_standard_layout_closed_form_keeps_the_branch_too(tmp_path: Path) -> None:
    """The closed form with knee limits that allow both bends: the backward knee every time, even
    where a hip limit would have made the per-tick fallback pick the forward knee."""
    from test_robot_model import robot_urdf

    text = robot_urdf().replace('lower="-2.7" upper="-0.9"', 'lower="-2.6" upper="2.6"')
    path = tmp_path / "wide.urdf"
    path.write_text(text)
    model = RobotModel.from_urdf(path)
    assert isinstance(model.ik, ClosedFormLegIK)
    np.testing.assert_array_equal(model.knee_bends, -1.0)
    # A foot 0.26 m above the hip: the knee bent backward (q2 < 0 on this robot) needs the hip
    # pitch beyond its 3 rad limit or the leg turned over by the abduction, the forward knee
    # needs neither. The per-tick fallback used to take the forward knee there (the knee
    # swinging through straight in one tick); now the knee stays on its side and the limit
    # violation is reported.
    assert (knee_side(model, model.ik.solve(model.neutral_feet(0.3)).q) == -1).all()
    targets = model.neutral_feet(0.3)
    targets[:, 2] = 0.26
    result = model.ik.solve(targets)
    assert result.reachable.all() and not result.within_limits.any()
    assert (knee_side(model, result.q) == -1).all()
    for gait in GAITS:
        q, ok = run_gait(model, gait)
        assert ok.all() and (knee_bend(model, q) == -1).all()


def test_straight_knee_angle_maximises_the_hip_to_foot_distance(tmp_path: Path) -> None:
    """Against a brute-force scan of the knee angle (joint_positions), on the z-axis robot and
    on the built-in robots."""
    from gaitlab.robot.catalog import load_robot

    models = [RobotModel.from_urdf(z_axis_robot(tmp_path, knee_limits=WIDE))]
    models += [load_robot(name) for name in ("a1", "mini_cheetah")]
    grid = np.linspace(-math.pi, math.pi, 20001)
    for model in models:
        straight, effective = knee_straight_angles(model.chains)
        assert effective.all()
        q = np.zeros((len(grid), 4, 3))
        q[..., 2] = grid[:, None]
        points = model.joint_positions(q)
        reach = np.linalg.norm(points[..., 3, :] - points[..., 1, :], axis=-1)
        best = grid[np.argmax(reach, axis=0)]
        np.testing.assert_allclose(np.angle(np.exp(1j * (best - straight))), 0.0, atol=1e-3)


@pytest.mark.parametrize(
    ("feasible", "expected"),
    [
        ([[1, 1]] * 4, [-1, -1, -1, -1]),  # both work everywhere: backward
        ([[0, 1], [0, 1], [1, 1], [1, 1]], [1, 1, -1, -1]),  # front pair forward only
        ([[1, 1], [0, 1], [1, 0], [1, 0]], [1, 1, -1, -1]),  # the pair agrees on what both can
        ([[1, 0], [0, 1], [1, 1], [0, 0]], [-1, 1, -1, -1]),  # no common bend: each its own
    ],
)
def test_choose_knee_bends_keeps_mirrored_legs_alike(feasible: list, expected: list) -> None:
    from gaitlab.core.kinematics import choose_knee_bends

    np.testing.assert_array_equal(choose_knee_bends(np.array(feasible, dtype=bool)), expected)
