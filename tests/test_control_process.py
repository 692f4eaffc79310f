"""The control process and the UI process watching each other (issue 12).

* The UI process killed with SIGKILL: the armed robot (the firmware emulator, in this test's
  process) is held and disarmed at once, the control process exits and frees the port.
* The control process killed: the page's status line says so and offers a restart, which brings
  up a fresh loop (nothing re-armed).
* The UI silent (hung): the control process pauses the gait and says why.
* Requests across the boundary: parameters, refusals raised back, commands, history.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from gaitlab.app.control import ControlConfig, ControlProcess
from gaitlab.app.control.channel import Op, UiWatchdog, WatchdogAction
from gaitlab.app.modes import RunMode
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError, ParameterError
from gaitlab.serial.codes import State

SLACK = 0.3
"""Scheduling allowance [s] on a loaded CI machine, on top of the 200 ms the issue asks for."""


def wait_for(condition, timeout=30.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def kinematic(a1_model):
    control = ControlProcess(ControlConfig("a1", GaitParams(), backend="kinematic"), a1_model)
    control.start()
    assert control.wait_ready(120)
    control.watch()
    yield control
    control.close()


def test_the_watchdog_makes_safe_once_per_silence_then_gives_up():
    dog = UiWatchdog(0.0, hang_timeout=0.15, exit_timeout=5.0)
    assert dog.check(30.0) is WatchdogAction.NONE  # the UI is still building its page
    dog.watch(0.0)
    assert dog.check(0.1) is WatchdogAction.NONE
    assert dog.check(0.16) is WatchdogAction.SAFE
    assert dog.check(0.5) is WatchdogAction.NONE  # once per silence
    dog.seen(1.0)
    assert dog.check(1.1) is WatchdogAction.NONE
    assert dog.check(1.2) is WatchdogAction.SAFE and dog.trips == 2
    assert dog.check(6.1) is WatchdogAction.EXIT
    with pytest.raises(ValueError):
        UiWatchdog(0.0, hang_timeout=5.0, exit_timeout=1.0)


def test_parameters_commands_and_refusals_cross_the_boundary(kinematic):
    wait_for(lambda: kinematic.latest is not None and kinematic.latest.mode is RunMode.RUNNING)
    faster = dataclasses.replace(GaitParams(), stride_length=0.08)
    kinematic.set_params(faster)
    wait_for(lambda: kinematic.latest.params == faster, what="the new parameters in force")
    assert 0.0 < kinematic.param_latency < 5.0
    with pytest.raises(ParameterError, match="stride_length"):
        kinematic.set_params(dataclasses.replace(GaitParams(), stride_length=7.0))
    assert kinematic.latest.params == faster  # a refusal changes nothing
    kinematic.arm()  # not for a simulated robot: refused, with the reason, nothing changes
    wait_for(lambda: "only for hardware" in (kinematic.latest.error or ""), what="the refusal")
    kinematic.pause()
    wait_for(lambda: kinematic.latest.mode is RunMode.PAUSED, what="paused")
    t, phase, stance = kinematic.history()
    assert len(t) > 10 and phase.shape == (len(t), 4) and stance.shape == (len(t), 4)
    with pytest.raises(GaitlabError, match="unknown command"):
        kinematic.submit("pause")


def test_closing_while_the_control_process_starts_ends_it(a1_model):
    """A start that fails early (`gaitlab serve` on a port in use) closes a control process
    that is still starting: it is ended, not asked over the channel (which would wait up to
    two minutes for the start)."""
    control = ControlProcess(ControlConfig("a1", GaitParams(), backend="kinematic"), a1_model)
    control.start()
    process = control._process
    assert process is not None and not control._ready.is_set()
    control.close()
    assert not process.is_alive()
    control.close()  # idempotent


def test_the_control_process_froze_its_heap_and_reports_its_gc_pauses(kinematic):
    """A full garbage collection of the control process's heap (numba, the model, the
    backend) held every thread there for ~130 ms, long enough to lose a serial link: the heap
    is frozen once built, and the longest pause since is reported."""
    wait_for(lambda: kinematic.view is not None, what="a view")
    view = kinematic.view
    assert view.gc_frozen > 10_000  # the modules and the model, out of the collector's reach
    assert 0.0 <= view.gc_pause_max < 60.0


def test_a_silent_ui_pauses_the_gait_and_says_why(kinematic):
    wait_for(lambda: kinematic.latest is not None and kinematic.latest.mode is RunMode.RUNNING)
    wait_for(lambda: kinematic.view.ui_watchdog_trips == 0, what="a view after WATCH")
    time.sleep(0.1)  # the poller has sent WATCH
    kinematic._stop.set()  # the UI stops asking: as if hung
    kinematic._poller.join(timeout=2.0)
    silent_since = time.monotonic()
    time.sleep(0.4)
    view = kinematic._call(Op.VIEW, None)
    assert view.ui_watchdog_trips == 1 and "did not answer" in view.ui_lost
    assert view.snapshot.mode in (RunMode.PAUSING, RunMode.PAUSED)
    t_paused = view.snapshot.t
    print(f"paused after {time.monotonic() - silent_since:.2f} s of silence (bound 0.15 s)")
    assert t_paused > 0


def test_a_killed_ui_process_leaves_the_robot_held_disarmed_and_the_port_free(
    make_emulator, tmp_path
):
    emulator = make_emulator()
    script = tmp_path / "ui.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys, time
            from gaitlab.app.control import ControlConfig, ControlProcess
            from gaitlab.core.params import GaitParams
            from gaitlab.robot.catalog import load_robot

            if __name__ == "__main__":
                config = ControlConfig(
                    "a1", GaitParams(), backend="serial", device={emulator.device!r},
                    stand_up_time=0.2, serial_options=(("link_timeout", 0.5),),
                )
                control = ControlProcess(config, load_robot("a1")).start()
                assert control.wait_ready(120)
                deadline = time.monotonic() + 30
                while not control.status.link_ok and time.monotonic() < deadline:
                    time.sleep(0.01)
                control.arm()
                while not control.status.armed and time.monotonic() < deadline:
                    time.sleep(0.01)
                print("armed", control.pid, flush=True)
                time.sleep(600)
            """
        )
    )
    ui = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = ui.stdout.readline().split()
        assert line[:1] == ["armed"], ui.stderr.read() if ui.poll() is not None else line
        control_pid = int(line[1])
        assert emulator.wait_for(lambda e: e.state is State.ARMED, 5.0)
        killed = time.monotonic()
        ui.send_signal(signal.SIGKILL)
        ui.wait(timeout=10)
        assert emulator.wait_for(lambda e: e.state is not State.ARMED, 5.0)
        after = [(t, s) for t, s in emulator.state_log if t >= killed]
        first_t, first_state = after[0]
        print(f"UI killed: firmware {first_state.name} after {1000 * (first_t - killed):.0f} ms")
        # Disarmed by the control process (IDLE), not left to the firmware's watchdog (HOLD).
        assert first_state is State.IDLE, after
        assert first_t - killed < 0.2 + SLACK
        # The control process exits and frees the port (no orphan holds the robot).
        wait_for(lambda: not _alive(control_pid), timeout=5.0 + SLACK, what="control exit")
    finally:
        if ui.poll() is None:
            ui.kill()
        ui.wait()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by its dead parent's reaper) is gone too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except OSError:
        return False


