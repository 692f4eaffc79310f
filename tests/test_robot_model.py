"""RobotModel from URDF: leg discovery and naming, geometry, limits, errors, the catalog."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
import yourdfpy

from gaitlab.core.kinematics import ClosedFormLegIK, NumericLegIK
from gaitlab.errors import RobotModelError
from gaitlab.robot.catalog import (
    BUILTIN_ROBOTS,
    DEFAULT_ROBOT,
    load_robot,
    resolve_robot,
)
from gaitlab.robot.model import RobotModel, leg_index_for_corner

RF, LF, RH, LH = range(4)
DATA = Path(pybullet_data.getDataPath())

# Corner of each leg prefix in the synthetic URDF: (x, y) of the hip [m].
CORNERS = {"FL": (0.2, 0.05), "FR": (0.2, -0.05), "HL": (-0.2, 0.05), "HR": (-0.2, -0.05)}


def leg_urdf(
    prefix: str,
    x: float,
    y: float,
    *,
    pitch_axis: str = "0 1 0",
    knee_rpy: str = "0 0 0",
    thigh: float = 0.2,
    shank: float = 0.2,
    knee_mimic: bool = False,
) -> str:
    """One A1-like leg: hip (x) -> thigh (pitch) -> knee -> fixed foot with a sphere."""
    side = 1.0 if y > 0 else -1.0
    mimic = f'<mimic joint="{prefix}_thigh"/>' if knee_mimic else ""
    return f"""
  <joint name="{prefix}_hip" type="revolute">
    <parent link="base"/><child link="{prefix}_hip_link"/>
    <origin xyz="{x} {y} 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.8" upper="0.8" effort="20" velocity="30"/>
  </joint>
  <link name="{prefix}_hip_link">
    <visual><geometry><mesh filename="meshes/not_there.stl"/></geometry></visual>
  </link>
  <joint name="{prefix}_thigh" type="revolute">
    <parent link="{prefix}_hip_link"/><child link="{prefix}_thigh_link"/>
    <origin xyz="0 {side * 0.08} 0"/><axis xyz="{pitch_axis}"/>
    <limit lower="-1.0" upper="3.0" effort="30" velocity="20"/>
  </joint>
  <link name="{prefix}_thigh_link"/>
  <joint name="{prefix}_knee" type="revolute">
    <parent link="{prefix}_thigh_link"/><child link="{prefix}_shank_link"/>
    <origin xyz="0 0 {-thigh}" rpy="{knee_rpy}"/><axis xyz="0 1 0"/>
    <limit lower="-2.7" upper="-0.9" effort="30" velocity="20"/>{mimic}
  </joint>
  <link name="{prefix}_shank_link"/>
  <joint name="{prefix}_foot_fixed" type="fixed">
    <parent link="{prefix}_shank_link"/><child link="{prefix}_foot"/>
    <origin xyz="0 0 {-shank}"/>
  </joint>
  <link name="{prefix}_foot">
    <collision><geometry><sphere radius="0.021"/></geometry></collision>
  </link>"""


def robot_urdf(corners: dict[str, tuple[float, float]] = CORNERS, **leg_options: object) -> str:
    legs = "".join(leg_urdf(p, x, y, **leg_options) for p, (x, y) in corners.items())
    return (
        f'<?xml version="1.0"?>\n<robot name="synthetic">\n  <link name="base"/>{legs}\n</robot>\n'
    )


def write(tmp_path: Path, text: str, name: str = "robot.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- built-ins


@pytest.mark.parametrize(
    ("name", "prefixes", "body", "radius"),
    [
        ("a1", ("FR", "FL", "RR", "RL"), "trunk", 0.02),
        ("aliengo", ("FR", "FL", "RR", "RL"), "trunk", 0.0265),
        ("mini_cheetah", ("fr", "fl", "hr", "hl"), "body", 0.015),
    ],
)
def test_builtin_legs_are_found_and_mapped(
    name: str, prefixes: tuple[str, ...], body: str, radius: float
) -> None:
    model = load_robot(name)
    assert model.urdf_leg_names == prefixes
    assert model.body_link == body
    np.testing.assert_allclose(model.foot_radius, radius)
    for leg, prefix in enumerate(prefixes):
        assert all(prefix in joint for joint in model.joint_names[leg])
        assert prefix in model.foot_links[leg]
    # RF front right, LF front left, RH hind right, LH hind left, from the hip positions.
    hips = model.hip_positions
    assert hips[RF, 0] > 0 and hips[RF, 1] < 0
    assert hips[LF, 0] > 0 and hips[LF, 1] > 0
    assert hips[RH, 0] < 0 and hips[RH, 1] < 0
    assert hips[LH, 0] < 0 and hips[LH, 1] > 0
    assert isinstance(model.ik, ClosedFormLegIK)


def test_a1_geometry_and_limits_match_the_urdf() -> None:
    model = load_robot("a1")
    assert model.joint_names[RF] == ("FR_hip_joint", "FR_upper_joint", "FR_lower_joint")
    assert model.joint_names[LH] == ("RL_hip_joint", "RL_upper_joint", "RL_lower_joint")
    assert model.foot_links == ("FR_toe", "FL_toe", "RR_toe", "RL_toe")
    np.testing.assert_allclose(model.hip_positions[RF], [0.183, -0.047, 0.0])
    np.testing.assert_allclose(model.leg_plane_offset, [-0.08505, 0.08505, -0.08505, 0.08505])
    np.testing.assert_allclose(
        model.joint_lower[RF], [-0.802851455917, -1.0471975512, -2.69653369433]
    )
    np.testing.assert_allclose(
        model.joint_upper[RF], [0.802851455917, 4.18879020479, -0.916297857297]
    )
    np.testing.assert_allclose(model.effort_limits[RF], [20, 55, 55])
    np.testing.assert_allclose(model.velocity_limits[RF], [52.4, 28.6, 28.6])
    np.testing.assert_allclose(model.max_leg_reach, 0.4)
    assert model.hip_length_h == pytest.approx(0.366)
    assert model.foot_width_b == pytest.approx(2 * (0.047 + 0.08505))
    assert model.actuated_joint_names[0] == "FR_hip_joint"
    assert len(model.actuated_joint_names) == 12


def test_continuous_joints_have_infinite_limits() -> None:
    aliengo = load_robot("aliengo")
    assert np.isinf(aliengo.joint_lower[:, 1]).all() and np.isinf(aliengo.joint_upper[:, 1]).all()
    np.testing.assert_allclose(aliengo.joint_lower[:, 2], -2.77507351067)
    np.testing.assert_allclose(aliengo.effort_limits, 44.4)
    cheetah = load_robot("mini_cheetah")
    assert np.isneginf(cheetah.joint_lower).all() and np.isposinf(cheetah.joint_upper).all()
    assert np.isposinf(cheetah.effort_limits).all() and np.isposinf(cheetah.velocity_limits).all()
    # Mini Cheetah's hip and knee axes are -y: still the standard layout.
    np.testing.assert_allclose(cheetah.chains.joint_axes[:, 1], [[0, -1, 0]] * 4)


def test_q_reordering_round_trip_and_meaning() -> None:
    model = load_robot("mini_cheetah")
    q = np.random.default_rng(0).normal(size=(5, 4, 3))
    v = model.q_to_urdf(q)
    assert v.shape == (5, 12)
    np.testing.assert_array_equal(model.q_from_urdf(v), q)
    index = model.actuated_joint_names.index("thigh_hl_to_knee_hl_j")
    np.testing.assert_array_equal(v[:, index], q[:, LH, 2])
    index = model.actuated_joint_names.index("torso_to_abduct_fr_j")
    np.testing.assert_array_equal(v[:, index], q[:, RF, 0])
    assert model.q_to_urdf(q[0]).shape == (12,)
    with pytest.raises(RobotModelError, match="joint values"):
        model.q_from_urdf(np.zeros(11))


@pytest.mark.parametrize("name", sorted(BUILTIN_ROBOTS))
def test_neutral_feet_stand_under_the_hips(name: str) -> None:
    model = load_robot(name)
    height = model.nominal_body_height
    feet = model.neutral_feet(height)
    np.testing.assert_allclose(feet[:, 2], -height + model.foot_radius)
    np.testing.assert_allclose(feet[:, 1], model.hip_positions[:, 1] + model.leg_plane_offset)
    np.testing.assert_allclose(feet[:, 0], model.hip_positions[:, 0])  # no x offsets here
    result = model.ik.solve(feet)
    assert result.reachable.all() and result.within_limits.all()
    np.testing.assert_allclose(result.q[:, 0], 0.0, atol=1e-12)  # no abduction
    # The foot sphere touches the ground plane z = -height of the body origin.
    foot = model.forward_kinematics(result.q)
    np.testing.assert_allclose(foot[:, 2] - model.foot_radius, -height, atol=1e-12)
    model.check_body_height(height)


def test_nominal_height_is_three_quarters_of_the_reach_on_a1() -> None:
    model = load_robot("a1")
    assert model.nominal_body_height == pytest.approx(0.75 * 0.4 + 0.02)


def test_check_body_height_explains_the_problem() -> None:
    model = load_robot("a1")
    with pytest.raises(RobotModelError, match="RF: target out of reach") as info:
        model.check_body_height(0.5)
    assert "LH: target out of reach" in str(info.value) and "0.500 m" in str(info.value)
    with pytest.raises(RobotModelError, match=r"joint FR_lower_joint -?\d\.\d\d rad outside"):
        model.check_body_height(0.405)  # reachable, but the knee would be nearly straight
    with pytest.raises(RobotModelError, match="positive"):
        model.check_body_height(-0.1)
    with pytest.raises(RobotModelError, match="positive"):
        model.check_body_height(float("nan"))


def test_model_is_immutable() -> None:
    model = load_robot("a1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.name = "other"  # type: ignore[misc]
    for array in (model.foot_radius, model.effort_limits, model.hip_positions, model.joint_lower):
        with pytest.raises(ValueError):
            array[0] = 1.0


def test_leg_index_for_corner_is_the_paper_order() -> None:
    assert leg_index_for_corner(front=True, left=False) == RF
    assert leg_index_for_corner(front=True, left=True) == LF
    assert leg_index_for_corner(front=False, left=False) == RH
    assert leg_index_for_corner(front=False, left=True) == LH


# ----------------------------------------------------------------------------- synthetic URDFs


def test_synthetic_urdf_loads_without_its_meshes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The URDF names a mesh that does not exist: yourdfpy would log it if it tried to load it."""
    with caplog.at_level("DEBUG"):
        model = RobotModel.from_urdf(write(tmp_path, robot_urdf()))
    assert not [r for r in caplog.records if "not_there" in r.getMessage()]
    assert model.name == "synthetic"
    assert model.urdf_leg_names == ("FR", "FL", "HR", "HL")
    assert model.body_link == "base"
    np.testing.assert_allclose(model.foot_radius, 0.021)
    assert isinstance(model.ik, ClosedFormLegIK)
    assert RobotModel.from_urdf(write(tmp_path, robot_urdf()), name="mine").name == "mine"


