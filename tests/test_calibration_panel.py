"""The guided calibration panel on a real viser server, driven like a browser (button presses
over a websocket), against a fake CalibrationControl that records what it was asked."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import viser_client
from viser import _messages as viser_messages

from gaitlab.app.runner import MAX_JOG
from gaitlab.app.web import viser_guard
from gaitlab.app.web.access import AccessPolicy
from gaitlab.app.web.calibration_panel import MAX_JOG_STEP, CalibrationPanel
from gaitlab.backends.base import BackendStatus
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.serial.calibration import default_calibration, load_calibration, save_calibration
from gaitlab.serial.calibration_flow import rebase_pose

HIP = (0, 1)  # the panel's second joint: "RF hip"


class FakeControl:
    """A CalibrationControl that behaves as the runner: jogs are added to the held pose at
    once, a calibration change rebases the held pose (jog folded in)."""

    def __init__(self, path: Path) -> None:
        self.model = load_robot("a1")
        self.cal = default_calibration(self.model)
        self.path = path
        self.armed, self.current_mode = True, "paused"
        self.held = self.cal.rest.copy()  # paused in the crouch
        self.jog = np.zeros((4, 3))
        self.calls: list[tuple[str, object]] = []

    def calibration(self):
        return self.cal

    def calibration_path(self):
        return self.path

    def status(self):
        return BackendStatus(armed=self.armed, message="test")

    def mode(self):
        return self.current_mode

    def q_commanded(self):
        return self.held + self.jog

    def set_jog(self, offsets):
        offsets = np.asarray(offsets, dtype=float)
        if np.abs(offsets).max() > MAX_JOG:
            raise GaitlabError("jog: too far")
        self.calls.append(("set_jog", offsets.copy()))
        self.jog = offsets.copy()

    def apply_calibration(self, cal):
        self.calls.append(("apply_calibration", cal))
        self.held = rebase_pose(self.cal, cal, self.held + self.jog)
        self.jog = np.zeros((4, 3))
        self.cal = cal

    def save_calibration(self, cal):
        self.calls.append(("save_calibration", cal))
        save_calibration(cal, self.path)
        return self.path

    def servo(self):
        return self.cal.urdf_to_servo(self.q_commanded())


def wait_for(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


class Forms(list):
    """The browsers' inputs, kept as the app keeps them (the panel's ``each_form``)."""

    def each(self, action) -> None:
        for form in self:
            action(form)


class Page:
    """One browser with its own inputs (built as the app does on connect): presses buttons by
    sending what the page sends."""

    def __init__(self, server, panel, folder, forms) -> None:
        self.panel = panel
        before = set(server.get_clients())
        self.ws = viser_client.connect(server.get_port(), None)
        self.ws.send(viser_client.encode(viser_client.CAMERA))
        assert wait_for(lambda: set(server.get_clients()) - before)
        self.client_id = max(set(server.get_clients()) - before)
        with folder:
            self.form = panel.add_form(server.get_clients()[self.client_id].gui)
        forms.append(self.form)
        self.presses = 0

    def press(self, button) -> str:
        """Press and wait for the panel's answer (its message line changes); return it."""
        self.panel.message_md.content = f"pressed {self.presses}"
        marker = self.panel.message_md.content
        self.presses += 1
        update = viser_messages.GuiUpdateMessage(button._impl.uuid, {"value": True})
        self.ws.send(viser_client.encode(update))
        assert wait_for(lambda: self.panel.message_md.content != marker), "no answer"
        return self.panel.message_md.content


def guarded_server():
    """The app's guarded server (once the guard is installed by any test, an unguarded viser
    server on another port is refused: 503)."""
    return viser_guard.start_server(
        "127.0.0.1",
        0,
        make_policy=lambda bound: AccessPolicy.for_server("127.0.0.1", bound),
        max_upload_bytes=1024,
        notify=lambda *_: None,
    )


