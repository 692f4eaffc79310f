"""Gait quality measured from the runner's snapshots, on real backends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaitlab.app.quality import QualityRecorder
from gaitlab.app.runner import Runner
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary


def record(backend, model, params, seconds):
    runner = Runner(GaitGenerator(model, params), backend)
    recorder = QualityRecorder(1.0 / backend.dt, has_contacts=backend.has_physics)
    for _ in range(int(seconds / backend.dt)):
        recorder.add(runner.step())
    return recorder


def test_the_kinematic_backend_has_no_wobble_and_no_contacts():
    model = load_robot("a1")
    recorder = record(KinematicBackend(model), model, PresetLibrary().load("trot").params, 4.0)
    m = recorder.measure()
    assert recorder.seconds == pytest.approx(2.0)
    assert m.roll_rms == m.pitch_rms == 0.0 and m.duty_factor is None
    assert m.phase_error < 0.05  # the CPG holds the trot pattern


def test_an_a1_trot_in_pybullet_walks_at_its_no_slip_speed():
    from gaitlab.backends.pybullet_backend import PyBulletBackend

    model = load_robot("a1")
    params = PresetLibrary().load("trot").params
    with PyBulletBackend(model) as backend:
        m = record(backend, model, params, 5.0).measure()
    assert not m.fell
    assert m.speed_ratio == pytest.approx(1.0, abs=0.1)  # measured 1.006
    assert abs(m.speed[1]) < 0.02 and m.roll_rms < 0.02 and m.pitch_rms < 0.02


def test_a_reset_or_a_pause_starts_the_window_afresh():
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    recorder = QualityRecorder(300.0, has_contacts=False)
    for _ in range(900):
        recorder.add(runner.step())
    assert recorder.seconds > 1.0
    runner.reset()
    recorder.add(runner.step())
    assert recorder.seconds == 0.0 and recorder.measure() is None


def test_report_quality_table_shows_measured_values_and_dashes_for_the_rest():
    from gaitlab.app.report import _quality_table

    quality = {
        "speed": [0.241, 0.0],
        "commanded_speed": [0.24, 0.0],
        "speed_ratio": 1.005,
        "yaw_rate": 0.0,
        "roll_rms": math.radians(0.3),
        "pitch_rms": math.radians(0.2),
        "height_rms": 0.0004,
        "foot_slip": None,
        "cost_of_transport": 0.717,
        "duty_factor": [0.6, 0.6, 0.5, 0.5],
        "phase_error": 0.05,
        "fell": False,
    }
    lines = _quality_table("caption", [("trot", quality), ("gallop", None)])
    header = lines[2].split(" | ")
    trot = dict(zip(header, lines[4].split(" | "), strict=True))
    assert trot["speed [m/s]"] == "0.241" and trot["cost of transport"] == "0.717"
    assert trot["roll RMS [deg]"] == "0.3" and trot["foot slip [m/s]"] == "–"
    assert trot["duty factor"] == "0.55" and trot["fell |"] == "no |"
    assert lines[5].count("–") == len(header) - 1


def test_the_window_holds_each_ticks_own_values_oldest_first_after_the_ring_wraps():
    """The recorder keeps snapshots and converts them when measured: the window must equal
    what each tick reported when it ran (copied then, as the recorder once did), in order,
    over the last `seconds` only."""
    from gaitlab.backends.base import quat_to_rpy
    from gaitlab.backends.pybullet_backend import PyBulletBackend

    def at_tick(snap):
        state = snap.state
        return {
            "t": snap.t,
            "base_position": state.base_position.copy(),
            "rpy": quat_to_rpy(state.base_orientation),
            "phase": snap.sample.phase[0].copy(),
            "amplitude": snap.amplitude,
            "foot_contact": state.foot_contact.copy(),
            "foot_velocity": state.foot_velocity.copy(),
            "joint_power": state.joint_power.copy(),
        }

    model = load_robot("a1")
    recorder = QualityRecorder(300.0, seconds=0.6, mass=model.mass)
    with PyBulletBackend(model) as backend:
        runner = Runner(GaitGenerator(model), backend, stand_up_time=0.3)
        runner.run_for(1.0)  # stood up, stride ramped
        ticks = []
        for _ in range(300):  # 1 s: the 0.6 s ring wraps
            snap = runner.step()
            recorder.add(snap)
            ticks.append(at_tick(snap))
        window = recorder.window()
    kept = ticks[-180:]
    assert window is not None and len(window.t) == len(kept)
    for name in kept[0]:
        values = [tick[name] for tick in kept]
        if name == "rpy":  # vectorised: to the last bit or so
            np.testing.assert_allclose(window.rpy, values, rtol=0, atol=1e-15)
        else:
            np.testing.assert_array_equal(getattr(window, name), values, err_msg=name)
    assert window.foot_contact.any() and not window.foot_contact.all()  # a walking robot


def test_rpy_of_many_quaternions_equals_rpy_of_each():
    from gaitlab.backends.base import quat_to_rpy, quat_to_rpy_rows

    rng = np.random.default_rng(3)
    quats = rng.normal(size=(500, 4))
    half = math.sqrt(0.5)
    quats[:2] = [[half, 0.0, half, 0.0], [half, 0.0, -half, 0.0]]  # pitch +-90 deg
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    expected = np.array([quat_to_rpy(q) for q in quats])
    assert np.allclose(quat_to_rpy_rows(quats), expected, rtol=0.0, atol=1e-15)
    assert quat_to_rpy_rows(quats[:2])[:, 1] == pytest.approx([math.pi / 2, -math.pi / 2])
