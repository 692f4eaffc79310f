"""The JIT compiler of gaitlab's kernels: numba, its on-disk cache, and the explicit fallback.

The kernels of :mod:`gaitlab.core.kernels` are plain Python functions over arrays, written so that
numba compiles them (``@njit(cache=True)``). This module decides once per process how they run:

* **compiled** (the default): numba compiles each entry point for its one signature the first
  time :func:`ensure_compiled` is called (building a generator or a closed-form IK solver calls
  it), or loads it from the on-disk cache, then forbids further compilations: a call with other
  argument types raises instead of silently compiling a second, slower specialisation.
* **fallback**: when numba cannot be imported or ``GAITLAB_NO_JIT=1`` is set, the very same
  functions run as plain Python (the semantics of ``NUMBA_DISABLE_JIT``), with the same results,
  one to two orders of magnitude slower. The switch is logged once as a warning and reported by
  :func:`jit_status`; nothing falls back silently.

The cache. numba writes compiled code next to the source (``__pycache__``) when that directory is
writable, else under ``NUMBA_CACHE_DIR``. gaitlab installed read-only (a system site-packages, a
container image) would otherwise depend on numba's user-wide fallback, and fail to start where
that is not writable either. :func:`choose_cache_dir` picks the directory explicitly: the user's
``NUMBA_CACHE_DIR`` if set, else the in-tree ``__pycache__`` if writable, else
``$XDG_CACHE_HOME/gaitlab/numba`` (``~/.cache``), else a per-user directory in the temporary
directory; with none writable, caching is turned off with a warning (start-up then compiles,
it never fails). Inside it, the cache lives in ``numba-<digest of the kernel sources>``
(:func:`kernel_sources_digest`): numba checks a cached function against its own file only, and
would otherwise run stale code inlined from an edited module.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import threading
import time
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

__all__ = [
    "NO_JIT_ENV",
    "JitStatus",
    "choose_cache_dir",
    "ensure_compiled",
    "ensure_entry",
    "jit_status",
    "kernel",
    "kernel_sources_digest",
    "prange",
    "register_entry",
    "versioned_cache_dir",
]

log = logging.getLogger(__name__)

NO_JIT_ENV = "GAITLAB_NO_JIT"
"""Set to 1 to run the kernels as plain Python (debugging, or a platform without numba)."""

F = TypeVar("F", bound=Callable[..., Any])


def _load_numba() -> tuple[Any, str | None]:
    """numba, or None and the reason it is not used."""
    if os.environ.get(NO_JIT_ENV, "").strip() not in ("", "0"):
        return None, f"{NO_JIT_ENV}={os.environ[NO_JIT_ENV]} is set"
    try:
        import numba
    except Exception as exc:  # ImportError, or a broken llvmlite raising OSError
        return None, f"numba cannot be imported ({type(exc).__name__}: {exc})"
    return numba, None


def _writable_dir(path: Path) -> bool:
    """True when ``path`` is (or can be made) a directory we can create files in."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".gaitlab-write-test-"):
            pass
    except OSError:
        return False
    return True


