"""The guided calibration's math (gaitlab.serial.calibration_flow): properties checked against
the mapping ``servo = direction * scale * (urdf - offset)`` written out, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from gaitlab.robot.catalog import load_robot
from gaitlab.serial.calibration import CalibrationError, default_calibration
from gaitlab.serial.calibration_flow import (
    DIRECTION_CHECK_MOVE,
    NEXT_STEP,
    CalibrationStep,
    check_jog,
    check_joint,
    check_move,
    direction_check_delta,
    flip_direction,
    jog_joint,
    rebase_pose,
    same_calibration,
    set_limit,
    set_zero,
)

KNEE = (1, 2)


@pytest.fixture(scope="module")
def base():
    return default_calibration(load_robot("a1"))


def servo(cal, q):
    """The documented mapping, written out (not the code under test)."""
    return cal.direction * cal.scale * (np.asarray(q) - cal.offset)


def random_calibration(base, rng):
    return base.replace(
        direction=rng.choice([-1.0, 1.0], size=(4, 3)),
        scale=rng.uniform(0.6, 1.3, size=(4, 3)),
        offset=rng.uniform(-0.3, 0.3, size=(4, 3)),
    )


def middle(cal):
    return 0.5 * (cal.lower + cal.upper)


def test_the_flow_is_a_table_ending_in_done():
    step, seen = CalibrationStep.ZERO, []
    while step is not CalibrationStep.DONE:
        seen.append(step)
        step = NEXT_STEP[step]
    assert seen == [CalibrationStep.ZERO, CalibrationStep.DIRECTION, CalibrationStep.LIMITS]
    assert NEXT_STEP[CalibrationStep.DONE] is CalibrationStep.DONE


@pytest.mark.parametrize(
    ("joint", "ref"),
    [((0, 1), 0.0), (KNEE, -1.2)],  # the URDF zero; a knee that cannot reach 0
)
def test_after_set_zero_the_same_servo_command_reads_the_reference(base, joint, ref):
    rng = np.random.default_rng(1)
    old = random_calibration(base, rng)
    q_cmd = middle(old) + rng.uniform(-0.1, 0.1, size=(4, 3))
    new = set_zero(old, joint, q_cmd, ref=ref)
    held_servo = servo(old, q_cmd)
    assert new.servo_to_urdf(held_servo)[joint] == pytest.approx(ref, abs=1e-12)
    assert new.offset[joint] == pytest.approx(old.offset[joint] + ref - q_cmd[joint], abs=1e-15)
    others = np.ones((4, 3), bool)
    others[joint] = False
    assert np.array_equal(new.offset[others], old.offset[others])
    # The rebased pose: the joint reads ref, the servo commands did not change.
    rebased = rebase_pose(old, new, q_cmd)
    assert rebased[joint] == pytest.approx(ref, abs=1e-12)
    assert np.allclose(servo(new, rebased), held_servo, rtol=0, atol=1e-12)


def test_rebase_leaves_every_servo_command_unchanged_for_random_calibrations(base):
    rng = np.random.default_rng(2)
    for _ in range(200):
        old, new = random_calibration(base, rng), random_calibration(base, rng)
        # A held pose that reads inside the new limits (the old reading may be anything).
        inside = middle(new) + rng.uniform(-0.05, 0.05, size=(4, 3))
        q_old = old.servo_to_urdf(servo(new, inside))
        q_new = rebase_pose(old, new, q_old)
        assert np.allclose(servo(new, q_new), servo(old, q_old), rtol=0, atol=1e-12)
        assert np.allclose(q_new, inside, rtol=0, atol=1e-12)


def test_rebase_keeps_joints_whose_mapping_did_not_change_exactly(base):
    q = middle(base) + 1e-3 * np.arange(12).reshape(4, 3)
    narrower = set_limit(base, (0, 0), "upper", q)
    assert np.array_equal(rebase_pose(base, narrower, q), q)


def test_a_change_whose_rebased_pose_leaves_the_limits_is_refused(base):
    q = middle(base)
    mirrored = flip_direction(base, (0, 0), pivot=q[0, 0] + 1.0)  # the pose reads q + 2 rad
    with pytest.raises(CalibrationError, match=r"RF abduction .*outside the limits"):
        rebase_pose(base, mirrored, q)


def test_flip_mirrors_about_the_pivot_and_is_its_own_inverse(base):
    rng = np.random.default_rng(3)
    old = random_calibration(base, rng)
    pivot = middle(old)[KNEE]
    flipped = flip_direction(old, KNEE, pivot=pivot)
    assert flipped.direction[KNEE] == -old.direction[KNEE]
    back = flip_direction(flipped, KNEE, pivot=pivot)
    assert np.array_equal(back.direction, old.direction)
    assert np.allclose(back.offset, old.offset, rtol=0, atol=1e-15)
    assert same_calibration(back.replace(offset=old.offset), old)
    q = middle(old) + 0.03
    rebased = rebase_pose(old, flipped, q)
    assert rebased[KNEE] == pytest.approx(2 * pivot - q[KNEE], abs=1e-12)  # mirrored
    assert np.allclose(servo(flipped, rebased), servo(old, q), rtol=0, atol=1e-12)
    # The servo angle that meant the pivot still does: a zero set before survives the flip.
    assert flipped.servo_to_urdf(servo(old, np.full((4, 3), pivot)))[KNEE] == pytest.approx(pivot)


def test_limits_narrow_but_never_widen(base):
    q = middle(base)
    q[KNEE] = base.upper[KNEE] - 0.2
    narrower = set_limit(base, KNEE, "upper", q)
    assert narrower.upper[KNEE] == q[KNEE] and narrower.lower[KNEE] == base.lower[KNEE]
    q[KNEE] = base.upper[KNEE] + 0.1
    with pytest.raises(CalibrationError, match="can only be narrowed"):
        set_limit(base, KNEE, "upper", q)
    q[KNEE] = base.lower[KNEE] - 0.1
    with pytest.raises(CalibrationError, match="can only be narrowed"):
        set_limit(base, KNEE, "lower", q)
    q[KNEE] = base.lower[KNEE]
    with pytest.raises(CalibrationError, match="crosses the lower"):
        set_limit(base, KNEE, "upper", q)
    q[KNEE] = base.rest[KNEE] - 0.01
    with pytest.raises(CalibrationError, match="rest"):
        set_limit(base, KNEE, "upper", q)


def test_bounded_moves(base):
    q = middle(base)
    jog = jog_joint(np.zeros((4, 3)), KNEE, 0.2, calibration=base, q_cmd=q, max_jog=0.3)
    assert jog[KNEE] == 0.2 and np.count_nonzero(jog) == 1
    with pytest.raises(CalibrationError, match="jog limit"):
        jog_joint(jog, KNEE, 0.2, calibration=base, q_cmd=q, max_jog=0.3)
    q[KNEE] = base.upper[KNEE] - 0.01
    with pytest.raises(CalibrationError, match="outside the limits"):
        check_move(base, q, KNEE, 0.05)
    assert direction_check_delta(base, q, KNEE) == -DIRECTION_CHECK_MOVE  # no room upwards
    assert direction_check_delta(base, middle(base), KNEE) == DIRECTION_CHECK_MOVE
    with pytest.raises(CalibrationError, match="at most 0.3"):
        check_jog(np.full((4, 3), 0.31), max_jog=0.3)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda c, q: set_zero(c, KNEE, q, ref=float("nan")), "reference angle: must be finite"),
        (lambda c, q: set_zero(c, KNEE, q, ref=9.0), "outside the limits"),
        (lambda c, q: set_zero(c, (4, 0), q), "leg 0..3"),
        (lambda c, q: set_zero(c, (0, 3), q), "leg 0..3"),
        (lambda c, q: set_zero(c, (0.0, 1), q), "leg 0..3"),
        (lambda c, q: set_zero(c, "knee", q), "expected \\(leg, joint\\)"),
        (lambda c, q: set_zero(c, KNEE, q[:2]), "shape \\(4, 3\\)"),
        (lambda c, q: set_zero(c, KNEE, q + np.inf), "finite"),
        (lambda c, q: flip_direction(c, KNEE, pivot=float("inf")), "pivot: must be finite"),
        (lambda c, q: flip_direction(c, KNEE, pivot=4.0), "wire range"),
        (lambda c, q: set_limit(c, KNEE, "middle", q), "'lower' or 'upper'"),
        (lambda c, q: check_move(c, q, KNEE, float("nan")), "move: must be finite"),
        (lambda c, q: check_jog(np.full((4, 3), np.nan), max_jog=0.3), "finite"),
        (lambda c, q: rebase_pose(c, c, np.full((4, 3), np.nan)), "finite"),
    ],
)
def test_bad_input_raises_a_clear_error_and_changes_nothing(base, call, message):
    before = base.to_json()
    q = middle(base)
    q_before = q.copy()
    with pytest.raises(CalibrationError, match=message):
        call(base, q)
    assert base.to_json() == before and np.array_equal(q, q_before)


def test_joints_are_checked():
    assert check_joint((3, 2)) == (3, 2)
    with pytest.raises(CalibrationError):
        check_joint((True, 0))
