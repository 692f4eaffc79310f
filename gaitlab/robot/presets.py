"""Presets: named parameter sets stored as small, human-editable JSON files.

A preset file looks like this (values in the units listed under "units", the same display units
as ``--set`` and the UI; keys left out take their defaults)::

    {
      "schema": "gaitlab-preset",
      "version": 1,
      "name": "trot",
      "description": "Trot with the Table 2 values of Danilov & Diane (2022).",
      "units": {"omega_sw": "rad/s", "stride_length": "m", "direction": "deg", ...},
      "params": {"gait": "trot", "omega_sw": 12.566370614359172, ...}
    }

Loading validates everything before anything is returned (unknown keys, wrong types, NaN, values
out of range and unit mismatches are rejected with the key named), so a failed load changes
nothing. Saving writes to a temporary file in the same directory and renames it over the target,
so a crash never leaves a half-written preset. ``save`` then ``load`` gives back identical
parameters, bit for bit.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gaitlab.atomicfile import atomic_write_text
from gaitlab.core.params import PARAM_SPECS, SPEC_BY_NAME, GaitParams, params_from_display
from gaitlab.errors import ParameterError, PresetError
from gaitlab.resources import bundled_dir

__all__ = [
    "PRESET_SCHEMA",
    "PRESET_VERSION",
    "Preset",
    "PresetExistsError",
    "PresetLibrary",
    "load_preset",
    "preset_from_json",
    "preset_to_json",
    "save_preset",
    "user_preset_dir",
]

PRESET_SCHEMA = "gaitlab-preset"
PRESET_VERSION = 1
PRESET_SUFFIX = ".json"
MAX_PRESET_BYTES = 64 * 1024
"""Larger files are rejected before parsing (uploads come from browsers)."""

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_TOP_KEYS = {"schema", "version", "name", "description", "units", "params"}


class PresetExistsError(PresetError):
    """Saving would overwrite an existing preset and ``overwrite`` was not given."""


@dataclass(frozen=True)
class Preset:
    """A named, validated parameter set."""

    name: str
    """Preset name (the file name without ``.json``)."""
    params: GaitParams
    """The parameters (SI units)."""
    description: str = ""
    """Free text shown in the UI."""
    source: str = ""
    """Where it was loaded from (a path, "upload", ...), for messages."""


def check_preset_name(name: str) -> str:
    """Return ``name`` if it is a valid preset name (letters, digits, ``_ . -``; max 64)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise PresetError(
            f"preset name {name!r}: use 1-64 letters, digits, '_', '.' or '-', "
            "starting with a letter or digit"
        )
    return name


def preset_to_json(preset: Preset) -> str:
    """The file text of ``preset`` (all parameters, display units, stable key order)."""
    display = preset.params.to_display()
    doc = {
        "schema": PRESET_SCHEMA,
        "version": PRESET_VERSION,
        "name": preset.name,
        "description": preset.description,
        "units": {s.name: s.shown_unit for s in PARAM_SPECS if s.shown_unit},
        "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in display.items()},
    }
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _reject_constant(token: str) -> Any:
    raise PresetError(f"{token} is not allowed in a preset (values must be finite numbers)")


def preset_from_json(
    text: str | bytes, *, source: str = "preset", name: str | None = None
) -> Preset:
    """Parse and validate preset text.

    Args:
        text: the file content.
        source: where it came from, used in error messages.
        name: fallback name when the file has none (e.g. the file stem).

    Raises:
        PresetError: with ``source`` and the offending key in the message.
    """
    if isinstance(text, bytes):
        if len(text) > MAX_PRESET_BYTES:
            raise PresetError(f"{source}: file too large ({len(text)} bytes) for a preset")
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError:
            raise PresetError(f"{source}: not a UTF-8 text file") from None
    if len(text) > MAX_PRESET_BYTES:
        raise PresetError(f"{source}: file too large for a preset")
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise PresetError(f"{source}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except PresetError as exc:
        raise PresetError(f"{source}: {exc}") from None
    try:
        return _preset_from_doc(doc, source=source, fallback_name=name)
    except ParameterError as exc:
        raise PresetError(f"{source}: params.{exc}") from None


def _preset_from_doc(doc: Any, *, source: str, fallback_name: str | None) -> Preset:
    if not isinstance(doc, dict):
        raise PresetError(f"{source}: expected a JSON object at the top level")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise PresetError(
            f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})"
        )
    if doc.get("schema") != PRESET_SCHEMA:
        raise PresetError(
            f"{source}: schema: expected {PRESET_SCHEMA!r}, got {doc.get('schema')!r}"
        )
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise PresetError(f"{source}: version: expected an integer, got {version!r}")
    if version > PRESET_VERSION:
        raise PresetError(
            f"{source}: version {version} was written by a newer gaitlab "
            f"(this one reads version {PRESET_VERSION})"
        )
    if version < 1:
        raise PresetError(f"{source}: version: {version} is not a valid version")
    name = doc.get("name", fallback_name)
    if name is None:
        raise PresetError(f"{source}: name: missing")
    try:
        check_preset_name(name)
    except PresetError as exc:
        raise PresetError(f"{source}: {exc}") from None
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise PresetError(f"{source}: description: expected a string")
    units = doc.get("units", {})
    if not isinstance(units, dict):
        raise PresetError(f"{source}: units: expected an object")
    for key, unit in units.items():
        spec = SPEC_BY_NAME.get(key)
        if spec is None:
            raise PresetError(f"{source}: units.{key}: unknown parameter")
        if unit != spec.shown_unit:
            raise PresetError(
                f"{source}: units.{key}: {unit!r} given, "
                f"but gaitlab reads {key} in {spec.shown_unit!r}"
            )
    values = doc.get("params")
    if not isinstance(values, dict):
        raise PresetError(f"{source}: params: expected an object of parameter values")
    params = params_from_display(values)
    return Preset(name=name, params=params, description=description, source=source)


