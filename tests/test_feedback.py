"""Posture and heading feedback (not in the paper): the pure math, the generator hook, the runner.

The pure module is tested with fake attitudes against independent computations (rotation
matrices built here, closed-form steady states); the runner with the kinematic backend and
fakes that report a tilt or no orientation. PyBullet runs are in test_simulation.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gaitlab.app.runner import RunMode, Runner
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.feedback import (
    GAIN_RAMP_TIME,
    HEADING_MAX_ERROR,
    MAX_LEVELLING_RATE,
    MAX_YAW_CORRECTION_ACCEL,
    POSTURE_DEADBAND,
    Attitude,
    BalanceFeedback,
    FootCorrection,
    commanded_yaw_rate,
)
from gaitlab.core.params import GaitParams
from gaitlab.core.trajectory import FootTrajectory
from gaitlab.errors import ParameterError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator

DT = 1.0 / 300.0
ON = GaitParams(posture_gain=0.5, posture_rate_gain=0.025, heading_gain=5.0)


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def level(roll=0.0, pitch=0.0, yaw=0.0, roll_rate=0.0, pitch_rate=0.0):
    return Attitude(roll, pitch, yaw, roll_rate, pitch_rate)


def settle(fb, params, attitude, seconds, **kw):
    out = None
    for _ in range(round(seconds / DT)):
        out = fb.update(params, attitude, **kw)
    return out


# -- the math ---------------------------------------------------------------------------------


def test_body_rates_are_the_world_angular_velocity_in_the_body_frame():
    rng = np.random.default_rng(1)
    for _ in range(50):
        rpy = rng.uniform([-0.8, -0.8, -math.pi], [0.8, 0.8, math.pi])
        w_world = rng.normal(size=3)
        rotation = rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])  # world from body
        expected = rotation.T @ w_world
        att = Attitude.from_measurement(rpy, w_world)
        assert (att.roll, att.pitch, att.yaw) == tuple(rpy)
        assert att.roll_rate == pytest.approx(expected[0], abs=1e-12)
        assert att.pitch_rate == pytest.approx(expected[1], abs=1e-12)


def test_levelling_gives_the_feet_the_heights_they_have_in_the_world():
    """Levelling by the body's own tilt puts each foot (body frame) at the height it has in the
    tilted body's level frame, and leaves x and y alone."""
    rng = np.random.default_rng(2)
    feet = rng.uniform([-0.25, -0.15, -0.32], [0.25, 0.15, -0.2], size=(3, 4, 3))
    tilt = rng.uniform(-0.3, 0.3, size=(3, 2))
    corr = FootCorrection.build(tilt, np.zeros(3), p_idle=feet, stance_time=np.full(3, 0.25))
    out = corr.apply(feet, np.full((3, 4), -1.0))
    for n in range(3):
        world = feet[n] @ (rot_y(tilt[n, 1]) @ rot_x(tilt[n, 0])).T
        np.testing.assert_allclose(out[n, :, 2], world[:, 2], atol=1e-12)
    np.testing.assert_array_equal(out[..., :2], feet[..., :2])


def test_levelling_signs_extend_the_low_legs():
    feet = load_robot("a1").neutral_feet(0.27)[None]
    nose_down = FootCorrection.build(
        np.array([[0.0, 0.1]]), np.zeros(1), p_idle=feet, stance_time=np.array([0.25])
    ).apply(feet, np.full((1, 4), -1.0))
    front = feet[0, :, 0] > 0
    assert (nose_down[0, front, 2] < feet[0, front, 2]).all()  # front legs longer
    assert (nose_down[0, ~front, 2] > feet[0, ~front, 2]).all()
    left_up = FootCorrection.build(
        np.array([[0.1, 0.0]]), np.zeros(1), p_idle=feet, stance_time=np.array([0.25])
    ).apply(feet, np.full((1, 4), -1.0))
    left = feet[0, :, 1] > 0
    assert (left_up[0, left, 2] > feet[0, left, 2]).all()  # left legs shorter
    assert (left_up[0, ~left, 2] < feet[0, ~left, 2]).all()


