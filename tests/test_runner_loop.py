"""The runner's per-tick bookkeeping (kinematic backend): what each snapshot reports is what the
loop did in that tick, through ramps, parameter changes, resets and falls."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gaitlab.app.runner import FALL_MIN_HEIGHT_FRACTION, RunMode, Runner, RunnerSnapshot
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel


@pytest.fixture(scope="module")
def a1() -> RobotModel:
    return load_robot("a1")


def make_runner(model: RobotModel, **kw: object) -> Runner:
    return Runner(GaitGenerator(model, GaitParams()), KinematicBackend(model), **kw)


def test_history_holds_the_phases_and_times_of_the_ticks_the_gait_ran(a1: RobotModel):
    """history() gives, oldest first, the backend time and the (4,) phases of every tick in which
    the gait ran (not the stand-up), as the snapshots of those ticks report them."""
    runner = make_runner(a1, stand_up_time=0.1)
    snaps = [runner.step() for _ in range(120)]
    ran = [s for s in snaps if s.sample is not None]
    assert 0 < len(ran) < len(snaps)  # the stand-up is left out
    t, phase, stance = runner.history()
    assert t.shape == (len(ran),) and phase.shape == (len(ran), 4) and stance.dtype == bool
    np.testing.assert_array_equal(t, [s.t for s in ran])
    np.testing.assert_array_equal(phase, np.array([s.sample.phase[0] for s in ran]))
    np.testing.assert_array_equal(stance, phase < 0.0)
    assert stance.any() and not stance.all()
    runner.reset()
    runner.step()
    assert runner.history()[1].shape == (0, 4)  # a reset starts the plot afresh


def test_each_snapshot_reports_the_amplitude_and_parameters_in_force(a1: RobotModel):
    """Through the stride ramp, a pause, a resume, a parameter change and a reset, every
    snapshot's amplitude and parameters are the generator's in that tick."""
    runner = make_runner(a1, stand_up_time=0.1)

    def check(snap: RunnerSnapshot) -> RunnerSnapshot:
        assert snap.amplitude == runner.generator.amplitude
        assert snap.params == runner.generator.prepared.params[0]
        return snap

    snaps = [check(runner.step()) for _ in range(300)]
    runner.pause()
    snaps += [check(runner.step()) for _ in range(200)]
    runner.set_params(GaitParams(stride_length=0.08))
    runner.resume()
    snaps += [check(runner.step()) for _ in range(200)]
    runner.reset()
    snaps += [check(runner.step()) for _ in range(20)]  # within the 30-tick stand-up
    amplitudes = np.array([s.amplitude for s in snaps])
    assert 0.0 < amplitudes.min(initial=1.0, where=amplitudes > 0) < 0.5  # it ramped
    assert amplitudes.max() == 1.0 and snaps[499].amplitude == 0.0
    assert snaps[0].params.stride_length != 0.08 and snaps[-1].params.stride_length == 0.08
    assert snaps[-1].mode is RunMode.STANDING_UP and snaps[-1].amplitude == 0.0


class _SinkingBackend(KinematicBackend):
    """A 'physical' backend whose body sinks at 1 m/s after 0.5 s, upright."""

    has_physics = True

    def step(self, q_target: np.ndarray):  # type: ignore[no-untyped-def]
        state = super().step(q_target)
        if self._t < 0.5:
            return state
        position = state.base_position.copy()
        position[2] -= self._t - 0.5
        return dataclasses.replace(state, base_position=position)


def test_a_body_too_low_is_a_fall(a1: RobotModel):
    """An upright body whose origin drops below the fall height: 'body too low', in the first
    tick it is below, and the gait stops."""
    runner = Runner(GaitGenerator(a1), _SinkingBackend(a1), stand_up_time=0.2)
    snaps = [runner.step() for _ in range(300)]
    limit = FALL_MIN_HEIGHT_FRACTION * GaitParams().body_height
    below = [s for s in snaps if s.state.base_position[2] < limit]
    fallen = [s for s in snaps if s.fall]
    assert below and fallen and fallen[0].tick == below[0].tick
    assert fallen[0].fall == f"body too low: {below[0].state.base_position[2]:.3f} m"
    assert snaps[-1].mode is RunMode.FALLEN


class _RecordingBackend(KinematicBackend):
    """The kinematic backend, keeping every target it was sent."""

    def __init__(self, model: RobotModel) -> None:
        super().__init__(model)
        self.sent: list[np.ndarray] = []

    def step(self, q_target: np.ndarray):  # type: ignore[no-untyped-def]
        self.sent.append(np.array(q_target))
        return super().step(q_target)


def test_every_field_of_a_snapshot_is_that_of_its_tick(a1: RobotModel):
    """The loop publishes a record per tick and builds the snapshot when read: each field holds
    its own value (set apart here: failed IK ticks but no overrun, a path walked), the same
    snapshot until the next tick, a new one after it."""
    backend = _RecordingBackend(a1)
    runner = Runner(GaitGenerator(a1, GaitParams()), backend, stand_up_time=0.0)
    runner.run_for(0.2)
    hard = GaitParams(stride_length=0.3, stride_height=0.2, omega_sw=2.0)  # some legs unreachable
    runner.set_params(hard)
    path, last_xy = runner.latest.path_length, runner.latest.state.base_position[:2].copy()
    for k in range(250):
        runner.run_for(backend.dt)
        snap = runner.latest
        assert snap is runner.latest  # built once per tick
        xy = snap.state.base_position[:2]
        path += float(np.hypot(*(xy - last_xy)))
        last_xy = xy.copy()
        assert snap.tick == 61 + k and snap.t == snap.state.t == pytest.approx(snap.tick / 300)
        assert snap.mode is RunMode.RUNNING and snap.params == hard and snap.sample is not None
        np.testing.assert_array_equal(snap.q_target, backend.sent[-1])
        np.testing.assert_array_equal(snap.state.q, backend.sent[-1])
        assert snap.overruns == 0 and snap.tick_rate == 300.0 and snap.jitter_p99 == 0.0
        assert snap.amplitude == runner.generator.amplitude
        assert snap.fall is None and snap.error is None and snap.feedback is None
        assert snap.path_length == pytest.approx(path, rel=1e-12)
    assert 0 < snap.ik_failures < 250 and snap.path_length > 0.0
    assert runner.step() is not snap and runner.latest.tick == snap.tick + 1
