"""Reading URDFs: lenient where PyBullet is, one clear line where gaitlab refuses.

Reversed joint limits load as unlimited with one logged warning; every RobotModelError names the
file and the joint or link; yourdfpy's and PyBullet's own console lines never reach the user; a
missing mesh is reported by gaitlab, with its file and link, before PyBullet is asked to load it.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from test_robot_model import robot_urdf

from gaitlab.errors import RobotModelError
from gaitlab.robot.model import RobotModel

MESH = '<visual><geometry><mesh filename="meshes/not_there.stl"/></geometry></visual>'


def synthetic(**options: object) -> str:
    """The synthetic quadruped of test_robot_model without its (missing) visual meshes."""
    return robot_urdf(**options).replace(MESH, "")


def write(tmp_path: Path, text: str, name: str = "robot.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def gaitlab_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gaitlab.app.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


# --------------------------------------------------------------------- reversed joint limits


def test_reversed_limits_load_as_unlimited_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """lower > upper: PyBullet loads such a joint without limits; gaitlab does the same and
    says so once, naming the file and every such joint."""
    text = synthetic().replace('lower="-2.7" upper="-0.9"', 'lower="2.618" upper="-2.618"')
    path = write(tmp_path, text)
    logger = logging.getLogger("gaitlab.robot.model")
    # A library's logging.config call earlier in the process (disable_existing_loggers) may
    # have disabled this logger; the warning itself is what is tested here.
    logger.disabled = False
    with caplog.at_level(logging.WARNING, logger=logger.name):
        model = RobotModel.from_urdf(path)
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1
    message = warnings[0].getMessage()
    assert str(path) in message and "unlimited" in message
    for prefix in ("FL", "FR", "HL", "HR"):
        assert f"'{prefix}_knee' (2.618 > -2.618)" in message
    assert np.isneginf(model.joint_lower[:, 2]).all() and np.isposinf(model.joint_upper[:, 2]).all()
    np.testing.assert_allclose(model.joint_lower[:, 1], -1.0)  # the other joints keep theirs
    stand = model.ik.solve(model.neutral_feet(model.nominal_body_height))
    assert stand.ok.all() and (model.knee_bends == -1).all()


def test_well_ordered_limits_log_nothing(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG):
        RobotModel.from_urdf(write(tmp_path, synthetic()))
    assert caplog.records == []


# --------------------------------------------------------------------- errors name file and joint

BAD_URDFS = {
    "missing child": (
        lambda: synthetic().replace('<child link="FL_thigh_link"/>', "", 1),
        "joint 'FL_thigh' has no <child link=...>",
    ),
    "not a number": (
        lambda: synthetic().replace('effort="30"', 'effort="strong"', 1),
        "joint 'FL_thigh': <limit effort=\"strong\"> is not a number",
    ),
    "two-number origin": (
        lambda: synthetic().replace('<origin xyz="0 0.08 0"/>', '<origin xyz="0 0.08"/>', 1),
        "joint 'FL_thigh': <origin xyz=\"0 0.08\"> is not 3 numbers",
    ),
    "NaN origin": (
        lambda: synthetic().replace('<origin xyz="0 0.08 0"/>', '<origin xyz="0 nan 0"/>', 1),
        "joint 'FL_thigh': origin is not finite",
    ),
    "NaN limit": (
        lambda: synthetic().replace('lower="-1.0"', 'lower="nan"', 1),
        "joint 'FL_thigh': limit lower is NaN",
    ),
    "negative foot sphere": (
        lambda: synthetic().replace('radius="0.021"', 'radius="-0.021"', 1),
        "foot link 'FL_foot'",
    ),
    "zero-length shank": (lambda: synthetic(shank=0.0), "joint 'FR_knee' and the foot 'FR_foot'"),
    "unknown parent": (
        lambda: synthetic().replace('<parent link="base"/>', '<parent link="nowhere"/>', 1),
        "joint 'FL_hip' has unknown parent link 'nowhere'",
    ),
    "mimic knee": (lambda: synthetic(knee_mimic=True), "leg joint 'FL_knee' is a mimic joint"),
}


@pytest.mark.parametrize("case", sorted(BAD_URDFS))
def test_every_robot_error_names_the_file_and_the_joint_or_link(tmp_path: Path, case: str) -> None:
    make, needle = BAD_URDFS[case]
    path = write(tmp_path, make())
    with pytest.raises(RobotModelError) as info:
        RobotModel.from_urdf(path)
    message = str(info.value)
    assert str(path) in message
    assert needle in message
    assert "\n" not in message


def test_an_infeasible_body_height_names_the_file_and_the_joints(tmp_path: Path) -> None:
    path = write(tmp_path, synthetic())
    model = RobotModel.from_urdf(path)
    with pytest.raises(RobotModelError) as info:
        model.check_body_height(0.39)  # nearly straight legs: the knee leaves [-2.7, -0.9]
    assert str(path) in str(info.value) and "joint FL_knee" in str(info.value)


# --------------------------------------------------------------------- third-party output

UNUSUAL = {
    "junk.urdf": "this is not xml",
    "version.urdf": '<?xml version="0.0"?>\n<robot name="r"><link name="a"/></robot>\n',
    "trailing.urdf": '<?xml version="1.0"?>\n<robot name="r"><link name="a"/></robot><extra/>\n',
    "nochild.urdf": '<robot name="r"><link name="a"/><joint name="j" type="revolute">'
    '<parent link="a"/></joint></robot>\n',
    "sdf.urdf": '<sdf version="1.6"><model name="m"/></sdf>\n',
}


def test_bad_urdfs_give_exactly_one_line_on_stderr_and_exit_2(tmp_path: Path) -> None:
    """`gaitlab trace --robot bad.urdf --out x.csv`: yourdfpy's own lines ("Using different
    parsing approach.", "Unsupported version '0.0'") used to come first."""
    for name, text in UNUSUAL.items():
        write(tmp_path, text, name)
        done = gaitlab_cli("trace", "--robot", name, "--out", "x.csv", cwd=tmp_path)
        lines = done.stderr.splitlines()
        assert done.returncode == 2, (name, done.stderr)
        assert len(lines) == 1, (name, done.stderr)
        assert lines[0].startswith("gaitlab: error: ") and name in lines[0], (name, lines)
        assert not (tmp_path / "x.csv").exists()
    assert (
        "Unsupported version '0.0'"
        in gaitlab_cli("trace", "--robot", "version.urdf", "--out", "x.csv", cwd=tmp_path).stderr
    )  # said once, inside gaitlab's own line


