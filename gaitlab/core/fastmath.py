"""``atan2``, ``acos`` and ``tanh`` for the compiled kernels, without libm calls or jumps.

Why. glibc's functions are calls numba can neither inline nor vectorise, and the generator's
tick makes many: sixteen tanh per robot and RK4 substep in the CPG, an atan2 per leg for the
phase, two atan2 and an acos per leg in the IK. On a batch of robots with random phases the
CPG's old tanh (expm1 behind a saturation test) cost about 200 ns per robot and substep, most
of it in mispredicted jumps, against 27 ns for the rest of the substep. These have no jumps, no
calls and no table lookups, so that a loop of them over a block of robots
(:mod:`gaitlab.core.block`) vectorises: four robots per AVX2 instruction. Measured in the
kernels, only where it helps:

* :func:`tanh` for the CPG's stance/swing switch: with it the CPG's derivative vectorises
  (90 ns per robot one at a time, 27 ns vectorised; the CPG step of a 4096-robot batch is
  about 40 % faster than with the earlier tanh, which read 2^(-j/8) from a table and kept the
  loop scalar);
* :func:`atan2` for the phases, and :func:`atan2` and :func:`acos` for the closed-form IK: its
  loop over a block's robots vectorises with them (120 against 270-280 ns per robot for the
  four legs with glibc's, one robot at a time, same-window A/B).

atan2 is Cephes' method (S. L. Moshier, public domain): the argument is reduced to
``t = min(|x|, |y|) / max(|x|, |y|)`` in [0, 1]; above 0.66, ``atan(t) = pi/4 + atan((t - 1) /
(t + 1))`` with the quotient formed from |x| and |y| directly (one division either way); atan of
the reduced argument is ``u + u^3 P(u^2) / Q(u^2)`` with Cephes' degree 4/5 coefficients; octant
and quadrant follow from the signs, as selects. pi/2, pi/4 and pi are added as two parts (the
double nearest and the rest), which keeps the error near the axes at an ulp.

Accuracy (``tests/test_fastmath.py``): atan2 and acos are within 2 ulp of libm over a million
random arguments (acos over [-1, 1], near the ends too), and atan2 equals libm at the edges
(signed zeros, axes, infinities, NaN: see the function). tanh is within 4e-16 of ``math.tanh``
(absolute: see its docstring). numba compiles without fast-math (no contraction into fused
multiply-adds), so the compiled code and the plain-Python fallback give the same bits.
"""

from __future__ import annotations

import math

from gaitlab.core.jit import kernel

__all__ = ["TANH_SATURATES", "acos", "atan2", "tanh"]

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
_INF = math.inf


@kernel(inline=True)
def atan2(y, x):  # pragma: no cover - compiled (tested through the fallback and compiled)
    """The angle of (x, y) in [-pi, pi], as ``math.atan2(y, x)`` to 2 ulp (equal at the edges).

    No jumps and no calls, so that a loop of them vectorises. The edges come out of the same
    arithmetic: both zero divides 0 by 1 (the angle 0 or pi, from the sign bit of x); both
    infinite is taken as (1, 1) (the diagonal); a NaN argument returns x + y (NaN).
    """
    ax = abs(x)
    ay = abs(y)
    both_inf = (ax == _INF) & (ay == _INF)
    ax = 1.0 if both_inf else ax
    ay = 1.0 if both_inf else ay
    steep = ay > ax
    big = max(ax, ay)
    small = min(ax, ay)
    reduce = small > _REDUCE_ABOVE * big
    # u = t or (t - 1) / (t + 1) with t = small / big: one division either way.
    num = small - big if reduce else small
    den = small + big if reduce else big
    u = num / (den if den > 0.0 else 1.0)
    u2 = u * u
    p = (((_P0 * u2 + _P1) * u2 + _P2) * u2 + _P3) * u2 + _P4
    q = ((((u2 + _Q0) * u2 + _Q1) * u2 + _Q2) * u2 + _Q3) * u2 + _Q4
    tail = u * u2 * p / q  # atan(u) = u + tail, |tail| < u^3 / 3
    # atan(t) = hi + lo: hi is 0 or pi/4 (the double nearest), lo the rest, below 0.2.
    hi = _PI_4 if reduce else 0.0
    lo = ((_PI_4_LOW if reduce else 0.0) + tail) + u
    # From the y axis (steep): pi/2 - atan(t); in the left half plane (x's sign bit, so that
    # atan2(0, -0) is pi): pi - that.
    hi = _PI_2 - hi if steep else hi
    lo = _PI_2_LOW - lo if steep else lo
    left = math.copysign(1.0, x) < 0.0
    hi = _PI - hi if left else hi
    lo = _PI_LOW - lo if left else lo
    angle = math.copysign(hi + lo, y)
    return angle if (x == x) & (y == y) else x + y