def choose_cache_dir(
    source_dir: Path, environ: Mapping[str, str] = os.environ
) -> tuple[Path | None, str]:
    """The directory for numba's cache and why (see the module docstring).

    Returns ``(None, reason)`` when ``NUMBA_CACHE_DIR`` is set (numba then uses it as it stands)
    or when no candidate is writable (caching off).
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return None, f"NUMBA_CACHE_DIR={environ['NUMBA_CACHE_DIR']}"
    in_tree = source_dir / "__pycache__"
    if _writable_dir(in_tree):
        return in_tree, "beside the source"
    xdg = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    for candidate in (
        Path(xdg) / "gaitlab" / "numba",
        Path(tempfile.gettempdir()) / f"gaitlab-numba-{uid}",
    ):
        if _writable_dir(candidate):
            return candidate, f"{in_tree} is not writable"
    return None, "no writable cache directory"


SOURCES_STALE_AFTER_DAYS = 7.0
"""A cache directory of other kernel sources unused this long is removed at start-up."""


def kernel_sources_digest(source_dir: Path) -> str:
    """A digest of every module in ``source_dir`` (the kernels' package).

    numba validates a cached function against its own source file only, not against the
    functions it inlined from other modules: after an edit of ``fastmath.py`` the fused tick in
    ``kernels.py`` would load stale machine code. The cache therefore lives in a directory named
    after this digest, so that a change of any kernel source compiles everything afresh.
    """
    digest = hashlib.sha256()
    for path in sorted(source_dir.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def versioned_cache_dir(base: Path, digest: str, *, now: float | None = None) -> Path | None:
    """``base/numba-<digest>`` created (or None if it cannot be), marked as used now; sibling
    directories of other sources unused for :data:`SOURCES_STALE_AFTER_DAYS` are removed."""
    current = base / f"numba-{digest}"
    if not _writable_dir(current):
        return None
    now = time.time() if now is None else now
    os.utime(current, (now, now))
    for sibling in base.glob("numba-*"):
        try:
            stale = now - sibling.stat().st_mtime > SOURCES_STALE_AFTER_DAYS * 86400.0
        except OSError:
            continue
        if sibling != current and sibling.is_dir() and stale:
            shutil.rmtree(sibling, ignore_errors=True)
    return current


_numba, _fallback_reason = _load_numba()
_cache_enabled = True
_cache_note = ""
if _numba is not None:
    _source_dir = Path(__file__).resolve().parent
    _base, _cache_note = choose_cache_dir(_source_dir)
    if _base is None and os.environ.get("NUMBA_CACHE_DIR"):
        _base = Path(os.environ["NUMBA_CACHE_DIR"])
    _dir = None if _base is None else versioned_cache_dir(_base, kernel_sources_digest(_source_dir))
    if _dir is not None:
        # numba reads config.CACHE_DIR when a function is decorated: this runs before any is.
        _numba.config.CACHE_DIR = str(_dir)
        _cache_note = f"{_dir} ({_cache_note})"
    else:
        _cache_enabled = False
        log.warning("numba cache disabled (%s): the kernels compile at every start", _cache_note)
else:
    log.warning(
        "gaitlab kernels run as plain Python, much slower: %s; install numba>=0.59 for speed",
        _fallback_reason,
    )

prange: Callable[..., Any] = _numba.prange if _numba is not None else range
"""``numba.prange`` (a parallel loop in a ``parallel=True`` kernel), or ``range`` in fallback."""


def kernel(
    *, parallel: bool = False, inline: bool = False, name: str | None = None
) -> Callable[[F], F]:
    """Decorate a kernel function: ``numba.njit(cache=True)``, or the function itself in fallback.

    Compilation is lazy: a helper compiles with the entry point that calls it, an entry point
    when :func:`ensure_compiled` compiles its registered signature. ``name`` compiles a copy of
    the function under another name: numba names its cache files after the function, and two
    compilations of one function (serial and ``parallel``) would otherwise overwrite each
    other's cache entry.
    """

    def decorate(fn: F) -> F:
        if _numba is None:
            return fn
        if name is not None:
            copy = types.FunctionType(
                fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__
            )
            copy.__qualname__ = name
            copy.__doc__ = fn.__doc__
            fn = copy  # type: ignore[assignment]
        options: dict[str, Any] = {"cache": _cache_enabled, "error_model": "numpy"}
        if parallel:
            options["parallel"] = True
        if inline:
            options["inline"] = "always"
        try:
            return _numba.njit(**options)(fn)
        except RuntimeError as exc:  # "cannot cache function ...: no locator available"
            log.warning("numba cannot cache %s (%s): compiling at every start", fn.__name__, exc)
            options["cache"] = False
            return _numba.njit(**options)(fn)

    return decorate


@dataclass(frozen=True)
class JitStatus:
    """How the kernels run in this process."""

    compiled: bool
    """True: numba-compiled machine code; False: the plain-Python fallback."""
    reason: str
    """Why the fallback is in use, or where the cache lives."""
    compile_seconds: float | None
    """Time :func:`ensure_compiled` took (compiling cold, or loading from the cache) [s], or
    None before it ran."""
    numba_version: str | None


_entries: list[tuple[Any, Callable[[Any], Any]]] = []
_on_demand: dict[int, tuple[Any, Callable[[Any], Any]]] = {}
_compiled = False
_compile_seconds: float | None = None
_lock = threading.Lock()


def register_entry(
    dispatcher: Any, signature: Callable[[Any], Any], *, on_demand: bool = False
) -> None:
    """Register a kernel entry point and the one signature it is compiled for.

    ``signature(numba)`` builds the signature from the numba module (called only when numba is
    in use, so that the kernels' module imports without it). An ``on_demand`` entry is not
    compiled by :func:`ensure_compiled` but by :func:`ensure_entry` before its first use: the
    parallel tick, whose compilation takes longer than all the others together and which only
    large batches use.
    """
    if on_demand:
        _on_demand[id(dispatcher)] = (dispatcher, signature)
    else:
        _entries.append((dispatcher, signature))


def ensure_entry(dispatcher: Any) -> None:
    """Compile (or load from the cache) an ``on_demand`` entry point, once."""
    ensure_compiled()
    entry = _on_demand.get(id(dispatcher))
    if entry is None:
        return
    with _lock:
        if _on_demand.pop(id(dispatcher), None) is not None and _numba is not None:
            start = time.perf_counter()
            dispatcher.compile(entry[1](_numba))
            dispatcher.disable_compile()
            log.info("parallel kernel ready in %.1f s", time.perf_counter() - start)


def ensure_compiled() -> JitStatus:
    """Compile (or load from the cache) every registered entry point, once per process.

    Thread-safe and cheap after the first call. In fallback mode it does nothing.
    """
    global _compiled, _compile_seconds
    if not _compiled:
        with _lock:
            if not _compiled:
                start = time.perf_counter()
                if _numba is not None:
                    for dispatcher, signature in _entries:
                        dispatcher.compile(signature(_numba))
                        dispatcher.disable_compile()
                _compile_seconds = time.perf_counter() - start
                _compiled = True
    return jit_status()


def jit_status() -> JitStatus:
    """How the kernels run: compiled or fallback, and why."""
    return JitStatus(
        compiled=_numba is not None,
        reason=_fallback_reason or f"numba cache: {_cache_note or 'off'}",
        compile_seconds=_compile_seconds,
        numba_version=None if _numba is None else _numba.__version__,
    )
