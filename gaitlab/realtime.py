"""Asking the OS for a higher CPU priority for the calling thread (best effort).

Used by the control loop (:mod:`gaitlab.app.runner`) and the emulated firmware's loop
(:mod:`gaitlab.serial.emulator`): both sleep most of each period, so a modest real-time
priority cannot starve the machine, and both must keep their timing next to a browser rendering
on the same cores. ``GAITLAB_RT=0`` turns SCHED_FIFO off.

:func:`freeze_heap` keeps Python's cyclic garbage collector from stalling those loops: a full
collection walks every object alive and holds the interpreter meanwhile (127 ms measured in
the control process, with numba, PyBullet and the robot model loaded: long enough to lose a
serial link whose watchdog is 100 ms).
"""

from __future__ import annotations

import contextlib
import gc
import os
import threading
import time

__all__ = ["GcPauses", "freeze_heap", "raise_thread_priority"]


def raise_thread_priority(rt_priority: int, niceness: int) -> str:
    """SCHED_FIFO at ``rt_priority`` where allowed (root or CAP_SYS_NICE), else ``niceness``,
    else nothing; returns which ("fifo", "nice" or "none")."""
    if hasattr(os, "sched_setscheduler") and os.environ.get("GAITLAB_RT", "1") != "0":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))  # this thread
            return "fifo"
        except (OSError, AttributeError):
            pass
    if hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
            return "nice"
        except OSError:
            pass
    return "none"


def freeze_heap() -> int:
    """Collect once, then move every object alive into the collector's permanent generation
    (:func:`gc.freeze`): later collections walk only what was allocated since, so a full one
    takes well under a millisecond instead of a hundred. Call it once a process has built what
    it keeps (modules, model, backend), before its real-time work starts; objects frozen are
    never freed, so this is for long-lived processes, not for libraries.

    Returns the number of objects frozen. (Ask here, once: :func:`gc.get_freeze_count` walks
    the whole permanent generation, ~15 ms with the GIL held for a control process's heap;
    called at 50 Hz it made 45 % of the control ticks late.)"""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcPauses:
    """The longest pause [s] of Python's cyclic garbage collector in this process since
    :meth:`install` (a gc callback; cheap: two clock reads per collection)."""

    def __init__(self) -> None:
        self.longest = 0.0
        self._started = 0.0

    def install(self) -> GcPauses:
        gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._callback)

    def _callback(self, phase: str, _info: dict[str, int]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
        else:
            self.longest = max(self.longest, time.perf_counter() - self._started)
