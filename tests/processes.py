"""The processes a test started or its uavq left behind: their children and whether one still runs, read from
/proc (Linux), and ending one."""

from __future__ import annotations

import subprocess
from pathlib import Path


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (every thread's), or none if it has gone."""
    out = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def alive(pid: int) -> bool:
    """``pid`` runs (a zombie awaiting its parent does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def stop(proc: subprocess.Popen, wait_s: float) -> None:
    """SIGTERM ``proc`` if it still runs, and SIGKILL it if it has not exited ``wait_s`` later; reaped either way."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(wait_s)


def kill_after_said(argv: list[str], n: int, env: dict) -> int:
    """Run ``argv`` (an agent that prints a running count, a line each) in its own process group and SIGKILL the
    group once it has said ``n`` (or has ended); the last count it said."""
    import os
    import signal

    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=env, preexec_fn=os.setsid)
    said = 0
    try:
        for line in proc.stdout:
            said = int(line)
            if said >= n:
                break
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    return said


class Background:
    """A daemon thread running :meth:`_run` while a ``with`` block runs: at the block's end ``_stop`` is set,
    the thread is waited for (up to ``JOIN_S``) and :meth:`_close` runs (a link or a socket closed).
    ``_run`` loops until ``self._stop`` is set."""

    JOIN_S = 10.0

    def __init__(self):
        import threading

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(self.JOIN_S)
        self._close()
