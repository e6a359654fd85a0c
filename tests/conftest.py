"""Shared fixtures for the core tests: a sessions root in tmp_path, the CLI runner, real subprocesses.

Nothing here is autouse: every test that touches sessions asks for ``root`` (which also points
UAVQ_SESSIONS_DIR at it), so no test can write to the repository's sessions/ folder.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

import pytest
import typer.testing
from typer.testing import CliRunner

from uavq_cli.config import build_config
from uavq_cli.session import create_session, open_session

# typer's CliRunner makes the click command of a Typer app again on every invoke, evaluating every command's
# signature anew (20 ms for the whole app, on each of the suite's in-process invocations); the console
# script makes it once a process, and so, with this cache, does a test process. (typer.testing looks the
# function up by this name on every invoke; the assert says when a typer release stops doing so.)
assert callable(getattr(typer.testing, "_get_command", None)), "typer.testing._get_command is gone: drop its cache"
typer.testing._get_command = functools.cache(typer.testing._get_command)

# A shell without job control starts background commands with SIGINT ignored, and children inherit an
# ignored signal: the uavq processes the Ctrl-C tests interrupt would then never see it. Take it back, so
# that the suite behaves the same from a terminal, a script's background job or CI.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


# Every test's files (tmp_path, and so every session root) live in memory when the machine has a tmpfs at
# /dev/shm: the sessions fsync every committed step, as they must, and on a shared VM's disk those waits were
# half the crash tests' wall time (21 s against 12 s on tmpfs for the same two tests). The code still calls
# fsync and the files are real files; what no test can check (a power cut) is all that changes.
# UAVQ_TEST_TMP=DIR puts them under DIR instead (e.g. on the disk); --basetemp wins over both. A run that
# fails keeps its files and says where; a run that passes removes them.
_MEMORY_TMP: list[Path] = []


@pytest.hookimpl(tryfirst=True)  # before pytest's own tmpdir plugin reads --basetemp
def pytest_configure(config):
    if config.option.basetemp is not None or hasattr(config, "workerinput"):
        return  # given by hand, or an xdist worker (its controller hands it popen-gwN under its own)
    where = os.environ.get("UAVQ_TEST_TMP") or "/dev/shm"
    if not (os.path.isdir(where) and os.access(where, os.W_OK)):
        return
    base = Path(tempfile.mkdtemp(prefix="uavq-tests-", dir=where))
    _MEMORY_TMP.append(base)
    config.option.basetemp = str(base / "t")


def pytest_sessionfinish(session, exitstatus):
    if not _MEMORY_TMP or hasattr(session.config, "workerinput"):
        return
    base = _MEMORY_TMP.pop()
    if exitstatus == 0:
        shutil.rmtree(base, ignore_errors=True)
    else:
        tr = session.config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            tr.ensure_newline()
            tr.write_line(f"the tests' files are kept in {base} (remove it when done)")


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    """A fresh sessions root; UAVQ_SESSIONS_DIR points at it for CliRunner and subprocesses alike."""
    r = tmp_path / "sessions"
    r.mkdir()
    monkeypatch.setenv("UAVQ_SESSIONS_DIR", str(r))
    monkeypatch.chdir(tmp_path)
    return r


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture
def cli(runner, root):
    """``cli("status", "s", "--json")`` runs the real app in-process against ``root``."""
    from uavq_cli.cli import app

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args])

    return invoke


@pytest.fixture(scope="session")
def sitl_pool(tmp_path_factory, pytestconfig):
    """One booted autopilot per firmware for this test session (this pytest-xdist worker), each handed to
    its tests in a checked known state (tests/sitl.py SharedAutopilots); all are stopped at the end, and
    what was done to them (boots and why, resets, fly-backs) is printed after the run's summary."""
    from sitl import SharedAutopilots

    pool = SharedAutopilots(tmp_path_factory.mktemp("sitl"))
    _POOLS.append(pool)
    try:
        yield pool
    finally:
        _POOLS.remove(pool)
        pool.release_all()
        if hasattr(pytestconfig, "workeroutput"):  # an xdist worker: its controller prints it
            pytestconfig.workeroutput["uavq_sitl_log"] = list(pool.log)
        else:
            _SITL_LOG.extend(pool.log)


