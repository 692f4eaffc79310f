"""The mapping function (eqs. 6-16): continuity, stance, swing apex, sidewalk, turning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaitlab.core.cpg import CPGCoefficients, HopfNetwork
from gaitlab.core.gaits import gait_offsets
from gaitlab.core.legs import IS_FRONT, IS_LEFT
from gaitlab.core.trajectory import FootTrajectory, base_stride, stride_angles
from gaitlab.errors import ParameterError

H, B = 0.366, 0.264  # hip length and foot width of an A1-like body [m]
IDLE = np.array(
    [[H / 2, -B / 2, -0.25], [H / 2, B / 2, -0.25], [-H / 2, -B / 2, -0.25], [-H / 2, B / 2, -0.25]]
)
DT = 1.0 / 300.0


def trajectory(**kw):
    args = dict(
        stride_length=0.06,
        stride_height=0.06,
        direction=0.0,
        turn_radius=0.5,
        turn_direction=0,
        hip_length=H,
        foot_width=B,
        p_idle=IDLE,
    )
    args.update(kw)
    return FootTrajectory.from_params(**args)


def printed_eq9(phase, s_l):
    """Swing x exactly as printed: -S_L sin(4 phi)/(2 pi) + S_L phi/pi + S_L/2."""
    return -s_l / (2 * math.pi) * np.sin(4 * phase) + s_l * phase / math.pi + s_l / 2


def walk_samples(traj, seconds=2.0, omega_sw=4 * math.pi, beta=2.0):
    coeffs = CPGCoefficients.from_params(
        omega_sw=omega_sw,
        beta=beta,
        alpha=100.0,
        mu=1.0,
        a=100.0,
        eta=1.0,
        offsets=gait_offsets("trot"),
    )
    net = HopfNetwork.on_pattern(gait_offsets("trot"))
    phases = np.array([net.step(DT, coeffs)[0] for _ in range(int(seconds / DT))])
    return phases, traj.feet(phases)  # (T, 4), (T, 4, 3)


def test_no_jump_between_300hz_samples_beyond_what_the_stride_explains():
    s_l, s_h, omega_sw, beta = 0.08, 0.08, 6 * math.pi, 2.0
    phases, feet = walk_samples(trajectory(stride_length=s_l, stride_height=s_h), omega_sw=omega_sw)
    steps = np.linalg.norm(np.diff(feet, axis=0), axis=-1)
    # |dP/dphi| <= sqrt((2 S_L/pi)^2 + (4 S_H/pi)^2); the phase turns at most ~beta omega_sw.
    bound = math.hypot(2 * s_l / math.pi, 4 * s_h / math.pi) * beta * omega_sw * 1.1 * DT
    assert steps.max() < bound
    # The printed eq. 9 jumps by S_L at lift-off: a step far beyond that bound.
    lift = 1e-9
    assert abs(printed_eq9(np.array(lift), s_l) - (-s_l / 2)) > 0.9 * s_l
    x0_at_liftoff, _ = base_stride(np.array([-1e-9, 1e-9]))
    assert abs(x0_at_liftoff[1] - x0_at_liftoff[0]) < 1e-9


def test_stance_is_a_straight_line_on_the_ground_and_swing_rejoins_it():
    phase = np.linspace(-math.pi, 0, 200, endpoint=False)
    x0, z0 = base_stride(phase)
    np.testing.assert_array_equal(z0, 0.0)
    np.testing.assert_allclose(np.diff(x0), np.diff(x0)[0], atol=1e-12)  # constant speed
    assert x0[0] == pytest.approx(0.5) and base_stride(np.array(-1e-12))[0] == pytest.approx(-0.5)
    end_of_swing = base_stride(np.array(math.pi))
    assert end_of_swing[0] == pytest.approx(0.5) and end_of_swing[1] == pytest.approx(
        0.0, abs=1e-12
    )


def test_foot_velocity_vanishes_at_liftoff_and_touchdown():
    eps = 1e-4
    for phi in (0.0 + eps, math.pi - eps):
        (xa, xb), (za, zb) = base_stride(np.array([phi - eps / 2, phi + eps / 2]))
        assert abs(xb - xa) / eps < 1e-3
        assert abs(zb - za) / eps < 1e-3


def test_swing_apex_equals_stride_height():
    traj = trajectory(stride_height=0.05)
    phase = np.linspace(0, math.pi, 2001)[:, None].repeat(4, axis=1)
    z = traj.feet(phase)[..., 2] - IDLE[:, 2]
    assert z.max() == pytest.approx(0.05, abs=1e-12)
    assert np.argmax(z[:, 0]) == 1000  # at phi = pi/2
    assert z.min() >= -1e-15


def test_sidewalk_90_degrees_moves_stance_feet_along_minus_y():
    traj = trajectory(direction=math.pi / 2)
    phase = np.linspace(-math.pi, -0.01, 50)[:, None].repeat(4, axis=1)
    feet = traj.feet(phase)
    d = np.diff(feet, axis=0)
    assert np.all(d[..., 1] < 0)
    np.testing.assert_allclose(d[..., 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(feet[..., 2], np.broadcast_to(IDLE[:, 2], (50, 4)), atol=1e-15)


@pytest.mark.parametrize("d", [1, -1])
@pytest.mark.parametrize("r", [0.0, 0.3, 1.0, 4.0])
def test_turning_strides_are_tangent_to_the_turning_circle(d, r):
    """Eq. 14-15 with the hind legs negated (ERRATA): every stance foot sweeps along the tangent
    of the circle about the turning centre (0, d r), in the sense that yaws the body by d."""
    angles = stride_angles(0.0, r, d, hip_length=H, foot_width=B)[0]
    stride = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # body motion direction per leg
    foot = IDLE[:, :2]
    centre = np.array([0.0, d * r])
    arm = foot - centre
    # Tangent: perpendicular to the radius arm.
    np.testing.assert_allclose(np.sum(stride * arm, axis=-1), 0.0, atol=1e-12)
    # Sense: the body moves counter-clockwise about the centre for d = +1 (z of arm x motion > 0).
    cross = arm[:, 0] * stride[:, 1] - arm[:, 1] * stride[:, 0]
    assert np.all(np.sign(cross) == d)


def test_one_sign_for_all_legs_is_not_tangent():
    """The printed form (no hind-leg negation) fails the tangency the corrected form meets."""
    angles = stride_angles(0.0, 0.5, 1, hip_length=H, foot_width=B)[0]
    printed = np.where(IS_FRONT, angles, -angles)  # undo the hind-leg negation
    stride = np.stack([np.cos(printed), np.sin(printed)], axis=-1)
    arm = IDLE[:, :2] - np.array([0.0, 0.5])
    assert np.abs(np.sum(stride * arm, axis=-1))[~IS_FRONT].min() > 0.05


def test_right_legs_use_gamma_and_left_legs_xi():
    r, d = 0.7, 1
    angles = stride_angles(0.0, r, d, hip_length=H, foot_width=B)[0]
    gamma = math.atan2(H, 2 * r + B)
    xi = math.atan2(H, 2 * r - B)
    expected = np.where(IS_LEFT, xi, gamma) * np.where(IS_FRONT, 1, -1)
    np.testing.assert_allclose(angles, expected)


def test_straight_walk_has_no_rotation_and_batch_broadcasts():
    traj = FootTrajectory.from_params(
        stride_length=np.array([0.02, 0.06, 0.1]),
        stride_height=0.04,
        direction=np.array([0.0, 0.3, -1.0]),
        turn_radius=0.5,
        turn_direction=np.array([0, 1, -1]),
        hip_length=H,
        foot_width=B,
        p_idle=IDLE,
        num_robots=3,
    )
    phase = np.random.default_rng(0).uniform(-math.pi, math.pi, size=(3, 4))
    feet = traj.feet(phase)
    assert feet.shape == (3, 4, 3)
    for k in range(3):
        single = FootTrajectory.from_params(
            stride_length=[0.02, 0.06, 0.1][k],
            stride_height=0.04,
            direction=[0.0, 0.3, -1.0][k],
            turn_radius=0.5,
            turn_direction=[0, 1, -1][k],
            hip_length=H,
            foot_width=B,
            p_idle=IDLE,
        )
        np.testing.assert_allclose(single.feet(phase[k : k + 1])[0], feet[k], atol=1e-15)


def test_bad_mapping_parameters_are_rejected():
    with pytest.raises(ParameterError, match="turn_direction"):
        stride_angles(0.0, 0.5, 2, hip_length=H, foot_width=B)
    with pytest.raises(ParameterError, match="turn_radius"):
        stride_angles(0.0, -1.0, 1, hip_length=H, foot_width=B)
    with pytest.raises(ParameterError, match="stride_length"):
        trajectory(stride_length=float("nan"))
