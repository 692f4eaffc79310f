"""The PyBullet backend: interface contract, standing, open-loop trotting, determinism, errors."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from gaitlab.backends.base import BackendError, RobotState, measured_rows
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot, resolve_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

pytest.importorskip("pybullet")

from gaitlab.backends.pybullet_backend import PyBulletBackend  # noqa: E402
from gaitlab.backends.pybullet_state import points_to_world  # noqa: E402

STAND_HEIGHT = 0.27  # [m], the A1 body height of Table 2
CONTROL_RATE = 300  # [Hz]
DT = 1.0 / CONTROL_RATE


def ticks(seconds: float) -> int:
    return round(seconds * CONTROL_RATE)


@pytest.fixture(scope="module")
def a1() -> RobotModel:
    return load_robot("a1")


def stance(model: RobotModel, height: float) -> np.ndarray:
    """Joint angles (4, 3) of the neutral stance: feet under the hips, body at ``height``."""
    return model.ik.solve(model.neutral_feet(height)).q


@pytest.fixture
def sim(a1: RobotModel) -> Iterator[PyBulletBackend]:
    backend = PyBulletBackend(a1)
    yield backend
    backend.close()


def hold(backend: PyBulletBackend, q: np.ndarray, seconds: float) -> list[RobotState]:
    return [backend.step(q) for _ in range(ticks(seconds))]


def state_arrays(state: RobotState) -> list[np.ndarray]:
    return [
        np.asarray(state.t),
        state.q,
        state.base_position,
        state.base_orientation,
        state.base_linear_velocity,
        state.base_angular_velocity,
        state.foot_contact,
        np.asarray(state.body_contact),
    ]


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of w, x, y, z quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


# ---------------------------------------------------------------------- architecture


def test_importing_the_backend_modules_does_not_load_pybullet():
    code = (
        "import sys; import gaitlab.backends.base; import gaitlab.backends.pybullet_backend; "
        "print('pybullet' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------------- the interface


def test_reset_returns_the_pose_it_was_given(sim: PyBulletBackend, a1: RobotModel):
    assert sim.name == "sim" and sim.has_physics
    # A crouched pose high in the air, after some trotting: nothing of the old state survives.
    sim.reset(stance(a1, STAND_HEIGHT), base_height=STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    for _ in range(ticks(0.5)):
        sim.step(generator.step().q[0])
    q = stance(a1, 0.22)
    state = sim.reset(q, base_height=0.6)

    assert state is sim.state
    assert state.t == 0.0
    np.testing.assert_allclose(state.q, q, atol=1e-6)
    np.testing.assert_allclose(state.base_position, [0.0, 0.0, 0.6], atol=1e-6)
    np.testing.assert_allclose(state.base_orientation, [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(state.base_linear_velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(state.base_angular_velocity, 0.0, atol=1e-9)
    assert not state.foot_contact.any() and not state.body_contact


def test_state_shapes_dtypes_and_time(sim: PyBulletBackend, a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    for k in range(1, 4):
        state = sim.step(q)
        assert state is sim.state
        assert state.t == pytest.approx(k * DT, abs=1e-12)
    for array, shape in (
        (state.q, (4, 3)),
        (state.base_position, (3,)),
        (state.base_orientation, (4,)),
        (state.base_linear_velocity, (3,)),
        (state.base_angular_velocity, (3,)),
    ):
        assert array.shape == shape and array.dtype == np.float64
    assert state.foot_contact.shape == (4,) and state.foot_contact.dtype == bool
    assert isinstance(state.body_contact, bool)
    assert isinstance(state.t, float)
    assert np.linalg.norm(state.base_orientation) == pytest.approx(1.0, abs=1e-12)


def test_step_before_reset_and_state_before_reset_raise(sim: PyBulletBackend, a1: RobotModel):
    with pytest.raises(BackendError, match="reset"):
        sim.step(stance(a1, STAND_HEIGHT))
    with pytest.raises(BackendError, match="reset"):
        _ = sim.state


# ---------------------------------------------------------------------- standing


def test_a1_stands_still_in_the_neutral_stance(sim: PyBulletBackend, a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    states = hold(sim, q, 2.0)
    heights = np.array([s.base_position[2] for s in states])
    roll_pitch = np.array([s.rpy[:2] for s in states])
    assert np.abs(heights - STAND_HEIGHT).max() < 0.02
    assert np.degrees(np.abs(roll_pitch)).max() < 3.0
    # The first physics step after reset finds the feet just touching, not yet loaded.
    assert all(s.foot_contact.all() for s in states[1:])
    assert not any(s.body_contact for s in states)
    assert np.abs(states[-1].q - q).max() < 0.02  # the motors hold the pose


def test_body_contact_when_the_robot_lies_on_its_belly(sim: PyBulletBackend, a1: RobotModel):
    sim.reset(stance(a1, STAND_HEIGHT), base_height=STAND_HEIGHT)
    legs_up = stance(a1, STAND_HEIGHT)
    legs_up[:, 1] = 3.0  # thighs swung up over the back: nothing holds the body up
    legs_up[:, 2] = -0.95
    final = hold(sim, legs_up, 1.0)[-1]
    assert final.body_contact
    assert final.base_position[2] < 0.1


@pytest.mark.parametrize("robot", ["aliengo", "mini_cheetah"])
def test_other_builtin_robots_load_stand_and_trot(robot: str):
    model = load_robot(robot)
    height = model.nominal_body_height
    q = stance(model, height)
    generator = GaitGenerator(model, GaitParams(body_height=height))
    with PyBulletBackend(model) as backend:
        assert np.all(np.isfinite(backend.effort_limits) & (backend.effort_limits > 0))
        backend.reset(q, base_height=height)
        standing = hold(backend, q, 0.5)
        trotting = [backend.step(generator.step().q[0]) for _ in range(ticks(1.0))]
    stood = standing[-1]
    assert abs(stood.base_position[2] - height) < 0.02
    assert np.degrees(np.abs(stood.rpy[:2])).max() < 3.0
    assert stood.foot_contact.all()
    # The Mini Cheetah's shank mesh reaches down beside its foot sphere and takes some load
    # in stance: that is the foot touching, not the body.
    assert not any(s.body_contact for s in standing + trotting)
    assert trotting[-1].base_position[0] - stood.base_position[0] > 0.1
    assert min(s.base_position[2] for s in trotting) > 0.5 * height


# ---------------------------------------------------------------------- walking


def test_open_loop_trot_walks_forward_without_falling(sim: PyBulletBackend, a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    start = hold(sim, q, 0.5)[-1].base_position.copy()
    generator = GaitGenerator(a1, GaitParams())
    states, stance_phase = [], []
    for _ in range(ticks(3.0)):
        sample = generator.step()
        states.append(sim.step(sample.q[0]))
        stance_phase.append(sample.phase[0] < 0)

    positions = np.array([s.base_position for s in states])
    roll_pitch = np.degrees(np.abs([s.rpy[:2] for s in states]))
    assert positions[-1, 0] - start[0] > 0.3
    assert positions[:, 2].min() > 0.15
    assert roll_pitch.max() < 30.0
    assert not any(s.body_contact for s in states)
    # Feet are on the ground when the gait puts them in stance (touch-down lags a little).
    contact = np.array([s.foot_contact for s in states])
    agreement = (contact == np.array(stance_phase)).mean(axis=0)
    assert agreement.min() > 0.7


def test_base_velocities_are_the_derivatives_of_the_pose(sim: PyBulletBackend, a1: RobotModel):
    """World-frame velocities of the body origin, checked against finite differences."""
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    states = [sim.step(generator.step().q[0]) for _ in range(ticks(1.0))]
    positions = np.array([s.base_position for s in states])
    velocities = np.array([s.base_linear_velocity for s in states])
    assert np.abs(velocities).max() > 0.1  # it does move
    # Semi-implicit Euler: each step moves the body by the new velocity times dt.
    np.testing.assert_allclose(np.diff(positions, axis=0) / DT, velocities[1:], atol=1e-3)

    omegas = []
    for before, after in zip(states[:-1], states[1:], strict=True):
        conjugate = before.base_orientation * np.array([1.0, -1.0, -1.0, -1.0])
        delta = quat_multiply(after.base_orientation, conjugate)  # world-frame rotation
        omegas.append(2.0 * math.copysign(1.0, delta[0]) * delta[1:] / DT)
    angular = np.array([s.base_angular_velocity for s in states[1:]])
    assert np.abs(angular).max() > 0.1
    np.testing.assert_allclose(np.array(omegas), angular, atol=1e-4)


def test_no_friction_no_progress(sim: PyBulletBackend, a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    start = hold(sim, q, 0.3)[-1].base_position[0]
    sim.set_ground_friction(0.0)
    assert sim.ground_friction == 0.0
    generator = GaitGenerator(a1, GaitParams())
    final = [sim.step(generator.step().q[0]) for _ in range(ticks(1.5))][-1]
    assert abs(final.base_position[0] - start) < 0.05


def test_bad_friction_is_refused_and_changes_nothing(sim: PyBulletBackend):
    for mu in (-0.1, math.nan, math.inf):
        with pytest.raises(BackendError, match="ground_friction"):
            sim.set_ground_friction(mu)
    assert sim.ground_friction == 0.8


# ---------------------------------------------------------------------- determinism


def test_two_backends_in_one_process_give_identical_states(a1: RobotModel):
    """Stepped alternately, the two simulations neither interfere nor diverge by one bit."""
    q = stance(a1, STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    targets = [q] * ticks(0.3) + [generator.step().q[0] for _ in range(ticks(1.0))]
    with PyBulletBackend(a1) as first, PyBulletBackend(a1) as second:
        first.reset(q, base_height=STAND_HEIGHT)
        second.reset(q, base_height=STAND_HEIGHT)
        for target in targets:
            a, b = first.step(target), second.step(target)
    assert a.base_position[0] > 0.1  # the run did something
    for x, y in zip(state_arrays(a), state_arrays(b), strict=True):
        assert np.array_equal(x, y)


def test_nan_target_raises_and_applies_nothing(a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    targets = [generator.step().q[0] for _ in range(ticks(0.5))]
    with PyBulletBackend(a1) as faulty, PyBulletBackend(a1) as reference:
        for backend in (faulty, reference):
            backend.reset(q, base_height=STAND_HEIGHT)
            for target in targets[:50]:
                backend.step(target)
        before = faulty.state
        bad = targets[50].copy()
        bad[2, 1] = np.nan
        with pytest.raises(BackendError, match="NaN"):
            faulty.step(bad)
        with pytest.raises(BackendError, match="shape"):
            faulty.step(targets[50][:3])
        assert faulty.state is before
        for target in targets[50:]:
            a, b = faulty.step(target), reference.step(target)
    for x, y in zip(state_arrays(a), state_arrays(b), strict=True):
        assert np.array_equal(x, y)


def test_targets_as_a_view_of_a_wider_array_command_the_same_joints(a1: RobotModel):
    """The generator hands (4, 3) views into its wider output array: the backend commands each
    joint its own value, as from a contiguous copy (twin backends stay bit-identical), and a NaN
    in such a view is refused all the same."""
    q = stance(a1, STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    wide = np.zeros((ticks(0.5), 4, 5))
    for k in range(len(wide)):
        wide[k, :, 1:4] = generator.step().q[0]
    views = [wide[k, :, 1:4] for k in range(len(wide))]
    assert not views[0].flags.c_contiguous
    with PyBulletBackend(a1) as from_views, PyBulletBackend(a1) as from_copies:
        from_views.reset(q, base_height=STAND_HEIGHT)
        from_copies.reset(q, base_height=STAND_HEIGHT)
        for view in views:
            a, b = from_views.step(view), from_copies.step(np.ascontiguousarray(view))
        for x, y in zip(state_arrays(a), state_arrays(b), strict=True):
            assert np.array_equal(x, y)
        np.testing.assert_allclose(a.q, views[-1], atol=0.1)  # it does follow the targets
        wide[-1, 3, 2] = np.inf
        with pytest.raises(BackendError, match="NaN or infinite"):
            from_views.step(views[-1])


def test_physics_substeps_keep_control_time_and_stand(a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    with PyBulletBackend(a1, physics_substeps=3) as backend:
        assert backend.position_gain == pytest.approx(0.4 / 3)  # same servo stiffness
        backend.reset(q, base_height=STAND_HEIGHT)
        final = hold(backend, q, 0.5)[-1]
    assert final.t == pytest.approx(0.5, abs=1e-9)
    assert abs(final.base_position[2] - STAND_HEIGHT) < 0.02
    assert final.foot_contact.all()


# ---------------------------------------------------------------------- lifecycle and errors


def test_close_is_idempotent_and_final(a1: RobotModel):
    backend = PyBulletBackend(a1)
    backend.reset(stance(a1, STAND_HEIGHT), base_height=STAND_HEIGHT)
    backend.close()
    backend.close()
    assert backend.closed
    with pytest.raises(BackendError, match="closed"):
        backend.step(stance(a1, STAND_HEIGHT))
    with pytest.raises(BackendError, match="closed"):
        backend.reset(stance(a1, STAND_HEIGHT), base_height=STAND_HEIGHT)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"physics_substeps": 0}, "physics_substeps"),
        ({"physics_substeps": 1.5}, "physics_substeps"),
        ({"ground_friction": -1.0}, "ground_friction"),
        ({"position_gain": 1.5}, "position_gain"),
        ({"position_gain": 0.0}, "position_gain"),
        ({"velocity_gain": math.nan}, "velocity_gain"),
        ({"fallback_effort": 0.0}, "fallback_effort"),
        ({"dt": 0.0}, "dt"),
        ({"dt": 0.1}, "physics_substeps >= 12"),
    ],
)
def test_bad_options_are_refused(a1: RobotModel, options: dict, message: str):
    with pytest.raises(BackendError, match=message):
        PyBulletBackend(a1, **options)


def test_urdf_pybullet_cannot_load_is_reported(a1: RobotModel, tmp_path):
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='trunk'>")
    model = dataclasses.replace(a1, urdf_path=broken)
    with pytest.raises(BackendError, match="cannot load the URDF"):
        PyBulletBackend(model)


def test_urdf_of_another_robot_is_reported(a1: RobotModel):
    model = dataclasses.replace(a1, urdf_path=resolve_robot("mini_cheetah"))
    with pytest.raises(BackendError, match="base link is 'body'"):
        PyBulletBackend(model)


def test_joint_missing_in_the_urdf_is_reported(a1: RobotModel, tmp_path):
    assert a1.urdf_path is not None
    text = a1.urdf_path.read_text()
    text = text.replace('"FR_hip_joint"', '"FR_abduction_joint"')
    text = text.replace('filename="meshes/', f'filename="{a1.urdf_path.parent}/meshes/')
    renamed = tmp_path / "a1_renamed.urdf"
    renamed.write_text(text)
    model = dataclasses.replace(a1, urdf_path=renamed)
    with pytest.raises(BackendError, match="no joint.*FR_hip_joint"):
        PyBulletBackend(model)


# ------------------------------------------------------------- joint power and foot velocity


def test_joint_velocities_are_the_derivatives_of_the_angles(sim: PyBulletBackend, a1: RobotModel):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    generator = GaitGenerator(a1, GaitParams())
    states = [sim.step(generator.step().q[0]) for _ in range(ticks(1.0))]
    angles = np.array([s.q for s in states])
    rates = np.array([s.joint_velocity for s in states])
    assert np.abs(rates).max() > 1.0  # the legs do swing
    np.testing.assert_allclose(np.diff(angles, axis=0) / DT, rates[1:], atol=1e-3)
    torques = np.array([s.joint_torque for s in states])
    assert (np.abs(torques) <= a1.effort_limits + 1e-9).all()
    assert np.abs(torques).max() > 1.0


def test_standing_still_carries_the_weight_without_power_or_slip(
    sim: PyBulletBackend, a1: RobotModel
):
    q = stance(a1, STAND_HEIGHT)
    sim.reset(q, base_height=STAND_HEIGHT)
    state = hold(sim, q, 1.0)[-1]
    assert np.abs(state.foot_velocity).max() < 5e-3
    assert np.abs(state.joint_power).sum() < 0.5  # [W]: holding a pose does no work
    # The knees hold the body up: their torques carry a good share of m g times a lever arm.
    assert np.abs(state.joint_torque[:, 2]).min() > 1.0


def test_foot_velocity_is_that_of_the_foot_point(a1: RobotModel):
    """With a point foot (radius 0) the reported velocity is the time derivative of the foot
    position along the measured motion: the model's forward kinematics moved by the measured
    joint rates and base velocities for an instant (an exact check, unlike finite differences
    over a 3 ms step with impacts)."""
    point_feet = dataclasses.replace(a1, foot_radius=np.zeros(4))
    backend = PyBulletBackend(point_feet)
    try:
        q = stance(a1, STAND_HEIGHT)
        backend.reset(q, base_height=STAND_HEIGHT)
        generator = GaitGenerator(a1, GaitParams())
        states = [backend.step(generator.step().q[0]) for _ in range(ticks(0.6))]
    finally:
        backend.close()
    eps = 1e-6
    for s in states[::10]:
        omega = np.concatenate([[0.0], s.base_angular_velocity])
        turned = s.base_orientation + 0.5 * eps * quat_multiply(omega, s.base_orientation)
        turned /= np.linalg.norm(turned)
        fk = point_feet.forward_kinematics
        before = points_to_world(fk(s.q), s.base_position, s.base_orientation)
        after = points_to_world(
            fk(s.q + eps * s.joint_velocity),
            s.base_position + eps * s.base_linear_velocity,
            turned,
        )
        np.testing.assert_allclose((after - before) / eps, s.foot_velocity, atol=1e-4)
    assert max(np.abs(s.foot_velocity).max() for s in states) > 0.3  # swing feet move


def _link_foot_velocities(backend: PyBulletBackend, model: RobotModel) -> np.ndarray:
    """(4, 3) foot contact point velocities from PyBullet's own link states of the shanks
    (an independent computation: the backend derives them from the joint and base readings)."""
    pb, cid = backend._pb, backend._cid
    shanks = backend._joint_indices[2::3]
    links = pb.getLinkStates(
        backend._robot,
        shanks,
        computeLinkVelocity=1,
        computeForwardKinematics=1,
        physicsClientId=cid,
    )
    velocity = np.empty((4, 3))
    for leg, link in enumerate(links):
        com, frame, orientation = np.array(link[0]), np.array(link[4]), link[5]
        rotation = np.array(pb.getMatrixFromQuaternion(orientation)).reshape(3, 3)
        point = frame + rotation @ model.chains.foot_offset[leg]
        point[2] -= model.foot_radius[leg]
        velocity[leg] = np.array(link[6]) + np.cross(link[7], point - com)
    return velocity


@pytest.mark.parametrize("robot", ["a1", "mini_cheetah"])
def test_foot_velocity_matches_pybullet_link_velocities(robot: str):
    """The foot velocities derived from the joint and base readings equal those of PyBullet's
    own link states, within the rounding of its single-precision link frames."""
    model = load_robot(robot)
    with PyBulletBackend(model) as backend:
        backend.reset(
            stance(model, model.nominal_body_height), base_height=model.nominal_body_height
        )
        generator = GaitGenerator(model, GaitParams(body_height=model.nominal_body_height))
        worst, fastest = 0.0, 0.0
        for _ in range(ticks(0.8)):
            state = backend.step(generator.step().q[0])
            expected = _link_foot_velocities(backend, model)
            worst = max(worst, float(np.abs(state.foot_velocity - expected).max()))
            fastest = max(fastest, float(np.abs(expected).max()))
    assert worst < 2e-6  # [m/s]
    assert fastest > 0.3  # the swing feet moved: not a trivial zero


def _readings(state: RobotState) -> dict[str, np.ndarray]:
    """Every field of a state, as arrays (reading the lazily converted ones)."""
    return {f.name: np.asarray(getattr(state, f.name)) for f in dataclasses.fields(RobotState)}


def test_lazily_converted_fields_equal_values_read_in_their_tick(a1: RobotModel):
    """q, joint rates and torques, foot contacts and foot velocities are converted when first
    read: read at once in one backend, and after later ticks, in another thread, after a
    pickle round trip or dataclasses.replace in a twin backend (bit-identical simulation),
    they are equal."""
    import pickle
    import threading

    with PyBulletBackend(a1) as eager_backend, PyBulletBackend(a1) as lazy_backend:
        q0 = stance(a1, STAND_HEIGHT)
        eager_backend.reset(q0, base_height=STAND_HEIGHT)
        lazy_backend.reset(q0, base_height=STAND_HEIGHT)
        generator = GaitGenerator(a1, GaitParams())
        eager, lazy = [], []
        for _ in range(ticks(0.5)):
            target = generator.step().q[0]
            eager.append(_readings(eager_backend.step(target)))
            lazy.append(lazy_backend.step(target))
        from_thread: dict[int, dict[str, np.ndarray]] = {}

        def read_in_thread() -> None:
            for k in range(0, len(lazy), 5):
                from_thread[k] = _readings(lazy[k])

        worker = threading.Thread(target=read_in_thread)
        worker.start()
        worker.join()
        for k, state in enumerate(lazy):
            got = from_thread.get(k) or _readings(state)
            for name, value in eager[k].items():
                np.testing.assert_array_equal(got[name], value, err_msg=f"{name}, tick {k}")
            # The pose the runner reads every tick, as floats: the same numbers.
            pose = (*eager[k]["base_position"].tolist(), *eager[k]["base_orientation"].tolist())
            assert state.base_pose_floats == pose, k
        # Converted once, then kept.
        assert lazy[-1].foot_velocity is lazy[-1].foot_velocity and lazy[-1].q is lazy[-1].q
        # A pickled state is a plain RobotState with every value (the UI process gets those).
        fresh = lazy_backend.step(target)
        expected = _readings(fresh)
        copy = pickle.loads(pickle.dumps(fresh))
        assert type(copy) is RobotState
        for name, value in _readings(copy).items():
            np.testing.assert_array_equal(value, expected[name], err_msg=name)
        replaced = dataclasses.replace(lazy[3], body_contact=True)
        np.testing.assert_array_equal(replaced.foot_velocity, eager[3]["foot_velocity"])
        assert replaced.base_pose_floats == lazy[3].base_pose_floats
        moved = dataclasses.replace(lazy[3], base_position=np.array([1.0, 2.0, 3.0]))
        assert moved.base_pose_floats[:3] == (1.0, 2.0, 3.0)  # from the new arrays
        np.testing.assert_array_equal(replaced.q, eager[3]["q"])
        assert replaced.body_contact
        # A recorded window converts in one pass: the same bits as each state's own values;
        # with a copy among the states (no readings), one by one, the same values too.
        for states, first in ((lazy, 0), ([replaced, *lazy[4:9]], 3)):
            rows = measured_rows(states)
            expected = eager[first : first + len(states)]
            power = [(e["joint_torque"] * e["joint_velocity"]).ravel() for e in expected]
            np.testing.assert_array_equal(rows.joint_power, power)
            for name in ("foot_contact", "foot_velocity"):
                np.testing.assert_array_equal(getattr(rows, name), [e[name] for e in expected])
        assert np.abs(np.array([e["foot_velocity"] for e in eager])).max() > 0.1  # feet moved
        assert any(e["foot_contact"].any() for e in eager) and not all(
            e["foot_contact"].all() for e in eager
        )  # contacts change along the trot


def test_a_state_built_from_readings_has_every_field(sim: PyBulletBackend, a1: RobotModel):
    """The conversion bypasses the dataclass __init__: every field of RobotState is still
    there, stored, converted on demand or (the same for every simulated state) the class's."""
    from gaitlab.backends.pybullet_state import PyBulletState

    sim.reset(stance(a1, STAND_HEIGHT), base_height=STAND_HEIGHT)
    state = sim.step(stance(a1, STAND_HEIGHT))
    assert isinstance(state, PyBulletState)
    names = {f.name for f in dataclasses.fields(RobotState)}
    lazy, constant = PyBulletState.lazy_fields, PyBulletState.constant_fields
    assert lazy <= names and constant <= names and not lazy & constant
    for name in names - lazy - constant:
        assert name in vars(state), name
    assert state.orientation_valid is True
    assert state.battery_voltage is None and state.faults == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.q = np.zeros((4, 3))  # type: ignore[misc]


