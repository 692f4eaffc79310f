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

Files come from users and browsers, so reading is defensive:

- Only regular files are read (symlinks followed): the type is checked with ``stat`` before the
  file is opened, the file is opened non-blocking (a FIFO swapped in meanwhile cannot hang us)
  and checked again with ``fstat``; at most ``MAX_PRESET_BYTES + 1`` bytes are ever read, so a
  FIFO, ``/dev/zero`` or a huge file is refused at once.
- JSON nested deeper than ``MAX_PRESET_DEPTH``, integers longer than ``MAX_INT_DIGITS`` digits
  and numbers that overflow to infinity are refused with a :class:`PresetError` before any
  recursion limit, integer-size limit or float overflow can turn into a traceback.
- One bad file in the user folder never breaks a listing: :meth:`PresetLibrary.entries` reports
  it with its reason.

Saving without ``overwrite`` is an atomic "create, never overwrite" (the finished temporary file
is hard-linked to the name; see :mod:`gaitlab.atomicfile`): of two processes saving the same new
name, exactly one wins and the other gets :class:`PresetExistsError`. The user folder is created
when needed; a file path given to :func:`save_preset` must be in an existing directory.

Temporary files are named ``.<name>.json.<pid>.<random>.tmp``. One is stale (left by ``kill -9``
or a power cut) when the process that made it is gone, or when it has not changed for
``STALE_TEMP_SECONDS``; the library removes stale ones whenever it lists or saves. (A pid is only
meaningful on this machine: share a preset folder between hosts or containers and the age rule
is what protects a save in progress.)
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from gaitlab.atomicfile import OutputExistsError, atomic_write_text, describe_file_type
from gaitlab.core.params import PARAM_SPECS, SPEC_BY_NAME, GaitParams, params_from_display
from gaitlab.errors import OutputFileError, ParameterError, PresetError
from gaitlab.resources import bundled_dir

