"""Gait-quality metrics on constructed motions whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaitlab.core.gaits import gait_offsets
from gaitlab.core.metrics import MotionWindow, commanded_velocity, measure_quality
from gaitlab.core.params import GaitParams

RATE = 300.0


def window(
    seconds=2.0, *, position=None, rpy=None, params=None, amplitude=1.0, **kw
) -> MotionWindow:
    t = np.arange(int(seconds * RATE)) / RATE
    n = len(t)
    return MotionWindow(
        t=t,
        base_position=np.zeros((n, 3)) if position is None else position(t),
        rpy=np.zeros((n, 3)) if rpy is None else rpy(t),
        phase=np.zeros((n, 4)),
        amplitude=np.full(n, amplitude),
        params=params or GaitParams(),
        **kw,
    )


def test_standing_still_has_no_speed_slip_or_wobble():
    n = int(2.0 * RATE)
    m = measure_quality(
        window(
            position=lambda t: np.tile([0.0, 0.0, 0.27], (len(t), 1)),
            foot_contact=np.ones((n, 4), dtype=bool),
            foot_velocity=np.zeros((n, 4, 3)),
        )
    )
    assert m.speed == (0.0, 0.0) and m.yaw_rate == pytest.approx(0.0, abs=1e-12)
    assert m.foot_slip == 0.0 and m.roll_rms == m.pitch_rms == 0.0
    assert m.height_rms == pytest.approx(0.0, abs=1e-12)
    assert m.duty_factor == (1.0, 1.0, 1.0, 1.0)


@pytest.mark.parametrize("yaw", [0.0, 0.5, -2.5])
def test_speed_is_measured_in_the_heading_frame(yaw):
    v = np.array([0.3, -0.1])  # forward and to the right, in the heading frame
    world = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]) @ v

    def position(t):
        return np.column_stack([world[0] * t, world[1] * t, np.full_like(t, 0.27)])

    m = measure_quality(window(position=position, rpy=lambda t: np.tile([0, 0, yaw], (len(t), 1))))
    assert m.speed == pytest.approx(tuple(v), abs=1e-12)


def test_a_circle_gives_the_forward_speed_and_the_yaw_rate_of_its_radius():
    radius, v = 0.8, 0.25
    omega = v / radius

    def position(t):
        a = omega * t
        return np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a)), 0.27 + 0 * t])

    def rpy(t):
        return np.column_stack([0 * t, 0 * t, omega * t])

    params = GaitParams(turn_direction=1, turn_radius=radius)
    m = measure_quality(window(seconds=6.0, position=position, rpy=rpy, params=params))
    assert m.speed[0] == pytest.approx(v, rel=1e-4) and abs(m.speed[1]) < 1e-4
    assert m.yaw_rate == pytest.approx(omega, rel=1e-9)
    implied = np.linalg.norm(m.commanded_speed) / radius
    assert m.yaw_rate_error == pytest.approx(omega - implied, abs=1e-9)


def test_commanded_speed_is_the_no_slip_stride_per_stance_time():
    p = GaitParams(stride_length=0.08, direction=math.radians(90))
    v = commanded_velocity(p, amplitude=0.5)
    expected = 0.5 * 0.08 / (p.duty_factor * p.cycle_period)
    assert v == pytest.approx([0.0, expected], abs=1e-12)
    # A body that walks exactly that fast has speed ratio 1 and no speed error.
    m = measure_quality(
        window(
            position=lambda t: np.column_stack([0 * t, expected * t, 0.27 + 0 * t]),
            params=p,
            amplitude=0.5,
        )
    )
    assert m.speed_ratio == pytest.approx(1.0, rel=1e-9)
    assert m.speed_error == pytest.approx(0.0, abs=1e-9)


def test_attitude_and_height_rms_are_about_the_window_mean():
    amplitude = 0.05

    def rpy(t):
        wave = amplitude * np.sin(2 * np.pi * 2.0 * t)
        return np.column_stack([0.1 + wave, -0.2 + 2 * wave, 0 * t])

    def position(t):
        return np.column_stack([0 * t, 0 * t, 0.27 + 0.01 * np.sin(2 * np.pi * 2.0 * t)])

    m = measure_quality(window(seconds=2.0, rpy=rpy, position=position))
    assert m.roll_rms == pytest.approx(amplitude / math.sqrt(2), rel=1e-3)
    assert m.pitch_rms == pytest.approx(2 * amplitude / math.sqrt(2), rel=1e-3)
    assert m.height_rms == pytest.approx(0.01 / math.sqrt(2), rel=1e-3)


def test_cost_of_transport_is_positive_work_over_weight_times_distance():
    n = 600
    power = np.zeros((n, 12))
    power[:, 0] = 20.0  # 20 W of positive work...
    power[:, 1] = -50.0  # ...and braking, which costs nothing here (no regeneration counted)
    m = measure_quality(
        window(
            position=lambda t: np.column_stack([0.5 * t, 0 * t, 0.27 + 0 * t]),
            joint_power=power,
            mass=12.0,
        )
    )
    seconds = (n - 1) / RATE
    assert m.cost_of_transport == pytest.approx(20.0 * seconds / (12.0 * 9.81 * 0.5 * seconds))


def test_unmeasured_quantities_are_none_not_guessed():
    m = measure_quality(window())
    assert m.foot_slip is None and m.cost_of_transport is None and m.duty_factor is None
    doc = m.as_dict()
    assert doc["foot_slip"] is None and isinstance(doc["speed"], list)


def _phases(gait: str, t: np.ndarray, shift: float = 0.0) -> np.ndarray:
    """Oscillator phases of a gait at 2 Hz (eq. 5's range: lift-off where the phase crosses 0
    upwards), leg RF shifted by ``shift``."""
    offsets = gait_offsets(gait).copy()
    offsets[0] += shift
    return np.angle(np.exp(1j * (2 * np.pi * 2.0 * t[:, None] + offsets)))


@pytest.mark.parametrize("gait", ["walk", "trot", "pace", "gallop"])
def test_phase_error_is_zero_for_the_pattern_and_the_shift_of_a_shifted_leg(gait):
    t = np.arange(int(3.0 * RATE)) / RATE
    p = GaitParams(gait=gait)

    def measured(shift):
        w = window(seconds=3.0, params=p)
        return measure_quality(
            MotionWindow(**{**w.__dict__, "phase": _phases(gait, t, shift)})
        ).phase_error

    assert measured(0.0) < 1e-9
    assert measured(0.4) == pytest.approx(0.4, abs=1e-6)


def test_duty_factor_comes_from_contacts_with_landing_bounces_removed():
    t = np.arange(int(3.0 * RATE)) / RATE
    p = GaitParams(gait="trot", beta=1.5)  # duty 0.6
    phase = (2 * np.pi * t[:, None] / p.cycle_period + np.zeros(4)) % (2 * np.pi)
    contact = phase >= 2 * np.pi * (1 - p.duty_factor)
    bounced = contact.copy()
    landing = np.flatnonzero(~contact[:-1, 0] & contact[1:, 0]) + 1
    for k in landing:  # 5 ms off the ground just after each touchdown
        bounced[k + 3 : k + 5, 0] = False
    m = measure_quality(window(seconds=3.0, params=p, foot_contact=bounced))
    clean = measure_quality(window(seconds=3.0, params=p, foot_contact=contact))
    assert m.duty_factor == clean.duty_factor  # the bounces did not count
    assert m.duty_factor == pytest.approx((p.duty_factor,) * 4, abs=0.03)  # partial cycles
