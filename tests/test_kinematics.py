"""Leg FK/IK: checked against yourdfpy's own forward kinematics on the built-in robots."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yourdfpy
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gaitlab.core.kinematics import (
    REACH_TOLERANCE,
    ClosedFormLegIK,
    LegChains,
    NumericLegIK,
    _chain_pass,
    forward_kinematics,
    joint_positions,
    make_leg_ik,
)
from gaitlab.core.legs import LEG_NAMES
from gaitlab.errors import GaitlabError, KinematicsError
from gaitlab.robot.catalog import BUILTIN_ROBOTS, load_robot
from gaitlab.robot.model import RobotModel

ROBOTS = sorted(BUILTIN_ROBOTS)
RF, LF, RH, LH = range(4)


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> tuple[RobotModel, yourdfpy.URDF]:
    """A built-in robot and the same URDF loaded by yourdfpy with its scene graph (for FK)."""
    model = load_robot(request.param)
    urdf = yourdfpy.URDF.load(
        str(model.urdf_path),
        load_meshes=False,
        build_scene_graph=True,
        load_collision_meshes=False,
    )
    return model, urdf


def yourdfpy_feet(model: RobotModel, urdf: yourdfpy.URDF, q: np.ndarray) -> np.ndarray:
    """Foot positions (N, 4, 3) [m] in the body frame from yourdfpy's forward kinematics."""
    feet = np.empty(q.shape)
    for i, cfg in enumerate(model.q_to_urdf(q)):
        urdf.update_cfg(cfg)
        for leg in range(4):
            transform = urdf.get_transform(model.foot_links[leg], model.body_link)
            feet[i, leg] = transform[:3, 3]
    return feet


def sample_q(model: RobotModel, rng: np.random.Generator, count: int) -> np.ndarray:
    """Joint angles (count, 4, 3) inside the limits; continuous joints over the whole turn."""
    margin = 1e-3
    lower = np.where(np.isfinite(model.joint_lower), model.joint_lower + margin, -np.pi)
    upper = np.where(np.isfinite(model.joint_upper), model.joint_upper - margin, np.pi)
    return rng.uniform(lower, upper, size=(count, 4, 3))


def test_fk_matches_yourdfpy(robot: tuple[RobotModel, yourdfpy.URDF]) -> None:
    model, urdf = robot
    q = np.random.default_rng(0).uniform(-3.0, 3.0, size=(20, 4, 3))
    np.testing.assert_allclose(
        model.forward_kinematics(q), yourdfpy_feet(model, urdf, q), atol=1e-9
    )


def test_joint_positions_match_yourdfpy_joint_frames(
    robot: tuple[RobotModel, yourdfpy.URDF],
) -> None:
    model, urdf = robot
    q = np.random.default_rng(1).uniform(-2.0, 2.0, size=(5, 4, 3))
    points = model.joint_positions(q)
    assert points.shape == (5, 4, 4, 3)
    for i, cfg in enumerate(model.q_to_urdf(q)):
        urdf.update_cfg(cfg)
        for leg in range(4):
            for joint in range(3):
                child = urdf.joint_map[model.joint_names[leg][joint]].child
                expected = urdf.get_transform(child, model.body_link)[:3, 3]
                np.testing.assert_allclose(points[i, leg, joint], expected, atol=1e-9)
    np.testing.assert_allclose(points[..., 3, :], model.forward_kinematics(q), atol=1e-12)


def test_closed_form_ik_round_trip_through_yourdfpy(
    robot: tuple[RobotModel, yourdfpy.URDF],
) -> None:
    """Targets from yourdfpy FK at random in-limit angles; the IK solution, put back through
    yourdfpy, lands on them, and (as a valid solution exists) is within the limits."""
    model, urdf = robot
    assert isinstance(model.ik, ClosedFormLegIK)
    q_true = sample_q(model, np.random.default_rng(2), 150)
    targets = yourdfpy_feet(model, urdf, q_true)
    result = model.ik.solve(targets)
    assert result.reachable.all()
    assert result.within_limits.all()
    assert result.residual.max() < 1e-9
    reached = yourdfpy_feet(model, urdf, result.q)
    assert np.abs(reached - targets).max() < 1e-6


