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

Parts kept in their own modules and mixed in: each browser's widgets and the control lock
(:mod:`~gaitlab.app.web.browsers`), the render loop (:mod:`~gaitlab.app.web.render`), the
Presets tab (:mod:`~gaitlab.app.web.preset_tab`) and the Hardware tab
(:mod:`~gaitlab.app.web.hardware_form`).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import socket
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, assert_never

import viser

from gaitlab.app.control import ControlProcess, LocalControl
from gaitlab.app.runner import Runner
from gaitlab.app.web import viser_guard
from gaitlab.app.web.access import AccessPolicy
from gaitlab.app.web.browsers import Browsers, BrowserWidgets
from gaitlab.app.web.callbacks import guarded
from gaitlab.app.web.controls import ParamPanel
from gaitlab.app.web.drive_panel import TELEOP_MOVES, TELEOP_TURNS
from gaitlab.app.web.hardware_form import HardwareTab
from gaitlab.app.web.lock import ControlLock
from gaitlab.app.web.plots import LegPlots
from gaitlab.app.web.preset_tab import PresetTab
from gaitlab.app.web.quality_panel import QualityPanel
from gaitlab.app.web.ranges import robot_ranges
from gaitlab.app.web.render import (
    CAMERA_LOOK_AT,
    CAMERA_POSITION,
    RENDER_RATE,
    STATE_NUMBERS_RATE,
    ChangeOrRate,
    Rendering,
)
from gaitlab.app.web.scene import RobotScene
from gaitlab.app.web.status import Action, StatusView
from gaitlab.app.web.tune_panel import TunePanel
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


class GaitlabApp(PresetTab, HardwareTab, Browsers, Rendering):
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
        self._state_line_due = ChangeOrRate(STATE_NUMBERS_RATE)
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
                gui,
                self,
                robot=str(self.model.urdf_path),
                each_form=lambda action: self._for_each_browser(lambda _c, w: action(w.tune)),
                make_executor=self._tune_executor,
            )
        with tabs.add_tab("Status"):
            self._status_md = gui.add_markdown("starting…")
            self.plots = LegPlots(gui)
        self._update_cycle_text()

    @guarded
    def _on_estop(self, event: viser.GuiEvent) -> None:
        self.control.estop()  # anyone, always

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

    def _show_params(self, params: GaitParams) -> None:
        """Every browser's widgets show ``params`` (the holder's change is seen by all)."""
        self._for_each_browser(lambda _client_id, widgets: widgets.params.show(params))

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
