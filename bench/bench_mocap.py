"""The mocap bridge: how many poses a second it carries and how much latency it adds (docs/indoors.md).

A sender thread plays a motion-capture system: the plain UDP one-line format at a fixed rate, each line
stamped with the moment it was sent. The bridge under test is uavq's own (UdpLineSource → Bridge → the
firmware's external-navigation message through pymavlink), sending to a receiver socket that plays the
autopilot's MAVLink port and decodes each message. All on 127.0.0.1, one process, one clock.

- **throughput**: messages the autopilot side decoded over the whole run, per second (a rate the bridge
  falls short of shows as fewer than the sender's);
- **added latency**: a pose's line sent → its MAVLink message decoded, median and p99, per firmware message
  (ArduPilot VISION_POSITION_ESTIMATE, PX4 ODOMETRY) and rate;
- **baseline**: the same path through a bare UDP relay (receive, send the bytes on), measured in the same
  run, so the ratio says what uavq's parsing, frame transform, checks and MAVLink encoding cost.

Each is the median over REPEATS runs of RUN_S seconds. Prints a markdown section.
"""

from __future__ import annotations

import os
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from uavq_cli.drone.firmware import firmware_named  # noqa: E402
from uavq_cli.drone.mocap import Bridge, UdpLineSource  # noqa: E402
from uavq_cli.drone.protocol import mav, open_connection  # noqa: E402

RATES_HZ = (120, 240, 360)
REPEATS = int(os.environ.get("UAVQ_BENCH_REPEATS", "5"))
RUN_S = float(os.environ.get("UAVQ_BENCH_RUN_S", "2.0"))


class Receiver:
    """The autopilot's side: decodes MAVLink from a UDP port, noting when each message arrived."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.parser = mav.MAVLink(None)
        self.arrivals: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            now = time.monotonic()
            for msg in self.parser.parse_buffer(data) or []:
                self.arrivals.append((now, msg))

    def close(self):
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


class Sender:
    """The mocap system: ``hz`` lines a second to ``port``, each carrying its send time in T."""

    def __init__(self, port: int, hz: float):
        self.port, self.period = port, 1.0 / hz
        self.sent = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def run(self, seconds: float):
        start = time.monotonic()
        next_at = start
        while True:
            now = time.monotonic()
            if now - start >= seconds:
                return
            if now < next_at:
                time.sleep(next_at - now)
            x = 0.001 * self.sent
            self.sock.sendto(f"uav {time.monotonic():.6f} {x:.4f} 1.0 0.5 1 0 0 0".encode(), ("127.0.0.1", self.port))
            self.sent += 1
            next_at += self.period


class _Link:
    """What a firmware's send_pose needs of a link: a pymavlink connection and a send."""

    def __init__(self, port: int):
        self.conn = open_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

    def send_raw(self, fn, *args):
        fn(*args)


def _send_times(msg) -> float:
    return msg.usec / 1e6 if msg.get_type() == "VISION_POSITION_ESTIMATE" else msg.time_usec / 1e6


def run_uavq(firmware: str, hz: float) -> dict:
    rx = Receiver()
    link = _Link(rx.port)
    fw = firmware_named(firmware)
    src = UdpLineSource("127.0.0.1", 0, frame="zup", body="uav")

    def send(pose):
        # stamp the message with the pose's own send time (its T), so the receiver can measure end to end
        fw.send_pose(link, int(pose.t_source_s * 1e6), pose.ned_m, pose.q_ned, 0)

    bridge = Bridge(src, send, timeout_s=1.0, min_rate_hz=10.0, jump_m=10.0)
    sender = Sender(src.port, hz)
    t0 = time.monotonic()
    sender.run(RUN_S)
    time.sleep(0.2)  # the last ones through
    elapsed = time.monotonic() - t0
    bridge.close()
    rx.close()
    lat = [(t - _send_times(m)) * 1000.0 for t, m in rx.arrivals if m.get_type() in ("VISION_POSITION_ESTIMATE", "ODOMETRY")]
    return {"sent": sender.sent, "delivered": len(lat), "throughput_hz": len(lat) / elapsed,
            "latency_ms": lat}


def run_baseline(hz: float) -> dict:
    """A bare relay: receive a line, send its bytes on (no parsing, no MAVLink)."""
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.1)
    inp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    inp.bind(("127.0.0.1", 0))
    inp.settimeout(0.1)
    stop = threading.Event()
    lat: list[float] = []

    def relay():
        while not stop.is_set():
            try:
                data = inp.recv(4096)
            except socket.timeout:
                continue
            out.sendto(data, sink.getsockname())

    def receive():
        while not stop.is_set():
            try:
                data = sink.recv(4096)
            except socket.timeout:
                continue
            lat.append((time.monotonic() - float(data.split()[1])) * 1000.0)

    threads = [threading.Thread(target=f, daemon=True) for f in (relay, receive)]
    for t in threads:
        t.start()
    sender = Sender(inp.getsockname()[1], hz)
    t0 = time.monotonic()
    sender.run(RUN_S)
    time.sleep(0.2)
    elapsed = time.monotonic() - t0
    stop.set()
    for t in threads:
        t.join(1.0)
    for s in (out, sink, inp):
        s.close()
    return {"sent": sender.sent, "delivered": len(lat), "throughput_hz": len(lat) / elapsed, "latency_ms": lat}


def p99(values: list[float]) -> float:
    return statistics.quantiles(values, n=100)[98] if len(values) >= 100 else max(values)


def main() -> None:
    rows = []
    for hz in RATES_HZ:
        base = [run_baseline(hz) for _ in range(REPEATS)]
        b_med = statistics.median(statistics.median(r["latency_ms"]) for r in base)
        b_p99 = statistics.median(p99(r["latency_ms"]) for r in base)
        for firmware, msg in (("ardupilot", "VISION_POSITION_ESTIMATE"), ("px4", "ODOMETRY")):
            runs = [run_uavq(firmware, hz) for _ in range(REPEATS)]
            med = statistics.median(statistics.median(r["latency_ms"]) for r in runs)
            tail = statistics.median(p99(r["latency_ms"]) for r in runs)
            thr = statistics.median(r["throughput_hz"] for r in runs)
            lost = statistics.median(r["sent"] - r["delivered"] for r in runs)
            rows.append(f"| {hz} Hz | {msg} | {thr:.0f} /s | {lost:.0f} | {med:.2f} ms | {tail:.2f} ms | "
                        f"{b_med:.3f} / {b_p99:.3f} ms | {med / b_med:.1f}× |")
            print(f"{hz} Hz {firmware}: {thr:.0f}/s, median {med:.2f} ms, p99 {tail:.2f} ms", file=sys.stderr)
    print("## The mocap bridge (bench_mocap.py)\n")
    print(f"uavq's bridge from a UDP mocap stream to the autopilot's MAVLink port on 127.0.0.1: the sender's line "
          f"→ the decoded external-navigation message. Medians of {REPEATS} runs of {RUN_S:g} s each; the "
          f"baseline is a bare UDP relay in the same run. Throughput is messages decoded over each run's whole "
          f"time, including its start and end; it is what the sender managed (its sleeps are coarse), and "
          f"\"not delivered\" is what was sent but never decoded.\n")
    print("| mocap rate | message | throughput | not delivered | latency median | latency p99 | "
          "bare relay median / p99 | median vs relay |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print()


if __name__ == "__main__":
    main()
