"""End to end in a real headless browser (Debian chromium driven by Playwright).

One app and one page for the module (software WebGL is slow: starting a page costs about 30 s);
rendering is paused while the tests touch the page (the status line stays live), and every wait
polls the server-side state or the page.

The backend is the kinematic one with a switch that tips the body over, so that the fall
detection (which runs only for backends with physics) can be seen on the page.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from fakes import TippingBackend

from gaitlab.app.runner import RunMode, Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.app.web.browser import CHROMIUM, headless_page
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary
from gaitlab.tune.executors import InlineExecutor

playwright = pytest.importorskip("playwright.sync_api")
if not os.path.exists(CHROMIUM):
    if os.environ.get("CI"):
        raise RuntimeError("CI must install Debian's chromium for the browser tests")
    pytest.skip("Debian chromium is not installed", allow_module_level=True)

TIMEOUT_MS = 60_000


WATCH_FOR_FALL = """() => {
  const seen = () => {
    if (window.__gaitlabFallenAt === undefined && document.body.innerText.includes("fallen"))
      window.__gaitlabFallenAt = Date.now();
  };
  new MutationObserver(seen).observe(document.body, {childList: true, subtree: true,
                                                     characterData: true});
}"""
"""Script: record in ``window.__gaitlabFallenAt`` when the page first shows "fallen"."""


def wait_for(condition, timeout=30.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), TippingBackend(model))
    library = PresetLibrary(user_dir=tmp_path_factory.mktemp("user_presets"))
    # Tuning episodes run in this process (one PyBullet), not in worker processes.
    app = GaitlabApp(
        runner, port=0, presets=library, tune_executor=lambda _workers: InlineExecutor()
    )
    # Software WebGL draws the robot's meshes and the grid at about 1 frame/s with both cores
    # busy, which slows every other step: only the test that looks at the 3D view shows them.
    app.scene.show_meshes(False)
    yield app
    app.close()


@pytest.fixture(scope="module")
def page(app):
    with headless_page(app, timeout=TIMEOUT_MS / 1000, accept_downloads=True) as page:
        wait_for(lambda: app.panel is not None, what="the page's own parameter widgets")
        page.wait_for_selector(f'[id="{uid(app.panel.handles["stride_length"])}"]')
        yield page


@contextlib.contextmanager
def meshes_shown(app):
    app.scene.show_meshes(True)
    try:
        yield
    finally:
        app.scene.show_meshes(False)


def uid(handle) -> str:
    return handle._impl.uuid


def open_tab(page, name):
    page.get_by_role("tab", name=name).click()


def box_input(page, handle):
    """The <input> of a text box (viser labels it, but gives the input no id)."""
    return page.locator(f'xpath=//label[@for="{uid(handle)}"]/ancestor::div[.//input][1]//input')


def test_page_loads_the_robot_is_drawn_and_the_status_line_is_in_view(app, page, tmp_path):
    """Also the README's picture: it comes from the same page (gaitlab.app.web.screenshot)."""
    from PIL import Image

    from gaitlab.app.web.screenshot import SOFTWARE_GL_NOTICE, capture

    frames = app.frames
    wait_for(lambda: app.frames > frames + 30, what="rendered frames")
    app.pause_rendering()  # the robot stands where the last frame put it: a still page
    shot = Path(os.environ.get("GAITLAB_SHOT_DIR", tmp_path)) / "page.png"
    # Software WebGL on a loaded machine can take many seconds to draw the meshes: poll.
    deadline = time.monotonic() + 90.0
    with meshes_shown(app):
        while True:
            capture(page, shot, settle=0.0)
            pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=int)
            scene = pixels[:, :850]  # left of the control panel
            dark = (scene.max(axis=-1) < 90).mean()  # the A1's dark body and legs
            if dark > 0.002 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
    assert dark > 0.002, f"only {dark:.4%} dark pixels: robot not drawn?"
    assert (np.abs(np.diff(scene, axis=1)).sum(axis=-1) > 30).mean() > 0.01  # not a blank page
    assert shot.stat().st_size > 20_000
    assert page.get_by_text(SOFTWARE_GL_NOTICE).count() == 0
    # The status line and its one button sit above the tabs, whichever tab is open.
    open_tab(page, "Presets")
    page.get_by_text("walking").first.wait_for()
    assert page.locator(f'button[id="{uid(app.action_button)}"]').inner_text() == "Pause"
    open_tab(page, "Gait")
    # viser's loose number box beside each slider is hidden; the strict box is shown.
    slider = uid(app.panel.handles["stride_length"])
    assert not page.locator(f'[id="{slider}"] ~ div input').is_visible()
    assert box_input(page, app.panel.boxes["stride_length"]).input_value() == repr(0.06)