def load_preset(path: str | os.PathLike[str]) -> Preset:
    """Load and validate a preset file.

    Raises:
        PresetError: the file is missing, unreadable or invalid (the path is in the message).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise PresetError(f"{path}: no such preset file") from None
    except OSError as exc:
        raise PresetError(f"{path}: cannot read ({exc.strerror})") from None
    return preset_from_json(data, source=str(path), name=path.stem)


def save_preset(path: str | os.PathLike[str], preset: Preset, *, overwrite: bool = False) -> Path:
    """Write ``preset`` to ``path`` atomically.

    Raises:
        PresetExistsError: ``path`` exists and ``overwrite`` is False.
        PresetError: the file cannot be written.
    """
    path = Path(path)
    check_preset_name(preset.name)
    if path.exists() and not overwrite:
        raise PresetExistsError(f"{path}: preset exists (save with overwrite to replace it)")
    try:
        atomic_write_text(path, preset_to_json(preset))
    except OSError as exc:
        raise PresetError(f"{path}: cannot write ({exc.strerror})") from None
    return path


def user_preset_dir() -> Path:
    """The user's preset directory: ``$GAITLAB_PRESET_DIR``, else
    ``$XDG_DATA_HOME/gaitlab/presets`` (default ``~/.local/share/gaitlab/presets``)."""
    explicit = os.environ.get("GAITLAB_PRESET_DIR")
    if explicit:
        return Path(explicit).expanduser()
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home) / "gaitlab" / "presets"


class PresetLibrary:
    """The bundled presets plus the user's own, by name.

    Bundled names are read-only: a user preset cannot take one (pick another name), so that
    "trot" always means the same thing.
    """

    def __init__(self, user_dir: Path | None = None, bundled: Path | None = None) -> None:
        self.bundled_dir = bundled if bundled is not None else bundled_dir("presets")
        self.user_dir = user_dir if user_dir is not None else user_preset_dir()

    def _names_in(self, directory: Path) -> list[str]:
        if not directory.is_dir():
            return []
        return sorted(p.stem for p in directory.glob(f"*{PRESET_SUFFIX}") if _NAME_RE.match(p.stem))

    def bundled_names(self) -> list[str]:
        return self._names_in(self.bundled_dir)

    def user_names(self) -> list[str]:
        bundled = set(self.bundled_names())
        return [n for n in self._names_in(self.user_dir) if n not in bundled]

    def names(self) -> list[str]:
        """Bundled names first (in Table order where they are Table 1 gaits), then the user's."""
        order = {"walk": 0, "trot": 1, "pace": 2, "gallop": 3}
        bundled = sorted(self.bundled_names(), key=lambda n: (order.get(n, 9), n))
        return bundled + self.user_names()

    def path_of(self, name: str) -> Path:
        check_preset_name(name)
        bundled = self.bundled_dir / f"{name}{PRESET_SUFFIX}"
        if bundled.is_file():
            return bundled
        return self.user_dir / f"{name}{PRESET_SUFFIX}"

    def is_bundled(self, name: str) -> bool:
        return (self.bundled_dir / f"{name}{PRESET_SUFFIX}").is_file()

    def load(self, name: str) -> Preset:
        path = self.path_of(name)
        if not path.is_file():
            raise PresetError(f"unknown preset {name!r} (available: {', '.join(self.names())})")
        return load_preset(path)

    def exists(self, name: str) -> bool:
        return self.path_of(name).is_file()

    def save(self, preset: Preset, *, overwrite: bool = False) -> Path:
        """Save a user preset. Raises PresetExistsError when it exists and not ``overwrite``."""
        if self.is_bundled(preset.name):
            raise PresetError(f"{preset.name!r} is a bundled preset; save under another name")
        return save_preset(
            self.user_dir / f"{preset.name}{PRESET_SUFFIX}", preset, overwrite=overwrite
        )

    def resolve(self, name_or_path: str | os.PathLike[str]) -> Preset:
        """A preset by library name, or a path to a preset file."""
        text = os.fspath(name_or_path)
        if text.endswith(PRESET_SUFFIX) or os.sep in text:
            return load_preset(text)
        return self.load(text)
