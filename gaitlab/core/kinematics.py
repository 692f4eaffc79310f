"""Leg forward and inverse kinematics for quadrupeds with three revolute joints per leg.

Numpy only: this module knows nothing about URDF files. :class:`LegChains` holds the
geometry of the four legs (in :data:`gaitlab.core.legs.LEG_NAMES` order) as arrays; the robot
model (:mod:`gaitlab.robot.model`) builds it from a URDF.

Chain convention (the URDF one). For leg ``l`` the foot position in the body frame is

    p = O[l,0] R(a[l,0], q0) O[l,1] R(a[l,1], q1) O[l,2] R(a[l,2], q2) f[l]

where ``O[l,k]`` is the fixed homogeneous transform from the previous frame (the body frame for
``k = 0``, else the frame of joint ``k-1`` after its rotation) to joint ``k``'s frame,
``R(a, q)`` the rotation by ``q`` about the unit axis ``a`` (in joint ``k``'s frame) and
``f[l]`` the foot point in the frame of joint 2 after its rotation.

Inverse kinematics solvers share the small :class:`LegIKSolver` interface: the closed form
:class:`ClosedFormLegIK` for the standard layout (abduction about x, hip and knee about y, no
rotated joint origins) and the damped least squares :class:`NumericLegIK` for any other
3-revolute chain. :func:`make_leg_ik` picks the right one. Neither clips silently: a target out
of reach or a solution outside the joint limits is flagged in :class:`IKResult`.

Knee branch. A target a leg can reach has two knee solutions, mirror images about the straight
leg: the knee behind the hip-foot line (:data:`KNEE_BACKWARD`) or in front of it
(:data:`KNEE_FORWARD`), measured in the body's sagittal x-z plane (:func:`knee_bend`). Each solver
picks one branch per leg once, when it is built (:func:`choose_knee_bends`, from the joint limits
at a standing pose), and keeps it for every solve: a bad seed, a gait or a parameter change
never flips a knee, and a target the branch cannot reach within the limits is reported as such
instead of being solved on the other branch.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from gaitlab.core import ik_kernels as kernels
from gaitlab.core.ik_kernels import REACH_TOLERANCE
from gaitlab.core.jit import ensure_compiled
from gaitlab.core.legs import IS_FRONT, JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = [
    "JOINT_LABELS",
    "KNEE_BACKWARD",
    "KNEE_FORWARD",
    "REACH_TOLERANCE",
    "LegChains",
    "IKResult",
    "LegIKSolver",
    "ClosedFormLegIK",
    "NumericLegIK",
    "make_leg_ik",
    "choose_knee_bends",
    "default_stance",
    "forward_kinematics",
    "joint_positions",
    "knee_bend",
]

JOINT_LABELS: tuple[str, str, str] = ("abduction", "hip", "knee")
"""Human-readable names of the three joints of a leg, used in messages."""


KNEE_BACKWARD = -1
"""Knee bend: the knee lies behind the line from the hip pitch joint to the foot (A1, Aliengo)."""

KNEE_FORWARD = 1
"""Knee bend: the knee lies in front of the hip-pitch-to-foot line."""

_LAYOUT_TOL = 1e-9
_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _wrap_centres(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Centre of each joint range [rad]; angles are wrapped to within pi of it.

    Both limits finite: the middle of the range. One-sided: pi inside the finite limit, so any
    wrapped angle satisfies it. Continuous: 0.
    """
    lo_ok = np.isfinite(lower)
    hi_ok = np.isfinite(upper)
    centre = np.zeros_like(lower)
    both = lo_ok & hi_ok
    centre[both] = 0.5 * (lower[both] + upper[both])
    centre[lo_ok & ~hi_ok] = lower[lo_ok & ~hi_ok] + math.pi
    centre[hi_ok & ~lo_ok] = upper[hi_ok & ~lo_ok] - math.pi
    return centre


