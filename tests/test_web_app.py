"""The web app's wiring, without a browser: widgets -> runner, presets, control lock."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from gaitlab.app.runner import Runner
from gaitlab.app.web import ControlLock, GaitlabApp
from gaitlab.app.web.controls import GAIT_OPTIONS, TURN_OPTIONS
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.core.params import PARAM_SPECS, GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import Preset, PresetLibrary, preset_to_json


@pytest.fixture
def app(tmp_path):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    app = GaitlabApp(runner, port=0, presets=PresetLibrary(user_dir=tmp_path / "presets"))
    yield app
    app.close()


def wait_for(condition, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def edit(app, name, widget_value, client_id=1):
    """What a browser's widget change does: the panel's callback with that client."""
    app._on_widget(name, widget_value, client_id)


def test_every_parameter_has_a_widget_with_the_spec_range(app):
    for spec in PARAM_SPECS:
        if spec.kind == "offsets":
            continue
        handle = app.panel.handles[spec.name]
        if spec.kind == "float":
            assert handle.min == pytest.approx(spec.display_low)
            assert handle.max == pytest.approx(spec.display_high)
            assert spec.shown_unit in handle.label
    assert "gallop, a bound (front pair, then hind pair)" in GAIT_OPTIONS


@pytest.mark.parametrize(
    "name,widget_value,expected",
    [
        ("stride_length", 0.08, 0.08),
        ("stride_height", 0.04, 0.04),
        ("omega_sw", 6 * math.pi, 6 * math.pi),
        ("beta", 3.0, 3.0),
        ("direction", 90.0, math.pi / 2),
        ("turn_radius", 1.5, 1.5),
        ("body_height", 0.29, 0.29),
        ("alpha", 50.0, 50.0),
        ("mu", 2.0, 2.0),
        ("a", 80.0, 80.0),
        ("eta", 0.5, 0.5),
        ("gait", "walk", "walk"),
        ("gait", "gallop, a bound (front pair, then hind pair)", "gallop"),
        ("turn_direction", "left (+1)", 1),
    ],
)
def test_each_widget_changes_the_runners_parameters(app, name, widget_value, expected):
    edit(app, name, widget_value)
    assert getattr(app.params, name) == pytest.approx(expected)
    assert wait_for(lambda: getattr(app.runner.latest.params, name) == pytest.approx(expected))


def test_trajectory_preview_follows_the_stride_length(app):
    before = app.scene.preview.feet.copy()
    edit(app, "stride_length", 0.1)
    after = app.scene.preview.feet
    span = lambda f: np.ptp(f[..., 0], axis=0).max()  # noqa: E731
    assert span(before) == pytest.approx(0.06, abs=1e-5)
    assert span(after) == pytest.approx(0.1, abs=1e-5)


def test_invalid_value_changes_nothing_and_the_widget_snaps_back(app):
    params = app.params
    edit(app, "body_height", 1.4)  # the A1 cannot stand that tall
    assert app.params == params
    assert app.panel.handles["body_height"].value == pytest.approx(params.body_height)
    assert "body height" in app.last_error
    edit(app, "gait", "canter")
    assert app.params == params


def test_preset_load_updates_the_widgets(app):
    app.load_preset(1, app.presets.load("gallop"))
    assert app.params.gait == "gallop"
    assert app.panel.handles["omega_sw"].value == pytest.approx(6 * math.pi)
    assert app.panel.handles["stride_length"].value == pytest.approx(0.08)
    assert app.panel.handles["gait"].value.startswith("gallop")


def _upload(app, name, content, client_id=1):
    event = SimpleNamespace(
        target=SimpleNamespace(value=SimpleNamespace(name=name, content=content)),
        client=SimpleNamespace(client_id=client_id),
    )
    app._on_upload(event)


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


def test_save_refuses_to_overwrite_without_confirmation(app, tmp_path):
    app.presets.save(Preset("taken", GaitParams(beta=3.0)))
    client = SimpleNamespace(client_id=1, gui=None)
    asked = []
    app._confirm_overwrite = lambda c, preset: asked.append(preset.name)
    app._name_txt.value = "taken"
    app._on_save(SimpleNamespace(client=client))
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


def test_read_only_browsers_cannot_change_anything(app):
    edit(app, "stride_length", 0.07, client_id=1)  # a free lock: browser 1 takes it
    assert app.lock.holder == 1
    edit(app, "stride_length", 0.02, client_id=2)
    assert app.params.stride_length == 0.07
    assert app.panel.handles["stride_length"].value == pytest.approx(0.07)
    with pytest.raises(GaitlabError, match="read-only"):
        app.change_params(2, beta=3.0)


def test_holder_disconnect_frees_control_and_stops_the_robot(app):
    edit(app, "stride_length", 0.07, client_id=1)
    assert wait_for(lambda: app.runner.latest.amplitude == 1.0)
    app._on_disconnect(SimpleNamespace(client_id=1))
    assert app.lock.holder is None
    assert wait_for(lambda: app.runner.latest.mode.value == "paused")


def test_stop_wins_and_teleop_drives_the_same_parameters(app):
    app.teleop(1, direction_deg=90.0, turn=0)
    assert app.params.direction == pytest.approx(math.pi / 2) and app.params.turn_direction == 0
    app.teleop(1, direction_deg=0.0, turn=TURN_OPTIONS["right (-1)"])
    assert app.params.turn_direction == -1
    app.stop_robot()  # anyone may stop, control or not
    assert wait_for(lambda: app.runner.latest.mode.value == "paused")


def test_a_failing_callback_is_caught_and_shown(app):
    app.panel.value_to_si = lambda *_: 1 / 0  # a bug in a callback
    edit(app, "beta", 2.5)
    assert "ZeroDivisionError" in app.last_error
    assert app.runner.running


def test_fast_joint_poser_matches_viser_urdf_update(app):
    """The scene poses the 12 leg frames itself; it must agree with ViserUrdf.update_cfg."""
    app.pause_rendering()
    time.sleep(0.1)
    poser = app.scene._joint_poser
    assert poser is not None
    rng = np.random.default_rng(0)
    q = rng.uniform(app.model.joint_lower.clip(-2, 2), app.model.joint_upper.clip(-2, 2))
    poser.pose(q)
    ours = [np.array(h.wxyz) for h in poser._handles]
    app.scene.urdf.update_cfg(app.model.q_to_urdf(q))
    ref = [np.array(h.wxyz) for h in poser._handles]
    for a, b in zip(ours, ref, strict=True):
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-12


def test_hardware_panel_arms_and_any_browser_can_e_stop(tmp_path):
    from gaitlab.backends.emulator import FirmwareEmulator
    from gaitlab.backends.serial_backend import SerialBackend

    model = load_robot("a1")
    emulator = FirmwareEmulator(model)
    emulator.start()
    try:
        backend = SerialBackend(model, emulator.device)
        app = GaitlabApp(Runner(GaitGenerator(model), backend), port=0)
        try:
            assert wait_for(lambda: app.runner.latest.mode.value == "disarmed")
            app._command(SimpleNamespace(client=SimpleNamespace(client_id=1)), app.runner.arm)
            assert wait_for(lambda: backend.status.armed, timeout=5.0)
            assert wait_for(lambda: app.runner.latest.mode.value in ("standing_up", "running"))
            # Browser 2 does not hold control, but the e-stop works for everyone.
            app._on_estop(SimpleNamespace(client=SimpleNamespace(client_id=2)))
            assert wait_for(lambda: backend.status.estopped, timeout=5.0)
            assert wait_for(lambda: app.runner.latest.mode.value == "disarmed")
            assert emulator.wait_for(lambda e: e.state.name == "ESTOP", timeout=5.0)
        finally:
            app.close()
    finally:
        emulator.stop()


def test_the_quality_tab_shows_measured_figures_while_someone_watches(app):
    import viser_client

    with viser_client.connect(app.port, f"http://127.0.0.1:{app.port}") as ws:
        ws.send(viser_client.encode(viser_client.CAMERA))
        assert wait_for(lambda: app.quality.latest is not None, timeout=30.0)
        m = app.quality.latest
        content = app.quality._md.content
    assert m.roll_rms == 0.0 and m.speed == (0.0, 0.0)  # kinematic: the body stays put
    assert "speed ratio" in content and "not measured" in content  # no contacts, no power