PLOT_VIEWS = """() => Object.values((window.__viserTestpoints || {}).uplots || {})
.map(({chart}) => {
  const xs = chart.data[0];
  return {title: chart.root.querySelector(".u-title")?.textContent || "",
          view: [chart.scales.x.min, chart.scales.x.max], data: [xs[0], xs[xs.length - 1]]};
})"""
"""Script: each uPlot chart's title, x view and x data range (viser's own test hook)."""


def test_plots_on_a_tab_opened_later_show_their_newest_data(app, page):
    """The Status tab's plots get new data while the tab is not in view; opened later they must
    show it. viser 1.1 keeps a sliding plot's view relative to its data, and with the browser
    busy drawing the robot, a plot not drawn meanwhile showed a stale one-second window beside
    its data for good (gaitlab.app.web.plots; this test failed that way before the fix)."""
    app.resume_rendering()
    try:
        with meshes_shown(app):  # a busy browser: without the meshes the old plots were fine
            page.reload()  # a fresh page, on its first tab: the Status plots not drawn yet
            page.get_by_role("tab", name="Status").wait_for()
            wait_for(lambda: app.panel is not None, what="the page's own parameter widgets")
            frames = app.frames
            wait_for(lambda: app.frames > frames + 300, what="frames, the Status tab hidden")
            open_tab(page, "Status")

            def leg_plots_in_view():
                views = [v for v in page.evaluate(PLOT_VIEWS) if "per leg" in v["title"]]
                return len(views) == 2 and all(
                    v["view"][0] <= v["data"][0] + 0.1
                    and v["data"][1] <= v["view"][1] + 0.1
                    and v["data"][1] - v["data"][0] > 1.0
                    for v in views
                )

            wait_for(leg_plots_in_view, what="the leg plots showing their data")
    finally:
        app.pause_rendering()
        open_tab(page, "Gait")


TYPED_JUNK = (
    ("omega_sw", "1e9", "outside the allowed range"),
    ("stride_length", "0.1.2", "is not a number"),
    ("direction", "-1e9", "outside the allowed range"),
    ("stride_length", "abc", "is not a number"),
)
"""What viser's number box misread (19, 0.12, -19, empty): typed into the strict boxes."""


def test_typed_junk_changes_nothing_says_why_and_a_number_is_applied_exactly(app, page):
    app.pause_rendering()
    for name, typed, why in TYPED_JUNK:
        before = app.params
        box = app.panel.boxes[name]
        shown = box.value
        field = box_input(page, box)
        field.fill(typed)
        wait_for(lambda b=box, t=typed: b.value == t, what="the typed text at the server")
        field.press("Enter")
        wait_for(lambda w=why: w in app.last_error, what=f"refusal of {typed!r}")
        assert app.params == before and app.control.params == before
        wait_for(lambda f=field, v=shown: f.input_value() == v, what="the value in force shown")
    page.get_by_text("Refused, nothing changed").first.wait_for()
    field = box_input(page, app.panel.boxes["stride_length"])
    field.fill("0.0925")
    wait_for(lambda: app.panel.boxes["stride_length"].value == "0.0925", what="typed text")
    field.press("Enter")
    wait_for(lambda: app.params.stride_length == 0.0925, what="stride_length 0.0925")
    wait_for(lambda: app.control.latest.params.stride_length == 0.0925, what="runner")
    drawn = np.asarray(app.scene._trajectory.points)
    assert np.ptp(drawn[..., 0]) > 0.0925 + 0.3  # the segments sent to the page span the stride