def test_numeric_ik_solves_a_non_standard_urdf(tmp_path: Path) -> None:
    """Tilted hip pitch axis and a rotated knee origin: numeric IK, checked with yourdfpy FK."""
    path = write(tmp_path, robot_urdf(pitch_axis="0 0.98 0.2", knee_rpy="0 0.3 0.1"))
    model = RobotModel.from_urdf(path)
    assert not model.chains.is_standard_layout
    assert isinstance(model.ik, NumericLegIK)
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)

    def feet(q: np.ndarray) -> np.ndarray:
        out = np.empty(q.shape)
        for i, cfg in enumerate(model.q_to_urdf(q)):
            urdf.update_cfg(cfg)
            for leg in range(4):
                out[i, leg] = urdf.get_transform(model.foot_links[leg], "base")[:3, 3]
        return out

    rng = np.random.default_rng(1)
    q_true = np.array([0.0, 0.8, -1.5]) + rng.uniform(-0.4, 0.4, size=(40, 4, 3))
    targets = feet(q_true)
    np.testing.assert_allclose(model.forward_kinematics(q_true), targets, atol=1e-9)
    result = model.ik.solve(targets)  # cold start from the default seed
    assert result.reachable.all()
    assert np.abs(feet(result.q) - targets).max() < 1e-6
    np.testing.assert_allclose(result.q, q_true, atol=1e-5)  # the in-limit branch


