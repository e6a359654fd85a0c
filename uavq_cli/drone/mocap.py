"""Motion capture: the position a lab without GPS flies on, and the bridge that carries it to the EKF.

A :class:`PoseSource` gives one rigid body's poses; :func:`open_source` makes one from a session's
``mavlink.mocap`` setting:

- ``udp:PORT`` or ``udp:HOST:PORT`` — any system or a ROS node: one datagram a pose, one ASCII line
  ``BODY T X Y Z [QW QX QY QZ]`` (the rigid body's name, the capture time in seconds on the sender's
  clock, the position in metres and the orientation quaternion, all in the mocap frame); see
  :func:`parse_line`. Bound on 127.0.0.1 unless a host is given.
- ``motioncapture:TYPE[:HOST]`` — libmotioncapture (``pip install 'uavq[mocap]'``), the library
  Crazyswarm2 uses: ``optitrack``, ``vicon``, ``qualisys``, ``vrpn``, ``motionanalysis``, ``nokov``,
  ``fzmotion`` and its own ``mock``.
- ``sitl:URL`` — the simulator's true position of a SITL, to rehearse an indoor set-up on it: ArduPilot's
  SIM_STATE (ask for it on one of its spare serial ports, e.g. ``sitl:tcp:127.0.0.1:5763``) or PX4 SIH's
  HIL_STATE_QUATERNION on its ground-truth MAVLink instance (``sitl:udpin:127.0.0.1:19410``). Both are
  NED already, from the session's ``gps_origin`` (start the simulator there).

Every pose is turned into the autopilot's local NED frame with the session's ``mocap_frame``
(:data:`.frames.FRAMES`: OptiTrack and Motion Analysis stream Y-up, Vicon and Qualisys Z-up; the frame
maths has its own module, :mod:`.frames`) and handed, as it arrives, to the :class:`Bridge`, which sends
it to the autopilot (the firmware's external-navigation message, :mod:`.firmware`) from its own thread
and watches the stream: a pose too old, a rate too low or a jump (a tracking swap) is a
:attr:`Bridge.problem`, which the flight sequence turns into a landing. Nothing here prints.
"""

from __future__ import annotations

import math
import socket
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional

from ..errors import BackendError, InvalidConfig
from .frames import euler_from_quat, geodetic_to_ned, to_ned  # noqa: F401  (euler_from_quat: imported from here too)

RATE_WINDOW = 30          # poses the rate and jitter are measured over
MAX_POSE_M = 10_000.0     # a motion-capture position beyond this from the mocap's origin is no pose of a room


def check_position(xyz: tuple[float, ...]) -> tuple[float, ...]:
    """A mocap position as it came (metres, the mocap frame), or a ValueError if it is not finite or lies
    beyond :data:`MAX_POSE_M` on an axis: no capture volume is that big, and such a pose (``1e308``) turned into
    a cell hundreds of digits long instead of a verdict."""
    if not all(math.isfinite(v) for v in xyz):
        raise ValueError("a field is not finite")
    far = max(abs(v) for v in xyz)
    if far > MAX_POSE_M:
        raise ValueError(f"a position {far:.3g} m from the mocap's origin is beyond any capture volume "
                         f"({MAX_POSE_M / 1000:g} km)")
    return xyz
CONNECT_TIMEOUT_S = 5.0   # wall seconds a source may take to connect before uavq gives up on it, naming the host
SITL_CONNECT_S = 10.0     # wall seconds a SITL's truth link has at least (a SITL booting on a loaded machine)


@dataclass(frozen=True)
class Pose:
    """One pose of the rigid body, local NED. ``t_wall`` is when uavq received it (time.monotonic()),
    ``t_source_s`` the capture time on the source's own clock (None: not given), ``q_ned`` the attitude
    quaternion (w, x, y, z) of the body's FRD axes in NED (None: the source gives none)."""

    t_wall: float
    ned_m: tuple[float, float, float]
    q_ned: Optional[tuple[float, float, float, float]] = None
    t_source_s: Optional[float] = None
    raw_m: Optional[tuple[float, float, float]] = None  # as the mocap gave it, its own frame


# ---------------------------------------------------------------------------------------------- sources
class PoseSource:
    """One rigid body's poses. :meth:`read` blocks up to ``timeout_s`` for the next one (None: none came)."""

    describe: str = "mocap"
    frame: str = "ned"  # the axes its poses came in (turned into NED before they leave the source)

    def read(self, timeout_s: float) -> Optional[Pose]:
        raise NotImplementedError

    def close(self) -> None:
        pass


