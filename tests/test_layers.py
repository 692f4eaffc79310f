"""The architecture: dependencies point one way (core -> robot -> backends -> app)."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("viser", "pybullet", "serial", "yourdfpy", "trimesh")


def _loaded_after(import_line: str) -> set[str]:
    code = f"import sys; {import_line}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_core_loads_no_robot_files_simulator_web_or_serial():
    loaded = _loaded_after("import gaitlab.core")
    assert not [m for m in HEAVY if m in loaded]


def test_robot_model_loads_no_simulator_web_or_serial():
    loaded = _loaded_after("import gaitlab.robot")
    assert not [m for m in ("viser", "pybullet", "serial") if m in loaded]
    assert "yourdfpy" in loaded