def test_single_robot_path_matches_batch(robot: tuple[RobotModel, yourdfpy.URDF]) -> None:
    """One robot at a time and a whole batch agree, failures included (the fallback branches
    are chosen per robot)."""
    model, _ = robot
    rng = np.random.default_rng(3)
    feet = model.forward_kinematics(sample_q(model, rng, 60))
    targets = feet + rng.normal(0.0, 0.08, feet.shape)  # many out of reach or out of limits
    batch = model.ik.solve(targets)
    assert not batch.reachable.all() and batch.reachable.any()
    for i, target in enumerate(targets):
        single = model.ik.solve(target)
        np.testing.assert_allclose(single.q, batch.q[i], atol=1e-12)
        np.testing.assert_array_equal(single.within_limits, batch.within_limits[i])
        np.testing.assert_array_equal(single.reachable, batch.reachable[i])
        np.testing.assert_allclose(single.residual, batch.residual[i], atol=1e-12)


def test_residual_is_distance_from_fk(robot: tuple[RobotModel, yourdfpy.URDF]) -> None:
    model, _ = robot
    rng = np.random.default_rng(4)
    targets = model.hip_positions + rng.uniform(-0.7, 0.7, size=(300, 4, 3))
    result = model.ik.solve(targets)
    assert np.isfinite(result.q).all()
    distance = np.linalg.norm(model.forward_kinematics(result.q) - targets, axis=-1)
    np.testing.assert_allclose(result.residual, distance, atol=1e-9)
    np.testing.assert_array_equal(result.reachable, distance < REACH_TOLERANCE)


def test_batch_shapes(robot: tuple[RobotModel, yourdfpy.URDF]) -> None:
    model, _ = robot
    targets = model.neutral_feet(model.nominal_body_height)
    grid = np.broadcast_to(targets, (2, 3, 4, 3)) + np.linspace(-0.03, 0.03, 6).reshape(2, 3, 1, 1)
    result = model.ik.solve(grid)
    assert result.q.shape == (2, 3, 4, 3)
    assert (
        result.reachable.shape == result.within_limits.shape == result.residual.shape == (2, 3, 4)
    )
    flat = model.ik.solve(grid.reshape(6, 4, 3))
    np.testing.assert_allclose(result.q.reshape(6, 4, 3), flat.q)
    one = model.ik.solve(grid[1, 2])
    np.testing.assert_allclose(one.q, result.q[1, 2], atol=1e-12)
    assert model.forward_kinematics(result.q).shape == (2, 3, 4, 3)


def test_large_batch_is_solved_in_blocks_consistently() -> None:
    model = load_robot("a1")
    rng = np.random.default_rng(5)
    targets = model.neutral_feet(0.3) + rng.uniform(-0.08, 0.08, size=(5000, 4, 3))
    result = model.ik.solve(targets)
    assert result.q.shape == (5000, 4, 3)
    tail = model.ik.solve(targets[-7:])
    np.testing.assert_allclose(result.q[-7:], tail.q, atol=1e-12)
    np.testing.assert_array_equal(result.within_limits[-7:], tail.within_limits)
    reached = np.linalg.norm(model.forward_kinematics(result.q) - targets, axis=-1)
    np.testing.assert_allclose(result.residual, reached, atol=1e-9)


