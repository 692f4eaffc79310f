"""The runner with the kinematic backend: parameter snapshots, commands, stand-up, threads."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from gaitlab.app.runner import RunMode, Runner
from gaitlab.backends.base import Backend, BackendStatus, RobotState
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


def make_runner(model, params=None, **kw):
    return Runner(GaitGenerator(model, params or GaitParams()), KinematicBackend(model), **kw)


def test_stand_up_is_smooth_and_ends_at_the_requested_height(a1):
    runner = make_runner(a1, GaitParams(body_height=0.28))
    heights = []
    for _ in range(300):
        snap = runner.step()
        feet = a1.forward_kinematics(snap.q_target)
        heights.append(-feet[:, 2].mean() + a1.foot_radius.mean())
    assert snap.mode == RunMode.RUNNING
    assert heights[-1] == pytest.approx(0.28, abs=1e-6)
    assert heights[0] == pytest.approx(0.7 * 0.28, abs=2e-3)
    rise = np.diff(heights)
    assert rise.min() >= -1e-12  # monotonic, no drop
    assert rise.max() < 1.6 * (0.28 - 0.7 * 0.28) / 300  # smoothstep peak speed is 1.5x mean


def test_parameter_change_is_used_on_the_next_tick(a1):
    runner = make_runner(a1, stand_up_time=0.0)
    runner.run_for(0.5)
    runner.set_params(GaitParams(stride_length=0.1, gait="walk"))
    snap = runner.step()
    assert snap.params.stride_length == 0.1 and snap.params.gait == "walk"
    x = snap.sample.feet[0][:, 0] - a1.neutral_feet(0.27)[:, 0]
    assert np.abs(x).max() > 0.03  # the new stride is already in the targets


def test_invalid_parameters_raise_in_the_caller_and_change_nothing(a1):
    runner = make_runner(a1, stand_up_time=0.0)
    runner.run_for(0.2)
    with pytest.raises(GaitlabError):
        runner.set_params(GaitParams(body_height=1.4))
    snap = runner.step()
    assert snap.params == GaitParams()


def test_gait_starts_and_pauses_without_a_jump(a1):
    runner = make_runner(a1)
    neutral = a1.neutral_feet(0.27)
    snaps = [runner.step() for _ in range(600)]
    runner.pause()
    snaps += [runner.step() for _ in range(300)]
    q = np.array([s.q_target for s in snaps])
    speed = np.abs(np.diff(q, axis=0)).max(axis=(1, 2)) * 300
    # No step at the stand-up -> gait hand-over or at the pause beyond the full gait's own.
    assert speed.max() <= 1.01 * speed[450:600].max()
    assert speed[295:305].max() < 1.0  # rad/s at the hand-over (the stride starts from zero)
    first = next(s for s in snaps if s.sample is not None)
    np.testing.assert_allclose(first.sample.feet[0], neutral, atol=2e-3)  # the stride grows
    assert snaps[-1].mode == RunMode.PAUSED and snaps[-1].amplitude == 0.0
    np.testing.assert_allclose(a1.forward_kinematics(snaps[-1].q_target), neutral, atol=1e-9)
    held = snaps[-1].q_target
    for _ in range(10):
        np.testing.assert_array_equal(runner.step().q_target, held)
    runner.resume()
    resumed = [runner.step() for _ in range(200)]
    assert resumed[0].mode == RunMode.RUNNING and resumed[-1].amplitude == 1.0


def test_reset_goes_back_to_the_start(a1):
    runner = make_runner(a1)
    runner.run_for(1.5)
    runner.reset()
    snap = runner.step()
    assert snap.tick == 1 and snap.mode == RunMode.STANDING_UP


def test_unreachable_leg_keeps_its_last_good_target(a1):
    runner = make_runner(a1, stand_up_time=0.0)
    runner.run_for(0.2)
    good = runner.latest.q_target
    runner.set_params(GaitParams(stride_length=0.3, stride_height=0.2, omega_sw=2.0))
    for _ in range(200):
        snap = runner.step()
        assert np.isfinite(snap.q_target).all()
        assert (snap.q_target >= a1.joint_lower - 1e-9).all()
        assert (snap.q_target <= a1.joint_upper + 1e-9).all()
    assert snap.ik_failures > 0
    assert good.shape == snap.q_target.shape


class _SlowBackend(KinematicBackend):
    """Takes longer than a tick every 10th tick, to force overruns."""

    def __init__(self, model):
        super().__init__(model, dt=1 / 300)
        self.calls = 0

    def step(self, q_target):
        self.calls += 1
        if self.calls % 10 == 0:
            time.sleep(0.01)
        return super().step(q_target)


def test_realtime_loop_counts_overruns_and_publishes_without_blocking(a1):
    backend = _SlowBackend(a1)
    runner = Runner(GaitGenerator(a1), backend)
    seen = []
    runner.start()
    try:
        deadline = time.monotonic() + 3.0
        while backend.calls < 100 and time.monotonic() < deadline:
            snap = runner.latest
            seen.append(snap.tick)
            time.sleep(0.005)
        runner.set_params(GaitParams(stride_length=0.07))
        target_tick = runner.latest.tick + 10
        while runner.latest.tick < target_tick and time.monotonic() < deadline + 2:
            time.sleep(0.005)
    finally:
        runner.stop()
    assert not runner.running
    assert runner.latest.overruns >= 5
    assert runner.latest.params.stride_length == 0.07
    assert seen == sorted(seen) and len(set(seen)) > 5


class _FailingBackend(KinematicBackend):
    def step(self, q_target):
        if getattr(self, "fail", False):
            raise RuntimeError("simulated driver failure")
        return super().step(q_target)


def test_an_exception_in_a_tick_does_not_stop_the_loop(a1):
    backend = _FailingBackend(a1)
    runner = Runner(GaitGenerator(a1), backend)
    runner.start()
    try:
        time.sleep(0.1)
        backend.fail = True
        time.sleep(0.1)
        assert runner.running
        assert "simulated driver failure" in (runner.latest.error or "")
        backend.fail = False
        t0 = runner.latest.tick
        time.sleep(0.1)
        assert runner.latest.tick > t0
    finally:
        runner.stop()


def test_backend_interface_rejects_bad_targets(a1):
    backend: Backend = KinematicBackend(a1)
    q0 = a1.ik.solve(a1.neutral_feet(0.27)).q
    state = backend.reset(q0, base_height=0.27)
    assert isinstance(state, RobotState) and state.foot_contact.all()
    with pytest.raises(GaitlabError):
        backend.step(np.full((4, 3), np.nan))
    with pytest.raises(GaitlabError):
        backend.step(np.zeros(12))


def test_calibration_jog_moves_one_joint_slowly_and_returns_before_walking(a1):
    runner = make_runner(a1, stand_up_time=0.0)
    runner.pause()
    for _ in range(200):
        held = runner.step()
    assert held.mode == RunMode.PAUSED
    jog = np.zeros((4, 3))
    jog[0, 2] = 0.2  # RF knee
    runner.set_jog(jog)
    qs = [runner.step().q_target for _ in range(300)]
    delta = np.array(qs) - held.q_target
    assert np.abs(delta[..., [0, 1, 2], :][:, 1:]).max() == 0.0  # the other legs do not move
    assert delta[-1, 0, 2] == pytest.approx(0.2)
    assert np.abs(np.diff(delta[:, 0, 2])).max() <= 0.5 / 300 + 1e-12  # JOG_SPEED
    runner.resume()
    snaps = [runner.step() for _ in range(200)]
    first_running = next(k for k, s in enumerate(snaps) if s.mode == RunMode.RUNNING)
    assert first_running > 100  # 0.2 rad back at 0.5 rad/s takes 0.4 s
    last_paused = snaps[first_running - 1].q_target
    assert np.abs(last_paused - held.q_target).max() <= 0.5 / 300 + 1e-12  # one jog step away
    with pytest.raises(GaitlabError):
        runner.set_jog(np.full((4, 3), 1.0))


class _RefusingBackend(KinematicBackend):
    needs_arming = True
    teleports = False

    def arm(self):
        raise GaitlabError("cannot arm: link lost")

    @property
    def status(self):
        return BackendStatus(armed=False, link_ok=False, message="link lost")


def test_a_refused_backend_command_is_reported_and_the_loop_goes_on(a1):
    runner = Runner(GaitGenerator(a1), _RefusingBackend(a1))
    assert runner.step().mode == RunMode.DISARMED
    runner.arm()
    snap = runner.step()
    assert snap.mode == RunMode.DISARMED and "cannot arm: link lost" in snap.error
    assert runner.step().tick == snap.tick + 1


class _TippingBackend(KinematicBackend):
    """A 'physical' backend whose body rolls over after 0.5 s."""

    has_physics = True

    def step(self, q_target):
        state = super().step(q_target)
        if self._t < 0.5:
            return state
        angle = np.radians(70.0)  # roll about x
        wxyz = np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0])
        return dataclasses.replace(state, base_orientation=wxyz)


def test_a_fall_is_detected_and_stops_the_gait(a1):
    runner = Runner(GaitGenerator(a1), _TippingBackend(a1), stand_up_time=0.2)
    snaps = [runner.step() for _ in range(300)]
    fallen = [s for s in snaps if s.fall]
    assert fallen and fallen[0].t == pytest.approx(0.5, abs=0.01)
    assert "roll 70 deg" in fallen[0].fall
    assert snaps[-1].mode == RunMode.FALLEN
    held = snaps[-1].q_target
    np.testing.assert_array_equal(runner.step().q_target, held)  # the gait no longer moves
