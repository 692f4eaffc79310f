"""Compiled CPG kernels: RK4 of the four coupled Hopf oscillators (eqs. 1-4), a block of robots
at a time, and the substep count of a step.

The mathematics and the choice of substeps are those of :mod:`gaitlab.core.cpg`, which builds
the per-robot table read here (``CPGCoefficients.from_params``); the generator's fused tick
(:mod:`gaitlab.core.kernels`) calls :func:`rk4_block` for each block of robots.

Why blocks. One robot's RK4 substep is a chain of four dependent stages, each ending in the
tanh of the stance/swing switch: done robot by robot the processor waits on that chain (about
250 ns per robot and substep on random phases). :func:`rk4_block` runs each stage for a whole
block of robots before the next, in the layout of :mod:`gaitlab.core.block` (one row per state
component and coefficient, one column per robot), and the compiler vectorises the loop over the
block's robots. Each robot's arithmetic is unchanged, operation for operation: a robot gives
the same bits alone or in any block.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core import fastmath
from gaitlab.core.block import BLOCK_ROBOTS, CPG_AT
from gaitlab.core.jit import kernel, register_entry

__all__ = [
    "BLOCK_ROWS",
    "CPG_COLUMNS",
    "MAX_RADIAL_RATE_PER_SUBSTEP",
    "MAX_SWITCH_JUMP_PER_SUBSTEP",
    "MAX_TURN_PER_SUBSTEP",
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

# -- the CPG's rows of a block (gaitlab.core.block), from CPG_AT --------------------------
COEF = CPG_AT  # CPG_COLUMNS rows: the table's columns
STATE = COEF + CPG_COLUMNS  # 8 rows: x0, y0, ... x3, y3
STAGE = STATE + _STATE  # 8 rows: the state of the RK4 stage
DERIV = STAGE + _STATE  # 8 rows: its derivative
ACC = DERIV + _STATE  # 8 rows: the weighted sum of the stage derivatives
BLOCK_ROWS = ACC + _STATE
"""Rows of a whole block (the CPG's part is the last)."""
B = BLOCK_ROBOTS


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
def _leg_rate(x, y, lin_re, alpha, lin_im, half_span, half_a, eta_re, eta_im, c_re, c_im):  # noqa: PLR0913  # pragma: no cover
    """dz_i/dt of eqs. 1-4 for one leg at z_i = x + jy, given the coupling sum c = u^H z."""
    rate_re = lin_re - alpha * (x * x + y * y)
    # tanh(a y / 2) without a jump or a libm call (see fastmath.tanh): glibc's expm1 behind
    # a saturation test cost more than the rest of the substep together.
    rate_im = lin_im + half_span * fastmath.tanh(half_a * y)
    dx = rate_re * x - rate_im * y + (eta_re * c_re - eta_im * c_im)
    dy = rate_re * y + rate_im * x + (eta_re * c_im + eta_im * c_re)
    return dx, dy


@kernel()
def _derivative(w, count):  # pragma: no cover - compiled
    """dz/dt of eqs. 1-4 for the block's robots: from the STAGE rows into the DERIV rows.

    The four legs are written out (a loop over legs inside would be the innermost loop, and
    the loop over robots would not vectorise).
    """
    for b in range(count):
        st = STAGE * B + b
        x0 = w[st]
        y0 = w[st + B]
        x1 = w[st + 2 * B]
        y1 = w[st + 3 * B]
        x2 = w[st + 4 * B]
        y2 = w[st + 5 * B]
        x3 = w[st + 6 * B]
        y3 = w[st + 7 * B]
        # Coupling η u (u^H z): u_conj · z, a complex sum over the four legs.
        ur = (COEF + CPG_U_CONJ_RE) * B + b
        ui = (COEF + CPG_U_CONJ_IM) * B + b
        c_re = w[ur] * x0 - w[ui] * y0
        c_re += w[ur + B] * x1 - w[ui + B] * y1
        c_re += w[ur + 2 * B] * x2 - w[ui + 2 * B] * y2
        c_re += w[ur + 3 * B] * x3 - w[ui + 3 * B] * y3
        c_im = w[ur] * y0 + w[ui] * x0
        c_im += w[ur + B] * y1 + w[ui + B] * x1
        c_im += w[ur + 2 * B] * y2 + w[ui + 2 * B] * x2
        c_im += w[ur + 3 * B] * y3 + w[ui + 3 * B] * x3
        lin_re = w[(COEF + CPG_LIN_RE) * B + b]
        alpha = w[(COEF + CPG_ALPHA) * B + b]
        lin_im = w[(COEF + CPG_LIN_IM) * B + b]
        span = w[(COEF + CPG_HALF_SPAN) * B + b]
        half_a = w[(COEF + CPG_HALF_A) * B + b]
        er = (COEF + CPG_ETA_U_RE) * B + b
        ei = (COEF + CPG_ETA_U_IM) * B + b
        d = DERIV * B + b
        dx, dy = _leg_rate(x0, y0, lin_re, alpha, lin_im, span, half_a, w[er], w[ei], c_re, c_im)
        w[d] = dx
        w[d + B] = dy
        er += B
        ei += B
        dx, dy = _leg_rate(x1, y1, lin_re, alpha, lin_im, span, half_a, w[er], w[ei], c_re, c_im)
        w[d + 2 * B] = dx
        w[d + 3 * B] = dy
        er += B
        ei += B
        dx, dy = _leg_rate(x2, y2, lin_re, alpha, lin_im, span, half_a, w[er], w[ei], c_re, c_im)
        w[d + 4 * B] = dx
        w[d + 5 * B] = dy
        er += B
        ei += B
        dx, dy = _leg_rate(x3, y3, lin_re, alpha, lin_im, span, half_a, w[er], w[ei], c_re, c_im)
        w[d + 6 * B] = dx
        w[d + 7 * B] = dy


@kernel()
def rk4_block(z, cpg, first, count, substeps, h, w):  # pragma: no cover - compiled
    """``substeps`` RK4 steps of length h for robots first .. first + count - 1 of z (N, 4)
    complex, in place; the block ``w`` (:mod:`gaitlab.core.block`) holds their coefficients
    and, after the call, their state in the STATE rows (also for ``substeps`` 0)."""
    for b in range(count):
        n = first + b
        for col in range(CPG_COLUMNS):
            w[(COEF + col) * B + b] = cpg[n, col]
        for i in range(_LEGS):
            w[(STATE + 2 * i) * B + b] = z[n, i].real
            w[(STATE + 2 * i + 1) * B + b] = z[n, i].imag
    h2 = h / 2.0
    h6 = h / 6.0
    for _ in range(substeps):
        for r in range(_STATE):
            for b in range(count):
                w[(STAGE + r) * B + b] = w[(STATE + r) * B + b]
                w[(ACC + r) * B + b] = 0.0
        # Stages k1..k4 at s, s + h/2 k1, s + h/2 k2, s + h k3; weights 1, 2, 2, 1.
        for step in range(4):
            _derivative(w, count)
            weight = 2.0 if step == 1 or step == 2 else 1.0
            advance = h if step == 2 else h2
            for r in range(_STATE):
                for b in range(count):
                    k = w[(DERIV + r) * B + b]
                    w[(ACC + r) * B + b] += weight * k
                    w[(STAGE + r) * B + b] = w[(STATE + r) * B + b] + advance * k
        for r in range(_STATE):
            for b in range(count):
                w[(STATE + r) * B + b] += h6 * w[(ACC + r) * B + b]
    if substeps > 0:
        for b in range(count):
            for i in range(_LEGS):
                x = w[(STATE + 2 * i) * B + b]
                z[first + b, i] = complex(x, w[(STATE + 2 * i + 1) * B + b])


@kernel()
def cpg_step(z, cpg, dt, substeps, phase):  # pragma: no cover - compiled
    """The CPG alone: ``substeps`` RK4 steps of dt / substeps for z (N, 4), in place; the new
    phases (eq. 5) into ``phase`` (N, 4)."""
    w = np.empty(BLOCK_ROWS * B)
    h = dt / substeps
    count = z.shape[0]
    for first in range(0, count, B):
        rk4_block(z, cpg, first, min(B, count - first), substeps, h, w)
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
