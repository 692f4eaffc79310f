"""The compiled kernels (gaitlab.core.kernels): compiled by default, batch = one by one, the
plain-Python fallback gives the same numbers, the fused feedback correction matches
FootCorrection.apply, the numeric-IK robots still walk, and the cache directory choice."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gaitlab.core import cpg_kernels, ik_kernels, jit, kernels
from gaitlab.core.cpg import HopfNetwork
from gaitlab.core.feedback import FootCorrection
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator

DT = 1.0 / 300.0


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


def random_params(rng: np.random.Generator, count: int) -> list[GaitParams]:
    """In-range parameter sets: every gait, sidewalk, turning both ways, body heights."""
    out = []
    for _ in range(count):
        out.append(
            GaitParams(
                gait=str(rng.choice(["walk", "trot", "pace", "gallop"])),
                omega_sw=float(rng.uniform(2.0, 7.0) * np.pi),
                beta=float(rng.uniform(0.8, 3.0)),
                alpha=float(rng.uniform(50.0, 150.0)),
                mu=float(rng.uniform(0.6, 1.5)),
                a=float(rng.uniform(20.0, 100.0)),
                eta=float(rng.uniform(0.2, 2.0)),
                stride_length=float(rng.uniform(0.0, 0.1)),
                stride_height=float(rng.uniform(0.0, 0.06)),
                direction=float(rng.uniform(-np.pi, np.pi)),
                turn_radius=float(rng.uniform(0.0, 2.0)),
                turn_direction=int(rng.choice([-1, 0, 1])),
                body_height=float(rng.uniform(0.24, 0.3)),
            )
        )
    return out


def kernel_inputs(model, count: int, seed: int) -> dict[str, np.ndarray]:
    """Random parameters, oscillator states, amplitudes and feedback corrections for N robots."""
    rng = np.random.default_rng(seed)
    gen = GaitGenerator(model, random_params(rng, count))
    prepared = gen.prepared
    correction = FootCorrection.build(
        rng.uniform(-0.1, 0.1, size=(count, 2)),
        rng.uniform(-0.5, 0.5, size=count),
        p_idle=prepared.trajectory.p_idle,
        stance_time=np.full(count, 0.25),
    )
    geometry, signs = model.ik.kernel_tables
    return {
        "z": HopfNetwork.random(rng, num_robots=count, scale=1.5).state,
        "cpg": prepared.cpg.table,
        "mapping": prepared.trajectory.table,
        "amplitude": rng.uniform(0.0, 1.0, size=count),
        "corr": np.concatenate([correction.level, correction.stride_delta.reshape(count, -1)], 1),
        "geo": geometry,
        "signs": signs,
    }


def run_tick(inputs: dict[str, np.ndarray], rows: slice, substeps: int, *, correct: bool):
    """The generator's tick kernel on the robots ``rows``: (z, out) after the tick; checks the
    failed legs it returns against the flags in ``out`` (a reduction over the parallel loop
    for large batches)."""
    z = np.array(inputs["z"][rows])  # a copy: the kernel advances it in place
    n = len(z)
    out = np.empty((n, 4, kernels.OUT_COLUMNS))
    used, failed = kernels.tick_kernel(n)(
        z,
        np.ascontiguousarray(inputs["cpg"][rows]),
        np.ascontiguousarray(inputs["mapping"][rows]),
        np.ascontiguousarray(inputs["amplitude"][rows]),
        np.ascontiguousarray(inputs["corr"][rows]),
        correct,
        correct,
        inputs["geo"],
        inputs["signs"],
        DT,
        substeps,
        True,
        out,
    )
    assert used == substeps
    reachable = out[..., kernels.OUT_RESIDUAL] < ik_kernels.REACH_TOLERANCE
    within = out[..., kernels.OUT_WITHIN] != 0.0
    assert set(np.unique(out[..., kernels.OUT_WITHIN])) <= {0.0, 1.0}
    assert failed == np.count_nonzero(~(reachable & within))
    return z, out


def test_the_compiled_kernels_are_the_ones_in_use(a1):
    """numba is a core dependency: no silent fallback to plain Python, and no second,
    silently compiled specialisation (a call with other argument types raises)."""
    status = jit.ensure_compiled()
    assert status.compiled, status.reason
    gen = GaitGenerator(a1, GaitParams())
    gen.step()
    for dispatcher in (kernels.generator_tick, ik_kernels.ik_solve, cpg_kernels.cpg_step):
        assert len(dispatcher.signatures) == 1  # compiled once, for its one signature
    with pytest.raises(TypeError):
        cpg_kernels.cpg_substeps(np.zeros((1, 4), dtype=np.complex64), gen.prepared.cpg.table, DT)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("correct", [False, True])
def test_a_batch_gives_exactly_its_robots_run_one_by_one(a1, seed, correct):
    """Random parameters and states for 300 robots (above the parallel threshold), one tick:
    each robot's phases, feet, joint angles and flags are those of that robot alone."""
    count = max(300, kernels.PARALLEL_MIN_ROBOTS + 1)
    inputs = kernel_inputs(a1, count, seed)
    substeps = int(cpg_kernels.cpg_substeps(inputs["z"], inputs["cpg"], DT))
    assert substeps > 1  # random states: the radial bound asks for several substeps
    z_batch, out_batch = run_tick(inputs, slice(None), substeps, correct=correct)
    for robot in range(0, count, 7):
        z, out = run_tick(inputs, slice(robot, robot + 1), substeps, correct=correct)
        np.testing.assert_allclose(z_batch[robot], z[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out_batch[robot], out[0], rtol=0, atol=1e-12)


def test_the_ik_reads_every_geometry_column_of_its_leg():
    """The IK reads a leg's geometry as a tuple built before its loop over robots: one entry
    per column, in order (a column added to the table must be added there too)."""
    geo = np.arange(4.0 * ik_kernels.IK_COLUMNS).reshape(4, ik_kernels.IK_COLUMNS)
    leg_geometry = getattr(ik_kernels._leg_geometry, "py_func", ik_kernels._leg_geometry)
    assert leg_geometry(geo, 2) == tuple(geo[2])


def test_the_fused_correction_is_foot_correction_apply(a1):
    """The feedback correction inside the kernel equals FootCorrection.apply on the mapping
    function's output (the feedback module's own definition)."""
    rng = np.random.default_rng(4)
    params = random_params(rng, 5)
    open_loop, corrected = GaitGenerator(a1, params), GaitGenerator(a1, params)
    amplitude = rng.uniform(0.2, 1.0, size=5)
    correction = FootCorrection.build(
        rng.uniform(-0.1, 0.1, size=(5, 2)),
        rng.uniform(-0.5, 0.5, size=5),
        p_idle=open_loop.prepared.trajectory.p_idle,
        stance_time=np.full(5, 0.25),
    )
    for gen in (open_loop, corrected):
        gen.set_amplitude(amplitude)
    corrected.set_correction(correction)
    for _ in range(20):
        plain, fused = open_loop.step(), corrected.step()
        expected = correction.apply(plain.feet, plain.phase, amplitude[:, None])
        np.testing.assert_allclose(fused.feet, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(fused.phase, plain.phase)
        ik = a1.ik.solve(expected)
        np.testing.assert_allclose(fused.q, ik.q, rtol=0, atol=1e-12)


def test_a_robot_with_numeric_ik_walks_through_the_same_kernel(tmp_path: Path):
    """A non-standard leg layout: the kernel runs CPG and mapping, the numeric solver the IK."""
    from test_robot_model import robot_urdf, write

    from gaitlab.core.kinematics import NumericLegIK
    from gaitlab.robot.model import RobotModel

    model = RobotModel.from_urdf(
        write(tmp_path, robot_urdf(pitch_axis="0 0.98 0.2", knee_rpy="0 0.3 0.1"))
    )
    assert isinstance(model.ik, NumericLegIK)
    height = model.nominal_body_height
    gen = GaitGenerator(model, GaitParams(body_height=height, stride_length=0.03))
    for _ in range(30):
        sample = gen.step()
    assert sample.reachable.all()
    assert sample.failed_legs == np.count_nonzero(~(sample.reachable & sample.within_limits))
    np.testing.assert_allclose(model.forward_kinematics(sample.q[0]), sample.feet[0], atol=1e-6)


_FALLBACK_SCRIPT = """
import json, sys
import numpy as np
from gaitlab.core import jit
from gaitlab.core.params import GaitParams
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
status = jit.ensure_compiled()
gen = GaitGenerator(load_robot("a1"), [GaitParams(gait=g) for g in ("walk", "trot", "gallop")],
                    initial="random", seed=3)
for _ in range(5):
    sample = gen.step()
print(json.dumps({"compiled": status.compiled, "reason": status.reason,
                  "q": sample.q.tolist(), "feet": sample.feet.tolist(),
                  "state": [[z.real, z.imag] for z in gen.network.state.ravel()]}))
"""


def _run_fallback_script(env: dict[str, str]) -> tuple[dict, str]:
    result = subprocess.run(
        [sys.executable, "-c", _FALLBACK_SCRIPT],
        capture_output=True,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
        timeout=600,
        check=True,
    )
    return json.loads(result.stdout.strip().splitlines()[-1]), result.stderr


def test_the_plain_python_fallback_is_announced_and_gives_the_same_results(a1):
    env = {**os.environ, jit.NO_JIT_ENV: "1"}
    doc, stderr = _run_fallback_script(env)
    assert doc["compiled"] is False and jit.NO_JIT_ENV in doc["reason"]
    assert "plain Python" in stderr  # logged, not silent
    gen = GaitGenerator(
        a1, [GaitParams(gait=g) for g in ("walk", "trot", "gallop")], initial="random", seed=3
    )
    for _ in range(5):
        sample = gen.step()
    np.testing.assert_allclose(sample.q, doc["q"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sample.feet, doc["feet"], rtol=0, atol=1e-12)
    state = np.array(doc["state"])
    np.testing.assert_allclose(gen.network.state.ravel().real, state[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(gen.network.state.ravel().imag, state[:, 1], rtol=0, atol=1e-12)


def test_the_cache_goes_beside_the_source_when_writable(tmp_path: Path):
    directory, why = jit.choose_cache_dir(tmp_path, environ={})
    assert directory == tmp_path / "__pycache__" and why == "beside the source"


def test_a_read_only_tree_moves_the_cache_to_the_user_cache(tmp_path: Path):
    """An unwritable __pycache__ (here a file in its place: root ignores permission bits)
    sends the cache to $XDG_CACHE_HOME/gaitlab/numba, then to the temporary directory."""
    source = tmp_path / "site-packages" / "gaitlab" / "core"
    source.mkdir(parents=True)
    (source / "__pycache__").write_text("not a directory")
    xdg = tmp_path / "xdg"
    directory, why = jit.choose_cache_dir(source, environ={"XDG_CACHE_HOME": str(xdg)})
    assert directory == xdg / "gaitlab" / "numba" and "not writable" in why
    blocked = tmp_path / "blocked"
    blocked.write_text("a file, so nothing can be created below it")
    directory, _ = jit.choose_cache_dir(source, environ={"XDG_CACHE_HOME": str(blocked)})
    assert directory is not None and directory.parent == Path(jit.tempfile.gettempdir())


def test_numba_cache_dir_set_by_the_user_is_respected(tmp_path: Path):
    directory, why = jit.choose_cache_dir(tmp_path, environ={"NUMBA_CACHE_DIR": "/x"})
    assert directory is None and "NUMBA_CACHE_DIR" in why


def _rotation_wxyz(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _turned(q: np.ndarray, omega: np.ndarray, eps: float) -> np.ndarray:
    """The w-x-y-z orientation q turned for eps seconds at the world angular velocity omega."""
    w, x, y, z = q
    ox, oy, oz = omega
    dq = 0.5 * np.array(
        [
            -ox * x - oy * y - oz * z,
            ox * w + oy * z - oz * y,
            oy * w + oz * x - ox * z,
            oz * w + ox * y - oy * x,
        ]
    )
    turned = q + eps * dq
    return turned / np.linalg.norm(turned)


def test_foot_point_velocities_is_the_motion_of_the_foot_point(a1):
    """The contact point velocity is the time derivative of that material point of the last
    link, the chain's forward kinematics (gaitlab.core.leg_chains) moved along the given joint
    rates and base velocities: central differences, random states of every leg."""
    from dataclasses import replace

    from gaitlab.core.leg_chains import forward_kinematics
    from gaitlab.core.leg_velocity import foot_point_velocities

    jit.ensure_entry(foot_point_velocities)

    chains = a1.chains
    radius = np.array([0.02, 0.025, 0.0, 0.03])
    rng = np.random.default_rng(3)
    eps = 1e-6
    states = []
    for _ in range(5):
        q = rng.uniform(chains.lower, chains.upper)
        qd = rng.normal(0.0, 5.0, (4, 3))
        wxyz = rng.normal(size=4)
        wxyz /= np.linalg.norm(wxyz)
        base = np.concatenate([rng.normal(size=3), wxyz, rng.normal(size=3), rng.normal(size=3)])
        states.append((np.stack([q, qd, np.zeros((4, 3))]), base))
    batch = np.empty((5, 4, 3))  # the five states in one call
    foot_point_velocities(
        np.array([joints for joints, _ in states]),
        np.array([base for _, base in states]),
        np.ascontiguousarray(chains.joint_origins),
        np.ascontiguousarray(chains.joint_axes),
        np.ascontiguousarray(chains.foot_offset),
        radius,
        batch,
    )
    for (joints, base), got in zip(states, batch, strict=True):
        q, qd, wxyz = joints[0], joints[1], base[3:7]
        # The point in the last joint's frame: the foot centre, lowered by the radius along
        # world z at this instant (the last frame's axes from FK of unit offsets).
        body = _rotation_wxyz(wxyz)
        origin = forward_kinematics(replace(chains, foot_offset=np.zeros((4, 3))), q)
        last = np.stack(
            [
                forward_kinematics(replace(chains, foot_offset=np.tile(e, (4, 1))), q) - origin
                for e in np.eye(3)
            ],
            axis=-1,
        )  # (4, 3, 3): the last frame's rotation in the body frame
        drop = np.einsum("lji,j->li", last, body.T @ np.array([0.0, 0.0, -1.0])) * radius[:, None]
        point = replace(chains, foot_offset=chains.foot_offset + drop)

        def position(s: float, point=point, q=q, qd=qd, base=base) -> np.ndarray:
            rotation = _rotation_wxyz(_turned(base[3:7], base[10:13], s))
            feet = forward_kinematics(point, q + s * qd)
            return base[0:3] + s * base[7:10] + feet @ rotation.T

        expected = (position(eps) - position(-eps)) / (2 * eps)
        np.testing.assert_allclose(got, expected, atol=1e-6)
        assert np.abs(expected).max() > 1.0  # the points move: not a trivial zero


def test_the_cache_directory_follows_every_kernel_source(tmp_path: Path):
    """numba checks a cached function against its own file only: the cache directory is named
    after all the kernel sources, so editing an inlined helper's module starts afresh."""
    source = tmp_path / "core"
    source.mkdir()
    (source / "kernels.py").write_text("def tick(): return helper()\n")
    (source / "fastmath.py").write_text("def helper(): return 1\n")
    before = jit.kernel_sources_digest(source)
    assert jit.kernel_sources_digest(source) == before
    (source / "fastmath.py").write_text("def helper(): return 2\n")
    assert jit.kernel_sources_digest(source) != before


def test_cache_directories_of_old_sources_are_pruned_when_stale(tmp_path: Path):
    (tmp_path / "numba-notes.txt").write_text("a file is never removed")
    day = 86400.0
    now = 1_000_000_000.0
    old = jit.versioned_cache_dir(tmp_path, "old", now=now)
    recent = jit.versioned_cache_dir(tmp_path, "recent", now=now + 6 * day)
    assert old is not None and recent is not None
    current = jit.versioned_cache_dir(tmp_path, "new", now=now + 7.5 * day)
    assert current == tmp_path / "numba-new" and current.is_dir()
    assert not old.exists()  # unused for 7.5 days
    assert recent.exists()  # used 1.5 days ago
    assert (tmp_path / "numba-notes.txt").exists()
