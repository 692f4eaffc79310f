"""Packaging: the wheel carries the bundled presets, and an installed wheel finds them."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "-w", str(out), "-q"],
        check=True,
    )  # fmt: skip
    (whl,) = out.glob("gaitlab-*.whl")
    return whl


def test_wheel_contains_presets_and_web_assets(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    for gait in ("walk", "trot", "pace", "gallop"):
        assert f"gaitlab/_bundled/presets/{gait}.json" in names
    assert any(n.startswith("gaitlab/_bundled/web_assets/") for n in names)
    assert "gaitlab/core/cpg.py" in names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "gaitlab = gaitlab.app.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def _venv_seeing_this_environment(venv: Path) -> Path:
    """A new venv whose own site-packages come first, then the packages of the environment
    running the tests (numpy, yourdfpy, ...), so the wheel installs with --no-deps and no
    network. ``--system-site-packages`` would not do: run from inside a virtual environment
    it exposes the base interpreter's packages, not that environment's."""
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    own = subprocess.run(
        [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    # Plain directories on sys.path, after the venv's own: their .pth files (such as the
    # editable install of this source tree) are not processed, so the wheel is what imports.
    outer = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    (Path(own) / "outer_environment.pth").write_text("\n".join(outer) + "\n")
    return py


def test_installed_wheel_finds_its_presets(wheel, tmp_path):
    venv = tmp_path / "venv"
    py = _venv_seeing_this_environment(venv)
    subprocess.run([py, "-m", "pip", "install", "--no-deps", "-q", str(wheel)], check=True)
    code = (
        "import gaitlab, gaitlab.resources as r; from gaitlab.robot.presets import PresetLibrary;"
        "print(gaitlab.__file__); print(r.bundled_dir('presets'));"
        "print(','.join(PresetLibrary().bundled_names()))"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [py, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path, env=env
    ).stdout.split("\n")
    assert out[0].startswith(str(venv)), "the wheel, not the source tree, must be imported"
    assert "_bundled" in out[1]
    assert out[2] == "gallop,pace,trot,walk"
