"""The status line's state table: every state says what it is and offers the one action that
helps (pure: snapshots in, text and action out)."""

from __future__ import annotations

import dataclasses

import pytest

from gaitlab.app.runner import RunMode, Runner
from gaitlab.app.web.status import Action, describe_status
from gaitlab.backends.base import BackendStatus
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator

SIM = BackendStatus(message="sim: always armed")


@pytest.fixture(scope="module")
def walking():
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    snap = runner.run_for(3.0)
    assert snap.mode == RunMode.RUNNING and snap.amplitude == 1.0
    return snap


@pytest.mark.parametrize(
    "changes,status,needs_arming,state,action,says",
    [
        ({}, SIM, False, "walking", Action.PAUSE, "walking"),
        ({"amplitude": 0.4}, SIM, False, "changing stride", Action.PAUSE, "changing stride"),
        ({"mode": RunMode.PAUSED}, SIM, False, "paused", Action.RUN, "press Run"),
        ({"mode": RunMode.STANDING_UP}, SIM, False, "standing up", Action.PAUSE, "standing"),
        (
            {"mode": RunMode.FALLEN, "fall": "tilted: roll 85 deg, pitch 3 deg"},
            SIM,
            False,
            "fallen",
            Action.RESET,
            "tilted: roll 85 deg, pitch 3 deg — press Reset",
        ),
        (
            {"mode": RunMode.DISARMED},
            BackendStatus(armed=False, message="disarmed"),
            True,
            "disarmed",
            Action.ARM,
            "disarmed",
        ),
        (
            {"mode": RunMode.DISARMED},
            BackendStatus(armed=False, link_ok=False, message="link lost: no telemetry"),
            True,
            "link lost",
            Action.RECONNECT,
            "no telemetry",
        ),
        (
            {"mode": RunMode.DISARMED},
            BackendStatus(armed=False, estopped=True, message="e-stop"),
            True,
            "e-stop",
            Action.CLEAR_ESTOP,
            "emergency stop latched",
        ),
        ({"ik_failures": 12}, SIM, False, "walking", Action.PAUSE, "unreachable foot targets"),
        ({"error": "step: boom"}, SIM, False, "error", Action.PAUSE, "step: boom"),
    ],
)
def test_each_state_has_its_words_and_its_action(
    walking, changes, status, needs_arming, state, action, says
):
    view = describe_status(
        dataclasses.replace(walking, **changes), status, needs_arming=needs_arming
    )
    assert view.state == state
    assert view.action == action
    assert says in view.markdown
    assert view.alarm == (state in ("fallen", "e-stop", "link lost", "disarmed", "error"))


def test_the_line_gives_time_gait_frequency_path_and_straight_distance(walking):
    snap = dataclasses.replace(walking, path_length=3.5)
    text = describe_status(snap, SIM, needs_arming=False, odometry="no physics").markdown
    assert f"t {walking.t:.1f} s" in text
    assert "trot 2.67 Hz" in text
    assert f"path 3.50 m (straight {walking.distance:.2f} m)" in text
    assert text.endswith("no physics")
