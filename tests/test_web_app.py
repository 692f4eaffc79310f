"""The web app's wiring, without a browser: widgets -> runner, strict boxes, presets, the
control lock, the status line and the plots.

One app for the module (starting viser and the robot's ranges costs about a second); every
test starts from the same parameters with control free (the ``fresh`` fixture).
"""

from __future__ import annotations

import dataclasses
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
import viser_client

from gaitlab.app.runner import RunMode, Runner
from gaitlab.app.web import ControlLock, GaitlabApp
from gaitlab.app.web.controls import (
    CYCLE_FREQUENCY,
    GAIT_OPTIONS,
    TURN_OPTIONS,
    ParamPanel,
    Typed,
)
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.metrics import commanded_velocity
from gaitlab.core.params import PARAM_SPECS, SPEC_BY_NAME, GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import Preset, PresetLibrary, preset_to_json


@pytest.fixture(scope="module")
def shared_app(tmp_path_factory):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    library = PresetLibrary(user_dir=tmp_path_factory.mktemp("presets"))
    app = GaitlabApp(runner, port=0, presets=library)
    browser = viser_client.Browser(app)  # the parameter widgets are each browser's own
    yield app
    browser.close()
    app.close()


@pytest.fixture
def app(shared_app):
    """The shared app with its start parameters in force, control free, the robot walking."""
    app = shared_app
    holder = app.lock.holder
    if holder is not None:
        app.lock.release(holder)
    app.lock.take(0)
    app.load_preset(0, app.presets.load("trot"))
    app.control.resume()
    app.lock.release(0)
    app._refusal_md.content = ""
    app.last_error = ""
    yield app