def test_a_killed_control_process_shows_on_the_page_and_restarts(a1_model, tmp_path):
    from gaitlab.app.web import GaitlabApp
    from gaitlab.app.web.status import Action
    from gaitlab.robot.presets import PresetLibrary

    control = ControlProcess(ControlConfig("a1", GaitParams(), backend="kinematic"), a1_model)
    app = GaitlabApp(control.start(), port=0, presets=PresetLibrary(user_dir=tmp_path))
    try:
        assert control.wait_ready(120)
        wait_for(lambda: control.latest is not None, what="the first snapshot")
        os.kill(control.pid, signal.SIGKILL)
        wait_for(lambda: control.lost_reason is not None, what="the loss seen")
        assert "killed (signal 9)" in control.lost_reason
        app._update_state_line(control.latest)  # what the render thread posts every frame
        view = app._status_view
        assert view.state == "control lost" and view.action is Action.RESTART
        assert "killed" in app._state_md.content
        with pytest.raises(GaitlabError, match="killed"):
            control.pause()
        first = control.pid
        control.restart()  # the button's action
        assert control.wait_ready(120) and control.pid != first
        wait_for(lambda: control.latest is not None and control.latest.tick > 0, what="ticks")
        app._update_state_line(control.latest)
        assert app._status_view.state != "control lost"
    finally:
        app.close()


def test_a_calibration_change_while_paused_moves_no_servo_end_to_end(make_emulator, a1_model):
    """Runner + serial link + firmware emulator + the panel's access: jog a joint, set its zero
    there; the held pose is rebased so the servo setpoints stay where they were."""
    import numpy as np

    from gaitlab.app.control import LocalControl
    from gaitlab.app.control.calibration import CalibrationAccess
    from gaitlab.app.runner import Runner
    from gaitlab.robot.generator import GaitGenerator
    from gaitlab.serial import calibration_flow as flow
    from gaitlab.serial.backend import SerialBackend

    emulator = make_emulator()
    backend = SerialBackend(a1_model, emulator.device, link_timeout=0.5)
    control = LocalControl(Runner(GaitGenerator(a1_model), backend, stand_up_time=0.2))
    access = CalibrationAccess(control)
    try:
        wait_for(lambda: control.status.link_ok, what="the link")
        control.arm()
        wait_for(lambda: control.latest.mode is RunMode.RUNNING, what="walking")
        control.pause()
        wait_for(lambda: access.mode() == "paused", what="paused")
        jog = np.zeros((4, 3))
        jog[0, 1] = 0.05
        access.set_jog(jog)
        wait_for(lambda: np.allclose(control.runner._jog_applied, jog), what="the jog applied")
        time.sleep(0.05)
        before = emulator.setpoint_servo.copy()
        old = access.calibration()
        new = flow.set_zero(old, (0, 1), access.q_commanded(), ref=0.0)
        access.apply_calibration(new)
        wait_for(lambda: flow.same_calibration(access.calibration(), new), what="in force")
        time.sleep(0.1)
        assert access.mode() == "paused" and control.latest.error is None
        np.testing.assert_allclose(emulator.setpoint_servo, before, atol=2e-4)  # one count
        assert access.q_commanded()[0, 1] == pytest.approx(0.0, abs=1e-9)  # now reads the ref
        assert emulator.state is State.ARMED
    finally:
        control.close()


def test_parameters_and_commands_sent_while_starting_arrive_in_order(a1_model):
    """The page is built while the control process starts: what it sends meanwhile (the
    robot's own standing height, then a reset) waits for the loop instead of blocking it."""
    control = ControlProcess(ControlConfig("a1", GaitParams(), backend="kinematic"), a1_model)
    control.start()
    try:
        lower = dataclasses.replace(GaitParams(), body_height=0.30, stride_length=0.05)
        control.set_params(lower)  # returns at once: the loop is not running yet
        control.reset()
        assert control.params == lower
        assert control.wait_ready(120)
        wait_for(lambda: control.latest is not None and control.latest.params == lower)
        assert control.latest.error is None
    finally:
        control.close()
