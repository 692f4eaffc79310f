"""The gait generator on real robot models: CPG + mapping + IK, batching, atomic updates."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError, ParameterError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator, GaitSample
from gaitlab.robot.presets import PresetLibrary


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


@pytest.mark.parametrize("robot", ["a1", "aliengo", "mini_cheetah"])
@pytest.mark.parametrize("preset", ["walk", "trot", "pace", "gallop"])
def test_bundled_presets_are_feasible_on_the_builtin_robots(robot, preset):
    model = load_robot(robot)
    gen = GaitGenerator(model, PresetLibrary().load(preset).params)
    for _ in range(150):
        s = gen.step()
        assert s.ok.all(), model.ik.solve(s.feet[0]).describe_failures()
    # The joint angles really put the feet where the mapping function asked.
    np.testing.assert_allclose(model.forward_kinematics(s.q[0]), s.feet[0], atol=1e-9)


def test_joint_targets_have_no_jumps_across_a_gait_switch(a1):
    gen = GaitGenerator(a1, GaitParams(gait="walk"))
    qs = [gen.step().q[0] for _ in range(300)]
    gen.set_params(GaitParams(gait="trot", stride_length=0.08))
    qs += [gen.step().q[0] for _ in range(600)]
    speed = np.abs(np.diff(np.array(qs), axis=0)) * 300  # rad/s per joint
    # Joint speeds stay inside the URDF's velocity limits, before, across and after the switch.
    assert (speed < a1.velocity_limits).all()
    assert speed[290:320].max() < 2 * speed[:290].max()  # the switch is not a jump


def test_set_params_is_atomic(a1):
    gen = GaitGenerator(a1, GaitParams())
    before = gen.params
    with pytest.raises(GaitlabError):
        gen.set_params(GaitParams(body_height=0.9))  # far beyond the A1's legs
    with pytest.raises(ParameterError):
        gen.set_params([GaitParams(), GaitParams()])  # wrong count
    assert gen.params == before
    gen.step()


def test_batch_matches_single_robots(a1):
    params = [
        GaitParams(gait=g, stride_length=0.04 + 0.01 * k)
        for k, g in enumerate(["walk", "trot", "pace"])
    ]
    batch = GaitGenerator(a1, params)
    singles = [GaitGenerator(a1, p) for p in params]
    for _ in range(40):
        b = batch.step()
        for k, g in enumerate(singles):
            s = g.step()
            np.testing.assert_allclose(b.feet[k], s.feet[0], atol=1e-9)
            np.testing.assert_allclose(b.q[k], s.q[0], atol=1e-7)


def test_preview_is_one_cycle_and_flags_unreachable_parts(a1):
    gen = GaitGenerator(a1, GaitParams(stride_length=0.06))
    prev = gen.preview_cycle(samples=64)
    assert prev.feet.shape == (64, 4, 3) and prev.ok.all()
    np.testing.assert_allclose(prev.feet[0], prev.feet[-1], atol=1e-12)  # closed loop
    gen.set_params(GaitParams(stride_length=0.3, stride_height=0.2))
    assert not gen.preview_cycle(samples=64).ok.all()


def test_unreachable_targets_are_flagged_not_clipped(a1):
    gen = GaitGenerator(a1, GaitParams(stride_length=0.3, stride_height=0.2, omega_sw=math.pi))
    flags = [gen.step() for _ in range(300)]
    assert any(not s.ok.all() for s in flags)
    assert all(np.isfinite(s.q).all() for s in flags)
    # The kernel's count of failed legs (what the runner tests each tick) matches the flags.
    assert all(s.failed_legs == np.count_nonzero(~(s.reachable & s.within_limits)) for s in flags)
    last = flags[-1]
    values = {field.name: getattr(last, field.name) for field in dataclasses.fields(GaitSample)}
    rebuilt = GaitSample(**{**values, "failed_legs": -1})
    assert rebuilt.failed_legs == flags[-1].failed_legs  # counted when not given


def _spec_values():
    from hypothesis import strategies as st

    from gaitlab.core.params import PARAM_SPECS

    values = {}
    for spec in PARAM_SPECS:
        if spec.name in ("gait", "phase_offsets"):
            continue
        if spec.kind == "float":
            low, high = spec.low, spec.high
            if spec.name == "body_height":
                low, high = 0.15, 0.35  # what the A1's legs can stand at
            values[spec.name] = st.floats(low, high, allow_nan=False)
        else:
            values[spec.name] = st.sampled_from(spec.choices)
    values["gait"] = st.sampled_from(["walk", "trot", "pace", "gallop"])
    return st.fixed_dictionaries(values).map(lambda d: GaitParams(**d))


def test_any_parameter_sequence_in_range_gives_finite_targets(a1):
    """Every output of the whole generator stays finite for parameters inside the ranges, even
    where the feet cannot reach (those are flagged)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    @settings(max_examples=25, deadline=None)
    @given(sequence=st.lists(_spec_values(), min_size=1, max_size=3))
    def check(sequence):
        gen = GaitGenerator(a1, sequence[0], initial="random", seed=1)
        for params in sequence:
            gen.set_params(params)
            for _ in range(40):
                s = gen.step()
                assert np.isfinite(s.phase).all() and np.isfinite(s.feet).all()
                assert np.isfinite(s.q).all()
                assert np.abs(gen.network.state).max() < 10

    check()


def test_a_tick_sample_is_a_complete_gait_sample_and_counts_its_substeps(a1):
    """The sample is built without the dataclass __init__ (one per control tick): it still
    has every field, compares equal to one built normally, and step() records the substeps the
    fused tick chose while sample() (no step) leaves them."""
    gen = GaitGenerator(a1, GaitParams(omega_sw=7.0 * np.pi, a=30.0))
    expected_substeps = gen.network.substeps_for(gen.dt, gen.prepared.cpg)
    sample = gen.step()
    values = {field.name: getattr(sample, field.name) for field in dataclasses.fields(GaitSample)}
    rebuilt = GaitSample(**values)
    assert all(np.array_equal(getattr(rebuilt, name), value) for name, value in values.items())
    assert rebuilt.t == sample.t and np.array_equal(rebuilt.ok, sample.ok)
    assert rebuilt.failed_legs == sample.failed_legs == 0
    copied = pickle.loads(pickle.dumps(sample))  # a plain GaitSample, every value filled in
    assert type(copied) is GaitSample and np.array_equal(copied.feet, sample.feet)
    assert gen.network.last_substeps == expected_substeps >= 1
    gen.network.last_substeps = -5
    gen.sample()
    assert gen.network.last_substeps == -5
    with pytest.raises(dataclasses.FrozenInstanceError):
        sample.t = 0.0  # type: ignore[misc]
