"""Turning as one rigid rotation about the commanded centre (trajectory.stride_vectors).

The stance velocities are measured from the foot trajectories by finite differences and a planar
rigid-body motion is fitted to them, independently of how the code builds the strides.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaitlab.core.legs import IS_FRONT, IS_LEFT
from gaitlab.core.trajectory import FootTrajectory, stride_angles, stride_vectors

H, B = 0.366, 0.264  # A1-like hip length and foot width [m]
RECTANGLE = np.array(
    [[H / 2, -B / 2, -0.25], [H / 2, B / 2, -0.25], [-H / 2, -B / 2, -0.25], [-H / 2, B / 2, -0.25]]
)
MID_STANCE = -math.pi / 2  # the foot passes P_idle here


def trajectory(p_idle: np.ndarray = RECTANGLE, **kw: object) -> FootTrajectory:
    args: dict[str, object] = dict(
        stride_length=0.06,
        stride_height=0.05,
        direction=0.0,
        turn_radius=0.5,
        turn_direction=1,
        p_idle=p_idle,
    )
    args.update(kw)
    return FootTrajectory.from_params(**args)


def stance_velocity(traj: FootTrajectory, phase: float = MID_STANCE) -> np.ndarray:
    """(4, 2) foot velocity in the body frame per radian of phase [m/rad], central difference."""
    eps = 1e-6
    ahead = traj.feet(np.full((1, 4), phase + eps))[0]
    behind = traj.feet(np.full((1, 4), phase - eps))[0]
    return (ahead - behind)[:, :2] / (2 * eps)


def fit_rigid_motion(points: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares planar rigid motion v(p) = v0 + w z x p through (4, 2) point velocities.

    Returns ``(v0, w, rms residual)``.
    """
    rows = []
    rhs = []
    for (x, y), (vx, vy) in zip(points, velocity, strict=True):
        rows += [[1.0, 0.0, -y], [0.0, 1.0, x]]
        rhs += [vx, vy]
    a, b = np.array(rows), np.array(rhs)
    solution = np.linalg.lstsq(a, b, rcond=None)[0]
    residual = float(np.sqrt(np.mean((a @ solution - b) ** 2)))
    return solution[:2], float(solution[2]), residual


feet_layouts = st.builds(
    lambda jitter: RECTANGLE + np.pad(jitter.reshape(4, 2), ((0, 0), (0, 1))),
    st.lists(st.floats(-0.05, 0.05), min_size=8, max_size=8).map(np.array),
)


