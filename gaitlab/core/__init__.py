"""The math core: numpy only, no robot files, no simulator, no web.

Parameters (:mod:`params`), gait patterns (:mod:`gaits`), the Hopf CPG network (:mod:`cpg`),
the mapping function (:mod:`trajectory`), leg kinematics (:mod:`kinematics`), gait
measurements (:mod:`analysis`), gait quality (:mod:`metrics`) and the optional posture and
heading feedback (:mod:`feedback`, not in the paper).
"""

from gaitlab.core.analysis import (
    GaitMeasurement,
    liftoff_times,
    measure_gait,
    relative_liftoff_phases,
    touchdown_times,
)
from gaitlab.core.cpg import CPGCoefficients, HopfNetwork
from gaitlab.core.feedback import Attitude, BalanceFeedback, FootCorrection, commanded_yaw_rate
from gaitlab.core.gaits import GAIT_LABELS, GAIT_PATTERNS, gait_offsets
from gaitlab.core.kinematics import (
    KNEE_BACKWARD,
    KNEE_FORWARD,
    ClosedFormLegIK,
    IKResult,
    LegChains,
    LegIKSolver,
    NumericLegIK,
    choose_knee_bends,
    default_stance,
    forward_kinematics,
    knee_bend,
    make_leg_ik,
)
from gaitlab.core.legs import IS_FRONT, IS_LEFT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.core.metrics import GaitMetrics, MotionWindow, commanded_velocity, measure_quality
from gaitlab.core.params import (
    GAIT_NAMES,
    PARAM_SPECS,
    SPEC_BY_NAME,
    GaitParams,
    ParamSpec,
    params_from_display,
    parse_assignment,
)
from gaitlab.core.trajectory import FootTrajectory, base_stride, stride_angles, stride_vectors

__all__ = [
    "Attitude",
    "BalanceFeedback",
    "FootCorrection",
    "commanded_yaw_rate",
    "CPGCoefficients",
    "ClosedFormLegIK",
    "FootTrajectory",
    "GAIT_LABELS",
    "GAIT_NAMES",
    "GAIT_PATTERNS",
    "GaitMeasurement",
    "GaitMetrics",
    "GaitParams",
    "HopfNetwork",
    "IKResult",
    "IS_FRONT",
    "IS_LEFT",
    "KNEE_BACKWARD",
    "KNEE_FORWARD",
    "JOINTS_PER_LEG",
    "LEG_NAMES",
    "LegChains",
    "LegIKSolver",
    "MotionWindow",
    "NUM_LEGS",
    "NumericLegIK",
    "PARAM_SPECS",
    "ParamSpec",
    "SPEC_BY_NAME",
    "base_stride",
    "choose_knee_bends",
    "commanded_velocity",
    "default_stance",
    "forward_kinematics",
    "gait_offsets",
    "knee_bend",
    "liftoff_times",
    "make_leg_ik",
    "measure_gait",
    "measure_quality",
    "params_from_display",
    "parse_assignment",
    "relative_liftoff_phases",
    "stride_angles",
    "stride_vectors",
    "touchdown_times",
]
