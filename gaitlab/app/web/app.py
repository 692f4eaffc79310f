"""The gaitlab web app: one viser server around a running :class:`Runner`.

Data flow: a widget change -> :meth:`GaitlabApp.change_params` (validates, builds a new
immutable :class:`GaitParams`, hands it to the control loop) -> the loop swaps it in at its next
tick. A button -> a runner command (pause, resume, reset, ...). The app talks to the loop only
through its control handle (:mod:`gaitlab.app.control`): in ``gaitlab serve`` the loop runs in a
process of its own and the app never touches the backend. A render thread reads the newest
snapshot at 30 Hz and poses the scene; it is decoupled from the 300 Hz control loop.

Several browsers may be open: all see the robot; one at a time holds control
(:class:`ControlLock`). When the holder disconnects, control is freed and the robot is brought
to a stop in place. Stop works for everyone, always.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, assert_never

import numpy as np
import viser

from gaitlab.app.control import ControlProcess, LocalControl
from gaitlab.app.control.calibration import CalibrationAccess
from gaitlab.app.runner import Runner, RunnerSnapshot
from gaitlab.app.web import viser_guard
from gaitlab.app.web.access import AccessPolicy
from gaitlab.app.web.calibration_panel import CalibrationForm, CalibrationPanel
from gaitlab.app.web.callbacks import guarded
from gaitlab.app.web.controls import ParamPanel
from gaitlab.app.web.drive_panel import TELEOP_MOVES, TELEOP_TURNS, DrivePanel
from gaitlab.app.web.hardware_form import HardwareForm
from gaitlab.app.web.lock import ControlLock
from gaitlab.app.web.plots import LegPlots
from gaitlab.app.web.preset_tab import PresetForm, PresetTab
from gaitlab.app.web.quality_panel import QualityPanel
from gaitlab.app.web.ranges import robot_ranges
from gaitlab.app.web.scene import RobotScene
from gaitlab.app.web.status import ACTION_COLORS, Action, StatusView, describe_status
from gaitlab.app.web.tune_panel import TuneForm, TunePanel
from gaitlab.core.analysis import measure_gait
from gaitlab.core.gaits import GAIT_LABELS
from gaitlab.core.legs import LEG_NAMES
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.robot.generator import preview_cycle
from gaitlab.robot.presets import (
    MAX_PRESET_BYTES,
    PresetLibrary,
)

if TYPE_CHECKING:
    from gaitlab.tune.executors import EpisodeExecutor

__all__ = ["GaitlabApp", "TELEOP_MOVES"]

log = logging.getLogger(__name__)

RENDER_RATE = 30.0
"""Scene updates per second."""
STATUS_EVERY = 6
"""Status text and plots are refreshed every this many rendered frames (5 Hz)."""
CAMERA_POSITION = (0.6, -0.8, 0.5)
"""Initial camera position [m], world frame: front-right of the robot, above."""
CAMERA_LOOK_AT = (0.0, 0.0, 0.15)
NEW_CLIENT_VIEW_FRAMES = 20
"""Rendered frames during which a new browser's camera is put on the default view."""
CAMERA_REFRESH_FRAMES = 15
"""A following camera is sent again every this many frames, even if it seems in place."""


ACTION_ORDER = 25.0
"""Where each browser's status-line button sits among the top-level widgets (after the line)."""


def _show_action(button: viser.GuiButtonHandle, action: Action) -> None:
    button.label = action.value
    button.color = ACTION_COLORS[action]


@dataclass(frozen=True)
class BrowserWidgets:
    """One browser's own widgets (viser's per-client GUI, inside the shared tabs)."""

    action: viser.GuiButtonHandle
    """The status line's button: the one action that helps now (Run, Pause, Arm, ...)."""
    params: ParamPanel
    drive: DrivePanel
    presets: PresetForm
    tune: TuneForm
    hardware: HardwareForm | None = None
    """Hardware only: arming and connection."""
    calibration: CalibrationForm | None = None
    """Hardware only: the calibration inputs."""

    def set_enabled(self, enabled: bool) -> None:
        """Enabled for the browser that may drive, disabled for one that watches."""
        if self.action.disabled == enabled:
            self.action.disabled = not enabled
        self.params.set_enabled(enabled)
        self.drive.set_enabled(enabled)
        self.presets.set_enabled(enabled)
        self.tune.set_enabled(enabled)
        if self.hardware is not None:
            self.hardware.set_enabled(enabled)
        if self.calibration is not None:
            self.calibration.set_enabled(enabled)


