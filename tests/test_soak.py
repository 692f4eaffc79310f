"""`gaitlab soak` end to end, briefly: emulator process, armed trot, reloading browser."""

from __future__ import annotations

import math
import os

import pytest

from gaitlab.app.soak import run_soak
from gaitlab.app.web.browser import CHROMIUM
from gaitlab.errors import GaitlabError

pytest.importorskip("playwright.sync_api")


def test_soak_arguments_are_checked():
    with pytest.raises(GaitlabError, match="positive"):
        run_soak(minutes=0)


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium is not installed")
def test_a_short_soak_arms_trots_reloads_and_reports_its_figures():
    # Whether the link held is the figure the soak measures (goal 0 losses), not asserted
    # here: a loaded CI machine is not the robot's computer.
    figures = run_soak(minutes=0.25, reload_every=4.0)
    assert figures["soak_reloads"] >= 3
    for key in ("soak_link_losses", "soak_disarms", "rss_growth_mb", "thread_growth"):
        assert math.isfinite(figures[key]), key
    assert math.isfinite(figures["serial_rtt_ms_p99"])
