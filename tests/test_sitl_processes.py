"""tests/sitl.py leaves no vehicle running: a SITL's whole process group goes when it is stopped, even when
its leader has already exited, and an instance whose PX4 server lock another process holds is never handed
out (a PX4 left running once made every later boot of its instance fail, "PX4 server already running").
No firmware needed: real processes stand in for the SITL's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import sitl


def _wait_for(predicate, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


def test_a_stop_ends_the_whole_group_even_after_its_leader_exited(tmp_path):
    marker = tmp_path / "child.pid"
    # the leader starts a child in its own group and exits at once: the child is what a stop must end
    proc = subprocess.Popen(["sh", "-c", f"sleep 600 & echo $! > {marker}; exit 0"], start_new_session=True)
    sitl._GROUPS[proc.pid] = proc
    _wait_for(lambda: marker.exists() and marker.read_text().strip(), "the child's pid")
    proc.wait(60)
    child = int(marker.read_text())
    assert sitl._group_alive(proc.pid), "the child should still be running in the leader's group"
    sitl._end_group(proc)
    assert not sitl._group_alive(proc.pid)
    assert not Path(f"/proc/{child}").exists() or "Z" in Path(f"/proc/{child}/stat").read_text().split()[2]
    assert proc.pid not in sitl._GROUPS


def test_an_instance_whose_px4_server_lock_is_held_is_not_free():
    n = 90 + os.getpid() % 9  # far above the instances the suite uses (1-9)
    path = Path("/tmp") / f"px4_lock-{n}"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time\n"
         f"fd = os.open({str(path)!r}, os.O_RDWR | os.O_CREAT, 0o666)\n"
         "fcntl.lockf(fd, fcntl.LOCK_EX)\n"
         "print('held', flush=True)\n"
         "sys.stdin.read()\n"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert not sitl._px4_instance_free(n)
    finally:
        holder.stdin.close()
        holder.wait(60)
    assert sitl._px4_instance_free(n)  # the holder is gone: its lock with it
    path.unlink(missing_ok=True)
