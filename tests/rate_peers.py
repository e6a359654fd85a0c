"""Other ground stations beside uavq, as real processes on 127.0.0.1, for tests/test_rates.py.

``router``: MAVProxy in the middle. It holds the one link to the vehicle (``--master tcp:127.0.0.1:PORT``)
and serves two UDP ports of its own (bound to port 0, printed on its first line: ``router A B``), one a
client each: uavq (``udpout:127.0.0.1:A``) and a second ground station (``udpout:127.0.0.1:B``). Every
message from the vehicle goes to both; a client's message goes to the vehicle and to the other client (as
mavlink-router forwards between endpoints; MAVProxy forwards the vehicle's only). Like MAVProxy with its
default ``--streamrate 4`` it sends the vehicle its own heartbeat and REQUEST_DATA_STREAM(ALL, RATE)
every ``--streamrate-every-s`` (MAVProxy: 15 s) as system 255 component 0, and forwards none of its own.

``gcs``: a second ground station (system 250, component 190) on one of the router's ports: a heartbeat
each second and SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED, ``--position-hz``) every ``--every-s``.

Both run until SIGTERM, and stop by themselves after ``--for-s`` (a bound: nothing here runs forever).
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import socket
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from uavq_cli.drone.protocol import mav, open_connection  # noqa: E402

STOP = False


def _stop(signum, frame):
    global STOP
    STOP = True


def router(master_url: str, rate_hz: int, every_s: float, for_s: float) -> None:
    master = open_connection(master_url, source_system=255, source_component=0)
    clients = []  # [socket, address of its client or None]
    for _ in range(2):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        clients.append([sock, None])
    print(f"router {clients[0][0].getsockname()[1]} {clients[1][0].getsockname()[1]}", flush=True)
    end = time.monotonic() + for_s
    next_hb = next_rate = time.monotonic()
    while not STOP and time.monotonic() < end:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 1.0
            master.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        if rate_hz != -1 and now >= next_rate and master.target_system:  # -1: none, as MAVProxy's
            next_rate = now + every_s
            master.mav.request_data_stream_send(master.target_system, master.target_component,
                                                mav.MAV_DATA_STREAM_ALL, rate_hz, 1)
        ready, _, _ = select.select([master.port] + [c[0] for c in clients], [], [], 0.02)
        while True:  # the vehicle's messages, to every client that has spoken
            try:
                msg = master.recv_msg()
            except OSError:
                return
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            if msg.get_type() == "HEARTBEAT" and msg.type != mav.MAV_TYPE_GCS and not master.target_system:
                master.target_system, master.target_component = msg.get_srcSystem(), msg.get_srcComponent()
            buf = msg.get_msgbuf()
            for sock, addr in clients:
                if addr is not None:
                    try:
                        sock.sendto(buf, addr)
                    except OSError:
                        pass
        for i, (sock, _) in enumerate(clients):
            while True:
                try:
                    data, addr = sock.recvfrom(65536)
                except (BlockingIOError, OSError):
                    break
                clients[i][1] = addr
                master.write(data)
                other_sock, other_addr = clients[1 - i]
                if other_addr is not None:
                    try:
                        other_sock.sendto(data, other_addr)
                    except OSError:
                        pass
        del ready


def gcs(url: str, position_hz: float, every_s: float, for_s: float) -> None:
    conn = open_connection(url, source_system=250, source_component=mav.MAV_COMP_ID_MISSIONPLANNER)
    print("gcs", flush=True)
    end = time.monotonic() + for_s
    next_hb = next_ask = time.monotonic()
    target = None
    while not STOP and time.monotonic() < end:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 1.0
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        if target is not None and now >= next_ask:
            next_ask = now + every_s
            conn.mav.command_long_send(*target, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / position_hz, 0, 0, 0, 0, 0)
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if (msg is not None and target is None and msg.get_type() == "HEARTBEAT"
                and msg.type != mav.MAV_TYPE_GCS and msg.autopilot != mav.MAV_AUTOPILOT_INVALID):
            target = (msg.get_srcSystem(), msg.get_srcComponent())


def main() -> None:
    signal.signal(signal.SIGTERM, _stop)
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="role", required=True)
    r = sub.add_parser("router")
    r.add_argument("--master", required=True)
    r.add_argument("--streamrate", type=int, default=4)
    r.add_argument("--streamrate-every-s", type=float, default=15.0)
    r.add_argument("--for-s", type=float, default=120.0)
    g = sub.add_parser("gcs")
    g.add_argument("--connect", required=True)
    g.add_argument("--position-hz", type=float, default=1.0)
    g.add_argument("--every-s", type=float, default=5.0)
    g.add_argument("--for-s", type=float, default=120.0)
    a = p.parse_args()
    if a.role == "router":
        router(a.master, a.streamrate, a.streamrate_every_s, a.for_s)
    else:
        gcs(a.connect, a.position_hz, a.every_s, a.for_s)


if __name__ == "__main__":
    main()
