"""Files gaitlab writes and reads stay safe: regular files only, atomic, bounded, no lost updates.

Issue 8: output paths that are devices, FIFOs, sockets, symlinks or unwritable; a trace held in
memory; hostile preset files; racing saves; temporary files left by ``kill -9``; a name with a
trailing newline.
"""

from __future__ import annotations

import json
import os
import resource
import socket
import stat
import subprocess
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

import gaitlab.app.trace as trace_module
from gaitlab.app.cli import main
from gaitlab.app.trace import run_trace, stream_trace_csv, trace_columns
from gaitlab.atomicfile import OutputExistsError, atomic_write_bytes, atomic_writer
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError, OutputFileError, PresetError
from gaitlab.robot.catalog import load_robot
from gaitlab.robot.generator import GaitGenerator, GaitSample
from gaitlab.robot.presets import (
    MAX_PRESET_BYTES,
    Preset,
    PresetExistsError,
    PresetLibrary,
    check_preset_name,
    load_preset,
    preset_from_json,
    preset_to_json,
    save_preset,
)

DEAD_PID = 4_194_305
"""Above the Linux kernel's PID_MAX_LIMIT (2**22): no process can have it."""
FAILING = ["--set", "stride_length=0.3", "--set", "body_height=0.37"]
"""Overrides under which some A1 ticks leave the knee limits (exercises the ok_* = 0 path)."""


@pytest.fixture(autouse=True)
def user_presets(tmp_path, monkeypatch):
    """Every test gets its own empty user preset folder (never the real one)."""
    directory = tmp_path / "user_presets"
    monkeypatch.setenv("GAITLAB_PRESET_DIR", str(directory))
    return directory


@pytest.fixture(scope="module")
def a1():
    return load_robot("a1")


def limit_memory():
    """For a child process: a regression that reads /dev/zero fails with MemoryError, not OOM."""
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))


def gaitlab_guarded(*args, env=None):
    """``gaitlab ARGS`` in a child with 1 GiB of memory and 120 s: a hang or a runaway read
    (the bugs under test) fails the test instead of the machine."""
    return subprocess.run(
        [sys.executable, "-m", "gaitlab.app.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        preexec_fn=limit_memory,
        timeout=120,
    )


def trace_cli(capsys, out, *extra):
    code = main(["trace", "--seconds", "0.1", "--rate", "100", *extra, "--out", str(out)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def assert_one_line_error(code, err_lines, *needles):
    assert code == 2
    assert len(err_lines) == 1, err_lines
    assert err_lines[0].startswith("gaitlab: error: ")
    for needle in needles:
        assert needle in err_lines[0]


def make_node(path, kind):
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "socket":
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(path))
        sock.close()
    else:
        try:
            os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 7))  # the /dev/full device
        except PermissionError:
            pytest.skip("creating a device node needs CAP_MKNOD")


