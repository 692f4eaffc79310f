"""The runner's modes as data: every transition of the table, every command in every mode.

A fake hardware backend (kinematic, but needing arming) gives the DISARMED mode; a switch that
tips the body over gives FALLEN. Every (command, mode) pair is driven through a real Runner and
checked against :func:`gaitlab.app.modes.refusal`: a refused command changes nothing and says
why; an accepted one leads only to modes the table allows.
"""

from __future__ import annotations

import numpy as np
import pytest
from fakes import TippingBackend

from gaitlab.app.modes import ALLOWED, TRANSITIONS, Command, RunMode, refusal
from gaitlab.app.runner import GAIT_RAMP_TIME, Runner
from gaitlab.backends.base import BackendStatus
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator

STAND_UP = 0.05


class FakeHardware(TippingBackend):
    """Kinematic joints, but armed only on request, like a real robot."""

    name = "fake-hardware"
    needs_arming = True
    teleports = False

    def __init__(self, model):
        super().__init__(model)
        self._armed = False
        self._estopped = False

    def reset(self, q, *, base_height):
        # Hardware cannot be placed: a reset measures the joints where they are.
        if self._state is not None:
            q = self._state.q
        return super().reset(q, base_height=base_height)

    def arm(self):
        if self._estopped:
            raise GaitlabError("e-stop latched")
        self._armed = True

    def disarm(self):
        self._armed = False

    def estop(self):
        self._armed, self._estopped = False, True

    def clear_estop(self):
        self._estopped = False

    @property
    def status(self):
        return BackendStatus(armed=self._armed, estopped=self._estopped, message="fake")


@pytest.fixture(scope="module")
def model():
    return load_robot("a1")


def runner_in(model, mode: RunMode, *, hardware: bool) -> Runner:
    """A runner brought to ``mode`` the way a user would get there."""
    backend = FakeHardware(model) if hardware else TippingBackend(model)
    runner = Runner(GaitGenerator(model), backend, stand_up_time=STAND_UP)
    if hardware:
        runner.step()
        assert runner.latest.mode is RunMode.DISARMED
        if mode is RunMode.DISARMED:
            return runner
        runner.arm()
    runner.step()
    assert runner.latest.mode is RunMode.STANDING_UP
    if mode is RunMode.STANDING_UP:
        return runner
    runner.run_for(2 * STAND_UP)
    assert runner.latest.mode is RunMode.RUNNING
    if mode is RunMode.RUNNING:
        return runner
    if mode is RunMode.FALLEN:
        backend.tipped = True
        runner.step()
        backend.tipped = False
        assert runner.latest.mode is RunMode.FALLEN
        return runner
    runner.run_for(GAIT_RAMP_TIME + 0.1)  # full stride
    runner.pause()
    runner.step()
    assert runner.latest.mode is RunMode.PAUSING
    if mode is RunMode.PAUSING:
        return runner
    runner.run_for(GAIT_RAMP_TIME + 0.1)
    assert runner.latest.mode is RunMode.PAUSED
    return runner


def argument(command: Command):
    return np.full((4, 3), 0.01) if command is Command.SET_JOG else None


SIM_MODES = [m for m in RunMode if m is not RunMode.DISARMED]
CASES = [(c, m, True) for c in Command for m in RunMode] + [
    (c, m, False) for c in Command for m in SIM_MODES
]


def test_the_tables_cover_every_mode_and_command():
    assert set(TRANSITIONS) == set(RunMode) and set(ALLOWED) == set(Command)
    for mode, following in TRANSITIONS.items():
        assert following <= set(RunMode), mode
    # Stopping is never refused on hardware, whatever the mode.
    for command in (Command.PAUSE, Command.HOLD, Command.DISARM, Command.ESTOP):
        assert all(refusal(command, m, hardware=True) is None for m in RunMode)


@pytest.mark.parametrize(
    ("command", "mode", "hardware"),
    CASES,
    ids=[f"{c.value}-{m.value}-{'hw' if h else 'sim'}" for c, m, h in CASES],
)
def test_every_command_in_every_mode_does_what_the_table_says(model, command, mode, hardware):
    runner = runner_in(model, mode, hardware=hardware)
    before = runner.latest
    why = refusal(command, mode, hardware=hardware)
    if command is Command.SET_CALIBRATION:
        # The fake hardware has no servo calibration: accepted by the table, refused by the
        # backend, with the reason; both leave the mode as it was.
        runner.submit(command, None)
        snap = runner.step()
        assert snap.mode is mode or snap.mode in TRANSITIONS[mode]
        assert snap.error and snap.error.startswith("set_calibration")
        return
    runner.submit(command, argument(command))
    snap = runner.step()
    if why is not None:
        assert snap.error == why
        assert why.split(":")[0] == command.value  # the reason names the command
        # Nothing changed but what the tick itself does in this mode.
        expected = runner_in(model, mode, hardware=hardware).step().mode
        assert snap.mode is expected
        assert runner.params == before.params
    else:
        assert snap.error is None or not snap.error.startswith(f"{command.value}: not while")
        assert snap.mode is mode or snap.mode in TRANSITIONS[mode], (mode, snap.mode)


def test_the_mode_machine_refuses_an_undeclared_transition(model):
    runner = runner_in(model, RunMode.PAUSED, hardware=False)
    with pytest.raises(GaitlabError, match="paused -> pausing not allowed"):
        runner._set_mode(RunMode.PAUSING)
    assert runner.latest.mode is RunMode.PAUSED


def test_an_unknown_command_is_an_error_not_ignored(model):
    runner = runner_in(model, RunMode.RUNNING, hardware=False)
    with pytest.raises(GaitlabError, match="unknown command"):
        runner.submit("pause")  # a string, not a Command
    with pytest.raises(GaitlabError, match="limited to"):
        runner.set_jog(np.full((4, 3), 1.0))


def test_hold_freezes_at_once_and_resume_after_a_mid_stride_hold_is_refused(model):
    runner = runner_in(model, RunMode.RUNNING, hardware=True)
    runner.run_for(GAIT_RAMP_TIME + 0.1)
    runner.hold()
    held = runner.step()
    assert held.mode is RunMode.PAUSED
    later = runner.run_for(0.2)
    np.testing.assert_array_equal(later.q_target, held.q_target)  # not one joint moved
    runner.resume()
    refused = runner.step()
    assert refused.mode is RunMode.PAUSED and "held mid-stride" in refused.error
    runner.reset()  # still armed: stands up again from the measured pose (no jump)
    again = runner.step()
    assert again.mode is RunMode.STANDING_UP
    assert np.max(np.abs(again.q_target - held.q_target)) < 0.05


def test_a_pause_during_the_stand_up_keeps_the_stride_at_zero(model):
    runner = runner_in(model, RunMode.STANDING_UP, hardware=False)
    runner.pause()
    snaps = [runner.step() for _ in range(round(3 * STAND_UP / runner.backend.dt))]
    assert snaps[-1].mode is RunMode.PAUSED
    assert max(s.amplitude for s in snaps) == 0.0
