"""``gaitlab soak``: the whole hardware path for minutes, as a user would leave it running.

The firmware emulator runs in its own process on a pseudo-terminal (a microcontroller is
another CPU); this process runs the serial backend, the 300 Hz control loop and the web app,
with one headless browser that reloads the page every ``reload_every`` seconds. The robot is
armed and trots throughout. Printed figures (JSON):

- ``soak_link_losses``: times the host declared the link lost (goal 0);
- ``soak_disarms``: times the robot was found disarmed after it had been armed (goal 0);
- ``rss_growth_mb``, ``thread_growth``: this process's resident memory and thread count at the
  end against after the warm-up (goal near 0);
- ``soak_reloads``, ``soak_minutes``, ``control_overrun_pct``, ``serial_rtt_ms_p99``.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

from gaitlab.errors import GaitlabError
from gaitlab.realtime import freeze_heap

__all__ = ["run_soak"]

WARMUP_S = 10.0
"""Stand-up, arming, the first page load: not counted in the growth figures."""


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def _wait(condition: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise GaitlabError(f"soak: timed out waiting for {what}")
        time.sleep(0.05)


def run_soak(
    *, robot: str = "a1", minutes: float = 10.0, reload_every: float = 30.0, preset: str = "trot"
) -> dict[str, float | int]:
    """Run the soak; return its figures.

    Raises:
        GaitlabError: the emulator, the link or the browser could not be started (a
            BackendError is one).
    """
    from gaitlab.app.control import ControlConfig, ControlProcess
    from gaitlab.app.web import GaitlabApp
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.presets import PresetLibrary
    from gaitlab.serial.process import emulator_process

    if not minutes > 0 or not reload_every > 0:
        raise GaitlabError("--minutes and --reload-every must be positive")
    model = load_robot(robot)
    params = PresetLibrary().resolve(preset).params
    with emulator_process(robot) as device:
        # As `gaitlab serve` runs it: the control loop and the link in their own process.
        control = ControlProcess(ControlConfig(robot, params, "serial", device=device), model)
        app = GaitlabApp(control.start(), port=0)
        try:
            if not control.wait_ready(120):
                raise GaitlabError("the control process did not start")
            freeze_heap()  # as `gaitlab serve` does
            control.watch()
            return _soak(app, minutes=minutes, reload_every=reload_every)
        finally:
            app.close()  # shuts the control process down (e-stop first)


def _soak(app: Any, *, minutes: float, reload_every: float) -> dict[str, float | int]:
    from gaitlab.app.web.browser import headless_page

    runner = app.control

    def status() -> Any:
        return runner.status

    _wait(lambda: status().link_ok, 10.0, "the serial link")
    runner.arm()
    _wait(lambda: status().armed, 10.0, "arming")
    runner.resume()
    armed_watch = {"disarms": 0, "stop": False}

    def watch() -> None:
        # Polls at 20 Hz: a disarm (link loss, watchdog) shows as armed -> not armed.
        was = True
        while not armed_watch["stop"]:
            now = status().armed
            if was and not now:
                armed_watch["disarms"] += 1
            was = now
            time.sleep(0.05)

    watcher = threading.Thread(target=watch, name="gaitlab-soak-watch", daemon=True)
    watcher.start()
    reloads = 0
    with headless_page(app) as page:
        time.sleep(min(WARMUP_S, 60.0 * minutes / 4))
        rss0, threads0 = _rss_mb(), threading.active_count()
        stats0 = dict(status().stats)
        snap0 = runner.latest
        end = time.monotonic() + 60.0 * minutes
        next_reload = time.monotonic() + reload_every
        while time.monotonic() < end:
            if time.monotonic() >= next_reload:
                page.reload()
                reloads += 1
                next_reload += reload_every
            time.sleep(0.2)
        rss1, threads1 = _rss_mb(), threading.active_count()
        stats1 = dict(status().stats)
        snap1 = runner.latest
    armed_watch["stop"] = True
    watcher.join(1.0)
    ticks = max(1, snap1.tick - snap0.tick)
    return {
        "soak_minutes": minutes,
        "soak_reloads": reloads,
        "soak_link_losses": int(stats1.get("link_losses", 0) - stats0.get("link_losses", 0)),
        "soak_disarms": armed_watch["disarms"],
        "soak_still_armed": int(status().armed),
        "rss_growth_mb": round(rss1 - rss0, 1),
        "thread_growth": threads1 - threads0,
        "control_overrun_pct": round(100.0 * (snap1.overruns - snap0.overruns) / ticks, 2),
        "serial_rtt_ms_p99": round(stats1.get("rtt_ms_p99", float("nan")), 2),
    }
