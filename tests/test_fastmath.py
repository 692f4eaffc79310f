"""gaitlab.core.fastmath: atan2 and acos within 2 ulp of libm (equal at the edges), tanh within
4e-16, the compiled code and the plain-Python fallback give the same bits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaitlab.core import fastmath, jit


@jit.kernel()
def _atan2_all(y, x, out):  # pragma: no cover - compiled
    for i in range(x.shape[0]):
        out[i] = fastmath.atan2(y[i], x[i])


@jit.kernel()
def _acos_all(c, out):  # pragma: no cover - compiled
    for i in range(c.shape[0]):
        out[i] = fastmath.acos(c[i])


@jit.kernel()
def _tanh_all(v, out):  # pragma: no cover - compiled
    for i in range(v.shape[0]):
        out[i] = fastmath.tanh(v[i])


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.empty(len(x))
    _atan2_all(np.ascontiguousarray(y, float), np.ascontiguousarray(x, float), out)
    return out


def _acos(c: np.ndarray) -> np.ndarray:
    out = np.empty(len(c))
    _acos_all(np.ascontiguousarray(c, float), out)
    return out


def _tanh(v: np.ndarray) -> np.ndarray:
    out = np.empty(len(v))
    _tanh_all(np.ascontiguousarray(v, float), out)
    return out


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.spacing(np.abs(want))


@pytest.fixture(scope="module")
def points() -> tuple[np.ndarray, np.ndarray]:
    """A million (x, y): normal directions at magnitudes 1e-8 .. 1e8, x and y scaled apart
    (angles near the axes), and the octant borders |x| = |y| and |y| = 0.66 |x|."""
    rng = np.random.default_rng(7)
    n = 1_000_000
    x = rng.normal(size=n) * 10.0 ** rng.uniform(-8, 8, n)
    y = rng.normal(size=n) * 10.0 ** rng.uniform(-8, 8, n)
    border = rng.normal(size=(2, 2000))
    x = np.concatenate([x, border[0], border[0], border[1]])
    y = np.concatenate([y, border[0], -border[0], 0.66 * border[1] * (1 + 1e-15)])
    return y, x


def test_atan2_is_within_two_ulp_of_libm(points):
    y, x = points
    got = _atan2(y, x)
    want = np.arctan2(y, x)
    assert _ulps(got, want).max() <= 2.0
    assert np.all(np.abs(got) <= math.pi)
    assert np.all(np.signbit(got) == np.signbit(want))


@pytest.mark.parametrize(
    ("y", "x"),
    [
        (0.0, 0.0),
        (-0.0, 0.0),
        (0.0, -0.0),
        (-0.0, -0.0),
        (0.0, -1.0),
        (-0.0, -1.0),
        (1.0, 0.0),
        (-1.0, -0.0),
        (1.0, 1.0),
        (-1.0, -1.0),
        (math.inf, 1.0),
        (1.0, -math.inf),
        (-math.inf, -math.inf),
        (math.nan, 1.0),
        (1.0, math.nan),
        (5e-324, 1.0),
        (1e-300, -1.0),
        (1e308, 1e-308),
    ],
)
def test_atan2_edges_are_libms(y, x):
    got = _atan2(np.array([y]), np.array([x]))[0]
    want = math.atan2(y, x)
    if math.isnan(want):
        assert math.isnan(got)
    else:
        assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want)


def test_acos_is_within_two_ulp_of_libm_and_exact_at_the_ends():
    rng = np.random.default_rng(9)
    near_one = 1.0 - 10.0 ** rng.uniform(-16, 0, 200_000)
    c = np.concatenate([rng.uniform(-1.0, 1.0, 500_000), near_one, -near_one])
    assert _ulps(_acos(c), np.arccos(c)).max() <= 2.0
    ends = np.array([1.0, -1.0, 0.0, -0.0])
    np.testing.assert_array_equal(_acos(ends), [0.0, math.pi, math.pi / 2, math.pi / 2])
    assert np.isnan(_acos(np.array([1.0 + 1e-15, -1.5, math.inf, math.nan]))).all()


def test_tanh_is_within_4e_16_of_libm_and_odd():
    rng = np.random.default_rng(8)
    v = np.concatenate(
        [
            rng.uniform(-25.0, 25.0, 500_000),
            rng.normal(size=200_000) * 10.0 ** rng.uniform(-12, 0, 200_000),
            np.linspace(-fastmath.TANH_SATURATES - 1, fastmath.TANH_SATURATES + 1, 100_001),
        ]
    )
    got = _tanh(v)
    assert np.abs(got - np.tanh(v)).max() <= 4e-16
    np.testing.assert_array_equal(_tanh(-v), -got)
    assert np.all(np.abs(got) <= 1.0)


def test_tanh_saturates_to_exactly_one_and_passes_nan():
    v = np.array([fastmath.TANH_SATURATES, 19.2, 40.0, 1e300, math.inf, -30.0, math.nan, 0.0])
    got = _tanh(v)
    np.testing.assert_array_equal(got[:6], [1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
    assert math.isnan(got[6]) and got[7] == 0.0


def test_compiled_and_plain_python_give_the_same_bits(points):
    """The fallback runs the functions as plain Python: same operations, same rounding."""
    y, x = (a[::500] for a in points)
    compiled = _atan2(y, x)
    atan2 = getattr(fastmath.atan2, "py_func", fastmath.atan2)  # plain Python either way
    tanh = getattr(fastmath.tanh, "py_func", fastmath.tanh)
    plain = np.array([atan2(a, b) for a, b in zip(y, x, strict=True)])
    np.testing.assert_array_equal(compiled, plain)
    c = np.linspace(-1.0, 1.0, 4001)
    acos = getattr(fastmath.acos, "py_func", fastmath.acos)
    np.testing.assert_array_equal(_acos(c), [acos(a) for a in c])
    v = np.linspace(-21.0, 21.0, 4001)
    np.testing.assert_array_equal(_tanh(v), [tanh(a) for a in v])
