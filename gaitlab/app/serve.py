"""``gaitlab serve`` (and plain ``gaitlab``): build a backend and a runner, serve the web app.

Ctrl-C shuts down cleanly: the render loop and the control loop stop, the backend is closed
(an e-stop is sent to real hardware first), and the port is freed.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from gaitlab.app.web.access import TOKEN_ENV, is_loopback_host
from gaitlab.errors import GaitlabError

__all__ = ["add_serve_arguments", "run_serve"]

log = logging.getLogger(__name__)

BACKENDS = ("sim", "kinematic", "serial")


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="sim",
        help="sim: PyBullet physics (default); kinematic: no physics, joints follow instantly; "
        "serial: real hardware (or `gaitlab emulate`) on --device",
    )
    p.add_argument("--robot", default="a1", metavar="NAME|PATH", help="robot (default a1)")
    p.add_argument(
        "--preset", default="trot", metavar="NAME|PATH", help="initial preset (default trot)"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1, this machine only); any other address, or '' "
        "for all interfaces, requires the access token printed at start-up "
        f"(fix it with ${TOKEN_ENV})",
    )
    p.add_argument(
        "--port", type=int, default=8080, help="port (default 8080; 0 = any free; in use = error)"
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="URL",
        help="another web origin (http://HOST:PORT) whose pages may open the app's websocket, "
        "for example a reverse proxy (repeatable; default: only the app's own page)",
    )
    p.add_argument("--device", help="serial port for --backend serial, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=1_000_000, help="serial baud rate (default 1000000)")
    p.add_argument("--calibration", metavar="FILE.json", help="serial calibration file")
    p.add_argument("--gui", action="store_true", help="also open PyBullet's own window (sim)")


def build_backend(args: argparse.Namespace, model):  # noqa: ANN001, ANN201
    if args.backend == "kinematic":
        from gaitlab.backends.kinematic import KinematicBackend

        return KinematicBackend(model)
    if args.backend == "sim":
        from gaitlab.backends.pybullet_backend import PyBulletBackend

        return PyBulletBackend(model, gui=args.gui)
    if not args.device:
        raise GaitlabError(
            "--backend serial needs --device (see `gaitlab ports`, `gaitlab emulate`)"
        )
    from gaitlab.serial.backend import SerialBackend
    from gaitlab.serial.calibration import default_calibration_path, load_calibration

    kwargs = {"baud": args.baud}
    calibration = args.calibration or default_calibration_path(model)
    if args.calibration or default_calibration_path(model).is_file():
        kwargs["calibration"] = load_calibration(calibration, model)
        log.info("calibration: %s", calibration)
    else:
        log.warning(
            "no calibration file at %s: using the URDF limits and zero offsets", calibration
        )
    return SerialBackend(model, args.device, **kwargs)


def run_serve(args: argparse.Namespace) -> int:
    from gaitlab.core.jit import ensure_compiled

    # Load the compiled kernels (numba, from its on-disk cache) while the web app is imported:
    # the robot model below waits for them (ensure_compiled is thread-safe and runs once).
    threading.Thread(target=ensure_compiled, name="gaitlab-jit", daemon=True).start()
    from gaitlab.app.runner import Runner
    from gaitlab.app.web import GaitlabApp
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.generator import GaitGenerator
    from gaitlab.robot.presets import PresetLibrary

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("websockets", "viser", "httpx"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if not 0 <= args.port <= 65535:
        raise GaitlabError(f"--port: {args.port} is not a port number")
    library = PresetLibrary()
    preset = library.resolve(args.preset)
    model = load_robot(args.robot)
    model.check_body_height(preset.params.body_height)
    backend = build_backend(args, model)
    try:
        runner = Runner(GaitGenerator(model, preset.params), backend)
        app = GaitlabApp(
            runner,
            host=args.host,
            port=args.port,
            presets=library,
            preset_name=preset.name,
            allow_origins=args.allow_origin,
        )
    except BaseException:
        backend.close()
        raise
    print(f"gaitlab: {model.name}, backend {backend.name}, preset {preset.name}", flush=True)
    print(f"gaitlab: listening on {', '.join(app.bound_addresses())}", flush=True)
    if not is_loopback_host(args.host):
        print(
            "WARNING: reachable from other machines. Anyone with the URL below (it holds the "
            "access token) can drive the robot: share it only with people who may.",
            file=sys.stderr,
        )
    for url in app.urls():
        print(f"gaitlab: open {url}", flush=True)
    stop = threading.Event()
    # Explicit handlers: Ctrl-C and SIGTERM both end the loop below (even where a shell started
    # us with SIGINT ignored), and shutdown then runs in this thread, in order.
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    finally:
        app.close()
        print("gaitlab: stopped", flush=True)
    return 0
