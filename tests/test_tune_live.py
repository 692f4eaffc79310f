"""Tuning from the page: the background run (LiveTuning) and the Tune tab's wiring (the real
browser test, which starts a run, sees the trials arrive and applies the best, is in
tests/test_browser.py, sharing its page).

Episodes run in-process here (InlineExecutor) and are as short as the tuner allows (1 s of gait,
one episode per trial), so a run of a few trials takes seconds.
"""

from __future__ import annotations

import os
import time

import pytest
import viser_client

from gaitlab.app.runner import Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.errors import GaitlabError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary
from gaitlab.tune.executors import InlineExecutor
from gaitlab.tune.live import LiveTuning, page_workers
from gaitlab.tune.request import make_config

pytest.importorskip("pybullet")
pytest.importorskip("optuna")

SHORT = {"trials": 3, "seconds": 1.0, "seeds": 1}


def wait_for(condition, timeout=120.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


def small_config(a1, **changes):
    options = {**SHORT, **changes}
    start = PresetLibrary().load("trot")
    return make_config(
        robot="a1",
        model=a1,
        start=start,
        objective=options.pop("objective", "speed"),
        space=options.pop("space", ["stride_length=0.04:0.1"]),
        fixed=options.pop("fixed", ["omega_sw", "beta", "stride_height", "body_height"]),
        **options,
    )


def test_page_workers_leave_a_core_for_the_control_loop(monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert page_workers() == 1 and page_workers(8) == 1
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert page_workers() == 7 and page_workers(3) == 3 and page_workers(0) == 1


def test_a_run_in_the_background_reports_every_trial_and_the_best(a1):
    changes = []
    tuning = LiveTuning(
        make_executor=lambda _n: InlineExecutor(), on_change=lambda: changes.append(1)
    )
    config = small_config(a1)
    tuning.start(config)
    assert tuning.snapshot().active
    with pytest.raises(GaitlabError, match="stop it first"):
        tuning.start(config)
    assert tuning.join(120.0)
    state = tuning.snapshot()
    assert state.status == "done" and not state.active
    assert [r.number for r in state.rows] == [0, 1, 2]
    assert state.trials_done == 3 and state.baseline is not None
    assert state.best is not None and state.best.values is not None
    best_speed = max(r.values[0] for r in state.rows if r.values)
    assert state.best.values[0] == best_speed
    # The best parameters are the start with the tuned value put in, nothing else changed.
    assert state.best_params == config.start.params.replace(**state.best.params)
    assert len(changes) >= 4  # start, each trial, the end


def test_stop_ends_the_run_and_marks_it_stopped(a1):
    tuning = LiveTuning(make_executor=lambda _n: InlineExecutor())
    tuning.start(small_config(a1, trials=50))
    wait_for(lambda: tuning.snapshot().rows, what="a first trial")
    tuning.stop()
    assert tuning.join(60.0)
    state = tuning.snapshot()
    assert state.status == "stopped" and len(state.rows) < 50


# ------------------------------------------------------------------ the Tune tab's wiring


@pytest.fixture(scope="module")
def app(a1, tmp_path_factory):
    runner = Runner(GaitGenerator(a1), KinematicBackend(a1))
    library = PresetLibrary(user_dir=tmp_path_factory.mktemp("presets"))
    app = GaitlabApp(runner, port=0, presets=library, tune_executor=lambda _n: InlineExecutor())
    browser = viser_client.Browser(app)  # the form is each browser's own
    app.form = app.tune_forms[browser.client_id]
    app.browser_id = browser.client_id
    yield app
    browser.close()
    app.close()


def configure(panel, **values):
    panel.trials.value = str(values.get("trials", 2))
    panel.seconds.value = str(values.get("seconds", 1.0))
    panel.seeds.value = str(values.get("seeds", 1))
    panel.target_speed.value = "0.3"
    for name, box in panel.tuned.items():
        box.value = name == "stride_length"
    panel.ranges["stride_length"].value = values.get("range", "0.04:0.1")


@pytest.mark.parametrize(
    ("range_text", "message"),
    [
        ("0.1:0.04", "LO must be smaller"),
        ("abc", "expected NAME=LO:HI"),
        ("0:5", "outside the range"),
    ],
)
def test_a_bad_range_is_refused_and_nothing_starts(app, range_text, message):
    configure(app.form, range=range_text)
    app.tune.on_start(_event(client_id=app.browser_id), app.form)
    assert message in app.tune.result_md.content
    assert app.tune.tuning.snapshot().status in ("idle", "done", "stopped")


@pytest.mark.parametrize(
    ("box", "text", "message"),
    [
        ("trials", "1e9", "not a whole number in 1..1000"),
        ("trials", "2.5", "not a whole number"),
        ("seeds", "abc", "is not a number"),
        ("seconds", "0.1.2", "is not a number"),
        ("target_speed", "", "nothing typed"),
    ],
)
def test_a_number_that_is_not_exactly_typed_is_refused(app, box, text, message):
    configure(app.form)
    getattr(app.form, box).value = text
    app.tune.on_start(_event(client_id=app.browser_id), app.form)
    assert message in app.tune.result_md.content
    assert not app.tune.tuning.snapshot().active


def test_a_read_only_browser_cannot_start_and_sees_the_form_disabled(app):
    configure(app.form)
    if app.lock.holder is not None:  # the earlier tests' browser took control
        app.lock.release(app.lock.holder)
    assert app.lock.take(7)
    try:
        with pytest.raises(GaitlabError, match="read-only"):
            app.tune.start(app.browser_id, app.form)
        assert app.form.start_btn.disabled and app.form.trials.disabled
        assert all(box.disabled for box in app.form.tuned.values())
    finally:
        app.lock.release(7)
    assert not (app.form.start_btn.disabled or app.form.trials.disabled)


def test_the_tab_runs_tries_the_best_and_saves_it(app):
    configure(app.form)
    before = app.params
    with pytest.raises(GaitlabError, match="no complete trial"):
        app.tune.try_best(app.browser_id)
    app.tune.start(app.browser_id, app.form)
    assert app.tune.tuning.join(120.0)
    state = app.tune.tuning.snapshot()
    assert state.status == "done" and state.best_params is not None
    assert "| # | speed" in app.tune.table_md.content
    assert "done" in app.tune.status_md.content
    assert not app.form.try_btn.disabled and app.form.start_btn.disabled is False
    x, y, best = app.tune.plot.data
    assert list(x) == [r.number for r in state.rows] and best[-1] == max(v for v in y if v == v)

    applied = app.tune.try_best(app.browser_id)
    assert app.params == applied == state.best_params
    assert applied.gait == before.gait  # only the tuned parameter changed
    assert applied.replace(stride_length=before.stride_length) == before

    assert app.tune.save_best("tuned_trot") == "tuned_trot"
    assert app.presets.load("tuned_trot").params == applied
    with pytest.raises(GaitlabError, match="exists"):
        app.tune.save_best("tuned_trot")
    with pytest.raises(GaitlabError):
        app.tune.save_best("../escape")


class _event:  # what viser passes to a callback
    def __init__(self, client_id):
        self.client = type("Client", (), {"client_id": client_id})()
