"""A picture of the running app, for the README: ``python -m gaitlab.app.web.screenshot OUT``.

It serves the default app (PyBullet, A1, trot) on a free port, opens it in headless Debian
chromium (:mod:`gaitlab.app.web.browser`), lets the robot walk for a few seconds and saves the
page as a PNG.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["capture", "main"]


def capture(page: Any, out: Path, *, settle: float = 2.0) -> Path:
    """Save a screenshot of ``page`` (a Playwright page showing the app) after ``settle`` s."""
    time.sleep(settle)
    page.screenshot(path=str(out))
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
        with headless_page(app) as page:
            capture(page, out, settle=6.0)
    finally:
        app.close()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