# 1. Output files -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kind,what",
    [("device", "character device"), ("fifo", "FIFO"), ("socket", "socket")],
)
def test_trace_out_refuses_a_device_fifo_or_socket_and_leaves_it_alone(
    tmp_path, capsys, kind, what
):
    node = tmp_path / "node"
    make_node(node, kind)
    before = os.lstat(node)
    code, _, err = trace_cli(capsys, node)
    assert_one_line_error(code, err, str(node), what, "regular files")
    after = os.lstat(node)
    assert (after.st_ino, stat.S_IFMT(after.st_mode)) == (
        before.st_ino,
        stat.S_IFMT(before.st_mode),
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["node"]  # no temp file either


def test_a_symlink_is_followed_and_stays_a_symlink(tmp_path):
    target = tmp_path / "data" / "run.csv"
    target.parent.mkdir()
    target.write_bytes(b"old\n")
    target.chmod(0o640)
    link = tmp_path / "latest.csv"
    link.symlink_to(target)
    atomic_write_bytes(link, b"new\n")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_bytes() == b"new\n" and stat.S_IMODE(target.stat().st_mode) == 0o640
    assert sorted(p.name for p in target.parent.iterdir()) == ["run.csv"]
    # A dangling link creates its target (as a shell's `>` does); the link stays.
    dangling = tmp_path / "next.csv"
    dangling.symlink_to(tmp_path / "data" / "next_run.csv")
    atomic_write_bytes(dangling, b"x\n")
    assert dangling.is_symlink() and (tmp_path / "data" / "next_run.csv").read_bytes() == b"x\n"


def test_a_symlink_to_a_fifo_is_refused(tmp_path, capsys):
    os.mkfifo(tmp_path / "pipe")
    link = tmp_path / "out.csv"
    link.symlink_to(tmp_path / "pipe")
    code, _, err = trace_cli(capsys, link)
    assert_one_line_error(code, err, f"out.csv -> {tmp_path / 'pipe'}", "FIFO")
    assert link.is_symlink() and stat.S_ISFIFO(os.stat(tmp_path / "pipe").st_mode)


@pytest.mark.parametrize(
    "where,needle",
    [
        ("{tmp}", "is a directory"),
        ("{tmp}/no/such/x.csv", "does not exist"),
        ("/proc/gaitlab-missing/x.csv", "does not exist"),
        ("/sys/gaitlab-x.csv", "cannot write"),  # sysfs: no new files, not even for root
    ],
)
def test_unwritable_out_paths_are_one_line_and_exit_2(tmp_path, capsys, where, needle):
    out = where.format(tmp=tmp_path)
    for root, probe in (("/proc/", "/proc/self"), ("/sys/", "/sys/kernel")):
        if out.startswith(root) and not os.path.isdir(probe):
            pytest.skip(f"{root} is not mounted")
    code, _, err = trace_cli(capsys, out)
    assert_one_line_error(code, err, str(out), needle)
    assert not (tmp_path / "no").exists()  # missing parents are not created for --out


def test_new_files_honour_the_umask_and_replaced_files_keep_their_mode(tmp_path):
    old_umask = os.umask(0o027)
    try:
        atomic_write_bytes(tmp_path / "new.csv", b"1\n")
        PresetLibrary(user_dir=tmp_path / "lib").save(Preset("mine", GaitParams()))
        existing = tmp_path / "shared.csv"
        existing.write_bytes(b"old\n")
        existing.chmod(0o664)
        atomic_write_bytes(existing, b"new\n")
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE((tmp_path / "new.csv").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "lib" / "mine.json").stat().st_mode) == 0o640
    assert stat.S_IMODE(existing.stat().st_mode) == 0o664 and existing.read_bytes() == b"new\n"


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp_file(tmp_path, exc):
    path = tmp_path / "out.csv"
    path.write_bytes(b"old\n")
    with pytest.raises(type(exc)), atomic_writer(path) as fh:
        fh.write(b"half a fi")
        raise exc
    assert path.read_bytes() == b"old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_output_errors_are_gaitlab_and_os_errors(tmp_path):
    with pytest.raises(OutputFileError) as info:
        atomic_write_bytes(tmp_path / "missing" / "x", b"")
    assert isinstance(info.value, GaitlabError) and isinstance(info.value, OSError)
    assert str(tmp_path / "missing" / "x") in str(info.value)


def test_save_preset_needs_an_existing_directory_but_the_library_makes_its_own(tmp_path):
    with pytest.raises(PresetError, match="does not exist"):
        save_preset(tmp_path / "nowhere" / "p.json", Preset("p", GaitParams()))
    assert not (tmp_path / "nowhere").exists()
    lib = PresetLibrary(user_dir=tmp_path / "deep" / "user")
    lib.save(Preset("p", GaitParams(beta=3.0)))
    assert lib.load("p").params.beta == 3.0


# 2. Streaming traces ---------------------------------------------------------------------------


def reference_trace(model, params, *, ticks, rate):
    """The CSV text and failure summary as gaitlab 0.1 wrote them (whole table in memory)."""
    gen = GaitGenerator(model, params, dt=1.0 / rate)
    lines = [",".join(trace_columns())]
    failed, failures = 0, ()
    for _ in range(ticks):
        s = gen.step()
        ok = (s.reachable & s.within_limits)[0]
        floats = [s.t, *s.phase[0], *s.feet[0].reshape(-1), *s.q[0].reshape(-1)]
        lines.append(",".join([repr(float(v)) for v in floats] + [str(int(v)) for v in ok]))
        if not ok.all():
            failed += 1
            if not failures:
                failures = tuple(model.ik.solve(s.feet[0]).describe_failures())
    return "\n".join(lines) + "\n", failed, failures


def test_streamed_trace_is_identical_to_the_in_memory_format(tmp_path, a1):
    params = GaitParams(stride_length=0.3, body_height=0.37)
    # 600 ticks: more than two blocks, so block boundaries are crossed.
    expected, failed, failures = reference_trace(a1, params, ticks=600, rate=300)
    assert failed > 0  # the ok_* = 0 path is covered
    summary = stream_trace_csv(tmp_path / "t.csv", a1, params, seconds=2.0, rate=300)
    assert (tmp_path / "t.csv").read_text() == expected
    assert (summary.ticks, summary.failed_ticks, summary.failures) == (600, failed, failures)
    in_memory = run_trace(a1, params, seconds=2.0, rate=300)
    assert in_memory.table.shape == (600, len(trace_columns()))
    assert (in_memory.failed_ticks, in_memory.failures) == (failed, failures)


