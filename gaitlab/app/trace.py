"""``gaitlab trace``: run the generator without physics and write one CSV row per tick.

Columns: ``t`` [s]; ``phase_RF`` ... ``phase_LH`` [rad] (eq. 5); ``foot_RF_x``, ``foot_RF_y``,
``foot_RF_z``, ... [m] (body frame, origin at the body origin); ``q_RF_0`` ... ``q_LH_2`` [rad]
(URDF sign convention, joints from the body outwards); ``ok_RF`` ... ``ok_LH`` (1 if the IK
reached the target within the joint limits, else 0). The table can drive any other controller.

Rows are produced in blocks (:func:`trace_blocks`) and :func:`stream_trace_csv` writes each block
as it comes, so a trace of any length runs in constant memory. The file is still atomic: the rows
go to a temporary file that is renamed over ``--out`` only when the last row is written; a failed
or interrupted trace leaves neither a partial file nor the temporary one.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

from gaitlab.atomicfile import atomic_writer
from gaitlab.core.legs import JOINTS_PER_LEG, LEG_NAMES
from gaitlab.core.params import GaitParams
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

__all__ = [
    "TraceResult",
    "TraceSummary",
    "run_trace",
    "stream_trace_csv",
    "trace_blocks",
    "trace_columns",
    "write_trace_csv",
]

BLOCK_TICKS = 256
"""Rows computed and written at a time by :func:`stream_trace_csv` (about 70 kB of floats)."""
_FEET = slice(5, 17)
_OK_FROM = 29
"""First ``ok_*`` column; the columns before it are floats."""


def trace_columns() -> list[str]:
    """CSV header of a trace."""
    cols = ["t"]
    cols += [f"phase_{leg}" for leg in LEG_NAMES]
    cols += [f"foot_{leg}_{axis}" for leg in LEG_NAMES for axis in "xyz"]
    cols += [f"q_{leg}_{j}" for leg in LEG_NAMES for j in range(JOINTS_PER_LEG)]
    cols += [f"ok_{leg}" for leg in LEG_NAMES]
    return cols


@dataclass(frozen=True)
class TraceSummary:
    """What a trace produced, without the table."""

    ticks: int
    """Rows written."""
    failed_ticks: int
    """Ticks in which at least one leg was unreachable or outside its joint limits."""
    failures: tuple[str, ...]
    """Up to a few human-readable reasons, from the first failing tick."""


@dataclass(frozen=True)
class TraceResult:
    """A trace held in memory (for short traces and tests; the CLI streams instead)."""

    table: np.ndarray
    """(ticks, columns) values in :func:`trace_columns` order."""
    failed_ticks: int
    """Ticks in which at least one leg was unreachable or outside its joint limits."""
    failures: tuple[str, ...]
    """Up to a few human-readable reasons, from the first failing tick."""


def trace_blocks(
    model: RobotModel,
    params: GaitParams,
    *,
    seconds: float,
    rate: float,
    block_ticks: int = BLOCK_TICKS,
) -> Iterator[np.ndarray]:
    """Run the generator for ``seconds`` at ``rate`` Hz from the locked gait pattern.

    Yields:
        (n, columns) arrays in :func:`trace_columns` order, n <= ``block_ticks``; a new array
        each time, so a consumer may keep them.
    """
    gen = GaitGenerator(model, params, dt=1.0 / rate)
    ticks = int(round(seconds * rate))
    width = len(trace_columns())
    for start in range(0, ticks, block_ticks):
        block = np.empty((min(block_ticks, ticks - start), width))
        for row in block:
            s = gen.step()
            row[0] = s.t
            row[1:5] = s.phase[0]
            row[_FEET] = s.feet[0].reshape(-1)
            row[17:29] = s.q[0].reshape(-1)
            row[_OK_FROM:] = (s.reachable & s.within_limits)[0]
        yield block


class _Tally:
    """Counts failing ticks block by block and explains the first one."""

    def __init__(self, model: RobotModel) -> None:
        self._model = model
        self.ticks = 0
        self.failed = 0
        self.failures: tuple[str, ...] = ()

    def add(self, block: np.ndarray) -> None:
        bad = ~np.all(block[:, _OK_FROM:] == 1.0, axis=1)
        self.ticks += len(block)
        self.failed += int(bad.sum())
        if bad.any() and not self.failures:
            feet = block[int(np.argmax(bad)), _FEET].reshape(len(LEG_NAMES), 3)
            self.failures = tuple(self._model.ik.solve(feet).describe_failures())

    def summary(self) -> TraceSummary:
        return TraceSummary(ticks=self.ticks, failed_ticks=self.failed, failures=self.failures)


def run_trace(model: RobotModel, params: GaitParams, *, seconds: float, rate: float) -> TraceResult:
    """The whole trace in memory (see :func:`stream_trace_csv` for long ones)."""
    tally = _Tally(model)
    blocks = []
    for block in trace_blocks(model, params, seconds=seconds, rate=rate):
        tally.add(block)
        blocks.append(block)
    table = np.concatenate(blocks) if blocks else np.empty((0, len(trace_columns())))
    return TraceResult(table=table, failed_ticks=tally.failed, failures=tally.failures)


def _write_csv(fh: BinaryIO, blocks: Iterable[np.ndarray]) -> None:
    """Header, then one line per row: floats as ``repr`` (full precision), ``ok_*`` as 0/1."""
    fh.write((",".join(trace_columns()) + "\n").encode("ascii"))
    for block in blocks:
        lines = [
            ",".join([*map(repr, row[:_OK_FROM]), *(str(int(v)) for v in row[_OK_FROM:])])
            for row in block.tolist()
        ]
        if not lines:
            continue
        fh.write(("\n".join(lines) + "\n").encode("ascii"))


def stream_trace_csv(
    path: str | os.PathLike[str],
    model: RobotModel,
    params: GaitParams,
    *,
    seconds: float,
    rate: float,
) -> TraceSummary:
    """Run a trace and write it to ``path`` as CSV, atomically and in constant memory.

    Raises:
        OutputFileError: ``path`` cannot be written (checked before the first tick).
    """
    tally = _Tally(model)

    def counted() -> Iterator[np.ndarray]:
        for block in trace_blocks(model, params, seconds=seconds, rate=rate):
            tally.add(block)
            yield block

    with atomic_writer(path) as fh:
        _write_csv(fh, counted())
    return tally.summary()


def write_trace_csv(path: str | os.PathLike[str], result: TraceResult) -> None:
    """Write an in-memory trace as CSV atomically (same format as :func:`stream_trace_csv`)."""
    with atomic_writer(path) as fh:
        _write_csv(fh, [result.table])
