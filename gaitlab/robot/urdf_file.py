"""Reading a URDF file with yourdfpy, quietly, and saying exactly what is wrong with one.

Reading the file: lenient where the ecosystem is, strict where it matters. A joint whose lower
limit lies above its upper limit is loaded as unlimited, as PyBullet does, and a file that is
not well-formed XML but that yourdfpy recovers is read as recovered; each load that needed such
leniency logs one warning (logger ``gaitlab.robot.model``; on a program without logging set up,
one line on stderr) naming the file and the joints. The file is the user's to fix, not the
calling program's, hence logging rather than :mod:`warnings`. yourdfpy's own log lines are
captured, never printed; every :class:`~gaitlab.errors.RobotModelError` about a file names the
file and, where there is one, the URDF joint or link.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import yourdfpy

from gaitlab.errors import RobotModelError

__all__ = ["load_urdf"]


_YOURDFPY_LOGGERS = ("yourdfpy", "yourdfpy.urdf")
_RECOVERED = "Using different parsing approach."  # yourdfpy's line when lxml gave up


class _ThreadRecords(logging.Filter):
    """Keeps the records logged by one thread (and drops them from the log); others pass."""

    def __init__(self) -> None:
        super().__init__()
        self.thread = threading.get_ident()
        self.records: list[logging.LogRecord] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread != self.thread:
            return True
        self.records.append(record)
        return False


@contextlib.contextmanager
def _yourdfpy_log_captured() -> Iterator[list[logging.LogRecord]]:
    """Capture what yourdfpy logs from this thread (it would reach stderr through logging's
    last-resort handler); other threads' records are left alone."""
    capture = _ThreadRecords()
    loggers = [logging.getLogger(name) for name in _YOURDFPY_LOGGERS]
    for logger in loggers:
        logger.addFilter(capture)
    try:
        yield capture.records
    finally:
        for logger in loggers:
            logger.removeFilter(capture)


def load_urdf(path: Path) -> tuple[yourdfpy.URDF, str | None]:
    """The parsed URDF and, if the file is not well-formed XML but yourdfpy recovered it, the
    XML problem (else None)."""
    if not path.is_file():
        raise RobotModelError(f"URDF file not found: {path}")
    with _yourdfpy_log_captured() as records:
        try:
            urdf = yourdfpy.URDF.load(
                str(path),
                load_meshes=False,
                build_scene_graph=False,
                build_collision_scene_graph=False,
                load_collision_meshes=False,
            )
        except Exception as exc:  # yourdfpy raises TypeError, KeyError, ... on bad input
            raise RobotModelError(f"cannot parse URDF {path}: {_parse_problem(path, exc)}") from exc
    if urdf.robot is None or not urdf.robot.links:
        raise RobotModelError(f"cannot parse URDF {path}: no <robot> with links found")
    messages = [r.getMessage() for r in records]
    problem = None
    if _RECOVERED in messages:
        # lxml's message comes first, e.g. "Extra content at the end of the document, line 2,
        # column 41 (robot.urdf, line 2)"; the file name in parentheses is ours to give.
        first = next((m for m in messages if m != _RECOVERED), "")
        problem = re.sub(r"\s*\([^()]*, line \d+\)$", "", first) or "unknown problem"
    return urdf, problem


def _parse_problem(path: Path, exc: Exception) -> str:
    """A readable reason why yourdfpy could not read the file, naming the joint or link."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as xml_exc:
        return f"not valid XML ({xml_exc})"
    except OSError as os_exc:
        return f"cannot read the file ({os_exc})"
    if root.tag != "robot":
        return f"the top element is <{root.tag}>, not <robot>"
    problem = _xml_problem(root)
    if problem is not None:
        return problem
    if isinstance(exc, KeyError):
        return f"missing attribute {exc}"
    return f"{type(exc).__name__}: {exc}"


# Numeric attributes yourdfpy reads: (element path below a joint or link, attribute, count).
_JOINT_NUMBERS = (
    ("origin", "xyz", 3),
    ("origin", "rpy", 3),
    ("axis", "xyz", 3),
    ("limit", "lower", 1),
    ("limit", "upper", 1),
    ("limit", "effort", 1),
    ("limit", "velocity", 1),
    ("dynamics", "damping", 1),
    ("dynamics", "friction", 1),
    ("mimic", "multiplier", 1),
    ("mimic", "offset", 1),
)
_LINK_NUMBERS = (
    ("inertial/origin", "xyz", 3),
    ("inertial/origin", "rpy", 3),
    ("inertial/mass", "value", 1),
    ("visual/origin", "xyz", 3),
    ("visual/origin", "rpy", 3),
    ("collision/origin", "xyz", 3),
    ("collision/origin", "rpy", 3),
    ("visual/geometry/box", "size", 3),
    ("collision/geometry/box", "size", 3),
    ("visual/geometry/sphere", "radius", 1),
    ("collision/geometry/sphere", "radius", 1),
    ("visual/geometry/cylinder", "radius", 1),
    ("visual/geometry/cylinder", "length", 1),
    ("collision/geometry/cylinder", "radius", 1),
    ("collision/geometry/cylinder", "length", 1),
    ("visual/geometry/mesh", "scale", 3),
    ("collision/geometry/mesh", "scale", 3),
)


def _xml_problem(root: ET.Element) -> str | None:
    """The first structural problem of a <robot> that yourdfpy chokes on, naming the element."""
    for kind, numbers in (("link", _LINK_NUMBERS), ("joint", _JOINT_NUMBERS)):
        for index, element in enumerate(root.findall(kind)):
            name = element.get("name")
            if not name:
                return f"<{kind}> number {index + 1} has no name"
            if kind == "joint":
                if element.get("type") is None:
                    return f"joint '{name}' has no type"
                for role in ("parent", "child"):
                    tag = element.find(role)
                    if tag is None or not tag.get("link"):
                        return f"joint '{name}' has no <{role} link=...>"
            for where, attribute, count in numbers:
                for tag in element.findall(where):
                    text = tag.get(attribute)
                    if text is None:
                        continue
                    try:
                        values = [float(v) for v in text.split()]
                    except ValueError:
                        values = []
                    if len(values) != count:
                        expected = "a number" if count == 1 else f"{count} numbers"
                        return (
                            f"{kind} '{name}': <{where} {attribute}=\"{text}\"> is not {expected}"
                        )
    return None