@dataclass(frozen=True, eq=False, repr=False)
class LegChains:
    """Geometry of the four legs, legs in :data:`~gaitlab.core.legs.LEG_NAMES` order.

    All arrays are copied and made read-only. Joint axes are normalised.
    """

    joint_origins: np.ndarray
    """Shape (4, 3, 4, 4): fixed homogeneous transform from the previous frame (body frame for
    joint 0, else joint k-1's frame after its rotation) to joint k's frame; translations in [m].
    It composes every URDF joint origin on the path, fixed joints in between included."""

    joint_axes: np.ndarray
    """Shape (4, 3, 3): unit rotation axis of each joint, in its own frame."""

    foot_offset: np.ndarray
    """Shape (4, 3): foot point in the frame of joint 2 after its rotation [m]."""

    lower: np.ndarray
    """Shape (4, 3): lower joint limits [rad]; -inf for continuous joints."""

    upper: np.ndarray
    """Shape (4, 3): upper joint limits [rad]; +inf for continuous joints."""

    def __post_init__(self) -> None:
        shapes = {
            "joint_origins": (NUM_LEGS, JOINTS_PER_LEG, 4, 4),
            "joint_axes": (NUM_LEGS, JOINTS_PER_LEG, 3),
            "foot_offset": (NUM_LEGS, 3),
            "lower": (NUM_LEGS, JOINTS_PER_LEG),
            "upper": (NUM_LEGS, JOINTS_PER_LEG),
        }
        arrays = {}
        for name, shape in shapes.items():
            try:
                array = np.array(getattr(self, name), dtype=float)
            except (TypeError, ValueError) as exc:
                raise KinematicsError(f"LegChains.{name} is not a numeric array: {exc}") from exc
            if array.shape != shape:
                raise KinematicsError(
                    f"LegChains.{name} must have shape {shape}, got {array.shape}"
                )
            arrays[name] = array
        for name in ("joint_origins", "joint_axes", "foot_offset"):
            if not np.isfinite(arrays[name]).all():
                raise KinematicsError(f"LegChains.{name} contains non-finite values")
        lower, upper = arrays["lower"], arrays["upper"]
        if np.isnan(lower).any() or np.isnan(upper).any():
            raise KinematicsError("LegChains joint limits contain NaN")
        if (lower > upper).any():
            leg, joint = np.argwhere(lower > upper)[0]
            raise KinematicsError(
                f"{LEG_NAMES[leg]} {JOINT_LABELS[joint]} joint: lower limit "
                f"{lower[leg, joint]:.3f} rad above upper limit {upper[leg, joint]:.3f} rad"
            )
        origins = arrays["joint_origins"]
        if not np.allclose(origins[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
            raise KinematicsError("LegChains.joint_origins must be homogeneous (last row 0 0 0 1)")
        rot = origins[..., :3, :3]
        if not np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-6):
            raise KinematicsError("LegChains.joint_origins rotations are not orthonormal")
        norms = np.linalg.norm(arrays["joint_axes"], axis=-1)
        if (norms < 1e-12).any():
            raise KinematicsError("LegChains.joint_axes contains a zero axis")
        arrays["joint_axes"] = arrays["joint_axes"] / norms[..., None]
        for name, array in arrays.items():
            object.__setattr__(self, name, _frozen(array))

    def __repr__(self) -> str:
        hips = ", ".join(f"({x:.3f}, {y:.3f}, {z:.3f})" for x, y, z in self.hip_positions)
        return f"LegChains(standard_layout={self.is_standard_layout}, hips=[{hips}])"

    @cached_property
    def is_standard_layout(self) -> bool:
        """True when the closed-form IK applies.

        Every joint origin rotation is the identity, joint 0 turns about +-x and joints 1 and 2
        about +-y (tolerance 1e-9). Origin translations are arbitrary.
        """
        rot = self.joint_origins[..., :3, :3]
        if np.abs(rot - np.eye(3)).max() > _LAYOUT_TOL:
            return False
        axes = np.abs(self.joint_axes)
        expected = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
        return bool(np.abs(axes - expected).max() <= _LAYOUT_TOL)

    @cached_property
    def hip_positions(self) -> np.ndarray:
        """Shape (4, 3): origin of joint 0 (the hip) in the body frame [m]."""
        return _frozen(self.joint_origins[:, 0, :3, 3].copy())

    @cached_property
    def max_hip_distance(self) -> np.ndarray:
        """Shape (4,): largest distance from joint 0's origin to the foot, limits ignored [m].

        Exact for the standard layout (the leg's lateral offset and the sagittal lengths
        combine as sqrt(d^2 + (|t1_xz| + thigh + shank)^2)); the triangle-inequality bound
        ``|t1| + |t2| + |f|`` otherwise.
        """
        t = self.joint_origins[:, :, :3, 3]
        if self.is_standard_layout:
            lateral = t[:, 1, 1] + t[:, 2, 1] + self.foot_offset[:, 1]
            sagittal = (
                np.hypot(t[:, 1, 0], t[:, 1, 2])
                + np.hypot(t[:, 2, 0], t[:, 2, 2])
                + np.hypot(self.foot_offset[:, 0], self.foot_offset[:, 2])
            )
            out = np.hypot(lateral, sagittal)
        else:
            out = (
                np.linalg.norm(t[:, 1], axis=-1)
                + np.linalg.norm(t[:, 2], axis=-1)
                + np.linalg.norm(self.foot_offset, axis=-1)
            )
        return _frozen(out)

    @cached_property
    def _joint_maps(self) -> np.ndarray:
        """Shape (3, 12, 36): per joint k, the row-vector map x -> [O_k x, O_k K_k x, O_k K_k^2 x].

        ``O_k`` is the origin rotation and ``K_k`` the cross-product matrix of the axis, so that
        by Rodrigues ``O_k R(a_k, q) x = y0 + sin(q) y1 + (1 - cos(q)) y2``. The four legs sit
        in one block-diagonal matrix: a (n, 12) array of leg vectors times it is a single GEMM.
        Output columns are ordered (term, leg, xyz).
        """
        a = self.joint_axes
        k = np.zeros((NUM_LEGS, JOINTS_PER_LEG, 3, 3))
        k[..., 0, 1], k[..., 0, 2] = -a[..., 2], a[..., 1]
        k[..., 1, 0], k[..., 1, 2] = a[..., 2], -a[..., 0]
        k[..., 2, 0], k[..., 2, 1] = -a[..., 1], a[..., 0]
        rot = self.joint_origins[..., :3, :3]
        terms = np.stack([rot, rot @ k, rot @ k @ k], axis=2)  # (leg, joint, term, 3, 3)
        maps = np.zeros((JOINTS_PER_LEG, NUM_LEGS, 3, 3, NUM_LEGS, 3))  # (k, l, j, m, l, i)
        for leg in range(NUM_LEGS):
            # maps[k, leg, j, m, leg, i] = terms[leg, k, m, i, j]
            maps[:, leg, :, :, leg, :] = terms[leg].transpose(0, 3, 1, 2)
        return _frozen(maps.reshape(JOINTS_PER_LEG, 3 * NUM_LEGS, 9 * NUM_LEGS))

    @cached_property
    def _translations(self) -> np.ndarray:
        """Shape (3, 4, 3): origin translation of joint k of each leg [m], joint-major."""
        return _frozen(np.ascontiguousarray(self.joint_origins[:, :, :3, 3].transpose(1, 0, 2)))


def _check_leg_array(name: str, value: object) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape[-2:] != (NUM_LEGS, JOINTS_PER_LEG):
        raise KinematicsError(f"{name} must have shape (..., 4, 3), got {array.shape}")
    return array


def _chain_pass(
    chains: LegChains, q: np.ndarray, *, jacobian: bool = False, origins: bool = False
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Foot, Jacobian and joint origins by one recursion from the foot up to the body.

    The foot point starts in the frame of joint 2 and is carried up one joint at a time,
    ``x <- O_k R(a_k, q_k) x + t_k``. The Jacobian column of joint k is ``a_k x x_k`` taken in
    joint k's frame (``x_k`` the foot there) and carried up as a vector; joint k's origin is the
    point ``t_k`` carried up from joint k-1's frame. All rows ride along in the same GEMM per
    joint (see ``LegChains._joint_maps``); ``O R (a x x) = cos * (O K x) + sin * (O K^2 x)``
    reuses the products of the foot row.

    Args:
        q: joint angles, shape (..., 4, 3) [rad].

    Returns:
        ``(foot, jac, joint_origins)``: foot (..., 4, 3) [m]; jac (..., 4, 3, 3) [m/rad] with
        ``jac[..., leg, k, :]`` = d foot / d q_k (or None); joint origins (..., 4, 3, 3) [m],
        ``[..., leg, k, :]`` (or None). All in the body frame.
    """
    batch = q.shape[:-2]
    count = math.prod(batch)
    q = q.reshape(count, NUM_LEGS, JOINTS_PER_LEG)
    sin = np.sin(q)[..., None]  # (B, 4, 3, 1)
    cos = np.cos(q)[..., None]
    one_minus_cos = 1.0 - cos
    maps = chains._joint_maps
    trans = chains._translations  # (joint, leg, xyz)
    rows = 1 + jacobian * JOINTS_PER_LEG + origins * (JOINTS_PER_LEG - 1)
    x = np.empty((rows, count, NUM_LEGS, 3))  # row 0: the foot; then vectors and points
    x[0] = chains.foot_offset
    used = 1
    points = [0]
    jac_rows = [0] * JOINTS_PER_LEG
    origin_rows = [0] * JOINTS_PER_LEG
    for k in (2, 1, 0):
        if origins and k < JOINTS_PER_LEG - 1:
            x[used] = trans[k + 1]  # origin of joint k+1, in joint k's frame
            origin_rows[k + 1] = used
            points.append(used)
            used += 1
        y = (x[:used].reshape(used * count, 3 * NUM_LEGS) @ maps[k]).reshape(
            used, count, 3, NUM_LEGS, 3
        )
        s, c, omc = sin[:, :, k], cos[:, :, k], one_minus_cos[:, :, k]  # (B, 4, 1)
        if jacobian:
            column = c * y[0, :, 1]
            column += s * y[0, :, 2]
        out = x[:used]
        np.multiply(y[:, :, 1], s, out=out)
        out += omc * y[:, :, 2]
        out += y[:, :, 0]
        for row in points:
            x[row] += trans[k]
        if jacobian:
            x[used] = column
            jac_rows[k] = used
            used += 1
    foot = x[0].reshape(batch + (NUM_LEGS, 3))
    jac = None
    if jacobian:
        jac = np.stack([x[r] for r in jac_rows], axis=-2).reshape(batch + (NUM_LEGS, 3, 3))
    joints = None
    if origins:
        origin_0 = np.broadcast_to(trans[0], (count, NUM_LEGS, 3))
        joints = np.stack([origin_0, x[origin_rows[1]], x[origin_rows[2]]], axis=-2)
        joints = joints.reshape(batch + (NUM_LEGS, 3, 3))
    return foot, jac, joints


def forward_kinematics(chains: LegChains, q: np.ndarray) -> np.ndarray:
    """Foot positions in the body frame.

    Args:
        chains: leg geometry.
        q: joint angles, shape (..., 4, 3) [rad].

    Returns:
        Foot points, shape (..., 4, 3) [m], body frame.
    """
    return _chain_pass(chains, _check_leg_array("q", q))[0]


def joint_positions(chains: LegChains, q: np.ndarray) -> np.ndarray:
    """Joint origins and foot of every leg, for drawing.

    Args:
        chains: leg geometry.
        q: joint angles, shape (..., 4, 3) [rad].

    Returns:
        Shape (..., 4, 4, 3) [m], body frame: joints 0, 1, 2 then the foot.
    """
    foot, _, origins = _chain_pass(chains, _check_leg_array("q", q), origins=True)
    return np.concatenate([origins, foot[..., None, :]], axis=-2)


def knee_bend(chains: LegChains, q: np.ndarray) -> np.ndarray:
    """Which way each knee is bent, measured from the joint positions.

    The sign of ``line_x rel_z - line_z rel_x`` in the body's sagittal (x, z) plane, with ``line``
    the vector from the hip pitch joint (joint 1) to the foot and ``rel`` the one from the hip
    pitch joint to the knee (joint 2).

    Args:
        chains: leg geometry.
        q: joint angles, shape (..., 4, 3) [rad].

    Returns:
        Shape (..., 4): :data:`KNEE_BACKWARD` (-1, knee behind the line), :data:`KNEE_FORWARD`
        (+1) or 0 (straight or folded leg).
    """
    points = joint_positions(chains, q)
    hip, knee, foot = points[..., 1, :], points[..., 2, :], points[..., 3, :]
    line, rel = foot - hip, knee - hip
    return np.sign(line[..., 0] * rel[..., 2] - line[..., 2] * rel[..., 0]).astype(int)


def knee_straight_angles(chains: LegChains) -> tuple[np.ndarray, np.ndarray]:
    """The knee angle of the straight leg, and whether the knee changes the leg's length.

    The distance from the hip pitch joint to the foot depends on the knee angle only:
    ``|t2 + O2 R(a2, q2) f|^2 = |t2|^2 + |f|^2 + 2 g.R(a2, q2) f`` with ``g = O2^T t2``. By
    Rodrigues ``g.R f = g.f + sin(q2) P + (1 - cos(q2)) Q`` with ``P = g.(a2 x f)`` and
    ``Q = g.(a2 x (a2 x f))``, so the length is largest (the straight leg) at
    ``q2* = atan2(P, -Q)`` and smallest (folded) at ``q2* + pi``. The two knee branches are the
    half-turns on either side: ``wrap(q2 - q2*)`` in (0, pi) or in (-pi, 0).

    Returns:
        ``(angle, effective)``: shape (4,) [rad] and (4,) bool; False where the knee does not
        change the hip-to-foot distance (its axis along the thigh or the shank).
    """
    t2 = chains.joint_origins[:, 2, :3, 3]
    o2 = chains.joint_origins[:, 2, :3, :3]
    g = np.einsum("lji,lj->li", o2, t2)  # O2^T t2
    a = chains.joint_axes[:, 2]
    f = chains.foot_offset
    a_x_f = np.cross(a, f)
    p = np.einsum("li,li->l", g, a_x_f)
    q = np.einsum("li,li->l", g, np.cross(a, a_x_f))
    scale = np.linalg.norm(t2, axis=-1) * np.linalg.norm(f, axis=-1)
    effective = np.hypot(p, q) > 1e-9 * np.maximum(scale, 1e-300)
    return np.arctan2(p, -q), effective


def default_stance(chains: LegChains, reach_fraction: float = 0.75) -> np.ndarray:
    """A standing pose to choose the knee branches at, when the caller has none.

    Each foot straight below its hip pitch joint (x of joint 1 and y of the foot with every joint
    at 0), ``reach_fraction`` of the leg's length (thigh plus shank vectors) below it.

    Returns:
        Foot positions, shape (4, 3) [m], body frame.
    """
    zero = joint_positions(chains, np.zeros((NUM_LEGS, JOINTS_PER_LEG)))
    reach = np.linalg.norm(chains.joint_origins[:, 2, :3, 3], axis=-1) + np.linalg.norm(
        chains.foot_offset, axis=-1
    )
    feet = np.empty((NUM_LEGS, 3))
    feet[:, 0] = zero[:, 1, 0]
    feet[:, 1] = zero[:, 3, 1]
    feet[:, 2] = zero[:, 1, 2] - reach_fraction * reach
    return feet


def choose_knee_bends(feasible: np.ndarray) -> np.ndarray:
    """The knee bend of each leg, from which bends can stand within the joint limits.

    Rule: the two legs at each end of the body (a mirrored pair) bend alike; the backward knee
    wins when both legs can stand with it, else the forward knee when both can; a pair that has
    no bend in common lets each leg take its own (backward first); a leg that can stand with
    neither bends backward (and its failures are then reported by every solve).

    Args:
        feasible: shape (4, 2) bool, per leg ``[backward works, forward works]``.

    Returns:
        Shape (4,): :data:`KNEE_BACKWARD` or :data:`KNEE_FORWARD` per leg.
    """
    feasible = np.asarray(feasible, dtype=bool)
    if feasible.shape != (NUM_LEGS, 2):
        raise KinematicsError(f"feasible must have shape (4, 2), got {feasible.shape}")
    bends = np.full(NUM_LEGS, KNEE_BACKWARD)
    for front in (True, False):
        pair = np.flatnonzero(IS_FRONT if front else ~IS_FRONT)
        common = feasible[pair].all(axis=0)
        if common[0]:
            bends[pair] = KNEE_BACKWARD
        elif common[1]:
            bends[pair] = KNEE_FORWARD
        else:
            for leg in pair:
                own = feasible[leg, 1] and not feasible[leg, 0]
                bends[leg] = KNEE_FORWARD if own else KNEE_BACKWARD
    return bends


def _check_stance(stance: np.ndarray | None, chains: LegChains) -> np.ndarray:
    """Standing poses as (K, 4, 3) [m]: the caller's (4, 3) or (K, 4, 3), or the default."""
    if stance is None:
        return default_stance(chains)[None]
    array = np.asarray(stance, dtype=float)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (NUM_LEGS, 3) or len(array) == 0:
        raise KinematicsError(f"stance must have shape (4, 3) or (K, 4, 3), got {array.shape}")
    if not np.isfinite(array).all():
        raise KinematicsError("stance contains NaN or infinite values")
    return array


def _first_feasible(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per leg, the first standing pose where some bend works, and what works there.

    Args:
        ok: shape (K, 4, 2) bool, per stance, leg and bend (backward, forward).

    Returns:
        ``(first, feasible)``: stance index per leg (4,) (0 where none works) and (4, 2).
    """
    any_ok = ok.any(axis=-1)  # (K, 4)
    first = np.where(any_ok.any(axis=0), np.argmax(any_ok, axis=0), 0)
    return first, ok[first, np.arange(NUM_LEGS)]


@dataclass(frozen=True, eq=False)
class IKResult:
    """Joint angles solving foot targets, with per-leg feasibility flags."""

    q: np.ndarray
    """Shape (..., 4, 3): joint angles [rad]; always finite, the closest solution when a target
    is out of reach, wrapped to within pi of the centre of each joint's range."""

    reachable: np.ndarray
    """Shape (..., 4): True when the foot reaches the target (residual < 1e-6 m)."""

    within_limits: np.ndarray
    """Shape (..., 4): True when all three joint angles lie within their limits."""

    residual: np.ndarray
    """Shape (..., 4): distance between the solved foot and the target [m]."""

    targets: np.ndarray = field(repr=False)
    """Shape (..., 4, 3): the requested foot positions [m], body frame."""

    chains: LegChains = field(repr=False)
    """Geometry the result was solved for (used by :meth:`describe_failures`)."""

    @property
    def ok(self) -> np.ndarray:
        """Shape (..., 4): reachable and within the joint limits."""
        return self.reachable & self.within_limits

    def describe_failures(self, joint_names: Sequence[Sequence[str]] | None = None) -> list[str]:
        """One message per problem, for a single-robot result (batch shape ()).

        Args:
            joint_names: optional (4, 3) joint names shown instead of the generic labels
                ("abduction", "hip", "knee").

        Returns:
            Messages such as ``"RF: target out of reach (0.452 m from the hip, max 0.400 m)"``
            or ``"LH: knee joint 2.91 rad outside [-2.70, -0.92]"``; empty when all is well.
        """
        if self.q.shape != (NUM_LEGS, JOINTS_PER_LEG):
            raise KinematicsError(
                f"describe_failures needs a single-robot result, got q of shape {self.q.shape}"
            )
        chains = self.chains
        hips = chains.hip_positions
        feet = forward_kinematics(chains, self.q)
        messages = []
        for leg, name in enumerate(LEG_NAMES):
            if not self.reachable[leg]:
                distance = float(np.linalg.norm(self.targets[leg] - hips[leg]))
                achieved = float(np.linalg.norm(feet[leg] - hips[leg]))
                if distance > achieved:
                    messages.append(
                        f"{name}: target out of reach ({distance:.3f} m from the hip, "
                        f"max {chains.max_hip_distance[leg]:.3f} m)"
                    )
                else:
                    messages.append(
                        f"{name}: target too close to the hip ({distance:.3f} m from the hip, "
                        f"{self.residual[leg]:.3f} m from the nearest reachable point)"
                    )
            for joint in range(JOINTS_PER_LEG):
                value = self.q[leg, joint]
                lo, hi = chains.lower[leg, joint], chains.upper[leg, joint]
                if lo <= value <= hi:
                    continue
                label = (
                    f"joint {joint_names[leg][joint]}"
                    if joint_names is not None
                    else f"{JOINT_LABELS[joint]} joint"
                )
                messages.append(f"{name}: {label} {value:.2f} rad outside [{lo:.2f}, {hi:.2f}]")
        return messages


class LegIKSolver(abc.ABC):
    """Inverse kinematics of the four legs: foot targets in the body frame -> joint angles."""

    def __init__(self, chains: LegChains) -> None:
        if not isinstance(chains, LegChains):
            raise KinematicsError(f"expected LegChains, got {type(chains).__name__}")
        self._chains = chains
        self._centre = _wrap_centres(chains.lower, chains.upper)

    @property
    def chains(self) -> LegChains:
        """The leg geometry this solver was built for."""
        return self._chains

    @property
    def knee_bends(self) -> np.ndarray:
        """Shape (4,): the knee bend of every solution (:data:`KNEE_BACKWARD` or
        :data:`KNEE_FORWARD`), chosen once per leg when the solver was built."""
        return self._knee_bends

    @abc.abstractmethod
    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Joint angles putting each foot on its target.

        Args:
            targets: foot positions, shape (..., 4, 3) [m], body frame.
            q_seed: optional joint angles (..., 4, 3) [rad] to start from (numeric solvers
                use it as a warm start, its knees brought onto the solver's branch; the closed
                form ignores it).

        Returns:
            The solution with reachability and joint-limit flags; never NaN.
        """

    def _wrap(self, q: np.ndarray) -> np.ndarray:
        """Shift each angle by multiples of 2 pi to within pi of its range centre [rad]."""
        return np.mod(q - (self._centre - math.pi), _TWO_PI) + (self._centre - math.pi)

    def _within_limits(self, q_wrapped: np.ndarray) -> np.ndarray:
        return ((q_wrapped >= self._chains.lower) & (q_wrapped <= self._chains.upper)).all(axis=-1)


def _check_targets(targets: object) -> np.ndarray:
    array = _check_leg_array("targets", targets)
    if not np.isfinite(array).all():
        raise KinematicsError("foot targets contain NaN or infinite values")
    return array


class ClosedFormLegIK(LegIKSolver):
    """Analytic IK for the standard layout (abduction about x, then hip and knee about y).

    Derivation, per leg, with ``t_k`` the origin translations, ``f`` the foot offset and
    ``s_k = +-1`` the axis signs. Rotations about y keep the y coordinate, so in the frame after
    the abduction joint the foot lies in the plane ``y = d = t1_y + t2_y + f_y`` (the leg plane's
    lateral offset). With ``r = target - t0``, the abduction rotation maps ``(d, v_z)`` onto
    ``(r_y, r_z)``: ``v_z = -+sqrt(r_y^2 + r_z^2 - d^2)`` and
    ``q0 = s0 (atan2(r_z, r_y) - atan2(v_z, d))``. In the sagittal (x, z) plane the thigh
    ``a = (t2_x, t2_z)`` and the shank ``b = (f_x, f_z)`` must reach
    ``w = (r_x - t1_x, v_z - t1_z)`` from the hip pitch joint. With ``psi(.) = atan2(z, x)``
    and ``Ry(theta)`` turning ``psi`` into ``psi - theta``, the law of cosines gives
    ``cos(alpha) = (|w|^2 - |a|^2 - |b|^2) / (2 |a| |b|)``, the knee
    ``s2 q2 = psi_b - psi_a + sigma alpha`` and the hip
    ``s1 q1 = psi_a - psi_w - sigma gamma`` where ``gamma`` is the angle between the thigh and
    the hip-foot line, ``cos(gamma) = (|a| + |b| cos(alpha)) / |u|``, ``|u|^2 = |a|^2 + |b|^2
    + 2 |a| |b| cos(alpha)``.

    Branch rule. ``sigma = -1`` puts the knee behind the hip-foot line (the knee points
    backward), ``sigma = +1`` in front; ``v_z < 0`` puts the foot below the abduction axis. The
    knee branch sigma of each leg is chosen once, when the solver is built: at the standing pose
    ``stance`` (:func:`choose_knee_bends`: mirrored legs alike, backward unless only the forward
    knee stands within the limits). Every solve then keeps it: each leg takes the foot-below
    candidate, or the foot-above one when only that is within the joint limits, or the
    foot-below one flagged. The foot-above candidate is only computed for robots with a leg
    out of its limits, so the usual case costs one evaluation.

    Out of reach, ``cos(alpha)`` is limited to [-1, 1] and ``v_z`` to 0 inside the abduction
    cylinder ``r_y^2 + r_z^2 < d^2``: the leg stretches (or folds) toward the target in the leg
    plane through it. That is the closest point of that plane; the true closest point in 3-D
    can be slightly closer (a few mm for a target 0.2 m out of reach; :class:`NumericLegIK`
    finds it). The result is flagged ``reachable=False`` with its true residual; q stays finite.

    Speed: the arithmetic runs in the compiled kernel :func:`gaitlab.core.kernels.ik_solve` (and
    fused into the generator's tick), one code path for one robot and for batches.
    """

    def __init__(self, chains: LegChains, *, stance: np.ndarray | None = None) -> None:
        """Args:
        chains: leg geometry (the standard layout).
        stance: standing foot positions (4, 3) or several candidates (K, 4, 3) [m], body frame,
            at which the knee branch of each leg is chosen (each leg uses the first candidate
            it can stand at); by default :func:`default_stance`.
        """
        super().__init__(chains)
        if not chains.is_standard_layout:
            raise KinematicsError(
                "ClosedFormLegIK needs the standard layout (identity joint origin rotations, "
                "abduction axis +-x, hip and knee axes +-y); use NumericLegIK"
            )
        t = chains.joint_origins[:, :, :3, 3]
        f = chains.foot_offset
        axes = chains.joint_axes
        s0, s1, s2 = np.sign(axes[:, 0, 0]), np.sign(axes[:, 1, 1]), np.sign(axes[:, 2, 1])
        thigh = np.hypot(t[:, 2, 0], t[:, 2, 2])
        shank = np.hypot(f[:, 0], f[:, 2])
        for leg in range(NUM_LEGS):
            for length, part in ((thigh[leg], "thigh"), (shank[leg], "shank")):
                if length < 1e-9:
                    raise KinematicsError(
                        f"{LEG_NAMES[leg]}: {part} has zero length in the leg plane"
                    )
        psi_a = np.arctan2(t[:, 2, 2], t[:, 2, 0])
        psi_b = np.arctan2(f[:, 2], f[:, 0])
        d = t[:, 1, 1] + t[:, 2, 1] + f[:, 1]
        q2_base = s2 * (psi_b - psi_a)

        # Everything that depends on the geometry only, one row per leg, for the kernel.
        geo = np.empty((NUM_LEGS, kernels.IK_COLUMNS))
        geo[:, kernels.IK_T0 : kernels.IK_T0 + 3] = t[:, 0]
        geo[:, kernels.IK_T1X], geo[:, kernels.IK_T1Z] = t[:, 1, 0], t[:, 1, 2]
        geo[:, kernels.IK_D], geo[:, kernels.IK_D2], geo[:, kernels.IK_ABS_D] = d, d * d, abs(d)
        geo[:, kernels.IK_S0], geo[:, kernels.IK_MINUS_S1] = s0, -s1
        geo[:, kernels.IK_S1_PSI_A], geo[:, kernels.IK_Q2_BASE] = s1 * psi_a, q2_base
        geo[:, kernels.IK_THIGH], geo[:, kernels.IK_SHANK] = thigh, shank
        geo[:, kernels.IK_LEN_SUM2] = thigh**2 + shank**2
        geo[:, kernels.IK_LEN_PROD2] = 2.0 * thigh * shank
        geo[:, kernels.IK_INV_LEN_PROD2] = 1.0 / (2.0 * thigh * shank)
        geo[:, kernels.IK_CENTRE : kernels.IK_CENTRE + 3] = self._centre
        geo[:, kernels.IK_LOWER : kernels.IK_LOWER + 3] = chains.lower
        geo[:, kernels.IK_UPPER : kernels.IK_UPPER + 3] = chains.upper
        self._geometry = _frozen(geo)

        # The knee branch, once: per leg sigma = the bend; its signs (s2 sigma, -s1 sigma) are
        # those of alpha in q2 and gamma in q1.
        self._s1, self._s2 = s1, s2
        ensure_compiled()
        stances = _check_stance(stance, chains)
        ok = np.zeros((len(stances), NUM_LEGS, 2), dtype=bool)
        for column_index, bend in enumerate((KNEE_BACKWARD, KNEE_FORWARD)):
            signs = self._branch_signs(np.full(NUM_LEGS, float(bend)))
            for candidate in (1, -1):  # foot below, then above the abduction axis
                _, within, residual = self._run(stances, signs, candidate)
                ok[..., column_index] |= within & (residual < REACH_TOLERANCE)
        self._knee_bends = _frozen(choose_knee_bends(_first_feasible(ok)[1]))
        self._signs = self._branch_signs(self._knee_bends.astype(float))

    @property
    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``(geometry, signs)`` for :func:`gaitlab.core.kernels.tick`: the (4, IK_COLUMNS)
        geometry and the (2, 4) knee and hip signs of the chosen knee branches; read-only."""
        return self._geometry, self._signs

    def _branch_signs(self, sigma: np.ndarray) -> np.ndarray:
        """(2, 4): rows s2 sigma and -s1 sigma for a knee branch sigma per leg, shape (4,)."""
        return _frozen(np.stack([self._s2 * sigma, -self._s1 * sigma]))

    def _run(
        self, flat: np.ndarray, signs: np.ndarray, candidate: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kernel on targets (B, 4, 3): ``(q, within_limits, residual)``."""
        q = np.empty(flat.shape)
        within = np.empty(flat.shape[:-1], dtype=bool)
        residual = np.empty(flat.shape[:-1])
        kernels.ik_solve(flat, self._geometry, signs, candidate, q, within, residual)
        return q, within, residual

    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Closed-form solution; ``q_seed`` is ignored. See the class docstring."""
        targets = np.asarray(targets, dtype=float)
        shape = targets.shape
        if shape[-2:] != (NUM_LEGS, 3):
            raise KinematicsError(f"targets must have shape (..., 4, 3), got {shape}")
        flat = np.ascontiguousarray(targets.reshape(-1, NUM_LEGS, 3))
        _check_targets(flat)
        q, within, residual = self._run(flat, self._signs, 0)
        return IKResult(
            q=q.reshape(shape),
            reachable=(residual < REACH_TOLERANCE).reshape(shape[:-1]),
            within_limits=within.reshape(shape[:-1]),
            residual=residual.reshape(shape[:-1]),
            targets=targets,
            chains=self._chains,
        )


class NumericLegIK(LegIKSolver):
    """Damped least squares (Levenberg-Marquardt) IK for any chain of three revolute joints.

    Each iteration evaluates the forward kinematics and the analytic Jacobian (column k =
    world axis k x (foot - joint k origin)), solves ``(J^T J + lambda^2 I) dq = J^T e`` per leg
    and accepts the step only if it reduces the error and keeps the knee on the leg's branch;
    the damping ``lambda`` [m] shrinks by ``damping_decrease`` on success and grows by
    ``damping_increase`` on failure. A step is at most ``max_step`` rad (a trust region, not a
    clip of the result). Legs stop when the residual falls below ``tolerance`` or when the
    damping exceeds ``max_damping`` (no further progress: the closest point of an unreachable
    target). All legs of all robots are solved together, for at most ``max_iterations``
    iterations.

    Knee branch. The knee angle ``q2*`` of the straight leg (:func:`knee_straight_angles`)
    splits the knee's turn into two half-turns, one per branch: ``wrap(q2 - q2*)`` in (0, pi) or
    in (-pi, 0). The branch of each leg is chosen once, here: the standing pose ``stance`` is
    solved on both half-turns, and :func:`choose_knee_bends` picks from the solutions that lie
    within the joint limits (mirrored legs alike, backward knee first). Every solve then starts
    on that half-turn (a seed on the other one has its knee reflected about ``q2*``, which
    keeps the hip-to-foot distance) and rejects any step that would leave it, so a solution
    on the other branch is never returned, whatever the seed. Without a ``q_seed`` the solve
    starts from the standing solution (:attr:`q_default`); warm-start from the previous
    solution for speed.

    Joint limits are not enforced during the iteration; the result is wrapped to within pi of
    each range centre and flagged ``within_limits``.
    """

    def __init__(
        self,
        chains: LegChains,
        *,
        max_iterations: int = 60,
        tolerance: float = 1e-10,
        initial_damping: float = 1e-2,
        damping_decrease: float = 0.3,
        damping_increase: float = 5.0,
        max_damping: float = 1e2,
        max_step: float = 0.5,
        q_default: np.ndarray | None = None,
        stance: np.ndarray | None = None,
    ) -> None:
        """Args:
        chains: leg geometry.
        max_iterations: iteration cap per solve.
        tolerance: residual below which a leg is converged [m].
        initial_damping: starting lambda [m].
        damping_decrease: factor applied to lambda after an accepted step (< 1).
        damping_increase: factor applied to lambda after a rejected step (> 1).
        max_damping: lambda above which a leg is considered stalled [m].
        max_step: largest joint step per iteration (infinity norm) [rad].
        q_default: seed (4, 3) [rad] used when ``solve`` gets no ``q_seed`` (its knees are
            brought onto the chosen branch); by default the solution at the standing pose.
        stance: standing foot positions (4, 3) or several candidates (K, 4, 3) [m], body frame,
            at which the knee branch of each leg is chosen (each leg uses the first candidate
            it can stand at); by default :func:`default_stance`.
        """
        super().__init__(chains)
        if max_iterations < 1:
            raise KinematicsError(f"max_iterations must be >= 1, got {max_iterations}")
        for name, value in (
            ("tolerance", tolerance),
            ("initial_damping", initial_damping),
            ("max_damping", max_damping),
            ("max_step", max_step),
        ):
            if not (math.isfinite(value) and value > 0):
                raise KinematicsError(f"{name} must be a positive number, got {value}")
        if not 0 < damping_decrease < 1 < damping_increase:
            raise KinematicsError("need 0 < damping_decrease < 1 < damping_increase")
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.initial_damping = float(initial_damping)
        self.damping_decrease = float(damping_decrease)
        self.damping_increase = float(damping_increase)
        self.max_damping = float(max_damping)
        self.max_step = float(max_step)
        straight, effective = knee_straight_angles(chains)
        self.knee_straight_angle = _frozen(straight)
        """Shape (4,): knee angle of the straight leg [rad] (the branches' boundary)."""
        self._knee_shift = math.pi - straight
        self._knee_free = _frozen(~effective)
        self._any_knee_free = bool(self._knee_free.any())
        stances = _check_stance(stance, chains)
        standing = self._choose_branches(stances, effective)
        if q_default is None:
            q_default = standing
        else:
            q_default = _check_leg_array("q_default", q_default)
            if q_default.shape != (NUM_LEGS, JOINTS_PER_LEG):
                raise KinematicsError(f"q_default must have shape (4, 3), got {q_default.shape}")
            if not np.isfinite(q_default).all():
                raise KinematicsError("q_default contains NaN or infinite values")
        self.q_default = _frozen(self._onto_branch(np.array(q_default, dtype=float)))

    # -- the knee branch --------------------------------------------------------------------

    def _on_branch(self, q: np.ndarray) -> np.ndarray:
        """(..., 4): the knee lies strictly inside the leg's half-turn (always true for a knee
        that does not change the leg's length)."""
        inside = self._knee_side * self._knee_offset(q) > 0.0
        return inside | self._knee_free if self._any_knee_free else inside

    def _knee_offset(self, q: np.ndarray) -> np.ndarray:
        """(..., 4): knee angle relative to the straight leg, wrapped to [-pi, pi) [rad]."""
        return np.mod(q[..., 2] + self._knee_shift, _TWO_PI) - math.pi

    def _onto_branch(self, q: np.ndarray) -> np.ndarray:
        """``q`` with every knee on its branch: reflected about the straight leg if it was on
        the other one, moved 0.3 rad off a straight or folded knee. A copy."""
        q = np.array(q, dtype=float)
        offset = self._knee_offset(q)
        side = np.broadcast_to(self._knee_side, offset.shape)
        size = np.abs(offset)
        # On the boundary itself (a straight or folded leg: singular), step into the branch.
        size = np.where(size < 1e-6, 0.3, np.where(size > math.pi - 1e-6, math.pi - 0.3, size))
        q[..., 2] += np.where(side != 0, side * size - offset, 0.0)
        return q

    def _choose_branches(self, stances: np.ndarray, effective: np.ndarray) -> np.ndarray:
        """Pick each leg's branch at the standing poses (K, 4, 3); returns the standing q (4, 3).

        Sets ``_knee_side`` (the sign of ``wrap(q2 - q2*)`` on the branch, 0 where the knee
        does not change the leg's length) and ``_knee_bends``.
        """
        # Seeds: 0 (or the range centre when 0 is outside the limits) for the abduction and
        # the hip, or the hip's range centre; the knee a third or two thirds of the way round
        # its half-turn.
        lower, upper = self._chains.lower, self._chains.upper
        base = np.where((lower <= 0.0) & (upper >= 0.0), 0.0, self._centre)
        seeds = []
        for hip in (base[:, 1], self._centre[:, 1]):
            for fraction in (1.0 / 3.0, 2.0 / 3.0):
                seed = base.copy()
                seed[:, 1] = hip
                seed[:, 2] = fraction * math.pi  # offset from the straight knee
                seeds.append(seed)
        offsets = np.array(seeds)  # (S, 4, 3)
        count, legs = len(stances), np.arange(NUM_LEGS)
        targets = np.broadcast_to(stances[:, None], (count, len(seeds), NUM_LEGS, 3))
        ok = np.zeros((count, NUM_LEGS, 2), dtype=bool)
        q_found, bend_found = [], []
        for side in (1.0, -1.0):
            self._knee_side = np.where(effective, side, 0.0)
            seed = offsets.copy()
            seed[..., 2] = self.knee_straight_angle + side * offsets[..., 2]
            result = self._solve_from(targets, np.broadcast_to(seed, targets.shape).copy())
            # Per stance and leg the best seed: within the limits first, then the residual.
            score = result.residual + np.where(result.ok, 0.0, 1e3)
            best = np.argmin(score, axis=1)[:, None]  # (K, 1, 4)
            q = np.take_along_axis(result.q, best[..., None], axis=1)[:, 0]  # (K, 4, 3)
            good = np.take_along_axis(result.ok, best, axis=1)[:, 0]  # (K, 4)
            bend = knee_bend(self._chains, q)
            ok[..., 0] |= good & (bend == KNEE_BACKWARD)
            ok[..., 1] |= good & (bend == KNEE_FORWARD)
            q_found.append(q)
            bend_found.append(bend)
        first, feasible = _first_feasible(ok)
        bends = choose_knee_bends(feasible)
        # The half-turn that gives the chosen bend at that stance (the first if both do).
        plus_bend, minus_bend = bend_found[0][first, legs], bend_found[1][first, legs]
        minus = (minus_bend == bends) & (plus_bend != bends)
        self._knee_side = np.where(effective, np.where(minus, -1.0, 1.0), 0.0)
        # A leg that stands with neither bend keeps the one its half-turn actually gives.
        unmatched = ~minus & (plus_bend != bends) & (plus_bend != 0)
        self._knee_bends = _frozen(np.where(unmatched, plus_bend, bends))
        return np.where(minus[:, None], q_found[1][first, legs], q_found[0][first, legs])

    # -- solving ----------------------------------------------------------------------------

    def solve(self, targets: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Iterative solution from ``q_seed`` (or :attr:`q_default`), on each leg's knee branch.

        See the class docstring.
        """
        targets = _check_targets(targets)
        if q_seed is None:
            q = np.broadcast_to(self.q_default, targets.shape).copy()
        else:
            q_seed = _check_leg_array("q_seed", q_seed)
            if not np.isfinite(q_seed).all():
                raise KinematicsError("q_seed contains NaN or infinite values")
            try:
                q = np.broadcast_to(q_seed, targets.shape).copy()
            except ValueError as exc:
                raise KinematicsError(
                    f"q_seed shape {q_seed.shape} does not match targets {targets.shape}"
                ) from exc
            if not self._on_branch(q).all():
                q = self._onto_branch(q)
        return self._solve_from(targets, q)

    def _solve_from(self, targets: np.ndarray, q: np.ndarray) -> IKResult:
        """Levenberg-Marquardt from ``q`` (on the branch) for targets (..., 4, 3)."""
        batch = targets.shape[:-2]
        chains = self._chains
        eye = np.eye(3)
        tol2 = self.tolerance**2
        foot, jac, _ = _chain_pass(chains, q, jacobian=True)  # jac: (..., 4, joint, xyz)
        error = targets - foot
        err2 = np.einsum("...i,...i->...", error, error)
        damping = np.full(batch + (NUM_LEGS,), self.initial_damping)
        active = err2 > tol2
        for _ in range(self.max_iterations):
            if not active.any():
                break
            # jac[..., k, :] is column k of the Jacobian, so J^T J = jac @ jac^T.
            jtj = jac @ np.swapaxes(jac, -1, -2) + (damping**2)[..., None, None] * eye
            grad = (jac @ error[..., None])[..., 0]
            step = np.linalg.solve(jtj, grad[..., None])[..., 0]
            biggest = np.abs(step).max(axis=-1)
            step *= np.minimum(1.0, self.max_step / np.maximum(biggest, 1e-300))[..., None]
            q_try = q + step * active[..., None]
            foot_t, jac_t, _ = _chain_pass(chains, q_try, jacobian=True)
            error_t = targets - foot_t
            err2_t = np.einsum("...i,...i->...", error_t, error_t)
            # Accept only real progress (guards against endless rounding-level "improvements")
            # that keeps the knee on its branch.
            accept = active & (err2_t < err2 * (1.0 - 1e-12)) & self._on_branch(q_try)
            acc3 = accept[..., None]
            q = np.where(acc3, q_try, q)
            error = np.where(acc3, error_t, error)
            err2 = np.where(accept, err2_t, err2)
            jac = np.where(accept[..., None, None], jac_t, jac)
            damping = np.where(
                accept,
                damping * self.damping_decrease,
                np.where(active, damping * self.damping_increase, damping),
            )
            active = active & (err2 > tol2) & (damping <= self.max_damping)
        q = self._wrap(q)
        residual = np.sqrt(err2)
        return IKResult(
            q=q,
            reachable=residual < REACH_TOLERANCE,
            within_limits=self._within_limits(q),
            residual=residual,
            targets=targets,
            chains=chains,
        )


def make_leg_ik(chains: LegChains, *, stance: np.ndarray | None = None) -> LegIKSolver:
    """The closed form for the standard layout, else the numeric solver.

    Args:
        chains: leg geometry.
        stance: standing foot positions (4, 3) or candidates (K, 4, 3) [m] at which each leg's
            knee branch is chosen (see the solvers); by default :func:`default_stance`.
    """
    if chains.is_standard_layout:
        try:
            return ClosedFormLegIK(chains, stance=stance)
        except KinematicsError:
            pass  # degenerate sagittal geometry: the numeric solver still works
    return NumericLegIK(chains, stance=stance)