@pytest.fixture
def setup(tmp_path):
    # The app's guarded server (once the guard is installed by any test, an unguarded viser
    # server on another port is refused: 503).
    server = guarded_server()
    control = FakeControl(tmp_path / "calibration" / "a1.json")
    folder, forms = server.gui.add_folder("Calibration"), Forms()
    with folder:
        panel = CalibrationPanel(server.gui, control, each_form=forms.each)
    page = Page(server, panel, folder, forms)
    yield control, panel, page
    page.ws.close()
    server.stop()
    viser_guard.unregister_policy(server.get_port())


def pick(form, joint):
    form.joint.value = form.joint.options[3 * joint[0] + joint[1]]


@pytest.mark.parametrize(
    ("armed", "mode", "reason"),
    [(False, "paused", "arm the robot"), (True, "running", "pause the robot first")],
)
def test_nothing_is_sent_unless_armed_and_paused(setup, armed, mode, reason):
    control, panel, page = setup
    control.armed, control.current_mode = armed, mode
    panel.refresh()
    assert all(button.disabled for button in page.form.buttons)
    for button in page.form.buttons:
        answer = page.press(button)
        assert "Refused, nothing changed" in answer and reason in answer
    assert control.calls == [] and not control.path.exists()


def test_jog_steps_are_bounded_and_typed_numbers_parsed_strictly(setup):
    control, panel, page = setup
    pick(page.form, HIP)
    page.form.step_txt.value = "0.1"
    for k in range(1, 4):
        assert "Jogged +0.100" in page.press(page.form.plus_btn)
        assert control.jog[HIP] == pytest.approx(0.1 * k)
    assert "jog limit" in page.press(page.form.plus_btn)  # 0.4 rad would be past MAX_JOG
    jogs = [arg for name, arg in control.calls if name == "set_jog"]
    assert len(jogs) == 3 and max(np.abs(j).max() for j in jogs) <= MAX_JOG + 1e-12
    assert all(np.count_nonzero(j) == 1 for j in jogs)  # one joint only
    for typed in ("0.5", "nan", "1e9x", "", "-0.1"):
        page.form.step_txt.value = typed
        assert "Refused" in page.press(page.form.minus_btn)
    assert len(control.calls) == 3
    assert MAX_JOG_STEP <= MAX_JOG


def test_set_zero_computes_the_offset_applies_it_and_nothing_moves(setup):
    control, panel, page = setup
    pick(page.form, HIP)
    page.form.step_txt.value = "0.05"
    page.press(page.form.plus_btn)
    q_cmd = control.q_commanded().copy()
    servo_before = control.servo()
    page.form.ref_txt.value = "0.8"
    assert "Zero set" in page.press(page.form.zero_btn)
    name, new = control.calls[-1]
    assert name == "apply_calibration"
    assert new.offset[HIP] == pytest.approx(0.0 + 0.8 - q_cmd[HIP])
    assert control.q_commanded()[HIP] == pytest.approx(0.8)
    assert np.allclose(control.servo(), servo_before, rtol=0, atol=1e-12)
    assert panel.steps[HIP].value == "direction"
    assert "2. Direction" in panel.instructions_md.content
    assert "still being applied" in page.press(page.form.zero_btn)  # until refresh sees it
    panel.refresh()
    page.form.ref_txt.value = "0,8"
    assert "not a number" in page.press(page.form.zero_btn)


def test_direction_check_is_a_small_move_and_flip_moves_nothing(setup):
    control, panel, page = setup
    pick(page.form, HIP)
    page.form.ref_txt.value = "0.8"
    page.press(page.form.zero_btn)
    panel.refresh()  # the change is in force: the panel takes the next press
    assert "make the small move first" in page.press(page.form.flip_btn)
    assert "Moved +0.050" in page.press(page.form.check_btn)
    assert control.jog[HIP] == pytest.approx(0.05) and np.count_nonzero(control.jog) == 1
    servo_before = control.servo()
    assert "flipped" in page.press(page.form.flip_btn)
    _, flipped = control.calls[-1]
    assert flipped.direction[HIP] == -1
    assert np.allclose(control.servo(), servo_before, rtol=0, atol=1e-12)
    # Mirrored about the zero's reference: the joint reads what it really did.
    assert control.q_commanded()[HIP] == pytest.approx(0.8 - 0.05)
    panel.refresh()
    page.press(page.form.check_btn)
    assert "confirmed" in page.press(page.form.right_btn)
    assert control.jog[HIP] == pytest.approx(0.0) and panel.steps[HIP].value == "limits"


