"""Compiled kernels: the CPG step, the mapping function and the closed-form leg IK, fused.

One code path for one robot and for thousands: every kernel loops over N robots (N = 1 is just
N = 1), and the loop over robots is parallel for large batches. The mathematics is that of
:mod:`gaitlab.core.cpg` (eqs. 1-5, RK4 with adaptive substeps), :mod:`gaitlab.core.trajectory`
(eqs. 6-16) and :class:`gaitlab.core.kinematics.ClosedFormLegIK` (derivation there); those
modules validate parameters and pack them into the flat per-robot tables read here:

* the CPG table, (N, :data:`CPG_COLUMNS`), built by ``CPGCoefficients.from_params``;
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

Accuracy: the formulas follow the numpy derivations (tanh written with expm1, and two angle
differences of the IK taken as one atan2 each: changes that alter results by rounding only).
Each robot is computed independently of the others, so a batch gives exactly the results of its
robots run one by one, given the same RK4 substep count (chosen for the whole batch, as
:meth:`HopfNetwork.step` always did).
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core.ik_kernels import REACH_TOLERANCE, ik_robot
from gaitlab.core.jit import ensure_entry, kernel, prange, register_entry

__all__ = [
    "CPG_COLUMNS",
    "MAP_COLUMNS",
    "PARALLEL_MIN_ROBOTS",
    "cpg_step",
    "cpg_substeps",
    "generator_tick",
    "map_feet",
    "tick",
]

MAX_SWITCH_JUMP_PER_SUBSTEP = 0.045
"""Largest jump of the rotation at the stance/swing switch per substep, |β-1| ω_sw h [rad]."""

MAX_TURN_PER_SUBSTEP = 0.3
"""Largest oscillator rotation in one RK4 substep [rad]."""

MAX_RADIAL_RATE_PER_SUBSTEP = 1.0
"""Largest |λ h| of the radial mode in one RK4 substep (RK4 is stable up to 2.78)."""

PARALLEL_MIN_ROBOTS = 256
"""Batches of at least this many robots run on all cores (below, threads cost more than they
save: a robot's tick is about 1 us)."""

_LEGS = 4
_TANH_SATURATES = 19.1  # tanh(x) rounds to 1.0 for x >= 19.06
_PI = math.pi
_TWO_PI = 2.0 * math.pi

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

# -- the mapping table: one row per robot ---------------------------------------------------
MAP_STRIDE = 0  # 12 columns: stride vector S_i (leg-major, xyz) [m]
MAP_P_IDLE = 12  # 12 columns: neutral foot P_idle (leg-major, xyz) [m]
MAP_HEIGHT = 24  # S_H [m]
MAP_COLUMNS = 25

# -- the feedback correction: one row per robot (gaitlab.core.feedback.FootCorrection) -------
CORR_LEVEL = 0  # 3 columns: the z row of Ry(c_pitch) Rx(c_roll)
CORR_DELTA = 3  # 12 columns: stride vector change (leg-major, xyz) [m]
CORR_COLUMNS = 15

# -- the output block of a tick: one (4, 8) block per robot ---------------------------------
OUT_PHASE = 0
OUT_FEET = 1  # 3 columns [m]
OUT_Q = 4  # 3 columns [rad]
OUT_RESIDUAL = 7  # [m]
OUT_COLUMNS = 8


@kernel(inline=True)
def _derivative(x, y, cpg, n, dx, dy):  # pragma: no cover - compiled
    """dz/dt of eqs. 1-4 for robot n's four oscillators (x, y) into (dx, dy)."""
    # Coupling η u (u^H z): u_conj · z, a complex sum over the four legs.
    c_re = 0.0
    c_im = 0.0
    for j in range(_LEGS):
        ur = cpg[n, CPG_U_CONJ_RE + j]
        ui = cpg[n, CPG_U_CONJ_IM + j]
        c_re += ur * x[j] - ui * y[j]
        c_im += ur * y[j] + ui * x[j]
    lin_re = cpg[n, CPG_LIN_RE]
    lin_im = cpg[n, CPG_LIN_IM]
    alpha = cpg[n, CPG_ALPHA]
    half_span = cpg[n, CPG_HALF_SPAN]
    half_a = cpg[n, CPG_HALF_A]
    for i in range(_LEGS):
        xi = x[i]
        yi = y[i]
        rate_re = lin_re - alpha * (xi * xi + yi * yi)
        # tanh(a y / 2) from expm1: a third of the cost of libm's tanh, as accurate. Beyond
        # |a y / 2| = 19.1 tanh is 1 to double precision: with a = 100 that is most of the
        # cycle, and the exponential is skipped there.
        arg = abs(half_a * yi)
        tanh = 1.0
        if arg < _TANH_SATURATES:
            e = math.expm1(-2.0 * arg)
            tanh = -e / (e + 2.0)
        rate_im = lin_im + half_span * (tanh if yi >= 0.0 else -tanh)
        er = cpg[n, CPG_ETA_U_RE + i]
        ei = cpg[n, CPG_ETA_U_IM + i]
        dx[i] = rate_re * xi - rate_im * yi + (er * c_re - ei * c_im)
        dy[i] = rate_re * yi + rate_im * xi + (er * c_im + ei * c_re)


@kernel(inline=True)
def _rk4_robot(z, cpg, n, substeps, h, work):  # pragma: no cover - compiled
    """``substeps`` RK4 steps of length h for robot n; z (N, 4) complex, in place.

    ``work`` is a (10, 4) scratch block: x, y, stage state, stage derivative, accumulator.
    """
    x = work[0]
    y = work[1]
    xs = work[2]
    ys = work[3]
    kx = work[4]
    ky = work[5]
    ax = work[6]
    ay = work[7]
    h2 = h / 2.0
    h6 = h / 6.0
    for i in range(_LEGS):
        x[i] = z[n, i].real
        y[i] = z[n, i].imag
    for _ in range(substeps):
        for i in range(_LEGS):
            xs[i] = x[i]
            ys[i] = y[i]
            ax[i] = 0.0
            ay[i] = 0.0
        # Stages k1..k4 at x, x + h/2 k1, x + h/2 k2, x + h k3; weights 1, 2, 2, 1.
        for stage in range(4):
            _derivative(xs, ys, cpg, n, kx, ky)
            weight = 2.0 if stage == 1 or stage == 2 else 1.0
            advance = h if stage == 2 else h2
            for i in range(_LEGS):
                ax[i] += weight * kx[i]
                ay[i] += weight * ky[i]
                xs[i] = x[i] + advance * kx[i]
                ys[i] = y[i] + advance * ky[i]
        for i in range(_LEGS):
            x[i] += h6 * ax[i]
            y[i] += h6 * ay[i]
    for i in range(_LEGS):
        z[n, i] = complex(x[i], y[i])


@kernel()
def cpg_substeps(z, cpg, dt):  # pragma: no cover - compiled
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


@kernel(inline=True)
def _foot(phase, n, leg, mapping, amplitude, corr, levels, turns, out, m):  # pragma: no cover
    """Foot target of robot n's leg at ``phase`` (eqs. 6-16 and the feedback correction)
    into out[m, leg, OUT_FEET:OUT_FEET + 3]."""
    swing = phase >= 0.0
    abs_phase = abs(phase)
    x0 = abs_phase / _PI - 0.5
    z0 = 0.0
    if swing:
        x0 -= math.sin(2.0 * phase) / _TWO_PI
        u = 1.0 - abs(1.0 - abs_phase * (2.0 / _PI))
        z0 = u - math.sin(_TWO_PI * u) / _TWO_PI
    x0 *= amplitude
    z0 *= amplitude
    k = 3 * leg
    fx = x0 * mapping[n, MAP_STRIDE + k] + mapping[n, MAP_P_IDLE + k]
    fy = x0 * mapping[n, MAP_STRIDE + k + 1] + mapping[n, MAP_P_IDLE + k + 1]
    fz = x0 * mapping[n, MAP_STRIDE + k + 2] + mapping[n, MAP_P_IDLE + k + 2]
    fz += mapping[n, MAP_HEIGHT] * z0
    if turns:
        fx += x0 * corr[n, CORR_DELTA + k]
        fy += x0 * corr[n, CORR_DELTA + k + 1]
        fz += x0 * corr[n, CORR_DELTA + k + 2]
    if levels:
        fz = fx * corr[n, CORR_LEVEL] + fy * corr[n, CORR_LEVEL + 1] + fz * corr[n, CORR_LEVEL + 2]
    out[m, leg, OUT_FEET] = fx
    out[m, leg, OUT_FEET + 1] = fy
    out[m, leg, OUT_FEET + 2] = fz


def _tick(
    z, cpg, mapping, amplitude, corr, levels, turns, geo, signs, dt, substeps, solve_ik, out, flags
):  # pragma: no cover - compiled
    """One generator tick for N robots: CPG (RK4, ``substeps`` of dt / substeps), phases,
    mapping and, if ``solve_ik``, the closed-form IK.

    Args:
        z: (N, 4) complex oscillator state, advanced in place.
        cpg: (N, CPG_COLUMNS) CPG table. mapping: (N, MAP_COLUMNS) mapping table.
        amplitude: (N,) stride amplitude in [0, 1].
        corr: (N, CORR_COLUMNS) feedback correction, used where ``levels`` / ``turns``.
        geo: (4, IK_COLUMNS) IK geometry; signs: (2, 4) knee and hip signs of the knee branch.
        dt: step [s]; substeps >= 1; 0 steps nothing (the targets at the current state).
        out: (N, 4, OUT_COLUMNS) phase, feet, q, residual. flags: (N, 4, 2) bool within the
            limits, reachable (residual < REACH_TOLERANCE).
    """
    count = z.shape[0]
    h = dt / max(substeps, 1)
    chunk = 64
    for block in prange((count + chunk - 1) // chunk):
        work = np.empty((10, _LEGS))
        scratch = np.empty((1, _LEGS, 3))
        q = np.empty((1, _LEGS, 3))
        within = np.empty((1, _LEGS), dtype=np.bool_)
        residual = np.empty((1, _LEGS))
        for n in range(block * chunk, min(count, (block + 1) * chunk)):
            if substeps > 0:
                _rk4_robot(z, cpg, n, substeps, h, work)
            amp = amplitude[n]
            for leg in range(_LEGS):
                zi = z[n, leg]
                phase = math.atan2(zi.imag, zi.real)
                out[n, leg, OUT_PHASE] = phase
                _foot(phase, n, leg, mapping, amp, corr, levels, turns, out, n)
            if solve_ik:
                ik_robot(out, OUT_FEET, n, geo, signs, q, within, residual, 0, scratch)
                for leg in range(_LEGS):
                    for k in range(3):
                        out[n, leg, OUT_Q + k] = q[0, leg, k]
                    out[n, leg, OUT_RESIDUAL] = residual[0, leg]
                    flags[n, leg, 0] = within[0, leg]
                    flags[n, leg, 1] = residual[0, leg] < REACH_TOLERANCE


@kernel()
def cpg_step(z, cpg, dt, substeps, phase):  # pragma: no cover - compiled
    """The CPG alone: ``substeps`` RK4 steps of dt / substeps for z (N, 4), in place; the new
    phases (eq. 5) into ``phase`` (N, 4)."""
    work = np.empty((10, _LEGS))
    h = dt / substeps
    for n in range(z.shape[0]):
        _rk4_robot(z, cpg, n, substeps, h, work)
        for leg in range(_LEGS):
            phase[n, leg] = math.atan2(z[n, leg].imag, z[n, leg].real)


@kernel()
def map_feet(phase, mapping, amplitude, feet):  # pragma: no cover - compiled
    """The mapping function alone: feet (B, 4, 3) [m] for phases (B, 4) [rad] and amplitudes
    (B,); ``mapping`` has B rows, or one row used for every phase row."""
    corr = np.zeros((1, CORR_COLUMNS))
    out = np.empty((1, _LEGS, OUT_COLUMNS))
    one_row = mapping.shape[0] == 1
    for b in range(phase.shape[0]):
        row = 0 if one_row else b
        for leg in range(_LEGS):
            _foot(phase[b, leg], row, leg, mapping, amplitude[b], corr, False, False, out, 0)
            for k in range(3):
                feet[b, leg, k] = out[0, leg, OUT_FEET + k]


generator_tick = kernel()(_tick)
"""The tick kernel for small batches (one thread)."""
generator_tick_parallel = kernel(parallel=True, name="_tick_parallel")(_tick)
"""The same kernel, compiled with the loop over robots on all cores."""

"""The closed-form IK kernel."""


def _tick_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    c2, f1 = t.Array(t.complex128, 2, "C"), t.Array(t.float64, 1, "C", readonly=True)
    f2 = t.Array(t.float64, 2, "C", readonly=True)
    return t.void(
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
        t.Array(t.boolean, 3, "C"),
    )


def _substeps_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    return t.int64(
        t.Array(t.complex128, 2, "C", readonly=True),
        t.Array(t.float64, 2, "C", readonly=True),
        t.float64,
    )


# Read-only input types accept writable arrays too (numba converts mutable to read-only).

register_entry(cpg_substeps, _substeps_signature)


def _cpg_step_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    return t.void(
        t.Array(t.complex128, 2, "C"),
        t.Array(t.float64, 2, "C", readonly=True),
        t.float64,
        t.int64,
        t.Array(t.float64, 2, "C"),
    )


def _map_feet_signature(nb):  # type: ignore[no-untyped-def]
    t = nb.types
    f2 = t.Array(t.float64, 2, "C", readonly=True)
    return t.void(f2, f2, t.Array(t.float64, 1, "C", readonly=True), t.Array(t.float64, 3, "C"))


register_entry(cpg_step, _cpg_step_signature)
register_entry(map_feet, _map_feet_signature)
register_entry(generator_tick, _tick_signature)
register_entry(generator_tick_parallel, _tick_signature, on_demand=True)


_parallel_ready = False


def _prepare_parallel() -> None:
    global _parallel_ready
    ensure_entry(generator_tick_parallel)
    _parallel_ready = True


def tick(
    z: np.ndarray,
    cpg: np.ndarray,
    mapping: np.ndarray,
    amplitude: np.ndarray,
    corr: np.ndarray,
    levels: bool,
    turns: bool,
    geo: np.ndarray,
    signs: np.ndarray,
    dt: float,
    substeps: int,
    solve_ik: bool,
    out: np.ndarray,
    flags: np.ndarray,
) -> None:
    """:func:`generator_tick` on one core for small batches, on all cores for large ones."""
    if len(z) >= PARALLEL_MIN_ROBOTS:
        if not _parallel_ready:
            _prepare_parallel()
        run = generator_tick_parallel
    else:
        run = generator_tick
    run(
        z,
        cpg,
        mapping,
        amplitude,
        corr,
        levels,
        turns,
        geo,
        signs,
        dt,
        substeps,
        solve_ik,
        out,
        flags,
    )