@kernel(inline=True)
def acos(c):  # pragma: no cover - compiled (tested through the fallback and compiled)
    """``math.acos(c)`` to 2 ulp for c in [-1, 1], as the angle of (c, sqrt((1 - c)(1 + c)));
    NaN outside [-1, 1]. Vectorises, as :func:`atan2` (the ``abs`` inside the square root
    changes nothing where it is defined, and lets LLVM use the instruction instead of a call
    to libm's sqrt, which sets errno for a negative argument)."""
    s2 = (1.0 - c) * (1.0 + c)
    return atan2(math.sqrt(abs(s2)) if s2 >= 0.0 else math.nan, c)


TANH_SATURATES = 19.1
"""tanh(v) rounds to 1.0 for v >= 19.06: :func:`tanh` clamps its argument here."""

_LN2_HI = 6.93145751953125e-01  # ln(2) in two parts; j * _LN2_HI is exact for j < 2^11
_LN2_LO = 1.42860682030941723212e-06
_INV_LN2 = 1.0 / math.log(2.0)
_C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11, _C12, _C13 = (
    1.0 / math.factorial(k) for k in range(2, 14)
)  # 1 / k!: exact factorials (below 2^53), each quotient correctly rounded
_POWERS_OF_TWO = ((32.0, 2.0**-32), (16.0, 2.0**-16), (8.0, 2.0**-8), (4.0, 2.0**-4), (2.0, 0.25))
"""(bit, 2^-bit) for 2^-j, largest first (the last bit, 1, is the final select)."""


@kernel(inline=True)
def tanh(v):  # pragma: no cover - compiled (tested through the fallback and compiled)
    """tanh(v) to an absolute error of 4e-16, without a jump, a call or a table (vectorises).

    For the CPG's switch between stance and swing speed (eq. 3): tanh(a y / 2) is added to a
    rate of order one there, so the absolute error is the one that matters; relative to a tiny
    tanh(v) (|v| < 1e-3) the error is larger than libm's. ``(1 - w) / (1 + w)`` with
    ``w = exp(-2 |v|)``, |v| clamped at :data:`TANH_SATURATES` (where it rounds to 1 exactly);
    exp(-t) = 2^-j exp(r) with r = j ln 2 - t, |r| <= ln(2) / 2: exp(r) is its Taylor
    polynomial of degree 13 (remainder below 5e-18), evaluated in parts (Estrin) to shorten
    the chain of dependent operations, and 2^-j (j <= 56) a product of exact powers of two
    picked by the bits of j. NaN gives NaN.
    """
    t = 2.0 * min(abs(v), TANH_SATURATES)
    t = t if t == t else 0.0  # NaN: finite arithmetic below, and NaN returned
    j = math.floor(t * _INV_LN2 + 0.5)
    r = (j * _LN2_HI - t) + j * _LN2_LO
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    e = ((1.0 + r) + r2 * (_C2 + r * _C3)) + r4 * ((_C4 + r * _C5) + r2 * (_C6 + r * _C7))
    e += r8 * (((_C8 + r * _C9) + r2 * (_C10 + r * _C11)) + r4 * (_C12 + r * _C13))
    scale = 1.0  # 2^-j, bit by bit (a loop over a constant tuple: unrolled, vectorises)
    for bit, factor in _POWERS_OF_TWO:
        has = j >= bit
        scale = scale * factor if has else scale
        j = j - bit if has else j
    w = (scale * 0.5 if j >= 1.0 else scale) * e
    return math.copysign((1.0 - w) / (1.0 + w), v) if v == v else v
