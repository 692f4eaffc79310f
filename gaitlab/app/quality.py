"""Gait quality from the runner's snapshot stream: a sliding window of what was measured.

:class:`QualityRecorder` keeps the last ``seconds`` of running ticks in preallocated ring
buffers (no growth, no per-tick allocation beyond copying a few numbers) and turns them into
:class:`~gaitlab.core.metrics.GaitMetrics` on demand. Only ticks in which the gait runs at full
stride count (after the stand-up and the stride ramp); a reset, a pause or a ramp starts the
window afresh, so the figures always describe the gait in force.
"""

from __future__ import annotations

import numpy as np

from gaitlab.app.runner import RunMode, RunnerSnapshot
from gaitlab.core.metrics import GaitMetrics, MotionWindow, measure_quality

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
        self._t = np.zeros(n)
        self._pos = np.zeros((n, 3))
        self._rpy = np.zeros((n, 3))
        self._phase = np.zeros((n, 4))
        self._amp = np.zeros(n)
        self._contact = np.zeros((n, 4), dtype=bool) if has_contacts else None
        self._foot_velocity = np.zeros((n, 4, 3))
        self._joint_power = np.zeros((n, 12))
        self._has_foot_velocity = np.zeros(n, dtype=bool)
        self._has_power = np.zeros(n, dtype=bool)
        self._mass = mass
        self._count = 0
        self._head = 0
        self._last_tick = -1
        self._params = None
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
        if self._params is not None and snap.params != self._params:
            self.clear()  # a new gait: measure it, not a mix
        self._params = snap.params
        k = self._head
        state = snap.state
        self._t[k] = snap.t
        self._pos[k] = state.base_position
        self._rpy[k] = state.rpy
        self._phase[k] = snap.sample.phase[0]
        self._amp[k] = snap.amplitude
        if self._contact is not None:
            self._contact[k] = state.foot_contact
        self._has_foot_velocity[k] = state.foot_velocity is not None
        if state.foot_velocity is not None:
            self._foot_velocity[k] = state.foot_velocity
        power = state.joint_power
        self._has_power[k] = power is not None
        if power is not None:
            self._joint_power[k] = power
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
        order = (np.arange(self._count) + (self._head - self._count)) % self._n
        contact = None if self._contact is None else self._contact[order]
        # A quantity is measured over the window only if every sample carries it.
        foot_velocity = self._foot_velocity[order] if self._has_foot_velocity[order].all() else None
        power = self._joint_power[order] if self._has_power[order].all() else None
        return MotionWindow(
            t=self._t[order],
            base_position=self._pos[order],
            rpy=self._rpy[order],
            phase=self._phase[order],
            amplitude=self._amp[order],
            params=self._params,
            foot_contact=contact,
            foot_velocity=foot_velocity,
            joint_power=power,
            mass=self._mass,
            fell=self._fell,
        )

    def measure(self) -> GaitMetrics | None:
        """The figures over the window, or None while it is too short."""
        window = self.window()
        return None if window is None else measure_quality(window)
