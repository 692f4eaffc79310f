"""The CPG network: four coupled Hopf oscillators per robot (paper eqs. 1-5, corrected).

For every robot n and leg i the state is the complex number z_i = x_i + j y_i. The dynamics are

    dz_i/dt = (α(μ - |z_i|²) + j ω_i) z_i + η Σ_j exp(j (φ_i - φ_j)) z_j          (eq. 1-2)
    ω_i     = ω_sw (β / (exp(-a y_i) + 1) + 1 / (exp(a y_i) + 1))                   (eq. 4)
    phase_i = atan2(y_i, x_i)                                                         (eq. 5)

Corrections to the printed paper (see ERRATA.md):

* eq. 1-2: the coupling applies the rotation R(φ_i - φ_j) to oscillator j's state. The printed
  y-row ``x_j sin - y_j cos`` is not a rotation; with it trot, pace and gallop lock about π away
  from Table 1. The sum runs over all j including j = i, as printed and as in the authors' code;
  once locked, that adds 4η to the radial growth, so the radius is sqrt(μ + 4η/α) (1.02 for the
  Table 2 values) rather than exactly sqrt(μ).
* eq. 4: each oscillator uses its own y_i: it turns at ω_sw in stance (y < 0, phase in [-π, 0))
  and at β ω_sw in swing (y > 0, phase in [0, π]); the duty factor is β / (1 + β).

The coupling matrix exp(j(φ_i - φ_j)) = u_i conj(u_j) with u = exp(j φ) has rank one, so the
coupling term is η u (u^H z): four multiplications instead of a 4x4 product.

Integration method: classical fourth-order Runge-Kutta with a fixed number of equal substeps per
call, chosen from the parameters and the state so that

(a) the jump of the rotation rate across the stance/swing switch, (β - 1) ω_sw h, is at most
    :data:`MAX_SWITCH_JUMP_PER_SUBSTEP` rad per substep,
(b) no oscillator turns more than :data:`MAX_TURN_PER_SUBSTEP` rad per substep, and
(c) the stiff radial mode (rate about 2 α max(μ, |z|²)) stays at |λ h| <=
    :data:`MAX_RADIAL_RATE_PER_SUBSTEP`.

Why: on the limit cycle the system is smooth and non-stiff except for eq. 4's switch, which with
a = 100 is sharper (about 4/a rad) than one 300 Hz step. RK4's phase error away from the switch
is about (ω h)^5 / 120 per step, negligible; its Simpson-like weighting averages the switch
error without bias, and bounding the rate jump per substep bounds it (measured against a 32x
finer RK4 over 2 s from random starts: at most 6e-3 rad, 0.1 % of a cycle, for ω_sw in
[π/2, 8π] and β in [0.5, 4]; see tests/test_cpg.py). Bound (c) keeps random or large initial
states stable and accurate.
At 300 Hz with the Table 2 values (ω_sw = 4π, β = 2, α = a = 100) this is one substep per tick;
gallop (6π) takes two. Nothing is precomputed beyond a few products, so every parameter may
change on every tick (as a reinforcement-learning policy would do) without resetting the
state or paying a rebuild.

Everything is batched: the state has shape (N, 4) for N independent robots, each with its own
parameters; one robot is N = 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gaitlab.core import cpg_kernels
from gaitlab.core.cpg_kernels import (
    MAX_RADIAL_RATE_PER_SUBSTEP,
    MAX_SWITCH_JUMP_PER_SUBSTEP,
    MAX_TURN_PER_SUBSTEP,
)
from gaitlab.core.jit import ensure_compiled
from gaitlab.core.legs import NUM_LEGS
from gaitlab.errors import ParameterError

__all__ = [
    "MAX_RADIAL_RATE_PER_SUBSTEP",
    "MAX_SWITCH_JUMP_PER_SUBSTEP",
    "MAX_TURN_PER_SUBSTEP",
    "CPGCoefficients",
    "HopfNetwork",
    "wrap_angle",
]


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-π, π)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def _column(value: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ParameterError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name}: values must be finite")
    return arr.reshape(n, 1)


@dataclass(frozen=True)
class CPGCoefficients:
    """Per-robot coefficients of the network, derived from the CPG parameters.

    All arrays have shape (N, 1) (per robot) or (N, 4) (per robot and leg), broadcastable
    against the state. Build with :meth:`from_params`; the instance is immutable so that a
    runner can swap it atomically between ticks.
    """

    num_robots: int
    """N, the batch size."""
    linear: np.ndarray
    """(N, 1) complex: α μ + j ω_sw (1 + β) / 2, the constant part of the linear rate [1/s]."""
    alpha: np.ndarray
    """(N, 1): α [1/s]."""
    j_omega_half_span: np.ndarray
    """(N, 1) complex: j ω_sw (β - 1) / 2 [rad/s], multiplied by tanh(a y / 2)."""
    half_a: np.ndarray
    """(N, 1): a / 2; σ(a y) = (1 + tanh(a y / 2)) / 2 is eq. 4's sigmoid, overflow-free."""
    eta_u: np.ndarray
    """(N, 4) complex: η exp(j φ_i)."""
    u_conj: np.ndarray
    """(N, 4) complex: exp(-j φ_i)."""
    max_turn_rate: float
    """Largest oscillator angular speed in the batch, max(β, 1) ω_sw [rad/s]."""
    max_switch_jump: float
    """Largest jump of the angular speed at the stance/swing switch, |β - 1| ω_sw [rad/s]."""
    max_alpha_mu: float
    """Largest α max(μ, 1) in the batch [1/s], for the radial stiffness bound."""
    max_alpha: float
    """Largest α in the batch [1/s]."""
    table: np.ndarray
    """(N, 24) the same coefficients packed for the compiled kernels (:mod:`gaitlab.core.kernels`,
    columns ``CPG_*``), read-only."""

    @classmethod
    def from_params(
        cls,
        *,
        omega_sw: object,
        beta: object,
        alpha: object,
        mu: object,
        a: object,
        eta: object,
        offsets: object,
        num_robots: int = 1,
    ) -> CPGCoefficients:
        """Coefficients for N robots. Scalars broadcast to every robot.

        Args:
            omega_sw: stance angular speed ω_sw [rad/s], scalar or (N,).
            beta: swing/stance speed ratio β, scalar or (N,).
            alpha: convergence rate α [1/s], scalar or (N,).
            mu: squared limit-cycle radius μ, scalar or (N,), > 0.
            a: switch sharpness a, scalar or (N,).
            eta: coupling gain η [1/s], scalar or (N,).
            offsets: phase offsets φ [rad], shape (4,) or (N, 4).
            num_robots: N.
        """
        n = int(num_robots)
        if n < 1:
            raise ParameterError(f"num_robots: must be at least 1, got {n}")
        w = _column(omega_sw, n, "omega_sw")
        b = _column(beta, n, "beta")
        al = _column(alpha, n, "alpha")
        m = _column(mu, n, "mu")
        sharp = _column(a, n, "a")
        e = _column(eta, n, "eta")
        if np.any(m <= 0):
            raise ParameterError("mu: must be positive")
        if np.any(b <= 0):
            raise ParameterError("beta: must be positive")
        phi = np.asarray(offsets, dtype=float)
        if phi.shape == (NUM_LEGS,):
            phi = np.broadcast_to(phi, (n, NUM_LEGS))
        if phi.shape != (n, NUM_LEGS):
            raise ParameterError(f"phase_offsets: expected shape (4,) or ({n}, 4), got {phi.shape}")
        if not np.all(np.isfinite(phi)):
            raise ParameterError("phase_offsets: values must be finite")
        u = np.exp(1j * phi)
        table = np.empty((n, cpg_kernels.CPG_COLUMNS))
        table[:, cpg_kernels.CPG_LIN_RE] = (al * m)[:, 0]
        table[:, cpg_kernels.CPG_LIN_IM] = (w * (1.0 + b) / 2.0)[:, 0]
        table[:, cpg_kernels.CPG_ALPHA] = al[:, 0]
        table[:, cpg_kernels.CPG_HALF_SPAN] = (w * (b - 1.0) / 2.0)[:, 0]
        table[:, cpg_kernels.CPG_HALF_A] = sharp[:, 0] / 2.0
        table[:, cpg_kernels.CPG_TURN_RATE] = (w * np.maximum(b, 1.0))[:, 0]
        table[:, cpg_kernels.CPG_SWITCH_JUMP] = (w * np.abs(b - 1.0))[:, 0]
        table[:, cpg_kernels.CPG_ALPHA_MU] = (al * np.maximum(m, 1.0))[:, 0]
        eta_u = e * u
        table[:, cpg_kernels.CPG_ETA_U_RE : cpg_kernels.CPG_ETA_U_RE + NUM_LEGS] = eta_u.real
        table[:, cpg_kernels.CPG_ETA_U_IM : cpg_kernels.CPG_ETA_U_IM + NUM_LEGS] = eta_u.imag
        table[:, cpg_kernels.CPG_U_CONJ_RE : cpg_kernels.CPG_U_CONJ_RE + NUM_LEGS] = u.real
        table[:, cpg_kernels.CPG_U_CONJ_IM : cpg_kernels.CPG_U_CONJ_IM + NUM_LEGS] = -u.imag
        table.setflags(write=False)
        coeffs = cls(
            num_robots=n,
            linear=al * m + 1j * w * (1.0 + b) / 2.0,
            alpha=al,
            j_omega_half_span=1j * w * (b - 1.0) / 2.0,
            half_a=sharp / 2.0,
            eta_u=eta_u,
            u_conj=np.conj(u),
            max_turn_rate=float(np.max(w * np.maximum(b, 1.0))),
            max_switch_jump=float(np.max(w * np.abs(b - 1.0))),
            max_alpha_mu=float(np.max(al * np.maximum(m, 1.0))),
            max_alpha=float(np.max(al)),
            table=table,
        )
        for arr in (coeffs.linear, coeffs.alpha, coeffs.j_omega_half_span, coeffs.half_a):
            arr.setflags(write=False)
        coeffs.eta_u.setflags(write=False)
        coeffs.u_conj.setflags(write=False)
        return coeffs


