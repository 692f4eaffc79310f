"""``gaitlab serve`` (and plain ``gaitlab``): start the control process, serve the web app.

The control loop (runner, generator, backend, serial I/O) runs in a process of its own
(:mod:`gaitlab.app.control`); this process serves the page. Ctrl-C or SIGTERM shuts both down
cleanly: the render loop stops, the control process stops its loop, sends an e-stop to real
hardware and closes the backend (the serial port is freed), and the web port is freed.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from gaitlab.app.control.config import BACKEND_KINDS, ControlConfig
from gaitlab.app.web.access import TOKEN_ENV, is_loopback_host
from gaitlab.errors import GaitlabError
from gaitlab.realtime import freeze_heap

__all__ = ["add_serve_arguments", "run_serve"]

log = logging.getLogger(__name__)

BACKENDS = BACKEND_KINDS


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


def control_config(args: argparse.Namespace, params) -> ControlConfig:  # noqa: ANN001
    """What the control process builds, from the command line."""
    return ControlConfig(
        robot=args.robot,
        params=params,
        backend=args.backend,
        device=args.device or "",
        baud=args.baud,
        calibration=args.calibration,
        gui=args.gui,
    )


def run_serve(args: argparse.Namespace) -> int:
    # Ctrl-C and SIGTERM end the wait loop below (even where a shell started us with SIGINT
    # ignored), and shutdown then runs in this thread, in order. Installed first: a Ctrl-C
    # during a slow first start (numba compiling) stops the start-up too.
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    from gaitlab.core.jit import ensure_compiled

    # Load the compiled kernels (numba, from its on-disk cache) while the web app is imported:
    # the robot model below waits for them (ensure_compiled is thread-safe and runs once).
    threading.Thread(target=ensure_compiled, name="gaitlab-jit", daemon=True).start()
    from gaitlab.app.control import ControlProcess
    from gaitlab.app.web import GaitlabApp
    from gaitlab.robot.catalog import load_robot
    from gaitlab.robot.presets import PresetLibrary

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("websockets", "viser", "httpx"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if not 0 <= args.port <= 65535:
        raise GaitlabError(f"--port: {args.port} is not a port number")
    if args.port:
        from gaitlab.app.web.viser_guard import check_port

        check_port(args.host, args.port)  # a port in use: say so before anything starts
    library = PresetLibrary()
    preset = library.resolve(args.preset)
    model = load_robot(args.robot)
    model.check_body_height(preset.params.body_height)
    if stop.is_set():  # Ctrl-C while the robot model loaded (a cold start compiles first)
        print("gaitlab: stopped", flush=True)
        return 130
    config = control_config(args, preset.params)
    if config.backend == "serial" and args.calibration:
        from gaitlab.serial.calibration import load_calibration

        load_calibration(args.calibration, model)  # a bad file: one line, before anything starts
    # The control loop runs in a process of its own; this one serves the page.
    control = ControlProcess(config, model).start()
    try:
        app = GaitlabApp(
            control,
            host=args.host,
            port=args.port,
            presets=library,
            preset_name=preset.name,
            allow_origins=args.allow_origin,
        )
    except BaseException:
        control.close()
        raise
    try:
        while not stop.is_set() and not control.wait_ready(timeout=0.2):
            pass  # the control process is still starting (a cold numba cache compiles)
        if stop.is_set():
            app.close()
            print("gaitlab: stopped", flush=True)
            return 130
        freeze_heap()  # the page is built: no full garbage collection may silence the UI now
        control.watch()  # from now on a silent UI stops the robot
    except BaseException:
        app.close()
        raise
    print(
        f"gaitlab: {model.name}, backend {config.backend}, preset {preset.name} "
        f"(control process {control.pid})",
        flush=True,
    )
    print(f"gaitlab: listening on {', '.join(app.bound_addresses())}", flush=True)
    if not is_loopback_host(args.host):
        print(
            "WARNING: reachable from other machines. Anyone with the URL below (it holds the "
            "access token) can drive the robot: share it only with people who may.",
            file=sys.stderr,
        )
    for url in app.urls():
        print(f"gaitlab: open {url}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        app.close()
        print("gaitlab: stopped", flush=True)
    return 0
