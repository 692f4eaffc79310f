"""The 3D scene: the robot from its URDF, foot trajectories, targets, trails, the body's path.

Everything gait-related that lives in the body frame (one cycle of each foot's commanded
trajectory, the current foot targets) is a child of the ``/robot`` frame, so it moves with the
body. Trails of the measured feet and the body's path on the ground are in the world frame.
"""

from __future__ import annotations

import collections
import io
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import viser
import yourdfpy
from viser import transforms
from viser.extras import ViserUrdf

from gaitlab.app.runner import RunnerSnapshot
from gaitlab.backends.base import rotation_matrix
from gaitlab.errors import RobotModelError
from gaitlab.robot.generator import CyclePreview
from gaitlab.robot.model import RobotModel

__all__ = ["RobotScene", "load_visual_urdf"]

LEG_COLORS = np.array(
    [[230, 80, 60], [60, 140, 230], [240, 170, 40], [90, 190, 90]], dtype=np.uint8
)
"""One colour per leg (RF, LF, RH, LH)."""
WARN_COLOR = np.array([255, 0, 255], dtype=np.uint8)
"""Unreachable parts of a trajectory."""
GHOST_COLOR = (0.2, 0.55, 1.0, 0.35)
"""RGBA of the commanded-pose ghost robot (hardware: the measured robot is drawn solid)."""
TRAIL_SECONDS = 1.0
"""Length of the foot trails [s]."""
GRID_SIZE = 8.0
"""Side of the ground grid [m]; it moves along in whole metres as the robot walks."""
PATH_POINTS = 2000
"""Body path samples kept (one per rendered frame that moved)."""
FLOOR_COLOR = (196, 204, 214)
"""RGB of the floor: a blue-grey that dark (A1, Aliengo) and white (Mini Cheetah) robots both
stand out from."""
SKY = np.linspace((232, 238, 246), (176, 188, 204), 64).astype(np.uint8)[:, None, :].repeat(4, 1)
"""(64, 4, 3) background image: a vertical gradient, pale at the top."""


def _degenerate(geometry: ET.Element) -> bool:
    for shape in geometry:
        if shape.tag == "sphere" and float(shape.get("radius", "0")) <= 0:
            return True
        if shape.tag == "cylinder" and (
            float(shape.get("radius", "0")) <= 0 or float(shape.get("length", "0")) <= 0
        ):
            return True
        if shape.tag == "box":
            size = [float(v) for v in shape.get("size", "0 0 0").split()]
            if len(size) != 3 or min(size) <= 0:
                return True
    return False


def load_visual_urdf(path: Path) -> yourdfpy.URDF:
    """The URDF with its meshes for display, degenerate geometry removed.

    A zero-size primitive (laikago's ``<sphere radius="0.0"/>`` toes) puts NaN into the browser's
    scene and leaves the page white, so such visuals are dropped here (collision geometry is not
    shown at all).
    """
    try:
        tree = ET.parse(path)
    except (OSError, ET.ParseError) as exc:
        raise RobotModelError(f"{path}: cannot read for display ({exc})") from None
    for link in tree.getroot().iter("link"):
        for tag in ("visual", "collision"):
            for element in list(link.findall(tag)):
                geometry = element.find("geometry")
                if geometry is not None and _degenerate(geometry):
                    link.remove(element)
    # Meshes are found relative to the URDF's directory, as in the original file.
    text = ET.tostring(tree.getroot(), encoding="unicode")

    def handler(fname: str) -> str:
        return yourdfpy.filename_handler_magic(fname, dir=str(path.parent))

    return yourdfpy.URDF.load(
        io.StringIO(text),
        load_meshes=True,
        build_scene_graph=True,
        filename_handler=handler,
        mesh_dir=str(path.parent),
    )


