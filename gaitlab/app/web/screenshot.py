"""A picture of the running app, for the README: ``python -m gaitlab.app.web.screenshot OUT``.

It serves the default app (PyBullet, A1, trot) on a free port, opens it in headless Debian
chromium (:mod:`gaitlab.app.web.browser`), opens the Status tab (its live plots), dismisses
viser's "Software WebGL rendering detected" notice (the headless browser renders in software),
lets the robot walk for a few seconds and saves the page as a PNG.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["capture", "dismiss_notices", "main"]

WALK_SECONDS = 12.0
"""How long the robot walks before the picture is taken [s]."""


SOFTWARE_GL_NOTICE = "Software WebGL rendering detected"
"""Title of the notice viser shows in a browser without GPU rendering (its id:
``webgl-software-rendering``, in viser's ``BrowserWarning.tsx``)."""


_CLOSE_NOTICE = """(title) => {
  let closed = 0;
  for (const note of document.querySelectorAll(".mantine-Notification-root")) {
    if (!note.innerText.includes(title)) continue;
    const close = note.querySelector("button");
    if (close) { close.click(); closed += 1; }
  }
  return closed;
}"""


def dismiss_notices(page: Any, *, timeout: float = 30.0) -> None:
    """Close viser's software-rendering notice if it is shown (it does not close by itself).

    Its close button is clicked from inside the page: on a busy software-rendered page,
    Playwright's own click waits for the element to be "stable" and can time out."""
    deadline = time.monotonic() + timeout
    while page.evaluate(_CLOSE_NOTICE, SOFTWARE_GL_NOTICE) and time.monotonic() < deadline:
        time.sleep(0.5)


def capture(page: Any, out: Path, *, settle: float = 2.0) -> Path:
    """Save a screenshot of ``page`` (a Playwright page showing the app) after ``settle`` s,
    without viser's software-rendering notice."""
    dismiss_notices(page)
    time.sleep(settle)
    page.screenshot(path=str(out), timeout=180_000)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else "screenshot.png")
    from gaitlab.app.runner import Runner
    from gaitlab.app.web import GaitlabApp
    from gaitlab.app.web.browser import headless_page
    from gaitlab.backends.pybullet_backend import PyBulletBackend
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.generator import GaitGenerator
    from gaitlab.robot.presets import PresetLibrary

    model = load_robot("a1")
    params = PresetLibrary().load("trot").params
    app = GaitlabApp(Runner(GaitGenerator(model, params), PyBulletBackend(model)), port=0)
    try:
        with headless_page(app, timeout=120.0) as page:
            walk_until = time.monotonic() + WALK_SECONDS
            while time.monotonic() < walk_until:  # trails, path and plot history build up
                time.sleep(0.5)
            # A still page for the clicks (software WebGL keeps a live page too busy for them);
            # the picture is the last rendered frame.
            app.pause_rendering()
            page.get_by_role("tab", name="Status").click()
            # Render again briefly, so that the Status tab, the plots and the status line above
            # the tabs all show the same moment (the line keeps updating while rendering pauses).
            app.resume_rendering()
            time.sleep(3.0)
            app.pause_rendering()
            capture(page, out, settle=3.0)
    finally:
        app.close()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
