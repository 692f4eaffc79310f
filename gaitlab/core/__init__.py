"""The math core: numpy and numba only, no robot files, no simulator, no web.

Parameters (:mod:`params`), gait patterns (:mod:`gaits`), the Hopf CPG network (:mod:`cpg`),
the mapping function (:mod:`trajectory`), leg kinematics (:mod:`kinematics`), the compiled
kernels behind them (:mod:`kernels`, :mod:`jit`), gait measurements (:mod:`analysis`), gait
quality (:mod:`metrics`) and the optional posture and heading feedback (:mod:`feedback`, not
in the paper).

The names below are imported on first use (PEP 562): ``import gaitlab.core.params`` (as every
command line does to build ``--help``) does not load numba or compile anything.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOME: dict[str, str] = {
    "GaitMeasurement": "gaitlab.core.analysis",
    "liftoff_times": "gaitlab.core.analysis",
    "measure_gait": "gaitlab.core.analysis",
    "relative_liftoff_phases": "gaitlab.core.analysis",
    "touchdown_times": "gaitlab.core.analysis",
    "CPGCoefficients": "gaitlab.core.cpg",
    "HopfNetwork": "gaitlab.core.cpg",
    "Attitude": "gaitlab.core.feedback",
    "BalanceFeedback": "gaitlab.core.feedback",
    "FootCorrection": "gaitlab.core.feedback",
    "commanded_yaw_rate": "gaitlab.core.feedback",
    "GAIT_LABELS": "gaitlab.core.gaits",
    "GAIT_PATTERNS": "gaitlab.core.gaits",
    "gait_offsets": "gaitlab.core.gaits",
    "ClosedFormLegIK": "gaitlab.core.kinematics",
    "IKResult": "gaitlab.core.kinematics",
    "KNEE_BACKWARD": "gaitlab.core.kinematics",
    "KNEE_FORWARD": "gaitlab.core.kinematics",
    "LegChains": "gaitlab.core.kinematics",
    "LegIKSolver": "gaitlab.core.kinematics",
    "NumericLegIK": "gaitlab.core.kinematics",
    "choose_knee_bends": "gaitlab.core.kinematics",
    "default_stance": "gaitlab.core.kinematics",
    "forward_kinematics": "gaitlab.core.kinematics",
    "knee_bend": "gaitlab.core.kinematics",
    "make_leg_ik": "gaitlab.core.kinematics",
    "IS_FRONT": "gaitlab.core.legs",
    "IS_LEFT": "gaitlab.core.legs",
    "JOINTS_PER_LEG": "gaitlab.core.legs",
    "LEG_NAMES": "gaitlab.core.legs",
    "NUM_LEGS": "gaitlab.core.legs",
    "GaitMetrics": "gaitlab.core.metrics",
    "MotionWindow": "gaitlab.core.metrics",
    "commanded_velocity": "gaitlab.core.metrics",
    "measure_quality": "gaitlab.core.metrics",
    "GAIT_NAMES": "gaitlab.core.params",
    "GaitParams": "gaitlab.core.params",
    "PARAM_SPECS": "gaitlab.core.params",
    "ParamSpec": "gaitlab.core.params",
    "SPEC_BY_NAME": "gaitlab.core.params",
    "params_from_display": "gaitlab.core.params",
    "parse_assignment": "gaitlab.core.params",
    "FootTrajectory": "gaitlab.core.trajectory",
    "base_stride": "gaitlab.core.trajectory",
    "stride_angles": "gaitlab.core.trajectory",
    "stride_vectors": "gaitlab.core.trajectory",
}
"""Where each public name lives."""

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    module = _HOME.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOME])
