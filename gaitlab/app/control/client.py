"""The UI's handle on the control loop: the same small API in this process or in another.

:class:`ControlProcess` runs the loop in its own process (``gaitlab serve``): commands and
parameters go down the channel, the newest state comes back at the UI's rate. :class:`LocalControl`
runs a :class:`~gaitlab.app.runner.Runner` in this process (tests, experiments, the README's
screenshot). The web app sees only this API: it never touches a backend.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from gaitlab.app.control.channel import ControlView, Op, Reply
from gaitlab.app.control.config import BackendInfo, ControlConfig
from gaitlab.app.modes import Command, CommandMethods
from gaitlab.app.runner import Runner, RunnerSnapshot
from gaitlab.backends.base import BackendStatus
from gaitlab.core.params import GaitParams
from gaitlab.errors import (
    GaitlabError,
    KinematicsError,
    ParameterError,
    PresetError,
    RobotModelError,
)
from gaitlab.realtime import raise_thread_priority
from gaitlab.robot.model import RobotModel

__all__ = ["ControlLost", "ControlProcess", "LocalControl"]

log = logging.getLogger(__name__)

VIEW_RATE = 50.0
"""Views fetched per second by the UI process (also its heartbeat)."""
POLL_RT_PRIORITY, POLL_NICENESS = 8, -10
"""Priority of the view/heartbeat thread where allowed."""
REPLY_TIMEOUT = 2.0
"""A request unanswered for this long [s] means the control process is lost."""
START_TIMEOUT = 120.0
"""Longest wait [s] for the control process to come up (a cold numba cache compiles)."""
_ERRORS: dict[str, type[GaitlabError]] = {
    cls.__name__: cls for cls in (ParameterError, PresetError, RobotModelError, KinematicsError)
}
"""Errors re-raised as their own class on this side (others as GaitlabError, same message)."""


class ControlLost(GaitlabError):
    """The control process died or stopped answering."""


class LocalControl(CommandMethods):
    """A runner in this process, started in real time (``start=False`` leaves it to the caller)."""

    lost_reason: str | None = None

    def __init__(self, runner: Runner, *, start: bool = True) -> None:
        self.runner = runner
        self.model: RobotModel = runner.generator.model
        self.info = BackendInfo.of(runner.backend)
        if start and not runner.running:
            runner.start()

    @property
    def alive(self) -> bool:
        return True

    def watch(self) -> None:
        """Nothing to watch: the loop runs in this process."""

    @property
    def running(self) -> bool:
        return self.runner.running

    @property
    def params(self) -> GaitParams:
        return self.runner.params

    def set_params(self, params: GaitParams) -> None:
        self.runner.set_params(params)

    def submit(self, command: Command, arg: object = None) -> None:
        self.runner.submit(command, arg)

    @property
    def latest(self) -> RunnerSnapshot | None:
        return self.runner.latest

    @property
    def status(self) -> BackendStatus:
        return self.runner.backend.status

    @property
    def speed(self) -> float:
        return self.runner.speed

    def set_speed(self, factor: float) -> None:
        self.runner.set_speed(factor)

    @property
    def param_latency(self) -> float | None:
        return self.runner.last_param_latency

    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.runner.history()

    def calibration(self) -> tuple[Any, str]:
        calibration = getattr(self.runner.backend, "calibration", None)
        if calibration is None:
            raise GaitlabError(f"the {self.info.name} backend has no servo calibration")
        from gaitlab.serial.calibration import default_calibration_path

        return calibration, str(default_calibration_path(self.model))

    def save_calibration(self, calibration: Any) -> str:
        from gaitlab.serial.calibration import save_calibration

        _, path = self.calibration()
        save_calibration(calibration, path)
        return path

    def restart(self) -> None:
        raise GaitlabError("a control loop in the UI's own process cannot be restarted")

    def close(self) -> None:
        """Stop the loop, e-stop hardware, close the backend. Idempotent."""
        self.runner.stop()
        try:
            self.runner.backend.estop()
        finally:
            self.runner.backend.close()


class ControlProcess(CommandMethods):
    """The control loop in a process of its own (see :mod:`gaitlab.app.control.worker`).

    Args:
        config: what to build there.
        model: the robot, loaded in this process too (the page draws it).
        hang_timeout, exit_timeout: the control process's watch on this one (see
            :class:`~gaitlab.app.control.channel.UiWatchdog`).

    :meth:`start` returns at once; :meth:`wait_ready` waits for the loop to run (or raises
    why it could not start).
    """

    def __init__(
        self,
        config: ControlConfig,
        model: RobotModel,
        *,
        hang_timeout: float = 0.15,
        exit_timeout: float = 5.0,
    ) -> None:
        self.config = config
        self.model = model
        self.info = config.info
        self._timeouts = {"hang_timeout": hang_timeout, "exit_timeout": exit_timeout}
        self._params = config.params
        self._lock = threading.Lock()
        self._conn: Connection | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._view: ControlView | None = None
        self._ready = threading.Event()
        self._watch = threading.Event()
        self._early: list[tuple[Op, object]] = []
        self._start_error: str | None = None
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self.lost_reason: str | None = None
        self.pid: int | None = None
        self.restarts = 0

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> ControlProcess:
        """Spawn the control process (a fresh interpreter: no state shared with this one)."""
        ctx = multiprocessing.get_context("spawn")
        here, there = ctx.Pipe(duplex=True)
        from gaitlab.app.control.worker import control_main

        config = self.config.__class__(**{**self.config.__dict__, "params": self._params})
        process = ctx.Process(
            target=control_main,
            args=(config, there),
            kwargs=self._timeouts,
            name="gaitlab-control",
            daemon=False,
        )
        process.start()
        there.close()  # only the child holds that end: its death closes the pipe here
        self._conn, self._process = here, process
        self._ready.clear()
        self._start_error = None
        self.lost_reason = None
        self._view = None
        self._stop.clear()
        self._poller = threading.Thread(target=self._poll, name="gaitlab-control-view", daemon=True)
        self._poller.start()
        return self

    def wait_ready(self, timeout: float = START_TIMEOUT) -> bool:
        """Wait up to ``timeout`` [s] for the loop to run; False if it is still starting.

        Raises:
            GaitlabError: it could not start (the control process's own message).
        """
        if not self._ready.wait(timeout):
            return False
        if self._start_error is not None:
            raise GaitlabError(self._start_error)
        return True

    def watch(self) -> None:
        """The UI is up (its page built): from now on the control process makes the robot
        safe when this process goes silent. Until then only its death counts. Kept across
        :meth:`restart`."""
        self._watch.set()

    @property
    def alive(self) -> bool:
        return self._ready.is_set() and self._start_error is None and self.lost_reason is None

    @property
    def running(self) -> bool:
        return self.alive

    def restart(self) -> None:
        """A fresh control process with the parameters in force (the robot starts disarmed,
        as after any start: nothing is re-armed)."""
        self._shutdown()
        self.restarts += 1
        self.start()

    def close(self) -> None:
        """Shut the control process down (it e-stops hardware, closes the backend); idempotent."""
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=2.0)
            self._poller = None
        process, conn = self._process, self._conn
        if process is None:
            return
        if conn is not None and process.is_alive():
            if self._ready.is_set():
                with contextlib.suppress(GaitlabError):
                    self._call(Op.SHUTDOWN, None, timeout=5.0)
            else:  # still starting (a request would wait for the start): SIGTERM ends it
                process.terminate()
        process.join(timeout=5.0)
        if process.is_alive():
            log.warning("control process did not exit: terminating it")
            process.terminate()
            process.join(timeout=2.0)
        if process.is_alive():
            process.kill()
            process.join()
        if conn is not None:
            conn.close()
        self._process = self._conn = None

    # -- the channel -------------------------------------------------------------------------

    def _poll(self) -> None:
        """Wait for the start report, then fetch the newest view at VIEW_RATE (the heartbeat)."""
        conn = self._conn
        assert conn is not None
        try:
            while not conn.poll(0.1):
                if self._stop.is_set():
                    return
                if self._process is not None and not self._process.is_alive():
                    raise EOFError
            kind, value = conn.recv()
        except (EOFError, OSError):
            code = self._process.exitcode if self._process is not None else None
            self._start_error = f"the control process exited while starting (exit code {code})"
            self._ready.set()
            return
        if kind is Reply.ERROR:
            self._start_error = value[1]
            self._ready.set()
            return
        _info, self.pid = value
        with self._lock:
            self._ready.set()
            early, self._early = self._early, []
        for op, arg in early:  # sent before the loop ran: in their order
            try:
                self._call(op, arg)
            except GaitlabError as exc:
                log.warning("%s before the start, refused: %s", op.value, exc)
        # The heartbeat: prompt even with a browser busy on the same cores (where allowed).
        raise_thread_priority(POLL_RT_PRIORITY, POLL_NICENESS)
        period = 1.0 / VIEW_RATE
        watching = False
        while not self._stop.wait(period):
            try:
                if self._watch.is_set() and not watching:
                    self._call(Op.WATCH, None)
                    watching = True
                self._view = self._call(Op.VIEW, None)
            except ControlLost:
                return
            except GaitlabError:
                log.exception("view request failed")

    def _call(self, op: Op, arg: object, *, timeout: float = REPLY_TIMEOUT) -> Any:
        if self.lost_reason is not None:
            raise ControlLost(self.lost_reason)
        if self._conn is not None and not self._ready.is_set():
            if op in (Op.SET_PARAMS, Op.COMMAND):
                # The page is still being built while the control process starts: parameters
                # and commands (the robot's own standing height, a reset) wait for it in
                # order, instead of the page waiting (it answers at once, "starting").
                with self._lock:
                    if not self._ready.is_set():
                        self._early.append((op, arg))
                        return None
            elif not self.wait_ready():
                raise ControlLost(f"the control process did not start within {START_TIMEOUT:.0f} s")
        conn = self._conn
        if conn is None or not self._ready.is_set() or self._start_error is not None:
            raise ControlLost(self._start_error or "the control process is not running")
        with self._lock:
            try:
                conn.send((op, arg))
                if not conn.poll(timeout):
                    self._lost(f"the control process did not answer for {timeout:.0f} s")
                kind, value = conn.recv()
            except (EOFError, OSError):
                self._lost(self._exit_description())
        if kind is Reply.ERROR:
            name, message = value
            raise _ERRORS.get(name, GaitlabError)(message)
        return value

    def _exit_description(self) -> str:
        process = self._process
        if process is not None:
            process.join(timeout=0.5)
            code = process.exitcode
            if code is not None and code < 0:
                return f"the control process was killed (signal {-code})"
            if code is not None:
                return f"the control process exited (code {code})"
        return "the control process closed the channel"

    def _lost(self, why: str) -> None:
        if self.lost_reason is None:
            self.lost_reason = why
            log.error("%s: the robot is no longer driven from this page", why)
        raise ControlLost(why)

    # -- the API -----------------------------------------------------------------------------

    @property
    def params(self) -> GaitParams:
        return self._params

    def set_params(self, params: GaitParams) -> None:
        self._call(Op.SET_PARAMS, (params, time.perf_counter()))
        self._params = params

    def submit(self, command: Command, arg: object = None) -> None:
        if not isinstance(command, Command):
            raise GaitlabError(f"unknown command {command!r}")
        self._call(Op.COMMAND, (command, arg))

    @property
    def latest(self) -> RunnerSnapshot | None:
        view = self._view
        return None if view is None else view.snapshot

    @property
    def view(self) -> ControlView | None:
        return self._view

    @property
    def status(self) -> BackendStatus:
        view = self._view
        if view is None:
            return BackendStatus(armed=not self.info.needs_arming, message="starting")
        return view.status

    @property
    def speed(self) -> float:
        view = self._view
        return 1.0 if view is None else view.speed

    def set_speed(self, factor: float) -> None:
        self._call(Op.SET_SPEED, float(factor))

    @property
    def param_latency(self) -> float | None:
        view = self._view
        return None if view is None else view.param_latency

    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        try:
            return self._call(Op.HISTORY, None)
        except ControlLost:
            return np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4), dtype=bool)

    def calibration(self) -> tuple[Any, str]:
        return self._call(Op.CALIBRATION, None)

    def save_calibration(self, calibration: Any) -> str:
        return self._call(Op.SAVE_CALIBRATION, calibration)
