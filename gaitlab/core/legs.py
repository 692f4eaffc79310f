"""Leg order and naming, defined once for the whole package.

The paper (Danilov & Diane 2022) numbers the legs 1..4 as RF, LF, RH, LH. Every array of leg
data in gaitlab has the legs on one axis in exactly this order. URDF naming (FR, FL, RR, RL or
anything else) is mapped onto it in :mod:`gaitlab.robot.model`, nowhere else.

Body frame: x forward, y left, z up, origin at the body (trunk link) origin.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LEG_NAMES", "NUM_LEGS", "JOINTS_PER_LEG", "IS_FRONT", "IS_LEFT", "SIDE_SIGN"]

LEG_NAMES: tuple[str, str, str, str] = ("RF", "LF", "RH", "LH")
"""Leg names in the paper's order (legs 1..4)."""

NUM_LEGS = 4
JOINTS_PER_LEG = 3

IS_FRONT = np.array([True, True, False, False])
"""Shape (4,): True for the front legs."""

IS_LEFT = np.array([False, True, False, True])
"""Shape (4,): True for the left legs (positive body y)."""

SIDE_SIGN = np.where(IS_LEFT, 1.0, -1.0)
"""Shape (4,): +1 for left legs, -1 for right legs (sign of the hip's body-frame y)."""

for _a in (IS_FRONT, IS_LEFT, SIDE_SIGN):
    _a.setflags(write=False)