_SITL_LOG: list[str] = []
_POOLS: list = []            # the live sitl_pool, while there is one
_LAST_SITL_TEST: dict = {}   # nodeid → firmware: the last test (in run order) of that firmware's group


def _sitl_group(item) -> str | None:
    group = item.get_closest_marker("xdist_group")
    if group is not None and group.args and str(group.args[0]).startswith("sitl-"):
        return str(group.args[0])
    return None


def _sitl_order(item) -> int:
    """Where a SITL test runs in its group: those that hand the shared vehicle on in the tests' room, then
    those that leave it outside (``leaves_room``: the next would need a fly-back or a boot, and the last
    one's vehicle is simply stopped), then those that boot their own (``own_vehicle``)."""
    if item.get_closest_marker("own_vehicle") is not None:
        return 2
    return 1 if item.get_closest_marker("leaves_room") is not None else 0


@pytest.hookimpl(trylast=True)  # after -k/-m have deselected what will not run
def pytest_collection_modifyitems(items):
    """Order each firmware's SITL tests (:func:`_sitl_order`, stable, in the places they were collected in:
    the same order on every xdist worker) and note each firmware's last SITL test. A group runs in
    collection order on one xdist worker (and a run without xdist runs everything in that order), so after
    that test its vehicle can be stopped."""
    slots = [i for i, item in enumerate(items) if _sitl_group(item) is not None]
    for i, item in zip(slots, sorted((items[i] for i in slots), key=_sitl_order)):
        items[i] = item
    _LAST_SITL_TEST.clear()
    last = {}
    for item in items:
        if item.get_closest_marker("own_vehicle") is not None:  # boots its own: the shared one can go before it
            continue
        group = _sitl_group(item)
        if group is not None:
            last[group[len("sitl-"):]] = item.nodeid
    _LAST_SITL_TEST.update({nodeid: firmware for firmware, nodeid in last.items()})


# The tests that do not fly a real autopilot run at a lower CPU priority (nice +5, once per process and
# inherited by their mavsim and uavq subprocesses), so that on a busy machine the SITL vehicles' uavq
# clients keep their control loops on time. A firmware group runs first on its xdist worker, so the
# worker only drops its priority once its group is done. UAVQ_TEST_NICE=0 turns this off.
_NICED: list[bool] = []


def pytest_runtest_setup(item):
    if not _NICED and item.get_closest_marker("sitl") is None:
        _NICED.append(True)
        try:
            os.nice(int(os.environ.get("UAVQ_TEST_NICE", "5")))
        except (OSError, ValueError):
            pass


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
    yield
    firmware = _LAST_SITL_TEST.get(item.nodeid)
    if firmware is not None:
        for pool in _POOLS:
            pool.release(firmware)


_WORKER_SITL_LOGS: dict = {}  # xdist worker id → its lines (a worker reported twice is printed once)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist: a worker is done; keep what its shared autopilots went through."""
    lines = getattr(node, "workeroutput", {}).get("uavq_sitl_log", [])
    if lines:
        _WORKER_SITL_LOGS[node.gateway.id] = list(lines)


def pytest_terminal_summary(terminalreporter):
    lines = _SITL_LOG + [ln for worker in sorted(_WORKER_SITL_LOGS) for ln in _WORKER_SITL_LOGS[worker]]
    if lines:
        terminalreporter.write_sep("-", "shared SITL vehicles")
        for line in lines:
            terminalreporter.write_line(line)


def make_session(root: Path, name: str = "s", **sections) -> Path:
    """Create a session from nested config overrides, e.g. ``learning={"seed": 3}``."""
    return create_session(root, name, build_config(sections))


