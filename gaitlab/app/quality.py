"""Gait quality from the runner's snapshot stream: a sliding window of what was measured.

:class:`QualityRecorder` keeps the last ``seconds`` of running ticks as references to their
snapshots, in a ring of fixed length, and turns them into
:class:`~gaitlab.core.metrics.GaitMetrics` on demand. Only ticks in which the gait runs at full
stride count (after the stand-up and the stride ramp); a reset, a pause or a ramp starts the
window afresh, so the figures always describe the gait in force.

Why references, converted when measured: a tuning episode records every control tick and
measures once, at its end. Converting each tick's state as it arrived (base state, attitude,
contacts, foot velocities, joint power: the lazy fields of a simulated state) cost 50-60 us a
tick, more than the rest of the control loop, because it ran right after a physics step, with
the caches cold; in one pass over the window (the simulation's readings stacked, the foot
velocities in one kernel call: :func:`~gaitlab.backends.base.measured_rows`) they cost about
10 us a tick. A snapshot is immutable, so the values converted later are the tick's own. The
price is memory: a window holds its snapshots (a few kB each; a tuning episode's window is the
whole episode).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gaitlab.app.runner import RunMode, RunnerSnapshot
from gaitlab.backends.base import measured_rows, quat_to_rpy_rows
from gaitlab.core.metrics import GaitMetrics, MotionWindow, measure_quality
from gaitlab.core.params import GaitParams

__all__ = ["DEFAULT_WINDOW_S", "QualityRecorder"]

DEFAULT_WINDOW_S = 2.0
"""Length of the sliding window [s]."""
MIN_WINDOW_S = 0.5
"""Fewer seconds than this measure nothing (the figures would be mostly noise)."""


class QualityRecorder:
    """Feed it every snapshot (:meth:`add`); read :meth:`measure` at any rate.

    Args:
        rate: the control rate [Hz].
        seconds: window length [s].
        has_contacts: the backend measures foot contacts (a kinematic backend does not).
        mass: total robot mass [kg] for the cost of transport (None: not measured).
    """

    def __init__(
        self,
        rate: float,
        *,
        seconds: float = DEFAULT_WINDOW_S,
        has_contacts: bool = True,
        mass: float | None = None,
    ) -> None:
        n = max(2, int(round(seconds * rate)))
        self._n = n
        self._rate = rate
        self._snaps: list[Any] = [None] * n  # RunnerSnapshot once filled
        self._has_contacts = has_contacts
        self._mass = mass
        self._count = 0
        self._head = 0
        self._last_tick = -1
        self._params: GaitParams | None = None
        self._fell = False

    def clear(self) -> None:
        self._count = 0
        self._head = 0
        self._fell = False

    def add(self, snap: RunnerSnapshot) -> None:
        """Record one tick (ticks not at full stride clear the window)."""
        if snap.tick <= self._last_tick:  # the runner was reset
            self.clear()
        self._last_tick = snap.tick
        if snap.fall is not None:
            self._fell = True
        if snap.mode != RunMode.RUNNING or snap.sample is None or snap.amplitude < 1.0:
            if not self._fell:
                self.clear()
            return
        params = self._params
        if params is not None and snap.params is not params and snap.params != params:
            self.clear()  # a new gait: measure it, not a mix
        self._params = snap.params
        k = self._head
        self._snaps[k] = snap
        self._head = (k + 1) % self._n
        self._count = min(self._count + 1, self._n)

    @property
    def seconds(self) -> float:
        """Length of the window recorded so far [s]."""
        return self._count / self._rate

    def window(self) -> MotionWindow | None:
        """The recorded window, oldest first, or None if it is shorter than MIN_WINDOW_S."""
        if self._params is None or self._count < max(2, MIN_WINDOW_S * self._rate):
            return None
        first = self._head - self._count
        snaps = [self._snaps[(first + i) % self._n] for i in range(self._count)]
        states = [snap.state for snap in snaps]
        pose = np.array([state.base_pose_floats for state in states])
        measured = measured_rows(states)
        return MotionWindow(
            t=np.array([snap.t for snap in snaps]),
            base_position=pose[:, 0:3],
            rpy=quat_to_rpy_rows(pose[:, 3:7]),
            phase=np.array([snap.sample.phase[0] for snap in snaps]),
            amplitude=np.array([snap.amplitude for snap in snaps]),
            params=self._params,
            foot_contact=measured.foot_contact if self._has_contacts else None,
            foot_velocity=measured.foot_velocity,
            joint_power=measured.joint_power,
            mass=self._mass,
            fell=self._fell,
        )

    def measure(self) -> GaitMetrics | None:
        """The figures over the window, or None while it is too short."""
        window = self.window()
        return None if window is None else measure_quality(window)
