"""``gaitlab bench``: speed figures, printed as one JSON object.

Benchmarks print numbers; no test asserts on them. Each figure is the median over many
individually timed ticks (``time.perf_counter``), after a warm-up.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError
from gaitlab.realtime import freeze_heap
from gaitlab.robot.generator import GaitGenerator
from gaitlab.robot.model import RobotModel

__all__ = ["bench_generator", "bench_jit_compile", "bench_startup", "run_bench"]

BATCH_SIZE = 4096


def _median_seconds(fn: Callable[[], object], repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    clock = time.perf_counter
    for _ in range(repeats):
        t0 = clock()
        fn()
        samples.append(clock() - t0)
    return statistics.median(samples)


def bench_generator(model: RobotModel, *, quick: bool = False) -> dict[str, float | int]:
    """Per-tick cost of CPG + mapping + IK for one robot and for a batch of 4096."""
    params = GaitParams()
    single = GaitGenerator(model, params)
    n1 = 300 if quick else 5000
    tick = _median_seconds(single.step, n1, n1 // 10)

    # The stages on their own, to show where the time goes.
    coeffs = single.prepared
    net = single.network
    phase = net.phase
    feet = coeffs.trajectory.feet(phase)
    cpg = _median_seconds(lambda: net.step(single.dt, coeffs.cpg), n1, n1 // 10)
    mapping = _median_seconds(lambda: coeffs.trajectory.feet(phase), n1, n1 // 10)
    ik = _median_seconds(lambda: model.ik.solve(feet), n1, n1 // 10)

    batch = GaitGenerator(model, params, num_robots=BATCH_SIZE, initial="random", seed=0)
    nb = 10 if quick else 200
    batch_tick = _median_seconds(batch.step, nb, max(2, nb // 10))
    return {
        "robot": model.name,
        "tick_us": round(tick * 1e6, 2),
        "cpg_us": round(cpg * 1e6, 2),
        "mapping_us": round(mapping * 1e6, 2),
        "ik_us": round(ik * 1e6, 2),
        "cpg_substeps": net.last_substeps,
        "batch_size": BATCH_SIZE,
        "batch_tick_ms": round(batch_tick * 1e3, 3),
        "batch_ns_per_robot": round(batch_tick / BATCH_SIZE * 1e9, 1),
        "ticks_timed": n1,
        "batch_ticks_timed": nb,
    }


def bench_jit_compile() -> dict[str, float | str]:
    """``jit_compile_s``: compiling every kernel from cold, in a fresh process with an empty
    numba cache (``NUMBA_CACHE_DIR`` set to a new temporary directory)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile

    script = (
        "import json; from gaitlab.core import jit, kernels; s = jit.ensure_compiled();"
        " print(json.dumps([s.compiled, s.compile_seconds]))"
    )
    with tempfile.TemporaryDirectory(prefix="gaitlab-cold-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        env.pop("GAITLAB_NO_JIT", None)
        done = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600
        )
    if done.returncode != 0:
        return {"jit_error": done.stderr.strip().splitlines()[-1:][0] if done.stderr else "?"}
    compiled, seconds = json.loads(done.stdout.strip().splitlines()[-1])
    if not compiled:
        return {"jit_error": "numba is not in use (plain-Python fallback)"}
    return {"jit_compile_s": round(seconds, 2)}


