"""The robot layer: a quadruped read from its URDF, the gait generator and presets.

Knows nothing of simulators, serial ports or the web page.
"""

from gaitlab.robot.catalog import BUILTIN_ROBOTS, DEFAULT_ROBOT, load_robot, resolve_robot
from gaitlab.robot.generator import CyclePreview, GaitGenerator, GaitSample, PreparedParams
from gaitlab.robot.model import RobotModel
from gaitlab.robot.presets import (
    Preset,
    PresetExistsError,
    PresetLibrary,
    load_preset,
    preset_from_json,
    preset_to_json,
    save_preset,
)

__all__ = [
    "BUILTIN_ROBOTS",
    "DEFAULT_ROBOT",
    "CyclePreview",
    "GaitGenerator",
    "GaitSample",
    "Preset",
    "PresetExistsError",
    "PresetLibrary",
    "PreparedParams",
    "RobotModel",
    "load_preset",
    "load_robot",
    "preset_from_json",
    "preset_to_json",
    "resolve_robot",
    "save_preset",
]