def knee_behind_hip_foot_line(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """(..., 4) True where the knee lies behind the hip-pitch-to-foot line (sagittal x-z)."""
    points = model.joint_positions(q)
    hip, knee, foot = points[..., 1, :], points[..., 2, :], points[..., 3, :]
    line, rel = foot - hip, knee - hip
    return line[..., 0] * rel[..., 2] - line[..., 2] * rel[..., 0] < 0


@pytest.mark.parametrize("name", ROBOTS)
def test_knee_points_backward_for_every_leg(name: str) -> None:
    model = load_robot(name)
    rng = np.random.default_rng(6)
    targets = model.neutral_feet(model.nominal_body_height) + rng.uniform(-0.06, 0.06, (50, 4, 3))
    result = model.ik.solve(targets)
    assert result.reachable.all()
    assert knee_behind_hip_foot_line(model, result.q).all()


def test_knee_branch_follows_the_limits() -> None:
    """A1's knee limits only allow a backward knee: forward-knee inputs come back mirrored."""
    model = load_robot("a1")
    q_forward = np.tile([0.1, -0.2, 1.2], (4, 1))  # knee bent the wrong way (+1.2 rad)
    result = model.ik.solve(model.forward_kinematics(q_forward))
    assert result.reachable.all() and result.within_limits.all()
    assert (result.q[:, 2] < 0).all()


def test_foot_above_the_abduction_axis_uses_the_mirrored_branch() -> None:
    """A1 hip pitch reaches 4.19 rad (thigh up): a foot above the hip is solved in limits."""
    model = load_robot("a1")
    q_up = np.tile([0.2, 3.6, -1.2], (4, 1))
    targets = model.forward_kinematics(q_up)
    assert (targets[:, 2] > model.hip_positions[:, 2]).all()
    result = model.ik.solve(targets)
    assert result.reachable.all() and result.within_limits.all()
    np.testing.assert_allclose(result.q, q_up, atol=1e-9)


def test_target_out_of_reach_is_flagged_not_clipped() -> None:
    model = load_robot("a1")
    targets = model.neutral_feet(0.3)
    targets[RF, 2] = -0.6  # 0.6 m below the hip, the leg spans 0.4 m
    result = model.ik.solve(targets)
    assert not result.reachable[RF] and result.reachable[[LF, RH, LH]].all()
    assert np.isfinite(result.q).all()
    # The leg stretched straight down toward the target: 0.6 m from the hip pitch joint, the
    # thigh and shank span 0.4 m.
    assert result.residual[RF] == pytest.approx(0.2, abs=1e-9)
    foot = model.forward_kinematics(result.q)[RF]
    assert np.linalg.norm(foot - targets[RF]) == pytest.approx(result.residual[RF])
    assert result.q[RF, 2] == pytest.approx(0.0, abs=1e-9)  # straight knee, outside its limits
    assert not result.within_limits[RF]
    messages = result.describe_failures()
    assert any(m.startswith("RF: target out of reach") and "max 0.409 m" in m for m in messages)
    assert not any(m.startswith(("LF", "RH", "LH")) for m in messages)


def test_target_inside_the_hip_is_flagged() -> None:
    model = load_robot("a1")
    targets = model.neutral_feet(0.3)
    targets[LH] = model.hip_positions[LH]  # on the abduction axis, inside the leg's offset
    result = model.ik.solve(targets)
    assert not result.reachable[LH]
    assert np.isfinite(result.q).all()
    assert result.residual[LH] > 0.05
    messages = result.describe_failures()
    assert any(m.startswith("LH: target too close to the hip") for m in messages)


def test_target_on_the_hip_pitch_axis_stays_finite() -> None:
    """A1's thigh and shank are equally long: folding the knee fully reaches the hip pitch
    joint itself, a degenerate case for the hip angle (no NaN, knee far outside its limits)."""
    model = load_robot("a1")
    targets = model.joint_positions(np.zeros((4, 3)))[:, 1]
    result = model.ik.solve(targets)
    assert np.isfinite(result.q).all()
    assert result.reachable.all() and not result.within_limits.any()
    np.testing.assert_allclose(np.abs(result.q[:, 2]), np.pi, atol=1e-6)


def test_knee_outside_limits_is_flagged_with_the_angle() -> None:
    """A nearly straight leg needs the A1 knee at about -0.3 rad, beyond its -0.92 rad limit."""
    model = load_robot("a1")
    targets = model.neutral_feet(0.0)
    targets[:, 2] = -0.395
    result = model.ik.solve(targets)
    assert result.reachable.all()
    assert not result.within_limits.any()
    knee = result.q[RH, 2]
    assert -0.92 < knee < 0
    messages = result.describe_failures()
    assert f"RH: knee joint {knee:.2f} rad outside [-2.70, -0.92]" in messages
    named = result.describe_failures(model.joint_names)
    assert any(m.startswith("RH: joint RR_lower_joint") for m in named)


def test_describe_failures_needs_a_single_robot() -> None:
    model = load_robot("a1")
    result = model.ik.solve(np.broadcast_to(model.neutral_feet(0.3), (2, 4, 3)))
    with pytest.raises(KinematicsError, match="single-robot"):
        result.describe_failures()
    assert model.ik.solve(model.neutral_feet(0.3)).describe_failures() == []


@pytest.mark.parametrize("shape", [(4, 3), (3, 4, 3)])
def test_non_finite_targets_raise(shape: tuple[int, ...]) -> None:
    model = load_robot("a1")
    targets = np.broadcast_to(model.neutral_feet(0.3), shape).copy()
    targets[..., 0, 1] = np.nan
    with pytest.raises(KinematicsError, match="NaN"):
        model.ik.solve(targets)
    with pytest.raises(KinematicsError, match="shape"):
        model.ik.solve(np.zeros((4, 2)))


def test_numeric_ik_agrees_with_closed_form_on_a1() -> None:
    model = load_robot("a1")
    numeric = NumericLegIK(model.chains)
    rng = np.random.default_rng(7)
    targets = model.neutral_feet(0.3) + rng.uniform(-0.08, 0.08, size=(40, 4, 3))
    closed = model.ik.solve(targets)
    assert closed.reachable.all()
    seed = closed.q + rng.uniform(-0.15, 0.15, closed.q.shape)
    result = numeric.solve(targets, q_seed=seed)
    assert result.reachable.all()
    assert result.residual.max() < 1e-9
    np.testing.assert_allclose(result.q, closed.q, atol=1e-6)
    np.testing.assert_array_equal(result.within_limits, closed.within_limits)
    # Cold start (default seed: range centres) finds the same in-limit solutions.
    cold = numeric.solve(targets)
    assert cold.reachable.all()
    np.testing.assert_allclose(cold.q, closed.q, atol=1e-6)


def test_numeric_ik_unreachable_gives_closest_point() -> None:
    model = load_robot("a1")
    numeric = NumericLegIK(model.chains)
    targets = model.neutral_feet(0.3)
    targets[RF, 2] = -0.6
    result = numeric.solve(targets)
    closed = model.ik.solve(targets)
    assert not result.reachable[RF] and result.reachable[[LF, RH, LH]].all()
    assert np.isfinite(result.q).all()
    # A least-squares minimum: at least as close as the closed form's in-plane stretch (which
    # keeps the foot in the plane of the leg through the target).
    assert result.residual[RF] <= closed.residual[RF] + 1e-9
    assert result.residual[RF] > closed.residual[RF] - 0.01
    assert result.describe_failures()[0].startswith("RF: target out of reach")


def test_jacobian_matches_finite_differences() -> None:
    model = load_robot("mini_cheetah")
    q = np.random.default_rng(8).uniform(-2, 2, size=(3, 4, 3))
    foot, jac, _ = _chain_pass(model.chains, q, jacobian=True)
    eps = 1e-6
    for joint in range(3):
        step = np.zeros_like(q)
        step[..., joint] = eps
        numeric = (
            forward_kinematics(model.chains, q + step) - forward_kinematics(model.chains, q - step)
        ) / (2 * eps)
        np.testing.assert_allclose(jac[..., joint, :], numeric, atol=1e-8)
    np.testing.assert_allclose(foot, model.forward_kinematics(q))


@settings(max_examples=60, deadline=None)
@given(
    unit=arrays(np.float64, (4, 3), elements=st.floats(0.001, 0.999)),
    name=st.sampled_from(ROBOTS),
)
def test_ik_inverts_fk_within_limits(unit: np.ndarray, name: str) -> None:
    """Property: for in-limit angles, IK(FK(q)) reaches FK(q) within the limits."""
    model = load_robot(name)
    lower = np.where(np.isfinite(model.joint_lower), model.joint_lower, -np.pi)
    upper = np.where(np.isfinite(model.joint_upper), model.joint_upper, np.pi)
    q = lower + unit * (upper - lower)
    targets = model.forward_kinematics(q)
    result = model.ik.solve(targets)
    assert result.reachable.all() and result.within_limits.all()
    # 1e-8, not 1e-12: at the straight-leg singularity the knee angle is ill-conditioned.
    assert np.abs(model.forward_kinematics(result.q) - targets).max() < 1e-8


def a1_like_chains(**changes: np.ndarray) -> dict[str, np.ndarray]:
    model = load_robot("a1")
    fields = {
        "joint_origins": np.array(model.chains.joint_origins),
        "joint_axes": np.array(model.chains.joint_axes),
        "foot_offset": np.array(model.chains.foot_offset),
        "lower": np.array(model.chains.lower),
        "upper": np.array(model.chains.upper),
    }
    fields.update(changes)
    return fields


def test_leg_chains_validate_their_arrays() -> None:
    good = a1_like_chains()
    with pytest.raises(KinematicsError, match="joint_axes must have shape"):
        LegChains(**{**good, "joint_axes": np.zeros((4, 3))})
    bad = good["foot_offset"].copy()
    bad[0, 0] = np.nan
    with pytest.raises(KinematicsError, match="foot_offset contains non-finite"):
        LegChains(**{**good, "foot_offset": bad})
    with pytest.raises(KinematicsError, match="zero axis"):
        LegChains(**{**good, "joint_axes": np.zeros((4, 3, 3))})
    with pytest.raises(KinematicsError, match="lower limit"):
        LegChains(**{**good, "lower": good["upper"] + 1.0})
    assert issubclass(KinematicsError, GaitlabError)


def test_leg_chains_are_read_only_and_normalise_axes() -> None:
    axes = a1_like_chains()["joint_axes"] * 3.0
    chains = LegChains(**a1_like_chains(joint_axes=axes))
    np.testing.assert_allclose(np.linalg.norm(chains.joint_axes, axis=-1), 1.0)
    with pytest.raises(ValueError):
        chains.foot_offset[0, 0] = 1.0
    assert axes[0, 0, 0] == 3.0  # the caller's array is untouched


def test_standard_layout_detection_picks_the_solver() -> None:
    chains = LegChains(**a1_like_chains())
    assert chains.is_standard_layout
    assert isinstance(make_leg_ik(chains), ClosedFormLegIK)
    axes = a1_like_chains()["joint_axes"]
    axes[:, 1] = [0.0, np.cos(0.2), np.sin(0.2)]  # tilted hip pitch axis
    tilted = LegChains(**a1_like_chains(joint_axes=axes))
    assert not tilted.is_standard_layout
    assert isinstance(make_leg_ik(tilted), NumericLegIK)
    with pytest.raises(KinematicsError, match="standard layout"):
        ClosedFormLegIK(tilted)


def test_numeric_ik_on_a_tilted_chain() -> None:
    """Numeric IK inverts the FK of a non-standard chain (hip axis tilted, knee origin rotated)."""
    fields = a1_like_chains()
    fields["joint_axes"][:, 1] = [0.0, np.cos(0.2), np.sin(0.2)]
    c, s = np.cos(0.3), np.sin(0.3)
    fields["joint_origins"][:, 2, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    chains = LegChains(**fields)
    solver = make_leg_ik(chains)
    rng = np.random.default_rng(9)
    q = np.array([0.0, 0.8, -1.6]) + rng.uniform(-0.4, 0.4, size=(50, 4, 3))
    targets = forward_kinematics(chains, q)
    result = solver.solve(targets)
    assert result.reachable.all()
    assert np.abs(forward_kinematics(chains, result.q) - targets).max() < 1e-6
    warm = solver.solve(targets, q_seed=q + 0.05)
    np.testing.assert_allclose(warm.q, q, atol=1e-6)
    with pytest.raises(KinematicsError, match="q_seed shape"):
        solver.solve(targets, q_seed=np.zeros((3, 4, 3)))


def test_joint_positions_start_at_the_hips() -> None:
    model = load_robot("aliengo")
    points = joint_positions(model.chains, np.zeros((4, 3)))
    np.testing.assert_allclose(points[:, 0], model.hip_positions)
    assert LEG_NAMES == ("RF", "LF", "RH", "LH")


def test_kinematics_module_does_not_import_robot_libraries() -> None:
    code = (
        "import sys, gaitlab.core.kinematics; "
        "bad = [m for m in ('yourdfpy', 'pybullet', 'pybullet_data', 'viser', 'trimesh') "
        "if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
