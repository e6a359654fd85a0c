"""A mocap source that cannot connect ends the command within its timeout, in one line naming the host, and
Ctrl-C ends it at once (issue 29): libmotioncapture's connect holds the GIL while it blocks, so uavq runs it
in a child process it can give up on (uavq_cli/drone/motioncapture_worker.py).

The unreachable host is loopback: libmotioncapture's OptiTrack (NatNet) client asking 127.0.0.1, where no
Motive server answers, waits forever (measured: no word in 20 s). Real uavq processes, real signals."""

from __future__ import annotations

import select
import signal
import subprocess
import time

import pytest

from conftest import run_uavq, subprocess_env, uavq_argv
from mavlink_helpers import bounded_fleet
from processes import alive as _alive, children as _children
from uavq_cli.drone.mocap import CONNECT_TIMEOUT_S

pytest.importorskip("motioncapture")

UNREACHABLE = "motioncapture:optitrack:127.0.0.1"
DEADLINE_S = 60.0  # generous: what a loaded 2-core machine may need to start, time out and exit


def init(root, *extra: str, connect: str = "tcp:127.0.0.1:5760") -> None:
    r = run_uavq(root, "init", "s", "--grid", "3x2", "--backend", "mavlink", "--connect", connect,
                 "--mocap", UNREACHABLE, *extra)
    assert r.returncode == 0, r.stderr


def errors_of(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


def test_uavq_mocap_on_an_unreachable_host_ends_in_one_line_naming_it(root):
    init(root)
    r = run_uavq(root, "mocap", "s", "--seconds", "3", "--connect-timeout", "1", timeout=DEADLINE_S)
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = errors_of(r.stderr)
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "no answer from 127.0.0.1 within 1 s" in errors[0] and UNREACHABLE in errors[0]


@pytest.mark.parametrize("command", [("preflight", "s"), ("train-episode", "s", "--quiet")])
def test_preflight_and_training_with_an_unreachable_mocap_host_end_in_one_line_naming_it(root, tmp_path, command):
    with bounded_fleet(tmp_path, 90) as fleet:
        v = fleet.start()
        init(root, connect=v.url)
        r = run_uavq(root, *command, timeout=DEADLINE_S)
        assert not v.final_state()["armed"]
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = errors_of(r.stderr)
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"no answer from 127.0.0.1 within {CONNECT_TIMEOUT_S:g} s" in errors[0], errors


def test_uavq_mocap_s_default_connect_timeout_is_the_one_preflight_and_training_wait():
    from uavq_cli.cli.drone import MOCAP_CONNECT_TIMEOUT_S

    assert MOCAP_CONNECT_TIMEOUT_S == CONNECT_TIMEOUT_S


def test_ctrl_c_while_a_mocap_source_connects_ends_uavq_mocap_and_its_library_process(root):
    """(On loopback the library's blocked receive returns on the signal's EINTR, so uavq before the worker
    ended too; this holds the worker to it: uavq ends, one line, and the library's process goes with it.)"""
    init(root)
    # a connect timeout far beyond the deadline below: only the signal can end it
    proc = subprocess.Popen(uavq_argv("mocap", "s", "--seconds", "100", "--connect-timeout", "300"),
                            env=subprocess_env(root),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the event: uavq says it is connecting (its worker is started right after that line)
        ready, _, _ = select.select([proc.stderr], [], [], DEADLINE_S)
        first = proc.stderr.readline() if ready else ""
        assert "connecting to mocap" in first, f"uavq mocap never said it was connecting: {first!r}"
        deadline = time.monotonic() + DEADLINE_S
        workers: list[int] = []
        while time.monotonic() < deadline and not workers and proc.poll() is None:
            workers = _children(proc.pid)
            time.sleep(0.05)
        assert workers, "uavq started no process for the mocap library"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, (out, err)
    errors = errors_of(err)
    assert errors == ["error: interrupted"], err
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers), "the mocap library's process outlived uavq"
