"""Ctrl-C ends any uavq command waiting on the ground: exit 130, one line, no traceback, the session sound and
no process left behind (issue 29).

Every case is a real ``uavq`` process waiting on a real peer on 127.0.0.1 that never answers: a TCP listener
that accepts and never speaks, a TCP listener whose backlog is full (the connect itself blocks), a ``udpin``
port no one sends to, a ``udpout`` port where nothing listens, a pty (a serial device that never speaks), and
the mocap sources ``uavq mocap`` and the flight commands open (``sitl:`` truth links on the same peers, a
``udp:`` port). The test waits for the event that says uavq is waiting (its line, or its SYN on the socket),
then sends SIGINT to uavq's process group, as a terminal's Ctrl-C does, and waits for the exit with a
generous deadline: the time it takes is measured by hand (docs/drone.md), never asserted here.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from conftest import run_uavq, subprocess_env, uavq_argv
from mavlink_helpers import bounded_fleet
from processes import alive as _alive, children as _children
from uavq_cli.drone.link import PROGRESS_EVERY_S

pytestmark = pytest.mark.crash

DEADLINE_S = 60.0  # for an event or an exit: what a loaded 2-core machine may need, never a measure of speed
HEARTBEAT_WAIT_S = "300"  # far beyond DEADLINE_S: only the signal can end the wait


# ---------------------------------------------------------------------------------------------- the peers
@contextmanager
def silent_peer(kind: str):
    """A MAVLink URL on loopback whose other end never says a word, kept so while the block runs."""
    keep: list = []
    try:
        if kind == "tcp-silent":  # accepts every connection and never speaks
            srv = socket.socket()
            srv.bind(("127.0.0.1", 0))
            srv.listen(8)
            keep.append(srv)

            def accept() -> None:
                while True:
                    try:
                        keep.append(srv.accept()[0])
                    except OSError:
                        return

            threading.Thread(target=accept, daemon=True).start()
            yield f"tcp:127.0.0.1:{srv.getsockname()[1]}"
        elif kind == "tcp-backlog":  # listens, never accepts, its queue full: a connect to it blocks in the kernel
            srv = socket.socket()
            srv.bind(("127.0.0.1", 0))
            srv.listen(0)
            keep.append(srv)
            port = srv.getsockname()[1]
            for _ in range(8):  # fill the accept queue until a connect no longer completes
                c = socket.socket()
                c.settimeout(1.0)
                try:
                    c.connect(("127.0.0.1", port))
                except OSError:
                    c.close()
                    break
                keep.append(c)
            else:
                pytest.fail("the listen backlog never filled: no connect to it blocks")
            yield f"tcp:127.0.0.1:{port}"
        elif kind == "udpin":  # uavq listens on a port this socket holds (SO_REUSEADDR both) and never sends to
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", 0))
            keep.append(s)
            yield f"udpin:127.0.0.1:{s.getsockname()[1]}"
        elif kind == "udpout":  # uavq sends to a port where nothing listens (this socket's, closed)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            s.close()
            yield f"udpout:127.0.0.1:{port}"
        elif kind == "pty":  # a serial device that never speaks
            master, slave = os.openpty()
            keep += [master, slave]
            yield f"{os.ttyname(slave)}:57600"
        else:
            raise ValueError(kind)
    finally:
        for k in keep:
            if isinstance(k, int):
                os.close(k)
            else:
                k.close()


def syn_sent_to(port: int) -> bool:
    """Whether a socket on this machine is stuck connecting (SYN_SENT) to 127.0.0.1:``port``."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            if fields[3] == "02" and int(fields[2].rsplit(":", 1)[1], 16) == port:
                return True
    return False