def test_trace_command_prints_the_same_summary_and_warning(tmp_path, capsys, a1):
    out = tmp_path / "t.csv"
    code, stdout, err = trace_cli(capsys, out, "--preset", "trot", *FAILING)
    assert code == 0
    assert stdout == f"wrote 10 ticks of trot on {a1.name} to {out}\n"
    params = GaitParams(stride_length=0.3, body_height=0.37)
    expected, failed, failures = reference_trace(a1, params, ticks=10, rate=100)
    assert out.read_text() == expected
    if failed:
        assert err == [
            f"warning: {failed} ticks had unreachable foot targets or joint-limit violations "
            f"(ok_* columns are 0 there); first: {'; '.join(failures)}"
        ]
    else:
        assert err == []


class CheapGenerator:
    """Stands in for GaitGenerator: same samples every tick, only the time moves (fast)."""

    ticks = 0
    on_tick = None

    def __init__(self, model, params, *, dt):
        self.dt, self.t = dt, 0.0
        self.arrays = {
            "phase": np.linspace(-3.0, 3.0, 4)[None],
            "feet": np.linspace(-0.3, 0.3, 12).reshape(1, 4, 3),
            "q": np.linspace(-2.0, 2.0, 12).reshape(1, 4, 3),
            "reachable": np.ones((1, 4), bool),
            "within_limits": np.ones((1, 4), bool),
        }

    def step(self):
        self.t += self.dt
        CheapGenerator.ticks += 1
        if CheapGenerator.on_tick is not None:
            CheapGenerator.on_tick(CheapGenerator.ticks)
        return GaitSample(t=self.t, **self.arrays)


@pytest.fixture
def cheap_generator(monkeypatch):
    CheapGenerator.ticks, CheapGenerator.on_tick = 0, None
    monkeypatch.setattr(trace_module, "GaitGenerator", CheapGenerator)
    return CheapGenerator


def test_a_long_trace_runs_in_constant_memory(tmp_path, a1, cheap_generator):
    ticks = 12_000
    table_bytes = ticks * len(trace_columns()) * 8
    tracemalloc.start()
    try:
        summary = stream_trace_csv(tmp_path / "long.csv", a1, GaitParams(), seconds=40, rate=300)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    file_bytes = (tmp_path / "long.csv").stat().st_size
    assert summary.ticks == ticks and file_bytes > table_bytes
    # Holding the table (or the text) would need more than table_bytes; blocks need a fraction.
    assert peak < table_bytes / 3, (peak, table_bytes)


def test_an_interrupted_trace_leaves_no_partial_file_and_no_temp_file(
    tmp_path, a1, cheap_generator
):
    out = tmp_path / "run.csv"
    out.write_bytes(b"previous run\n")
    seen = {}

    def interrupt(tick):
        if tick == 2000:
            (temp,) = [p for p in tmp_path.iterdir() if p.name.startswith(".run.csv.")]
            seen["temp_bytes"] = temp.stat().st_size
            raise KeyboardInterrupt

    cheap_generator.on_tick = interrupt
    with pytest.raises(KeyboardInterrupt):
        stream_trace_csv(out, a1, GaitParams(), seconds=100, rate=300)
    assert seen["temp_bytes"] > 1000  # rows were on disk already, not in memory
    assert out.read_bytes() == b"previous run\n"
    assert [p.name for p in tmp_path.iterdir()] == ["run.csv"]


# 3. Hostile preset files -----------------------------------------------------------------------


def preset_with_beta(literal):
    """Preset text whose beta is the JSON number ``literal``, verbatim."""
    head = '{"schema": "gaitlab-preset", "version": 1, "name": "h", "params": {"beta": '
    return head + literal + "}}"


@pytest.mark.parametrize(
    "text,needle",
    [
        ("[" * 30_000 + "]" * 30_000, "nested 30000 levels deep"),
        ('{"params": ' + "[" * 20 + "]" * 20 + "}", "nested 21 levels deep"),
        (preset_with_beta("9" * 400), "400 digits"),  # was OverflowError
        (preset_with_beta("-" + "1" * 5000), "5000 digits"),  # was ValueError
        (preset_with_beta("1e400"), "finite"),  # would be inf
    ],
)
def test_hostile_json_is_a_preset_error(text, needle):
    with pytest.raises(PresetError, match=needle) as info:
        preset_from_json(text, source="hostile.json")
    assert str(info.value).startswith("hostile.json: ") and "\n" not in str(info.value)