def test_a_zero_correction_changes_nothing_bit_for_bit():
    feet = np.random.default_rng(3).normal(size=(2, 4, 3))
    corr = FootCorrection.build(np.zeros((2, 2)), np.zeros(2), p_idle=feet, stance_time=np.ones(2))
    assert not corr.levels and not corr.turns
    assert corr.apply(feet, np.zeros((2, 4))) is feet


def test_the_heading_correction_is_a_rigid_yaw_of_the_given_rate(a1):
    p_idle = a1.neutral_feet(0.27)
    stance = math.pi / (4 * math.pi)
    corr = FootCorrection.build(
        np.zeros((1, 2)), np.array([0.3]), p_idle=p_idle[None], stance_time=np.array([stance])
    )
    assert commanded_yaw_rate(corr.stride_delta[0], p_idle, stance) == pytest.approx(0.3)
    # Stance runs from x0 = +1/2 (phase -π) to -1/2 (phase -> 0): the added sweep is the delta.
    start = corr.apply(p_idle[None], np.full((1, 4), -math.pi))
    end = corr.apply(p_idle[None], np.full((1, 4), -1e-12))
    np.testing.assert_allclose(start - end, corr.stride_delta, atol=1e-9)
    # A stance foot fixed on the ground moves at -ω ẑ × p in a body yawing at ω.
    velocity = (end - start) / stance
    expected = -0.3 * np.stack([-p_idle[:, 1], p_idle[:, 0], 0 * p_idle[:, 0]], axis=-1)
    np.testing.assert_allclose(velocity[0], expected, atol=1e-9)


@pytest.mark.parametrize(("d", "r"), [(1, 0.5), (-1, 1.0), (1, 2.0)])
def test_commanded_yaw_rate_of_a_turn_is_speed_over_radius(a1, d, r):
    p = GaitParams(turn_direction=d, turn_radius=r)
    traj = FootTrajectory.from_params(
        stride_length=p.stride_length,
        stride_height=p.stride_height,
        direction=p.direction,
        turn_radius=r,
        turn_direction=d,
        p_idle=a1.neutral_feet(p.body_height),
    )
    stance = math.pi / p.omega_sw
    speed = p.stride_length / stance
    rate = commanded_yaw_rate(traj.stride_vectors[0], traj.p_idle[0], stance)
    assert rate == pytest.approx(d * speed / r, rel=1e-9)


def test_straight_and_sideways_ask_for_no_yaw_exactly(a1):
    for direction in (0.0, 0.7, math.pi / 2):
        traj = FootTrajectory.from_params(
            stride_length=0.08,
            stride_height=0.05,
            direction=direction,
            turn_radius=0.5,
            turn_direction=0,
            p_idle=a1.neutral_feet(0.27),
        )
        assert commanded_yaw_rate(traj.stride_vectors[0], traj.p_idle[0], 0.25) == 0.0


def test_bad_corrections_are_rejected():
    with pytest.raises(ParameterError, match="expected levelling"):
        FootCorrection.build(np.zeros(2), np.zeros(1), p_idle=np.zeros((1, 4, 3)), stance_time=[1])
    with pytest.raises(ParameterError, match="finite"):
        FootCorrection.build(
            np.array([[np.nan, 0.0]]), np.zeros(1), p_idle=np.zeros((1, 4, 3)), stance_time=[1]
        )
    with pytest.raises(ParameterError, match="dt"):
        BalanceFeedback(0.0)


# -- the controller ---------------------------------------------------------------------------


def test_with_every_gain_zero_the_feedback_does_nothing():
    fb = BalanceFeedback(DT)
    out = settle(fb, GaitParams(), level(roll=0.2, pitch=-0.3, yaw=1.0, roll_rate=2.0), 1.0)
    assert out.levelling == (0.0, 0.0) and out.yaw_rate == 0.0
    assert not fb.active


