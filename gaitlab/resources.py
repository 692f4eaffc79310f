"""Where the bundled data lives: ``presets/`` and ``web_assets/``.

In a source checkout (and an editable install) they sit at the top of the repository; a wheel
carries them as package data in ``gaitlab/_bundled/`` (see ``pyproject.toml``). This module is
the one place that knows both.
"""

from __future__ import annotations

from pathlib import Path

from gaitlab.errors import GaitlabError

__all__ = ["bundled_dir"]

_PACKAGE_DIR = Path(__file__).resolve().parent
_KINDS = ("presets", "web_assets")


def bundled_dir(kind: str) -> Path:
    """Directory of the bundled ``kind`` ("presets" or "web_assets").

    Raises:
        GaitlabError: if the installation is missing the directory.
    """
    if kind not in _KINDS:
        raise GaitlabError(f"unknown bundled data kind {kind!r} (known: {', '.join(_KINDS)})")
    for candidate in (_PACKAGE_DIR / "_bundled" / kind, _PACKAGE_DIR.parent / kind):
        if candidate.is_dir():
            return candidate
    raise GaitlabError(f"bundled {kind} not found next to {_PACKAGE_DIR}: broken installation?")
