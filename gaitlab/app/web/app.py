"""The gaitlab web app: one viser server around a running :class:`Runner`.

Data flow: a widget change -> :meth:`GaitlabApp.change_params` (validates, builds a new
immutable :class:`GaitParams`, hands it to the runner's mailbox) -> the control loop swaps it in
at its next tick. A button -> a runner command (pause, resume, reset, ...). UI callbacks never
touch the backend, the generator or the simulator. A render thread reads the runner's latest
snapshot at 30 Hz and poses the scene; it is decoupled from the 300 Hz control loop.

Several browsers may be open: all see the robot; one at a time holds control
(:class:`ControlLock`). When the holder disconnects, control is freed and the robot is brought
to a stop in place. Stop works for everyone, always.
"""

from __future__ import annotations

import contextlib
import functools
import ipaddress
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import viser

from gaitlab.app.runner import Runner, RunnerSnapshot
from gaitlab.app.web import viser_guard
from gaitlab.app.web.access import AccessPolicy
from gaitlab.app.web.controls import ParamPanel
from gaitlab.app.web.lock import ControlLock
from gaitlab.app.web.quality_panel import QualityPanel
from gaitlab.app.web.scene import RobotScene
from gaitlab.core.analysis import measure_gait
from gaitlab.core.gaits import GAIT_LABELS
from gaitlab.core.legs import LEG_NAMES
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError, PresetError
from gaitlab.robot.generator import preview_cycle
from gaitlab.robot.presets import (
    MAX_PRESET_BYTES,
    Preset,
    PresetExistsError,
    PresetLibrary,
    check_preset_name,
    preset_from_json,
    preset_to_json,
)

__all__ = ["GaitlabApp", "TELEOP_MOVES"]

log = logging.getLogger(__name__)

RENDER_RATE = 30.0
"""Scene updates per second."""
STATUS_EVERY = 6
"""Status text and plots are refreshed every this many rendered frames (5 Hz)."""
TELEOP_MOVES: dict[str, float] = {
    "◀ left": 90.0,
    "▲ forward": 0.0,
    "▼ back": 180.0,
    "▶ right": -90.0,
}
"""Teleop pad: button -> direction of travel [deg]."""
TELEOP_TURNS: dict[str, int] = {"⟲ turn left": 1, "⟳ turn right": -1}
"""Teleop pad: button -> turn direction d."""
CAMERA_POSITION = (0.6, -0.8, 0.5)
"""Initial camera position [m], world frame: front-right of the robot, above."""
CAMERA_LOOK_AT = (0.0, 0.0, 0.15)
NEW_CLIENT_VIEW_FRAMES = 20
"""Rendered frames during which a new browser's camera is put on the default view."""
_LEG_STROKES = ("#e6503c", "#3c8ce6", "#f0aa28", "#5abe5a")


def _leg_plot(gui: viser.GuiApi, title: str, y_range: tuple[float, float], *, fill: bool) -> Any:
    """A uPlot of one series per leg against time."""
    series = [
        {
            "label": n,
            "stroke": c,
            "width": 2 if fill else 1.5,
            **({"fill": c + "66"} if fill else {}),
        }
        for n, c in zip(LEG_NAMES, _LEG_STROKES, strict=True)
    ]
    return gui.add_uplot(
        data=(np.zeros(2), *(np.zeros(2) for _ in LEG_NAMES)),
        series=({"label": "t [s]"}, *series),
        scales={"x": {"time": False, "auto": True}, "y": {"auto": False, "range": list(y_range)}},
        title=title,
        aspect=2.0,
    )


def _guarded(fn: Callable[..., None]) -> Callable[..., None]:
    """Wrap a UI callback: an exception is logged and shown, never propagated."""

    @functools.wraps(fn)
    def wrapper(self: GaitlabApp, *args: Any, **kwargs: Any) -> None:
        try:
            fn(self, *args, **kwargs)
        except Exception as exc:  # a callback must never take anything down
            log.exception("UI callback %s failed", fn.__name__)
            self._show_error(f"{type(exc).__name__}: {exc}")

    return wrapper


