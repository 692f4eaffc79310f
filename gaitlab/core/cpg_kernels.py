"""Compiled CPG kernels: RK4 of the four coupled Hopf oscillators (eqs. 1-4), a block of robots
at a time, and the substep count of a step.

The mathematics and the choice of substeps are those of :mod:`gaitlab.core.cpg`, which builds
the per-robot table read here (``CPGCoefficients.from_params``); the generator's fused tick
(:mod:`gaitlab.core.kernels`) calls :func:`rk4_block` for each block of robots.

Why blocks. One robot's RK4 substep is a chain of four dependent stages, each ending in the
tanh of the stance/swing switch: done robot by robot the processor waits on that chain (about
250 ns per robot and substep on random phases). :func:`rk4_block` runs each stage for a whole
block of robots before the next (structure of arrays: one row per state component, one column
per robot), so the work of different robots overlaps and the compiler can vectorise the loop
over robots. Each robot's arithmetic is unchanged, operation for operation: a robot gives the
same bits alone or in any block.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core import fastmath
from gaitlab.core.jit import kernel, register_entry

__all__ = [
    "BLOCK_ROBOTS",
    "CPG_COLUMNS",
    "MAX_RADIAL_RATE_PER_SUBSTEP",
    "MAX_SWITCH_JUMP_PER_SUBSTEP",
    "MAX_TURN_PER_SUBSTEP",
    "RK4_WORK_ROWS",
    "cpg_step",
    "cpg_substeps",
    "rk4_block",
    "substeps_for",
]

MAX_SWITCH_JUMP_PER_SUBSTEP = 0.045
"""Largest jump of the rotation at the stance/swing switch per substep, |β-1| ω_sw h [rad]."""

MAX_TURN_PER_SUBSTEP = 0.3
"""Largest oscillator rotation in one RK4 substep [rad]."""

MAX_RADIAL_RATE_PER_SUBSTEP = 1.0
"""Largest |λ h| of the radial mode in one RK4 substep (RK4 is stable up to 2.78)."""

BLOCK_ROBOTS = 64
"""Robots per block (the unit of the parallel loop too): the block's state, stages and
coefficients, 48 rows of 64 doubles, stay in the first-level cache."""

_LEGS = 4
_STATE = 2 * _LEGS  # x0, y0, x1, y1, x2, y2, x3, y3


# -- the CPG table: one row per robot -------------------------------------------------------
CPG_LIN_RE = 0  # α μ [1/s]
CPG_LIN_IM = 1  # ω_sw (1 + β) / 2 [rad/s]
CPG_ALPHA = 2  # α [1/s]
CPG_HALF_SPAN = 3  # ω_sw (β - 1) / 2 [rad/s], times tanh(a y / 2)
CPG_HALF_A = 4  # a / 2
CPG_TURN_RATE = 5  # max(β, 1) ω_sw [rad/s]
CPG_SWITCH_JUMP = 6  # |β - 1| ω_sw [rad/s]
CPG_ALPHA_MU = 7  # α max(μ, 1) [1/s]
CPG_ETA_U_RE = 8  # 4 columns: Re η exp(j φ_i)
CPG_ETA_U_IM = 12  # 4 columns: Im η exp(j φ_i)
CPG_U_CONJ_RE = 16  # 4 columns: Re exp(-j φ_i)
CPG_U_CONJ_IM = 20  # 4 columns: Im exp(-j φ_i)
CPG_COLUMNS = 24

RK4_WORK_ROWS = CPG_COLUMNS + 4 * _STATE
"""Rows of :func:`rk4_block`'s scratch block (the coefficients, then 4 x 8 state)."""


@kernel(inline=True)
def substeps_for(z, cpg, dt):  # pragma: no cover - compiled
    """RK4 substeps for a step of dt [s] of the whole batch (see :mod:`gaitlab.core.cpg`)."""
    turn = 0.0
    jump = 0.0
    alpha_mu = 0.0
    alpha = 0.0
    r2_max = 0.0
    for n in range(z.shape[0]):
        turn = max(turn, cpg[n, CPG_TURN_RATE])
        jump = max(jump, cpg[n, CPG_SWITCH_JUMP])
        alpha_mu = max(alpha_mu, cpg[n, CPG_ALPHA_MU])
        alpha = max(alpha, cpg[n, CPG_ALPHA])
        for i in range(_LEGS):
            zi = z[n, i]
            r2_max = max(r2_max, zi.real * zi.real + zi.imag * zi.imag)
    radial = 2.0 * max(alpha_mu, alpha * r2_max)
    count = max(
        jump * dt / MAX_SWITCH_JUMP_PER_SUBSTEP,
        turn * dt / MAX_TURN_PER_SUBSTEP,
        radial * dt / MAX_RADIAL_RATE_PER_SUBSTEP,
    )
    return max(1, math.ceil(count - 1e-9))


@kernel()
def cpg_substeps(z, cpg, dt):  # pragma: no cover - compiled
    """:func:`substeps_for` as an entry point (the generator's tick inlines it)."""
    return substeps_for(z, cpg, dt)