def test_a_static_tilt_settles_at_gain_times_tilt_beyond_the_dead_band():
    fb = BalanceFeedback(DT)
    roll, pitch = math.radians(5.0), math.radians(-3.0)
    out = settle(fb, ON, level(roll=roll, pitch=pitch), 2 * GAIN_RAMP_TIME)
    assert out.levelling[0] == pytest.approx(0.5 * (roll - POSTURE_DEADBAND), rel=1e-9)
    assert out.levelling[1] == pytest.approx(0.5 * (pitch + POSTURE_DEADBAND), rel=1e-9)
    inside = settle(BalanceFeedback(DT), ON, level(roll=0.9 * POSTURE_DEADBAND), 1.0)
    assert inside.levelling == (0.0, 0.0)


def test_the_rate_term_adds_gain_times_rate_and_the_angle_is_bounded():
    params = ON.replace(posture_gain=0.0)
    out = settle(BalanceFeedback(DT), params, level(pitch_rate=1.5), 1.0)
    assert out.levelling[1] == pytest.approx(0.025 * 1.5, rel=1e-9)
    limited = ON.replace(posture_gain=1.5, posture_max_angle=math.radians(10.0))
    out = settle(BalanceFeedback(DT), limited, level(roll=-0.5, pitch=0.5, roll_rate=-9.0), 1.0)
    assert out.levelling == pytest.approx((-math.radians(10.0), math.radians(10.0)))