def test_a_recovered_urdf_loads_with_one_warning_line(tmp_path: Path) -> None:
    """XML that yourdfpy recovers (a stray element after </robot>, which PyBullet accepts too)
    loads; gaitlab says once that the file is not well-formed."""
    write(tmp_path, synthetic() + "<extra/>\n", "robot.urdf")
    done = gaitlab_cli("trace", "--robot", "robot.urdf", "--out", "x.csv", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and "robot.urdf" in lines[0] and "not well-formed XML" in lines[0]
    assert (tmp_path / "x.csv").exists()


def test_yourdfpy_records_of_other_threads_are_not_swallowed(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The capture during a load is per thread: another thread's yourdfpy log still shows."""
    from gaitlab.robot.urdf_file import _yourdfpy_log_captured

    logger = logging.getLogger("yourdfpy.urdf")
    with caplog.at_level(logging.WARNING, logger="yourdfpy"), _yourdfpy_log_captured() as mine:
        logger.warning("from the loading thread")
        other = threading.Thread(target=logger.warning, args=("from another thread",))
        other.start()
        other.join()
    assert [r.getMessage() for r in mine] == ["from the loading thread"]
    assert [r.getMessage() for r in caplog.records] == ["from another thread"]
    assert logger.filters == []


# --------------------------------------------------------------------- PyBullet


@pytest.fixture
def pybullet_backend():
    pytest.importorskip("pybullet")
    from gaitlab.backends.pybullet_backend import PyBulletBackend

    return PyBulletBackend


def test_missing_meshes_are_reported_before_pybullet_loads(
    tmp_path: Path, pybullet_backend, capfd: pytest.CaptureFixture[str]
) -> None:
    from gaitlab.backends.base import BackendError

    path = write(tmp_path, robot_urdf())  # its hip links name meshes/not_there.stl
    model = RobotModel.from_urdf(path)
    capfd.readouterr()
    with pytest.raises(BackendError) as info:
        pybullet_backend(model)
    message = str(info.value)
    assert str(path) in message and "'meshes/not_there.stl' (link 'FL_hip_link' visual)" in message
    assert "\n" not in message
    printed = capfd.readouterr()
    assert "b3" not in printed.out + printed.err  # PyBullet was never asked


def test_mesh_search_follows_pybullet(tmp_path: Path, pybullet_backend) -> None:
    """A package:// mesh found the way PyBullet finds it loads; a .ply mesh is refused by name."""
    from gaitlab.backends.base import BackendError

    (tmp_path / "meshes").mkdir()
    box = "v 0 0 0\nv 0.01 0 0\nv 0 0.01 0\nf 1 2 3\n"
    (tmp_path / "meshes" / "hip.obj").write_text(box)
    urdf = tmp_path / "robot" / "urdf"
    urdf.mkdir(parents=True)
    text = robot_urdf().replace("meshes/not_there.stl", "package://meshes/hip.obj")
    backend = pybullet_backend(RobotModel.from_urdf(write(urdf, text)))
    backend.close()
    ply = robot_urdf().replace("meshes/not_there.stl", "meshes/hip.ply")
    with pytest.raises(BackendError, match=r"'meshes/hip.ply' \(link 'FL_hip_link' visual\)"):
        pybullet_backend(RobotModel.from_urdf(write(tmp_path, ply, "ply.urdf")))


def test_pybullet_console_output_is_captured(
    pybullet_backend, capfd: pytest.CaptureFixture[str]
) -> None:
    """PyBullet's 'argv[0]=' and its URDF importer warnings (the Mini Cheetah's inertia
    tensors) stay out of the console and are kept in load_messages."""
    from gaitlab.robot.catalog import load_robot

    capfd.readouterr()
    backend = pybullet_backend(load_robot("mini_cheetah"))
    backend.close()
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err == ""
    assert any("Bad inertia tensor" in line for line in backend.load_messages)


def test_a_urdf_pybullet_refuses_is_one_line_with_its_reason(
    tmp_path: Path, pybullet_backend, capfd: pytest.CaptureFixture[str]
) -> None:
    from gaitlab.backends.base import BackendError

    path = write(tmp_path, synthetic() + "trailing text\n")  # yourdfpy recovers, PyBullet not
    model = RobotModel.from_urdf(path)
    capfd.readouterr()
    with pytest.raises(BackendError) as info:
        pybullet_backend(model)
    message = str(info.value)
    assert str(path) in message and "XML_ERROR_PARSING_TEXT" in message and "\n" not in message
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err == ""


def test_experiment_with_missing_meshes_is_one_line_and_exit_2(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    write(tmp_path, robot_urdf(), "robot.urdf")
    done = gaitlab_cli(
        "experiment", "turning", "--robot", "robot.urdf", "--out", "out", cwd=tmp_path
    )
    assert done.returncode == 2
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gaitlab: error: ")
    assert "not_there.stl" in lines[0] and "FL_hip_link" in lines[0]
    assert "b3" not in done.stdout + done.stderr