@kernel(inline=True)
def _derivative(s, coef, count, k):  # pragma: no cover - compiled
    """dz/dt of eqs. 1-4 for the block's robots: s and k are (8, B) (x0, y0, ... y3 by robot),
    coef the block's coefficients (CPG_COLUMNS, B)."""
    for b in range(count):
        # Coupling η u (u^H z): u_conj · z, a complex sum over the four legs.
        c_re = 0.0
        c_im = 0.0
        for j in range(_LEGS):
            ur = coef[CPG_U_CONJ_RE + j, b]
            ui = coef[CPG_U_CONJ_IM + j, b]
            xj = s[2 * j, b]
            yj = s[2 * j + 1, b]
            c_re += ur * xj - ui * yj
            c_im += ur * yj + ui * xj
        for i in range(_LEGS):
            xi = s[2 * i, b]
            yi = s[2 * i + 1, b]
            rate_re = coef[CPG_LIN_RE, b] - coef[CPG_ALPHA, b] * (xi * xi + yi * yi)
            # tanh(a y / 2) without a jump or a libm call (see fastmath.tanh): glibc's expm1
            # behind a saturation test cost more than the rest of the substep together.
            switch = fastmath.tanh(coef[CPG_HALF_A, b] * yi)
            rate_im = coef[CPG_LIN_IM, b] + coef[CPG_HALF_SPAN, b] * switch
            er = coef[CPG_ETA_U_RE + i, b]
            ei = coef[CPG_ETA_U_IM + i, b]
            k[2 * i, b] = rate_re * xi - rate_im * yi + (er * c_re - ei * c_im)
            k[2 * i + 1, b] = rate_re * yi + rate_im * xi + (er * c_im + ei * c_re)


@kernel(inline=True)
def rk4_block(z, cpg, first, count, substeps, h, work):  # pragma: no cover - compiled
    """``substeps`` RK4 steps of length h for robots first .. first + count - 1 of z (N, 4)
    complex, in place.

    ``work`` is a (RK4_WORK_ROWS, BLOCK_ROBOTS) scratch block: the block's coefficients,
    then state, stage state, stage derivative and accumulator (8 rows each).
    """
    coef = work[:CPG_COLUMNS]
    s = work[CPG_COLUMNS : CPG_COLUMNS + _STATE]
    stage = work[CPG_COLUMNS + _STATE : CPG_COLUMNS + 2 * _STATE]
    k = work[CPG_COLUMNS + 2 * _STATE : CPG_COLUMNS + 3 * _STATE]
    acc = work[CPG_COLUMNS + 3 * _STATE : CPG_COLUMNS + 4 * _STATE]
    for b in range(count):
        n = first + b
        for col in range(CPG_COLUMNS):
            coef[col, b] = cpg[n, col]
        for i in range(_LEGS):
            s[2 * i, b] = z[n, i].real
            s[2 * i + 1, b] = z[n, i].imag
    h2 = h / 2.0
    h6 = h / 6.0
    for _ in range(substeps):
        for r in range(_STATE):
            for b in range(count):
                stage[r, b] = s[r, b]
                acc[r, b] = 0.0
        # Stages k1..k4 at s, s + h/2 k1, s + h/2 k2, s + h k3; weights 1, 2, 2, 1.
        for step in range(4):
            _derivative(stage, coef, count, k)
            weight = 2.0 if step == 1 or step == 2 else 1.0
            advance = h if step == 2 else h2
            for r in range(_STATE):
                for b in range(count):
                    acc[r, b] += weight * k[r, b]
                    stage[r, b] = s[r, b] + advance * k[r, b]
        for r in range(_STATE):
            for b in range(count):
                s[r, b] += h6 * acc[r, b]
    for b in range(count):
        for i in range(_LEGS):
            z[first + b, i] = complex(s[2 * i, b], s[2 * i + 1, b])


@kernel()
def cpg_step(z, cpg, dt, substeps, phase):  # pragma: no cover - compiled
    """The CPG alone: ``substeps`` RK4 steps of dt / substeps for z (N, 4), in place; the new
    phases (eq. 5) into ``phase`` (N, 4)."""
    work = np.empty((RK4_WORK_ROWS, BLOCK_ROBOTS))
    h = dt / substeps
    count = z.shape[0]
    for first in range(0, count, BLOCK_ROBOTS):
        rk4_block(z, cpg, first, min(BLOCK_ROBOTS, count - first), substeps, h, work)
    for n in range(count):
        for leg in range(_LEGS):
            phase[n, leg] = fastmath.atan2(z[n, leg].imag, z[n, leg].real)


def _substeps_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    return t.int64(
        t.Array(t.complex128, 2, "C", readonly=True),
        t.Array(t.float64, 2, "C", readonly=True),
        t.float64,
    )


def _cpg_step_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    return t.void(
        t.Array(t.complex128, 2, "C"),
        t.Array(t.float64, 2, "C", readonly=True),
        t.float64,
        t.int64,
        t.Array(t.float64, 2, "C"),
    )


# Read-only input types accept writable arrays too (numba converts mutable to read-only).
register_entry(cpg_substeps, _substeps_signature)
register_entry(cpg_step, _cpg_step_signature)
