"""``atan2`` and ``tanh`` for the compiled kernels, without libm calls or data-dependent jumps.

Why. glibc's functions are calls numba can neither inline nor vectorise, and the generator's
tick makes many: sixteen tanh per robot and RK4 substep in the CPG, an atan2 per leg for the
phase. On a batch of robots with random phases the CPG's old tanh (expm1 behind a saturation
test) cost about 200 ns per robot and substep, most of it in mispredicted jumps, against 27 ns
for the rest of the substep. Measured in the kernel (``gaitlab bench``), only where it helps:

* :func:`tanh` for the CPG's stance/swing switch (the CPG substep went from 285 to about 130 ns
  per robot, with the block layout of :mod:`gaitlab.core.cpg_kernels`);
* :func:`atan2` for the phases (about 8 ns less per call than glibc's, 20 against 28 ns on
  random angles). The IK keeps glibc's atan2 and acos: on its well-conditioned arguments they
  were as fast as these (measured, no gain), and acos written as atan2 was slower.

atan2 is Cephes' method (S. L. Moshier, public domain): the argument is reduced to
``t = min(|x|, |y|) / max(|x|, |y|)`` in [0, 1]; above 0.66, ``atan(t) = pi/4 + atan((t - 1) /
(t + 1))`` with the quotient formed from |x| and |y| directly (one division either way); atan of
the reduced argument is ``u + u^3 P(u^2) / Q(u^2)`` with Cephes' degree 4/5 coefficients; octant
and quadrant follow from the signs, as selects. pi/2, pi/4 and pi are added as two parts (the
double nearest and the rest), which keeps the error near the axes at an ulp.

Accuracy (``tests/test_fastmath.py``): atan2 is within 2 ulp of ``math.atan2`` over a million
random arguments of every scale and quadrant, and equals it at the edges (signed zeros, axes,
infinities, NaN, which go to libm). tanh is within 4e-16 of ``math.tanh`` (absolute: see its
docstring). numba compiles without fast-math (no contraction into fused multiply-adds), so the
compiled code and the plain-Python fallback give the same bits.
"""

from __future__ import annotations

import math

import numpy as np

from gaitlab.core.jit import kernel

__all__ = ["TANH_SATURATES", "atan2", "tanh"]

_P0 = -8.750608600031904122785e-01
_P1 = -1.615753718733365076637e01
_P2 = -7.500855792314704667340e01
_P3 = -1.228866684490136173410e02
_P4 = -6.485021904942025371773e01
_Q0 = 2.485846490142306297962e01
_Q1 = 1.650270098316988542046e02
_Q2 = 4.328810604912902668951e02
_Q3 = 4.853903996359136964868e02
_Q4 = 1.945506571482613964425e02

_PI = 3.141592653589793  # the double nearest pi
_PI_LOW = 1.2246467991473532e-16  # pi - _PI
_PI_2 = 1.5707963267948966
_PI_2_LOW = 6.123233995736766e-17
_PI_4 = 0.7853981633974483
_PI_4_LOW = 3.061616997868383e-17
_REDUCE_ABOVE = 0.66
_LARGEST = 1.7976931348623157e308


