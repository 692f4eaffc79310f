"""The geometry of a quadruped's four legs (:class:`LegChains`) and their forward kinematics.

Numpy only: this module knows nothing about URDF files; the robot model
(:mod:`gaitlab.robot.model`) builds :class:`LegChains` from one. The chain convention is
described in :mod:`gaitlab.core.kinematics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from gaitlab.core.legs import JOINTS_PER_LEG, LEG_NAMES, NUM_LEGS
from gaitlab.errors import KinematicsError

__all__ = ["JOINT_LABELS", "LegChains", "default_stance", "forward_kinematics", "joint_positions"]

JOINT_LABELS: tuple[str, str, str] = ("abduction", "hip", "knee")
"""Human-readable names of the three joints of a leg, used in messages."""

_LAYOUT_TOL = 1e-9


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
