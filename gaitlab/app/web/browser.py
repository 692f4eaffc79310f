"""A headless browser on the app's page: Debian chromium driven by Playwright.

Used by the README screenshot, the UI benchmark and the end-to-end tests. Never run
``playwright install`` (it downloads a browser, which fails here): the system chromium is used.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Iterator
from typing import Any

from gaitlab.errors import GaitlabError

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "headless_page"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
"""Software WebGL (SwiftShader) in headless mode, with no calls to the outside."""


@contextlib.contextmanager
def headless_page(app: Any, *, timeout: float = 60.0, **context_options: Any) -> Iterator[Any]:
    """Open ``app.url`` in a fresh headless chromium profile; yield the Playwright page once
    the app has seen the browser connect."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise GaitlabError(
            "the headless browser needs playwright: pip install playwright"
        ) from None
    options = {"viewport": {"width": 1280, "height": 800}, **context_options}
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="gaitlab-chromium-"),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            **options,
        )
        try:
            context.set_default_timeout(timeout * 1000)
            page = context.new_page()
            page.goto(app.url)
            deadline = time.monotonic() + timeout
            while not app.server.get_clients():
                if time.monotonic() > deadline:
                    raise GaitlabError("the browser did not connect to the app")
                time.sleep(0.05)
            yield page
        finally:
            context.close()