def assert_one_line_error(result, code: int | None = 2, contains: str | None = None) -> str:
    """The CLI refused: the exit code, exactly one non-empty stderr line, no traceback anywhere."""
    if code is None:
        assert result.exit_code != 0, result.output
    else:
        assert result.exit_code == code, (result.exit_code, result.output)
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.output
    assert lines[0].startswith("error: "), lines[0]
    if contains is not None:
        assert contains in lines[0], lines[0]
    return lines[0]


def uavq_argv(*args: str) -> list[str]:
    """The real console script if installed beside this interpreter, else ``python -m uavq_cli.cli``."""
    script = Path(sys.executable).parent / "uavq"
    head = [str(script)] if script.exists() else [sys.executable, "-m", "uavq_cli.cli"]
    return head + [str(a) for a in args]


def subprocess_env(root: Path) -> dict:
    env = dict(os.environ)
    env["UAVQ_SESSIONS_DIR"] = str(root)
    env.pop("COLUMNS", None)
    return env


# Commands that talk to no vehicle run in-process when a test only needs their output and files: the same
# app against the same sessions root, without a uavq start-up (a second of a loaded 2-core machine, paid
# a hundred times by the MAVLink and SITL tests while their vehicles idle). Whatever flies, waits on a
# vehicle or takes a signal (preflight, train-episode, fly-policy, mocap) is a real process.
IN_PROCESS_COMMANDS = frozenset({"init", "set", "history", "status", "show-q", "list", "config"})


def run_uavq(root: Path, *args, timeout: float = 180, preexec_fn=None) -> subprocess.CompletedProcess:
    """``uavq ARGS`` against ``root``: returncode, stdout and stderr, as from a real process."""
    args = tuple(str(a) for a in args)
    if args and args[0] in IN_PROCESS_COMMANDS:
        from uavq_cli.cli import app

        res = CliRunner().invoke(app, list(args), env={"UAVQ_SESSIONS_DIR": str(root), "COLUMNS": None})
        err = res.stderr
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            err += "".join(traceback.format_exception(res.exception))  # as a real process would print it
        return subprocess.CompletedProcess(list(args), res.exit_code, res.stdout, err)
    return subprocess.run(uavq_argv(*args), env=subprocess_env(root), capture_output=True, text=True,
                          timeout=timeout, preexec_fn=preexec_fn)


def step_lines(journal: Path) -> list[bytes]:
    """A journal's step lines, with their newlines: every line after the header (docs/session-format.md)."""
    return journal.read_bytes().splitlines(keepends=True)[1:]


def journal_records(root: Path, name: str) -> list[dict]:
    """Every record of session ``name``'s journal, its header first, as JSON (each line less its CRC)."""
    import json

    return [json.loads(ln.split(" ", 1)[1]) for ln in (root / name / "journal.jsonl").read_text().splitlines()]


def chained_line(record: dict, before: bytes) -> bytes:
    """``record`` as the journal line that follows line ``before`` (its CRC continues the chain), as a
    trainer would have written it: for tests that forge a line every check but one passes."""
    from uavq_cli.storage import encode_record

    return encode_record(record, int(before[:8], 16))


def load(root: Path, name: str = "s"):
    s = open_session(root, name)
    s.close()
    return s


def state_of(s) -> dict:
    """Everything a session holds in memory, for exact comparisons."""
    return {"q": s.q.copy(), "rng": s.rng.bit_generator.state, "episode": s.episode, "k": s.k, "cell": tuple(s.cell),
            "ep_return": s.ep_return, "ep_flight_s": s.ep_flight_s, "vehicle": s.vehicle,
            "episodes": [e.to_json() for e in s.episodes], "total_steps": s.total_steps,
            "total_flight_s": s.total_flight_s, "journal_records": s.journal_records}


def assert_same_state(a: dict, b: dict) -> None:
    import numpy as np

    assert np.array_equal(a["q"], b["q"])
    assert {k: v for k, v in a.items() if k != "q"} == {k: v for k, v in b.items() if k != "q"}


