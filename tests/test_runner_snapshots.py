"""The runner's snapshots and fall detection on the simulation's lazily converted states."""

from __future__ import annotations

import dataclasses
import pickle
import threading

import numpy as np
import pytest

from gaitlab.app.runner import RunMode, Runner, RunnerSnapshot
from gaitlab.backends.base import RobotState
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

pytest.importorskip("pybullet")

from gaitlab.backends.pybullet_backend import PyBulletBackend  # noqa: E402


def ticks(seconds: float) -> int:
    return round(seconds * 300)  # the backends' default 300 Hz


@pytest.fixture(scope="module")
def a1() -> RobotModel:
    return load_robot("a1")


def test_a_snapshot_holds_every_field_and_copies_like_a_dataclass(a1: RobotModel):
    """Snapshots are built without the dataclass __init__: every field is there all the same,
    and replace, pickling and equality behave as for any frozen dataclass."""
    runner = Runner(GaitGenerator(a1), KinematicBackend(a1), stand_up_time=0.1)
    snaps = [runner.step() for _ in range(60)]
    names = {f.name for f in dataclasses.fields(RunnerSnapshot)}
    for snap in (snaps[0], snaps[-1], runner.latest):
        assert snap is not None and set(vars(snap)) == names
    last = snaps[-1]
    assert last.mode is RunMode.RUNNING and last.sample is not None and last.tick == 60
    with pytest.raises(dataclasses.FrozenInstanceError):
        last.tick = 0  # type: ignore[misc]
    marked = dataclasses.replace(last, error="x")
    assert marked.error == "x" and marked.tick == last.tick and marked.state is last.state
    copy = pickle.loads(pickle.dumps(last))
    assert copy.tick == last.tick and copy.params == last.params and copy.mode is last.mode
    np.testing.assert_array_equal(copy.q_target, last.q_target)
    np.testing.assert_array_equal(copy.state.q, last.state.q)


class _KneelingBackend(PyBulletBackend):
    """The simulation, but once ``kneel`` is set the legs fold under the body whatever the
    runner commands: thighs straight down, knees fully bent, the robot on its knees."""

    kneel: np.ndarray | None = None

    def step(self, q_target: np.ndarray) -> RobotState:
        return super().step(q_target if self.kneel is None else self.kneel)


def test_a_robot_on_its_knees_has_fallen(a1: RobotModel):
    """The contacts of the simulation reach the fall detection: knees on the ground, body
    upright and high enough, is a fall ('body touching the ground') and stops the gait."""
    with _KneelingBackend(a1) as backend:
        runner = Runner(GaitGenerator(a1, GaitParams()), backend, stand_up_time=0.3)
        walking = runner.run_for(1.0)
        assert walking.fall is None and walking.mode is RunMode.RUNNING
        kneel = walking.q_target.copy()
        kneel[:, 1] = 0.0
        kneel[:, 2] = -2.6
        backend.kneel = kneel
        snaps = [runner.step() for _ in range(ticks(1.0))]
    fallen = [s for s in snaps if s.fall]
    assert fallen, "no fall detected"
    first = fallen[0]
    assert first.fall == "body touching the ground"
    assert first.state.body_contact and not first.state.foot_contact.all()
    assert first.state.base_position[2] > 0.15  # [m]: not "too low"
    assert snaps[-1].mode is RunMode.FALLEN


def _values(snap: RunnerSnapshot) -> dict[str, np.ndarray]:
    """What the page and the metrics read of a snapshot (lazily converted fields included)."""
    state = snap.state
    return {
        "t": np.asarray(snap.t),
        "state.t": np.asarray(state.t),
        "q_target": snap.q_target,
        "q": state.q,
        "joint_power": state.joint_power,
        "base_position": state.base_position,
        "rpy": state.rpy,
        "foot_contact": state.foot_contact,
        "foot_velocity": state.foot_velocity,
        "path_length": np.asarray(snap.path_length),
    }


def test_a_reader_thread_sees_the_values_of_each_tick(a1: RobotModel):
    """A thread reading Runner.latest while the loop runs (the page) gets, for every snapshot
    it sees, the values of that snapshot's tick: those a twin runner (bit-identical
    simulation) read at once in its own tick."""
    with PyBulletBackend(a1) as backend_a, PyBulletBackend(a1) as backend_b:
        seen = Runner(GaitGenerator(a1, GaitParams()), backend_a, stand_up_time=0.3)
        twin = Runner(GaitGenerator(a1, GaitParams()), backend_b, stand_up_time=0.3)
        assert twin.latest is not None
        expected = {0: _values(twin.latest)}  # the snapshot published by the reset
        read: dict[int, dict[str, np.ndarray]] = {}
        done = threading.Event()

        def reader() -> None:
            while not done.is_set():
                snap = seen.latest
                if snap is not None and snap.tick not in read:
                    read[snap.tick] = _values(snap)

        thread = threading.Thread(target=reader)
        thread.start()
        try:
            for _ in range(ticks(1.2)):
                seen.step()
                snap = twin.step()
                expected[snap.tick] = _values(snap)
        finally:
            done.set()
            thread.join()
    assert len(read) > 10  # the reader did see the loop go by
    for tick, values in read.items():
        for name, value in values.items():
            np.testing.assert_array_equal(value, expected[tick][name], err_msg=f"{name} @ {tick}")
    assert any(v["foot_velocity"].any() for v in read.values())
