"""uavq keeps its control rate beside other ground stations (issue 29, part 4).

Real processes on 127.0.0.1: mavsim (answering stream requests as ArduPilot does: the last request wins,
whoever sent it), a router in the middle like MAVProxy with its default ``--streamrate 4`` (it re-sends
REQUEST_DATA_STREAM(ALL, 4 Hz) on the vehicle's one link), and a second ground station on the router's other
port that keeps asking SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED, 1 Hz). uavq trains through the router; the
moves' own samples (the journal's trajectories, every control tick in vehicle time) must show the moves
controlled at >= 10 Hz, held rather than flown on a slower stream, and uavq must say who overrode it.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
from pathlib import Path

import pytest

import processes
from conftest import run_uavq
from mavlink_helpers import bounded_fleet
from sitl import companion_priority
from uavq_cli.drone.telemetry import POSITION_RATE_INTERVALS
from uavq_cli.session import open_session

pytestmark = pytest.mark.mavlink

HERE = Path(__file__).resolve().parent
MIN_HZ = 10.0
# the trajectory's t is whole ms (truncated): an interval at exactly 10 Hz may read 101 ms
SLOW_INTERVAL_S = 1.0 / MIN_HZ + 0.0015
# The rate is judged by uavq's own control ticks, in vehicle time; at mavsim's usual 10x a 20 Hz stream is
# 200 messages a second of wall time, and a uavq process starved of CPU (a loaded 2-core CI machine: this test
# runs niced beside SITL vehicles at a higher priority) ticks less often than the stream comes, which reads as
# a slow stream (16 of 26 moves under 10 Hz with no other GCS at all, measured at load average 11-14). At 4x
# the stream is 80 a second, and uavq runs at the companion computer's priority, as the SITL lanes run it (a
# full-suite run at 4x without it still had one move ticking at 8.7 Hz on a 20 Hz stream): the starvation the
# test would otherwise see is the machine's, not the flight's.
SPEEDUP = 4.0


class Peer:
    """One process of tests/rate_peers.py; its first line says it is up."""

    def __init__(self, *args: str, workdir: Path, name: str):
        self.err_path = workdir / f"{name}-stderr.txt"
        env = dict(os.environ)
        with open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, str(HERE / "rate_peers.py"), *args], stdout=subprocess.PIPE,
                                         stderr=err, text=True, env=env)
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        self.line = self.proc.stdout.readline().split() if ready else []
        if not self.line:
            self.stop()
            raise RuntimeError(f"{name} did not start within 20 s: {self.err_path.read_text()}")

    def stop(self) -> None:
        processes.stop(self.proc, 10)


def control_rates(trajectory) -> tuple[float, float]:
    """A move's control rate (its ticks over its flight, vehicle time), Hz, and its median interval between
    two ticks, s: a move held for a while has one long gap between fast ticks, a move flown on a slow stream
    has slow ticks throughout."""
    t_s = [row[0] / 1000.0 for row in trajectory]
    intervals = sorted(b - a for a, b in zip(t_s, t_s[1:]))
    span_s = t_s[-1] - t_s[0]
    return (len(intervals) / span_s if span_s > 0 else float("inf")), (intervals[len(intervals) // 2]
                                                                       if intervals else 0.0)


@pytest.fixture
def peers(tmp_path):
    started: list[Peer] = []

    def start(*args: str, name: str) -> Peer:
        p = Peer(*args, workdir=tmp_path, name=name)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


def test_moves_keep_their_control_rate_behind_mavproxy_and_a_second_gcs(root, tmp_path, peers):
    with bounded_fleet(tmp_path, 300) as fleet:
        v = fleet.start(speedup=SPEEDUP)
        # MAVProxy re-asks every 15 s of the wall clock; at mavsim's speed-up that is 1.5 s here, so that the
        # overrides come as often per move as behind a real MAVProxy
        router = peers("router", "--master", v.url, "--streamrate", "4", "--streamrate-every-s", f"{15 / SPEEDUP:g}",
                       name="router")
        uavq_port, gcs_port = router.line[1], router.line[2]
        peers("gcs", "--connect", f"udpout:127.0.0.1:{gcs_port}", "--position-hz", "1",
              "--every-s", f"{23 / SPEEDUP:g}", name="gcs")
        r = run_uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink",
                     "--connect", f"udpout:127.0.0.1:{uavq_port}")
        assert r.returncode == 0, r.stderr
        r = run_uavq(root, "train-episode", "s", "--episodes", "3", "--quiet", timeout=240,
                     preexec_fn=companion_priority)
        assert r.returncode == 0, (r.stdout, r.stderr)
        events = v.events()

    # the other ground stations did lower the stream while uavq flew
    data_streams = [e for e in events if e["event"] == "data_stream" and e["stream"] == 0 and e["rate_hz"] == 4]
    intervals = [e for e in events if e["event"] == "message_interval" and e["msg_id"] == 32]
    assert len(data_streams) >= 3, f"the router asked REQUEST_DATA_STREAM(ALL, 4) {len(data_streams)} times"
    assert intervals, "nobody asked SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED"

    s = open_session(root, "s")
    steps = list(s.read_steps())
    s.close()
    assert len(steps) >= 9, len(steps)
    rates = [control_rates(st.trajectory) for st in steps]
    controlled = [hz for hz, _ in rates if hz >= MIN_HZ]
    assert len(controlled) >= 0.9 * len(rates), [f"{hz:.1f}" for hz, _ in rates]
    # the rest were held, not flown slowly: between their holds every move ticked at the minimum or faster.
    # uavq measures the rate over its last POSITION_RATE_INTERVALS intervals, so a move of fewer (one that arrives in a few
    # ticks: seen, 3 samples 0, 50 and 210 ms, the last one the dwell's end, after a single late sample) has no
    # rate of its own to judge; one late sample among fast ones is the router's re-ask, not a slow stream
    flown_slow = [(i, round(hz, 1), median) for i, ((hz, median), st) in enumerate(zip(rates, steps))
                  if len(st.trajectory) > POSITION_RATE_INTERVALS and median > SLOW_INTERVAL_S]
    assert not flown_slow, flown_slow

    # one line says who keeps overriding uavq's rates: the second GCS, seen by its heartbeat and its request
    said = [ln for ln in r.stderr.splitlines() if "keeps overriding" in ln]
    assert len(said) == 1, r.stderr
    assert "system 250 component 190" in said[0] and "heartbeat" in said[0], said[0]


def test_a_stream_under_the_minimum_holds_the_move_and_ends_in_one_line(root, tmp_path):
    """An autopilot whose link carries LOCAL_POSITION_NED at 5 Hz whatever uavq asks (a byte budget, a slow
    radio): no move is flown on it. uavq holds, gives the move up after the move timeout with one line saying
    why, and lands; nobody overrode the rate (the autopilot has it set as uavq asked), so nobody is named."""
    with bounded_fleet(tmp_path, 120) as fleet:
        v = fleet.start("--position-max-hz", "5", speedup=SPEEDUP)
        r = run_uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink",
                     "--connect", v.url, "--move-timeout", "10")
        assert r.returncode == 0, r.stderr
        r = run_uavq(root, "train-episode", "s", "--quiet", timeout=100)
        state = v.final_state()
    assert r.returncode != 0, (r.stdout, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "held" in errors[0] and "under the 10 Hz minimum" in errors[0], errors[0]
    assert "keeps overriding" not in r.stderr, r.stderr
    assert not state["armed"], state
    s = open_session(root, "s")
    assert s.k == 0  # the first move (to the start cell) was never flown, so no step was committed
    s.close()
