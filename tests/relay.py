"""A lossy MAVLink relay for the tests: real sockets on 127.0.0.1 between uavq and a vehicle (mavsim or SITL).

It forwards every MAVLink frame both ways and drops the ones its rules pick, as a lossy radio or a
MAVLink router on a bad link would: chosen message kinds (``COMMAND_ACK`` of one command, a
``COMMAND_LONG`` carrying one command, ...), the n-th of a kind, or a random fraction with a seed.
Frames are cut out of the byte stream (MAVLink 1 and 2, signed or not) and dropped whole; nothing is
rewritten. Every drop is recorded (:attr:`Relay.dropped`) so a test can check that its fault happened.
A :meth:`Relay.stall` holds every frame, both ways, for a while and then delivers them all in one burst, as
a radio link that buffers through a fade (or a router starved of CPU) does.

- :meth:`Relay.tcp` listens on 127.0.0.1 (port 0: the OS picks; :attr:`Relay.url` is uavq's
  ``tcp:127.0.0.1:PORT``) and opens a connection to the vehicle's TCP port for each client it accepts
  (every uavq command is a new client), as ArduCopter SITL's and mavsim's TCP ports expect.
- :meth:`Relay.udp` takes the port a vehicle sends to (PX4 SITL's offboard link sends to 14540+N and
  answers whoever writes to it) and a port of its own (the OS picks) that uavq writes to with
  ``udpout:127.0.0.1:PORT`` (:attr:`Relay.url`) and is answered from.

:class:`Router` is the other shape: several vehicles behind ONE TCP endpoint, as a mavlink-router TCP server
or a single radio gives a lab. It holds one connection to each vehicle's TCP port; every client connection it
accepts receives every vehicle's frames (and every other client's), and a client's frames go to every vehicle
and every other client unchanged: what is not for a vehicle, its autopilot must ignore by ``target_system``,
as MAVLink routing says. It records who sent which setpoints and commands to whom (:attr:`Router.addressed`).
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Optional

from uavq_cli.drone.protocol import mav

TO_VEHICLE, TO_GCS = "to_vehicle", "to_gcs"


@dataclass
class Drop:
    """Drop the frames going ``way`` whose message is ``kind`` (a pymavlink type name) and, with ``where``,
    satisfy it (a predicate on the decoded message); only the ``nth`` ones of those (1-based; None: all)."""

    way: str
    kind: str
    nth: Optional[tuple[int, ...]] = None
    where: Optional[Callable] = None
    seen: int = 0
    dropped: int = 0

    def __post_init__(self):
        assert self.way in (TO_VEHICLE, TO_GCS), self.way
        self.msg_id = getattr(mav, f"MAVLINK_MSG_ID_{self.kind}")


def command_is(command: int) -> Callable:
    """``where`` for COMMAND_LONG / COMMAND_ACK frames of one MAV_CMD."""
    return lambda m: m.command == command


def mode_is(custom_mode_param2: float) -> Callable:
    """``where`` for a MAV_CMD_DO_SET_MODE asking for that param2 (ArduPilot's mode, PX4's main mode)."""
    return lambda m: m.command == mav.MAV_CMD_DO_SET_MODE and int(m.param2) == int(custom_mode_param2)


@dataclass
class Stall:
    """Once the ``nth`` frame of ``kind`` has gone ``way``, hold every frame (both ways) for ``seconds`` of wall
    time, then deliver them in order. :attr:`began` / :attr:`ended` (monotonic s) say that it happened."""

    way: str
    kind: str
    nth: int
    seconds: float
    seen: int = 0
    began: Optional[float] = None
    ended: Optional[float] = None
    msg_id: int = field(init=False)

    def __post_init__(self):
        self.msg_id = getattr(mav, f"MAVLINK_MSG_ID_{self.kind}")

    def holding(self, now: float) -> bool:
        return self.began is not None and now < self.began + self.seconds


@dataclass
class Loss:
    """Drop each frame (either way) with probability ``fraction``, from a generator seeded with ``seed``."""

    fraction: float
    seed: int
    rng: random.Random = field(init=False)
    dropped: int = 0
    passed: int = 0

    def __post_init__(self):
        self.rng = random.Random(self.seed)


class _Splitter:
    """Cuts whole MAVLink frames out of a byte stream: ``feed(bytes)`` → [(msg_id, frame bytes)]; bytes
    that are no frame (noise before a start byte) come out as (None, bytes) and are forwarded as they are."""

    def __init__(self):
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[Optional[int], bytes]]:
        self.buf += data
        out = []
        while self.buf:
            stx = self.buf[0]
            if stx not in (0xFD, 0xFE):
                i = next((k for k, b in enumerate(self.buf) if b in (0xFD, 0xFE)), len(self.buf))
                out.append((None, bytes(self.buf[:i])))
                del self.buf[:i]
                continue
            if len(self.buf) < 3:
                break
            n = self.buf[1]
            if stx == 0xFD:
                size = 10 + n + 2 + (13 if self.buf[2] & 0x01 else 0)
                if len(self.buf) < max(size, 10):
                    break
                msg_id = self.buf[7] | self.buf[8] << 8 | self.buf[9] << 16
            else:
                size = 6 + n + 2
                if len(self.buf) < size:
                    break
                msg_id = self.buf[5]
            out.append((msg_id, bytes(self.buf[:size])))
            del self.buf[:size]
        return out


class Relay:
    """Forwards MAVLink both ways between uavq and a vehicle, dropping what its rules pick (see the module
    docstring). Rules can be added while it runs; it runs in one daemon thread until :meth:`close`."""

    def __init__(self, priority: Optional[Callable[[], None]] = None):
        self.priority = priority  # called first in the relay's thread (tests/sitl.py companion_thread_priority)
        self.rules: list[Drop] = []
        self.loss: Optional[Loss] = None
        self.stalls: list[Stall] = []
        #: every dropped frame: (way, message type, the decoded message or None)
        self.dropped: list[tuple[str, str, object]] = []
        self.url = ""
        self._lock = threading.Lock()
        self._decoder = mav.MAVLink(None)
        self._decoder.robust_parsing = True
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._socks: list[socket.socket] = []
        self._watches: list[tuple[str, int, Optional[Callable], list]] = []

    # ---- rules
    def drop(self, way: str, kind: str, nth=None, where: Optional[Callable] = None) -> Drop:
        rule = Drop(way, kind, None if nth is None else tuple([nth] if isinstance(nth, int) else nth), where)
        with self._lock:
            self.rules.append(rule)
        return rule

    def watch(self, way: str, kind: str, where: Optional[Callable] = None) -> list:
        """A list the relay appends every frame of ``kind`` going ``way`` (and satisfying ``where``) to, decoded,
        as it forwards or drops it: what was sent, whatever became of it."""
        seen: list = []
        with self._lock:
            self._watches.append((way, getattr(mav, f"MAVLINK_MSG_ID_{kind}"), where, seen))
        return seen

    def stall(self, way: str, kind: str, nth: int, seconds: float) -> Stall:
        """Hold everything for ``seconds`` once the ``nth`` ``kind`` has gone ``way`` (TCP; see :class:`Stall`)."""
        rule = Stall(way, kind, nth, seconds)
        with self._lock:
            self.stalls.append(rule)
        return rule

    def _holding(self) -> bool:
        now = time.monotonic()
        with self._lock:
            held = False
            for st in self.stalls:
                if st.holding(now):
                    held = True
                elif st.began is not None and st.ended is None:
                    st.ended = now
            return held

    def random_loss(self, fraction: float, seed: int) -> Loss:
        with self._lock:
            self.loss = Loss(fraction, seed)
        return self.loss

    def dropped_kinds(self, way: Optional[str] = None) -> list[str]:
        with self._lock:
            return [k for w, k, _ in self.dropped if way is None or w == way]

    def _decode(self, frame: bytes):
        try:
            msgs = self._decoder.parse_buffer(frame)
        except Exception:
            return None
        return msgs[0] if msgs else None

    def _passes(self, way: str, msg_id: Optional[int], frame: bytes) -> bool:
        if msg_id is None:
            return True
        with self._lock:
            msg = None
            for way_w, msg_id_w, where_w, seen in self._watches:
                if way_w == way and msg_id_w == msg_id:
                    msg = msg if msg is not None else self._decode(frame)
                    if msg is not None and (where_w is None or where_w(msg)):
                        seen.append(msg)
            for st in self.stalls:
                if st.began is None and st.way == way and st.msg_id == msg_id:
                    st.seen += 1
                    if st.seen == st.nth:
                        st.began = time.monotonic()
            for rule in self.rules:
                if rule.way != way or rule.msg_id != msg_id:
                    continue
                if rule.where is not None:
                    msg = msg if msg is not None else self._decode(frame)
                    if msg is None or not rule.where(msg):
                        continue
                rule.seen += 1
                if rule.nth is None or rule.seen in rule.nth:
                    rule.dropped += 1
                    self.dropped.append((way, rule.kind, msg if msg is not None else self._decode(frame)))
                    return False
            if self.loss is not None:
                if self.loss.rng.random() < self.loss.fraction:
                    self.loss.dropped += 1
                    kind = mav.mavlink_map[msg_id].msgname if msg_id in mav.mavlink_map else str(msg_id)
                    self.dropped.append((way, kind, None))
                    return False
                self.loss.passed += 1
        return True

    def _filter(self, way: str, splitter: _Splitter, data: bytes) -> bytes:
        return b"".join(frame for msg_id, frame in splitter.feed(data) if self._passes(way, msg_id, frame))

    # ---- TCP
    @classmethod
    def tcp(cls, vehicle_port: int, priority: Optional[Callable[[], None]] = None) -> "Relay":
        relay = cls(priority)
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        relay._socks.append(listener)
        relay.url = f"tcp:127.0.0.1:{listener.getsockname()[1]}"
        relay._thread = threading.Thread(target=relay._run_tcp, args=(listener, vehicle_port), daemon=True,
                                         name="test-relay-tcp")
        relay._thread.start()
        return relay

    def _run_tcp(self, listener: socket.socket, vehicle_port: int) -> None:
        if self.priority is not None:
            self.priority()
        pairs: dict[socket.socket, tuple[socket.socket, str, _Splitter]] = {}
        held: dict[socket.socket, list[bytes]] = {}  # what a stall holds back, per socket it goes to
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([listener, *pairs], [], [], 0.02 if held else 0.1)
            except (OSError, ValueError):
                return
            if held and not self._holding():  # the stall is over: everything it held, in one burst
                for sock, chunks in held.items():
                    try:
                        sock.sendall(b"".join(chunks))
                    except OSError:
                        pass
                held.clear()
            for s in ready:
                if s is listener:
                    try:
                        client, _ = listener.accept()
                        upstream = socket.create_connection(("127.0.0.1", vehicle_port), timeout=5.0)
                    except OSError:
                        continue
                    for c in (client, upstream):
                        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    pairs[client] = (upstream, TO_VEHICLE, _Splitter())
                    pairs[upstream] = (client, TO_GCS, _Splitter())
                    continue
                if s not in pairs:
                    continue
                other, way, splitter = pairs[s]
                try:
                    data = s.recv(65536)
                except OSError:
                    data = b""
                if not data:  # one end closed: close the pair
                    for c in (s, other):
                        pairs.pop(c, None)
                        c.close()
                    continue
                out = self._filter(way, splitter, data)
                if out and (other in held or self._holding()):
                    held.setdefault(other, []).append(out)
                elif out:
                    try:
                        other.sendall(out)
                    except OSError:
                        pass
        for c in pairs:
            c.close()

    # ---- UDP
    @classmethod
    def udp(cls, vehicle_sends_to_port: int, priority: Optional[Callable[[], None]] = None) -> "Relay":
        relay = cls(priority)
        vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vsock.bind(("127.0.0.1", vehicle_sends_to_port))
        gsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gsock.bind(("127.0.0.1", 0))  # uavq writes here first (udpout), and is answered where it wrote from
        relay._socks += [vsock, gsock]
        relay.vehicle_port = vsock.getsockname()[1]  # port 0 given: the one the OS picked, for the vehicle
        relay.url = f"udpout:127.0.0.1:{gsock.getsockname()[1]}"
        relay._thread = threading.Thread(target=relay._run_udp, args=(vsock, gsock), daemon=True,
                                         name="test-relay-udp")
        relay._thread.start()
        return relay

    def _run_udp(self, vsock: socket.socket, gsock: socket.socket) -> None:
        if self.priority is not None:
            self.priority()
        vehicle_addr = gcs_addr = None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([vsock, gsock], [], [], 0.1)
            except (OSError, ValueError):
                return
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s is vsock:
                    vehicle_addr = addr
                    out = self._filter(TO_GCS, _Splitter(), data)  # a datagram holds whole frames
                    target, via = gcs_addr, gsock
                else:
                    gcs_addr = addr
                    out = self._filter(TO_VEHICLE, _Splitter(), data)
                    target, via = vehicle_addr, vsock
                if out and target is not None:
                    try:
                        via.sendto(out, target)
                    except OSError:
                        pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for s in self._socks:
            s.close()

    def __enter__(self) -> "Relay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# the messages that fly a vehicle: the Router records their target system per client
ADDRESSED_KINDS = ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT")


class Router:
    """Several vehicles (their TCP ports) behind one TCP endpoint (:attr:`url`), in one daemon thread until
    :meth:`close`: see the module docstring. :attr:`addressed` counts, per accepted client (numbered from 1 in
    the order they connect), each (message type, target system) of :data:`ADDRESSED_KINDS` it sent."""

    def __init__(self, vehicle_ports: list[int]):
        self.addressed: dict[int, Counter] = {}
        self._lock = threading.Lock()
        self._decoder = mav.MAVLink(None)
        self._decoder.robust_parsing = True
        self._ids = {getattr(mav, f"MAVLINK_MSG_ID_{k}") for k in ADDRESSED_KINDS}
        self._stop = threading.Event()
        self._vehicles = []
        for port in vehicle_ports:
            v = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            v.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._vehicles.append(v)
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(8)
        self.url = f"tcp:127.0.0.1:{self._listener.getsockname()[1]}"
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-router-tcp")
        self._thread.start()

    def clients_addressing(self, kind: str) -> dict[int, set[int]]:
        """Per client, the target systems its ``kind`` messages went to."""
        with self._lock:
            return {c: {t for (k, t) in seen if k == kind} for c, seen in self.addressed.items()
                    if any(k == kind for k, _ in seen)}

    def _note(self, client: int, msg_id: int | None, frame: bytes) -> None:
        if msg_id not in self._ids:
            return
        try:
            msgs = self._decoder.parse_buffer(frame)
        except Exception:
            return
        if msgs:
            with self._lock:
                self.addressed.setdefault(client, Counter())[(msgs[0].get_type(), msgs[0].target_system)] += 1

    def _run(self) -> None:
        clients: dict[socket.socket, int] = {}
        try:
            self._route(clients)
        finally:
            for c in clients:
                c.close()

    def _route(self, clients: dict) -> None:
        splitters = {s: _Splitter() for s in self._vehicles}
        count = 0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._listener, *splitters], [], [], 0.1)
            except (OSError, ValueError):
                return
            for s in ready:
                if s is self._listener:
                    try:
                        client, _ = self._listener.accept()
                    except OSError:
                        continue
                    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    client.settimeout(5.0)  # a client that stops reading cannot stall every other one for ever
                    count += 1
                    clients[client] = count
                    splitters[client] = _Splitter()
                    continue
                try:
                    data = s.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    if s in clients:  # a uavq command ended: drop its connection, keep the vehicles'
                        clients.pop(s)
                        splitters.pop(s).buf.clear()
                        s.close()
                        continue
                    return  # a vehicle went away: the router's job is over
                frames = splitters[s].feed(data)
                if s in clients:
                    for msg_id, frame in frames:
                        self._note(clients[s], msg_id, frame)
                out = b"".join(frame for _, frame in frames)
                for other in [*self._vehicles, *clients]:
                    if other is not s and out:
                        try:
                            other.sendall(out)
                        except OSError:
                            pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._listener.close()
        for v in self._vehicles:
            try:
                v.close()
            except OSError:
                pass

    def __enter__(self) -> "Router":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
