"""Asking the OS for a higher CPU priority for the calling thread (best effort).

Used by the control loop (:mod:`gaitlab.app.runner`) and the emulated firmware's loop
(:mod:`gaitlab.serial.emulator`): both sleep most of each period, so a modest real-time
priority cannot starve the machine, and both must keep their timing next to a browser rendering
on the same cores. ``GAITLAB_RT=0`` turns SCHED_FIFO off.
"""

from __future__ import annotations

import os
import threading

__all__ = ["raise_thread_priority"]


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
