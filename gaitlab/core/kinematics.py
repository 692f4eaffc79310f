"""Leg forward and inverse kinematics for quadrupeds with three revolute joints per leg.

Numpy only: this module knows nothing about URDF files. :class:`LegChains` holds the
geometry of the four legs (in :data:`gaitlab.core.legs.LEG_NAMES` order) as arrays; the robot
model (:mod:`gaitlab.robot.model`) builds it from a URDF.

Chain convention (the URDF one). For leg ``l`` the foot position in the body frame is

    p = O[l,0] R(a[l,0], q0) O[l,1] R(a[l,1], q1) O[l,2] R(a[l,2], q2) f[l]

where ``O[l,k]`` is the fixed homogeneous transform from the previous frame (the body frame for
``k = 0``, else the frame of joint ``k-1`` after its rotation) to joint ``k``'s frame,
``R(a, q)`` the rotation by ``q`` about the unit axis ``a`` (in joint ``k``'s frame) and
``f[l]`` the foot point in the frame of joint 2 after its rotation.

Inverse kinematics solvers share the small :class:`LegIKSolver` interface: the closed form
:class:`ClosedFormLegIK` for the standard layout (abduction about x, hip and knee about y, no
rotated joint origins) and the damped least squares :class:`NumericLegIK` for any other
3-revolute chain. :func:`make_leg_ik` picks the right one. Neither clips silently: a target out
of reach or a solution outside the joint limits is flagged in :class:`IKResult`.

Knee branch. A target a leg can reach has two knee solutions, mirror images about the straight
leg: the knee behind the hip-foot line (:data:`KNEE_BACKWARD`) or in front of it
(:data:`KNEE_FORWARD`), measured in the body's sagittal x-z plane (:func:`knee_bend`). Each solver
picks one branch per leg once, when it is built (:func:`choose_knee_bends`, from the joint limits
at a standing pose), and keeps it for every solve: a bad seed, a gait or a parameter change
never flips a knee, and a target the branch cannot reach within the limits is reported as such
instead of being solved on the other branch.

The code lives in modules of one concept each; this module re-exports their public names (and
builds the right solver, :func:`make_leg_ik`):

* :mod:`gaitlab.core.leg_chains`: :class:`LegChains`, forward kinematics, the default stance;
* :mod:`gaitlab.core.knee_branch`: knee bends and their choice;
* :mod:`gaitlab.core.leg_ik`: the solver interface :class:`LegIKSolver` and :class:`IKResult`;
* :mod:`gaitlab.core.closed_form_ik` and :mod:`gaitlab.core.numeric_ik`: the two solvers.
"""

from __future__ import annotations

import numpy as np

from gaitlab.core.closed_form_ik import ClosedFormLegIK
from gaitlab.core.ik_kernels import REACH_TOLERANCE
from gaitlab.core.knee_branch import (
    KNEE_BACKWARD,
    KNEE_FORWARD,
    choose_knee_bends,
    knee_bend,
    knee_straight_angles,
)
from gaitlab.core.leg_chains import (
    JOINT_LABELS,
    LegChains,
    _chain_pass,
    default_stance,
    forward_kinematics,
    joint_positions,
)
from gaitlab.core.leg_ik import IKResult, LegIKSolver
from gaitlab.core.numeric_ik import NumericLegIK
from gaitlab.errors import KinematicsError

__all__ = [
    "JOINT_LABELS",
    "KNEE_BACKWARD",
    "KNEE_FORWARD",
    "REACH_TOLERANCE",
    "LegChains",
    "IKResult",
    "LegIKSolver",
    "ClosedFormLegIK",
    "NumericLegIK",
    "make_leg_ik",
    "choose_knee_bends",
    "default_stance",
    "forward_kinematics",
    "joint_positions",
    "knee_bend",
    "knee_straight_angles",
]

_ = _chain_pass  # re-exported for the tests of the chain pass (tests/test_kinematics.py)


def make_leg_ik(chains: LegChains, *, stance: np.ndarray | None = None) -> LegIKSolver:
    """The closed form for the standard layout, else the numeric solver.

    Args:
        chains: leg geometry.
        stance: standing foot positions (4, 3) or candidates (K, 4, 3) [m] at which each leg's
            knee branch is chosen (see the solvers); by default :func:`default_stance`.
    """
    if chains.is_standard_layout:
        try:
            return ClosedFormLegIK(chains, stance=stance)
        except KinematicsError:
            pass  # degenerate sagittal geometry: the numeric solver still works
    return NumericLegIK(chains, stance=stance)
