"""Backends for tests: kinematic joints with a switch that tips the body over."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gaitlab.backends.kinematic import KinematicBackend


class TippingBackend(KinematicBackend):
    """Kinematic, but counted as physical (the runner detects falls) and able to tip over."""

    has_physics = True
    tipped = False

    def _measure(self, q):
        state = super()._measure(q)
        if self.tipped:  # rolled 90 degrees onto its side
            side = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
            state = dataclasses.replace(state, base_orientation=side)
            self._state = state
        return state