class RobotScene:
    """Scene nodes of one robot and its gait, updated from runner snapshots."""

    def __init__(self, server: viser.ViserServer, model: RobotModel) -> None:
        if model.urdf_path is None:
            raise RobotModelError("the web app needs a robot model loaded from a URDF file")
        self.model = model
        self._server = server
        scene = server.scene
        scene.configure_default_lights(cast_shadow=False)
        # A tinted floor under a pale sky: white robots (Mini Cheetah) stand out from both.
        scene.set_background_image(SKY, format="png")
        self._grid = scene.add_grid(
            "/grid",
            width=GRID_SIZE,
            height=GRID_SIZE,
            cell_size=0.25,
            plane="xy",
            plane_color=FLOOR_COLOR,
            plane_opacity=1.0,
            cell_color=(160, 170, 182),
            section_color=(110, 120, 134),
        )
        self.base = scene.add_frame("/robot", show_axes=False)
        self.urdf = ViserUrdf(server, load_visual_urdf(model.urdf_path), root_node_name="/robot")
        # One full update places every frame (fixed joints included); later frames only need the
        # 12 leg joints' orientations (see _JointPoser).
        self.urdf.update_cfg(np.zeros(len(self.urdf.get_actuated_joint_names())))
        self._joint_poser = _JointPoser.build(self.urdf, model)
        self._trajectory = scene.add_line_segments(
            "/robot/trajectory", np.zeros((1, 2, 3)), (0, 0, 0), thickness=0.004
        )
        self._targets = scene.add_point_cloud(
            "/robot/targets",
            np.zeros((4, 3)),
            LEG_COLORS,
            point_size=0.025,
            point_shape="circle",
            precision="float32",
        )
        self._trails = scene.add_line_segments(
            "/trails", np.zeros((1, 2, 3)), (0, 0, 0), thickness=0.003
        )
        self._path = scene.add_line_segments(
            "/path", np.zeros((1, 2, 3)), (40, 40, 40), thickness=0.005
        )
        self._trail: collections.deque[np.ndarray] = collections.deque(maxlen=30)
        self._path_points: collections.deque[np.ndarray] = collections.deque(maxlen=PATH_POINTS)
        self.preview: CyclePreview | None = None
        self._ghost: ViserUrdf | None = None
        self._ghost_poser: _JointPoser | None = None
        self._ghost_wanted = True
        self._meshes_shown = True

    def enable_ghost(self) -> None:
        """Show the commanded pose as a translucent second robot beside the measured one."""
        if self._ghost is not None:
            return
        assert self.model.urdf_path is not None
        self._server.scene.add_frame("/robot/ghost", show_axes=False)
        self._ghost = ViserUrdf(
            self._server,
            load_visual_urdf(self.model.urdf_path),
            root_node_name="/robot/ghost",
            mesh_color_override=GHOST_COLOR,
        )
        self._ghost.update_cfg(np.zeros(len(self._ghost.get_actuated_joint_names())))
        self._ghost_poser = _JointPoser.build(self._ghost, self.model)

    def show_ghost(self, visible: bool) -> None:
        self._ghost_wanted = visible
        if self._ghost is not None:
            self._ghost.show_visual = visible and self._meshes_shown

    def show_meshes(self, visible: bool) -> None:
        """Show or hide the robot's meshes, its ghost and the floor grid (the gait overlays
        stay). A software-rendered browser (SwiftShader) draws the A1's 80k triangles and the
        grid shader at about one frame per second with both cores busy; the tests that do not
        look at the 3D view hide them (42 frames per second without)."""
        self._meshes_shown = visible
        self.urdf.show_visual = visible
        self._grid.visible = visible
        if self._ghost is not None:
            self._ghost.show_visual = visible and self._ghost_wanted

    def set_preview(self, preview: CyclePreview) -> None:
        """Draw one full cycle of every foot's commanded trajectory (body frame)."""
        feet = preview.feet  # (S, 4, 3)
        segments = np.stack([feet[:-1], feet[1:]], axis=2)  # (S-1, 4, 2, 3)
        ok = preview.ok[:-1] & preview.ok[1:]  # (S-1, 4)
        colors = np.where(ok[..., None], LEG_COLORS[None], WARN_COLOR)  # (S-1, 4, 3)
        colors = np.repeat(colors[:, :, None, :], 2, axis=2)
        self._trajectory.points = segments.reshape(-1, 2, 3).astype(np.float32)
        self._trajectory.colors = colors.reshape(-1, 2, 3)
        self.preview = preview

    def reset_paths(self) -> None:
        self._trail.clear()
        self._path_points.clear()

    def update(self, snap: RunnerSnapshot) -> None:
        """Pose the robot and the gait overlays from one snapshot (call at the render rate)."""
        state = snap.state
        position = state.base_position
        orientation = state.base_orientation
        self.base.position = position
        self.base.wxyz = orientation
        if self._joint_poser is not None:
            self._joint_poser.pose(state.q)
        else:
            self.urdf.update_cfg(self.model.q_to_urdf(state.q))
        if self._ghost is not None:
            if self._ghost_poser is not None:
                self._ghost_poser.pose(snap.q_target)
            else:
                self._ghost.update_cfg(self.model.q_to_urdf(snap.q_target))
        if snap.sample is not None:
            self._targets.points = snap.sample.feet[0].astype(np.float32)
        # Measured feet in the world, for the trails.
        rotation = rotation_matrix(orientation)
        feet = position + self.model.forward_kinematics(state.q) @ rotation.T
        self._trail.append(feet)
        if len(self._trail) >= 2:
            trail = np.array(self._trail)  # (K, 4, 3)
            segments = np.stack([trail[:-1], trail[1:]], axis=2).transpose(1, 0, 2, 3)
            colors = np.broadcast_to(LEG_COLORS[:, None, None, :], segments.shape)
            self._trails.points = segments.reshape(-1, 2, 3).astype(np.float32)
            self._trails.colors = colors.reshape(-1, 2, 3)
        centre = np.round(position[:2])
        if np.any(np.asarray(self._grid.position[:2]) != centre):
            self._grid.position = (float(centre[0]), float(centre[1]), 0.0)
        ground = np.array([position[0], position[1], 0.002])
        if not self._path_points or np.linalg.norm(ground - self._path_points[-1]) > 0.005:
            self._path_points.append(ground)
            if len(self._path_points) >= 2:
                path = np.array(self._path_points)
                self._path.points = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
                self._path.colors = np.full((len(path) - 1, 2, 3), 40, dtype=np.uint8)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4), w first."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


