"""The error hierarchy: every error gaitlab raises on purpose derives from :class:`GaitlabError`."""

from __future__ import annotations

__all__ = [
    "GaitlabError",
    "ParameterError",
    "PresetError",
    "RobotModelError",
    "KinematicsError",
    "OutputFileError",
]


class GaitlabError(Exception):
    """Root of all gaitlab errors. Catch this to handle any expected failure."""


class ParameterError(GaitlabError, ValueError):
    """A gait parameter has an unknown name, a wrong type or a value outside its range."""


class PresetError(GaitlabError):
    """A preset file cannot be read, parsed or validated, or cannot be written."""


class RobotModelError(GaitlabError):
    """A URDF cannot be loaded or does not describe a quadruped gaitlab can drive."""


class KinematicsError(GaitlabError):
    """A kinematic query is malformed (wrong shapes, unknown layout)."""


class OutputFileError(GaitlabError, OSError):
    """A file cannot be written: not a regular file (device, FIFO, socket, directory), a
    missing directory, no permission, a full disk. Also an ``OSError``, so code that catches
    ``OSError`` around a write keeps working."""