def test_feet_slip_on_ice_not_on_ground(a1: RobotModel):
    """foot_slip is the contact feet's speed: small on normal ground, large on a slick one."""
    from gaitlab.app.quality import QualityRecorder
    from gaitlab.app.runner import Runner

    slip = {}
    for mu in (1.0, 0.05):
        backend = PyBulletBackend(a1, ground_friction=mu)
        try:
            runner = Runner(GaitGenerator(a1, GaitParams()), backend, stand_up_time=0.3)
            runner.run_for(1.2)
            recorder = QualityRecorder(CONTROL_RATE, seconds=1.5, mass=a1.mass)
            for _ in range(ticks(1.5)):
                recorder.add(runner.step())
            metrics = recorder.measure()
        finally:
            backend.close()
        assert metrics is not None and metrics.foot_slip is not None
        slip[mu] = metrics.foot_slip
        if mu == 1.0:
            assert 0.1 < metrics.cost_of_transport < 3.0
    assert slip[1.0] < 0.05
    assert slip[0.05] > 3 * slip[1.0]


def test_model_mass_is_the_urdf_total(a1: RobotModel):
    assert a1.mass == pytest.approx(12.458, abs=1e-3)  # pybullet_data a1.urdf: sum of links


def test_physics_timing_for_benchmarks_counts_only_the_steps(sim: PyBulletBackend, a1: RobotModel):
    """physics_timed times exactly the physics steps that step() runs inside the block, and
    step_physics_only(undo=True) returns its steps' time and leaves the world as it was (the
    benchmark's two baselines; saving and restoring the world cost more than a tenth of a
    block and are not in either)."""
    q = stance(a1, a1.nominal_body_height)
    sim.reset(q, base_height=a1.nominal_body_height)
    with sim.physics_timed() as physics:
        for _ in range(5):
            sim.step(q)
    assert physics.steps == 5 * sim.physics_substeps and physics.seconds > 0.0
    sim.step(q)  # outside the block: not counted
    assert physics.steps == 5 * sim.physics_substeps
    before = sim.step(q)
    elapsed = sim.step_physics_only(20, undo=True)
    assert elapsed > 0.0
    after = sim.step(q)
    assert after.t == pytest.approx(before.t + sim.dt)  # the bare steps were undone
