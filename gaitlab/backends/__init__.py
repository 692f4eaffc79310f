"""Backends execute joint targets: kinematic (no physics), PyBullet, serial hardware.

Import a concrete backend from its module; heavy dependencies load only there.
"""

from gaitlab.backends.base import Backend, BackendError, RobotState
from gaitlab.backends.kinematic import KinematicBackend

__all__ = ["Backend", "BackendError", "KinematicBackend", "RobotState"]