def test_limits_from_the_commanded_angle(setup):
    control, panel, page = setup
    pick(page.form, HIP)
    page.form.step_txt.value = "0.1"
    page.press(page.form.plus_btn)
    goal = control.q_commanded()[HIP]
    assert "Upper limit set" in page.press(page.form.upper_btn)
    assert control.cal.upper[HIP] == pytest.approx(goal)
    panel.refresh()
    page.press(page.form.minus_btn)
    page.press(page.form.minus_btn)
    assert "Lower limit set" in page.press(page.form.lower_btn)
    assert control.cal.lower[HIP] == pytest.approx(goal - 0.2)
    assert panel.steps[HIP].value == "done" and "Progress 1/12" in panel.progress_md.content


def test_save_writes_only_to_the_calibration_path(setup, tmp_path):
    control, panel, page = setup
    before = set(tmp_path.rglob("*"))
    answer = page.press(page.form.save_btn)
    assert str(control.path) in answer
    assert set(tmp_path.rglob("*")) - before == {control.path.parent, control.path}
    loaded = load_calibration(control.path, control.model)
    assert np.array_equal(loaded.offset, control.cal.offset)


def test_a_failing_save_leaves_the_old_file_intact(setup, monkeypatch):
    control, panel, page = setup
    save_calibration(control.cal, control.path)
    old_text = control.path.read_text()
    control.cal = control.cal.replace(offset=np.full((4, 3), 0.01))

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", disk_full)
    answer = page.press(page.form.save_btn)
    assert "Refused" in answer and "not saved" in answer
    assert control.path.read_text() == old_text
    assert sorted(p.name for p in control.path.parent.iterdir()) == ["a1.json"]  # no debris


def test_a_watchers_inputs_are_disabled_and_it_sees_the_holders_joint(tmp_path):
    server = guarded_server()
    try:
        control = FakeControl(tmp_path / "a1.json")
        holder: list[int] = []
        folder, forms = server.gui.add_folder("Calibration"), Forms()
        with folder:
            panel = CalibrationPanel(
                server.gui,
                control,
                each_form=forms.each,
                may_control=lambda client: client.client_id in holder,
            )
        mine, theirs = Page(server, panel, folder, forms), Page(server, panel, folder, forms)
        holder.append(mine.client_id)
        theirs.form.set_enabled(False)  # what the app does for a browser without control
        assert all(b.disabled for b in theirs.form.buttons) and theirs.form.joint.disabled
        assert not any(b.disabled for b in mine.form.buttons)
        # A forged press from the watcher: refused by the lock, nothing is sent.
        update = viser_messages.GuiUpdateMessage(theirs.form.plus_btn._impl.uuid, {"value": True})
        theirs.ws.send(viser_client.encode(update))
        mine.press(mine.form.plus_btn)  # the holder's press is answered after it
        assert [name for name, _ in control.calls] == ["set_jog"]
        # The holder picks a joint: the session's joint, shown in every browser.
        label = mine.form.joint.options[3 * HIP[0] + HIP[1]]
        mine.ws.send(
            viser_client.encode(
                viser_messages.GuiUpdateMessage(mine.form.joint._impl.uuid, {"value": label})
            )
        )
        assert wait_for(lambda: theirs.form.joint.value == label)
        # The watcher's choice snaps back to the session's.
        other = mine.form.joint.options[0]
        theirs.ws.send(
            viser_client.encode(
                viser_messages.GuiUpdateMessage(theirs.form.joint._impl.uuid, {"value": other})
            )
        )
        assert wait_for(lambda: theirs.form.joint.value == label)
        assert mine.form.joint.value == label
        assert "Jogged" in mine.press(mine.form.plus_btn)
        assert control.calls[-1][1][HIP] != 0.0  # the session's joint was jogged
        for page in (mine, theirs):
            page.ws.close()
    finally:
        server.stop()
        viser_guard.unregister_policy(server.get_port())
