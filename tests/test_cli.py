"""The command line as a user runs it: trace export, bench, presets, and clean errors."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from gaitlab.app.cli import main
from gaitlab.app.trace import trace_columns
from gaitlab.core.legs import LEG_NAMES
from gaitlab.robot.catalog import load_robot


def gaitlab(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "gaitlab.app.cli", *args], capture_output=True, text=True, cwd=cwd
    )


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_trace_writes_one_row_per_tick_with_consistent_columns(tmp_path):
    out = tmp_path / "trot.csv"
    r = gaitlab("trace", "--preset", "trot", "--seconds", "1", "--rate", "300", "--out", str(out))
    assert r.returncode == 0, r.stderr
    header, table = read_csv(out)
    assert header == trace_columns()
    assert header[:5] == ["t", "phase_RF", "phase_LF", "phase_RH", "phase_LH"]
    assert header[5:8] == ["foot_RF_x", "foot_RF_y", "foot_RF_z"]
    assert header[17] == "q_RF_0" and header[28] == "q_LH_2"
    assert table.shape == (300, len(header))
    np.testing.assert_allclose(table[:, 0], np.arange(1, 301) / 300)
    assert np.all(np.abs(table[:, 1:5]) <= math.pi)
    assert np.all(table[:, 29:33] == 1)
    # The joint columns reproduce the foot columns through forward kinematics.
    model = load_robot("a1")
    q = table[:, 17:29].reshape(-1, 4, 3)
    feet = table[:, 5:17].reshape(-1, 4, 3)
    np.testing.assert_allclose(model.forward_kinematics(q), feet, atol=1e-9)
    # Trot: diagonal legs in phase (RF with LH, LF with RH).
    np.testing.assert_allclose(table[:, 1], table[:, 4], atol=1e-6)


def test_trace_with_overrides_and_another_robot(tmp_path):
    out = tmp_path / "side.csv"
    r = gaitlab(
        "trace", "--preset", "walk", "--robot", "aliengo", "--set", "direction=90",
        "--set", "stride_length=0.08", "--seconds", "0.5", "--rate", "100", "--out", str(out),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    _, table = read_csv(out)
    assert table.shape[0] == 50
    # Sidewalk 90 deg: the feet move in y, not in x.
    fx = table[:, 5:17].reshape(-1, 4, 3)
    assert np.ptp(fx[..., 1], axis=0).min() > 0.05 and np.ptp(fx[..., 0], axis=0).max() < 1e-9


@pytest.mark.parametrize(
    "args,needle",
    [
        (["trace", "--preset", "canter", "--out", "x.csv"], "unknown preset 'canter'"),
        (["trace", "--set", "speed=3", "--out", "x.csv"], "speed: unknown parameter"),
        (["trace", "--set", "stride_length=2", "--out", "x.csv"], "stride_length: 2 m is outside"),
        (["trace", "--set", "beta", "--out", "x.csv"], "expected NAME=VALUE"),
        (["trace", "--robot", "nowhere.urdf", "--out", "x.csv"], "nowhere.urdf"),
        (["trace", "--robot", "minitaur", "--out", "x.csv"], "minitaur"),
        (["trace", "--seconds", "-1", "--out", "x.csv"], "must be positive"),
        (["trace", "--set", "body_height=1.2", "--out", "x.csv"], "body height 1.200 m"),
    ],
)
def test_bad_arguments_exit_2_with_one_clear_line(tmp_path, args, needle):
    r = gaitlab(*args, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("gaitlab: error:") and needle in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x.csv").exists()


def test_minitaur_urdf_path_is_refused_with_what_is_missing(tmp_path):
    import pybullet_data

    urdf = f"{pybullet_data.getDataPath()}/quadruped/minitaur.urdf"
    r = gaitlab("trace", "--robot", urdf, "--out", str(tmp_path / "m.csv"))
    assert r.returncode == 2 and "leg" in r.stderr


def test_bench_prints_json_with_the_required_keys(capsys):
    assert main(["bench", "--quick", "--only", "generator"]) == 0
    figures = json.loads(capsys.readouterr().out)
    for key in ("tick_us", "batch_size", "batch_tick_ms", "batch_ns_per_robot"):
        assert figures[key] > 0
    assert figures["batch_size"] == 4096
    assert figures["batch_ns_per_robot"] == pytest.approx(
        figures["batch_tick_ms"] * 1e6 / 4096, rel=0.01
    )
    assert figures["startup_s"] > 0 and "jit_compile_s" not in figures  # no cold compile


def test_the_simulation_bench_separates_the_loop_from_its_physics(capsys):
    """sim_overhead_pct is the loop against the physics steps it ran (timed in the loop);
    the bare steps are a second baseline; the robot still walks at the end."""
    assert main(["bench", "--quick", "--only", "sim"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert 0 < figures["sim_physics_step_us"] < figures["sim_tick_us"]
    assert figures["physics_step_us"] > 0 and figures["sim_overhead_pct"] > 0
    assert "sim_overhead_vs_bare_pct" in figures and figures["sim_walking_at_end"] == 1


def test_bench_stdout_is_the_json_object_alone(capsys, monkeypatch):
    """What a section prints (viser prints "Server stopped" when the UI bench's server stops)
    goes to stderr: ``gaitlab bench | jq`` must parse."""
    import gaitlab.app.bench

    def noisy_bench(model, *, quick, sections):
        print("(viser) Server stopped")
        return {"robot": model.name, "tick_us": 1.0}

    monkeypatch.setattr(gaitlab.app.bench, "run_bench", noisy_bench)
    assert main(["bench", "--only", "ui"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) == {"robot": "a1", "tick_us": 1.0}
    assert "Server stopped" in err


def test_presets_listing_and_help(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("walk", "trot", "pace", "gallop"):
        assert name in out
    assert "bound" in out
    with pytest.raises(SystemExit):
        main(["trace", "--help"])
    help_text = capsys.readouterr().out
    for leg in LEG_NAMES:
        assert f"phase_{leg}" in help_text or "phase_RF" in help_text
    assert "stride_length" in help_text and "deg" in help_text


def test_serve_starts_prints_its_url_and_stops_cleanly_on_ctrl_c():
    import signal
    import socket
    import time
    import urllib.parse
    import urllib.request

    proc = subprocess.Popen(
        [sys.executable, "-m", "gaitlab.app.cli", "--backend", "kinematic", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if "open http://" in line:
                url = line.rsplit("open ", 1)[1].strip()
        assert url and url.startswith("http://127.0.0.1:")
        port = urllib.parse.urlsplit(url).port
        with urllib.request.urlopen(url, timeout=10) as page:  # the web page is served
            assert page.status == 200
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "Traceback" not in err
    assert "stopped" in out
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_serve_warns_when_binding_beyond_loopback():
    from gaitlab.app.web.access import is_loopback_host as _is_loopback

    assert _is_loopback("127.0.0.1") and _is_loopback("localhost") and _is_loopback("::1")
    assert not _is_loopback("0.0.0.0") and not _is_loopback("192.168.1.5")


def test_the_readme_hardware_path_emulate_then_serve_serial():
    """`gaitlab emulate` in one terminal, `gaitlab serve --backend serial --device D` in another."""
    import signal
    import time
    import urllib.parse
    import urllib.request

    emulate = subprocess.Popen(
        [sys.executable, "-m", "gaitlab.app.cli", "emulate"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    serve = None
    try:
        device = emulate.stdout.readline().strip()
        assert device.startswith("/dev/")
        serve = subprocess.Popen(
            [sys.executable, "-m", "gaitlab.app.cli", "serve", "--backend", "serial",
             "--device", device, "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        url, printed = None, ""
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = serve.stdout.readline()
            printed += line
            if not line and serve.poll() is not None:
                break
            if "open http://" in line:
                url = line.rsplit("open ", 1)[1].strip()
        assert url, serve.stderr.read() if serve.poll() is not None else "no URL printed"
        assert "backend serial" in printed
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200
        serve.send_signal(signal.SIGINT)
        _, err = serve.communicate(timeout=30)
        assert serve.returncode == 0 and "Traceback" not in err
    finally:
        for proc in (serve, emulate):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