class GaitlabApp:
    """The web UI around ``runner`` (which the app starts in real time and stops on close).

    Args:
        runner: the control loop (built with the backend of the caller's choice).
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
        runner: Runner,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        presets: PresetLibrary | None = None,
        preset_name: str = "trot",
        allow_origins: Sequence[str] = (),
        token: str | None = None,
    ) -> None:
        self.runner = runner
        self.model = runner.generator.model
        self.presets = presets if presets is not None else PresetLibrary()
        self.lock = ControlLock()
        self._params: GaitParams = runner.params
        self._edit_lock = threading.Lock()
        self._render_paused = threading.Event()
        self._stop = threading.Event()
        self.frame_cpu_ms: float | None = None
        """Mean CPU time of one rendered frame [ms] (render thread), for benchmarks."""
        self.frames = 0
        self.last_error: str = ""
        self._followed: dict[int, int] = {}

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
        if not runner.running:
            runner.start()
        self._render_thread.start()

    # -- GUI --------------------------------------------------------------------------------

    def _build_gui(self, preset_name: str) -> None:
        gui = self.server.gui
        backend = self.runner.backend
        gui.add_markdown(f"**gaitlab** · {self.model.name} · backend `{backend.name}`")
        self._control_md = gui.add_markdown("Control: free — change any value to take it.")
        if backend.needs_arming:
            # Hardware: the e-stop sits above everything and works for every browser.
            self._estop_btn = gui.add_button(
                "E-STOP",
                color="red",
                icon=viser.Icon.HAND_STOP,
                hint="Latches the emergency stop on the robot; works for everyone",
            )
            self._estop_btn.on_click(self._on_estop)
            self._hw_md = gui.add_markdown("hardware: connecting…")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Gait"):
            self.panel = ParamPanel(gui, self._params, self._on_widget)
            self._cycle_md = gui.add_markdown("")
        with tabs.add_tab("Drive"):
            with gui.add_folder("Run"):
                self._run_btn = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
                self._pause_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
                self._reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
                self._run_btn.on_click(lambda e: self._command(e, self.runner.resume))
                self._pause_btn.on_click(lambda e: self._command(e, self.runner.pause))
                self._reset_btn.on_click(lambda e: self._reset(e))
                self._follow = gui.add_checkbox("Camera follows the robot", initial_value=True)
                if backend.teleports:
                    self._speed = gui.add_slider(
                        "Simulation speed [x]", min=0.1, max=2.0, step=0.05, initial_value=1.0
                    )
                    self._speed.on_update(self._on_speed)
            with gui.add_folder("Teleop"):
                self._stop_btn = gui.add_button(
                    "■ STOP", color="red", hint="Stops the robot in place; works for everyone"
                )
                self._stop_btn.on_click(self._on_stop)
                self._move = gui.add_button_group("Move", tuple(TELEOP_MOVES))
                self._move.on_click(self._on_move)
                self._turn = gui.add_button_group("Turn", tuple(TELEOP_TURNS))
                self._turn.on_click(self._on_turn)
                self._teleop_stride = gui.add_slider(
                    "Teleop stride [m]",
                    min=0.0,
                    max=0.12,
                    step=0.005,
                    initial_value=self._params.stride_length,
                )
        if backend.needs_arming:
            with tabs.add_tab("Hardware"):
                self._build_hardware_tab(gui)
        with tabs.add_tab("Presets"):
            self._preset_dd = gui.add_dropdown(
                "Preset",
                tuple(self.presets.names()),
                initial_value=preset_name
                if preset_name in self.presets.names()
                else self.presets.names()[0],
            )
            self._load_btn = gui.add_button("Load preset")
            self._load_btn.on_click(self._on_load)
            self._name_txt = gui.add_text("Save as", initial_value="my_gait")
            self._save_btn = gui.add_button("Save preset")
            self._save_btn.on_click(self._on_save)
            self._download_btn = gui.add_button(
                "Download current as file", icon=viser.Icon.DOWNLOAD
            )
            self._download_btn.on_click(self._on_download)
            self._upload_btn = gui.add_upload_button(
                "Upload preset file", icon=viser.Icon.UPLOAD, mime_type="application/json"
            )
            self._upload_btn.on_upload(self._on_upload)
            self._preset_md = gui.add_markdown("")
        with tabs.add_tab("Quality"):
            self.quality = QualityPanel(
                gui,
                render_rate=RENDER_RATE,
                has_contacts=backend.has_physics,
                mass=self.model.mass,
            )
        with tabs.add_tab("Status"):
            self._status_md = gui.add_markdown("starting…")
            self._phase_plot = _leg_plot(gui, "Oscillator phases [rad]", (-3.3, 3.3), fill=False)
            self._gait_plot = _leg_plot(
                gui, "Gait diagram: stance (filled) per leg, RF bottom", (-0.2, 4.0), fill=True
            )
        self._update_cycle_text()

    def _build_hardware_tab(self, gui: viser.GuiApi) -> None:
        self.scene.enable_ghost()
        with gui.add_folder("Safety"):
            arm = gui.add_button("Arm (starts from the measured pose)", color="green")
            disarm = gui.add_button("Disarm")
            clear = gui.add_button("Clear e-stop (stays disarmed)")
            arm.on_click(lambda e: self._command(e, self.runner.arm))
            disarm.on_click(lambda e: self._command(e, self.runner.disarm))
            clear.on_click(lambda e: self._command(e, self.runner.clear_estop))
        with gui.add_folder("Connection"):
            self._device_txt = gui.add_text(
                "Port", initial_value=str(getattr(self.runner.backend, "device", ""))
            )
            reconnect = gui.add_button("Reconnect")
            reconnect.on_click(
                lambda e: self._command(
                    e, lambda: self.runner.reconnect(str(self._device_txt.value) or None)
                )
            )
            self._link_md = gui.add_markdown("")
        ghost = gui.add_checkbox("Show commanded pose (ghost)", initial_value=True)
        ghost.on_update(lambda e: self.scene.show_ghost(bool(e.target.value)))
        with gui.add_folder("Calibration (paused, armed)", expand_by_default=False):
            names = [
                f"{leg} {j}: {name}"
                for leg, joints in zip(LEG_NAMES, self.model.joint_names, strict=True)
                for j, name in enumerate(joints)
            ]
            self._jog_joint = gui.add_dropdown("Joint", tuple(names), initial_value=names[0])
            self._jog_step = gui.add_slider(
                "Step [rad]", min=0.01, max=0.1, step=0.01, initial_value=0.05
            )
            minus, plus, zero = (
                gui.add_button("− step"),
                gui.add_button("+ step"),
                gui.add_button("Back to zero offset"),
            )
            minus.on_click(lambda e: self._on_jog(e, -1.0))
            plus.on_click(lambda e: self._on_jog(e, 1.0))
            zero.on_click(lambda e: self._on_jog(e, 0.0))
            self._jog_md = gui.add_markdown(
                "Pause the gait, then move one joint at a time to check its direction and zero."
            )
        self._jog_offsets = np.zeros((4, 3))

    @_guarded
    def _on_estop(self, event: viser.GuiEvent) -> None:
        self.runner.estop()  # anyone, always

    @_guarded
    def _on_jog(self, event: viser.GuiEvent, sign: float) -> None:
        if not self._may_control(event.client):
            return
        index = tuple(self._jog_joint.options).index(self._jog_joint.value)
        leg, joint = divmod(index, 3)
        if sign == 0.0:
            self._jog_offsets[leg, joint] = 0.0
        else:
            self._jog_offsets[leg, joint] += sign * float(self._jog_step.value)
        self.runner.set_jog(self._jog_offsets)
        self._jog_md.content = f"{self._jog_joint.value}: offset {self._jog_offsets[leg, joint]:+.2f} rad from the held pose (applied at 0.5 rad/s while paused)."

    # -- connections and the control lock --------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with client.gui.add_folder("This browser", order=-100):
            client.gui.add_markdown(f"You are browser **#{client.client_id}**.")
            take = client.gui.add_button("Take control")
            release = client.gui.add_button("Release control")
            take.on_click(lambda e: self._take(e.client))
            release.on_click(lambda e: self.lock.release(e.client.client_id))

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self._followed.pop(client.client_id, None)
        if self.lock.drop(client.client_id):
            log.info("controlling browser #%s left: stopping the robot in place", client.client_id)
            self.runner.pause()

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

    def _may_control(self, client: viser.ClientHandle | None) -> bool:
        """True if ``client`` holds control, taking it when it is free."""
        if client is None:
            return False
        if self.lock.take(client.client_id):
            return True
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

    def _require_control(self, client_id: int | None) -> None:
        """Take control for ``client_id`` if free; raise if another browser holds it."""
        if client_id is None or not self.lock.take(client_id):
            raise GaitlabError(f"read-only: browser #{self.lock.holder} holds control")

    def _set_params(self, make: Callable[[GaitParams], GaitParams]) -> GaitParams:
        with self._edit_lock:
            new = make(self._params)
            self.runner.set_params(new)  # validates (body height vs the robot): may raise
            self._params = new
        self.panel.show(new)
        self.scene.set_preview(preview_cycle(self.model, new))
        self._update_cycle_text()
        return new

    @_guarded
    def _on_widget(self, name: str, value: Any, client_id: int | None) -> None:
        try:
            self.change_params(client_id, **{name: self.panel.value_to_si(name, value)})
        except (GaitlabError, ValueError) as exc:
            self.panel.show(self._params)  # the widget goes back to the value in force
            self._show_error(str(exc), client_id)

    def _update_cycle_text(self) -> None:
        p = self._params
        label = GAIT_LABELS.get(p.gait, p.gait)
        preview = self.scene.preview
        warn = ""
        if preview is not None and not preview.ok.all():
            legs = [LEG_NAMES[k] for k in range(4) if not preview.ok[:, k].all()]
            warn = f"\n\n⚠ **Unreachable** for {', '.join(legs)}: magenta parts of the trajectory are held at the last reachable target."
        self._cycle_md.content = f"Cycle {p.cycle_frequency:.2f} Hz ({p.cycle_period * 1000:.0f} ms), duty factor {p.duty_factor:.2f} · {label}{warn}"

    # -- buttons -----------------------------------------------------------------------------

    @_guarded
    def _command(self, event: viser.GuiEvent, action: Callable[[], None]) -> None:
        if self._may_control(event.client):
            action()

    @_guarded
    def _reset(self, event: viser.GuiEvent) -> None:
        if self._may_control(event.client):
            self.runner.reset()
            self.scene.reset_paths()

    @_guarded
    def _on_speed(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if self._may_control(event.client):
            self.runner.set_speed(float(event.target.value))
        else:
            self._speed.value = self.runner.speed

    @_guarded
    def _on_stop(self, event: viser.GuiEvent) -> None:
        self.stop_robot()

    def stop_robot(self) -> None:
        """Stop in place (stride shrinks to a standing pose). Anyone may; it always wins."""
        self.runner.pause()

    @_guarded
    def _on_move(self, event: viser.GuiEvent) -> None:
        if not self._may_control(event.client):
            return
        self.teleop(event.client.client_id, direction_deg=TELEOP_MOVES[event.target.value], turn=0)

    @_guarded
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
            stride_length=float(self._teleop_stride.value),
        )
        self.runner.resume()

    # -- presets -----------------------------------------------------------------------------

    def load_preset(self, client_id: int | None, preset: Preset) -> None:
        """Switch to ``preset`` (the gait moves to it smoothly: the oscillators are not reset)."""
        self._require_control(client_id)
        self._set_params(lambda _p: preset.params)
        self._preset_md.content = f"Loaded **{preset.name}**. {preset.description}"

    @_guarded
    def _on_load(self, event: viser.GuiEvent) -> None:
        try:
            self.load_preset(event.client.client_id, self.presets.load(self._preset_dd.value))
        except GaitlabError as exc:
            self._show_error(str(exc), event.client.client_id, where=self._preset_md)

    @_guarded
    def _on_save(self, event: viser.GuiEvent) -> None:
        client = event.client
        name = str(self._name_txt.value).strip()
        try:
            check_preset_name(name)
            preset = Preset(
                name, self._params, f"saved from the gaitlab web app ({self.model.name})"
            )
            try:
                self.presets.save(preset)
            except PresetExistsError:
                self._confirm_overwrite(client, preset)
                return
            self._preset_saved(name)
        except GaitlabError as exc:
            self._show_error(str(exc), client.client_id, where=self._preset_md)

    def _confirm_overwrite(self, client: viser.ClientHandle, preset: Preset) -> None:
        with client.gui.add_modal(f"Overwrite preset '{preset.name}'?") as modal:
            client.gui.add_markdown(f"A preset named **{preset.name}** exists. Replace it?")
            yes = client.gui.add_button("Overwrite", color="red")
            no = client.gui.add_button("Cancel")

            @yes.on_click
            def _(_e: viser.GuiEvent) -> None:
                modal.close()
                try:
                    self.presets.save(preset, overwrite=True)
                    self._preset_saved(preset.name)
                except GaitlabError as exc:
                    self._show_error(str(exc), client.client_id, where=self._preset_md)

            no.on_click(lambda _e: modal.close())

    def _preset_saved(self, name: str) -> None:
        self._preset_dd.options = tuple(self.presets.names())
        self._preset_dd.value = name
        self._preset_md.content = f"Saved **{name}** to `{self.presets.user_dir}`."

    @_guarded
    def _on_download(self, event: viser.GuiEvent) -> None:
        name = str(self._name_txt.value).strip() or "gaitlab_preset"
        try:
            check_preset_name(name)
        except PresetError:
            name = "gaitlab_preset"
        text = preset_to_json(
            Preset(name, self._params, f"downloaded from gaitlab ({self.model.name})")
        )
        event.client.send_file_download(f"{name}.json", text.encode(), save_immediately=True)

    @_guarded
    def _on_upload(self, event: viser.GuiEvent) -> None:
        upload = event.target.value
        client_id = event.client.client_id if event.client else None
        try:
            stem = upload.name.rsplit(".", 1)[0]
            preset = preset_from_json(
                upload.content, source=upload.name, name=stem if stem else None
            )
            self.load_preset(client_id, preset)
        except GaitlabError as exc:
            self._show_error(
                f"Upload rejected, nothing changed: {exc}", client_id, where=self._preset_md
            )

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
        """Stop posting scene updates (tests quiesce the page with it)."""
        self._render_paused.set()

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
            if not self._render_paused.is_set() and watched:
                c0 = time.thread_time()
                try:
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
        snap = self.runner.latest
        if snap is None:
            return
        with self.server.atomic():
            self.scene.update(snap)
        self._follow_camera(snap)
        self.quality.add(snap)
        if self.frames % STATUS_EVERY == 0:
            self._update_status(snap)
            self._update_plots()
            self.quality.refresh()

    def _follow_camera(self, snap: RunnerSnapshot) -> None:
        """Keep every browser's camera looking at the body (its view angle and distance stay
        the user's: only the point looked at moves with the robot in the ground plane)."""
        if not self._follow.value:
            return
        target = np.array([*snap.state.base_position[:2], CAMERA_LOOK_AT[2]])
        clients = self.server.get_clients()
        for gone in self._followed.keys() - clients.keys():
            # A browser that left while this frame was being drawn (the disconnect callback
            # runs on another thread): forget it here too, or churn would leave entries.
            self._followed.pop(gone, None)
        for client_id, client in clients.items():
            camera = client.camera
            look_at = np.asarray(camera.look_at, dtype=float)
            seen = self._followed.get(client_id, 0)
            if seen < NEW_CLIENT_VIEW_FRAMES:
                # A new browser starts from the default view, centred on the robot (repeated for
                # a few frames: the page applies its own initial camera once it is up).
                self._followed[client_id] = seen + 1
                offset = np.subtract(CAMERA_POSITION, CAMERA_LOOK_AT)
            elif np.linalg.norm(look_at - target) < 1e-3:
                continue
            else:
                offset = np.asarray(camera.position, dtype=float) - look_at
            with client.atomic():
                # viser moves look_at along with position: set position first, then look_at.
                camera.position = target + offset
                camera.look_at = target

    def _update_status(self, snap: RunnerSnapshot) -> None:
        rpy = snap.state.rpy
        lines = [
            f"**{snap.mode.value}** · control {snap.tick_rate:.0f} Hz · overruns {snap.overruns} · t {snap.t:.1f} s",
            f"distance {snap.distance:.2f} m · heading {math.degrees(rpy[2]):+.1f}° · gait {GAIT_LABELS.get(snap.params.gait, snap.params.gait)}",
        ]
        t, phase, _stance = self.runner.history()
        m = measure_gait(t, phase) if len(t) > 10 else None
        if m is not None:
            offsets = " ".join(
                f"{n} {math.degrees(v):.0f}°"
                for n, v in zip(LEG_NAMES, m.relative_phase, strict=True)
            )
            duty = " ".join(f"{d:.2f}" for d in m.duty_factor)
            lines.append(
                f"measured: lift-off lead vs LF {offsets} · duty {duty} · period {m.period * 1000:.0f} ms"
            )
        if snap.ik_failures:
            lines.append(
                f"⚠ {snap.ik_failures} ticks with an unreachable foot target (held at the last good one)"
            )
        if snap.fall:
            lines.append(f"⚠ **fallen**: {snap.fall} — press Reset")
        if snap.error:
            lines.append(f"⚠ control loop error: {snap.error}")
        status = self.runner.backend.status
        if not status.link_ok or status.estopped or not status.armed:
            lines.append(f"backend: {status.message}")
        self._status_md.content = "  \n".join(lines)
        if self.runner.backend.needs_arming:
            state = (
                "E-STOP LATCHED" if status.estopped else ("armed" if status.armed else "disarmed")
            )
            link = "link ok" if status.link_ok else "**LINK LOST**"
            self._hw_md.content = f"hardware: **{state}** · {link} · {status.message}"
            stats = " · ".join(f"{k} {v:.3g}" for k, v in sorted(status.stats.items()))
            self._link_md.content = stats or "no statistics yet"

    def _update_plots(self) -> None:
        t, phase, stance = self.runner.history()
        if len(t) < 2:
            return
        step = max(1, len(t) // 300)  # at most ~300 points per series
        t, phase, stance = t[::step], phase[::step], stance[::step]
        self._phase_plot.data = (t, *(phase[:, k] for k in range(4)))
        self._gait_plot.data = (t, *(k + 0.8 * stance[:, k] for k in range(4)))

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
        self.runner.stop()
        try:
            self.runner.backend.estop()
        finally:
            self.runner.backend.close()
            self.server.stop()
            viser_guard.unregister_policy(self.port)