class HopfNetwork:
    """State and integrator of N four-oscillator networks.

    The state is owned here; parameters come in as :class:`CPGCoefficients` with each call of
    :meth:`step`, so that a new parameter set takes effect on the very next step and never
    resets the state.
    """

    def __init__(self, state: np.ndarray) -> None:
        """Start from ``state``, complex (N, 4) = x + j y (see :meth:`on_pattern`)."""
        z = np.array(state, dtype=complex)
        if z.ndim != 2 or z.shape[1] != NUM_LEGS:
            raise ParameterError(f"state: expected shape (N, 4), got {z.shape}")
        if not np.all(np.isfinite(z)) or np.any(z == 0):
            raise ParameterError("state: every oscillator needs a finite, non-zero state")
        ensure_compiled()
        self._z = z
        self.last_substeps = 0
        """Number of RK4 substeps the last :meth:`step` used."""

    @classmethod
    def on_pattern(
        cls, offsets: np.ndarray, *, mu: float = 1.0, num_robots: int = 1
    ) -> HopfNetwork:
        """Start already phase-locked: z_i = sqrt(μ) exp(j (φ_i - π)), shape (N, 4).

        The leg with offset π starts at lift-off and the leg with offset 0 at touch-down.
        """
        phi = np.broadcast_to(np.asarray(offsets, dtype=float), (num_robots, NUM_LEGS))
        return cls(math.sqrt(mu) * np.exp(1j * (phi - math.pi)))

    @classmethod
    def random(
        cls, rng: np.random.Generator, *, num_robots: int = 1, scale: float = 1.0
    ) -> HopfNetwork:
        """Start from random states, x and y normal with standard deviation ``scale``."""
        z = rng.normal(scale=scale, size=(num_robots, NUM_LEGS, 2)) @ np.array([1.0, 1j])
        z[z == 0] = 1e-3
        return cls(z)

    @property
    def num_robots(self) -> int:
        return self._z.shape[0]

    @property
    def state(self) -> np.ndarray:
        """Copy of the state, complex (N, 4)."""
        return self._z.copy()

    @property
    def phase(self) -> np.ndarray:
        """Oscillator phases (eq. 5), shape (N, 4), in [-π, π]; stance < 0 <= swing."""
        z = self._z
        return np.arctan2(z.imag, z.real)

    @property
    def radius(self) -> np.ndarray:
        """Oscillator radii |z|, shape (N, 4)."""
        return np.abs(self._z)

    def substeps_for(self, dt: float, coeffs: CPGCoefficients) -> int:
        """Number of RK4 substeps :meth:`step` uses for a step of ``dt`` seconds."""
        return int(cpg_kernels.cpg_substeps(self._z, coeffs.table, float(dt)))

    def step(self, dt: float, coeffs: CPGCoefficients) -> np.ndarray:
        """Advance by ``dt`` seconds with the given coefficients; return the new phases (N, 4)."""
        if not dt > 0 or not math.isfinite(dt):
            raise ParameterError(f"dt: must be a positive number of seconds, got {dt}")
        if coeffs.num_robots != self.num_robots:
            raise ParameterError(
                f"coefficients are for {coeffs.num_robots} robots, "
                f"the network has {self.num_robots}"
            )
        dt = float(dt)
        n = int(cpg_kernels.cpg_substeps(self._z, coeffs.table, dt))
        phase = np.empty(self._z.shape)
        cpg_kernels.cpg_step(self._z, coeffs.table, dt, n, phase)
        self.last_substeps = n
        return phase

    def advance_state(self) -> np.ndarray:
        """The state array itself, complex (N, 4), for a kernel that advances it in place (the
        gait generator's fused tick). Not a copy: callers outside the generator use
        :attr:`state`."""
        return self._z
