"""Each browser's own widgets and the control lock (a part of
:class:`~gaitlab.app.web.app.GaitlabApp`, kept in its own module).

Every browser that connects builds its own widgets with viser's per-client GUI, inside the
shared tabs (:class:`BrowserWidgets`): the status line's button, the Gait, Drive, Presets and
Tune controls and, on hardware, arming, connection and calibration. One browser at a time
holds control (:class:`~gaitlab.app.web.lock.ControlLock`); the others' widgets are disabled
and show the holder's values. Stopping (STOP, E-STOP, Disarm) is for everyone.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import viser

from gaitlab.app.web.calibration_panel import CalibrationForm
from gaitlab.app.web.callbacks import guarded
from gaitlab.app.web.controls import ParamPanel
from gaitlab.app.web.drive_panel import DrivePanel
from gaitlab.app.web.hardware_form import HardwareForm
from gaitlab.app.web.preset_tab import PresetForm
from gaitlab.app.web.status import ACTION_COLORS, Action
from gaitlab.app.web.tune_panel import TuneForm
from gaitlab.errors import GaitlabError

if TYPE_CHECKING:
    from gaitlab.app.web.app import GaitlabApp

__all__ = ["ACTION_ORDER", "BrowserWidgets", "Browsers"]

log = logging.getLogger("gaitlab.app.web.app")

ACTION_ORDER = 25.0
"""Where each browser's status-line button sits among the top-level widgets (after the line)."""


def show_action(button: viser.GuiButtonHandle, action: Action) -> None:
    """A status-line button shows ``action``."""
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


class Browsers:
    """The browsers' widgets and the control lock; mixed into :class:`GaitlabApp`."""

    def _on_connect(self: GaitlabApp, client: viser.ClientHandle) -> None:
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
                    show_action(widgets.action, self._status_view.action)
        except (KeyError, RuntimeError):
            # viser removes a browser's widgets when it leaves, also halfway through building
            # them ("KeyError: <container uuid>", "Cannot assign to ... on a removed ...").
            if client.client_id in self.server.get_clients():
                raise
        if client.client_id not in self.server.get_clients():
            # It left while its widgets were being built (its disconnect hook already ran).
            self._forget_browser(client.client_id)

    def _build_browser_widgets(self: GaitlabApp, client: viser.ClientHandle) -> BrowserWidgets:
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
                tune = self.tune.add_form(client.gui)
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
                    calibration = self.calibration.add_form(client.gui)
        return BrowserWidgets(button, panel, drive, presets, tune, hardware, calibration)

    def _forget_browser(self: GaitlabApp, client_id: int) -> None:
        with self._panels_lock:
            self._browsers.pop(client_id, None)

    def _control_label(self: GaitlabApp, client_id: int) -> str:
        holder = self.lock.holder
        if holder == client_id:
            return "Release control"
        return "Take control" if holder is None else f"Control held by #{holder}"

    @guarded
    def _toggle_control(self: GaitlabApp, client: viser.ClientHandle | None) -> None:
        if client is None:
            return
        if self.lock.holder == client.client_id:
            self.lock.release(client.client_id)
        else:
            self._take(client)

    def _on_disconnect(self: GaitlabApp, client: viser.ClientHandle) -> None:
        self._followed.pop(client.client_id, None)
        self._control_buttons.pop(client.client_id, None)
        self._forget_browser(client.client_id)
        if self.lock.drop(client.client_id):
            log.info("controlling browser #%s left: stopping the robot in place", client.client_id)
            self.control.pause()

    def _take(self: GaitlabApp, client: viser.ClientHandle | None) -> None:
        if client is None:
            return
        if not self.lock.take(client.client_id):
            client.add_notification(
                "Control is held",
                f"Browser #{self.lock.holder} holds control; it must release it first.",
                color="yellow",
                auto_close_seconds=5.0,
            )

    def _on_lock_change(self: GaitlabApp, holder: int | None) -> None:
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

    def _may_control(self: GaitlabApp, client: viser.ClientHandle | None) -> bool:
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

    def _parts(self: GaitlabApp, part: str) -> dict[int, Any]:
        """One field of :class:`BrowserWidgets` for each connected browser, by client id."""
        with self._panels_lock:
            return {client_id: getattr(w, part) for client_id, w in self._browsers.items()}

    def _first(self: GaitlabApp, part: str) -> Any:
        """That field of the first browser still connected (None without one)."""
        parts = self._parts(part)
        return parts[min(parts)] if parts else None

    @property
    def panels(self: GaitlabApp) -> dict[int, ParamPanel]:
        """Each connected browser's parameter widgets, by client id (a copy)."""
        return self._parts("params")

    @property
    def drives(self: GaitlabApp) -> dict[int, DrivePanel]:
        """Each connected browser's Drive tab widgets, by client id (a copy)."""
        return self._parts("drive")

    @property
    def preset_forms(self: GaitlabApp) -> dict[int, PresetForm]:
        """Each connected browser's Presets tab form, by client id (a copy)."""
        return self._parts("presets")

    @property
    def tune_forms(self: GaitlabApp) -> dict[int, TuneForm]:
        """Each connected browser's Tune tab form, by client id (a copy)."""
        return self._parts("tune")

    @property
    def panel(self: GaitlabApp) -> ParamPanel | None:
        """The parameter widgets of the first browser still connected (None without one)."""
        return self._first("params")

    @property
    def preset_form(self: GaitlabApp) -> PresetForm | None:
        """The Presets tab form of the first browser still connected (None without one)."""
        return self._first("presets")

    @property
    def action_button(self: GaitlabApp) -> viser.GuiButtonHandle | None:
        """The status-line button of the first browser still connected (None without one)."""
        return self._first("action")

    def _for_each_browser(self: GaitlabApp, action: Callable[[int, BrowserWidgets], None]) -> None:
        """Apply ``action`` to every browser's widgets, under the lock that _on_connect takes
        (so a browser that connects meanwhile gets the same state); a browser that has just
        left (viser removed its widgets before our disconnect hook ran) is forgotten."""
        with self._panels_lock:
            for client_id, widgets in list(self._browsers.items()):
                try:
                    action(client_id, widgets)
                except RuntimeError:  # "Cannot assign to ... on a removed GuiSliderHandle"
                    self._browsers.pop(client_id, None)

    def take_control(self: GaitlabApp, client_id: int | None) -> bool:
        """Whether ``client_id`` holds control now (taken if it was free)."""
        return client_id is not None and self.lock.take(client_id)

    def _require_control(self: GaitlabApp, client_id: int | None) -> None:
        """Take control for ``client_id`` if free; raise if another browser holds it."""
        if client_id is None or not self.lock.take(client_id):
            raise GaitlabError(f"read-only: browser #{self.lock.holder} holds control")