# ---------------------------------------------------------------------------------------------- the run
def _in_group(pgid: int) -> list[int]:
    """Live processes in process group ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(d.name))
    return out


class Interrupted:
    """What a uavq process did after the Ctrl-C: its exit code, the lines it wrote after the event (stderr),
    its stdout, and the processes it had started that were still alive after it exited."""

    def __init__(self, code: int, err_lines: list[str], out: str, left: list[int]):
        self.code, self.err_lines, self.out, self.left = code, err_lines, out, left

    @property
    def errors(self) -> list[str]:
        return [ln for ln in self.err_lines if ln.startswith("error:")]


def interrupt(root: Path, *args: str, line: str | None = None, syn_to: int | None = None, stream: str = "stderr",
              second: str | None = None, hold_s: float = 0.0) -> Interrupted:
    """Run ``uavq ARGS``; once it says ``line`` on ``stream`` (or has a SYN outstanding to ``syn_to``), and
    ``hold_s`` later, send SIGINT to its process group (a terminal's Ctrl-C). ``second``: send another one, at
    once ("now") or when its error line is out ("after-line"). The stderr lines returned are those said after
    ``line`` (it on stderr), whenever the reader got to them: what uavq said once it was waiting, not a count
    that depends on how far a reader had read when the signal went."""
    proc = subprocess.Popen(uavq_argv(*args), env=subprocess_env(root), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines = {"stdout": [], "stderr": []}
    said = {"stdout": threading.Event(), "stderr": threading.Event()}
    said_at = {}  # stream → how many of its lines there were up to and with ``line``
    errored = threading.Event()

    def read(name: str) -> None:
        for ln in getattr(proc, name):
            lines[name].append(ln.rstrip("\n"))
            if line is not None and name == stream and line in ln and not said[name].is_set():
                said_at[name] = len(lines[name])
                said[name].set()
            if ln.startswith("error:"):
                errored.set()

    readers = [threading.Thread(target=read, args=(n,), daemon=True) for n in ("stdout", "stderr")]
    for r in readers:
        r.start()
    try:
        deadline = time.monotonic() + DEADLINE_S
        if line is not None:
            assert said[stream].wait(DEADLINE_S), (f"uavq {' '.join(args)} never said {line!r} within {DEADLINE_S:g} s:"
                                                   f" {lines}")
        else:
            while not syn_to_seen(syn_to) and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            assert syn_to_seen(syn_to), f"uavq {' '.join(args)} never tried to connect to port {syn_to}: {lines}"
        if hold_s:
            time.sleep(hold_s)
        assert proc.poll() is None, f"uavq ended before the Ctrl-C: {proc.returncode}, {lines}"
        mark = said_at.get("stderr", len(lines["stderr"]))
        started = _children(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)
        if second == "now":
            os.killpg(proc.pid, signal.SIGINT)
        elif second == "after-line":
            assert errored.wait(DEADLINE_S), f"uavq wrote no error line within {DEADLINE_S:g} s of the Ctrl-C: {lines}"
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass  # it had already exited
        try:
            proc.wait(DEADLINE_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"uavq {' '.join(args)} did not exit within {DEADLINE_S:g} s of the Ctrl-C: {lines}")
        for r in readers:
            r.join(DEADLINE_S)
        left = [p for p in started if _alive(p)] + [p for p in _in_group(proc.pid) if p != proc.pid]
        return Interrupted(proc.returncode, [ln for ln in lines["stderr"][mark:] if ln.strip()],
                           "\n".join(lines["stdout"]), left)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def syn_to_seen(port: int | None) -> bool:
    return port is not None and syn_sent_to(port)


def assert_one_interrupted_line(r: Interrupted, *contains: str, progress: str | None = None) -> None:
    """Exit 130 and one error line, nothing after it. ``progress``: the prefix of a progress line the command
    repeats while it waits (preflight --wait's ``waiting: …``), which may come before the Ctrl-C as often as
    the wait lasted; any other line fails."""
    assert r.code == 130, (r.code, r.err_lines)
    said = list(r.err_lines)
    while progress is not None and len(said) > 1 and said[0].startswith(progress):
        said.pop(0)
    assert len(said) == 1 and r.errors == said, r.err_lines
    assert "interrupted" in r.errors[0], r.errors
    assert not any("Traceback" in ln or "Exception ignored" in ln for ln in r.err_lines), r.err_lines
    for text in contains:
        assert text in r.errors[0], r.errors
    assert not r.left, f"processes uavq started outlived it: {r.left}"


def assert_sound(root: Path) -> None:
    from typer.testing import CliRunner

    from uavq_cli.cli import app

    res = CliRunner().invoke(app, ["check", "s"], env={"UAVQ_SESSIONS_DIR": str(root), "COLUMNS": None})
    assert res.exit_code == 0 and "session s is sound" in res.stdout, res.output


def init(root: Path, url: str, *extra: str) -> None:
    r = run_uavq(root, "init", "s", "--grid", "3x2", "--backend", "mavlink", "--connect", url, *extra)
    assert r.returncode == 0, r.stderr


COMMANDS = {
    "preflight": ("preflight", "s", "--heartbeat-timeout", HEARTBEAT_WAIT_S),
    "train-episode": ("train-episode", "s", "--quiet", "--heartbeat-timeout", HEARTBEAT_WAIT_S),
}
PEERS = ("tcp-silent", "tcp-backlog", "udpin", "udpout", "pty")


def waiting_on(peer: str, url: str) -> dict:
    """How to see that uavq waits on ``url``: a connect to a full backlog blocks before uavq says anything, so
    its SYN on the socket; else its line."""
    if peer == "tcp-backlog":
        return {"syn_to": int(url.rsplit(":", 1)[1])}
    return {"line": f"waiting for a heartbeat on {url}"}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("peer", PEERS)
def test_ctrl_c_while_the_link_never_answers(root, peer, command):
    with silent_peer(peer) as url:
        init(root, url)
        r = interrupt(root, *COMMANDS[command], **waiting_on(peer, url))
    assert_one_interrupted_line(r, *(["session saved at episode 1, step 0"] if command == "train-episode" else []))
    assert_sound(root)


def test_ctrl_c_while_fly_policy_and_write_params_wait_for_the_autopilot(root):
    with silent_peer("tcp-silent") as url:
        init(root, url, "--mocap", "udp:14599")  # --write-params needs a source; never opened here
        r = run_uavq(root, "train-episode", "s", "--backend", "sim", "--until-converged", "--quiet")
        assert r.returncode == 0, r.stderr  # a policy to fly
        flown = interrupt(root, "fly-policy", "s", "--heartbeat-timeout", HEARTBEAT_WAIT_S,
                          line=f"waiting for a heartbeat on {url}")
        params = interrupt(root, "preflight", "s", "--write-params", "--heartbeat-timeout", HEARTBEAT_WAIT_S,
                           line=f"waiting for a heartbeat on {url}")
    assert_one_interrupted_line(flown)
    assert_one_interrupted_line(params)
    assert_sound(root)


@pytest.mark.parametrize("peer", ["tcp-silent", "tcp-backlog", "udpin"])
def test_ctrl_c_while_uavq_mocap_waits_for_a_sitl_truth_link(root, peer):
    with silent_peer(peer) as url:
        init(root, "tcp:127.0.0.1:5760", "--mocap", f"sitl:{url}")
        # said before the connect: for the full backlog the Ctrl-C lands in the connect or just before it
        r = interrupt(root, "mocap", "s", "--connect-timeout", HEARTBEAT_WAIT_S, line=f"connecting to mocap sitl:{url}")
    assert_one_interrupted_line(r)


def test_ctrl_c_ends_uavq_mocap_watching_a_udp_port_with_its_report(root):
    """Watching a ``udp:`` source until Ctrl-C is how ``uavq mocap`` is meant to end: the watch stops at
    once and the verdict stands (no pose: exit 1), with no error line."""
    with silent_peer("udpout") as url:  # a free port, for the mocap to listen on
        port = url.rsplit(":", 1)[1]
    init(root, "tcp:127.0.0.1:5760", "--mocap", f"udp:{port}")
    r = interrupt(root, "mocap", "s", line="0 poses", stream="stdout")
    assert r.code == 1, (r.code, r.err_lines, r.out)
    assert r.err_lines == [] and "no pose from mocap" in r.out, (r.err_lines, r.out)
    assert not r.left


@pytest.mark.mavlink
@pytest.mark.parametrize("case", ["train-episode-mocap-udp", "preflight-wait"])
def test_ctrl_c_while_a_vehicle_that_answers_is_waited_on_the_ground(root, tmp_path, case):
    """The link lives, its keeper thread sends heartbeats, the mocap bridge's thread reads its port: uavq waits
    for the mocap poses to settle (none come) or for a position estimate (the vehicle has none)."""
    with bounded_fleet(tmp_path, 180) as fleet:
        if case == "preflight-wait":
            v = fleet.start("--position-delay-s", "100000")
            init(root, v.url)
            r = interrupt(root, "preflight", "s", "--wait", "300", line="waiting: no local position estimate")
            progress = "waiting: "  # preflight --wait says what it waits for whenever that changes, and every 5 s
        else:
            v = fleet.start()
            with silent_peer("udpout") as free:  # a free port for the mocap to listen on; no pose is sent to it
                port = free.rsplit(":", 1)[1]
            init(root, v.url, "--mocap", f"udp:{port}")
            cfg_path = root / "s" / "config.json"
            cfg = json.loads(cfg_path.read_text())
            cfg["mavlink"]["position_timeout_s"] = 300.0  # far beyond the deadline: only the signal ends the wait
            cfg_path.write_text(json.dumps(cfg))
            # past the first "still waiting for the mocap stream to settle" (PROGRESS_EVERY_S): --quiet says none
            r = interrupt(root, "train-episode", "s", "--quiet", line=f"streaming mocap udp:127.0.0.1:{port}",
                          hold_s=PROGRESS_EVERY_S + 2.0)
            progress = None  # after its line, the Ctrl-C's is the only one
        assert not v.final_state()["armed"]
    assert_one_interrupted_line(r, progress=progress)
    assert_sound(root)


@pytest.mark.parametrize("second", ["now", "after-line"])
def test_a_second_ctrl_c_during_the_cleanup_leaves_one_line_and_exit_130(root, second):
    """A second Ctrl-C while the first one's cleanup runs, or once its line is out (the process exiting:
    it used to kill the interpreter as it finalized, exit -2 instead of 130)."""
    with silent_peer("tcp-silent") as url:
        init(root, url)
        r = interrupt(root, *COMMANDS["train-episode"], line=f"waiting for a heartbeat on {url}", second=second)
    assert_one_interrupted_line(r)
    assert_sound(root)


def test_calling_the_cli_s_main_in_a_process_of_one_s_own_leaves_its_ctrl_c_alone(monkeypatch, root):
    """Only the console script's own process ignores a Ctrl-C once its command has ended: a process that
    calls ``program.main`` (a test, a script) keeps its handler, and its later children a SIGINT they can take
    (an ignored one is inherited through exec)."""
    from uavq_cli.cli.program import main

    before = signal.getsignal(signal.SIGINT)
    for argv in (["uavq", "--version"], ["uavq", "status", "nosuch"]):  # a success and an error line
        monkeypatch.setattr("sys.argv", argv)
        with pytest.raises(SystemExit):
            main()
        assert signal.getsignal(signal.SIGINT) is before, argv


def test_a_tcp_connect_that_is_never_answered_ends_at_the_heartbeat_timeout_in_one_line(root):
    """Without a Ctrl-C too: a connect to a full backlog used to wait out the kernel's SYN retries (about two
    minutes, saying nothing) whatever --heartbeat-timeout said; it is part of that wait now. (A ``sitl:`` mocap
    source's connect is bounded the same way, by its connect wait: at least 10 s, too long a case for here.)"""
    with silent_peer("tcp-backlog") as url:
        init(root, url)
        r = run_uavq(root, "preflight", "s", "--heartbeat-timeout", "1", timeout=DEADLINE_S)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, (r.returncode, r.stderr)
    assert lines[0] == f"error: cannot open MAVLink link {url}: no answer to the TCP connect within 1 s", lines
