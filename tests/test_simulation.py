"""Walking the robot in PyBullet through the runner, and the experiment command."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from gaitlab.app.experiments import BALANCE_GAINS
from gaitlab.app.recording import record
from gaitlab.app.runner import RunMode, Runner
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.backends.pybullet_backend import PyBulletBackend
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


@pytest.fixture(scope="module")
def trot():
    return PresetLibrary().load("trot").params


def walk(model, params, seconds, schedule=()):
    """Stand up, then walk ``seconds``; ``schedule`` holds (time, params) changes."""
    return record(
        model, [(0.0, params), *schedule], seconds, backend_factory=lambda m: PyBulletBackend(m)
    )


def test_trot_walks_forward_without_falling(a1, trot):
    rec = walk(a1, trot, 3.0)
    d = rec.position[-1] - rec.position[0]
    assert not rec.fell
    assert d[0] > 0.4  # ~0.23 m/s (the no-slip limit is 0.24 m/s)
    assert abs(d[1]) < 0.15 and abs(math.degrees(rec.rpy[-1, 2] - rec.rpy[0, 2])) < 15
    # Diagonal pairs share their contacts most of the time.
    c = rec.contact[rec.t > 1.0]
    assert np.mean(c[:, 0] == c[:, 3]) > 0.7 and np.mean(c[:, 1] == c[:, 2]) > 0.7


@pytest.mark.parametrize("degrees", [90.0, -90.0])
def test_sidewalk_moves_sideways(a1, trot, degrees):
    rec = walk(a1, trot.replace(direction=math.radians(degrees)), 3.0)
    d = rec.position[-1] - rec.position[0]
    assert not rec.fell
    assert np.sign(d[1]) == np.sign(degrees) and abs(d[1]) > 0.4
    assert abs(d[1]) > 3 * abs(d[0])


@pytest.mark.parametrize("d", [1, -1])
def test_turn_direction_sets_the_sign_of_yaw(a1, trot, d):
    rec = walk(a1, trot.replace(turn_direction=d, turn_radius=0.5), 3.0)
    yaw = math.degrees(rec.rpy[-1, 2] - rec.rpy[0, 2])
    assert not rec.fell
    assert np.sign(yaw) == d and abs(yaw) > 30  # d = +1: counter-clockwise seen from above


def test_gait_switch_while_walking_does_not_fall(a1, trot):
    walk_params = PresetLibrary().load("walk").params
    rec = walk(a1, walk_params, 4.0, schedule=[(1.5, trot)])
    assert not rec.fell
    assert rec.position[-1, 0] - rec.position[0, 0] > 0.3


def test_stand_up_ends_at_the_requested_body_height(a1):
    for height in (0.25, 0.30):
        backend = PyBulletBackend(a1)
        runner = Runner(GaitGenerator(a1, GaitParams(body_height=height)), backend)
        z = []
        for _ in range(450):  # 1 s stand-up, then 0.5 s of the stride ramp
            snap = runner.step()
            z.append(snap.state.base_position[2])
        backend.close()
        assert snap.mode == RunMode.RUNNING and snap.fall is None
        assert z[299] == pytest.approx(height, abs=0.01)
        assert np.min(z) > 0.7 * height - 0.01  # no drop
        assert np.max(z) < height + 0.015  # no jump


def test_same_inputs_give_the_same_run(a1, trot):
    a = walk(a1, trot.replace(gait="walk"), 1.0)
    b = walk(a1, trot.replace(gait="walk"), 1.0)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.phase, b.phase)
    r1 = record(a1, [(0.0, trot)], 0.5, backend_factory=PyBulletBackend, initial="random", seed=7)
    r2 = record(a1, [(0.0, trot)], 0.5, backend_factory=PyBulletBackend, initial="random", seed=7)
    np.testing.assert_array_equal(r1.phase, r2.phase)


@pytest.fixture(params=["kinematic", "sim"])
def backend(request, a1):
    b = KinematicBackend(a1) if request.param == "kinematic" else PyBulletBackend(a1)
    yield b
    b.close()


def test_backends_share_one_interface(backend, a1):
    q0 = a1.ik.solve(a1.neutral_feet(0.27)).q
    state = backend.reset(q0, base_height=0.27)
    np.testing.assert_allclose(state.q, q0, atol=1e-6)
    np.testing.assert_allclose(state.base_position, [0, 0, 0.27], atol=1e-6)
    assert state.base_orientation.shape == (4,)
    assert np.linalg.norm(state.base_orientation) == pytest.approx(1.0)
    t0 = state.t
    for _ in range(30):
        state = backend.step(q0)
    assert state.t == pytest.approx(t0 + 30 * backend.dt)
    assert state.q.shape == (4, 3) and state.foot_contact.shape == (4,)
    assert state.foot_contact.all() and not state.body_contact
    np.testing.assert_allclose(state.q, q0, atol=5e-3)
    with pytest.raises(Exception, match="NaN"):
        backend.step(np.full((4, 3), np.nan))
    runner = Runner(GaitGenerator(a1), backend)
    snap = runner.run_for(1.6)
    assert snap.mode == RunMode.RUNNING and snap.fall is None


def test_experiment_gaits_writes_metrics_and_plots(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "gaits"
    r = subprocess.run(
        [sys.executable, "-m", "gaitlab.app.cli", "experiment", "gaits", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["robot"] == "a1" and doc["control_rate_hz"] == 300
    assert doc["backend"]["name"] == "pybullet" and "ground_friction" in doc["backend"]
    metrics = doc["results"]["metrics"]
    assert set(metrics) == {"walk", "trot", "pace", "gallop"}
    for m in metrics.values():
        for key in ("distance_x", "lateral_deviation", "yaw_change", "fell", "mean_speed"):
            assert key in m
    assert metrics["trot"]["paper"] == {"distance_x": 1.95}
    assert metrics["trot"]["distance_x"] > 0.5 and not metrics["trot"]["fell"]
    runs = doc["results"]["runs"]
    assert [run["label"] for run in runs] == ["walk", "trot", "pace", "gallop"]
    assert runs[1]["schedule"][0]["params"]["gait"] == "trot"
    png = out / "gaits_cog.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert "trot" in r.stdout
    assert doc["feedback"]["balance"] == "off" and doc["feedback"]["gains"] is None
    assert all(run["schedule"][0]["params"]["posture_gain"] == 0.0 for run in runs)
    for m in metrics.values():
        assert m["roll_rms_deg"] >= 0.0 and m["pitch_rms_deg"] >= 0.0
    # Every gait's quality metrics, under the names of gaitlab.core.metrics.
    trot = metrics["trot"]["quality"]
    assert trot["speed_ratio"] == pytest.approx(1.0, abs=0.15)
    assert 0.0 < trot["foot_slip"] < 0.05 and 0.1 < trot["cost_of_transport"] < 3.0
    assert trot["fell"] is False and len(trot["duty_factor"]) == 4
    assert runs[1]["quality"] == trot
    assert metrics["gallop"]["fell"] and (
        metrics["gallop"]["quality"] is None or metrics["gallop"]["quality"]["fell"]
    )


# -- feedback beyond the paper (issue 10) ------------------------------------------------------


def test_the_bound_falls_open_loop_and_stays_up_with_posture_feedback(a1):
    gallop = PresetLibrary().load("gallop").params
    assert walk(a1, gallop, 2.0).fell  # the paper's open loop on the A1: falls at 1 s
    rec = walk(a1, gallop.replace(**BALANCE_GAINS), 5.0)
    assert not rec.fell
    assert rec.position[-1, 0] - rec.position[0, 0] > 1.0
    assert np.degrees(np.std(rec.rpy[:, 1])) < 5.0  # pitch RMS [deg]


@pytest.mark.slow
def test_heading_hold_keeps_a_20_s_walk_on_course(a1):
    """The heading never strays 3 deg from the start. (Open loop the walk drifts 3-6 deg over
    20 s, but how much is chaotic: rounding at 1e-15 rad changes it, so it is not asserted.)"""
    walk_params = PresetLibrary().load("walk").params
    held = walk(a1, walk_params.replace(**BALANCE_GAINS), 20.0)
    deviation = np.degrees(np.abs(held.rpy[:, 2] - held.rpy[0, 2]))
    assert deviation.max() < 3.0


def test_experiment_balance_on_records_the_feedback_and_its_gains(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "stride"
    cmd = [sys.executable, "-m", "gaitlab.app.cli", "experiment", "stride", "--balance", "on"]
    r = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["feedback"]["balance"] == "on"
    assert doc["feedback"]["gains"]["posture_gain"] == BALANCE_GAINS["posture_gain"]
    assert doc["feedback"]["gains"]["posture_max_angle"] == 15.0  # display units (deg)
    assert doc["feedback"]["units"]["posture_max_angle"] == "deg"
    for entry in doc["results"]["runs"][0]["schedule"]:
        assert entry["params"]["heading_gain"] == BALANCE_GAINS["heading_gain"]
    assert "feedback on" in r.stdout
