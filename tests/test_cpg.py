"""The CPG network (eqs. 1-5): phase locking, duty factor, integrator accuracy, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaitlab.core.analysis import measure_gait, relative_liftoff_phases
from gaitlab.core.cpg import CPGCoefficients, HopfNetwork
from gaitlab.core.gaits import GAIT_PATTERNS, gait_offsets
from gaitlab.core.params import SPEC_BY_NAME
from gaitlab.errors import ParameterError

DT = 1.0 / 300.0
TABLE2 = {"walk": 4 * math.pi, "trot": 4 * math.pi, "pace": 4 * math.pi, "gallop": 6 * math.pi}


def coefficients(
    gait="trot", *, omega_sw=4 * math.pi, beta=2.0, alpha=100.0, mu=1.0, a=100.0, eta=1.0
):
    return CPGCoefficients.from_params(
        omega_sw=omega_sw, beta=beta, alpha=alpha, mu=mu, a=a, eta=eta, offsets=gait_offsets(gait)
    )


def run(net, coeffs, seconds, dt=DT):
    phases = [net.phase[0]]
    for _ in range(int(round(seconds / dt))):
        phases.append(net.step(dt, coeffs)[0])
    return np.arange(len(phases)) * dt, np.array(phases)


def expected_relative(gait):
    phi = np.array(GAIT_PATTERNS[gait])
    return (phi - phi[1]) % (2 * math.pi)  # relative to LF, whose offset is 0 in every gait


def angle_error(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


@pytest.mark.parametrize("gait", list(GAIT_PATTERNS))
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_start_locks_to_table1_within_3s(gait, seed):
    net = HopfNetwork.random(np.random.default_rng(seed))
    t, phase = run(net, coefficients(gait, omega_sw=TABLE2[gait]), 3.0)
    times, rel = relative_liftoff_phases(t, phase)
    last = rel[-1]  # the last complete cycle before t = 3 s
    assert times[-1] > 2.4
    assert angle_error(last, expected_relative(gait)).max() < 0.05


def _printed_eq2_derivative(coeffs):
    """The coupling exactly as printed: y-row x_j sin(l) - y_j cos(l) (ERRATA: not a rotation)."""
    phi = np.angle(coeffs.eta_u[0])
    lam = phi[:, None] - phi[None, :]  # lambda_ji = phi_i - phi_j, indexed [i, j]

    def f(z):
        x, y = z.real, z.imag
        omega_half = coeffs.j_omega_half_span.imag
        omega = coeffs.linear.imag + omega_half * np.tanh(coeffs.half_a * y)
        radial = coeffs.linear.real - coeffs.alpha * (x * x + y * y)
        cx = (np.cos(lam) * x[:, None, :] - np.sin(lam) * y[:, None, :]).sum(-1)
        cy = (np.sin(lam) * x[:, None, :] - np.cos(lam) * y[:, None, :]).sum(-1)
        dx = radial * x - omega * y + cx
        dy = radial * y + omega * x + cy
        return dx + 1j * dy

    return f


def test_printed_eq2_does_not_lock_trot_but_corrected_form_does():
    """The regression guard for ERRATA eq. 1-2: only the rotation form reproduces Table 1."""
    coeffs = coefficients("trot")
    z0 = HopfNetwork.random(np.random.default_rng(5)).state
    printed = _printed_eq2_derivative(coeffs)
    z = z0.copy()
    phases = [np.angle(z[0])]
    for _ in range(900):
        k1 = printed(z)
        k2 = printed(z + DT / 2 * k1)
        k3 = printed(z + DT / 2 * k2)
        k4 = printed(z + DT * k3)
        z = z + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        phases.append(np.angle(z[0]))
    t = np.arange(len(phases)) * DT
    _, rel_printed = relative_liftoff_phases(t, np.array(phases))
    assert angle_error(rel_printed[-1], expected_relative("trot")).max() > 1.0

    t, phase = run(HopfNetwork(z0), coeffs, 3.0)
    _, rel = relative_liftoff_phases(t, phase)
    assert angle_error(rel[-1], expected_relative("trot")).max() < 0.05


def test_walk_to_trot_converges_in_under_1_5_s():
    net = HopfNetwork.on_pattern(gait_offsets("walk"))
    run(net, coefficients("walk"), 2.0)
    t, phase = run(net, coefficients("trot"), 3.0)
    times, rel = relative_liftoff_phases(t, phase)
    within = angle_error(rel, expected_relative("trot")).max(axis=1) < 0.05
    # The first cycle from which the pattern stays within 0.05 rad of trot.
    settled = next(k for k in range(len(within)) if within[k:].all())
    assert 0.3 < times[settled] < 1.5  # not instantaneous (it is a real transition), but fast


@pytest.mark.parametrize("beta", [1.0, 1.5, 2.0, 2.5, 3.0])
def test_duty_factor_is_beta_over_one_plus_beta(beta):
    net = HopfNetwork.on_pattern(gait_offsets("trot"))
    t, phase = run(net, coefficients("trot", beta=beta), 3.0)
    m = measure_gait(t, phase, cycles=3)
    assert m is not None
    np.testing.assert_allclose(m.duty_factor, beta / (1 + beta), atol=0.03)


def test_uncoupled_period_matches_closed_form():
    """With eta = 0 and a sharp switch the period is (pi/omega_sw)(1 + 1/beta)."""
    for omega_sw, beta in [(4 * math.pi, 2.0), (2 * math.pi, 3.0), (6 * math.pi, 1.0)]:
        coeffs = coefficients("trot", omega_sw=omega_sw, beta=beta, a=300.0, eta=0.0)
        t, phase = run(HopfNetwork.on_pattern(gait_offsets("trot")), coeffs, 4.0)
        m = measure_gait(t, phase, cycles=4)
        assert m.period == pytest.approx(math.pi / omega_sw * (1 + 1 / beta), rel=5e-3)


@pytest.mark.parametrize(
    "omega_sw,beta",
    [
        (4 * math.pi, 2.0),
        (6 * math.pi, 2.0),
        (0.5 * math.pi, 4.0),
        (8 * math.pi, 4.0),
        (8 * math.pi, 0.5),
    ],
)
def test_300hz_integration_matches_a_32x_finer_one(omega_sw, beta):
    """Accuracy of the fixed-step method at alpha = a = 100 against an independent fine run."""
    coeffs = coefficients("walk", omega_sw=omega_sw, beta=beta)
    z0 = HopfNetwork.random(np.random.default_rng(11)).state
    coarse, fine = HopfNetwork(z0), HopfNetwork(z0)
    worst = 0.0
    for _ in range(600):  # 2 s
        coarse.step(DT, coeffs)
        for _ in range(32):
            fine.step(DT / 32, coeffs)
        worst = max(worst, float(np.abs(np.angle(coarse.state / fine.state)).max()))
    assert worst < 1e-2  # measured 1e-5 .. 6e-3 rad: at most 0.1 % of a cycle
    np.testing.assert_allclose(coarse.radius, fine.radius, atol=1e-3)


def test_parameter_change_keeps_state_and_phase_is_continuous():
    net = HopfNetwork.on_pattern(gait_offsets("trot"))
    run(net, coefficients("trot"), 1.0)
    before = net.state
    fast = coefficients("gallop", omega_sw=6 * math.pi, beta=3.0)
    after_phase = net.step(DT, fast)
    # One step moves each phase by about (rate * dt), not by a reset.
    jump = angle_error(after_phase[0], np.angle(before[0]))
    assert jump.max() <= 3.0 * 6 * math.pi * DT + 1e-9


def test_batch_equals_individual_runs():
    params = [
        dict(omega_sw=4 * math.pi, beta=2.0, alpha=100.0, mu=1.0, a=100.0, eta=1.0),
        dict(omega_sw=6 * math.pi, beta=3.0, alpha=50.0, mu=2.0, a=20.0, eta=0.5),
        dict(omega_sw=2 * math.pi, beta=1.0, alpha=200.0, mu=0.5, a=100.0, eta=2.0),
    ]
    gaits = ["walk", "gallop", "pace"]
    z0 = HopfNetwork.random(np.random.default_rng(3), num_robots=3).state
    batch = CPGCoefficients.from_params(
        **{k: np.array([p[k] for p in params]) for k in params[0]},
        offsets=np.array([gait_offsets(g) for g in gaits]),
        num_robots=3,
    )
    net = HopfNetwork(z0)
    singles = [HopfNetwork(z0[i : i + 1]) for i in range(3)]
    single_coeffs = [
        CPGCoefficients.from_params(**p, offsets=gait_offsets(g))
        for p, g in zip(params, gaits, strict=True)
    ]
    for _ in range(50):
        net.step(DT, batch)
        for s, c in zip(singles, single_coeffs, strict=True):
            # The batch uses the substep count of its fastest robot; match it for the comparison.
            n = net.last_substeps
            for _ in range(n):
                s.step(DT / n, c)
    for i, s in enumerate(singles):
        np.testing.assert_allclose(net.state[i], s.state[0], atol=1e-12)


def test_bad_inputs_raise_parameter_error():
    with pytest.raises(ParameterError, match="mu"):
        coefficients(mu=0.0)
    with pytest.raises(ParameterError, match="omega_sw"):
        coefficients(omega_sw=float("nan"))
    with pytest.raises(ParameterError, match="state"):
        HopfNetwork(np.zeros((1, 4)))
    with pytest.raises(ParameterError, match="dt"):
        HopfNetwork.on_pattern(gait_offsets("trot")).step(0.0, coefficients())


def _in_range(name):
    spec = SPEC_BY_NAME[name]
    return st.floats(spec.low, spec.high, allow_nan=False)


_PARAM_SETS = st.fixed_dictionaries(
    {n: _in_range(n) for n in ("omega_sw", "beta", "alpha", "mu", "a", "eta")}
    | {"gait": st.sampled_from(list(GAIT_PATTERNS))}
)


@settings(max_examples=30, deadline=None)
@given(sequence=st.lists(_PARAM_SETS, min_size=1, max_size=4), seed=st.integers(0, 2**16))
def test_any_parameter_sequence_in_range_stays_finite_and_bounded(sequence, seed):
    """The largest radius R obeys dR/dt <= R (alpha (mu - R^2) + 4 eta), so it can never grow
    beyond max(R(0), sqrt(mu + 4 eta / alpha)): an invariant of the exact flow."""
    net = HopfNetwork.random(np.random.default_rng(seed), scale=2.0)
    for values in sequence:
        gait = values.pop("gait")
        coeffs = CPGCoefficients.from_params(**values, offsets=gait_offsets(gait))
        bound = max(net.radius.max(), math.sqrt(values["mu"] + 4 * values["eta"] / values["alpha"]))
        for _ in range(60):
            phase = net.step(DT, coeffs)
            assert np.all(np.isfinite(phase))
            assert net.radius.max() <= bound * (1 + 1e-3)
