"""The render loop: the scene, the cameras, the status line and the plots at the page's rate
(a part of :class:`~gaitlab.app.web.app.GaitlabApp`, kept in its own module).

A render thread reads the newest snapshot of the control loop at :data:`RENDER_RATE` and poses
the scene; it is decoupled from the 300 Hz loop and draws nothing while nobody watches.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from gaitlab.app.runner import RunnerSnapshot
from gaitlab.app.web.browsers import show_action
from gaitlab.app.web.status import describe_status
from gaitlab.core.analysis import measure_gait
from gaitlab.core.gaits import GAIT_LABELS
from gaitlab.core.legs import LEG_NAMES

if TYPE_CHECKING:
    from gaitlab.app.web.app import GaitlabApp

__all__ = ["RENDER_RATE", "ChangeOrRate", "Rendering"]

log = logging.getLogger("gaitlab.app.web.app")

RENDER_RATE = 30.0
"""Scene updates per second."""
STATUS_EVERY = 6
"""Status text and plots are refreshed every this many rendered frames (5 Hz)."""
STATE_NUMBERS_RATE = 5.0
"""How often [Hz] the status line's numbers are refreshed (a change of state shows at once)."""
CAMERA_POSITION = (0.6, -0.8, 0.5)
"""Initial camera position [m], world frame: front-right of the robot, above."""
CAMERA_LOOK_AT = (0.0, 0.0, 0.15)
NEW_CLIENT_VIEW_FRAMES = 20
"""Rendered frames during which a new browser's camera is put on the default view."""
CAMERA_REFRESH_FRAMES = 15
"""A following camera is sent again every this many frames, even if it seems in place."""


class ChangeOrRate:
    """Whether to send a line now: at once when its ``key`` (the state it shows) changed, else
    at most at ``rate`` [Hz] (pure: time is passed in)."""

    def __init__(self, rate: float) -> None:
        self.period = 1.0 / rate
        self._key: object = object()  # equal to no key: the first call is due
        self._sent = -math.inf

    def due(self, key: object, now: float) -> bool:
        if key == self._key and now - self._sent < self.period:
            return False
        self._key, self._sent = key, now
        return True


class Rendering:
    """The render loop and what it updates; mixed into :class:`GaitlabApp`."""

    def pause_rendering(self: GaitlabApp) -> None:
        """Stop posting scene, plot and panel updates (tests quiesce the page with it); the
        status line above the tabs stays live. Returns once a frame being drawn is done."""
        self._render_paused.set()
        with self._frame_lock:
            pass

    def resume_rendering(self: GaitlabApp) -> None:
        self._render_paused.clear()

    def _render_loop(self: GaitlabApp) -> None:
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

    def _render_frame(self: GaitlabApp) -> None:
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

    def _follow_camera(self: GaitlabApp, snap: RunnerSnapshot) -> None:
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

    def _update_state_line(self: GaitlabApp, snap: RunnerSnapshot) -> None:
        """The status line above the tabs and its button (sent only when they change).

        Called every frame, so that a change of state (a fall, a lost link) shows within one
        frame; the line's numbers (time, path) are refreshed at :data:`STATE_NUMBERS_RATE`."""
        control = self.control
        status = control.status
        key = (
            snap.mode,
            snap.fall,
            snap.error,
            snap.amplitude < 1.0,
            snap.ik_failures > 0,
            status.armed,
            status.estopped,
            status.link_ok,
            status.message,
            control.lost_reason,
        )
        if not self._state_line_due.due(key, time.monotonic()):
            return
        view = describe_status(
            snap,
            status,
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
                self._for_each_browser(lambda _client_id, w: show_action(w.action, view.action))
            self._status_view = view  # published last: whoever reads it sees the widgets updated

    def _update_status(self: GaitlabApp, snap: RunnerSnapshot) -> None:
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

    def _update_plots(self: GaitlabApp) -> None:
        self.plots.update(*self.control.history())
