"""``gaitlab trace``: run the generator without physics and write one CSV row per tick.

Columns: ``t`` [s]; ``phase_RF`` ... ``phase_LH`` [rad] (eq. 5); ``foot_RF_x``, ``foot_RF_y``,
``foot_RF_z``, ... [m] (body frame, origin at the body origin); ``q_RF_0`` ... ``q_LH_2`` [rad]
(URDF sign convention, joints from the body outwards); ``ok_RF`` ... ``ok_LH`` (1 if the IK
reached the target within the joint limits, else 0). The table can drive any other controller.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaitlab.atomicfile import atomic_write_text
from gaitlab.core.legs import JOINTS_PER_LEG, LEG_NAMES
from gaitlab.core.params import GaitParams
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

__all__ = ["TraceResult", "trace_columns", "run_trace"]


def trace_columns() -> list[str]:
    """CSV header of a trace."""
    cols = ["t"]
    cols += [f"phase_{leg}" for leg in LEG_NAMES]
    cols += [f"foot_{leg}_{axis}" for leg in LEG_NAMES for axis in "xyz"]
    cols += [f"q_{leg}_{j}" for leg in LEG_NAMES for j in range(JOINTS_PER_LEG)]
    cols += [f"ok_{leg}" for leg in LEG_NAMES]
    return cols


@dataclass(frozen=True)
class TraceResult:
    """What a trace produced."""

    table: np.ndarray
    """(ticks, columns) values in :func:`trace_columns` order."""
    failed_ticks: int
    """Ticks in which at least one leg was unreachable or outside its joint limits."""
    failures: tuple[str, ...]
    """Up to a few human-readable reasons, from the first failing tick."""


def run_trace(model: RobotModel, params: GaitParams, *, seconds: float, rate: float) -> TraceResult:
    """Run the generator for ``seconds`` at ``rate`` Hz from the locked gait pattern."""
    gen = GaitGenerator(model, params, dt=1.0 / rate)
    ticks = int(round(seconds * rate))
    table = np.empty((ticks, len(trace_columns())))
    failed = 0
    failures: tuple[str, ...] = ()
    for k in range(ticks):
        s = gen.step()
        ok = (s.reachable & s.within_limits)[0]
        row = table[k]
        row[0] = s.t
        row[1:5] = s.phase[0]
        row[5:17] = s.feet[0].reshape(-1)
        row[17:29] = s.q[0].reshape(-1)
        row[29:33] = ok
        if not ok.all():
            failed += 1
            if not failures:
                failures = tuple(model.ik.solve(s.feet[0]).describe_failures())
    return TraceResult(table=table, failed_ticks=failed, failures=failures)


def write_trace_csv(path: Path, result: TraceResult) -> None:
    """Write the trace as CSV atomically (full float precision)."""
    buf = io.StringIO()
    buf.write(",".join(trace_columns()) + "\n")
    ok_from = len(trace_columns()) - len(LEG_NAMES)
    for row in result.table:
        cells = [repr(float(v)) for v in row[:ok_from]] + [str(int(v)) for v in row[ok_from:]]
        buf.write(",".join(cells) + "\n")
    atomic_write_text(path, buf.getvalue())
