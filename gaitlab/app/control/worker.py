"""The control process: the runner, the generator and the backend, away from the web UI.

:func:`control_main` runs in a process of its own (started by
:class:`gaitlab.app.control.client.ControlProcess`). Its main thread answers the UI's requests
(:mod:`gaitlab.app.control.channel`); the runner's real-time thread drives the robot; a serial
backend adds its I/O thread. Nothing here draws anything.

Crash isolation: every request is a heartbeat. If the UI goes silent for ``hang_timeout`` (hung)
the robot is made safe (simulator: the gait pauses; hardware: the joints hold, then disarm);
if the pipe closes (the UI died) or the silence lasts ``exit_timeout``, the robot is made safe,
the backend is closed (hardware: e-stop, port released) and the process exits. Nothing is ever
re-armed by the control process itself. Ctrl-C goes to the UI process (the terminal sends it to
both: this process ignores it and is shut down by the UI); SIGTERM shuts down cleanly.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from multiprocessing.connection import Connection
from typing import assert_never

from gaitlab.app.control.channel import ControlView, Op, Reply, UiWatchdog, WatchdogAction
from gaitlab.app.control.config import BackendInfo, ControlConfig, build_runner, calibration_path
from gaitlab.app.modes import Command
from gaitlab.errors import GaitlabError
from gaitlab.realtime import GcPauses, freeze_heap, raise_thread_priority

__all__ = ["SAFE_WAIT", "control_main"]

log = logging.getLogger(__name__)

POLL_INTERVAL = 0.01
"""The request loop looks at the watchdog at least this often [s]."""
REQUEST_RT_PRIORITY, REQUEST_NICENESS = 8, -10
"""Priority of the request thread where allowed (the control loop has 10, serial I/O 9)."""
SAFE_WAIT = 0.15
"""After the UI died: how long [s] to let the control thread hold and disarm before the backend
is closed."""


class _Control:
    """The request handler around one runner (in the control process)."""

    def __init__(self, config: ControlConfig, conn: Connection) -> None:
        self.config = config
        self.conn = conn
        self.runner = build_runner(config)
        self.backend = self.runner.backend
        self.info = BackendInfo.of(self.backend)
        if self.info.needs_arming != config.info.needs_arming:
            raise GaitlabError("internal: the backend is not the kind the UI expects")
        self.ui_lost = ""
        self.trips = 0
        self.gc = GcPauses()
        self.frozen = 0
        """Objects frozen out of the collector's reach once built (:func:`freeze_heap`)."""

    def dispatch(self, op: Op, arg: object) -> object:
        """One request -> its reply value (exhaustive over :class:`Op`)."""
        runner = self.runner
        if op in (Op.HEARTBEAT, Op.WATCH):
            return None
        if op is Op.VIEW:
            return ControlView(
                snapshot=runner.latest,
                status=self.backend.status,
                speed=runner.speed,
                param_latency=runner.last_param_latency,
                ui_watchdog_trips=self.trips,
                ui_lost=self.ui_lost,
                gc_pause_max=self.gc.longest,
                gc_frozen=self.frozen,
            )
        if op is Op.HISTORY:
            return runner.history()
        if op is Op.SET_PARAMS:
            params, sent_at = arg  # type: ignore[misc]
            runner.set_params(params, sent_at=sent_at)
            return None
        if op is Op.COMMAND:
            command, value = arg  # type: ignore[misc]
            runner.submit(Command(command), value)
            return None
        if op is Op.SET_SPEED:
            runner.set_speed(float(arg))  # type: ignore[arg-type]
            return None
        if op is Op.CALIBRATION:
            calibration = getattr(self.backend, "calibration", None)
            if calibration is None:
                raise GaitlabError(f"the {self.info.name} backend has no servo calibration")
            return calibration, str(calibration_path(self.config, runner.generator.model))
        if op is Op.SAVE_CALIBRATION:
            from gaitlab.serial.calibration import save_calibration

            path = calibration_path(self.config, runner.generator.model)
            save_calibration(arg, path)  # type: ignore[arg-type]
            return str(path)
        if op is Op.SHUTDOWN:
            return None
        assert_never(op)

    def make_safe(self, why: str) -> None:
        """The UI is silent or gone: stop the robot (never re-armed from here)."""
        self.trips += 1
        self.ui_lost = why
        log.warning("%s: %s", why, "holding and disarming" if self.info.needs_arming else "pausing")
        if self.info.needs_arming:
            self.runner.hold()
            self.runner.disarm()
        else:
            self.runner.pause()

    def close(self) -> None:
        self.runner.stop()
        try:
            if self.info.needs_arming:
                self.backend.estop()
        finally:
            self.backend.close()


def control_main(
    config: ControlConfig,
    conn: Connection,
    *,
    hang_timeout: float = 0.15,
    exit_timeout: float = 5.0,
    log_level: int = logging.INFO,
) -> None:
    """Entry point of the control process: build, report ready (or why not), serve, exit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the UI process orchestrates the shutdown
    terminate = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminate.set())
    logging.basicConfig(level=log_level, format="%(levelname)s %(name)s [control]: %(message)s")
    # This thread answers the UI and runs its watchdog: above a busy browser, below the loop.
    raise_thread_priority(REQUEST_RT_PRIORITY, REQUEST_NICENESS)
    try:
        control = _Control(config, conn)
    except Exception as exc:  # reported to the UI, which says it in one line
        conn.send((Reply.ERROR, (type(exc).__name__, str(exc))))
        conn.close()
        return
    control.frozen = freeze_heap()  # a full collection of this heap stalled every thread here
    # for ~130 ms (a lost serial link)
    control.gc.install()
    control.runner.start()
    conn.send((Reply.OK, (control.info, os.getpid())))
    watchdog = UiWatchdog(time.monotonic(), hang_timeout=hang_timeout, exit_timeout=exit_timeout)
    why = "shut down by the UI"
    try:
        while not terminate.is_set():
            try:
                ready = conn.poll(POLL_INTERVAL)
                message = conn.recv() if ready else None
            except (EOFError, OSError):
                control.make_safe("the UI process is gone")
                why = "the UI process is gone"
                time.sleep(SAFE_WAIT)  # let the control thread hold and disarm
                break
            now = time.monotonic()
            if message is not None:
                op, arg = message
                if op is Op.WATCH:
                    watchdog.watch(now)
                watchdog.seen(now)
                try:
                    value = control.dispatch(Op(op), arg)
                    reply = (Reply.OK, value)
                except Exception as exc:  # the UI re-raises it: a refusal, not a crash
                    reply = (Reply.ERROR, (type(exc).__name__, str(exc)))
                try:
                    conn.send(reply)
                except (BrokenPipeError, OSError):
                    continue  # the next poll sees the closed pipe
                if op is Op.SHUTDOWN:
                    break
                continue
            action = watchdog.check(now)
            if action is WatchdogAction.SAFE:
                control.make_safe(f"the UI did not answer for {watchdog.silence(now):.2f} s")
            elif action is WatchdogAction.EXIT:
                why = f"the UI did not answer for {watchdog.exit_timeout:.0f} s"
                break
            elif action is not WatchdogAction.NONE:
                assert_never(action)
        else:
            why = "SIGTERM"
    finally:
        log.info("control process exiting (%s)", why)
        control.close()
        conn.close()
