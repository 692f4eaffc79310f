"""Atomic file writes: a crash or a full disk never leaves a half-written file behind.

Every file gaitlab writes (``trace --out``, presets, calibrations, experiment results) goes
through :func:`atomic_writer`: the data goes to a temporary file in the target's directory, is
fsynced, and is renamed over the target, so readers see either the old or the new file. The rules:

- **Regular files only.** A device node, FIFO or socket at the target is refused
  (:class:`~gaitlab.errors.OutputFileError`), never replaced by a file and never opened, so
  ``--out /dev/full`` neither hangs nor swaps the device for a file. A directory is refused too.
- **Symlinks are followed.** The link is resolved and its target is written atomically: the
  temporary file goes into the target's directory and is renamed over the target, so the link
  stays a link (as ``cp`` or a shell ``>`` would). A dangling link creates its target, provided
  the target's directory exists.
- **Missing directories are not created** unless the caller asks (``create_parents=True``, for
  gaitlab's own data folders such as the user preset directory): no file outside what the user
  named is ever written.
- **Permissions like other tools.** A new file gets ``0666 & ~umask`` (the kernel applies the
  umask and any default ACL); a replaced file keeps its mode. The owner is the writer's.
- **Create, never overwrite** (``exclusive=True``) is atomic: the finished temporary file is
  hard-linked to the target name, which fails if the name exists, so of two writers racing for
  a new name exactly one wins.
- **Temporary files** are named ``.<target name>.<pid>.<random>.tmp`` and removed on any
  failure, ``KeyboardInterrupt`` included. Only ``kill -9`` or a power cut leaves one behind;
  the pid in the name lets a directory's owner (the preset library) tell a stale one safely.

The check of the target's type and the final rename are two steps: a FIFO swapped in between
would be replaced by the new file (a rename never writes into a device), not written to.
Every failure is an :class:`~gaitlab.errors.OutputFileError` (also an ``OSError``) whose one-line
message names the path.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from gaitlab.errors import OutputFileError

__all__ = [
    "OutputExistsError",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_writer",
    "describe_file_type",
    "temp_name_prefix",
]

_NEW_FILE_MODE = 0o666
"""Requested mode of a new file; the kernel takes the umask off."""
_TEMP_SUFFIX = ".tmp"
_MAX_TEMP_STEM = 128
"""Characters of the target name kept in a temporary name (NAME_MAX is 255 bytes)."""
_NO_HARD_LINKS = {errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS}


class OutputExistsError(OutputFileError, FileExistsError):
    """``exclusive=True`` and the target exists."""


def temp_name_prefix(name: str) -> str:
    """The start of the temporary-file names for a target called ``name``: ``.<name>.``."""
    return f".{name[:_MAX_TEMP_STEM]}."


def describe_file_type(mode: int) -> str:
    """'a directory', 'a FIFO', ... for an ``st_mode`` (for messages)."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _resolve_target(path: Path, *, create_parents: bool) -> tuple[Path, int | None]:
    """The file to write (symlinks followed) and the mode to keep (None for a new file)."""
    shown = str(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    if target != path:
        shown = f"{path} -> {target}"
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputFileError(f"{shown}: cannot write ({_reason(exc)})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputFileError(f"{shown}: is a directory")
        if not stat.S_ISREG(st.st_mode):
            raise OutputFileError(
                f"{shown}: is {describe_file_type(st.st_mode)}; gaitlab writes only regular files"
            )
        return target, stat.S_IMODE(st.st_mode) & 0o777  # permission bits, no set-id bits
    parent = target.parent
    if create_parents:
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputFileError(
                f"{parent}: cannot create the directory ({_reason(exc)})"
            ) from None
    elif not parent.is_dir():
        raise OutputFileError(f"{shown}: directory {parent} does not exist")
    return target, None


def _open_temp(directory: Path, name: str) -> tuple[int, Path]:
    prefix = f"{temp_name_prefix(name)}{os.getpid()}."
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    flags |= getattr(os, "O_NOFOLLOW", 0)
    for _ in range(100):
        tmp = directory / f"{prefix}{os.urandom(4).hex()}{_TEMP_SUFFIX}"
        try:
            return os.open(tmp, flags, _NEW_FILE_MODE), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(directory))


def _link_exclusive(tmp: Path, target: Path) -> None:
    """Give ``tmp`` the name ``target`` unless that name exists (atomically where possible)."""
    try:
        os.link(tmp, target)
    except OSError as exc:
        if exc.errno not in _NO_HARD_LINKS or isinstance(exc, FileExistsError):
            raise
        # A file system without hard links (FAT, some FUSE mounts): check, then rename. Two
        # writers racing within this window can still both succeed there.
        if os.path.lexists(target):
            raise FileExistsError(errno.EEXIST, "File exists", str(target)) from None
        os.replace(tmp, target)
    else:
        os.unlink(tmp)


def _fsync_directory(directory: Path) -> None:
    # Makes the rename durable; not possible everywhere (Windows), hence best effort.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_writer(
    path: str | os.PathLike[str], *, exclusive: bool = False, create_parents: bool = False
) -> Iterator[BinaryIO]:
    """Write a file atomically: ``with atomic_writer(path) as fh: fh.write(...)``.

    The target is checked and the temporary file created on entry (so a bad path fails before
    any work is done); the file appears under its name only when the block ends without an
    exception. Data can be written in pieces, so large outputs stream in constant memory.

    Args:
        path: the file to write (see the module notes for symlinks and permissions).
        exclusive: fail with :class:`OutputExistsError` if the file exists (atomic check).
        create_parents: create missing parent directories (for gaitlab's own data folders).

    Raises:
        OutputFileError: the path is not a regular file, its directory is missing, or an
            ``OSError`` happened while writing (the path is in the message).
    """
    path = Path(path)
    target, keep_mode = _resolve_target(path, create_parents=create_parents)
    if exclusive and keep_mode is not None:
        raise OutputExistsError(f"{path}: file exists")
    try:
        fd, tmp = _open_temp(target.parent, target.name)
    except OSError as exc:
        raise OutputFileError(f"{path}: cannot write ({_reason(exc)})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            if keep_mode is not None and hasattr(os, "fchmod"):  # no fchmod on older Windows
                os.fchmod(fh.fileno(), keep_mode)
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if exclusive:
            _link_exclusive(tmp, target)
        else:
            os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):  # best effort: the error that matters is exc
            os.unlink(tmp)
        if isinstance(exc, FileExistsError) and exclusive:
            raise OutputExistsError(f"{path}: file exists") from None
        if isinstance(exc, OSError) and not isinstance(exc, OutputFileError):
            raise OutputFileError(f"{path}: cannot write ({_reason(exc)})") from None
        raise
    _fsync_directory(target.parent)


def atomic_write_bytes(
    path: str | os.PathLike[str],
    data: bytes,
    *,
    exclusive: bool = False,
    create_parents: bool = False,
) -> None:
    """Write ``data`` to ``path`` atomically; see :func:`atomic_writer` for the options."""
    with atomic_writer(path, exclusive=exclusive, create_parents=create_parents) as fh:
        fh.write(data)


def atomic_write_text(
    path: str | os.PathLike[str],
    text: str,
    *,
    exclusive: bool = False,
    create_parents: bool = False,
) -> None:
    """UTF-8 text version of :func:`atomic_write_bytes`."""
    atomic_write_bytes(
        path, text.encode("utf-8"), exclusive=exclusive, create_parents=create_parents
    )