def train_here(root: Path, name: str = "s", episodes: int = 1, max_steps: int | None = None,
               checkpoint: str = "normal", callback=None):
    """Train in-process on the simulator. ``checkpoint``: "normal"; "due" (only the periodic snapshots,
    none at the end, as if the process died right after its last step); "never" (journal only)."""
    from uavq_cli.backend import make_backend
    from uavq_cli.session import open_for_training
    from uavq_cli.training import train

    s = open_for_training(root, name)
    try:
        if checkpoint != "normal":
            real = s.checkpoint
            s.checkpoint = (lambda: real() if s._snapshot_due() else None) if checkpoint == "due" else (lambda: None)
        with make_backend(s.config) as backend:
            result = train(s, backend, episodes=episodes, max_steps=max_steps, callback=callback)
        return state_of(s), result
    finally:
        s.close()


def write_q_table(root: Path, name: str, q) -> None:
    """Replace a session's Q-table by hand, recording its checksum as a snapshot would (a test's shortcut
    to a given policy; a table changed any other way is refused as damaged)."""
    import hashlib
    import io
    import json

    import numpy as np

    from uavq_cli.session import state_digest

    state = root / name / "state.json"
    st = json.loads(state.read_text())
    buf = io.BytesIO()
    np.save(buf, q, allow_pickle=False)
    (root / name / st["q_file"]).write_bytes(buf.getvalue())
    st["q_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    st["state_sha256"] = state_digest(st)
    state.write_text(json.dumps(st, indent=2, sort_keys=True))


def failing_to_open_for_reading(monkeypatch, path, err):
    """storage's open() raising ``err`` for reading ``path`` only: ENOSPC or EIO on open cannot be staged on
    a real file system, and a chmod 000 does not stop root (CI runs as root), so it is monkeypatched."""
    import builtins

    from uavq_cli import storage

    real = builtins.open

    def fake(file, mode="r", *args, **kwargs):
        if os.fspath(file) == str(path) and "r" in mode and "+" not in mode:
            raise OSError(err, os.strerror(err), str(file))
        return real(file, mode, *args, **kwargs)

    monkeypatch.setattr(storage, "open", fake, raising=False)


def _mount(*args: str) -> bool:
    import subprocess

    try:
        return subprocess.run(["mount", *args], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _umount(path: Path) -> None:
    import subprocess

    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


@pytest.fixture
def small_disk(tmp_path):
    """A real 512 KiB file system (tmpfs) to fill up: ENOSPC as a full disk gives it. Needs root (CI runs
    as root); skipped where mounting is not allowed."""
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    if not _mount("-t", "tmpfs", "-o", "size=512k,mode=0755", "tmpfs", str(mnt)):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield mnt
    finally:
        _umount(mnt)


@pytest.fixture
def read_only_view(tmp_path):
    """``view(src)``: ``src`` bind-mounted read-only (EROFS even for root). Skipped where mounting is not
    allowed."""
    mounted = []

    def view(src: Path) -> Path:
        dst = tmp_path / f"ro-{len(mounted)}"
        dst.mkdir()
        if not _mount("--bind", str(src), str(dst)):
            pytest.skip("cannot bind-mount here (needs root)")
        mounted.append(dst)
        if not _mount("-o", "remount,bind,ro", str(dst)):
            pytest.skip("cannot remount read-only here")
        return dst

    try:
        yield view
    finally:
        for dst in reversed(mounted):
            _umount(dst)


def fill_disk(path: Path) -> Path:
    """Write a file in ``path`` until its file system is full; returns it (delete it to free the space)."""
    filler = path / "filler"
    with open(filler, "wb", buffering=0) as fh:
        chunk = b"\0" * 4096
        while True:
            try:
                fh.write(chunk)
            except OSError:
                break
        while True:  # and the last few bytes a page-sized write could not take
            try:
                if not fh.write(b"\0"):
                    break
            except OSError:
                break
    return filler