def test_switching_on_and_off_ramps_without_a_jump():
    fb = BalanceFeedback(DT)
    tilt = level(roll=0.3, pitch=0.3)
    outs = [fb.update(GaitParams(), tilt) for _ in range(30)]
    outs += [fb.update(ON, tilt) for _ in range(300)]
    outs += [fb.update(GaitParams(), tilt) for _ in range(300)]
    angle = np.array([o.levelling for o in outs])
    assert angle[:30].max() == 0.0
    wanted = 0.5 * (0.3 - POSTURE_DEADBAND)
    assert angle[329] == pytest.approx((wanted, wanted))
    # The gains ramp over GAIN_RAMP_TIME, so the angle changes by wanted / ramp time at most.
    steps = np.abs(np.diff(angle, axis=0)).max()
    assert steps <= wanted * DT / GAIN_RAMP_TIME * (1 + 1e-9)
    ramp = [o.gains[0] for o in outs[30:]]
    k = round(GAIN_RAMP_TIME / DT)
    assert ramp[k // 2 - 1] == pytest.approx(0.25) and ramp[k - 1] == pytest.approx(0.5)
    assert outs[-1].levelling == (0.0, 0.0) and not fb.active


def test_a_glitch_moves_the_levelling_at_the_rate_limit_only():
    fb = BalanceFeedback(DT)
    settle(fb, ON, level(), 1.0)
    out = fb.update(ON, level(roll=0.5, roll_rate=50.0))  # one absurd sample
    assert abs(out.levelling[0]) <= MAX_LEVELLING_RATE * DT + 1e-12


def test_heading_hold_turns_back_towards_the_start_heading():
    fb = BalanceFeedback(DT)
    settle(fb, ON, level(yaw=0.0), 1.0)  # the start heading is the reference
    small = settle(fb, ON, level(yaw=math.radians(2.0)), 1.0)
    assert small.heading_error == pytest.approx(math.radians(2.0))
    assert small.yaw_rate == pytest.approx(-5.0 * math.radians(2.0))
    big = settle(fb, ON, level(yaw=math.radians(-20.0)), 1.0)
    assert big.yaw_rate == pytest.approx(ON.heading_max_rate)  # bounded, turning left


def test_heading_hold_keeps_a_drifting_robot_within_disturbance_over_gain():
    """Closed loop on a plant whose yaw rate is the correction plus a constant drift: the
    error settles at drift / k (a P controller's steady state)."""
    fb = BalanceFeedback(DT)
    drift, yaw = 0.05, 0.0  # rad/s
    for _ in range(round(20.0 / DT)):
        out = fb.update(ON, level(yaw=yaw))
        yaw += (drift + out.yaw_rate) * DT
    assert out.heading_error == pytest.approx(drift / ON.heading_gain, rel=1e-3)


def test_the_reference_follows_the_commanded_turn_and_never_winds_up():
    fb = BalanceFeedback(DT)
    rate, yaw = 0.4, 0.0
    for _ in range(round(5.0 / DT)):  # a robot that turns exactly as commanded
        out = fb.update(ON, level(yaw=math.remainder(yaw, 2 * math.pi)), commanded_yaw_rate=rate)
        yaw += rate * DT
    assert abs(out.heading_error) < 1e-3 and abs(out.yaw_rate) < 5e-3
    stuck = settle(BalanceFeedback(DT), ON, level(yaw=0.0), 10.0, commanded_yaw_rate=rate)
    assert stuck.heading_error == pytest.approx(-HEADING_MAX_ERROR)
    assert stuck.yaw_rate == pytest.approx(ON.heading_max_rate)


def test_switching_heading_hold_on_holds_the_heading_the_robot_has():
    fb = BalanceFeedback(DT)
    settle(fb, ON.replace(heading_gain=0.0), level(yaw=0.0), 0.5)
    settle(fb, ON.replace(heading_gain=0.0), level(yaw=0.6), 0.5)  # drifted while off
    outs = [fb.update(ON, level(yaw=0.6)) for _ in range(300)]
    assert max(abs(o.yaw_rate) for o in outs) < 1e-9


def test_the_yaw_correction_is_rate_limited():
    fb = BalanceFeedback(DT)
    fb.update(ON, level(yaw=0.0))
    outs = [fb.update(ON, level(yaw=-0.3)) for _ in range(100)]
    steps = np.abs(np.diff([0.0] + [o.yaw_rate for o in outs]))
    assert steps.max() <= MAX_YAW_CORRECTION_ACCEL * DT + 1e-12


def test_suspended_feedback_fades_out_and_says_why():
    fb = BalanceFeedback(DT)
    settle(fb, ON, level(roll=0.2), 1.0)
    out = settle(fb, ON, level(roll=0.2), 1.0, suspended="no IMU")
    assert out.levelling == (0.0, 0.0) and out.suspended == "no IMU" and not fb.active


# -- the generator ----------------------------------------------------------------------------


def test_the_generator_applies_a_correction_before_the_ik(a1):
    gen = GaitGenerator(a1)
    ref = GaitGenerator(a1)
    corr = FootCorrection.build(
        np.array([[0.05, -0.04]]),
        np.array([0.2]),
        p_idle=gen.prepared.trajectory.p_idle,
        stance_time=np.array([0.25]),
    )
    gen.set_correction(corr)
    for _ in range(50):
        sample, open_loop = gen.step(), ref.step()
    np.testing.assert_allclose(sample.feet, corr.apply(open_loop.feet, open_loop.phase))
    np.testing.assert_allclose(a1.forward_kinematics(sample.q[0]), sample.feet[0], atol=1e-9)
    gen.set_correction(None)
    np.testing.assert_array_equal(gen.step().feet, ref.step().feet)
    with pytest.raises(ParameterError, match="FootCorrection for 1"):
        gen.set_correction(FootCorrection.build(
            np.zeros((2, 2)), np.zeros(2), p_idle=np.zeros((2, 4, 3)), stance_time=np.ones(2)
        ))  # fmt: skip


# -- the runner -------------------------------------------------------------------------------


class _TiltedBackend(KinematicBackend):
    """A kinematic body that reports a constant roll (as if standing on a side slope)."""

    def __init__(self, model, roll):
        super().__init__(model)
        self.wxyz = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])

    def _measure(self, q):
        state = super()._measure(q)
        self._state = dataclasses.replace(state, base_orientation=self.wxyz)
        return self._state


class _NoImuBackend(KinematicBackend):
    """Reports no orientation measurement (a serial robot without IMU)."""

    imu = False

    def _measure(self, q):
        self._state = dataclasses.replace(super()._measure(q), orientation_valid=self.imu)
        return self._state