@kernel(inline=True)
def atan2(y, x):  # pragma: no cover - compiled (tested through the fallback and compiled)
    """The angle of (x, y) in [-pi, pi], as ``math.atan2(y, x)`` to 2 ulp."""
    ax = abs(x)
    ay = abs(y)
    # Zeros (the signed-zero rules), infinities and NaN (comparisons false): libm's answer.
    if not (ax <= _LARGEST and ay <= _LARGEST) or (ax == 0.0 and ay == 0.0):
        return math.atan2(y, x)
    # Written as selects (no data-dependent jumps): the octant of random angles would
    # mispredict about two branches per call.
    steep = ay > ax
    big = max(ax, ay)
    small = min(ax, ay)
    reduce = small > _REDUCE_ABOVE * big
    # u = t or (t - 1) / (t + 1) with t = small / big: one division either way.
    u = (small - big if reduce else small) / (small + big if reduce else big)
    u2 = u * u
    p = (((_P0 * u2 + _P1) * u2 + _P2) * u2 + _P3) * u2 + _P4
    q = ((((u2 + _Q0) * u2 + _Q1) * u2 + _Q2) * u2 + _Q3) * u2 + _Q4
    tail = u * u2 * p / q  # atan(u) = u + tail, |tail| < u^3 / 3
    # atan(t) = hi + lo: hi is 0 or pi/4 (the double nearest), lo the rest, below 0.2.
    hi = _PI_4 if reduce else 0.0
    lo = ((_PI_4_LOW if reduce else 0.0) + tail) + u
    # From the y axis (steep): pi/2 - atan(t); in the left half plane: pi - that.
    hi = _PI_2 - hi if steep else hi
    lo = _PI_2_LOW - lo if steep else lo
    left = x < 0.0
    hi = _PI - hi if left else hi
    lo = _PI_LOW - lo if left else lo
    return math.copysign(hi + lo, y)


TANH_SATURATES = 19.1
"""tanh(v) rounds to 1.0 for v >= 19.06: :func:`tanh` clamps its argument here."""

_STEPS = 8  # exp(-t) = 2^(-j / 8) exp(-r), |r| <= ln(2) / 16
_LN2_HI = 6.93145751953125e-01 / _STEPS  # ln(2) / 8 in two parts; j * _LN2_HI is exact
_LN2_LO = 1.42860682030941723212e-06 / _STEPS
_INV_LN2 = _STEPS / math.log(2.0)
_POW2_NEG = np.array(
    [2.0 ** (-j / _STEPS) for j in range(round(2.0 * TANH_SATURATES * _INV_LN2) + 2)]
)
"""2^(-j / 8) for the exponents of exp(-t), t in [0, 2 TANH_SATURATES]."""
_C2 = 1.0 / 2.0
_C3 = 1.0 / 6.0
_C4 = 1.0 / 24.0
_C5 = 1.0 / 120.0
_C6 = 1.0 / 720.0
_C7 = 1.0 / 5040.0
_C8 = 1.0 / 40320.0


@kernel(inline=True)
def tanh(v):  # pragma: no cover - compiled (tested through the fallback and compiled)
    """tanh(v) to an absolute error of 4e-16, without a branch or a libm call.

    For the CPG's switch between stance and swing speed (eq. 3): tanh(a y / 2) is added to a
    rate of order one there, so the absolute error is the one that matters; relative to a tiny
    tanh(v) (|v| < 1e-3) the error is larger than libm's. ``(1 - w) / (1 + w)`` with
    ``w = exp(-2 |v|)``, |v| clamped at :data:`TANH_SATURATES` (where it rounds to 1 exactly);
    exp(-t) = 2^(-j/8) exp(-r) with |r| <= ln(2) / 16, the power from a table and exp(-r) its
    Taylor polynomial of degree 8 (remainder below 2e-18), evaluated in two halves (Estrin)
    to shorten the chain of dependent operations. NaN gives NaN.
    """
    t = 2.0 * min(abs(v), TANH_SATURATES)
    t = t if t == t else 0.0  # NaN: a valid table index below, and NaN returned
    j = math.floor(t * _INV_LN2 + 0.5)
    r = (j * _LN2_HI - t) + j * _LN2_LO  # -t + j ln(2) / 8, |r| <= 0.0434
    r2 = r * r
    r4 = r2 * r2
    low = (1.0 + r) + r2 * (_C2 + r * _C3)
    high = (_C4 + r * _C5) + r2 * (_C6 + r * _C7) + r4 * _C8
    w = _POW2_NEG[int(j)] * (low + r4 * high)
    return math.copysign((1.0 - w) / (1.0 + w), v) if v == v else v
