"""``gaitlab tune``: the search space, the objectives, robust episodes, the study (resume,
failures, Ctrl-C), the outputs, and the command line as a user runs it."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import signal
import subprocess
import sys
import time
import types

import pytest

from gaitlab.app.cli import main
from gaitlab.core.metrics import GaitMetrics
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.presets import PresetLibrary, load_preset
from gaitlab.tune import DEFAULT_SPACE, OBJECTIVES, TuneError, parse_objectives, parse_space
from gaitlab.tune.episode import FRICTION_SPREAD, BackendCache, EpisodeJob, episode_conditions
from gaitlab.tune.executors import InlineExecutor
from gaitlab.tune.objectives import ObjectiveUnavailable
from gaitlab.tune.progress import Progress
from gaitlab.tune.study import TuneConfig, counted, run_study

optuna = pytest.importorskip("optuna")
TrialState = optuna.trial.TrialState

NARROW = ("stride_length=0.05:0.07", "omega_sw=11:14")
"""A space around the Table 2 trot where nearly every gait walks."""


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


@pytest.fixture(scope="module")
def trot():
    return PresetLibrary().load("trot")


def config_for(a1, trot, *, space=NARROW, fixed=("beta", "stride_height", "body_height"), **kw):
    kw.setdefault("seconds", 1.0)
    kw.setdefault("seeds", 1)
    kw.setdefault("trials", 2)
    return TuneConfig(
        robot="a1",
        start=trot,
        objectives=kw.pop("objectives", (OBJECTIVES["speed"],)),
        space=parse_space(space, model=a1, fixed=fixed),
        **kw,
    )


class TwoAtOnce(InlineExecutor):
    """In-process, but asks the study for batches of two trials like a 2-worker pool."""

    @property
    def workers(self) -> int:
        return 2


def load_study(folder):
    return optuna.load_study(study_name="gaitlab-tune", storage=f"sqlite:///{folder / 'study.db'}")


def read_rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# -- the search space --------------------------------------------------------------------


def test_the_default_space_is_the_gait_shaping_parameters_within_what_the_robot_can_stand(a1):
    space = parse_space([], model=a1)
    assert space.names == DEFAULT_SPACE
    for d in space.dimensions:
        if d.name != "body_height":
            assert (d.low, d.high) == (d.spec.low, d.spec.high)
    h = space.dimensions[DEFAULT_SPACE.index("body_height")]
    # Both ends stand, and a little beyond each end does not (an independent check).
    a1.check_body_height(h.low)
    a1.check_body_height(h.high)
    for beyond in (h.low - 0.002, h.high + 0.002):
        with pytest.raises(GaitlabError):
            a1.check_body_height(beyond)


def test_space_narrows_adds_in_display_units_and_leaves_fixed_parameters_out(a1):
    space = parse_space(
        ["stride_length=0.03:0.12", "direction=-90:90"], model=a1, fixed=["stride_height"]
    )
    dims = {d.name: d for d in space.dimensions}
    assert "stride_height" not in dims
    assert (dims["stride_length"].low, dims["stride_length"].high) == (0.03, 0.12)
    assert dims["direction"].low == pytest.approx(-math.pi / 2)  # degrees in, radians inside
    assert dims["direction"].high == pytest.approx(math.pi / 2)


# -- objectives --------------------------------------------------------------------------


def metrics(**changes):
    base = dict(
        speed=(0.3, 0.1), commanded_speed=(0.3, 0.0), speed_error=0.1, speed_ratio=1.0,
        yaw_rate=0.2, yaw_rate_error=0.0, roll_rms=0.03, pitch_rms=0.04, height_rms=0.0,
        foot_slip=None, cost_of_transport=None, duty_factor=None, phase_error=0.0, fell=False,
        seconds=2.0,
    )  # fmt: skip
    base.update(changes)
    return GaitMetrics(**base)


def test_objectives_follow_their_definitions_on_constructed_metrics(trot):
    p = trot.params
    m = metrics()
    assert OBJECTIVES["speed"].value(m, p, 0.3) == pytest.approx(0.3)
    sideways = p.replace(direction=math.pi / 2)
    assert OBJECTIVES["speed"].value(m, sideways, 0.3) == pytest.approx(0.1)  # along psi
    # tracking at 0.4 m/s forward: |(0.3, 0.1) - (0.4, 0)|
    assert OBJECTIVES["tracking"].value(m, p, 0.4) == pytest.approx(math.hypot(0.1, 0.1))
    # turning left at r = 0.5 m: the yaw-rate error counts as r |w - v*/r|
    turning = p.replace(turn_direction=1, turn_radius=0.5)
    expected = math.hypot(0.1, 0.1) + 0.5 * abs(0.2 - 0.4 / 0.5)
    assert OBJECTIVES["tracking"].value(m, turning, 0.4) == pytest.approx(expected)
    # stability: RMS tilt, plus the relative shortfall below the target (1 rad per unit)
    assert OBJECTIVES["stability"].value(m, p, 0.3) == pytest.approx(0.05)
    assert OBJECTIVES["stability"].value(m, p, 0.6) == pytest.approx(0.05 + 0.5)
    with pytest.raises(ObjectiveUnavailable, match="not measured"):
        OBJECTIVES["efficiency"].value(m, p, 0.3)
    assert OBJECTIVES["efficiency"].value(metrics(cost_of_transport=0.7), p, 0.3) == 0.7


def test_objective_lists_parse_in_order_and_reject_unknown_names():
    assert [o.name for o in parse_objectives("speed, stability")] == ["speed", "stability"]
    for bad in ("nosuch", "speed,", "speed,speed"):
        with pytest.raises(TuneError):
            parse_objectives(bad)


# -- episodes ----------------------------------------------------------------------------


def test_episode_conditions_are_deterministic_and_vary_friction_within_20_percent():
    a, b = episode_conditions(7, 5), episode_conditions(7, 5)
    assert a == b
    assert episode_conditions(7, 3) == a[:3]  # more seeds keep the first episodes
    assert episode_conditions(8, 5) != a
    assert len({c.oscillator_seed for c in a}) == 5
    for c in a:
        assert abs(c.ground_friction / 0.8 - 1.0) <= FRICTION_SPREAD + 1e-12


def test_a_reused_backend_gives_the_same_episode_as_a_new_one(trot):
    [c0, c1] = episode_conditions(0, 2)
    job0 = EpisodeJob("a1", trot.params, 1.5, c0)
    job1 = EpisodeJob("a1", trot.params.replace(stride_length=0.08), 1.5, c1)
    reused, fresh = BackendCache(), BackendCache()
    try:
        first = reused.run(job0)
        reused.run(job1)  # another gait and friction in between
        again = reused.run(job0)
        new = fresh.run(job0)
    finally:
        reused.close()
        fresh.close()
    assert first.failure is None and first.metrics is not None
    assert again.metrics == first.metrics == new.metrics  # bit for bit


# -- the study ---------------------------------------------------------------------------


def test_a_failing_trial_is_recorded_and_the_run_goes_on(a1, trot, tmp_path):
    # Long strides at a tall stance: the feet cannot reach, every trial fails.
    config = config_for(
        a1, trot, space=("stride_length=0.25:0.3", "body_height=0.36:0.37"),
        fixed=("omega_sw", "beta", "stride_height"), trials=3,
    )  # fmt: skip
    with InlineExecutor() as executor:
        result = run_study(config, tmp_path, executor)
    trials = result.study.get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL] * 3
    assert result.best is None and not (tmp_path / "best.json").exists()
    rows = read_rows(tmp_path / "trials.csv")
    assert [r["state"] for r in rows] == ["FAIL"] * 3
    assert all("unreachable" in r["failure"] for r in rows)
    assert "No trial completed" in (tmp_path / "report.md").read_text()


def test_a_study_resumes_where_it_stopped(a1, trot, tmp_path):
    with InlineExecutor() as executor:
        first = run_study(config_for(a1, trot, trials=2), tmp_path, executor)
        baseline = first.study.user_attrs["gaitlab_baseline"]
        params_before = [t.params for t in first.study.get_trials()]
        second = run_study(config_for(a1, trot, trials=4), tmp_path, executor)
    trials = second.study.get_trials()
    assert [t.number for t in trials] == [0, 1, 2, 3]
    assert second.new_trials == 2
    assert [t.params for t in trials[:2]] == params_before
    assert all(t.params not in params_before for t in trials[2:])  # nothing repeated
    assert second.study.user_attrs["gaitlab_baseline"] == baseline  # not evaluated again
    assert len(read_rows(tmp_path / "trials.csv")) == 4
    # Other options on the same folder: refused, the study untouched.
    with pytest.raises(TuneError, match="other options"), InlineExecutor() as executor:
        run_study(config_for(a1, trot, trials=6, seconds=2.0), tmp_path, executor)
    assert len(load_study(tmp_path).trials) == 4


def test_the_same_seed_gives_the_same_study(a1, trot, tmp_path):
    config = config_for(a1, trot, trials=2)
    runs = []
    for name in ("a", "b"):
        with TwoAtOnce() as executor:
            study = run_study(config, tmp_path / name, executor).study
        runs.append([(t.params, t.values) for t in study.get_trials()])
    assert runs[0] == runs[1]
    with TwoAtOnce() as executor:
        other = run_study(dataclasses.replace(config, seed=5), tmp_path / "c", executor).study
    assert [t.params for t in other.get_trials()] != [p for p, _ in runs[0]]


def test_ctrl_c_leaves_a_consistent_study_and_the_best_so_far(a1, trot, tmp_path):
    def interrupt(trial):
        if trial.number == 2:  # the first of the second batch of two
            raise KeyboardInterrupt

    config = config_for(a1, trot, trials=6)
    with TwoAtOnce() as executor:
        result = run_study(config, tmp_path, executor, after_trial=interrupt)
    assert result.interrupted
    trials = result.study.get_trials()
    assert all(t.state in (TrialState.COMPLETE, TrialState.FAIL) for t in trials)  # none RUNNING
    assert trials[3].state == TrialState.FAIL and trials[3].user_attrs["gaitlab_interrupted"]
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.values[0])
    saved = load_preset(tmp_path / "best.json").params
    assert saved == config.space.apply(trot.params, best.params)
    assert len(read_rows(tmp_path / "trials.csv")) == len(trials)
    # Resuming finishes the budget; the interrupted trial does not count towards it.
    with TwoAtOnce() as executor:
        resumed = run_study(config, tmp_path, executor)
    numbers = [t.number for t in resumed.study.get_trials()]
    assert numbers == list(range(7)) and not resumed.interrupted


def test_ctrl_c_just_after_a_trial_is_told_keeps_that_trial_whole(a1, trot, tmp_path, monkeypatch):
    """Ctrl-C between optuna's tell and the run's own bookkeeping (a CI run hit this)."""
    real_tell = optuna.study.Study.tell

    def tell_then_interrupt(self, trial, *args, **kwargs):
        frozen = real_tell(self, trial, *args, **kwargs)
        if frozen.number == 2:
            raise KeyboardInterrupt
        return frozen

    monkeypatch.setattr(optuna.study.Study, "tell", tell_then_interrupt)
    config = config_for(a1, trot, trials=6)
    with TwoAtOnce() as executor:
        result = run_study(config, tmp_path, executor)
    assert result.interrupted
    trials = result.study.get_trials()
    assert len(trials) == 4 and all(t.state != TrialState.RUNNING for t in trials)
    assert "gaitlab_interrupted" not in trials[2].user_attrs  # its result is whole
    assert trials[2].user_attrs["gaitlab_outcome"] and counted(trials[2])
    assert trials[3].state == TrialState.FAIL
    assert trials[3].user_attrs["gaitlab_interrupted"]
    assert len(read_rows(tmp_path / "trials.csv")) == 4


def test_several_objectives_give_a_pareto_front_and_a_best_on_it(a1, trot, tmp_path):
    config = config_for(a1, trot, trials=4, objectives=parse_objectives("speed,stability"))
    with TwoAtOnce() as executor:
        result = run_study(config, tmp_path, executor)
    front = {t.number for t in result.study.best_trials}
    assert result.best is not None and result.best.number in front
    report = (tmp_path / "report.md").read_text()
    assert "## Pareto front" in report and (tmp_path / "pareto.png").is_file()


# -- the command line --------------------------------------------------------------------


BAD_INPUTS = [
    (["--objective", "speed", "--space", "nosuch=1:2"], "unknown parameter"),
    (["--objective", "speed", "--space", "stride_length=0.1:0.05"], "LO must be smaller"),
    (["--objective", "speed", "--space", "stride_length=0.1:0.1"], "LO must be smaller"),
    (["--objective", "speed", "--space", "stride_length=0:0.5"], "outside the range"),
    (["--objective", "speed", "--space", "stride_length=0.1"], "expected NAME=LO:HI"),
    (["--objective", "speed", "--space", "stride_length=a:b"], "must be numbers"),
    (["--objective", "speed", "--space", "gait=0:1"], "not a continuous parameter"),
    (["--objective", "speed", "--space", "body_height=0.05:0.3"], "stands only at"),
    (["--objective", "speed", "--set", "beta=2", "--space", "beta=1:2"], "also fixed"),
    (["--objective", "nosuch"], "unknown objective"),
    (["--objective", "speed", "--seconds", "0.5"], "--seconds"),
    (["--objective", "stability", "--target-speed", "-1"], "--target-speed"),
    (["--objective", "speed,stability", "--sampler", "cmaes"], "one objective"),
]


@pytest.mark.parametrize(("args", "message"), BAD_INPUTS, ids=[m for _, m in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert main(["tune", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gaitlab: error: ") and message in err
    assert not out.exists()


def test_ray_without_ray_installed_is_one_line_and_nothing_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    out = tmp_path / "out"
    assert main(["tune", "--objective", "speed", "--ray", "auto", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == 'gaitlab: error: --ray needs Ray: pip install "gaitlab[cluster]"\n'
    assert not out.exists()


def test_progress_is_rewritten_in_place_on_a_terminal_and_plain_lines_otherwise():
    best = types.SimpleNamespace(number=3, values=[0.4])
    speed = (OBJECTIVES["speed"],)
    plain = io.StringIO()
    progress = Progress(speed, stream=plain, clock=iter([0.0, 10.0, 20.0]).__next__)
    progress(1, 4, None, 0)
    progress(2, 4, best, 1)
    lines = plain.getvalue().splitlines()
    assert lines[0] == "tune: 1/4 trials, 0 failed, best none yet, ETA 30s"
    assert lines[1].startswith("tune: 2/4 trials, 1 failed, best speed 0.4 m/s (trial 3), ETA 20s")

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    progress = Progress(speed, stream=tty)
    progress(1, 2, None, 0)
    progress(2, 2, None, 0)
    progress.close()
    assert tty.getvalue().count("\r") == 2 and tty.getvalue().endswith("\n")


def test_importing_the_tuner_loads_neither_optuna_pybullet_nor_ray():
    code = (
        "import sys, gaitlab.tune, gaitlab.tune.cli; "
        "print([m for m in ('optuna', 'pybullet', 'ray') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def speed_of(params, seed, seeds=2):
    """Mean speed along the command over fresh episodes (conditions the tuner never saw)."""
    from gaitlab.tune.objectives import along_command

    cache = BackendCache()
    try:
        results = [
            cache.run(EpisodeJob("a1", params, 3.0, c)) for c in episode_conditions(seed, seeds)
        ]
    finally:
        cache.close()
    assert all(r.failure is None for r in results), [r.failure for r in results]
    return sum(along_command(r.metrics, params) for r in results) / len(results)


@pytest.mark.slow
def test_the_tuner_makes_the_trot_faster_on_a_small_budget(tmp_path, capsys, trot):
    out = tmp_path / "speed"
    args = [
        "tune", "--objective", "speed", "--preset", "trot", "--trials", "16",
        "--seconds", "3", "--seeds", "2", "--workers", "2", "--seed", "1",
        "--space", "stride_length=0.03:0.12", "--space", "omega_sw=6:20", "--out", str(out),
    ]  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "best trial" in captured.out
    best = load_preset(out / "best.json")  # a normal preset file
    assert PresetLibrary().resolve(str(out / "best.json")).params == best.params
    assert best.params.gait == "trot" and best.params != trot.params
    # Re-evaluated independently (other seeds and frictions), the tuned gait is faster.
    assert speed_of(best.params, seed=99) > speed_of(trot.params, seed=99)
    rows = read_rows(out / "trials.csv")
    assert [int(r["number"]) for r in rows] == list(range(16))
    assert (out / "objective.png").is_file() and (out / "importance.png").is_file()
    assert "## Parameter importances" in (out / "report.md").read_text()


@pytest.mark.slow
def test_sigint_to_a_running_tune_leaves_a_consistent_study_and_best_json(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "gaitlab.app.cli", "tune", "--objective", "speed",
        "--trials", "40", "--seconds", "1.5", "--seeds", "1", "--workers", "2",
        "--space", NARROW[0], "--space", NARROW[1], "--set", "beta=2",
        "--set", "stride_height=0.06", "--set", "body_height=0.27", "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out / "best.json").exists():
            time.sleep(0.2)
        assert (out / "best.json").exists()
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal does: the whole process group
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stdout
    study = load_study(out)
    states = {t.state for t in study.trials}
    assert states <= {TrialState.COMPLETE, TrialState.FAIL}
    assert 0 < len(study.trials) < 40
    best = max(
        (t for t in study.trials if t.state == TrialState.COMPLETE), key=lambda t: t.values[0]
    )
    assert load_preset(out / "best.json").params.stride_length == best.params["stride_length"]
    assert len(read_rows(out / "trials.csv")) == len(study.trials)


@pytest.mark.slow
def test_bench_tune_reports_throughput_scaling_and_overhead(a1):
    from gaitlab.tune import bench_tune

    figures = bench_tune(a1, quick=True)
    for key in ("tune_trials_per_min_w1", "tune_trials_per_min_w2", "tune_scaling"):
        assert figures[key] > 0
    assert math.isfinite(figures["tune_overhead_pct"])


@pytest.mark.slow
def test_the_ray_path_runs_the_same_trials(a1, trot, tmp_path):
    pytest.importorskip("ray")
    from gaitlab.tune.ray_backend import RayExecutor

    config = config_for(a1, trot, trials=2)
    executor = RayExecutor("auto", workers=2)
    try:
        result = run_study(config, tmp_path / "ray", executor)
    finally:
        executor.close()
    with TwoAtOnce() as inline:
        local = run_study(config, tmp_path / "local", inline)
    assert [t.state for t in result.study.trials] == [TrialState.COMPLETE] * 2
    # Same seeds, same batches, same episodes: the same numbers.
    assert [t.values for t in result.study.trials] == [t.values for t in local.study.trials]


def test_the_tune_command_is_listed_with_its_options(capsys):
    with pytest.raises(SystemExit):
        main(["tune", "--help"])
    text = capsys.readouterr().out
    for option in ("--objective", "--space", "--target-speed", "--ray", "--sampler", "--seeds"):
        assert option in text
    for name in OBJECTIVES:
        assert name in text


def test_a_worker_freezes_its_heap_after_its_first_episode():
    """An episode keeps every tick's snapshot until it is measured; in a worker process the
    heap built by the first episode (numba, PyBullet, the model) is then frozen, so that the
    full collections this growth triggers do not walk it (a worker is a process of its own:
    this runs in one)."""
    script = """
import gc
from gaitlab.robot.presets import PresetLibrary
from gaitlab.tune.episode import EpisodeJob, episode_conditions, evaluate_job

job = EpisodeJob("a1", PresetLibrary().load("trot").params, 0.6, episode_conditions(0, 1)[0])
before = gc.get_freeze_count()
first = evaluate_job(job)
frozen = gc.get_freeze_count()
second = evaluate_job(job)
print(before, frozen, gc.get_freeze_count(), first.metrics == second.metrics)
"""
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    before, frozen, later, same = done.stdout.split()
    assert int(before) == 0 and int(frozen) > 50_000
    assert int(later) <= int(frozen)  # once: frozen objects may still be freed, none added
    assert same == "True"  # the frozen worker measures the same episode alike