def test_on_a_level_body_the_feedback_changes_no_target_bit_for_bit(a1):
    open_loop = Runner(GaitGenerator(a1), KinematicBackend(a1))
    closed = Runner(GaitGenerator(a1, ON), KinematicBackend(a1))
    for _ in range(600):
        a, b = open_loop.step(), closed.step()
        np.testing.assert_array_equal(a.q_target, b.q_target)
    assert a.feedback is None and b.feedback is not None and b.feedback.gains == (0.5, 0.025, 5.0)


def test_the_runner_levels_a_tilted_body_and_switches_without_a_jump(a1):
    roll = math.radians(6.0)
    still = GaitParams(stride_length=0.0, stride_height=0.0)  # the feet stay at P_idle
    runner = Runner(GaitGenerator(a1, still), _TiltedBackend(a1, roll))
    snaps = [runner.step() for _ in range(450)]  # stand up, then stand still
    assert snaps[-1].mode == RunMode.RUNNING and snaps[-1].feedback is None
    runner.set_params(still.replace(posture_gain=0.5, posture_rate_gain=0.025))
    snaps += [runner.step() for _ in range(450)]
    feet = a1.forward_kinematics(snaps[-1].q_target)
    expected = 0.5 * (roll - POSTURE_DEADBAND)
    neutral = a1.neutral_feet(0.27)
    world = neutral @ rot_x(expected).T
    np.testing.assert_allclose(feet[:, 2], world[:, 2], atol=1e-6)  # left legs shorter
    q = np.array([s.q_target for s in snaps[449:]])
    speed = np.abs(np.diff(q, axis=0)).max() / DT
    assert speed < 0.3  # rad/s: the levelling (about 0.1 rad at the joints) came in gently
    runner.set_params(still)
    snaps += [runner.step() for _ in range(300)]
    np.testing.assert_allclose(a1.forward_kinematics(snaps[-1].q_target), neutral, atol=1e-9)
    assert snaps[-1].feedback is None and runner.generator.correction is None


def test_feedback_gains_are_refused_without_an_orientation_measurement(a1):
    with pytest.raises(ParameterError, match="posture_gain.*reports no body orientation"):
        Runner(GaitGenerator(a1, ON), _NoImuBackend(a1))
    runner = Runner(GaitGenerator(a1), _NoImuBackend(a1))
    runner.run_for(0.5)
    with pytest.raises(ParameterError, match="heading_gain"):
        runner.set_params(GaitParams(heading_gain=2.0))
    assert runner.params == GaitParams()  # nothing changed
    runner.set_params(GaitParams(stride_length=0.08))  # without feedback: fine
    assert runner.step().params.stride_length == 0.08


def test_a_serial_robot_without_an_imu_refuses_the_feedback(make_emulator, make_backend):
    """The real path: the firmware emulator without a simulated body has no IMU (hobby servos
    alone), so the telemetry has no valid orientation and the gains are refused with the
    reason."""
    emulator = make_emulator()
    backend = make_backend(emulator.device)
    runner = Runner(GaitGenerator(backend.model), backend)
    runner.step()
    assert not runner.latest.state.orientation_valid
    with pytest.raises(ParameterError, match="posture_gain.*reports no body orientation"):
        runner.set_params(ON)
    assert runner.params.posture_gain == 0.0


def test_feedback_fades_out_when_the_orientation_is_lost(a1):
    backend = _NoImuBackend(a1)
    backend.imu = True
    runner = Runner(GaitGenerator(a1, ON), backend)
    runner.run_for(2.0)
    assert runner.latest.feedback.gains == (0.5, 0.025, 5.0)
    backend.imu = False
    snap = runner.run_for(1.0)
    assert snap.mode == RunMode.RUNNING
    assert "feedback suspended" in snap.error and snap.feedback.gains == (0.0, 0.0, 0.0)
    assert runner.generator.correction is None
