"""The gait generator: CPG network -> mapping function -> leg IK, for one robot model.

This is the paper's Fig. 2 as one object. A tick is one call of the compiled kernel
:func:`gaitlab.core.kernels.tick_kernel` gives (CPG, mapping and, for the standard leg layout,
the closed-form IK, fused), for one robot or a batch alike; a robot with another layout gets its
joint angles from the numeric solver (numpy) after the kernel. It owns the oscillator state, the
current parameters (one :class:`GaitParams` per robot) and the last joint solution (the warm
start of a numerical IK). A batch of N robots shares one robot model; each robot has its own
parameters.

Parameter changes are atomic: :meth:`GaitGenerator.set_params` validates and precomputes
everything first and swaps it in only when all of it succeeded, so a bad value changes nothing.
They never reset the oscillators: a gait switch or a frequency change continues smoothly from the
current state.

Feedback (not in the paper) enters between the mapping function and the IK: a caller that
measures the body (the runner) hands a :class:`~gaitlab.core.feedback.FootCorrection` to
:meth:`GaitGenerator.set_correction` before a tick. Without one the generator is the paper's open
loop, bit for bit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gaitlab.core import ik_kernels, kernels
from gaitlab.core.cpg import CPGCoefficients, HopfNetwork
from gaitlab.core.feedback import FootCorrection
from gaitlab.core.gaits import gait_offsets
from gaitlab.core.kinematics import ClosedFormLegIK
from gaitlab.core.legs import NUM_LEGS
from gaitlab.core.params import GaitParams
from gaitlab.core.trajectory import FootTrajectory
from gaitlab.errors import ParameterError
from gaitlab.frozen import frozen_instance, lazy_attribute
from gaitlab.robot.model import RobotModel

__all__ = ["CyclePreview", "GaitGenerator", "GaitSample", "PreparedParams", "preview_cycle"]

_PHASE = (slice(None), slice(None), kernels.OUT_PHASE)
_FEET = (slice(None), slice(None), slice(kernels.OUT_FEET, kernels.OUT_FEET + 3))
_Q = (slice(None), slice(None), slice(kernels.OUT_Q, kernels.OUT_Q + 3))
_RESIDUAL = (slice(None), slice(None), kernels.OUT_RESIDUAL)
_WITHIN = (slice(None), slice(None), kernels.OUT_WITHIN)

DEFAULT_CONTROL_RATE = 300.0
"""Control rate of the paper's simulations [Hz]."""


@dataclass(frozen=True)
class GaitSample:
    """The generator's output for one tick, N robots."""

    t: float
    """Generator time at the end of the tick [s]."""
    phase: np.ndarray
    """(N, 4): oscillator phases [rad]; stance < 0 <= swing."""
    feet: np.ndarray
    """(N, 4, 3): commanded foot positions in the body frame [m]."""
    q: np.ndarray
    """(N, 4, 3): joint angles [rad], URDF sign convention, legs RF, LF, RH, LH."""
    reachable: np.ndarray
    """(N, 4): the IK reached the foot target."""
    within_limits: np.ndarray
    """(N, 4): the solution respects the URDF joint limits."""
    failed_legs: int = -1
    """Legs, over all robots, that are unreachable or outside the limits: 0 when every target
    may be sent as it is (one test per tick instead of two over arrays). Counted from the flags
    when not given."""

    def __post_init__(self) -> None:
        if self.failed_legs < 0:
            object.__setattr__(
                self, "failed_legs", _failed_legs(self.reachable, self.within_limits)
            )

    @property
    def ok(self) -> np.ndarray:
        """(N,): every leg reachable and within limits."""
        return np.all(self.reachable & self.within_limits, axis=-1)


def _sample(
    t: float,
    phase: np.ndarray,
    feet: np.ndarray,
    q: np.ndarray,
    reachable: np.ndarray,
    within_limits: np.ndarray,
    failed_legs: int,
) -> GaitSample:
    """A :class:`GaitSample` built without the dataclass ``__init__`` (one per control tick:
    see :mod:`gaitlab.frozen`)."""
    return frozen_instance(
        GaitSample,
        {
            "t": t,
            "phase": phase,
            "feet": feet,
            "q": q,
            "reachable": reachable,
            "within_limits": within_limits,
            "failed_legs": failed_legs,
        },
    )