def test_brackets_inside_strings_do_not_count_as_nesting():
    text = json.dumps(
        {
            "schema": "gaitlab-preset",
            "version": 1,
            "name": "b",
            "description": "[[[[{{{{" * 10 + '\\"[',
            "params": {"gait": "custom", "phase_offsets": [0, 90, 180, 270]},
        }
    )
    assert preset_from_json(text).description.startswith("[[[[{{{{")


def test_presets_listing_shows_bad_files_with_their_reason_and_exits_0(user_presets):
    lib = PresetLibrary()
    lib.save(Preset("good", GaitParams(), "a fine gait"))
    (user_presets / "deep.json").write_text("[" * 30_000 + "]" * 30_000)
    (user_presets / "bigint.json").write_text(preset_with_beta("9" * 400))
    (user_presets / "huge.json").write_text(preset_with_beta("9" * 5000))
    os.mkfifo(user_presets / "pipe.json")
    (user_presets / "zero.json").symlink_to("/dev/zero")
    r = gaitlab_guarded("presets")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    lines = r.stdout.splitlines()
    by_name = {line.split()[0]: line for line in lines if not line.startswith("user presets:")}
    assert by_name["good"].split(None, 2) == ["good", "user", "a fine gait"]
    for name, reason in [
        ("deep", "nested"),
        ("bigint", "400 digits"),
        ("huge", "5000 digits"),
        ("pipe", "FIFO"),
        ("zero", "character device"),
    ]:
        word, kind, rest = by_name[name].split(None, 2)
        assert (word, kind) == (name, "user") and rest.startswith("(invalid: ") and reason in rest
    assert {"walk", "trot", "pace", "gallop"} <= set(by_name)
    # The same through the API (the web app's dropdown still gets every name).
    entries = {e.name: e for e in lib.entries()}
    assert entries["good"].error is None and entries["good"].kind == "user"
    assert entries["trot"].kind == "bundled" and entries["trot"].error is None
    assert "nested" in entries["deep"].error
    assert {"good", "deep", "pipe", "zero"} <= set(lib.names())


# 4. Reading only regular files, only so much ---------------------------------------------------


@pytest.mark.parametrize("kind,what", [("fifo", "a FIFO"), ("zero", "a character device")])
def test_a_preset_path_that_is_a_fifo_or_a_device_is_refused_without_reading(tmp_path, kind, what):
    path = tmp_path / f"{kind}.json"
    if kind == "fifo":
        os.mkfifo(path)  # opening it for reading would block until a writer comes
    else:
        path.symlink_to("/dev/zero")  # reading it would never end
    r = gaitlab_guarded("trace", "--preset", str(path), "--out", str(tmp_path / "x.csv"))
    assert_one_line_error(r.returncode, r.stderr.strip().splitlines(), str(path), what)
    assert not (tmp_path / "x.csv").exists()


def test_load_preset_checks_the_type_of_the_opened_file(tmp_path, monkeypatch):
    # A FIFO swapped in between the stat and the open: the fstat of the opened fd catches it
    # (and O_NONBLOCK kept the open from waiting for a writer).
    good = tmp_path / "good.json"
    good.write_text(preset_to_json(Preset("good", GaitParams())))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    real_open = os.open

    def open_the_fifo_instead(path, flags, *args):
        assert flags & os.O_NONBLOCK, "a blocking open of a FIFO would hang here"
        return real_open(fifo, flags, *args)

    monkeypatch.setattr(os, "open", open_the_fifo_instead)
    with pytest.raises(PresetError, match="FIFO"):
        load_preset(good)


def test_a_huge_preset_file_is_refused_after_reading_at_most_the_limit(tmp_path):
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(256 * 1024 * 1024)  # sparse: costs no disk
    tracemalloc.start()
    try:
        with pytest.raises(PresetError, match="too large"):
            load_preset(big)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * MAX_PRESET_BYTES


# 5. No lost update -----------------------------------------------------------------------------


