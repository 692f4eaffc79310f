"""Built-in robots (URDFs shipped with ``pybullet_data``) and loading robots by name or path."""

from __future__ import annotations

import os
import threading
from pathlib import Path

from gaitlab.errors import RobotModelError
from gaitlab.robot.model import RobotModel

__all__ = ["BUILTIN_ROBOTS", "DEFAULT_ROBOT", "resolve_robot", "load_robot"]

BUILTIN_ROBOTS: dict[str, str] = {
    "a1": "a1/a1.urdf",
    "aliengo": "aliengo/aliengo.urdf",
    "mini_cheetah": "mini_cheetah/mini_cheetah.urdf",
}
"""Built-in robot name -> URDF path relative to ``pybullet_data.getDataPath()``."""

DEFAULT_ROBOT = "a1"
"""The robot loaded when none is named."""

_CACHE_SIZE = 8
_cache: dict[tuple[str, int, str | None], RobotModel] = {}
_cache_lock = threading.Lock()


def _pybullet_data_dir() -> Path:
    try:
        import pybullet_data  # data-only module; pybullet itself is not imported
    except ImportError as exc:
        raise RobotModelError(
            "the built-in robots come from the pybullet_data package, which is not installed "
            "(pip install pybullet); pass a URDF file path instead"
        ) from exc
    return Path(pybullet_data.getDataPath())


def resolve_robot(name_or_path: str | os.PathLike[str]) -> Path:
    """The URDF file of a built-in robot name or of a file path.

    Args:
        name_or_path: a key of :data:`BUILTIN_ROBOTS` or a path to a URDF file.

    Raises:
        RobotModelError: neither a built-in name nor an existing file (the built-ins are listed).
    """
    text = os.fspath(name_or_path)
    if text in BUILTIN_ROBOTS:
        path = _pybullet_data_dir() / BUILTIN_ROBOTS[text]
        if not path.is_file():
            raise RobotModelError(f"built-in robot '{text}': URDF missing at {path}")
        return path.resolve()
    path = Path(text).expanduser()
    if path.is_file():
        return path.resolve()
    builtins = ", ".join(sorted(BUILTIN_ROBOTS))
    raise RobotModelError(
        f"unknown robot '{text}': not a built-in robot ({builtins}) and no such URDF file"
    )


def load_robot(name_or_path: str | os.PathLike[str] = DEFAULT_ROBOT) -> RobotModel:
    """Load a built-in robot or a URDF file; models are cached (they are immutable).

    The cache is keyed by the resolved path and the file's modification time, so an edited
    URDF is read again.

    Raises:
        RobotModelError: unknown name, missing file, or a URDF gaitlab cannot drive.
    """
    path = resolve_robot(name_or_path)
    text = os.fspath(name_or_path)
    name = text if text in BUILTIN_ROBOTS else None
    key = (str(path), path.stat().st_mtime_ns, name)
    with _cache_lock:
        model = _cache.get(key)
    if model is not None:
        return model
    model = RobotModel.from_urdf(path, name=name)
    with _cache_lock:
        if len(_cache) >= _CACHE_SIZE:
            _cache.pop(next(iter(_cache)))
        _cache[key] = model
    return model
