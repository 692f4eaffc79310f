"""Loading a robot into PyBullet: importing PyBullet, capturing its console, checking meshes.

PyBullet's own console output (its build banner, ``argv[0]=``, the URDF importer's ``b3Warning``
and ``b3Error`` lines, written by C code straight to the process's stdout) is captured while
PyBullet is imported, started and loads the robot (:func:`console_captured`): a failed load
becomes one :class:`~gaitlab.backends.base.BackendError` that quotes PyBullet's reason
(:func:`pybullet_errors`), a successful one keeps the lines in
:attr:`~gaitlab.backends.pybullet_backend.PyBulletBackend.load_messages`. Mesh files the URDF
names are looked for first, the way PyBullet looks for them (:func:`mesh_problems`), so that a
missing mesh is reported with its file and link instead of PyBullet's "Cannot load URDF file".

Nothing here imports PyBullet at module import time: :func:`import_pybullet` does, when a
backend is built.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaitlab.backends.base import BackendError

if TYPE_CHECKING:
    from gaitlab.robot.model import RobotModel

__all__ = [
    "MESH_FORMATS",
    "RobotIndices",
    "check_meshes",
    "console_captured",
    "import_pybullet",
    "load_robot_body",
    "mesh_problems",
    "pybullet_errors",
    "robot_indices",
    "start_server",
]

_JOINT_NAME = 1  # index of jointName in a getJointInfo() tuple
_JOINT_TYPE = 2  # index of jointType in a getJointInfo() tuple
_LINK_NAME = 12  # index of linkName in a getJointInfo() tuple

MESH_FORMATS = (".dae", ".stl", ".obj", ".cdf")
"""Mesh file extensions PyBullet's URDF importer reads (case-insensitive)."""


def _flush_c_stdio() -> None:
    """Flush the C library's stdio buffers (PyBullet prints with printf)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def console_captured() -> Iterator[list[str]]:
    """Capture what anything in the process writes to file descriptors 1 and 2 meanwhile.

    Yields a list that holds the captured lines once the block has ended. Without usable
    descriptors 1 and 2 (no console) nothing is captured.
    """
    lines: list[str] = []
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    try:
        saved = (os.dup(1), os.dup(2))
    except OSError:
        yield lines
        return
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield lines
        finally:
            _flush_c_stdio()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            sink.seek(0)
            lines.extend(sink.read().decode(errors="replace").splitlines())


_B3_TAG = re.compile(r"b3(Error|Warning|Printf)(\[[^\]]*\])?:")


def pybullet_errors(lines: list[str]) -> str:
    """PyBullet's b3Error messages in ``lines``, as one line ("" if none)."""
    parts = _B3_TAG.split("\n".join(lines))
    # parts: text, kind, location, text, kind, location, text, ...
    errors = [parts[i + 2] for i in range(1, len(parts) - 2, 3) if parts[i] == "Error"]
    return " ".join(" ".join(errors).split())


def mesh_problems(urdf: Path) -> list[str]:
    """The meshes of ``urdf`` PyBullet would not find or not read, one description each.

    Searched as PyBullet's ``UrdfFindMeshFile`` does: a ``package://`` or ``model://`` prefix
    is dropped, then the name is tried below the URDF's directory and every directory above it,
    below the working directory, its parent and grandparent, and as it stands.
    """
    try:
        root = ET.parse(urdf).getroot()
    except (ET.ParseError, OSError):
        return []  # PyBullet's own parse will say what is wrong
    directory = urdf.resolve().parent
    cwd = Path.cwd()
    bases = [directory, *directory.parents, cwd, cwd.parent, cwd.parent.parent]
    problems = []
    for link in root.iter("link"):
        for kind in ("visual", "collision"):
            for mesh in link.findall(f"{kind}/geometry/mesh"):
                name = mesh.get("filename", "")
                where = f"link '{link.get('name')}' {kind}"
                if len(name) <= 4 or not name.lower().endswith(MESH_FORMATS):
                    problems.append(
                        f"'{name}' ({where}): PyBullet reads only {', '.join(MESH_FORMATS)} meshes"
                    )
                    continue
                relative = re.sub(r"^(package|model)://", "", name)
                if not any((base / relative).is_file() for base in bases):
                    problems.append(f"'{name}' ({where}) not found")
    return problems