class _KernelSample(GaitSample):
    """The sample of a fused tick, on the kernel's output array: ``phase`` and ``q`` are views
    of it made in the tick, ``feet`` and the two flags when first read (the runner reads neither
    on a tick whose legs all succeeded, :attr:`GaitSample.failed_legs`; each view or
    comparison costs a numpy call per tick). The flags equal the kernel's own tests.

    Pickled or copied as the plain :class:`GaitSample` of the same values.
    """

    @lazy_attribute
    def feet(self) -> np.ndarray:  # type: ignore[override]
        """(N, 4, 3): commanded foot positions in the body frame [m]."""
        return self.__dict__["_out"][_FEET]

    @lazy_attribute
    def reachable(self) -> np.ndarray:  # type: ignore[override]
        """(N, 4): the IK reached the foot target."""
        return self.__dict__["_out"][_RESIDUAL] < ik_kernels.REACH_TOLERANCE

    @lazy_attribute
    def within_limits(self) -> np.ndarray:  # type: ignore[override]
        """(N, 4): the solution respects the URDF joint limits."""
        return self.__dict__["_out"][_WITHIN] != 0.0

    def __reduce__(self) -> tuple[type[GaitSample], tuple[object, ...]]:
        return GaitSample, tuple(getattr(self, f.name) for f in dataclasses.fields(GaitSample))


def _kernel_sample(t: float, out: np.ndarray, failed_legs: int) -> GaitSample:
    """The :class:`_KernelSample` of a fused tick's output ``out`` (N, 4, OUT_COLUMNS)."""
    return frozen_instance(
        _KernelSample,
        {
            "t": t,
            "phase": out[_PHASE],
            "q": out[_Q],
            "failed_legs": failed_legs,
            "_out": out,
        },
    )


def _failed_legs(reachable: np.ndarray, within_limits: np.ndarray) -> int:
    return int(np.count_nonzero(~(np.asarray(reachable) & np.asarray(within_limits))))


@dataclass(frozen=True)
class CyclePreview:
    """One full gait cycle of every foot, for drawing: sampled uniformly in phase."""

    phase: np.ndarray
    """(S,): the phase samples [rad], from -π (touch-down) to π."""
    feet: np.ndarray
    """(S, 4, 3): foot positions in the body frame [m]."""
    ok: np.ndarray
    """(S, 4): reachable and within joint limits."""


@dataclass(frozen=True)
class PreparedParams:
    """Validated parameters with everything precomputed, ready to swap in between two ticks.

    Built by :meth:`GaitGenerator.prepare` (which raises on bad input), applied by
    :meth:`GaitGenerator.apply` (which cannot fail): a runner validates in the caller's thread
    and applies in the control loop, so a change is never half-applied.
    """

    params: tuple[GaitParams, ...]
    """One parameter set per robot."""
    cpg: CPGCoefficients
    trajectory: FootTrajectory