__all__ = [
    "PRESET_SCHEMA",
    "PRESET_VERSION",
    "Preset",
    "PresetEntry",
    "PresetExistsError",
    "PresetLibrary",
    "check_preset_name",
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
MAX_PRESET_DEPTH = 16
"""Deepest nesting of JSON arrays and objects accepted (a preset needs 3)."""
MAX_INT_DIGITS = 100
"""Longest integer literal accepted; longer ones are out of every parameter's range anyway."""
STALE_TEMP_SECONDS = 600.0
"""A temporary file in the user folder unchanged for this long [s] is left over from a crash."""

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""Used with ``fullmatch`` only (``$`` would accept a trailing newline)."""
_JSON_STRING_RE = re.compile(r'"(?:[^"\\]|\\.)*"')
_TEMP_TAIL_RE = re.compile(r"(?:(?P<pid>[0-9]+)\.)?[0-9a-z_]+\.tmp")
"""What follows ``.<name>.json.`` in a temporary name (the pid is missing in older ones)."""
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
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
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


def _parse_int(token: str) -> int:
    digits = len(token.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise PresetError(
            f"an integer with {digits} digits is out of range (at most {MAX_INT_DIGITS})"
        )
    return int(token)


def _parse_float(token: str) -> float:
    value = float(token)
    if not math.isfinite(value):
        shown = token if len(token) <= 24 else f"{token[:20]}..."
        raise PresetError(f"number {shown} is too large (values must be finite numbers)")
    return value


def _check_depth(text: str) -> None:
    """Refuse deep nesting before ``json`` recurses into it (brackets in strings don't count)."""
    depth = deepest = 0
    for char in _JSON_STRING_RE.sub('""', text):
        if char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    if deepest > MAX_PRESET_DEPTH:
        raise PresetError(
            f"JSON nested {deepest} levels deep (a preset has at most {MAX_PRESET_DEPTH})"
        )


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
        _check_depth(text)
        doc = json.loads(
            text, parse_constant=_reject_constant, parse_int=_parse_int, parse_float=_parse_float
        )
    except json.JSONDecodeError as exc:
        raise PresetError(f"{source}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except PresetError as exc:
        raise PresetError(f"{source}: {exc}") from None
    except RecursionError:  # a safety net: _check_depth keeps json far from the limit
        raise PresetError(f"{source}: JSON nested too deeply") from None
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
    return preset_from_json(_read_preset_file(path), source=str(path), name=path.stem)


def _not_regular(path: Path, mode: int) -> PresetError:
    return PresetError(
        f"{path}: cannot read ({describe_file_type(mode)}, not a regular preset file)"
    )


def _read_preset_file(path: Path) -> bytes:
    """At most ``MAX_PRESET_BYTES`` of a regular file; anything else is a PresetError."""
    try:
        if not stat.S_ISREG(mode := os.stat(path).st_mode):  # follows symlinks
            raise _not_regular(path, mode)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise PresetError(f"{path}: no such preset file") from None
    except OSError as exc:
        raise PresetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # swapped between stat and open
            raise _not_regular(path, st.st_mode)
        chunks: list[bytes] = []
        size = 0
        while size <= MAX_PRESET_BYTES:
            chunk = os.read(fd, MAX_PRESET_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise PresetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if size > MAX_PRESET_BYTES:
        raise PresetError(f"{path}: file too large for a preset (over {MAX_PRESET_BYTES} bytes)")
    return b"".join(chunks)


def save_preset(path: str | os.PathLike[str], preset: Preset, *, overwrite: bool = False) -> Path:
    """Write ``preset`` to ``path`` atomically (its directory must exist).

    Without ``overwrite`` the check that ``path`` is free and the creation are one atomic step.

    Raises:
        PresetExistsError: ``path`` exists and ``overwrite`` is False.
        PresetError: the file cannot be written (not a regular file, missing directory, ...).
    """
    return _save(Path(path), preset, overwrite=overwrite, create_parents=False)


def _save(path: Path, preset: Preset, *, overwrite: bool, create_parents: bool) -> Path:
    check_preset_name(preset.name)
    try:
        atomic_write_text(
            path, preset_to_json(preset), exclusive=not overwrite, create_parents=create_parents
        )
    except OutputExistsError:
        raise PresetExistsError(
            f"{path}: preset exists (save with overwrite to replace it)"
        ) from None
    except OutputFileError as exc:
        raise PresetError(str(exc)) from None
    return path


def user_preset_dir() -> Path:
    """The user's preset directory: ``$GAITLAB_PRESET_DIR``, else
    ``$XDG_DATA_HOME/gaitlab/presets`` (default ``~/.local/share/gaitlab/presets``)."""
    explicit = os.environ.get("GAITLAB_PRESET_DIR")
    if explicit:
        return Path(explicit).expanduser()
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data_home) / "gaitlab" / "presets"


PresetKind = Literal["bundled", "user"]


@dataclass(frozen=True)
class PresetEntry:
    """One line of a preset listing: a preset file and whether it loads."""

    name: str
    """Preset name (the file name without ``.json``)."""
    kind: PresetKind
    """"bundled" (read-only, shipped with gaitlab) or "user"."""
    path: Path
    """The file."""
    description: str = ""
    """The preset's description, if it loads."""
    error: str | None = None
    """Why the file does not load (one line), or None if it does."""


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` may still run (on doubt: yes, and the age rule decides)."""
    if pid <= 0:
        return False
    if pid == os.getpid() or os.name != "posix":  # on Windows os.kill(pid, 0) terminates it
        return True
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _remove_stale_temp_files(directory: Path) -> None:
    """Remove the temporary files of saves that died (``kill -9``, power cut) in ``directory``.

    Only names of the form ``.<preset name>.json.[<pid>.]<random>.tmp`` that are regular files
    are considered; one goes when its pid is dead or it has not changed for
    ``STALE_TEMP_SECONDS``. Best effort: a file that cannot be removed stays.
    """
    try:
        names = [
            p for p in directory.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")
        ]
    except OSError:
        return
    now = time.time()
    for path in names:
        stem, sep, tail = path.name[1:].rpartition(PRESET_SUFFIX + ".")
        match = _TEMP_TAIL_RE.fullmatch(tail)
        if not sep or match is None or not _NAME_RE.fullmatch(stem):
            continue
        try:
            st = path.lstat()
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode):
            continue
        pid = match.group("pid")
        dead = pid is not None and not _pid_alive(int(pid))
        if dead or now - st.st_mtime > STALE_TEMP_SECONDS:
            with contextlib.suppress(OSError):
                path.unlink()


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
        return sorted(
            p.stem for p in directory.glob(f"*{PRESET_SUFFIX}") if _NAME_RE.fullmatch(p.stem)
        )

    def bundled_names(self) -> list[str]:
        return self._names_in(self.bundled_dir)

    def user_names(self) -> list[str]:
        """The user's preset names (valid or not: see :meth:`entries`); also removes the
        temporary files of saves that died."""
        _remove_stale_temp_files(self.user_dir)
        bundled = set(self.bundled_names())
        return [n for n in self._names_in(self.user_dir) if n not in bundled]

    def names(self) -> list[str]:
        """Bundled names first (in Table order where they are Table 1 gaits), then the user's."""
        order = {"walk": 0, "trot": 1, "pace": 2, "gallop": 3}
        bundled = sorted(self.bundled_names(), key=lambda n: (order.get(n, 9), n))
        return bundled + self.user_names()

    def entries(self) -> list[PresetEntry]:
        """Every preset of :meth:`names`, loaded: a bad file is an entry with its ``error``."""
        entries = []
        for name in self.names():
            kind: PresetKind = "bundled" if self.is_bundled(name) else "user"
            path = self.path_of(name)
            try:
                entries.append(PresetEntry(name, kind, path, self.load(name).description))
            except PresetError as exc:
                entries.append(PresetEntry(name, kind, path, error=" ".join(str(exc).splitlines())))
        return entries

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
        if not os.path.lexists(path):  # a FIFO or a dangling link is reported by load_preset
            raise PresetError(f"unknown preset {name!r} (available: {', '.join(self.names())})")
        return load_preset(path)

    def exists(self, name: str) -> bool:
        return self.path_of(name).is_file()

    def save(self, preset: Preset, *, overwrite: bool = False) -> Path:
        """Save a user preset (the user folder is created if needed).

        Raises:
            PresetExistsError: it exists and not ``overwrite`` (checked atomically).
            PresetError: a bundled name, or the file cannot be written.
        """
        if self.is_bundled(preset.name):
            raise PresetError(f"{preset.name!r} is a bundled preset; save under another name")
        _remove_stale_temp_files(self.user_dir)
        path = self.user_dir / f"{check_preset_name(preset.name)}{PRESET_SUFFIX}"
        return _save(path, preset, overwrite=overwrite, create_parents=True)

    def resolve(self, name_or_path: str | os.PathLike[str]) -> Preset:
        """A preset by library name, or a path to a preset file."""
        text = os.fspath(name_or_path)
        if text.endswith(PRESET_SUFFIX) or os.sep in text:
            return load_preset(text)
        return self.load(text)
