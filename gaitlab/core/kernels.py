"""Compiled kernels: the CPG step, the mapping function and the closed-form leg IK, fused.

One code path for one robot and for thousands: every kernel loops over N robots (N = 1 is just
N = 1), and the loop over robots is parallel for large batches. The mathematics is that of
:mod:`gaitlab.core.cpg` (eqs. 1-5, RK4 with adaptive substeps), :mod:`gaitlab.core.trajectory`
(eqs. 6-16) and :class:`gaitlab.core.kinematics.ClosedFormLegIK` (derivation there); those
modules validate parameters and pack them into the flat per-robot tables read here:

* the CPG table, (N, :data:`~gaitlab.core.cpg_kernels.CPG_COLUMNS`), built by
  ``CPGCoefficients.from_params``;
* the mapping table, (N, :data:`MAP_COLUMNS`): stride vectors, stride height, P_idle, built by
  ``FootTrajectory.from_params``;
* the IK geometry, (4, ``IK_COLUMNS``), built once per robot model by ``ClosedFormLegIK``
  (:mod:`gaitlab.core.ik_kernels`).

Why tables: numba's dispatcher checks every argument on each call (about 0.1 us per array), so a
tick that passed the twenty arrays of the numpy objects would spend more time on the call than
on the arithmetic. Packing costs a few microseconds when the parameters change, nothing per tick:
parameters may still change on every tick.

Why numba: the numpy version of a tick is about fifty small array operations whose per-call
overhead (1-2 us each) sets a floor of about 100 us for one robot; compiled, the same arithmetic
takes a few microseconds. numba compiles plain Python over arrays (no second implementation in C
to keep in step), caches the machine code on disk, and runs the same functions uncompiled when
it is not available (:mod:`gaitlab.core.jit`).

Layout: a tick works on blocks of :data:`~gaitlab.core.block.BLOCK_ROBOTS` robots in the
flat structure-of-arrays layout of :mod:`gaitlab.core.block`: each stage (the CPG's RK4 stages,
then the phases and feet, then the IK, leg by leg) runs over the whole block before the next,
and the compiler vectorises those loops over robots. The blocks are the unit of the parallel
loop.

Accuracy: the formulas follow the numpy derivations, with changes that alter results by
rounding only: tanh, atan2 and acos from :mod:`gaitlab.core.fastmath` (branch-free, so that
the loops vectorise), the swing's sines from the oscillator state (see :func:`_foot`), and two
angle differences of the IK taken as one atan2 each. Each robot is computed independently of
the others, so a batch gives exactly the results of its robots run one by one, given the same
RK4 substep count (chosen for the whole batch, as :meth:`HopfNetwork.step` always did).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gaitlab.core import fastmath
from gaitlab.core.block import (
    AMPLITUDE,
    BLOCK_ROBOTS,
    HEIGHT,
    LEG_DELTA,
    LEG_FOOT,
    LEG_IDLE,
    LEG_PHASE,
    LEG_Q,
    LEG_RESIDUAL,
    LEG_STRIDE,
    LEG_WITHIN,
    LEVEL,
    leg_block,
)
from gaitlab.core.cpg_kernels import BLOCK_ROWS, STATE, rk4_block, substeps_for
from gaitlab.core.ik_kernels import REACH_TOLERANCE, ik_block
from gaitlab.core.jit import ensure_entry, kernel, prange, register_entry

__all__ = [
    "MAP_COLUMNS",
    "PARALLEL_MIN_ROBOTS",
    "generator_tick",
    "map_feet",
    "tick_kernel",
]

PARALLEL_MIN_ROBOTS = 128
"""Batches of at least this many robots run on all cores. Measured on 2 cores, random states:
64 robots 28 us a tick on one core, 27 on two (the threads cost what they save); 128 robots 53
against 32 us; 256 robots 103 against 45 us."""

_LEGS = 4
B = BLOCK_ROBOTS
_PI = math.pi
_TWO_PI = 2.0 * math.pi

# -- the mapping table: one row per robot ---------------------------------------------------
MAP_STRIDE = 0  # 12 columns: stride vector S_i (leg-major, xyz) [m]
MAP_P_IDLE = 12  # 12 columns: neutral foot P_idle (leg-major, xyz) [m]
MAP_HEIGHT = 24  # S_H [m]
MAP_COLUMNS = 25

# -- the feedback correction: one row per robot (gaitlab.core.feedback.FootCorrection) -------
CORR_LEVEL = 0  # 3 columns: the z row of Ry(c_pitch) Rx(c_roll)
CORR_DELTA = 3  # 12 columns: stride vector change (leg-major, xyz) [m]
CORR_COLUMNS = 15

# -- the output block of a tick: one (4, 9) block per robot ---------------------------------
OUT_PHASE = 0
OUT_FEET = 1  # 3 columns [m]
OUT_Q = 4  # 3 columns [rad]
OUT_RESIDUAL = 7  # distance of the solved foot from its target [m]: reachable below REACH_TOLERANCE
OUT_WITHIN = 8  # 1.0 where the angles are within the joint limits, else 0.0
OUT_COLUMNS = 9


@kernel(inline=True)
def _foot(phase, sin2, cos2, amplitude, w, v, b, correct):  # noqa: PLR0913  # pragma: no cover
    """Foot target at ``phase`` (eqs. 6-16 and the feedback correction) of robot b of the block
    ``w``, into the leg block view ``v`` (:func:`~gaitlab.core.block.leg_block`); sin2, cos2
    are sin 2·phase and cos 2·phase.
    ``correct``: apply the block's correction rows (neutral ones where a robot has none: one
    version of the loop instead of one per combination, which compiled four times longer).

    The swing's two sines come from them without a libm call: sin(2 phase) is sin2 itself, and
    with u = 1 - |1 - 2 phase / pi|, sin(2 pi u) = ±sin(4 phase) = ±2 sin2 cos2 (+ for
    phase <= pi/2). The tick has sin2 and cos2 from the oscillator state (one division); both
    sines per swing leg cost more than the rest of the mapping together, and their branch
    mispredicts on random phases: swing and stance are selects here.
    """
    swing = phase >= 0.0
    abs_phase = abs(phase)
    u = 1.0 - abs(1.0 - abs_phase * (2.0 / _PI))
    sin_4 = 2.0 * sin2 * cos2
    sin_2pi_u = sin_4 if abs_phase <= _PI / 2.0 else -sin_4
    x0 = abs_phase / _PI - 0.5 - (sin2 / _TWO_PI if swing else 0.0)
    z0 = u - sin_2pi_u / _TWO_PI if swing else 0.0
    x0 *= amplitude
    z0 *= amplitude
    fx = x0 * v[LEG_STRIDE * B + b] + v[LEG_IDLE * B + b]
    fy = x0 * v[(LEG_STRIDE + 1) * B + b] + v[(LEG_IDLE + 1) * B + b]
    fz = x0 * v[(LEG_STRIDE + 2) * B + b] + v[(LEG_IDLE + 2) * B + b]
    fz += w[HEIGHT * B + b] * z0
    if correct:
        fx += x0 * v[LEG_DELTA * B + b]
        fy += x0 * v[(LEG_DELTA + 1) * B + b]
        fz += x0 * v[(LEG_DELTA + 2) * B + b]
        fz = fx * w[LEVEL * B + b] + fy * w[(LEVEL + 1) * B + b] + fz * w[(LEVEL + 2) * B + b]
    v[LEG_FOOT * B + b] = fx
    v[(LEG_FOOT + 1) * B + b] = fy
    v[(LEG_FOOT + 2) * B + b] = fz


@kernel(inline=True)
def _load_mapping(w, mapping, corr, first, count, levels, turns):  # pragma: no cover - compiled
    """The block's rows of the mapping table (N rows, or one for every robot) and, where used,
    of the correction."""
    one_row = mapping.shape[0] == 1
    for b in range(count):
        n = first + b
        row = 0 if one_row else n
        w[HEIGHT * B + b] = mapping[row, MAP_HEIGHT]
        for leg in range(_LEGS):
            v = leg_block(w, leg)
            for k in range(3):
                v[(LEG_STRIDE + k) * B + b] = mapping[row, MAP_STRIDE + 3 * leg + k]
                v[(LEG_IDLE + k) * B + b] = mapping[row, MAP_P_IDLE + 3 * leg + k]
                delta = corr[n, CORR_DELTA + 3 * leg + k] if turns else 0.0
                v[(LEG_DELTA + k) * B + b] = delta
        for k in range(3):  # without a posture correction: the z row of the identity
            level = corr[n, CORR_LEVEL + k] if levels else (1.0 if k == 2 else 0.0)
            w[(LEVEL + k) * B + b] = level


def _tick(
    z, cpg, mapping, amplitude, corr, levels, turns, geo, signs, dt, substeps, solve_ik, out
):  # pragma: no cover - compiled
    """One generator tick for N robots: CPG (RK4, ``substeps`` of dt / substeps), phases,
    mapping and, if ``solve_ik``, the closed-form IK.

    Args:
        z: (N, 4) complex oscillator state, advanced in place.
        cpg: (N, CPG_COLUMNS) CPG table. mapping: (N, MAP_COLUMNS) mapping table.
        amplitude: (N,) stride amplitude in [0, 1].
        corr: (N, CORR_COLUMNS) feedback correction, used where ``levels`` / ``turns``.
        geo: (4, IK_COLUMNS) IK geometry; signs: (2, 4) knee and hip signs of the knee branch.
        dt: step [s]; substeps >= 1, or -1 for the count the step needs (chosen for the whole
            batch, :func:`~gaitlab.core.cpg_kernels.substeps_for`), or 0 to step nothing
            (the targets at the current state).
        out: (N, 4, OUT_COLUMNS) phase, feet and, with ``solve_ik``, q, residual and the
            within-limits flag (one float array: one allocation and one argument per tick).

    Returns the substeps used and the number of legs, over all robots, whose solution is
    unreachable or outside the joint limits (0 without ``solve_ik``): a caller sees at once
    whether every target may be sent.
    """
    count = z.shape[0]
    if substeps < 0:
        substeps = substeps_for(z, cpg, dt)
    h = dt / max(substeps, 1)
    failed = 0
    for block in prange((count + B - 1) // B):
        first = block * B
        robots = min(B, count - first)
        w = np.empty(BLOCK_ROWS * B)
        rk4_block(z, cpg, first, robots, substeps, h, w)
        _load_mapping(w, mapping, corr, first, robots, levels, turns)
        for b in range(robots):
            w[AMPLITUDE * B + b] = amplitude[first + b]
        for leg in range(z.shape[1]):  # a run-time count: not unrolled into four copies
            v = leg_block(w, leg)
            xy = w[(STATE + 2 * leg) * B : (STATE + 2 * leg + 2) * B]
            for b in range(robots):
                x = xy[b]
                y = xy[B + b]
                phase = fastmath.atan2(y, x)
                v[LEG_PHASE * B + b] = phase
                # sin and cos of twice the phase: 2 x y / r^2, (x^2 - y^2) / r^2.
                r2 = x * x + y * y
                inv_r2 = 1.0 / r2 if r2 > 0.0 else 0.0
                sin2 = 2.0 * x * y * inv_r2
                cos2 = (x - y) * (x + y) * inv_r2
                _foot(phase, sin2, cos2, w[AMPLITUDE * B + b], w, v, b, levels or turns)
        if solve_ik:
            ik_block(w, robots, geo, signs, 0)
        for leg in range(_LEGS):
            v = leg_block(w, leg)
            for b in range(robots):
                n = first + b
                out[n, leg, OUT_PHASE] = v[LEG_PHASE * B + b]
                for k in range(3):
                    out[n, leg, OUT_FEET + k] = v[(LEG_FOOT + k) * B + b]
                if solve_ik:
                    for k in range(3):
                        out[n, leg, OUT_Q + k] = v[(LEG_Q + k) * B + b]
                    res = v[LEG_RESIDUAL * B + b]
                    within = v[LEG_WITHIN * B + b]
                    out[n, leg, OUT_RESIDUAL] = res
                    out[n, leg, OUT_WITHIN] = within
                    if not (within != 0.0 and res < REACH_TOLERANCE):
                        failed += 1  # a reduction in the parallel loop
    return substeps, failed


@kernel()
def map_feet(phase, mapping, amplitude, feet):  # pragma: no cover - compiled
    """The mapping function alone: feet (N, 4, 3) [m] for phases (N, 4) [rad] and amplitudes
    (N,); ``mapping`` has N rows, or one row used for every phase row."""
    w = np.empty(BLOCK_ROWS * B)
    no_correction = np.empty((0, CORR_COLUMNS))  # not read: no levels, no turns
    count = phase.shape[0]
    for first in range(0, count, B):
        robots = min(B, count - first)
        _load_mapping(w, mapping, no_correction, first, robots, False, False)
        for leg in range(_LEGS):
            v = leg_block(w, leg)
            for b in range(robots):
                p = phase[first + b, leg]
                sin2 = math.sin(2.0 * p)
                cos2 = math.cos(2.0 * p)
                _foot(p, sin2, cos2, amplitude[first + b], w, v, b, False)
                for k in range(3):
                    feet[first + b, leg, k] = v[(LEG_FOOT + k) * B + b]


generator_tick = kernel()(_tick)
"""The tick kernel for small batches (one thread)."""
generator_tick_parallel = kernel(parallel=True, name="_tick_parallel")(_tick)
"""The same kernel, compiled with the loop over robots on all cores."""


def _tick_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    c2, f1 = t.Array(t.complex128, 2, "C"), t.Array(t.float64, 1, "C", readonly=True)
    f2 = t.Array(t.float64, 2, "C", readonly=True)
    return t.UniTuple(t.int64, 2)(
        c2,
        f2,
        f2,
        f1,
        f2,
        t.boolean,
        t.boolean,
        f2,
        f2,
        t.float64,
        t.int64,
        t.boolean,
        t.Array(t.float64, 3, "C"),
    )


def _map_feet_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    f2 = t.Array(t.float64, 2, "C", readonly=True)
    return t.void(f2, f2, t.Array(t.float64, 1, "C", readonly=True), t.Array(t.float64, 3, "C"))


register_entry(map_feet, _map_feet_signature)
register_entry(generator_tick, _tick_signature)
register_entry(generator_tick_parallel, _tick_signature, on_demand=True)


_parallel_ready = False


def _prepare_parallel() -> None:
    global _parallel_ready
    ensure_entry(generator_tick_parallel)
    _parallel_ready = True


def tick_kernel(num_robots: int) -> Any:
    """The compiled :func:`generator_tick` for a batch of ``num_robots``: one core for small
    batches, all cores from :data:`PARALLEL_MIN_ROBOTS` (the parallel kernel is prepared on
    first use). A generator, whose batch size is fixed, looks it up once."""
    if num_robots < PARALLEL_MIN_ROBOTS:
        return generator_tick
    if not _parallel_ready:
        _prepare_parallel()
    return generator_tick_parallel