def check_meshes(urdf: Path) -> None:
    """Raise a BackendError naming the first meshes of ``urdf`` PyBullet would not load
    (:func:`mesh_problems`)."""
    problems = mesh_problems(urdf)
    if problems:
        more = f" and {len(problems) - 3} more" if len(problems) > 3 else ""
        raise BackendError(
            f"{urdf}: PyBullet cannot load the robot's meshes: "
            + "; ".join(problems[:3])
            + more
            + f" (looked below {urdf.resolve().parent} and the directories above it)"
        )


def start_server(pb: Any, bullet_client: Any, *, gui: bool) -> tuple[Any, tuple[str, ...]]:
    """A new PyBullet physics server (``bullet_client`` from :func:`import_pybullet`): headless
    (DIRECT), or with PyBullet's window; and what PyBullet printed while it started.

    Raises:
        BackendError: PyBullet could not start one.
    """
    where = " with a GUI (one per process, needs a display)" if gui else ""
    try:
        with console_captured() as printed:
            client = bullet_client(connection_mode=pb.GUI if gui else pb.DIRECT)
    except pb.error as exc:
        raise BackendError(f"cannot start PyBullet{where}: {exc}") from exc
    if client._client < 0:
        raise BackendError(f"cannot start PyBullet{where}")
    return client, tuple(printed)


def load_robot_body(pb: Any, cid: int, model: RobotModel) -> tuple[int, tuple[str, ...]]:
    """Load ``model``'s URDF into PyBullet server ``cid`` with the URDF's inertias; return the
    body's id and what PyBullet printed meanwhile.

    Raises:
        BackendError: PyBullet refused the URDF (its b3Error reason quoted).
    """
    printed: list[str] = []
    try:
        with console_captured() as printed:
            robot = pb.loadURDF(
                str(model.urdf_path),
                basePosition=(0.0, 0.0, 1.0),
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
    except pb.error as exc:
        reason = pybullet_errors(printed)
        raise BackendError(
            f"{model.urdf_path}: PyBullet cannot load the URDF of {model.name}: {exc}"
            + (f" ({reason})" if reason else "")
        ) from exc
    return robot, tuple(printed)


def import_pybullet() -> tuple[Any, Any, Any]:
    """pybullet, pybullet_data and BulletClient, or a BackendError saying how to get them."""
    try:
        with console_captured():  # the build-time banner
            import pybullet
        import pybullet_data
        from pybullet_utils.bullet_client import BulletClient
    except ImportError as exc:
        raise BackendError(
            f"the simulation backend needs PyBullet, which cannot be imported ({exc}); "
            "install it with: pip install pybullet"
        ) from exc
    return pybullet, pybullet_data, BulletClient


@dataclass(frozen=True)
class RobotIndices:
    """PyBullet's indices of a loaded robot's parts, by the robot model's names."""

    joints: list[int]
    """The 12 leg joints in gaitlab's order (legs RF, LF, RH, LH; abduction, hip, knee)."""
    foot_of_link: dict[int, int]
    """Leg of each foot link."""
    links: dict[str, int]
    """Every link by name (the base is -1)."""
    movable: list[int]
    """Every joint that is not fixed."""


def robot_indices(pb: Any, cid: int, robot: int, model: RobotModel) -> RobotIndices:
    """Find the model's joints and feet in the robot PyBullet loaded.

    Raises:
        BackendError: PyBullet's base link is not the model's body, or a leg joint or foot link
            of the model is missing (the message names them).
    """
    base_name = pb.getBodyInfo(robot, physicsClientId=cid)[0].decode()
    if base_name != model.body_link:
        raise BackendError(
            f"{model.urdf_path}: PyBullet's base link is '{base_name}', the robot model's "
            f"body is '{model.body_link}'"
        )
    joints: dict[str, int] = {}
    links: dict[str, int] = {base_name: -1}
    movable: list[int] = []
    for index in range(pb.getNumJoints(robot, physicsClientId=cid)):
        info = pb.getJointInfo(robot, index, physicsClientId=cid)
        joints[info[_JOINT_NAME].decode()] = index
        links[info[_LINK_NAME].decode()] = index
        if info[_JOINT_TYPE] != pb.JOINT_FIXED:
            movable.append(index)
    names = [name for leg in model.joint_names for name in leg]
    missing = [name for name in names if name not in joints]
    if missing:
        raise BackendError(f"{model.urdf_path}: PyBullet finds no joint(s) {missing}")
    missing = [name for name in model.foot_links if name not in links]
    if missing:
        raise BackendError(f"{model.urdf_path}: PyBullet finds no foot link(s) {missing}")
    joint_indices = [joints[name] for name in names]
    foot_of_link = {links[name]: leg for leg, name in enumerate(model.foot_links)}
    return RobotIndices(joint_indices, foot_of_link, links, movable)