def test_a_floating_world_link_above_the_body_is_skipped(tmp_path: Path) -> None:
    world = '<link name="world"/>\n  <joint name="float" type="floating">'
    world += '<parent link="world"/><child link="base"/></joint>\n  <link name="base"/>'
    text = robot_urdf().replace('<link name="base"/>', world, 1)
    model = RobotModel.from_urdf(write(tmp_path, text))
    assert model.body_link == "base"
    assert model.urdf_leg_names == ("FR", "FL", "HR", "HL")


def test_legs_are_classified_from_hip_positions_not_names(tmp_path: Path) -> None:
    """Names that lie: the 'FL' leg sits at the hind right corner."""
    corners = {"FL": (-0.2, -0.05), "FR": (0.2, 0.05), "HL": (0.2, -0.05), "HR": (-0.2, 0.05)}
    model = RobotModel.from_urdf(write(tmp_path, robot_urdf(corners)))
    assert model.urdf_leg_names == ("HL", "FR", "FL", "HR")  # RF, LF, RH, LH


def test_two_legs_on_one_corner_fail(tmp_path: Path) -> None:
    corners = {"FL": (0.2, 0.05), "FR": (0.2, -0.05), "HL": (-0.2, 0.05), "HR": (0.25, 0.06)}
    with pytest.raises(RobotModelError, match="two legs on the same corner"):
        RobotModel.from_urdf(write(tmp_path, robot_urdf(corners)))


