"""Run ``uavq_cli.drone.mavsim`` as a real subprocess on 127.0.0.1 for the MAVLink tests.

The simulator binds port 0 itself and prints the port it got, so no port is guessed or raced for.
Every vehicle started through :class:`Fleet` is terminated (then killed) in teardown.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import processes

REPO = Path(__file__).resolve().parent.parent
# mavsim's vehicle clock against the wall clock. Every stall of uavq's control loop is this many times
# longer in vehicle time: at 20x a 50 ms stall on a busy machine (two suites side by side) flew a vehicle
# out of its room on a stale setpoint; at 10x the same stall is half as far
SPEEDUP = 10.0
# deadlines for events (a first line, an event in the vehicle's log): generous for a loaded 2-core machine,
# never a measure of speed; a test that meets them waits only as long as the event takes
STARTUP_DEADLINE_S = 120.0
EVENT_DEADLINE_S = 60.0


class SimVehicle:
    """One mavsim process. ``url`` is what the backend connects to."""

    def __init__(self, workdir: Path, index: int, *flags: str, firmware: str = "ardupilot",
                 transport: str = "tcp", speedup: float = SPEEDUP, send_to_port: int | None = None):
        self.events_path = workdir / f"vehicle{index}-events.jsonl"
        self.stderr_path = workdir / f"vehicle{index}-stderr.txt"
        where = (["--send-to", f"udp:127.0.0.1:{send_to_port}"] if send_to_port
                 else ["--listen", "serial"] if transport == "serial"
                 else ["--listen", f"{transport}:127.0.0.1:0"])
        flags = [str(f) for f in flags]
        if "--gcs-timeout-s" not in flags:
            # the GCS failsafe counts vehicle time: 5 s of it at 20x is 0.25 s of wall time, less than a busy
            # 2-core machine may keep uavq's heartbeat thread waiting; keep it at 2 s of wall time or more
            flags += ["--gcs-timeout-s", f"{max(5.0, 2.0 * speedup):g}"]
        argv = [sys.executable, "-m", "uavq_cli.drone.mavsim", *where,
                "--firmware", firmware, "--speedup", str(speedup), "--events", str(self.events_path), *flags]
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        with open(self.stderr_path, "w") as err:
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO, env=env)
        # its first line says where it listens; a loaded machine (two suites side by side) may take many
        # seconds to start a Python process and import pymavlink: wait for the line or the process's exit
        ready, _, _ = select.select([self.proc.stdout], [], [], STARTUP_DEADLINE_S)
        line = self.proc.stdout.readline() if ready else ""
        if "listening on" not in line and "sending to" not in line:
            exited = self.proc.poll()
            self.stop()
            why = (f"exited with {exited}" if exited is not None else
                   f"no first line within {STARTUP_DEADLINE_S:g} s" if not ready else f"first line {line!r}")
            raise RuntimeError(f"mavsim did not start ({why}): {self.stderr_path.read_text()}")
        if transport == "serial":
            self.device = line.split()[-1].split(":", 1)[1]
            self.url, self.port = f"{self.device}:57600", None
            return
        kind, host, port = line.split()[-1].split(":")
        self.port = int(port)
        if send_to_port:
            self.url = f"udpin:{host}:{port}"
        else:
            self.url = f"tcp:{host}:{port}" if kind == "tcp" else f"udpout:{host}:{port}"

    def events(self) -> list[dict]:
        if not self.events_path.exists():
            return []
        return [json.loads(ln) for ln in self.events_path.read_text().splitlines() if ln.strip()]

    def names(self) -> list[str]:
        return [e["event"] for e in self.events()]

    def final_state(self) -> dict:
        """Stop the vehicle (SIGTERM) and return the state its ``exit`` event recorded."""
        self.stop()
        exits = [e for e in self.events() if e["event"] == "exit"]
        assert exits, f"mavsim wrote no exit event: {self.stderr_path.read_text()}"
        return exits[-1]["state"]

    def wait_for_event(self, name: str, timeout_s: float = EVENT_DEADLINE_S) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for e in self.events():
                if e["event"] == name:
                    return e
            time.sleep(0.02)
        return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def stop(self) -> None:
        processes.stop(self.proc, 5)
        if self.proc.stdout:
            self.proc.stdout.close()


class Fleet:
    """Starts vehicles for one test and stops every one of them afterwards."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.vehicles: list[SimVehicle] = []

    def start(self, *flags: str, **kw) -> SimVehicle:
        v = SimVehicle(self.workdir, len(self.vehicles), *flags, **kw)
        self.vehicles.append(v)
        return v

    def stop_all(self) -> None:
        for v in self.vehicles:
            v.stop()


@contextmanager
def bounded_fleet(workdir: Path, bound_s: float):
    """A Fleet whose test is cut off (SIGALRM, TimeoutError) after ``bound_s`` of wall time, and whose
    vehicles are all stopped afterwards, however the test ends."""
    def _too_long(signum, frame):
        raise TimeoutError(f"test exceeded {bound_s} s")

    old = signal.signal(signal.SIGALRM, _too_long)
    signal.alarm(int(bound_s))
    fleet = Fleet(workdir)
    try:
        yield fleet
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        fleet.stop_all()


LAPS = [(2, 1), (3, 1), (2, 1), (1, 1)] * 3  # back and forth along the bottom row of room_config()


def fly_laps_until_it_fails(b):
    """Fly LAPS with backend ``b`` (already begun) until a move fails; return pytest's ExceptionInfo."""
    import pytest

    from uavq_cli.errors import MoveFailed

    with pytest.raises(MoveFailed) as ei:
        for k, cell in enumerate(LAPS):
            b.fly_move(cell, (1, k))
    return ei


# A small room keeps episodes short; timeouts are tight so fault tests end quickly.
TEST_MAVLINK = {"link_timeout_s": 1.0, "heartbeat_timeout_s": 5.0, "command_timeout_s": 3.0,
                "position_timeout_s": 5.0, "prearm_timeout_s": 3.0}


def room_config(**mavlink) -> dict:
    return {"grid": {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2]},
            "backend": "mavlink", "mavlink": {**TEST_MAVLINK, **mavlink}}