def test_racing_saves_of_a_new_name_have_exactly_one_winner(tmp_path):
    lib = PresetLibrary(user_dir=tmp_path / "lib")
    writers = 8
    for round_ in range(5):
        name = f"race{round_}"
        barrier = threading.Barrier(writers)
        outcome = {}

        def save(i, name=name, barrier=barrier, outcome=outcome):
            preset = Preset(name, GaitParams(beta=1.0 + i / 10), f"writer {i}")
            barrier.wait()
            try:
                lib.save(preset)
                outcome[i] = preset
            except PresetExistsError:
                outcome[i] = None

        threads = [threading.Thread(target=save, args=(i,)) for i in range(writers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        winners = [p for p in outcome.values() if p is not None]
        assert len(outcome) == writers and len(winners) == 1
        assert (tmp_path / "lib" / f"{name}.json").read_text() == preset_to_json(winners[0])
    assert all(not p.name.endswith(".tmp") for p in (tmp_path / "lib").iterdir())


def test_create_never_overwrites_a_file_that_appears_while_writing(tmp_path):
    path = tmp_path / "p.json"
    with pytest.raises(OutputExistsError), atomic_writer(path, exclusive=True) as fh:
        fh.write(b"mine")
        path.write_bytes(b"theirs")  # another process wins meanwhile
    assert path.read_bytes() == b"theirs"
    assert [p.name for p in tmp_path.iterdir()] == ["p.json"]


# 6. Stale temporary files ----------------------------------------------------------------------


def test_stale_temp_files_are_removed_when_listing_and_saving(user_presets):
    user_presets.mkdir()
    old = time.time() - 11 * 60

    def temp(name, mtime=None):
        path = user_presets / name
        path.write_bytes(b"{")
        if mtime is not None:
            os.utime(path, (mtime, mtime))
        return path

    removed = [
        temp(f".walk2.json.{DEAD_PID}.1a2b3c4d.tmp"),  # its writer is gone
        temp(f".mine.json.{os.getpid()}.00ff00ff.tmp", old),  # untouched for 11 min
        temp(".mine.json.k2j4_x9q.tmp", old),  # older naming, no pid: by age only
    ]
    kept = [
        temp(f".mine.json.{os.getpid()}.deadbeef.tmp"),  # a save in progress
        temp(".mine.json.k2j4_x9q0.tmp"),  # no pid, fresh
        temp(".notes.tmp", old),  # not a preset temp file
        temp(f".run.csv.{DEAD_PID}.1a2b3c4d.tmp"),  # not a preset temp file
    ]
    PresetLibrary().names()
    assert not any(p.exists() for p in removed)
    assert all(p.exists() for p in kept)
    again = temp(f".x.json.{DEAD_PID}.0badf00d.tmp")
    PresetLibrary().save(Preset("x", GaitParams()))
    assert not again.exists() and (user_presets / "x.json").is_file()


def test_a_save_killed_mid_write_leaves_a_temp_file_the_next_listing_removes(user_presets):
    user_presets.mkdir()
    # os._exit inside the write: no cleanup runs, as with kill -9.
    code = (
        "import os, sys; from gaitlab.atomicfile import atomic_writer\n"
        "with atomic_writer(sys.argv[1]) as fh:\n"
        "    fh.write(b'{'); fh.flush(); os._exit(9)\n"
    )
    target = user_presets / "killed.json"
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], stderr=subprocess.PIPE)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 9, stderr
    (left,) = list(user_presets.iterdir())
    assert left.name.startswith(f".killed.json.{proc.pid}.") and left.name.endswith(".tmp")
    assert "killed" not in PresetLibrary().names()
    assert list(user_presets.iterdir()) == []


# 7. Names --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["trot\n", "my_gait\n", "\nx", "a\nb"])
def test_a_name_with_a_newline_is_refused(tmp_path, name):
    with pytest.raises(PresetError, match="preset name"):
        check_preset_name(name)
    doc = json.loads(preset_to_json(Preset("ok", GaitParams())))
    doc["name"] = name
    with pytest.raises(PresetError, match="preset name"):
        preset_from_json(json.dumps(doc), source="upload")
    lib = PresetLibrary(user_dir=tmp_path / "lib")
    with pytest.raises(PresetError, match="preset name"):
        lib.save(Preset(name, GaitParams()))
    assert not (tmp_path / "lib").exists()


def test_a_file_whose_stem_ends_in_a_newline_is_not_a_preset_name(tmp_path):
    lib = PresetLibrary(user_dir=tmp_path)
    (tmp_path / "sneaky\n.json").write_text(preset_to_json(Preset("sneaky", GaitParams())))
    assert "sneaky\n" not in lib.names() and "sneaky" not in lib.names()