class _JointPoser:
    """Poses only the 12 leg joints' frames, from the joint angles.

    ``ViserUrdf.update_cfg`` recomputes every frame of the tree through yourdfpy (3-4 ms per
    call on the A1, fixed joints included). A revolute joint's child frame sits at the joint
    origin, rotated by the origin rotation times the rotation about the joint axis, so only its
    orientation changes with q: 12 quaternion products. Uses ViserUrdf's frame list; if that
    internal layout is not as expected, :meth:`build` returns None and update_cfg is used.
    """

    def __init__(self, handles: list, origin_wxyz: np.ndarray, axes: np.ndarray) -> None:
        self._handles = handles
        self._origin_wxyz = origin_wxyz  # (4, 3, 4)
        self._axes = axes  # (4, 3, 3)

    @classmethod
    def build(cls, urdf: ViserUrdf, model: RobotModel) -> _JointPoser | None:
        joints = getattr(urdf, "_joint_map_values", None)
        frames = getattr(urdf, "_joint_frames", None)
        if not joints or not frames or len(frames) < len(joints):
            return None
        by_name = {j.name: k for k, j in enumerate(joints[: len(frames)])}
        handles, origins, axes = [], [], []
        for leg in model.joint_names:
            for name in leg:
                if name not in by_name:
                    return None
                joint = joints[by_name[name]]
                handles.append(frames[by_name[name]])
                origins.append(tf_wxyz(np.asarray(joint.origin)[:3, :3]))
                axis = np.asarray(joint.axis, dtype=float)
                axes.append(axis / np.linalg.norm(axis))
        return cls(handles, np.array(origins).reshape(4, 3, 4), np.array(axes).reshape(4, 3, 3))

    def pose(self, q: np.ndarray) -> None:
        half = 0.5 * np.asarray(q)[..., None]
        rotation = np.concatenate([np.cos(half), np.sin(half) * self._axes], axis=-1)
        wxyz = _quat_mul(self._origin_wxyz, rotation).reshape(-1, 4)
        for handle, value in zip(self._handles, wxyz, strict=True):
            handle.wxyz = value


def tf_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation matrix."""
    return transforms.SO3.from_matrix(rotation).wxyz