class GaitGenerator:
    """CPG + mapping + IK for N robots of one model.

    Args:
        model: the robot (geometry, IK, limits).
        params: one parameter set for every robot, or a sequence of N.
        num_robots: N; defaults to ``len(params)`` for a sequence, else 1.
        dt: default time step of :meth:`step` [s] (1/300 s, the paper's control rate).
        initial: "pattern" starts the oscillators locked to the gait pattern; "random" from
            random states (as in the paper's convergence experiments).
        seed: seed of the random initial state.
    """

    def __init__(
        self,
        model: RobotModel,
        params: GaitParams | Sequence[GaitParams] | None = None,
        *,
        num_robots: int | None = None,
        dt: float = 1.0 / DEFAULT_CONTROL_RATE,
        initial: str = "pattern",
        seed: int | None = None,
    ) -> None:
        if not dt > 0:
            raise ParameterError(f"dt: must be positive, got {dt}")
        self.model = model
        self.dt = float(dt)
        params = GaitParams() if params is None else params
        if num_robots is None:
            num_robots = 1 if isinstance(params, GaitParams) else len(params)
        if num_robots < 1:
            raise ParameterError(f"num_robots: must be at least 1, got {num_robots}")
        self.num_robots = int(num_robots)
        self._coeffs = self.prepare(params)
        self._t = 0.0
        self._network = self._initial_network(initial, seed)
        self._q: np.ndarray | None = None
        self._amplitude: np.ndarray | float = 1.0
        self._amplitude_column = np.ones(self.num_robots)
        self._correction: FootCorrection | None = None
        self._no_correction = np.zeros((self.num_robots, kernels.CORR_COLUMNS))
        self._out_shape = (self.num_robots, NUM_LEGS, kernels.OUT_COLUMNS)
        self._correction_table = self._no_correction
        self._kernel = kernels.tick_kernel(self.num_robots)
        self._kernel_tables: tuple[object, ...] | None = None
        ik = model.ik
        self._fused_ik = isinstance(ik, ClosedFormLegIK)
        if isinstance(ik, ClosedFormLegIK):
            self._ik_geometry, self._ik_signs = ik.kernel_tables
        else:  # the numeric solver runs after the kernel; these are not read
            self._ik_geometry = np.zeros((NUM_LEGS, ik_kernels.IK_COLUMNS))
            self._ik_signs = np.zeros((2, NUM_LEGS))

    # -- parameters -------------------------------------------------------------------------

    @property
    def params(self) -> tuple[GaitParams, ...]:
        """The current parameters, one per robot."""
        return self._coeffs.params

    @property
    def prepared(self) -> PreparedParams:
        """The parameters in force, with their precomputed coefficients."""
        return self._coeffs

    def set_params(self, params: GaitParams | Sequence[GaitParams]) -> None:
        """Replace the parameters of all robots atomically (the oscillator state is kept).

        Raises:
            ParameterError, RobotModelError: nothing is changed.
        """
        self.apply(self.prepare(params))

    def apply(self, prepared: PreparedParams) -> None:
        """Swap in parameters built by :meth:`prepare` (never fails, never resets state)."""
        if not isinstance(prepared, PreparedParams) or len(prepared.params) != self.num_robots:
            raise ParameterError("apply: expects PreparedParams from this generator's prepare()")
        self._coeffs = prepared
        self._kernel_tables = None

    def prepare(self, params: GaitParams | Sequence[GaitParams]) -> PreparedParams:
        """Validate ``params`` (one for all robots, or one per robot) and precompute.

        Raises:
            ParameterError: wrong count or type.
            RobotModelError: a body height the robot cannot stand at.
        """
        n = self.num_robots
        if isinstance(params, GaitParams):
            plist = (params,) * n
        else:
            plist = tuple(params)
            if len(plist) != n or not all(isinstance(p, GaitParams) for p in plist):
                raise ParameterError(f"params: expected one GaitParams or a sequence of {n}")
        heights = sorted({p.body_height for p in plist})
        for h in heights:
            self.model.check_body_height(h)

        def column(name: str) -> np.ndarray:
            return np.array([getattr(p, name) for p in plist], dtype=float)

        offsets = np.array([gait_offsets(p.gait, p.phase_offsets) for p in plist])
        cpg = CPGCoefficients.from_params(
            omega_sw=column("omega_sw"),
            beta=column("beta"),
            alpha=column("alpha"),
            mu=column("mu"),
            a=column("a"),
            eta=column("eta"),
            offsets=offsets,
            num_robots=n,
        )
        trajectory = _foot_trajectory(self.model, plist)
        return PreparedParams(params=plist, cpg=cpg, trajectory=trajectory)

    # -- state ------------------------------------------------------------------------------

    def _initial_network(self, initial: str, seed: int | None) -> HopfNetwork:
        if initial == "pattern":
            offsets = np.array([gait_offsets(p.gait, p.phase_offsets) for p in self.params])
            mu = np.array([p.mu for p in self.params])[:, None]
            net = HopfNetwork.on_pattern(offsets, num_robots=self.num_robots)
            return HopfNetwork(net.state * np.sqrt(mu))
        if initial == "random":
            return HopfNetwork.random(np.random.default_rng(seed), num_robots=self.num_robots)
        raise ParameterError(f"initial: expected 'pattern' or 'random', got {initial!r}")

    def reset(self, *, initial: str = "pattern", seed: int | None = None) -> None:
        """Restart time and oscillators (parameters are kept)."""
        self._network = self._initial_network(initial, seed)
        self._t = 0.0
        self._q = None

    @property
    def amplitude(self) -> np.ndarray | float:
        """Fraction of the stride in force: scalar or (N, 1) in [0, 1] (:meth:`set_amplitude`)."""
        return self._amplitude

    def set_amplitude(self, amplitude: float | np.ndarray) -> None:
        """Scale the stride (length and height) of every robot, or per robot with shape (N,).

        0 keeps every foot at its neutral position while the oscillators run on, 1 is the full
        gait. A runner ramps it to start and stop walking without a jump in the foot targets.
        """
        value = np.asarray(amplitude, dtype=float)
        if value.ndim == 0:
            scalar = float(value)
            if not 0.0 <= scalar <= 1.0:
                raise ParameterError(f"amplitude: must be in [0, 1], got {scalar}")
            self._amplitude = 1.0 if scalar == 1.0 else scalar
            self._amplitude_column = np.full(self.num_robots, scalar)
            self._kernel_tables = None
            return
        if value.shape != (self.num_robots,) or not ((value >= 0) & (value <= 1)).all():
            raise ParameterError(
                f"amplitude: expected values in [0, 1], shape ({self.num_robots},)"
            )
        self._amplitude = value.reshape(-1, 1).copy()
        self._amplitude_column = np.ascontiguousarray(value, dtype=float).copy()
        self._kernel_tables = None

    @property
    def correction(self) -> FootCorrection | None:
        """The feedback correction applied to the foot targets (:meth:`set_correction`)."""
        return self._correction

    def set_correction(self, correction: FootCorrection | None) -> None:
        """Correct the foot targets of the following ticks by ``correction`` (posture and
        heading feedback, built by the caller from what it measured), or None for the open loop.

        The correction stays in force until replaced; :meth:`reset` keeps it, as it keeps the
        amplitude.

        Raises:
            ParameterError: a correction for another number of robots.
        """
        if correction is not None and (
            not isinstance(correction, FootCorrection) or correction.num_robots != self.num_robots
        ):
            raise ParameterError(
                f"correction: expected a FootCorrection for {self.num_robots} robot(s) or None"
            )
        self._correction = correction
        self._kernel_tables = None
        if correction is None:
            self._correction_table = self._no_correction
        else:
            self._correction_table = np.concatenate(
                [correction.level, correction.stride_delta.reshape(self.num_robots, -1)], axis=1
            )

    @property
    def t(self) -> float:
        """Generator time [s]."""
        return self._t

    @property
    def network(self) -> HopfNetwork:
        """The oscillator network (read its ``phase``, ``state``)."""
        return self._network

    # -- stepping ---------------------------------------------------------------------------

    def step(self, dt: float | None = None) -> GaitSample:
        """Advance by ``dt`` (default :attr:`dt`) and return the new targets."""
        dt = self.dt if dt is None else float(dt)
        self._t += dt
        return self._tick(dt, -1)

    def sample(self) -> GaitSample:
        """The targets at the current state, without advancing time."""
        return self._tick(self.dt, 0)

    def _tick(self, dt: float, substeps: int) -> GaitSample:
        """The fused kernel: ``substeps`` RK4 substeps of the CPG over ``dt`` (-1: as many as
        the step needs, 0: none), then mapping, feedback correction and IK."""
        out = np.empty(self._out_shape)
        tables = self._kernel_tables
        if tables is None:  # the parameters, the amplitude or the correction changed
            tables = self._kernel_tables = self._build_kernel_tables()
        used, failed = self._kernel(
            self._network.advance_state(), *tables, dt, substeps, self._fused_ik, out
        )
        if used:
            self._network.last_substeps = used
        if self._fused_ik:
            sample = _kernel_sample(self._t, out, failed)
        else:
            # Views by precomputed index tuples (an Ellipsis costs more to parse).
            feet = out[_FEET]
            ik = self.model.ik.solve(feet, q_seed=self._q)
            reachable, within = ik.reachable, ik.within_limits
            failed = _failed_legs(reachable, within)
            sample = _sample(self._t, out[_PHASE], feet, ik.q, reachable, within, failed)
        self._q = sample.q
        return sample

    def _build_kernel_tables(self) -> tuple[object, ...]:
        """The kernel's arguments between the state and ``dt``, as of now (rebuilt by the next
        tick after :meth:`apply`, :meth:`set_amplitude` or :meth:`set_correction`)."""
        correction = self._correction
        return (
            self._coeffs.cpg.table,
            self._coeffs.trajectory.table,
            self._amplitude_column,
            self._correction_table,
            correction is not None and correction.levels,
            correction is not None and correction.turns,
            self._ik_geometry,
            self._ik_signs,
        )

    def preview_cycle(self, robot: int = 0, samples: int = 96) -> CyclePreview:
        """One full cycle of every foot of robot ``robot`` under the current parameters."""
        if not 0 <= robot < self.num_robots:
            raise ParameterError(f"robot: index {robot} outside 0..{self.num_robots - 1}")
        return preview_cycle(self.model, self.params[robot], samples=samples)