def test_gait_dropdown_switches_the_gait(app, page):
    app.pause_rendering()
    page.locator(f'[id="{uid(app.panel.handles["gait"])}"]').click()
    page.get_by_role("option", name="walk", exact=True).click()
    wait_for(lambda: app.params.gait == "walk", what="gait walk")
    wait_for(lambda: app.control.latest.params.gait == "walk", what="runner gait walk")


def test_download_upload_round_trip_and_a_rejected_upload(app, page, tmp_path):
    app.pause_rendering()
    open_tab(page, "Presets")
    with page.expect_download() as download:
        page.locator(f'button[id="{uid(app.preset_form.download)}"]').click()
    path = tmp_path / "downloaded.json"
    download.value.save_as(str(path))
    saved = app.params
    doc = json.loads(path.read_text())
    assert doc["schema"] == "gaitlab-preset" and doc["params"]["stride_length"] == 0.0925

    app.change_params(app.lock.holder, stride_length=0.03, gait="trot")
    assert app.params != saved
    upload = page.locator(f'input[id="file_upload_{uid(app.preset_form.upload)}"]')
    upload.set_input_files(str(path))
    wait_for(lambda: app.params == saved, what="the uploaded preset")

    bad = tmp_path / "broken.json"
    bad.write_text(
        '{"schema": "gaitlab-preset", "version": 1, "params": {"stride_length": 7, "beta": 0}}'
    )
    upload.set_input_files(str(bad))
    page.get_by_text("Upload rejected").first.wait_for()
    assert app.params == saved
    text = page.content()
    assert "2 problems" in text and "stride_length" in text and "beta" in text
    # viser's own "File uploaded successfully" notice is closed: the rejection is the word.
    wait_for(
        lambda: page.get_by_text("File uploaded successfully").count() == 0,
        what="viser's upload notice closed",
    )


def test_a_fall_shows_in_the_status_line_with_the_reset_button(app, page):
    app.pause_rendering()
    open_tab(page, "Presets")  # the user is looking elsewhere
    # The page notes (wall clock, this machine) when the status line first says "fallen".
    page.evaluate(WATCH_FOR_FALL)
    app.control.runner.backend.tipped = True
    wait_for(lambda: app.control.latest.mode == RunMode.FALLEN, timeout=5.0, what="the fall")
    fell = time.time()
    page.get_by_text("fallen").first.wait_for()
    shown = page.evaluate("window.__gaitlabFallenAt") / 1000.0 - fell
    print(f"fall shown on the page {shown:.2f} s after the runner detected it")
    # The server posts the line on its next frame (33 ms); the page shows it within 1 s when the
    # machine is not starved. Measured 2.3 s with the load average at 11 on 2 cores (other
    # software-rendered browsers running), hence the margin: a page that never updates fails.
    assert shown < 10.0
    button = page.locator(f'button[id="{uid(app.action_button)}"]')
    wait_for(lambda: button.inner_text() == "Reset", what="the Reset button")
    app.control.runner.backend.tipped = False
    button.click()
    wait_for(lambda: app.control.latest.mode != RunMode.FALLEN, what="reset after the fall")
    wait_for(lambda: button.inner_text() == "Pause", what="the button back to Pause")


def test_a_tuning_run_shows_its_trials_and_the_best_is_applied(app, page):
    """The Tune tab: Start in the page, the trials and the best reach the page, "Try best"
    puts the best parameters in force."""
    tune = app.tune
    form = app.tune_forms[min(app.tune_forms)]  # the page's own form
    form.trials.value, form.seconds.value, form.seeds.value = "2", "1", "1"
    for name, box in form.tuned.items():
        box.value = name == "stride_length"
    form.ranges["stride_length"].value = "0.04:0.1"
    app.pause_rendering()
    open_tab(page, "Tune")
    page.get_by_role("button", name="Start tuning").click()
    wait_for(lambda: tune.tuning.snapshot().status == "done", timeout=180, what="the run")
    assert tune.tuning.snapshot().best is not None
    page.get_by_text("best", exact=True).first.wait_for(timeout=TIMEOUT_MS)  # the table
    page.get_by_role("button", name="Try best on the robot").click()
    wait_for(lambda: app.params == tune.tuning.snapshot().best_params, what="the best in force")
    page.get_by_text("The robot walks with the best parameters found.").wait_for()
