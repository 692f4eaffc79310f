"""The math core: numpy only, no robot files, no simulator, no web.

Parameters (:mod:`params`), gait patterns (:mod:`gaits`), the Hopf CPG network (:mod:`cpg`),
the mapping function (:mod:`trajectory`), leg kinematics (:mod:`kinematics`) and gait
measurements (:mod:`analysis`).
"""

from gaitlab.core.analysis import (
    GaitMeasurement,
    liftoff_times,
    measure_gait,
    relative_liftoff_phases,
    touchdown_times,
)
from gaitlab.core.cpg import CPGCoefficients, HopfNetwork
from gaitlab.core.gaits import GAIT_LABELS, GAIT_PATTERNS, gait_offsets
from gaitlab.core.kinematics import (
    ClosedFormLegIK,
    IKResult,
    LegChains,
    LegIKSolver,
    NumericLegIK,
    forward_kinematics,
    make_leg_ik,
)
from gaitlab.core.legs import IS_FRONT, IS_LEFT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.core.params import (
    GAIT_NAMES,
    PARAM_SPECS,
    SPEC_BY_NAME,
    GaitParams,
    ParamSpec,
    params_from_display,
    parse_assignment,
)
from gaitlab.core.trajectory import FootTrajectory, base_stride, stride_angles

__all__ = [
    "CPGCoefficients",
    "ClosedFormLegIK",
    "FootTrajectory",
    "GAIT_LABELS",
    "GAIT_NAMES",
    "GAIT_PATTERNS",
    "GaitMeasurement",
    "GaitParams",
    "HopfNetwork",
    "IKResult",
    "IS_FRONT",
    "IS_LEFT",
    "JOINTS_PER_LEG",
    "LEG_NAMES",
    "LegChains",
    "LegIKSolver",
    "NUM_LEGS",
    "NumericLegIK",
    "PARAM_SPECS",
    "ParamSpec",
    "SPEC_BY_NAME",
    "base_stride",
    "forward_kinematics",
    "gait_offsets",
    "liftoff_times",
    "make_leg_ik",
    "measure_gait",
    "params_from_display",
    "parse_assignment",
    "relative_liftoff_phases",
    "stride_angles",
    "touchdown_times",
]
