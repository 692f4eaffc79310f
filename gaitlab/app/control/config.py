"""What a control process is built from: a small, picklable description, and the builder.

The UI process never builds a backend: it sends a :class:`ControlConfig` to the control process,
which loads the robot, builds the backend and the runner (:func:`build_runner`). What the UI
needs to know about the backend before the control process is up (which tabs to draw) is in
:class:`BackendInfo`, derived from the configuration alone and checked against the backend once
it is built.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError

__all__ = ["BACKEND_KINDS", "BackendInfo", "ControlConfig", "build_backend", "build_runner"]

log = logging.getLogger(__name__)

BACKEND_KINDS = ("sim", "kinematic", "serial")


@dataclass(frozen=True)
class BackendInfo:
    """What the UI knows of the backend: fixed for the life of a control process."""

    name: str
    """"sim", "kinematic" or "serial"."""
    has_physics: bool
    """The body can move and fall (falls are detected)."""
    teleports: bool
    """The backend can be placed in a pose (a simulator), unlike hardware."""
    needs_arming: bool
    """Hardware: arming, e-stop and the link apply."""
    device: str = ""
    """Serial device path ("" for simulators)."""

    @classmethod
    def of(cls, backend: object) -> BackendInfo:
        """The info of a built backend."""
        return cls(
            name=backend.name,  # type: ignore[attr-defined]
            has_physics=bool(backend.has_physics),  # type: ignore[attr-defined]
            teleports=bool(backend.teleports),  # type: ignore[attr-defined]
            needs_arming=bool(backend.needs_arming),  # type: ignore[attr-defined]
            device=str(getattr(backend, "device", "")),
        )


_KIND_INFO = {
    "sim": BackendInfo("sim", has_physics=True, teleports=True, needs_arming=False),
    "kinematic": BackendInfo("kinematic", has_physics=False, teleports=True, needs_arming=False),
    "serial": BackendInfo("serial", has_physics=True, teleports=False, needs_arming=True),
}


@dataclass(frozen=True)
class ControlConfig:
    """How to build the control loop (sent to the control process; picklable)."""

    robot: str
    """Robot name or URDF path (see :func:`gaitlab.robot.catalog.load_robot`)."""
    params: GaitParams
    """Initial gait parameters."""
    backend: str = "sim"
    """One of :data:`BACKEND_KINDS`."""
    device: str = ""
    """Serial device (``backend == "serial"``)."""
    baud: int = 1_000_000
    calibration: str | None = None
    """Calibration file (serial); None: the robot's default path if the file exists."""
    gui: bool = False
    """Open PyBullet's own window (sim)."""
    stand_up_time: float | None = None
    """Stand-up duration [s]; None: the runner's default."""
    serial_options: tuple[tuple[str, float], ...] = ()
    """Extra SerialBackend keyword options (timeouts), for tests."""

    def __post_init__(self) -> None:
        if self.backend not in BACKEND_KINDS:
            raise GaitlabError(f"backend {self.backend!r}: expected one of {BACKEND_KINDS}")
        if self.backend == "serial" and not self.device:
            raise GaitlabError(
                "--backend serial needs --device (see `gaitlab ports`, `gaitlab emulate`)"
            )

    @property
    def info(self) -> BackendInfo:
        return dataclasses.replace(_KIND_INFO[self.backend], device=self.device)


def calibration_path(config: ControlConfig, model) -> Path:  # noqa: ANN001
    """Where this configuration's calibration is read from and saved to."""
    from gaitlab.serial.calibration import default_calibration_path

    return Path(config.calibration) if config.calibration else default_calibration_path(model)


def build_backend(config: ControlConfig, model):  # noqa: ANN001, ANN201
    """The backend the configuration names.

    Raises:
        GaitlabError: it cannot be built (bad calibration file, PyBullet failure, ...).
    """
    if config.backend == "kinematic":
        from gaitlab.backends.kinematic import KinematicBackend

        return KinematicBackend(model)
    if config.backend == "sim":
        from gaitlab.backends.pybullet_backend import PyBulletBackend

        return PyBulletBackend(model, gui=config.gui)
    from gaitlab.serial.backend import SerialBackend
    from gaitlab.serial.calibration import load_calibration

    kwargs: dict[str, object] = {"baud": config.baud, **dict(config.serial_options)}
    path = calibration_path(config, model)
    if config.calibration or path.is_file():
        kwargs["calibration"] = load_calibration(path, model)
        log.info("calibration: %s", path)
    else:
        log.warning("no calibration file at %s: using the URDF limits and zero offsets", path)
    return SerialBackend(model, config.device, **kwargs)  # type: ignore[arg-type]


def build_runner(config: ControlConfig, model=None):  # noqa: ANN001, ANN201
    """Model (unless given), generator, backend and runner for ``config``."""
    from gaitlab.app.runner import Runner
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.generator import GaitGenerator

    model = model if model is not None else load_robot(config.robot)
    backend = build_backend(config, model)
    try:
        kwargs = {} if config.stand_up_time is None else {"stand_up_time": config.stand_up_time}
        return Runner(GaitGenerator(model, config.params), backend, **kwargs)
    except BaseException:
        backend.close()
        raise