def parse_line(line: str, frame: str, body: Optional[str], t_wall: float) -> Optional[Pose]:
    """One line of the UDP format, ``BODY T X Y Z [QW QX QY QZ]``, whitespace between the fields: the pose
    in NED, None if it is another body's. A malformed line is a ValueError saying why."""
    fields = line.split()
    if len(fields) not in (5, 9):
        raise ValueError(f"{len(fields)} fields, not 5 (BODY T X Y Z) or 9 (BODY T X Y Z QW QX QY QZ)")
    if body is not None and fields[0] != body:
        return None
    try:
        values = [float(v) for v in fields[1:]]
    except ValueError:
        raise ValueError(f"not a number among {' '.join(fields[1:])!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError("a field is not finite")
    xyz = check_position(tuple(values[1:4]))
    ned, q = to_ned(frame, xyz, values[4:8] if len(values) == 8 else None)
    return Pose(t_wall=t_wall, ned_m=ned, q_ned=q, t_source_s=values[0], raw_m=xyz)


class UdpLineSource(PoseSource):
    """Poses as one-line datagrams (:func:`parse_line`) on a UDP port. Malformed lines are counted in
    :attr:`bad` (the latest reason in :attr:`bad_reason`), never fatal: one bad sender cannot stop a flight."""

    def __init__(self, host: str, port: int, frame: str, body: Optional[str]):
        self.frame, self.body = frame, body
        self.bad, self.bad_reason = 0, None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise BackendError(f"mocap udp:{host}:{port}: cannot listen there: {exc.strerror or exc}") from None
        self.describe = f"udp:{host}:{self.port}"

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def read(self, timeout_s: float) -> Optional[Pose]:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(4096)
            except (socket.timeout, BlockingIOError):
                return None
            except OSError:
                return None
            now = time.monotonic()
            try:
                pose = parse_line(data.decode("ascii", "replace"), self.frame, self.body, now)
            except ValueError as exc:
                self.bad, self.bad_reason = self.bad + 1, str(exc)
                continue
            if pose is not None:
                return pose

    def close(self) -> None:
        self.sock.close()


class MotionCaptureSource(PoseSource):
    """libmotioncapture's rigid body ``body`` (the first one it tracks if None), read in a child process
    (:mod:`.motioncapture_worker`): the library's connect holds the GIL while it blocks, so only a process
    can be given a deadline. BackendError, naming the host, when it has not connected within
    ``connect_timeout_s``; Ctrl-C meanwhile ends the wait (and the child) at once."""

    def __init__(self, kind: str, host: Optional[str], frame: str, body: Optional[str],
                 connect_timeout_s: float = CONNECT_TIMEOUT_S):
        try:
            import motioncapture  # noqa: F401  (here too: the clear line, before a process is started)
        except ImportError:
            raise BackendError("mocap motioncapture: the motioncapture library is not installed "
                               "(pip install 'uavq[mocap]', or pip install motioncapture)") from None
        import subprocess
        import sys

        self.describe = f"motioncapture:{kind}" + (f":{host}" if host else "")
        self.kind, self.host = kind, host
        self.frame, self.body = frame, body
        self.bad, self.bad_reason = 0, None
        # its own session: a Ctrl-C at the terminal reaches uavq alone, which ends the child itself
        self._proc = subprocess.Popen([sys.executable, "-m", "uavq_cli.drone.motioncapture_worker", kind, host or "",
                                       body or ""], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            first = self._first_line(connect_timeout_s)
        except BaseException:
            self.close()
            raise
        if first != "connected":
            self.close()
            why = first[len("error:"):].strip() if first.startswith("error:") else (first or "it ended")
            raise BackendError(f"mocap {self.describe}: {why}")
        self._poses: deque[Pose] = deque(maxlen=1)
        self._ready = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="uavq-motioncapture", daemon=True)
        self._thread.start()

    def _first_line(self, timeout_s: float) -> str:
        """The child's first line, or BackendError at the deadline (select wakes for Ctrl-C: the main thread
        stays interruptible)."""
        import os
        import select

        deadline = time.monotonic() + timeout_s
        fd = self._proc.stdout.fileno()
        line = b""
        while b"\n" not in line:
            left = deadline - time.monotonic()
            if left <= 0:
                where = f" from {self.host}" if self.host else ""
                raise BackendError(f"mocap {self.describe}: no answer{where} within {timeout_s:g} s (is the "
                                   f"{self.kind} host on, reachable and streaming?)")
            ready, _, _ = select.select([fd], [], [], min(left, 0.2))
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break  # the child ended without a word
                line += chunk
        head, _, self._rest = line.partition(b"\n")
        return head.decode("utf-8", "replace").strip()

    def _run(self) -> None:
        import os

        fd = self._proc.stdout.fileno()
        buf = self._rest
        while True:
            while b"\n" in buf:
                raw, _, buf = buf.partition(b"\n")
                now = time.monotonic()
                try:
                    pose = parse_line(raw.decode("ascii", "replace"), self.frame, None, now)
                except ValueError as exc:
                    self.bad, self.bad_reason = self.bad + 1, str(exc)
                    continue
                with self._ready:
                    self._poses.append(pose)
                    self._ready.notify()
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                return
            if not chunk:
                return  # the child ended (or was ended): the stream stops, which the bridge says
            buf += chunk

    def read(self, timeout_s: float) -> Optional[Pose]:
        with self._ready:
            if not self._poses:
                self._ready.wait(timeout_s)
            return self._poses.popleft() if self._poses else None

    def close(self) -> None:
        proc = self._proc
        if proc.poll() is None:
            proc.kill()  # SIGKILL: a library blocked holding the GIL answers nothing else
        try:
            proc.wait(5.0)
        except Exception:
            pass
        reader = getattr(self, "_thread", None)
        if reader is not None:
            reader.join(1.0)  # it reads EOF now; only then may the pipe's descriptor be closed (and reused)
        try:
            proc.stdout.close()
        except (OSError, ValueError):
            pass


class SitlTruthSource(PoseSource):
    """A SITL's own true position over MAVLink (ArduPilot SIM_STATE, PX4 SIH HIL_STATE_QUATERNION), in NED
    from ``ref`` (lat, lon, alt): the session's gps_origin, the EKF origin uavq gives the vehicle, so the
    poses are where the EKF's local frame puts them. Start the simulator there (ArduPilot ``--home``, PX4
    SIH_LOC_LAT0/LON0/H0). ``rate_hz`` is asked of ArduPilot in vehicle time; PX4 sends its own rate."""

    def __init__(self, url: str, ref: tuple[float, float, float], rate_hz: float = 50.0, wait_s: float = 10.0):
        from .protocol import mav, open_connection

        self.describe = f"sitl:{url}"
        self.ref = ref
        self._mav = mav
        try:
            self.conn = open_connection(url, connect_timeout_s=wait_s, source_system=254,
                                        source_component=mav.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                                        autoreconnect=False, retries=1)
        except (OSError, ValueError) as exc:
            raise BackendError(f"mocap {self.describe}: cannot open it: {exc}") from None
        self.firmware = None
        deadline = time.monotonic() + wait_s
        while self.firmware is None and time.monotonic() < deadline:
            self._heartbeat()
            msg = self.conn.recv_match(type=["HEARTBEAT", "HIL_STATE_QUATERNION"], blocking=True, timeout=0.2)
            if msg is None or (msg.get_type() == "HEARTBEAT" and msg.type == mav.MAV_TYPE_GCS):
                continue
            px4 = msg.get_type() == "HIL_STATE_QUATERNION" or msg.autopilot == mav.MAV_AUTOPILOT_PX4
            self.firmware = "px4" if px4 else "ardupilot"
            self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), msg.get_srcComponent()
        if self.firmware is None:
            self.conn.close()
            raise BackendError(f"mocap {self.describe}: no SITL heard there within {wait_s:g} s")
        # ArduPilot sends SIM_STATE only when asked; PX4 SIH sends its truth at 25 Hz unless asked for more
        msg_id = mav.MAVLINK_MSG_ID_SIM_STATE if self.firmware == "ardupilot" else mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component,
                                        mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / rate_hz, 0, 0, 0, 0, 0)
        self._hb_at = 0.0

    def _heartbeat(self) -> None:
        try:
            self.conn.mav.heartbeat_send(self._mav.MAV_TYPE_GCS, self._mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        except OSError:
            pass

    def read(self, timeout_s: float) -> Optional[Pose]:
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if now - self._hb_at >= 1.0:
                self._hb_at = now
                self._heartbeat()
            left = deadline - now
            if left <= 0:
                return None
            try:
                msg = self.conn.recv_match(type=["SIM_STATE", "HIL_STATE_QUATERNION"], blocking=True,
                                           timeout=min(left, 0.5))
            except OSError:
                return None
            if msg is None:
                continue
            now = time.monotonic()
            if msg.get_type() == "SIM_STATE":
                # lat_int/lon_int: the float lat/lon are degE7 in a float32 (~1.4 m steps)
                lat, lon, alt = msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt
                q, t_s = (msg.q1, msg.q2, msg.q3, msg.q4), None
            else:
                lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0
                q, t_s = tuple(msg.attitude_quaternion), None  # SIH leaves time_usec 0
            ned = geodetic_to_ned(lat, lon, alt, self.ref)
            return Pose(t_wall=now, ned_m=ned, q_ned=tuple(float(v) for v in q), t_source_s=t_s, raw_m=ned)

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


def parse_source(spec: str) -> tuple[str, tuple]:
    """A ``mocap`` setting → (kind, arguments); InvalidConfig with one line when it is not one."""
    text = spec.strip()
    kind, _, rest = text.partition(":")
    if kind == "udp":
        host, _, port = rest.rpartition(":")
        if port.isdigit() and 0 < int(port) < 65536:
            return "udp", (host or "127.0.0.1", int(port))
    elif kind == "motioncapture" and rest:
        mtype, _, host = rest.partition(":")
        return "motioncapture", (mtype, host or None)
    elif kind == "sitl" and rest:
        from .url import parse_mavlink_url

        try:
            url = parse_mavlink_url(rest)
        except InvalidConfig:
            pass
        else:
            if url.network:
                return "sitl", (url.device,)
    raise InvalidConfig(f"--mocap {spec!r}: not a mocap source: udp:PORT (or udp:HOST:PORT), "
                        f"motioncapture:TYPE[:HOST] (optitrack, vicon, qualisys, vrpn, ...) or sitl:MAVLINK-URL")


def connect_wait_s(spec: str, connect_timeout_s: float = CONNECT_TIMEOUT_S) -> float:
    """The wall seconds :func:`open_source` may wait for the source ``spec`` names to answer (0: none, a UDP
    port is only bound)."""
    kind, _ = parse_source(spec)
    if kind == "udp":
        return 0.0
    return max(SITL_CONNECT_S, connect_timeout_s) if kind == "sitl" else connect_timeout_s


def open_source(spec: str, frame: str, body: Optional[str], ref: tuple[float, float, float],
                connect_timeout_s: float = CONNECT_TIMEOUT_S) -> PoseSource:
    """The source a ``mocap`` setting names; ``ref`` (the session's gps_origin) places a SITL's truth. A
    source that has not connected within ``connect_timeout_s`` (wall) is a BackendError naming it."""
    kind, args = parse_source(spec)
    if kind == "udp":
        return UdpLineSource(*args, frame=frame, body=body)
    if kind == "motioncapture":
        return MotionCaptureSource(*args, frame=frame, body=body, connect_timeout_s=connect_timeout_s)
    return SitlTruthSource(*args, ref=ref, wait_s=connect_wait_s(spec, connect_timeout_s))


# ---------------------------------------------------------------------------------------------- the bridge
@dataclass
class StreamStats:
    """The stream as the bridge saw it. Rates and ages are in vehicle time (a SITL may run faster than the
    wall clock)."""

    poses: int = 0
    sent: int = 0
    rate_hz: Optional[float] = None
    age_s: Optional[float] = None
    jitter_ms: Optional[float] = None
    last: Optional[Pose] = None


class Bridge:
    """Reads ``source`` on its own thread and hands every pose to ``send(pose)`` (the autopilot's
    external-navigation message), unless the stream has failed. ``clock_ratio()`` is vehicle seconds per
    wall second (1 on a real vehicle), so the limits read in vehicle time, as the EKF sees them:
    ``timeout_s`` without a pose, a rate under ``min_rate_hz``, a step over ``jump_m`` between two poses.

    A jump latches (:attr:`fault`) and stops the stream to the autopilot: a swapped track must never be fused.
    Staleness and rate are judged when asked (:attr:`problem`), against the latest arrivals."""

    def __init__(self, source: PoseSource, send: Optional[Callable[[Pose], None]], timeout_s: float,
                 min_rate_hz: float, jump_m: float, clock_ratio: Callable[[], float] = lambda: 1.0):
        self.source, self.send = source, send
        self.timeout_s, self.min_rate_hz, self.jump_m = timeout_s, min_rate_hz, jump_m
        self.clock_ratio = clock_ratio
        self.fault: Optional[str] = None
        self.started_wall = time.monotonic()
        self._arrivals: deque[float] = deque(maxlen=RATE_WINDOW)
        self._last: Optional[Pose] = None
        self._poses = self._sent = 0
        self.first_sent_wall: Optional[float] = None  # when the autopilot got the first pose (time.monotonic())
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.error: Optional[str] = None
        # when the source was last asked and answered (a pose or nothing): staleness is what the bridge saw,
        # never a guess made while its own thread had no CPU
        self._polled = self.started_wall
        self._thread = threading.Thread(target=self._run, name="uavq-mocap-bridge", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                pose = self.source.read(0.1)
            except Exception as exc:  # a source that breaks is a stream that stopped: said, never a crash
                self.error = f"{type(exc).__name__}: {exc}"
                time.sleep(0.05)
                continue
            finally:
                self._polled = time.monotonic()
            if pose is None:
                continue
            with self._lock:
                prev = self._last
                if prev is not None and self.fault is None:
                    step = math.dist(prev.ned_m, pose.ned_m)
                    if step > self.jump_m:
                        self.fault = (f"the mocap position jumped {step:.2f} m between two poses (over the "
                                      f"{self.jump_m:g} m limit: a tracking swap?); poses are no longer sent")
                self._last = pose
                self._poses += 1
                self._arrivals.append(pose.t_wall)
                faulted = self.fault is not None
            if faulted or self.send is None or self._stop.is_set():
                continue
            try:
                self.send(pose)
            except Exception as exc:
                self.error = f"sending: {type(exc).__name__}: {exc}"
                continue
            with self._lock:
                self._sent += 1
                if self.first_sent_wall is None:
                    self.first_sent_wall = time.monotonic()

    @staticmethod
    def _rate_hz(arrivals: list[float], ratio: float) -> Optional[float]:
        """Poses a second of vehicle time over the arrival window (None: too few to say)."""
        if len(arrivals) < 3 or arrivals[-1] <= arrivals[0]:
            return None
        return (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) / ratio

    def stats(self, now: Optional[float] = None) -> StreamStats:
        now = time.monotonic() if now is None else now
        ratio = max(1.0, self.clock_ratio())
        with self._lock:
            arrivals = list(self._arrivals)
            last = self._last
            st = StreamStats(poses=self._poses, sent=self._sent, last=last)
        if last is not None:
            st.age_s = (now - last.t_wall) * ratio
        st.rate_hz = self._rate_hz(arrivals, ratio)
        if len(arrivals) >= 3:
            st.jitter_ms = statistics.pstdev([b - a for a, b in zip(arrivals, arrivals[1:])]) * 1000.0 * ratio
        return st

    @property
    def problem(self) -> Optional[str]:
        """What is wrong with the stream now (None: a flight can rely on it). A stream is stale only once the
        bridge has looked for a pose after the timeout and found none."""
        if self.fault:
            return self.fault
        # checked on every position sample in flight: the rate and the last pose only (no jitter, no copy of
        # the counts), the same verdict stats() would give
        with self._lock:
            arrivals = list(self._arrivals)
            last = self._last
        src = self.source.describe
        ratio = max(1.0, self.clock_ratio())
        error = f" ({self.error})" if self.error else ""
        if last is None:
            waited = (self._polled - self.started_wall) * ratio
            return (f"no pose from mocap {src} yet{error}" if waited <= self.timeout_s else
                    f"no pose from mocap {src} in {waited:.1f} s{error}")
        silent = (self._polled - last.t_wall) * ratio
        if silent > self.timeout_s:
            return (f"the mocap poses stopped: none from {src} for {silent:.2f} s (limit {self.timeout_s:g} s)"
                    + error)
        rate_hz = self._rate_hz(arrivals, ratio)
        if rate_hz is not None and rate_hz < self.min_rate_hz:
            return f"the mocap stream from {src} is too slow: {rate_hz:.1f} Hz, under the {self.min_rate_hz:g} Hz minimum"
        return None

    @property
    def has_rate_window(self) -> bool:
        """Whether a rate window's worth of poses has arrived, enough to judge the stream."""
        with self._lock:
            return len(self._arrivals) >= RATE_WINDOW

    def close(self) -> None:
        try:
            self._stop.set()
            self._thread.join(timeout=1.0)
        finally:  # a second Ctrl-C in the join must not leave the source (a library's process) running
            self.source.close()