@settings(max_examples=200, deadline=None)
@given(
    r=st.floats(0.0, 5.0),
    d=st.sampled_from([-1, 1]),
    psi=st.floats(-math.pi, math.pi),
    s_l=st.floats(0.005, 0.3),
    feet=feet_layouts,
)
def test_stance_velocities_are_one_rotation_about_the_commanded_centre(
    r: float, d: int, psi: float, s_l: float, feet: np.ndarray
) -> None:
    """Every stance foot moves (in the body frame) as the ground under a body turning about
    c = d r (-sin psi, cos psi): the four velocities fit one rigid motion exactly, its centre is
    c, it turns the way d says, and for r >= rho the body centre strides S_L along psi."""
    traj = trajectory(feet, stride_length=s_l, direction=psi, turn_radius=r, turn_direction=d)
    # The body moves opposite to its stance feet; one stance is pi radians of phase.
    body_velocity = -stance_velocity(traj) * math.pi  # [m per stance]
    v0, w, residual = fit_rigid_motion(feet[:, :2], body_velocity)
    assert residual < 1e-7 * s_l / 0.06 + 1e-12
    assert np.sign(w) == d
    centre = np.array([-v0[1], v0[0]]) / w  # where v0 + w z x c = 0
    np.testing.assert_allclose(centre, d * r * np.array([-math.sin(psi), math.cos(psi)]), atol=1e-6)
    rho = np.linalg.norm(feet[:, :2], axis=1).mean()
    assert abs(w) == pytest.approx(s_l / max(r, rho), rel=1e-6)  # yaw per stance [rad]
    if r >= rho:
        np.testing.assert_allclose(v0, s_l * np.array([math.cos(psi), math.sin(psi)]), atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(
    psi=st.floats(-math.pi, math.pi),
    s_l=st.floats(0.0, 0.3),
    r=st.floats(0.0, 10.0),
    feet=feet_layouts,
)
def test_straight_gait_is_the_body_stride_for_every_leg_bit_for_bit(
    psi: float, s_l: float, r: float, feet: np.ndarray
) -> None:
    """d = 0: S_i = S_L (cos psi, sin psi, 0) for every leg, exactly (eqs. 12-13), whatever r."""
    traj = trajectory(feet, stride_length=s_l, direction=psi, turn_radius=r, turn_direction=0)
    expected = np.zeros((1, 4, 3))
    expected[..., 0] = s_l * np.cos(np.array([[psi]]))
    expected[..., 1] = s_l * np.sin(np.array([[psi]]))
    np.testing.assert_array_equal(traj.stride_vectors, expected)
    phase = np.linspace(-math.pi, math.pi, 9)[:, None].repeat(4, axis=1)
    x0 = np.where(phase < 0, -phase / math.pi - 0.5, phase / math.pi - 0.5)
    x0 = x0 - (phase >= 0) * np.sin(2 * phase) / (2 * math.pi)
    feet_out = traj.feet(phase)
    np.testing.assert_allclose(
        feet_out[..., :2], x0[..., None] * expected[0, :, :2] + feet[:, :2], atol=1e-15
    )


def test_turning_on_the_spot_rotates_about_the_body_centre() -> None:
    """r = 0: no translation, every foot tangent to its circle about the body origin, the feet
    stride S_L on average, and psi makes no difference."""
    strides = {}
    for psi in (0.0, 1.0, -2.5):
        traj = trajectory(turn_radius=0.0, direction=psi, stride_length=0.08)
        v0, w, residual = fit_rigid_motion(RECTANGLE[:, :2], -stance_velocity(traj) * math.pi)
        assert residual < 1e-9 and w > 0
        np.testing.assert_allclose(v0, 0.0, atol=1e-9)
        strides[psi] = traj.stride_vectors
    np.testing.assert_allclose(np.linalg.norm(strides[0.0], axis=-1).mean(), 0.08)
    np.testing.assert_array_equal(strides[0.0], strides[1.0])
    np.testing.assert_array_equal(strides[0.0], strides[-2.5])


def test_strides_are_continuous_in_the_radius_down_to_zero() -> None:
    """No jump at r -> 0 or at r = rho (the yaw per stance is capped at S_L / rho)."""
    rho = np.linalg.norm(RECTANGLE[:, :2], axis=1).mean()
    for r in (0.0, rho):
        below = stride_vectors(0.06, 0.3, max(r - 1e-9, 0.0), 1, feet=RECTANGLE)
        above = stride_vectors(0.06, 0.3, r + 1e-9, 1, feet=RECTANGLE)
        np.testing.assert_allclose(below, above, atol=1e-8)
    for r in np.linspace(0.0, 3.0, 61):
        longest = np.linalg.norm(stride_vectors(0.06, 0.0, r, -1, feet=RECTANGLE), axis=-1).max()
        assert longest <= 0.06 * (1 + max(r, rho) / rho) * (1 + 1e-12)


@pytest.mark.parametrize("d", [1, -1])
@pytest.mark.parametrize("r", [0.0, 0.3, 1.0, 4.0])
def test_directions_are_the_corrected_eq14_for_psi_zero(d: int, r: float) -> None:
    """On the h x b rectangle and psi = 0 the stride directions are eq. 14-15 (hind legs
    negated), the lengths |p_i - c| / r times S_L: outer legs longer, inner legs shorter."""
    vectors = stride_vectors(0.06, 0.0, r, d, feet=RECTANGLE)[0]
    angles = np.arctan2(vectors[:, 1], vectors[:, 0])
    expected = stride_angles(0.0, r, d, hip_length=H, foot_width=B)[0]
    np.testing.assert_allclose(np.angle(np.exp(1j * (angles - expected))), 0.0, atol=1e-12)
    if r > 0:
        lengths = np.linalg.norm(vectors, axis=-1)
        distance = np.linalg.norm(RECTANGLE[:, :2] - np.array([0.0, d * r]), axis=-1)
        rho = np.linalg.norm(RECTANGLE[:, :2], axis=1).mean()
        np.testing.assert_allclose(lengths, 0.06 * distance / max(r, rho), rtol=1e-12)
        outer = (d > 0) != IS_LEFT  # d = +1 turns left: the right legs are outside
        assert lengths[outer].min() > lengths[~outer].max()
    assert IS_FRONT.sum() == 2  # the layout these expectations assume


def test_batch_rows_match_single_robots() -> None:
    rng = np.random.default_rng(3)
    n = 6
    args = dict(
        stride_length=rng.uniform(0.0, 0.2, n),
        direction=rng.uniform(-3, 3, n),
        turn_radius=rng.uniform(0.0, 2.0, n),
        turn_direction=np.array([-1, 0, 1, 1, 0, -1]),
    )
    feet = RECTANGLE + rng.normal(0, 0.01, (n, 4, 3))
    batch = stride_vectors(**args, feet=feet, num_robots=n)
    for k in range(n):
        single = stride_vectors(**{key: v[k] for key, v in args.items()}, feet=feet[k])
        np.testing.assert_allclose(single[0], batch[k], atol=1e-15)


def test_bad_feet_are_rejected() -> None:
    from gaitlab.errors import ParameterError

    with pytest.raises(ParameterError, match="feet"):
        stride_vectors(0.06, 0.0, 0.5, 1, feet=np.zeros((3, 3)))
    with pytest.raises(ParameterError, match="feet"):
        stride_vectors(0.06, 0.0, 0.5, 1, feet=np.zeros((4, 3)))  # all at the body origin
    with pytest.raises(ParameterError, match="stride_length"):
        stride_vectors(-0.01, 0.0, 0.5, 1, feet=RECTANGLE)


def fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle through (T, 2) points: algebraic (Kasa) start, then Gauss-Newton on
    the geometric distances. Returns (centre, radius) [m]."""
    x, y = xy[:, 0], xy[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    (cx2, cy2, c), *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    p = np.array([cx2 / 2, cy2 / 2, math.sqrt(c + (cx2 / 2) ** 2 + (cy2 / 2) ** 2)])
    for _ in range(30):
        dx, dy = x - p[0], y - p[1]
        dist = np.hypot(dx, dy)
        jac = np.column_stack([-dx / dist, -dy / dist, -np.ones_like(x)])
        step = np.linalg.lstsq(jac, p[2] - dist, rcond=None)[0]
        p += step
        if np.abs(step).max() < 1e-12:
            break
    return p[:2], float(p[2])


@pytest.mark.parametrize(("d", "r"), [(1, 0.5), (-1, 0.5)])
def test_a1_in_pybullet_turns_on_the_commanded_radius(d: int, r: float) -> None:
    """Open-loop trot on the A1: the body origin's path, fitted with a circle after the first
    second, has the commanded radius within 5 % (it was 14 % and 25 % too wide with one stride
    length for every leg), and the heading turns the way d says."""
    pytest.importorskip("pybullet")
    from gaitlab.app.recording import record
    from gaitlab.backends.pybullet_backend import PyBulletBackend
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.presets import PresetLibrary

    trot = PresetLibrary().load("trot").params.replace(turn_direction=d, turn_radius=r)
    rec = record(load_robot("a1"), [(0.0, trot)], 8.0, backend_factory=PyBulletBackend)
    assert not rec.fell
    window = rec.window(1.0, 8.0)
    _, radius = fit_circle(rec.position[window, :2])
    assert radius == pytest.approx(r, rel=0.05)
    assert np.sign(rec.rpy[-1, 2] - rec.rpy[0, 2]) == d