def preview_cycle(model: RobotModel, params: GaitParams, *, samples: int = 96) -> CyclePreview:
    """One full cycle of every foot for ``params``, sampled uniformly in phase, with IK flags.

    Pure: it builds its own mapping coefficients, so a UI thread may call it while a control
    loop steps a generator elsewhere.
    """
    if samples < 2:
        raise ParameterError("samples: need at least 2")
    trajectory = _foot_trajectory(model, (params,))
    phase = np.linspace(-np.pi, np.pi, samples)
    feet = trajectory.feet(np.repeat(phase[:, None], NUM_LEGS, axis=1))
    ik = model.ik.solve(feet)
    return CyclePreview(phase=phase, feet=feet, ok=ik.reachable & ik.within_limits)


def _foot_trajectory(model: RobotModel, plist: Sequence[GaitParams]) -> FootTrajectory:
    """Mapping-function coefficients for one parameter set per robot, on ``model``."""

    def column(name: str) -> np.ndarray:
        return np.array([getattr(p, name) for p in plist], dtype=float)

    return FootTrajectory.from_params(
        stride_length=column("stride_length"),
        stride_height=column("stride_height"),
        direction=column("direction"),
        turn_radius=column("turn_radius"),
        turn_direction=column("turn_direction"),
        hip_length=model.hip_length_h,
        foot_width=model.foot_width_b,
        p_idle=np.array([model.neutral_feet(p.body_height) for p in plist]),
        num_robots=len(plist),
    )