def wait_for(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def edit(app, name, widget_value, client_id=1):
    """What a browser's widget change does: the panel's callback with that client."""
    app._on_widget(name, widget_value, client_id)


def test_every_parameter_has_a_slider_in_the_robots_range_and_a_strict_box(app):
    for spec in PARAM_SPECS:
        if spec.kind != "float":
            continue
        handle = app.panel.handles[spec.name]
        low, high = app._slider_ranges.get(spec.name, (spec.low, spec.high))
        assert handle.min == pytest.approx(spec.to_display(low))
        assert handle.max == pytest.approx(spec.to_display(high))
        assert spec.shown_unit in handle.label
        box = app.panel.boxes[spec.name]
        assert float(box.value) == spec.to_display(getattr(app.params, spec.name))
    lo, hi = app._slider_ranges["body_height"]
    assert 0.1 < lo < 0.12 and 0.37 < hi < 0.39  # the A1 stands between about 0.11 and 0.38 m
    assert "gallop, a bound (front pair, then hind pair)" in GAIT_OPTIONS


def test_a_bundled_preset_stands_at_the_robots_height_a_user_preset_keeps_its_value(app):
    assert app.params.body_height == pytest.approx(app.model.nominal_body_height)
    assert "standing height" in app._preset_md.content
    mine = Preset("mine", GaitParams(body_height=0.25))
    app.presets.save(mine, overwrite=True)
    app.load_preset(1, app.presets.load("mine"))
    assert app.params.body_height == 0.25
    assert "standing height" not in app._preset_md.content


@pytest.mark.parametrize(
    "name,widget_value,expected",
    [
        ("stride_length", 0.08, 0.08),
        ("omega_sw", 6 * math.pi, 6 * math.pi),
        ("direction", 90.0, math.pi / 2),
        ("body_height", 0.29, 0.29),
        ("eta", 0.5, 0.5),
        ("stride_height", Typed("0.0425"), 0.0425),
        ("direction", Typed("-30"), math.radians(-30)),
        ("beta", Typed(" 3 "), 3.0),
        ("gait", "walk", "walk"),
        ("gait", "gallop, a bound (front pair, then hind pair)", "gallop"),
        ("turn_direction", "left (+1)", 1),
    ],
)
def test_each_widget_changes_the_runners_parameters(app, name, widget_value, expected):
    edit(app, name, widget_value)
    if isinstance(expected, str):  # a choice: equal, not approximately
        assert getattr(app.params, name) == expected
        assert wait_for(lambda: getattr(app.control.latest.params, name) == expected)
        return
    assert getattr(app.params, name) == pytest.approx(expected, abs=0, rel=1e-15)
    assert wait_for(lambda: getattr(app.control.latest.params, name) == pytest.approx(expected))


@pytest.mark.parametrize(
    "name,typed,why",
    [
        ("omega_sw", "1e9", "outside the allowed range"),
        ("direction", "-1e9", "outside the allowed range"),
        ("stride_length", "0.1.2", "is not a number"),
        ("stride_length", "abc", "is not a number"),
        ("stride_length", "", "nothing typed"),
        ("stride_length", "1_0", "is not a number"),
        ("stride_height", "nan", "is not a number"),
        ("body_height", "0.6", "not feasible"),
        (CYCLE_FREQUENCY, "60", "outside"),
        ("phase_offsets", "0 90 180", "four numbers"),
    ],
)
def test_a_typed_value_that_is_not_exactly_one_valid_number_changes_nothing(app, name, typed, why):
    before = app.params
    box = app.panel.boxes[name]
    shown = box.value
    box.value = typed  # what the browser's keystrokes leave in the box
    edit(app, name, Typed(typed))
    assert app.params == before
    assert app.control.params == before
    assert why in app.last_error and why in app._refusal_md.content
    assert box.value == shown  # the box shows the value in force again


def test_the_cycle_box_sets_omega_sw_for_the_frequency_typed(app):
    edit(app, CYCLE_FREQUENCY, Typed("2"))
    p = app.params
    assert p.cycle_frequency == pytest.approx(2.0, rel=1e-12)
    # Independent check with eq. 4: half a turn at omega_sw plus half a turn at beta*omega_sw.
    assert math.pi / p.omega_sw + math.pi / (p.beta * p.omega_sw) == pytest.approx(0.5)
    assert float(app.panel.boxes["omega_sw"].value) == p.omega_sw
    assert app.panel.boxes[CYCLE_FREQUENCY].value == "2"


def test_custom_gait_with_phase_offsets_from_the_page(app):
    assert GAIT_OPTIONS["custom phase offsets"] == "custom"
    edit(app, "gait", "custom phase offsets")
    assert app.params.gait == "custom" and app.params.phase_offsets == (math.pi, 0.0, 0.0, math.pi)
    edit(app, "phase_offsets", Typed("0, 90 180 270"))
    expected = tuple(SPEC_BY_NAME["phase_offsets"].from_display((0.0, 90.0, 180.0, 270.0)))
    assert app.params.phase_offsets == expected
    assert wait_for(lambda: app.control.latest.params.phase_offsets == expected)
    edit(app, "gait", "trot")
    assert app.params.gait == "trot" and app.params.phase_offsets is None


def test_trajectory_preview_follows_the_stride_length(app):
    before = app.scene.preview.feet.copy()
    edit(app, "stride_length", 0.1)
    after = app.scene.preview.feet
    span = lambda f: np.ptp(f[..., 0], axis=0).max()  # noqa: E731
    assert span(before) == pytest.approx(0.06, abs=1e-5)
    assert span(after) == pytest.approx(0.1, abs=1e-5)


def test_invalid_value_changes_nothing_and_the_widget_snaps_back(app):
    edit(app, "body_height", 0.37)
    assert app.params.body_height == 0.37
    params = app.params
    edit(app, "body_height", 1.4)  # a value the slider cannot reach, sent anyway
    assert app.params == params
    assert "body_height" in app.last_error or "body height" in app.last_error
    edit(app, "gait", "canter")
    assert app.params == params


def test_preset_load_updates_the_widgets(app):
    app.load_preset(1, app.presets.load("gallop"))
    assert app.params.gait == "gallop"
    assert app.panel.handles["omega_sw"].value == pytest.approx(6 * math.pi)
    assert app.panel.boxes["omega_sw"].value == repr(6 * math.pi)
    assert app.panel.handles["stride_length"].value == pytest.approx(0.08)
    assert app.panel.handles["gait"].value.startswith("gallop")


def _upload(app, name, content, client_id=1):
    event = SimpleNamespace(
        target=SimpleNamespace(value=SimpleNamespace(name=name, content=content)),
        client=SimpleNamespace(client_id=client_id),
    )
    app._on_upload(event, app.preset_form)


def test_upload_round_trip_and_invalid_upload_changes_nothing(app):
    text = preset_to_json(Preset("mine", GaitParams(gait="pace", stride_length=0.05)))
    _upload(app, "mine.json", text.encode())
    assert app.params == GaitParams(gait="pace", stride_length=0.05)
    before = app.params
    _upload(app, "bad.json", b'{"schema": "gaitlab-preset", "version": 1, "params": {"beta": 9}}')
    assert app.params == before
    assert "Upload rejected" in app._preset_md.content and "beta" in app._preset_md.content
    _upload(app, "junk.json", b"\x00\xff not json")
    assert app.params == before


def test_a_rejected_upload_lists_every_problem_in_one_message(app):
    before = app.params
    doc = (
        b'{"schema": "gaitlab-preset", "version": 1, "colour": 3, '
        b'"params": {"beta": 9, "stride_length": "long", "gait": "canter"}}'
    )
    _upload(app, "bad.json", doc)
    assert app.params == before
    message = app._preset_md.content
    assert "4 problems" in message
    for part in ("colour", "beta: 9", "stride_length: expected a number", "'canter'"):
        assert part in message


def test_save_refuses_to_overwrite_without_confirmation(app, monkeypatch):
    app.presets.save(Preset("taken", GaitParams(beta=3.0)), overwrite=True)
    client = SimpleNamespace(client_id=1, gui=None)
    asked = []
    monkeypatch.setattr(
        app, "_confirm_overwrite", lambda c, preset, form: asked.append(preset.name)
    )
    form = app.preset_form
    form.name.value = "taken"
    app._on_save(SimpleNamespace(client=client), form)
    assert asked == ["taken"]
    assert app.presets.load("taken").params.beta == 3.0  # untouched until confirmed


def test_control_lock_rules():
    lock = ControlLock()
    seen = []
    lock.on_change(seen.append)
    assert lock.take(1) and lock.holder == 1
    assert not lock.take(2) and lock.holder == 1  # no silent take-over
    assert not lock.release(2)
    assert lock.release(1) and lock.holder is None
    assert lock.take(2)
    assert lock.drop(2) and lock.holder is None
    assert seen == [1, None, 2, None]


def test_read_only_browsers_cannot_change_anything_and_the_control_button_says_so(app):
    edit(app, "stride_length", 0.07, client_id=1)  # a free lock: browser 1 takes it
    assert app.lock.holder == 1
    assert app._control_label(1) == "Release control"
    assert app._control_label(2) == "Control held by #1"
    edit(app, "stride_length", 0.02, client_id=2)
    assert app.params.stride_length == 0.07
    assert app.panel.handles["stride_length"].value == pytest.approx(0.07)
    with pytest.raises(GaitlabError, match="read-only"):
        app.change_params(2, beta=3.0)
    app.lock.release(1)
    assert app._control_label(2) == "Take control"


def test_holder_disconnect_frees_control_and_stops_the_robot(app):
    edit(app, "stride_length", 0.07, client_id=1)
    assert wait_for(lambda: app.control.latest.amplitude == 1.0)
    app._on_disconnect(SimpleNamespace(client_id=1))
    assert app.lock.holder is None
    assert wait_for(lambda: app.control.latest.mode.value == "paused")


def test_stop_wins_and_teleop_drives_the_same_parameters(app):
    app.teleop(1, direction_deg=90.0, turn=0)
    assert app.params.direction == pytest.approx(math.pi / 2) and app.params.turn_direction == 0
    app.teleop(1, direction_deg=0.0, turn=TURN_OPTIONS["right (-1)"])
    assert app.params.turn_direction == -1
    app.stop_robot()  # anyone may stop, control or not
    assert wait_for(lambda: app.control.latest.mode.value == "paused")


def test_a_failing_callback_is_caught_and_shown(app, monkeypatch):
    monkeypatch.setattr(ParamPanel, "changes_for", lambda *_: 1 / 0)  # a bug in a callback
    edit(app, "beta", 2.5)
    assert "ZeroDivisionError" in app.last_error
    assert app.control.running


def test_fast_joint_poser_matches_viser_urdf_update(app):
    """The scene poses the 12 leg frames itself; it must agree with ViserUrdf.update_cfg."""
    poser = app.scene._joint_poser
    assert poser is not None
    rng = np.random.default_rng(0)
    q = rng.uniform(app.model.joint_lower.clip(-2, 2), app.model.joint_upper.clip(-2, 2))
    app.pause_rendering()
    try:
        time.sleep(0.1)  # a frame being drawn finishes
        poser.pose(q)
        ours = [np.array(h.wxyz) for h in poser._handles]
        app.scene.urdf.update_cfg(app.model.q_to_urdf(q))
        ref = [np.array(h.wxyz) for h in poser._handles]
    finally:
        app.resume_rendering()
    for a, b in zip(ours, ref, strict=True):
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-12


def _watch(app):
    """A browser (raw websocket client) that keeps the render loop going."""
    ws = viser_client.connect(app.port, f"http://127.0.0.1:{app.port}")
    ws.send(viser_client.encode(viser_client.CAMERA))
    assert wait_for(lambda: app.server.get_clients(), timeout=20.0)
    return ws


def test_status_line_button_follows_the_state_and_does_what_it_says(app):
    ws = _watch(app)
    try:
        assert wait_for(lambda: app._status_view and app._status_view.state == "walking")
        assert app.action_button.label == "Pause" and "walking" in app._state_md.content
        click = SimpleNamespace(client=SimpleNamespace(client_id=1, add_notification=print))
        app._on_action(click)
        assert wait_for(lambda: app._status_view.state == "paused")
        assert app.action_button.label == "Run" and "paused" in app._state_md.content
        app._on_action(click)
        assert wait_for(lambda: app._status_view.state == "walking")
    finally:
        ws.close()


def test_plots_start_afresh_on_reset_and_on_a_gait_switch(app):
    ws = _watch(app)
    try:
        assert wait_for(lambda: len(app.plots.phase_plot.data[0]) > 50, timeout=20.0)
        app.reset()
        t = app.plots.phase_plot.data[0]
        assert np.isnan(app.plots.phase_plot.data[1]).all() and len(t) == 2  # empty at once
        assert wait_for(lambda: len(app.control.history()[0]) > 30, timeout=20.0)
        assert wait_for(lambda: not np.isnan(app.plots.phase_plot.data[1]).all(), timeout=20.0)
        oldest, newest = app.plots.span
        assert oldest >= 0.0 and newest <= app.control.latest.t  # the new run only, status time
        ago = app.plots.phase_plot.data[0]  # a strip chart: seconds before the newest tick
        assert ago[-1] == 0.0 and ago[0] == pytest.approx(oldest - newest)
        switched = app.control.latest.t
        edit(app, "gait", "walk")
        assert wait_for(lambda: (app.plots.span or (-1.0,))[0] >= switched, timeout=20.0)
    finally:
        ws.close()


def test_the_quality_tab_and_status_show_the_no_slip_walk_while_someone_watches(app):
    ws = _watch(app)
    try:
        assert wait_for(lambda: app.quality.latest is not None, timeout=30.0)
        m = app.quality.latest
        content = app.quality._md.content
    finally:
        ws.close()
    assert m.roll_rms == 0.0  # kinematic: no wobble
    v = commanded_velocity(app.params)[0]
    assert m.speed[0] == pytest.approx(v, rel=0.05)  # odometry: the no-slip speed
    assert "speed ratio" in content and "not measured" in content  # no contacts, no power
    assert "no physics" in app._state_md.content


def test_hardware_panel_arms_and_any_browser_can_e_stop():
    from gaitlab.serial.backend import SerialBackend
    from gaitlab.serial.emulator import FirmwareEmulator

    model = load_robot("a1")
    emulator = FirmwareEmulator(model)
    emulator.start()
    try:
        backend = SerialBackend(model, emulator.device)
        app = GaitlabApp(Runner(GaitGenerator(model), backend), port=0)
        try:
            assert wait_for(lambda: app.control.latest.mode == RunMode.DISARMED)
            app._command(SimpleNamespace(client=SimpleNamespace(client_id=1)), app.control.arm)
            assert wait_for(lambda: backend.status.armed, timeout=5.0)
            assert wait_for(lambda: app.control.latest.mode.value in ("standing_up", "running"))
            # A browser without control: its arming, connection and calibration inputs are
            # its own and disabled, and Disarm works for it (stopping is never refused).
            watcher = viser_client.Browser(app)
            try:
                widgets = app._browsers[watcher.client_id]
                assert widgets.hardware.arm.disabled and widgets.hardware.port.disabled
                assert all(b.disabled for b in widgets.calibration.buttons)
                client = app.server.get_clients()[watcher.client_id]
                app.last_error = ""
                app._on_arm(SimpleNamespace(client=client), widgets.hardware)
                assert "read-only" in app.last_error  # refused: it does not hold control
                app._on_disarm(SimpleNamespace(client=client))
                assert wait_for(lambda: not backend.status.armed, timeout=5.0)
            finally:
                watcher.close()
            app._command(SimpleNamespace(client=SimpleNamespace(client_id=1)), app.control.arm)
            assert wait_for(lambda: backend.status.armed, timeout=5.0)
            # Browser 2 does not hold control, but the e-stop works for everyone.
            app._on_estop(SimpleNamespace(client=SimpleNamespace(client_id=2)))
            assert wait_for(lambda: backend.status.estopped, timeout=5.0)
            assert wait_for(lambda: app.control.latest.mode == RunMode.DISARMED)
            assert emulator.wait_for(lambda e: e.state.name == "ESTOP", timeout=5.0)
        finally:
            app.close()
    finally:
        emulator.stop()


def test_a_browser_without_control_sees_disabled_widgets_and_the_holders_values(app):
    """Each browser has its own parameter widgets: the holder's are live, the others' are
    disabled (no slider that moves and snaps back) and show the holder's values."""
    watcher = viser_client.Browser(app)
    try:
        holder = min(app.panels)
        assert app.take_control(holder)
        mine, theirs = app.panels[holder], watcher.panel
        assert not mine.handles["stride_length"].disabled
        assert wait_for(lambda: theirs.handles["stride_length"].disabled)
        assert theirs.boxes["stride_length"].disabled
        before = app.params
        edit(app, "stride_length", 0.09, client_id=watcher.client_id)  # refused: read-only
        assert app.params == before and "read-only" in app.last_error
        edit(app, "stride_length", 0.07, client_id=holder)
        assert app.params.stride_length == 0.07
        for panel in (mine, theirs):  # the holder's change, shown to everyone
            assert panel.handles["stride_length"].value == pytest.approx(0.07)
            assert panel.boxes["stride_length"].value == "0.07"
        app.lock.release(holder)  # control free: everyone may edit again
        assert wait_for(lambda: not theirs.handles["stride_length"].disabled)
    finally:
        watcher.close()
    # Its widgets leave with it (viser calls the disconnect hook once the socket is closed).
    assert wait_for(lambda: watcher.client_id not in app.panels, timeout=30.0)


def test_the_drive_tab_is_each_browsers_own_too(app):
    """Reset, the simulation speed and the teleop pad: disabled for a browser without control
    (a forged change is refused and snaps back), the holder's values shown to all; the camera
    checkbox is each browser's own view and never disabled."""
    driver, watcher = viser_client.Browser(app), viser_client.Browser(app)
    try:
        assert app.take_control(driver.client_id)
        mine, theirs = driver.drive, watcher.drive
        controls = ("reset", "stride", "speed")
        assert wait_for(lambda: all(getattr(theirs, n).disabled for n in controls))
        assert not any(getattr(mine, n).disabled for n in controls)
        # viser cannot disable a button group: the pad is hidden, with a line saying why
        assert not (theirs.move.visible or theirs.turn.visible) and theirs.pad_note.visible
        assert mine.move.visible and mine.turn.visible and not mine.pad_note.visible
        assert not theirs.follow.disabled
        # The status line's button (Pause, Run, ...) is each browser's own too.
        assert app._browsers[watcher.client_id].action.disabled
        assert not app._browsers[driver.client_id].action.disabled
        watcher.send_update(theirs.speed, 1.7)  # a forged edit of its disabled slider
        assert wait_for(lambda: "read-only" in app.last_error)
        assert wait_for(lambda: theirs.speed.value == 1.0)  # back to the value in force
        assert app.control.speed == 1.0
        driver.send_update(mine.speed, 1.5)
        assert wait_for(lambda: app.control.speed == 1.5)
        assert wait_for(lambda: theirs.speed.value == 1.5)  # the holder's value, for all
        driver.send_update(mine.stride, 0.04)
        assert wait_for(lambda: theirs.stride.value == 0.04)
        app.teleop(driver.client_id, direction_deg=0.0, turn=0)
        assert app.params.stride_length == 0.04  # the teleop pad walks at the holder's stride
        app.lock.release(driver.client_id)
        assert wait_for(lambda: not any(getattr(theirs, n).disabled for n in controls))
        assert theirs.move.visible and not theirs.pad_note.visible
    finally:
        app.control.set_speed(1.0)
        driver.close()
        watcher.close()
    assert wait_for(lambda: watcher.client_id not in app.drives, timeout=30.0)


def test_the_presets_form_is_each_browsers_own_and_a_save_shows_in_every_list(app):
    """Load and Upload change the gait: disabled for a browser without control. Saving or
    downloading the parameters in force is for everyone, and a new preset shows in every
    browser's list (selected in the saver's)."""
    driver, watcher = viser_client.Browser(app), viser_client.Browser(app)
    try:
        assert app.take_control(driver.client_id)
        theirs = watcher.presets
        assert wait_for(lambda: theirs.load.disabled and theirs.upload.disabled)
        assert theirs.preset.disabled
        assert not (theirs.save.disabled or theirs.download.disabled or theirs.name.disabled)
        assert not (driver.presets.load.disabled or driver.presets.upload.disabled)
        before = app.params
        mine = preset_to_json(Preset("mine", GaitParams())).encode()
        _upload(app, "mine.json", mine, client_id=watcher.client_id)
        assert app.params == before and "read-only" in app.last_error
        theirs.name.value = "watched_gait"
        client = app.server.get_clients()[watcher.client_id]
        app._on_save(SimpleNamespace(client=client), theirs)
        assert app.presets.load("watched_gait").params == app.params
        assert "watched_gait" in driver.presets.preset.options
        assert theirs.preset.value == "watched_gait"
        assert driver.presets.preset.value != "watched_gait"  # the other's choice is kept
    finally:
        app.lock.release(driver.client_id)
        driver.close()
        watcher.close()


def test_a_browser_that_unticks_camera_follow_keeps_its_own_camera(app):
    holder = min(app.panels)
    watcher = viser_client.Browser(app)
    try:
        clients = app.server.get_clients()
        app.drives[holder].follow.value = False
        wait_for(lambda: app.control.latest is not None)
        snap = app.control.latest
        far = dataclasses.replace(
            snap, state=dataclasses.replace(snap.state, base_position=(5.0, -3.0, 0.3))
        )
        app.pause_rendering()
        before = np.array(clients[holder].camera.look_at, dtype=float)
        app._follow_camera(far)
        assert np.allclose(clients[watcher.client_id].camera.look_at[:2], (5.0, -3.0))
        assert np.allclose(clients[holder].camera.look_at, before)  # its own view, untouched
    finally:
        app.drives[holder].follow.value = True
        app.resume_rendering()
        watcher.close()


def test_the_status_line_shows_a_change_of_state_at_once_and_its_numbers_at_5_hz():
    from gaitlab.app.web.render import ChangeOrRate

    due = ChangeOrRate(5.0)
    assert due.due(("walking",), 100.0)  # the first line
    assert not due.due(("walking",), 100.05)  # a frame later, same state: numbers wait
    assert due.due(("paused",), 100.06)  # a change of state: at once
    assert not due.due(("paused",), 100.2)
    assert due.due(("paused",), 100.27)  # 5 Hz: the numbers follow
