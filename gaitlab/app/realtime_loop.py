"""The control loop's real-time thread: ticks locked to the wall clock, sleeping to monotonic
deadlines, at a raised priority; a tick that ends after its deadline is an overrun, counted and
reported, never hidden.

A mixin of :class:`gaitlab.app.runner.Runner` (like the web app's tabs): the runner owns the
tick (``_tick_once``) and its state; this module only drives it.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from gaitlab.app.snapshot import with_error
from gaitlab.errors import GaitlabError
from gaitlab.realtime import raise_thread_priority

if TYPE_CHECKING:
    from gaitlab.app.runner import Runner

__all__ = ["RealTimeLoop"]

log = logging.getLogger("gaitlab.app.runner")

MAX_CATCH_UP_TICKS = 5
"""In real-time mode, a loop this many ticks behind skips ahead instead of bursting."""
CONTROL_RT_PRIORITY = 10
"""SCHED_FIFO priority requested for the control thread where allowed (1..99; low on purpose)."""
CONTROL_NICENESS = -10
"""Niceness requested for the real-time control thread (lower = more CPU priority)."""
GIL_SWITCH_INTERVAL = 2e-4
"""Interpreter thread switch interval [s] while a real-time loop runs (Python's default: 5 ms)."""


class RealTimeLoop:
    """:meth:`start`, :meth:`stop` and :attr:`running` of the runner's real-time thread."""

    def start(self: Runner) -> None:
        """Run the loop in a background thread, locked to the wall clock."""
        if self._thread is not None:
            raise GaitlabError("runner already started")
        # The GIL is handed between threads every 5 ms by default: longer than a 300 Hz tick,
        # so a busy render or UI thread would make the control loop miss deadlines.
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL))
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._realtime_loop, name="gaitlab-control", daemon=True
        )
        self._thread.start()

    def stop(self: Runner, timeout: float = 2.0) -> None:
        """Stop the real-time loop (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self: Runner) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _raise_priority(self: Runner) -> None:
        """Best effort: give the control thread a higher CPU priority than the rest (a browser
        rendering on the same machine, the UI threads): SCHED_FIFO at a low real-time priority
        where allowed (root or CAP_SYS_NICE; ``GAITLAB_RT=0`` turns it off), else a lower
        niceness, else nothing. Measured with a software-rendered browser on the same 2 cores:
        overruns 6-9 % at normal priority, 2-3 % with SCHED_FIFO."""
        if raise_thread_priority(CONTROL_RT_PRIORITY, CONTROL_NICENESS) == "none":
            log.debug("control thread priority unchanged (no permission)")

    def _realtime_loop(self: Runner) -> None:
        self._raise_priority()
        clock = time.monotonic
        next_deadline = clock() + self.backend.dt / self._speed
        window_start, window_ticks = clock(), 0
        lateness: list[float] = []
        while not self._stop.is_set():
            lateness.append(max(0.0, clock() - (next_deadline - self.backend.dt / self._speed)))
            try:
                self._tick_once()
            except Exception as exc:  # the loop must survive anything a tick throws
                log.exception("control tick failed")
                record = self._record
                if record is not None:
                    error = f"{type(exc).__name__}: {exc}"
                    self._record = with_error(record, error)
            dt = self.backend.dt / self._speed
            now = clock()
            if now > next_deadline:
                self._overruns += 1
                if now - next_deadline > MAX_CATCH_UP_TICKS * dt:
                    next_deadline = now  # too far behind: resynchronise instead of bursting
            window_ticks += 1
            if now - window_start >= 1.0:
                self._rate = window_ticks / (now - window_start)
                window_start, window_ticks = now, 0
                self._jitter_p99 = float(np.percentile(lateness, 99))
                lateness.clear()
            delay = next_deadline - clock()
            if delay > 0:
                self._stop.wait(delay)
            next_deadline += dt