class GaitlabApp(PresetTab):
    """The web UI around a control loop (which the app starts in real time and stops on close).

    Args:
        control: the control loop: a :class:`ControlProcess` (its own process), or a
            :class:`Runner` (run in this process, wrapped in a :class:`LocalControl`).
        host, port: where to serve; port 0 picks a free port (see :attr:`port`). A port in
            use is an error (viser alone would silently take the next one).
        presets: the preset library (bundled + the user's).
        preset_name: name shown for the initial parameters.
        allow_origins: web origins besides the server's own that may open the page's websocket
            (see :mod:`gaitlab.app.web.access`).
        token: access token; default: none on loopback, a random one otherwise.

    Raises:
        GaitlabError: the port is in use, or the page could not be protected.
    """

    def __init__(
        self,
        control: Runner | LocalControl | ControlProcess,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        presets: PresetLibrary | None = None,
        preset_name: str = "trot",
        allow_origins: Sequence[str] = (),
        token: str | None = None,
        tune_executor: Callable[[int], EpisodeExecutor] | None = None,
    ) -> None:
        if isinstance(control, Runner):
            control = LocalControl(control, start=False)
        self.control = control
        self._tune_executor = tune_executor
        self.model = control.model
        self.presets = presets if presets is not None else PresetLibrary()
        self.lock = ControlLock()
        self._params: GaitParams = control.params
        self._edit_lock = threading.Lock()
        self._render_paused = threading.Event()
        self._frame_lock = threading.Lock()
        """Held while a frame is drawn (:meth:`pause_rendering` waits for it)."""
        self._stop = threading.Event()
        self.frame_cpu_ms: float | None = None
        """Mean CPU time of one rendered frame [ms] (render thread), for benchmarks."""
        self.frames = 0
        self.last_error: str = ""
        self._followed: dict[int, int] = {}
        self._control_buttons: dict[int, Any] = {}
        self._browsers: dict[int, BrowserWidgets] = {}
        """Each connected browser's own widgets, by client id."""
        self._panels_lock = threading.Lock()
        self._action_lock = threading.Lock()
        """Held while the status-line buttons change (taken before ``_panels_lock``)."""
        self._teleop_stride = self._params.stride_length
        """The teleop stride [m] the holder last set (every browser's slider shows it)."""
        self._build_lock = threading.Lock()
        self._last_mode: Any = None
        self._last_gait = self._params.gait
        self._measured_period: float | None = None
        self.ranges = robot_ranges(self.model)
        self._slider_ranges = {
            name: r
            for name in ("body_height", "stride_length", "stride_height")
            if (r := self.ranges.slider_range(name)) is not None
        }
        self._adopt_standing_height(preset_name)
        self._odometry_note = (
            ""
            if control.info.has_physics
            else "no physics: the body moves as the feet would carry it without slipping"
        )

        self.server = viser_guard.start_server(
            host,
            port,
            make_policy=lambda bound: AccessPolicy.for_server(
                host, bound, allow_origins=allow_origins, token=token
            ),
            max_upload_bytes=MAX_PRESET_BYTES,
            notify=self._notify_dropped,
        )
        self.access = viser_guard.policy_of(self.server.get_port())
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.initial_camera.position = CAMERA_POSITION
        self.server.initial_camera.look_at = CAMERA_LOOK_AT
        self.scene = RobotScene(self.server, self.model)
        self._build_gui(preset_name)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.lock.on_change(self._on_lock_change)
        self.scene.set_preview(preview_cycle(self.model, self._params))
        self._render_thread = threading.Thread(
            target=self._render_loop, name="gaitlab-render", daemon=True
        )
        if isinstance(control, LocalControl) and not control.running:
            control.runner.start()
        self._render_thread.start()

    # -- GUI --------------------------------------------------------------------------------

    def _build_gui(self, preset_name: str) -> None:
        gui = self.server.gui
        backend = self.control.info
        # Explicit orders: each browser's own status-line button goes between the line and
        # the control line (ACTION_ORDER), above everything: always in view.
        gui.add_markdown(f"**gaitlab** · {self.model.name} · backend `{backend.name}`", order=10)
        self._state_md = gui.add_markdown("● **starting**", order=20)
        self._status_view: StatusView | None = None
        self._control_md = gui.add_markdown(
            "Control: free — change any value to take it.", order=30
        )
        if backend.needs_arming:
            # Hardware: the e-stop sits above everything and works for every browser.
            self._estop_btn = gui.add_button(
                "E-STOP",
                color="red",
                icon=viser.Icon.HAND_STOP,
                hint="Latches the emergency stop on the robot; works for everyone",
                order=40,
            )
            self._estop_btn.on_click(self._on_estop)
            self._hw_md = gui.add_markdown("hardware: connecting…", order=50)
        tabs = gui.add_tab_group(order=60)
        self._gait_tab = tabs.add_tab("Gait")
        with self._gait_tab:
            self._cycle_md = gui.add_markdown("")
            self._param_md = gui.add_markdown(self._ranges_text())
            self._refusal_md = gui.add_markdown("")
            # The parameter widgets are each browser's own (see _on_connect).
        self._drive_tab = tabs.add_tab("Drive")
        with self._drive_tab:
            # Shared: it works for everyone, always. Run / Pause is the status line's button;
            # Reset, the speed and the teleop pad are each browser's own (see _on_connect).
            self._stop_btn = gui.add_button(
                "■ STOP", color="red", hint="Stops the robot in place; works for everyone"
            )
            self._stop_btn.on_click(self._on_stop)
        if backend.needs_arming:
            with tabs.add_tab("Hardware"):
                self._build_hardware_tab(gui)
        self._presets_tab = tabs.add_tab("Presets")
        with self._presets_tab:
            self._build_presets_tab(gui, preset_name)
        with tabs.add_tab("Quality"):
            self.quality = QualityPanel(
                gui,
                render_rate=RENDER_RATE,
                has_contacts=backend.has_physics,
                mass=self.model.mass,
            )
        self._tune_tab = tabs.add_tab("Tune")
        with self._tune_tab:
            self.tune = TunePanel(
                gui, self, robot=str(self.model.urdf_path), make_executor=self._tune_executor
            )
        with tabs.add_tab("Status"):
            self._status_md = gui.add_markdown("starting…")
            self.plots = LegPlots(gui)
        self._update_cycle_text()

    def _build_hardware_tab(self, gui: viser.GuiApi) -> None:
        """The shared part: Disarm (everyone, like the E-STOP), the link statistics, the
        ghost and the calibration session; each browser's controls go into the folders."""
        self.scene.enable_ghost()
        self._safety_folder = gui.add_folder("Safety and connection")
        with self._safety_folder:
            disarm = gui.add_button("Disarm", hint="Stops the robot; works for everyone")
            disarm.on_click(self._on_disarm)
            self._link_md = gui.add_markdown("", order=1e9)  # below each browser's controls
        ghost = gui.add_checkbox("Show commanded pose (ghost)", initial_value=True)
        ghost.on_update(lambda e: self.scene.show_ghost(bool(e.target.value)))
        self._calibration_folder = gui.add_folder(
            "Calibration (paused, armed)", expand_by_default=False
        )
        with self._calibration_folder:
            self.calibration = CalibrationPanel(
                gui, CalibrationAccess(self.control), may_control=self._may_control
            )

    @guarded
    def _on_disarm(self, _event: viser.GuiEvent) -> None:
        self.control.disarm()  # anyone, always: stopping is never refused

    @guarded
    def _on_arm(self, event: viser.GuiEvent, _form: HardwareForm) -> None:
        self._command(event, self.control.arm)

    @guarded
    def _on_clear_estop(self, event: viser.GuiEvent, _form: HardwareForm) -> None:
        self._command(event, self.control.clear_estop)

    @guarded
    def _on_reconnect(self, event: viser.GuiEvent, form: HardwareForm) -> None:
        self._command(event, lambda: self.control.reconnect(str(form.port.value) or None))

    @guarded
    def _on_estop(self, event: viser.GuiEvent) -> None:
        self.control.estop()  # anyone, always

    # -- connections and the control lock --------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with client.gui.add_folder("This browser", order=-100):
            client.gui.add_markdown(f"You are browser **#{client.client_id}**.")
            # One button; its label is what it will do for this browser now.
            button = client.gui.add_button(self._control_label(client.client_id))
            button.on_click(lambda e: self._toggle_control(e.client))
        self._control_buttons[client.client_id] = button
        try:
            widgets = self._build_browser_widgets(client)
            widgets.params.show(self._params)
            with self._action_lock, self._panels_lock:  # no stale enabled state or action
                self._browsers[client.client_id] = widgets
                widgets.set_enabled(self.lock.holder in (None, client.client_id))
                if self._status_view is not None:
                    _show_action(widgets.action, self._status_view.action)
        except (KeyError, RuntimeError):
            # viser removes a browser's widgets when it leaves, also halfway through building
            # them ("KeyError: <container uuid>", "Cannot assign to ... on a removed ...").
            if client.client_id in self.server.get_clients():
                raise
        if client.client_id not in self.server.get_clients():
            # It left while its widgets were being built (its disconnect hook already ran).
            self._forget_browser(client.client_id)

    def _build_browser_widgets(self, client: viser.ClientHandle) -> BrowserWidgets:
        """This browser's own widgets, inside the shared tabs: disabled while another browser
        holds control, and always showing the values in force."""
        view = self._status_view
        action = view.action if view is not None else Action.PAUSE
        button = client.gui.add_button(
            action.value, color=ACTION_COLORS[action], order=ACTION_ORDER
        )
        button.on_click(self._on_action)
        with self._build_lock:  # one `with tab` at a time (viser's rule)
            with self._gait_tab:
                panel = ParamPanel(
                    client.gui, self._params, self._on_widget, ranges=self._slider_ranges
                )
            with self._drive_tab:
                drive = DrivePanel(
                    client.gui,
                    stride=self._teleop_stride,
                    speed=self.control.speed if self.control.info.teleports else None,
                    on_reset=self._reset,
                    on_speed=self._on_speed,
                    on_move=self._on_move,
                    on_turn=self._on_turn,
                    on_stride=self._on_stride,
                )
            with self._presets_tab:
                presets = self._build_preset_form(client.gui)
            with self._tune_tab:
                tune = self.tune.add_form(client.client_id, client.gui)
            hardware = calibration = None
            if self.control.info.needs_arming:
                with self._safety_folder:
                    hardware = HardwareForm(
                        client.gui,
                        self.control.info.device,
                        on_arm=self._on_arm,
                        on_clear_estop=self._on_clear_estop,
                        on_reconnect=self._on_reconnect,
                    )
                with self._calibration_folder:
                    calibration = self.calibration.add_form(client.client_id, client.gui)
        return BrowserWidgets(button, panel, drive, presets, tune, hardware, calibration)

    def _forget_browser(self, client_id: int) -> None:
        with self._panels_lock:
            self._browsers.pop(client_id, None)
        self.tune.remove_form(client_id)
        if self.control.info.needs_arming:
            self.calibration.remove_form(client_id)

    def _control_label(self, client_id: int) -> str:
        holder = self.lock.holder
        if holder == client_id:
            return "Release control"
        return "Take control" if holder is None else f"Control held by #{holder}"

    @guarded
    def _toggle_control(self, client: viser.ClientHandle | None) -> None:
        if client is None:
            return
        if self.lock.holder == client.client_id:
            self.lock.release(client.client_id)
        else:
            self._take(client)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self._followed.pop(client.client_id, None)
        self._control_buttons.pop(client.client_id, None)
        self._forget_browser(client.client_id)
        if self.lock.drop(client.client_id):
            log.info("controlling browser #%s left: stopping the robot in place", client.client_id)
            self.control.pause()

    def _take(self, client: viser.ClientHandle | None) -> None:
        if client is None:
            return
        if not self.lock.take(client.client_id):
            client.add_notification(
                "Control is held",
                f"Browser #{self.lock.holder} holds control; it must release it first.",
                color="yellow",
                auto_close_seconds=5.0,
            )

    def _on_lock_change(self, holder: int | None) -> None:
        self._control_md.content = (
            "Control: free — change any value to take it."
            if holder is None
            else f"Control: held by browser **#{holder}** (others watch read-only)."
        )
        for client_id, button in list(self._control_buttons.items()):
            button.label = self._control_label(client_id)
        self._for_each_browser(
            lambda client_id, widgets: widgets.set_enabled(holder in (None, client_id))
        )

    def _may_control(self, client: viser.ClientHandle | None) -> bool:
        """True if ``client`` holds control, taking it when it is free."""
        if client is None:
            return False
        if self.lock.take(client.client_id):
            return True
        self.last_error = f"read-only: browser #{self.lock.holder} holds control"
        client.add_notification(
            "Read-only",
            f"Browser #{self.lock.holder} holds control.",
            color="yellow",
            auto_close_seconds=4.0,
        )
        return False

    # -- parameters ------------------------------------------------------------------------

    @property
    def params(self) -> GaitParams:
        """The parameters the UI last sent to the runner."""
        return self._params

    def change_params(self, client_id: int | None, **changes: Any) -> GaitParams:
        """Apply SI-valued ``changes`` for ``client_id`` (who must hold control).

        Raises:
            GaitlabError: read-only client, or an invalid value; nothing changes.
        """
        self._require_control(client_id)
        return self._set_params(lambda p: p.replace(**changes))

    @property
    def panels(self) -> dict[int, ParamPanel]:
        """Each connected browser's parameter widgets, by client id (a copy)."""
        with self._panels_lock:
            return {client_id: w.params for client_id, w in self._browsers.items()}

    @property
    def drives(self) -> dict[int, DrivePanel]:
        """Each connected browser's Drive tab widgets, by client id (a copy)."""
        with self._panels_lock:
            return {client_id: w.drive for client_id, w in self._browsers.items()}

    @property
    def preset_forms(self) -> dict[int, PresetForm]:
        """Each connected browser's Presets tab form, by client id (a copy)."""
        with self._panels_lock:
            return {client_id: w.presets for client_id, w in self._browsers.items()}

    @property
    def preset_form(self) -> PresetForm | None:
        """The Presets tab form of the first browser still connected (None without one)."""
        forms = self.preset_forms
        return forms[min(forms)] if forms else None

    @property
    def action_button(self) -> viser.GuiButtonHandle | None:
        """The status-line button of the first browser still connected (None without one)."""
        with self._panels_lock:
            first = min(self._browsers, default=None)
            return self._browsers[first].action if first is not None else None

    @property
    def panel(self) -> ParamPanel | None:
        """The parameter widgets of the first browser still connected (None without one)."""
        panels = self.panels
        return panels[min(panels)] if panels else None

    def _show_params(self, params: GaitParams) -> None:
        """Every browser's widgets show ``params`` (the holder's change is seen by all)."""
        self._for_each_browser(lambda _client_id, widgets: widgets.params.show(params))

    def _for_each_browser(self, action: Callable[[int, BrowserWidgets], None]) -> None:
        """Apply ``action`` to every browser's widgets, under the lock that _on_connect takes
        (so a browser that connects meanwhile gets the same state); a browser that has just
        left (viser removed its widgets before our disconnect hook ran) is forgotten."""
        with self._panels_lock:
            for client_id, widgets in list(self._browsers.items()):
                try:
                    action(client_id, widgets)
                except RuntimeError:  # "Cannot assign to ... on a removed GuiSliderHandle"
                    self._browsers.pop(client_id, None)

    def take_control(self, client_id: int | None) -> bool:
        """Whether ``client_id`` holds control now (taken if it was free)."""
        return client_id is not None and self.lock.take(client_id)

    def _require_control(self, client_id: int | None) -> None:
        """Take control for ``client_id`` if free; raise if another browser holds it."""
        if client_id is None or not self.lock.take(client_id):
            raise GaitlabError(f"read-only: browser #{self.lock.holder} holds control")

    def _set_params(self, make: Callable[[GaitParams], GaitParams]) -> GaitParams:
        with self._edit_lock:
            new = make(self._params)
            self.control.set_params(new)  # validates (body height vs the robot): may raise
            old, self._params = self._params, new
        if new.gait != old.gait or new.phase_offsets != old.phase_offsets:
            latest = self.control.latest
            self.plots.clear(latest.t if latest is not None else 0.0)  # one gait per plot
        self._show_params(new)
        self.scene.set_preview(preview_cycle(self.model, new))
        self._update_cycle_text()
        return new

    @guarded
    def _on_widget(self, name: str, value: Any, client_id: int | None) -> None:
        try:
            self.change_params(client_id, **ParamPanel.changes_for(name, value, self._params))
        except (GaitlabError, ValueError) as exc:
            self._show_params(self._params)  # the widget goes back to the value in force
            self._show_error(f"Refused, nothing changed: {exc}", client_id, where=self._refusal_md)
            return
        self._refusal_md.content = ""

    def _update_cycle_text(self) -> None:
        p = self._params
        label = GAIT_LABELS.get(p.gait, p.gait)
        preview = self.scene.preview
        warn = ""
        if preview is not None and not preview.ok.all():
            legs = [LEG_NAMES[k] for k in range(4) if not preview.ok[:, k].all()]
            warn = f"\n\n⚠ **Unreachable** for {', '.join(legs)}: magenta parts of the trajectory are held at the last reachable target."
        measured = ""
        if self._measured_period is not None:
            measured = f" · measured {1.0 / self._measured_period:.2f} Hz"
        self._cycle_md.content = (
            f"**Gait cycle {p.cycle_frequency:.2f} Hz** (period {p.cycle_period * 1000:.0f} ms: "
            f"stance π/ω_sw + swing π/(β ω_sw)){measured} · duty factor {p.duty_factor:.2f} · "
            f"{label}{warn}"
        )

    def _ranges_text(self) -> str:
        r = self.ranges
        lo, hi = r.body_height
        return (
            f"Sliders fit the {self.model.name}: body height {lo:.3f}-{hi:.3f} m (stands at "
            f"{r.standing_height:.3f} m), stride length up to {r.stride_length[1]:.3f} m, "
            f"height up to {r.stride_height[1]:.3f} m. Type a value into a box and press Enter."
        )

    # -- buttons -----------------------------------------------------------------------------

    @guarded
    def _command(self, event: viser.GuiEvent, action: Callable[[], None]) -> None:
        if self._may_control(event.client):
            action()

    @guarded
    def _reset(self, event: viser.GuiEvent) -> None:
        if self._may_control(event.client):
            self.reset()

    def reset(self) -> None:
        """Back to the start pose; the paths, trails and plots start afresh."""
        self.control.reset()
        self.scene.reset_paths()
        self.plots.clear(-math.inf)
        self._measured_period = None

    @guarded
    def _on_action(self, event: viser.GuiEvent) -> None:
        """The status line's button: the one action that helps in the current state."""
        view = self._status_view
        if view is None or not self._may_control(event.client):
            return
        action = view.action
        if action is Action.PAUSE:
            self.control.pause()
        elif action is Action.RUN:
            self.control.resume()
        elif action is Action.RESET:
            self.reset()
        elif action is Action.ARM:
            self.control.arm()
        elif action is Action.RECONNECT:
            self.control.reconnect(None)
        elif action is Action.CLEAR_ESTOP:
            self.control.clear_estop()
        elif action is Action.RESTART:
            self.control.restart()
        else:
            assert_never(action)

    @guarded
    def _on_speed(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if self._may_control(event.client):
            self.control.set_speed(float(event.target.value))
        speed = self.control.speed  # the holder's value, for everyone (a refusal snaps back)
        self._for_each_browser(lambda _client_id, widgets: widgets.drive.show(speed=speed))

    @guarded
    def _on_stride(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if self._may_control(event.client):
            self._teleop_stride = float(event.target.value)
        stride = self._teleop_stride
        self._for_each_browser(lambda _client_id, widgets: widgets.drive.show(stride=stride))

    @guarded
    def _on_stop(self, event: viser.GuiEvent) -> None:
        self.stop_robot()

    def stop_robot(self) -> None:
        """Stop in place (stride shrinks to a standing pose). Anyone may; it always wins."""
        self.control.pause()

    @guarded
    def _on_move(self, event: viser.GuiEvent) -> None:
        if not self._may_control(event.client):
            return
        self.teleop(event.client.client_id, direction_deg=TELEOP_MOVES[event.target.value], turn=0)

    @guarded
    def _on_turn(self, event: viser.GuiEvent) -> None:
        if not self._may_control(event.client):
            return
        self.teleop(
            event.client.client_id, direction_deg=0.0, turn=TELEOP_TURNS[event.target.value]
        )

    def teleop(self, client_id: int, *, direction_deg: float, turn: int) -> None:
        """Walk in a direction (and turn), at the teleop stride; the same parameters as the
        sliders. Resumes walking if stopped."""
        self.change_params(
            client_id,
            direction=math.radians(direction_deg),
            turn_direction=turn,
            stride_length=self._teleop_stride,
        )
        self.control.resume()

    # -- errors ------------------------------------------------------------------------------

    def _show_error(self, message: str, client_id: int | None = None, *, where: Any = None) -> None:
        self.last_error = message
        log.warning("%s", message)
        if where is not None:
            where.content = f"⚠ **{message}**"
        client = self.server.get_clients().get(client_id) if client_id is not None else None
        if client is not None:
            client.add_notification("gaitlab", message, color="red", auto_close_seconds=8.0)

    def _notify_dropped(self, client_id: int, message: str) -> None:
        """A browser's message was refused (bad value, oversize upload): tell that browser."""
        self.last_error = message
        client = self.server.get_clients().get(client_id)
        if client is not None:
            client.add_notification(
                "Refused, nothing changed", message, color="red", auto_close_seconds=8.0
            )

    # -- rendering ---------------------------------------------------------------------------

    def pause_rendering(self) -> None:
        """Stop posting scene, plot and panel updates (tests quiesce the page with it); the
        status line above the tabs stays live. Returns once a frame being drawn is done."""
        self._render_paused.set()
        with self._frame_lock:
            pass

    def resume_rendering(self) -> None:
        self._render_paused.clear()

    def _render_loop(self) -> None:
        period = 1.0 / RENDER_RATE
        deadline = time.monotonic()
        cpu_total, cpu_frames = 0.0, 0
        while not self._stop.is_set():
            deadline += period
            # Nobody watching: no scene updates (they cost a quarter of a core); a browser
            # that connects gets the current scene from viser's replay, then live frames.
            watched = bool(self.server.get_clients())
            if not watched:
                self._followed.clear()  # a frame may have re-added a browser that just left
            if self._render_paused.is_set() and watched:
                # The scene is frozen (tests quiesce the page), the status line stays live.
                snap = self.control.latest
                try:
                    if snap is not None:
                        self._update_state_line(snap)
                except Exception:  # a bad frame must not end the loop
                    log.exception("status line update failed")
            elif watched:
                c0 = time.thread_time()
                try:
                    with self._frame_lock:
                        if not self._render_paused.is_set():  # paused meanwhile: no frame
                            self._render_frame()
                except Exception:  # a bad frame must not end the loop
                    log.exception("render frame failed")
                cpu_total += time.thread_time() - c0
                cpu_frames += 1
                self.frames += 1
                if cpu_frames >= 30:
                    self.frame_cpu_ms = 1000.0 * cpu_total / cpu_frames
                    cpu_total, cpu_frames = 0.0, 0
            delay = deadline - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                deadline = time.monotonic()

    def _render_frame(self) -> None:
        snap = self.control.latest
        if snap is None:
            return
        with self.server.atomic():
            self.scene.update(snap)
        self._follow_camera(snap)
        self.quality.add(snap)
        self._update_state_line(snap)  # every frame: a fall shows within one frame period
        if self.frames % STATUS_EVERY == 0:
            self._update_status(snap)
            self._update_plots()
            self.quality.refresh()

    def _follow_camera(self, snap: RunnerSnapshot) -> None:
        """Keep the camera of every browser that asks for it ("Camera follows the robot",
        ticked by default) looking at the body (its view angle and distance stay the user's:
        only the point looked at moves with the robot in the ground plane).

        Idempotent and newest-wins: each update is the whole desired camera (position and
        look-at), and it is sent again every :data:`CAMERA_REFRESH_FRAMES` frames even when
        the server's copy of the camera already matches, so a browser that lagged, dropped or
        overrode an update catches up by itself (viser keeps only the newest camera message
        for a slow browser)."""
        target = np.array([*snap.state.base_position[:2], CAMERA_LOOK_AT[2]])
        clients = self.server.get_clients()
        drives = self.drives
        for gone in self._followed.keys() - clients.keys():
            # A browser that left while this frame was being drawn (the disconnect callback
            # runs on another thread): forget it here too, or churn would leave entries.
            self._followed.pop(gone, None)
        for client_id, client in clients.items():
            drive = drives.get(client_id)
            if drive is not None and not drive.follow.value:
                continue
            camera = client.camera
            # One read of each: the event loop may replace them with the browser's report.
            look_at = np.array(camera.look_at, dtype=float)
            position = np.array(camera.position, dtype=float)
            seen = self._followed.get(client_id, 0)
            self._followed[client_id] = seen + 1
            if seen < NEW_CLIENT_VIEW_FRAMES:
                # A new browser starts from the default view, centred on the robot (repeated for
                # a few frames: the page applies its own initial camera once it is up).
                offset = np.subtract(CAMERA_POSITION, CAMERA_LOOK_AT)
            else:
                offset = position - look_at
                at_target = np.linalg.norm(look_at - target) < 1e-3
                if at_target and seen % CAMERA_REFRESH_FRAMES:
                    continue
            if not (np.all(np.isfinite(offset)) and np.linalg.norm(offset) > 1e-3):
                offset = np.subtract(CAMERA_POSITION, CAMERA_LOOK_AT)
            with client.atomic():
                # viser moves look_at along with position: set position first, then look_at.
                camera.position = target + offset
                camera.look_at = target

    def _update_state_line(self, snap: RunnerSnapshot) -> None:
        """The status line above the tabs and its button (sent only when they change)."""
        control = self.control
        view = describe_status(
            snap,
            control.status,
            needs_arming=control.info.needs_arming,
            odometry=self._odometry_note,
            lost=control.lost_reason,
        )
        previous = self._status_view
        if previous is not None and previous.markdown == view.markdown:
            return
        self._state_md.content = view.markdown
        with self._action_lock:  # a browser connecting meanwhile gets this view's action
            if previous is None or previous.action != view.action:
                self._for_each_browser(lambda _client_id, w: _show_action(w.action, view.action))
            self._status_view = view  # published last: whoever reads it sees the widgets updated

    def _update_status(self, snap: RunnerSnapshot) -> None:
        lines = [
            f"**{snap.mode.value}** · control {snap.tick_rate:.0f} Hz · overruns {snap.overruns} · t {snap.t:.1f} s",
            f"path walked {snap.path_length:.2f} m · straight-line distance {snap.distance:.2f} m · heading {math.degrees(snap.heading):+.1f}° · gait {GAIT_LABELS.get(snap.params.gait, snap.params.gait)}",
        ]
        t, phase, _stance = self.control.history()
        keep = t >= self.plots.since
        t, phase = t[keep], phase[keep]
        m = measure_gait(t, phase) if len(t) > 10 else None
        if m is not None:
            offsets = " ".join(
                f"{n} {math.degrees(v):.0f}°"
                for n, v in zip(LEG_NAMES, m.relative_phase, strict=True)
            )
            duty = " ".join(f"{d:.2f}" for d in m.duty_factor)
            lines.append(
                f"measured: lift-off lead vs LF {offsets} · duty {duty} · cycle {1.0 / m.period:.2f} Hz (period {m.period * 1000:.0f} ms)"
            )
            if self._measured_period is None or abs(m.period - self._measured_period) > 1e-4:
                self._measured_period = m.period
                self._update_cycle_text()
        if snap.ik_failures:
            lines.append(
                f"⚠ {snap.ik_failures} ticks with an unreachable foot target (held at the last good one)"
            )
        if snap.fall:
            lines.append(f"⚠ **fallen**: {snap.fall} — press Reset")
        if snap.error:
            lines.append(f"⚠ control loop error: {snap.error}")
        status = self.control.status
        if not status.link_ok or status.estopped or not status.armed:
            lines.append(f"backend: {status.message}")
        self._status_md.content = "  \n".join(lines)
        if self.control.info.needs_arming:
            state = (
                "E-STOP LATCHED" if status.estopped else ("armed" if status.armed else "disarmed")
            )
            link = "link ok" if status.link_ok else "**LINK LOST**"
            self._hw_md.content = f"hardware: **{state}** · {link} · {status.message}"
            stats = " · ".join(f"{k} {v:.3g}" for k, v in sorted(status.stats.items()))
            self._link_md.content = stats or "no statistics yet"
            self.calibration.refresh()

    def _update_plots(self) -> None:
        self.plots.update(*self.control.history())

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The address to open on this machine (with the access token, if one is required)."""
        host = self.server.get_host()
        return self.access.url("127.0.0.1" if host in ("0.0.0.0", "", "::") else host)

    def urls(self) -> list[str]:
        """Every address to open the page at: this machine's, and for a server on all
        interfaces, the host name and addresses other machines may use."""
        host = self.server.get_host()
        if host not in ("0.0.0.0", "", "::"):
            return [self.url]
        names = [socket.gethostname()]
        with contextlib.suppress(OSError):
            for *_, sockaddr in socket.getaddrinfo(names[0], None, type=socket.SOCK_STREAM):
                if not ipaddress.ip_address(sockaddr[0]).is_loopback:
                    names.append(sockaddr[0])
        return [self.url, *(self.access.url(n) for n in dict.fromkeys(names))]

    def bound_addresses(self) -> list[str]:
        """``host:port`` of every socket the server listens on, as the OS reports them."""
        return viser_guard.bound_addresses(self.port)

    def close(self) -> None:
        """Stop rendering, the control loop (e-stop on hardware) and the server. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._render_thread.join(timeout=2.0)
        self.tune.tuning.close()
        try:
            self.control.close()  # stops the loop; hardware: e-stop, port closed
        finally:
            self.server.stop()
            viser_guard.unregister_policy(self.port)
