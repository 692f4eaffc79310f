"""End to end in a real headless browser (Debian chromium driven by Playwright).

One app (kinematic backend) and one page for the module; rendering is paused while the tests
touch the page (software WebGL is slow), and every wait polls the server-side state.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from gaitlab.app.runner import Runner
from gaitlab.app.web import GaitlabApp
from gaitlab.app.web.browser import CHROMIUM, headless_page
from gaitlab.backends.kinematic import KinematicBackend
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.presets import PresetLibrary

playwright = pytest.importorskip("playwright.sync_api")
if not os.path.exists(CHROMIUM):
    if os.environ.get("CI"):
        raise RuntimeError("CI must install Debian's chromium for the browser tests")
    pytest.skip("Debian chromium is not installed", allow_module_level=True)

TIMEOUT_MS = 60_000


def wait_for(condition, timeout=30.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    model = load_robot("a1")
    runner = Runner(GaitGenerator(model), KinematicBackend(model))
    library = PresetLibrary(user_dir=tmp_path_factory.mktemp("user_presets"))
    app = GaitlabApp(runner, port=0, presets=library)
    yield app
    app.close()


@pytest.fixture(scope="module")
def page(app):
    with headless_page(app, timeout=TIMEOUT_MS / 1000, accept_downloads=True) as page:
        page.wait_for_selector(f'[id="{uid(app.panel.handles["stride_length"])}"]')
        yield page


def uid(handle) -> str:
    return handle._impl.uuid


def open_tab(page, name):
    page.get_by_role("tab", name=name).click()


def test_page_loads_and_the_robot_is_rendered(app, page, tmp_path):
    from PIL import Image

    frames = app.frames
    wait_for(lambda: app.frames > frames + 30, what="rendered frames")
    shot = Path(os.environ.get("GAITLAB_SHOT_DIR", tmp_path)) / "page.png"
    # Software WebGL on a loaded machine can take many seconds to draw the meshes: poll.
    deadline = time.monotonic() + 60.0
    while True:
        page.screenshot(path=str(shot))
        pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=int)
        scene = pixels[:, :850]  # left of the control panel
        dark = (scene.max(axis=-1) < 90).mean()  # the A1's dark body and legs (grid is lighter)
        if dark > 0.002 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    app.pause_rendering()
    assert dark > 0.002, f"only {dark:.4%} dark pixels: robot not drawn?"
    assert (np.abs(np.diff(scene, axis=1)).sum(axis=-1) > 30).mean() > 0.01  # not a blank page


def test_stride_length_slider_changes_the_server_and_the_drawn_trajectory(app, page):
    app.pause_rendering()
    before = app.scene.preview.feet.copy()
    box = page.locator(f'[id="{uid(app.panel.handles["stride_length"])}"] ~ div input')
    box.fill("0.09")
    box.press("Enter")
    wait_for(lambda: app.params.stride_length == pytest.approx(0.09), what="stride_length 0.09")
    wait_for(lambda: app.runner.latest.params.stride_length == pytest.approx(0.09), what="runner")
    after = app.scene.preview.feet
    assert np.ptp(after[..., 0], axis=0).max() > np.ptp(before[..., 0], axis=0).max() + 0.02
    drawn = np.asarray(app.scene._trajectory.points)
    assert np.ptp(drawn[..., 0]) > 0.09 + 0.3  # the segments sent to the page span the stride


def test_gait_dropdown_switches_the_gait(app, page):
    page.locator(f'[id="{uid(app.panel.handles["gait"])}"]').click()
    page.get_by_role("option", name="walk", exact=True).click()
    wait_for(lambda: app.params.gait == "walk", what="gait walk")
    wait_for(lambda: app.runner.latest.params.gait == "walk", what="runner gait walk")


def test_download_then_upload_round_trips(app, page, tmp_path):
    open_tab(page, "Presets")
    with page.expect_download() as download:
        page.locator(f'button[id="{uid(app._download_btn)}"]').click()
    path = tmp_path / "downloaded.json"
    download.value.save_as(str(path))
    saved = app.params
    doc = json.loads(path.read_text())
    assert doc["schema"] == "gaitlab-preset" and doc["params"]["stride_length"] == 0.09

    app.change_params(app.lock.holder, stride_length=0.03, gait="trot")
    assert app.params != saved
    page.locator(f'input[id="file_upload_{uid(app._upload_btn)}"]').set_input_files(str(path))
    wait_for(lambda: app.params == saved, what="the uploaded preset")


def test_invalid_upload_shows_an_error_and_changes_nothing(app, page, tmp_path):
    open_tab(page, "Presets")
    before = app.params
    bad = tmp_path / "broken.json"
    bad.write_text('{"schema": "gaitlab-preset", "version": 1, "params": {"stride_length": 7}}')
    page.locator(f'input[id="file_upload_{uid(app._upload_btn)}"]').set_input_files(str(bad))
    page.get_by_text("Upload rejected").first.wait_for()
    assert app.params == before
    assert "stride_length" in page.content()


def test_screenshot_for_the_readme_can_be_made(app, page, tmp_path):
    """The README's picture comes from the same page (see gaitlab.app.web.screenshot)."""
    from gaitlab.app.web.screenshot import capture

    open_tab(page, "Gait")
    app.resume_rendering()
    out = Path(tmp_path) / "shot.png"
    capture(page, out)
    assert out.stat().st_size > 20_000