def bench_startup(robot: str, *, timeout: float = 60.0) -> dict[str, float | str]:
    """``startup_s``: wall time from starting ``gaitlab serve`` (warm numba cache) to its first
    HTTP answer; the server is then stopped."""
    import signal
    import socket
    import subprocess
    import sys
    import urllib.error
    import urllib.request

    with socket.socket() as probe:  # a free port for the server
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "gaitlab.app.cli", "serve", "--robot", robot]
    start = time.perf_counter()
    server = subprocess.Popen(
        [*command, "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    answered = None
    try:
        while time.perf_counter() - start < timeout and server.poll() is None:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1.0).close()
            except urllib.error.HTTPError:
                pass  # an HTTP answer all the same (e.g. a token required)
            except OSError:
                time.sleep(0.02)
                continue
            answered = time.perf_counter() - start
            break
    finally:
        server.send_signal(signal.SIGINT)
        try:
            _, err = server.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            _, err = server.communicate()
    if answered is None:
        last = err.decode(errors="replace").strip().splitlines()[-1:] or ["no answer"]
        return {"startup_error": last[0]}
    return {"startup_s": round(answered, 2)}


SIM_BLOCK_TICKS = 150
"""Ticks per timed block of :func:`bench_simulation` (0.5 s simulated)."""


def bench_simulation(model: RobotModel, *, quick: bool = False) -> dict[str, float]:
    """The full loop (runner + generator + PyBullet at 300 Hz) against PyBullet's own stepping,
    in blocks of :data:`SIM_BLOCK_TICKS` ticks.

    ``sim_overhead_pct`` is what the loop adds to the physics steps it runs: the median over
    the blocks of (loop time - time in those steps) / time in those steps, each step timed in
    the loop (:meth:`~gaitlab.backends.pybullet_backend.PyBulletBackend.physics_timed`).

    ``sim_overhead_vs_bare_pct`` compares the loop with bare ``stepSimulation`` calls on the
    same scene, alternating with the loop's blocks (the bare steps are undone, so the robot
    walks on; alternating keeps a shared machine's drift out of the comparison). The bare
    steps hold the last targets, and a robot held still steps about a tenth faster than a
    walking one (contacts made and broken), so this figure also counts that difference.
    Saving and restoring the world for the undo are not timed: they cost about 17 us a step,
    and while they were, the loop looked 28-32 % over bare stepping instead of 49-55 %.

    ``episode_overhead_pct`` is the loop a tuning episode runs (:mod:`gaitlab.tune.episode`):
    every tick's snapshot recorded for the gait-quality metrics
    (:class:`~gaitlab.app.quality.QualityRecorder`) and the metrics measured at the end of
    each block, against the physics steps it ran; ``episode_tick_us`` its time per tick.
    """
    from gaitlab.app.quality import QualityRecorder
    from gaitlab.app.runner import Runner
    from gaitlab.backends.pybullet_backend import PyBulletBackend

    seconds = 2.0 if quick else 10.0
    blocks = max(2, round(seconds / (SIM_BLOCK_TICKS / 300.0)))
    clock = time.perf_counter
    full: list[float] = []
    stepped: list[float] = []
    bare: list[float] = []
    episode: list[float] = []
    episode_stepped: list[float] = []
    with PyBulletBackend(model) as backend:
        runner = Runner(GaitGenerator(model, GaitParams()), backend)
        runner.run_for(1.5)  # stand up and start walking before timing
        rate = 1.0 / backend.dt
        for _ in range(blocks):
            with backend.physics_timed() as physics:
                t0 = clock()
                runner.run_for(SIM_BLOCK_TICKS * backend.dt)
                full.append(clock() - t0)
            stepped.append(physics.seconds)
            bare.append(backend.step_physics_only(SIM_BLOCK_TICKS, undo=True))
            with backend.physics_timed() as physics:
                t0 = clock()
                recorder = QualityRecorder(rate, seconds=SIM_BLOCK_TICKS / rate, mass=model.mass)
                for _ in range(SIM_BLOCK_TICKS):
                    recorder.add(runner.step())
                measured = recorder.measure() is not None
                episode.append(clock() - t0)
            episode_stepped.append(physics.seconds)
        walking = runner.latest is not None and runner.latest.fall is None

    def overhead(baseline: list[float], loop: list[float] = full) -> float:
        return statistics.median(100.0 * (f - b) / b for f, b in zip(loop, baseline, strict=True))

    def per_tick_us(values: list[float]) -> float:
        return round(statistics.median(values) / SIM_BLOCK_TICKS * 1e6, 1)

    tick = statistics.median(full) / SIM_BLOCK_TICKS
    step = statistics.median(bare) / SIM_BLOCK_TICKS
    return {
        "sim_rtf": round(backend.dt / tick, 2),
        "physics_rtf": round(backend.dt / step, 2),
        "sim_overhead_pct": round(overhead(stepped), 1),
        "sim_overhead_vs_bare_pct": round(overhead(bare), 1),
        "sim_tick_us": per_tick_us(full),
        "sim_physics_step_us": per_tick_us(stepped),
        "physics_step_us": per_tick_us(bare),
        "episode_overhead_pct": round(overhead(episode_stepped, episode), 1),
        "episode_tick_us": per_tick_us(episode),
        "sim_blocks_timed": blocks,
        "sim_walking_at_end": int(walking and measured),
    }


def _renice_chromium(niceness: int = 15) -> None:
    """Lower the priority of this machine's chromium processes (the benchmark's browser).

    A real user's browser runs on their own machine with a GPU; here it renders WebGL in
    software on the same two cores as the server, and would otherwise measure the browser's
    CPU hunger rather than the server.
    """
    import os
    from pathlib import Path

    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if "chromium" in (proc / "comm").read_text():
                for task in (proc / "task").iterdir():
                    os.setpriority(os.PRIO_PROCESS, int(task.name), niceness)
        except (OSError, ValueError):
            continue


def bench_ui(
    model: RobotModel, *, quick: bool = False, nice_browser: bool = False
) -> dict[str, float | int | str]:
    """The web app as ``gaitlab serve`` runs it: the control loop (PyBullet) in its own process,
    one headless chromium connected and rendering.

    ``ui_frame_cpu_ms``: CPU time of the UI's render thread per rendered frame (30 Hz);
    ``param_latency_ms`` (median) and ``param_latency_ms_p99``: wall time from the UI sending a
    parameter change to the first control tick that uses it, across the process boundary;
    ``control_overrun_pct``: share of 300 Hz ticks that missed their deadline while the browser
    was connected; ``control_jitter_us_p99``: worst per-second 99th percentile of how late a
    tick started; ``ui_watchdog_trips``: times the control process stopped the robot because
    the UI went silent (goal 0).
    """
    import playwright.sync_api  # noqa: F401 - imported before the watchdog runs (see below)

    from gaitlab.app.control import ControlConfig, ControlProcess
    from gaitlab.app.web import GaitlabApp
    from gaitlab.app.web.browser import headless_page

    # (Importing playwright holds this process's interpreter for ~170 ms: with the control
    # process already watching, that alone looked like a hung UI.)
    seconds = 4.0 if quick else 15.0
    control = ControlProcess(ControlConfig(model.name, GaitParams(), "sim"), model)
    app = GaitlabApp(control.start(), port=0)
    try:
        if not control.wait_ready(120):
            raise GaitlabError("the control process did not start")
        freeze_heap()  # as `gaitlab serve` does
        control.watch()
        with headless_page(app):
            if nice_browser:
                _renice_chromium()
            time.sleep(2.0)  # stand-up, first meshes
            first = control.latest
            latencies, jitter = [], []
            t_end = time.monotonic() + seconds
            k = 0
            while time.monotonic() < t_end:
                k += 1
                params = GaitParams(stride_length=0.05 + 0.01 * (k % 3))
                control.set_params(params)
                t0 = time.monotonic()
                while control.latest.params != params and time.monotonic() - t0 < 1.0:
                    time.sleep(0.002)
                if control.param_latency is not None:
                    latencies.append(control.param_latency)
                jitter.append(control.latest.jitter_p99)
                time.sleep(0.2)
            snap, view = control.latest, control.view
            ticks = snap.tick - first.tick
            latencies.sort()
            figures = {
                "ui_frame_cpu_ms": round(app.frame_cpu_ms or float("nan"), 2),
                "ui_frames_per_s": round(app.frames / max(1e-9, snap.t), 1),
                "param_latency_ms": round(1000 * statistics.median(latencies), 2),
                "param_latency_ms_p99": round(
                    1000 * latencies[int(0.99 * (len(latencies) - 1))], 2
                ),
                "control_overrun_pct": round(
                    100.0 * (snap.overruns - first.overruns) / max(1, ticks), 2
                ),
                "control_jitter_us_p99": round(1e6 * max(jitter), 1),
                "control_rate_hz": round(snap.tick_rate, 1),
                "ui_watchdog_trips": view.ui_watchdog_trips if view is not None else -1,
                "control_gc_pause_ms_max": round(1e3 * view.gc_pause_max, 2) if view else -1,
                "ui_seconds_timed": seconds,
            }
    except GaitlabError as exc:
        return {"ui_error": str(exc)}
    finally:
        app.close()
    return figures


def bench_serial_under_ui_load(
    model: RobotModel, *, pages: int = 5, nice_browser: bool = False, c_firmware: bool = False
) -> dict[str, float | str]:
    """``serial_link_lost_under_ui_load``: link-lost events while ``pages`` headless browsers
    load the page one after another, with the serial backend (armed, trotting) on the firmware
    emulator in a process of its own and the control loop in the control process (goal 0)."""
    from gaitlab.app.control import ControlConfig, ControlProcess
    from gaitlab.app.web import GaitlabApp
    from gaitlab.app.web.browser import headless_page
    from gaitlab.serial.firmware_bench import FIRMWARE_HOST
    from gaitlab.serial.process import device_process, emulator_process

    if c_firmware and not FIRMWARE_HOST.is_file():
        return {}  # `make -C firmware host` builds it
    device_cm = (
        device_process([str(FIRMWARE_HOST)], what="the C firmware")
        if c_firmware
        else emulator_process(model.name)
    )
    try:
        with device_cm as device:
            config = ControlConfig(model.name, GaitParams(), "serial", device=device)
            control = ControlProcess(config, model)
            app = GaitlabApp(control.start(), port=0)
            try:
                if not control.wait_ready(120):
                    raise GaitlabError("the control process did not start")
                freeze_heap()
                control.watch()
                deadline = time.monotonic() + 20.0
                while not control.status.link_ok and time.monotonic() < deadline:
                    time.sleep(0.05)
                control.arm()
                while not control.status.armed and time.monotonic() < deadline:
                    time.sleep(0.05)
                losses0 = control.status.stats.get("link_losses", 0.0)
                for _ in range(pages):
                    with headless_page(app) as page:
                        if nice_browser:
                            _renice_chromium()
                        page.wait_for_load_state("load")
                        time.sleep(1.0)
                time.sleep(0.5)
                status = control.status
                return {
                    "serial_link_lost_under_ui_load": int(
                        status.stats.get("link_losses", 0.0) - losses0
                    ),
                    "serial_under_ui_load_armed_at_end": int(status.armed),
                }
            finally:
                app.close()
    except GaitlabError as exc:
        return {"serial_ui_error": str(exc)}


def run_bench(
    model: RobotModel,
    *,
    quick: bool = False,
    sections: tuple[str, ...] = ("generator", "sim", "ui", "serial", "tune"),
) -> dict[str, float | int | str]:
    """All benchmark figures (``sections`` picks a subset)."""
    figures: dict[str, float | int | str] = {}
    if "generator" in sections:
        figures.update(bench_generator(model, quick=quick))
        if not quick:  # a cold compile takes tens of seconds: not part of the smoke test
            figures.update(bench_jit_compile())
        figures.update(bench_startup(model.name))
    if "sim" in sections:
        figures.update(bench_simulation(model, quick=quick))
    if "serial" in sections:
        from gaitlab.serial.bench import bench_framing, bench_serial, check_device_seconds
        from gaitlab.serial.firmware_bench import bench_serial_c

        figures.update(bench_serial(quick))
        figures.update(bench_serial_c(model, quick=quick))  # {} unless `make -C firmware host`
        figures.update(check_device_seconds(model.name))
        figures.update(bench_framing(2_000 if quick else 20_000))
    if "tune" in sections:
        from gaitlab.tune import bench_tune

        figures.update(bench_tune(model, quick=quick))
    if "ui" in sections:
        figures.update(bench_ui(model, quick=quick))
        pages = 2 if quick else 5
        figures.update(bench_serial_under_ui_load(model, pages=pages))
        niced = bench_serial_under_ui_load(model, pages=pages, nice_browser=True)
        figures["serial_link_lost_under_ui_load_browser_niced"] = niced.get(
            "serial_link_lost_under_ui_load", -1
        )
        # The same with the native C firmware as the device (if built): the Python emulator's
        # own process, not the host, lost the link's timing in the measurements so far.
        native = bench_serial_under_ui_load(model, pages=pages, c_firmware=True)
        if native:
            figures["serial_c_link_lost_under_ui_load"] = native.get(
                "serial_link_lost_under_ui_load", -1
            )
        niced = bench_ui(model, quick=quick, nice_browser=True)
        figures["control_overrun_pct_browser_niced"] = niced.get(
            "control_overrun_pct", float("nan")
        )
    return figures