def test_three_legs_fail_with_a_count(tmp_path: Path) -> None:
    corners = {k: v for k, v in CORNERS.items() if k != "HR"}
    with pytest.raises(RobotModelError, match=r"found 3 joint chain\(s\).*3 with 3 joints"):
        RobotModel.from_urdf(write(tmp_path, robot_urdf(corners)))


def test_minitaur_is_not_a_3dof_quadruped() -> None:
    with pytest.raises(RobotModelError) as info:
        RobotModel.from_urdf(DATA / "quadruped" / "minitaur.urdf")
    message = str(info.value)
    assert "exactly four legs of three revolute joints" in message
    assert "found 8 joint chain(s)" in message and "0 with 3 joints" in message
    assert "2-DoF [motor_front_rightR_joint, knee_front_rightR_link]" in message


def test_zero_length_link_fails(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="zero-length link.*shank"):
        RobotModel.from_urdf(write(tmp_path, robot_urdf(shank=0.0)))
    with pytest.raises(RobotModelError, match="zero-length link.*thigh"):
        RobotModel.from_urdf(write(tmp_path, robot_urdf(thigh=0.0)))


def test_mimic_joint_in_a_leg_fails(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="mimic"):
        RobotModel.from_urdf(write(tmp_path, robot_urdf(knee_mimic=True)))


def test_missing_and_unparsable_files_fail(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="URDF file not found"):
        RobotModel.from_urdf(tmp_path / "nope.urdf")
    with pytest.raises(RobotModelError, match="not valid XML"):
        RobotModel.from_urdf(write(tmp_path, "this is not xml", "junk.urdf"))
    with pytest.raises(RobotModelError, match="<robot>"):
        RobotModel.from_urdf(write(tmp_path, "<sdf version='1.6'/>", "model.sdf"))
    with pytest.raises(RobotModelError, match="unknown parent link"):
        broken = robot_urdf().replace('<parent link="base"/>', '<parent link="nowhere"/>', 1)
        RobotModel.from_urdf(write(tmp_path, broken, "broken.urdf"))


# ----------------------------------------------------------------------------- catalog


def test_catalog_resolves_builtins_and_paths(tmp_path: Path) -> None:
    assert DEFAULT_ROBOT == "a1"
    for name, relative in BUILTIN_ROBOTS.items():
        assert resolve_robot(name) == (DATA / relative).resolve()
    path = write(tmp_path, robot_urdf())
    assert resolve_robot(str(path)) == path.resolve()
    assert resolve_robot(path) == path.resolve()
    with pytest.raises(RobotModelError, match="a1, aliengo, mini_cheetah"):
        resolve_robot("spot")


def test_load_robot_caches_models(tmp_path: Path) -> None:
    assert load_robot() is load_robot("a1")
    assert load_robot("a1").name == "a1"
    path = write(tmp_path, robot_urdf())
    first = load_robot(path)
    assert load_robot(str(path)) is first
    assert first.urdf_path == path.resolve()
