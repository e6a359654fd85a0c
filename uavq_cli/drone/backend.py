"""The MAVLink drone backend: fly a session on ArduPilot Copter (GUIDED) or PX4 (OFFBOARD).

Every move is the same :class:`~uavq_cli.flight.MoveController` the simulator uses, driven by each
LOCAL_POSITION_NED message with the vehicle's own ``time_boot_ms`` as the clock (so a simulator
running faster than real time flies the same way), and answered with one velocity-only
SET_POSITION_TARGET_LOCAL_NED (type mask 0x0DC7, MAV_FRAME_LOCAL_NED, all three axes: the vertical
axis is a P term holding the flight altitude). The grid is placed in the room by
:mod:`uavq_cli.drone.room`.

Threads: the caller's thread does all receiving and all control; while it waits (mode change, arm,
climb) it answers each position sample with a hold setpoint (a gentle P term back to the hold point, the
takeoff spot or the cell flown to, and the altitude P).
One small daemon thread (the *keeper*) sends the GCS heartbeat at 1 Hz of vehicle time and, whenever
no setpoint has gone out for 1.5 control periods (for example while the training loop commits a
step), the same hold — PX4 leaves OFFBOARD without a steady stream.
Both go through :meth:`MavlinkBackend._send_setpoint_ned`, the one place setpoints are sent.

Safety (docs/drone.md): a geofence clips every setpoint and lands the vehicle if the measured position
leaves the grid's box plus a margin; low battery and Ctrl-C land it; a silent link abandons the move
and leaves the vehicle to the autopilot's GCS failsafe. Every failure raises MoveFailed (never
committed) or BackendError, each with one line; every wait has a deadline and every receive loop a
no-traffic watchdog.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, NoReturn, Optional

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect: speak MAVLink 2

from pymavlink import mavutil  # noqa: E402

from ..config import SessionConfig  # noqa: E402
from ..errors import BackendError, MoveFailed  # noqa: E402
from ..flight import Move, MoveController  # noqa: E402
from ..grid import Cell, cell_center_m, format_cell  # noqa: E402
from ..pid import PID  # noqa: E402
from .room import Room, clamp_velocity_to_box, room_from_config  # noqa: E402
from .velocity_bias import VelocityBias  # noqa: E402

mav = mavutil.mavlink

ARDUPILOT, PX4 = "ArduPilot", "PX4"
AC_GUIDED, AC_LOITER, AC_LAND = 4, 5, 9
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_LOITER, PX4_SUB_LAND = 3, 6
PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW",
                  9: "PRECLAND"}
VELOCITY_ONLY_MASK = 0x0DC7  # ignore position (1|2|4), acceleration (64|128|256), yaw (1024), yaw rate (2048)
STREAM_RATES_HZ = {mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0, mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
                   mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                   mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}  # its time_boot_ms going back = a reboot
STREAM_WATCH_EVERY_S = 1.0  # how often the streams are checked for ones that stopped (wall)
STREAM_REASK_S = 2.0        # a stream missing this long (and at least 3 of its periods) is asked for again
MIN_SETPOINT_RATE_HZ = 10.0
PX4_OFFBOARD_WARMUP_S = 1.2  # vehicle seconds of setpoints before asking PX4 for OFFBOARD
# the estimator's health: ArduPilot's EKF_STATUS_REPORT and PX4's ESTIMATOR_STATUS share these bits
EKF_STREAM = {ARDUPILOT: mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, PX4: mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS}
EKF_NEEDED = {mav.EKF_ATTITUDE: "attitude", mav.EKF_POS_HORIZ_REL: "horizontal position"}
EKF_REPORT_WAIT_S = 2.0     # wall seconds to wait for a first estimator report before going without it
ON_GROUND_M = 0.3           # an armed vehicle this close to the floor is on the ground, m
PROGRESS_EVERY_S = 5.0
HOLD_KP = 0.8                # (m/s)/m: a hover pulls back to its hold point (the cell flown to, or the takeoff spot)
HOLD_MAX_SPEED_MPS = 0.5
GPS_FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D fix", 3: "3D fix", 4: "DGPS fix", 5: "RTK float", 6: "RTK fixed",
                 7: "static", 8: "PPP"}
RESULT_NAMES = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported", 4: "failed",
                5: "in progress", 6: "cancelled"}


def ekf_problem(firmware: Optional[str], flags: Optional[int]) -> Optional[str]:
    """What an estimator report says is wrong with the position it gives, read the way its firmware means
    it (None: fine, or never reported).

    Both firmwares need attitude and a relative horizontal position. ArduPilot's EKF3 sets
    CONST_POS_MODE only when it has no position aiding (flags 0x00a7 before the GPS/EKF origin). PX4's
    EKF2 sets the same bit whenever the vehicle is at rest, with a perfectly good position (flags 0x03ff
    on the ground), so on PX4 the bit says nothing: its accelerometer-error bit does."""
    if flags is None:
        return None
    if firmware != PX4 and flags & mav.EKF_CONST_POS_MODE:
        return f"the EKF is in constant-position mode: no position aiding (flags 0x{flags:04x})"
    if firmware == PX4 and flags & mav.ESTIMATOR_ACCEL_ERROR:
        return f"the EKF reports an accelerometer error (flags 0x{flags:04x})"
    missing = [what for bit, what in EKF_NEEDED.items() if not flags & bit]
    if missing:
        return f"the EKF has no {' and no '.join(missing)} estimate (flags 0x{flags:04x})"
    return None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(firmware: str, custom_mode: int) -> str:
    """A readable flight mode. PX4's is decoded by hand (pymavlink misreads OFFBOARD, issue #793)."""
    if firmware == PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_NAMES.get(main, f"main{main}")
        return f"AUTO.{PX4_AUTO_NAMES.get(sub, sub)}" if main == PX4_MAIN_AUTO else name
    return mavutil.mode_mapping_acm.get(custom_mode, f"mode{custom_mode}")


def parse_connect(url: str) -> tuple[str, int]:
    """A connect URL → (pymavlink device, baud). Serial devices take ``/dev/ttyACM0:57600`` or ``,57600``."""
    if url.startswith(("udp:", "udpin:", "udpout:", "tcp:", "tcpin:")):
        return url, 115200
    for sep in (",", ":"):
        head, _, tail = url.rpartition(sep)
        if head and tail.isdigit():
            return head, int(tail)
    return url, 115200


class CommandRefused(BackendError):
    """The autopilot answered a command with a refusal (``result`` is the MAV_RESULT)."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


class _LinkLost(Exception):
    pass


class _Fault(Exception):
    """A safety condition seen in flight: the vehicle must be landed before the move fails."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass
class Telemetry:
    """What the vehicle last told us. Times: ``*_wall`` are time.monotonic(), ``t_boot_s`` is vehicle time."""

    armed: bool = False
    custom_mode: int = 0
    heartbeat_wall: float = 0.0
    rx_wall: float = 0.0
    t_boot_s: Optional[float] = None
    ned_m: Optional[tuple[float, float, float]] = None
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_bias_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # see uavq_cli.drone.velocity_bias
    position_wall: float = 0.0
    position_seq: int = 0
    battery_pct: Optional[float] = None
    battery_v: Optional[float] = None
    sensors_present: int = 0
    sensors_health: int = 0
    landed_state: Optional[int] = None
    boot_s: Optional[float] = None  # the latest time_boot_ms seen (SYSTEM_TIME, LOCAL_POSITION_NED), s
    rx_by_id: dict[int, float] = field(default_factory=dict)  # message id → wall time last received
    ekf_flags: Optional[int] = None  # EKF_STATUS_REPORT / ESTIMATOR_STATUS flags; None: never reported
    version: Optional[str] = None
    gps: Optional[str] = None  # GPS_RAW_INT in words, when the autopilot sends it
    texts: list[str] = field(default_factory=list)
    acks: dict[int, int] = field(default_factory=dict)


class MavlinkBackend:
    """A MAVLink autopilot behind the Backend protocol. ``connect`` is a pymavlink URL (``tcp:HOST:PORT``,
    ``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``, ``/dev/ttyACM0:57600``). Nothing happens until
    :meth:`begin` (or :meth:`preflight`)."""

    name = "mavlink"

    def __init__(self, cfg: SessionConfig, connect: str):
        self.cfg, self.url = cfg, connect
        self.m = cfg.mavlink
        self.ctl = cfg.controller
        self.room: Room = room_from_config(cfg)
        self.grid = cfg.grid.to_grid()
        self.pid = PID(self.ctl.kp, self.ctl.ki, self.ctl.kd, self.ctl.max_speed_mps, self.ctl.integral_limit_ms)
        self.position_rate_hz = max(self.ctl.rate_hz, MIN_SETPOINT_RATE_HZ)
        self.conn = None
        self.tel = Telemetry()
        self.firmware: Optional[str] = None
        self.on_info: Callable[[str], None] = lambda text: None
        self._send_lock = threading.Lock()
        self._keeper: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._streaming = False          # setpoints are ours to send (vehicle in GUIDED/OFFBOARD under us)
        self._last_setpoint_wall = 0.0
        self._clock_ratio = 1.0           # vehicle seconds per wall second, measured from time_boot_ms
        self._clock_anchor: Optional[tuple[float, float]] = None
        self._eof = False
        self._airborne = False
        self._link_lost = False
        self._released = False
        self._ended = False
        self.last_cell: Optional[Cell] = None
        self._streams_asked_at, self._legacy_sent = 0.0, False
        self._rates: dict[int, float] = {}        # the streams asked for, Hz
        self._reasked: dict[int, float] = {}      # message id → wall time last asked for
        self._watched_at = 0.0
        self._reboot: Optional[tuple[float, float]] = None  # (clock before, clock after) of a reboot seen
        self._waiting_position = False
        self._vel_bias = VelocityBias()
        self._hold_grid_m: Optional[tuple[float, float]] = None  # where a hover holds, grid m

    # ------------------------------------------------------------------ link
    def _connect(self) -> None:
        if self.conn is not None:
            return
        device, baud = parse_connect(self.url)
        try:
            conn = mavutil.mavlink_connection(device, baud=baud, source_system=self.m.gcs_system_id,
                                              source_component=mav.MAV_COMP_ID_MISSIONPLANNER,
                                              autoreconnect=False, retries=1)
        except (OSError, ValueError) as exc:  # pyserial's SerialException is an OSError
            raise BackendError(f"cannot open MAVLink link {self.url}: {exc}") from None
        except ImportError as exc:
            raise BackendError(f"cannot open MAVLink link {self.url}: {exc} (serial links need pyserial: "
                               f"pip install pyserial)") from None
        # pymavlink's TCP client prints and spins on EOF without autoreconnect: note it and stop instead
        conn.handle_eof = conn.handle_disconnect = self._on_eof
        self.conn = conn
        self._stop.clear()
        self._keeper = threading.Thread(target=self._keep, name="uavq-mavlink-keeper", daemon=True)
        self._keeper.start()
        self._wait_heartbeat()
        self._request_streams()
        self._request_version()
        self.on_info(f"connected to {self.firmware} {self.tel.version or '(version unknown)'} at {self.url} "
                     f"(system {self.conn.target_system}), {mode_name(self.firmware, self.tel.custom_mode)}, "
                     f"{'armed' if self.tel.armed else 'disarmed'}")

    def _on_eof(self) -> None:
        self._eof = True

    def _wait_heartbeat(self) -> None:
        self.on_info(f"waiting for a heartbeat on {self.url}, {self.m.heartbeat_timeout_s:g} s")
        deadline = time.monotonic() + self.m.heartbeat_timeout_s
        while time.monotonic() < deadline:
            msg = self._recv(0.1)
            if msg is None or msg.get_type() != "HEARTBEAT":
                if self._eof:
                    raise BackendError(f"the MAVLink link {self.url} was closed by the other end")
                continue
            if msg.type == mav.MAV_TYPE_GCS or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                continue
            if msg.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
                self.firmware = ARDUPILOT
            elif msg.autopilot == mav.MAV_AUTOPILOT_PX4:
                self.firmware = PX4
            else:
                raise BackendError(f"the autopilot at {self.url} is neither ArduPilot nor PX4 "
                                   f"(MAV_AUTOPILOT {msg.autopilot}); uavq flies only those two")
            self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), msg.get_srcComponent()
            self._dispatch(msg)
            return
        raise BackendError(f"no autopilot HEARTBEAT from {self.url} within {self.m.heartbeat_timeout_s:g} s")

    def _request_streams(self) -> None:
        now = time.monotonic()
        self._streams_asked_at, self._legacy_sent = now, False
        rates = dict(STREAM_RATES_HZ)
        rates[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = self.position_rate_hz
        if self.firmware in EKF_STREAM:
            rates[EKF_STREAM[self.firmware]] = 2.0
        self._rates = rates
        for msg_id, hz in rates.items():
            self._command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            self._reasked[msg_id] = now

    def _watch_streams(self, now: float) -> None:
        """Ask again for any stream that stopped or never came: a SET_MESSAGE_INTERVAL lost on a lossy
        radio, or an autopilot that rebooted and forgot them. A stream that had been arriving and stopped
        gets all of them asked for again, and is said; one that never came (LOCAL_POSITION_NED before
        the EKF has an origin) is asked for again quietly."""
        self._watched_at = now
        stale = [msg_id for msg_id, hz in self._rates.items()
                 if now - max(self.tel.rx_by_id.get(msg_id, 0.0), self._reasked.get(msg_id, 0.0))
                 > max(STREAM_REASK_S, 3.0 / hz)]
        stopped = [msg_id for msg_id in stale if msg_id in self.tel.rx_by_id]
        for msg_id in (self._rates if stopped else stale):
            self._command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / self._rates[msg_id])
            self._reasked[msg_id] = now
        if stopped:
            names = [mav.mavlink_map[i].msgname if i in mav.mavlink_map else str(i) for i in stopped]
            self.on_info(f"{', '.join(names)} stopped arriving: asked for every stream again")

    def _request_version(self) -> None:
        self._command_nowait(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        self._wait(lambda: self.tel.version is not None, "AUTOPILOT_VERSION", wall_s=1.5, fail=False)

    def _recv(self, timeout_s: float):
        """The next message from anyone, or None after ``timeout_s``."""
        try:
            msg = self.conn.recv_msg()
            if msg is None:
                self.conn.select(timeout_s)
                msg = self.conn.recv_msg()
        except OSError:
            self._eof = True
            return None
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        return msg

    def _pump(self, timeout_s: float = 0.05) -> Optional[str]:
        """Receive and dispatch what arrives within ``timeout_s``; return the last message type. Raises
        _LinkLost when nothing has come from the vehicle for ``link_timeout_s`` (wall time)."""
        msg = self._recv(timeout_s)
        kind = None
        while msg is not None:
            if msg.get_srcSystem() == self.conn.target_system:
                kind = msg.get_type()
                self._dispatch(msg)
            msg = self._recv(0.0)
        now = time.monotonic()
        if self._eof:
            raise _LinkLost(f"the MAVLink link {self.url} was closed by the vehicle")
        if now - self.tel.rx_wall > self.m.link_timeout_s:
            raise _LinkLost(f"no telemetry from {self.url} for {self.m.link_timeout_s:g} s")
        if self._reboot is not None:
            self._on_reboot()
        if self._rates and now - self._watched_at >= STREAM_WATCH_EVERY_S:
            self._watch_streams(now)
        return kind

    def _on_reboot(self) -> None:
        before, after = self._reboot
        self._reboot = None
        what = f"the autopilot rebooted (its clock went back from {before:.1f} s to {after:.1f} s)"
        if self._airborne or self.tel.armed:
            raise _LinkLost(f"{what} with the vehicle under uavq")
        self._request_streams()  # a rebooted autopilot has forgotten every stream interval
        if not self._waiting_position:
            raise BackendError(f"{what} during the preflight; check it, then run the command again")
        self.on_info(f"{what}: asked for its streams again; waiting for its position estimate")

    def _dispatch(self, msg) -> None:
        t, now = self.tel, time.monotonic()
        t.rx_wall = now
        t.rx_by_id[msg.get_msgId()] = now
        kind = msg.get_type()
        if kind in ("SYSTEM_TIME", "LOCAL_POSITION_NED"):
            boot_s = msg.time_boot_ms / 1000.0
            if t.boot_s is not None and boot_s < t.boot_s - 1.0:  # the clock went back: a reboot
                self._reboot = (t.boot_s, boot_s)
                t.ned_m, t.ekf_flags, t.sensors_health = None, None, 0
                t.rx_by_id = {msg.get_msgId(): now}
                self._clock_anchor = None
                self._vel_bias.reset()
            t.boot_s = boot_s
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() == self.conn.target_component:
                armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                if armed and not t.armed:
                    # on the ground the estimate's offset is another one (PX4 reads 0.2 m/s at rest):
                    # learn the airborne one afresh rather than push the liftoff sideways with it
                    self._vel_bias.reset()
                t.armed = armed
                t.custom_mode = msg.custom_mode
                t.heartbeat_wall = now
        elif kind == "LOCAL_POSITION_NED":
            t_s = msg.time_boot_ms / 1000.0
            if self._clock_anchor is None:
                self._clock_anchor = (now, t_s)
            elif now - self._clock_anchor[0] >= 0.1:
                ratio = (t_s - self._clock_anchor[1]) / (now - self._clock_anchor[0])
                self._clock_ratio = max(1.0, ratio)
                self._clock_anchor = (now, t_s)
            t.t_boot_s = t_s
            t.ned_m = (msg.x, msg.y, msg.z)
            t.vel_ned_mps = (msg.vx, msg.vy, msg.vz)
            t.vel_bias_ned_mps = self._vel_bias.update(t_s, t.ned_m, t.vel_ned_mps)
            t.position_wall = now
            t.position_seq += 1
        elif kind == "SYS_STATUS":
            t.sensors_present, t.sensors_health = msg.onboard_control_sensors_present, msg.onboard_control_sensors_health
            if msg.battery_remaining >= 0:
                t.battery_pct = float(msg.battery_remaining)
            if msg.voltage_battery != 65535:
                t.battery_v = msg.voltage_battery / 1000.0
        elif kind == "BATTERY_STATUS":
            if msg.battery_remaining >= 0:
                t.battery_pct = float(msg.battery_remaining)
            if t.battery_v is None:
                cells = [v for v in msg.voltages if v not in (65535, 0)]
                if cells:
                    t.battery_v = sum(cells) / 1000.0
        elif kind == "EXTENDED_SYS_STATE":
            t.landed_state = msg.landed_state
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            t.ekf_flags = msg.flags
        elif kind == "COMMAND_ACK":
            if msg.target_system in (0, self.m.gcs_system_id):  # not an answer to another GCS
                t.acks[msg.command] = msg.result
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00").strip()
            if text:
                t.texts = (t.texts + [text])[-10:]
                self.on_info(f"autopilot: {text}")
        elif kind == "GPS_RAW_INT":
            fix = GPS_FIX_NAMES.get(msg.fix_type, f"fix type {msg.fix_type}")
            t.gps = fix if msg.fix_type <= 1 else f"{fix}, {msg.satellites_visible} satellites"
        elif kind == "AUTOPILOT_VERSION":
            v = msg.flight_sw_version
            t.version = f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"

    # ------------------------------------------------------------------ sending
    def _send(self, fn: Callable, *args) -> None:
        with self._send_lock:
            try:
                fn(*args)
            except OSError:
                self._eof = True

    def _command_nowait(self, command: int, *params: float, confirmation: int = 0) -> None:
        p = (list(params) + [0.0] * 7)[:7]
        self.tel.acks.pop(command, None)
        self._send(self.conn.mav.command_long_send, self.conn.target_system, self.conn.target_component,
                   command, confirmation, *p)

    def _command(self, command: int, what: str, *params: float) -> None:
        """COMMAND_LONG and its COMMAND_ACK; a refusal is a BackendError that quotes the autopilot."""
        texts_before = len(self.tel.texts)
        answered = lambda: self.tel.acks.get(command, mav.MAV_RESULT_IN_PROGRESS) != mav.MAV_RESULT_IN_PROGRESS  # noqa: E731
        self._command_nowait(command, *params)
        # a takeoff is not repeated: a vehicle already climbing would refuse the second one
        retry = command != mav.MAV_CMD_NAV_TAKEOFF
        if retry and not self._wait(answered, what, wall_s=self.m.command_timeout_s / 2.0, fail=False):
            self._command_nowait(command, *params, confirmation=1)  # once more: a UDP packet may be lost
        self._wait(answered, f"the autopilot's answer to {what}",
                   wall_s=self.m.command_timeout_s / 2.0 if retry else self.m.command_timeout_s)
        result = self.tel.acks[command]
        if result != mav.MAV_RESULT_ACCEPTED:
            self._pump(0.1)  # the STATUSTEXT explaining a refusal usually follows the ACK
            said = "; ".join(self.tel.texts[texts_before:])
            raise CommandRefused(f"{what} refused by the autopilot ({RESULT_NAMES.get(result, result)})"
                                 + (f": {said}" if said else ""), result)

    def _send_setpoint_ned(self, vn_mps: float, ve_mps: float, vd_mps: float) -> None:
        """The one place velocity setpoints leave uavq: LOCAL_NED, velocity only, all three axes. The
        autopilot flies its velocity *estimate* at the setpoint, so the estimate's measured offset from
        the position's motion is added: the vehicle then moves at the commanded rate over the ground."""
        t_ms = int((self.tel.t_boot_s or 0.0) * 1000) & 0xFFFFFFFF
        bn, be, bd = self.tel.vel_bias_ned_mps
        self._last_setpoint_wall = time.monotonic()
        self._send(self.conn.mav.set_position_target_local_ned_send, t_ms, self.conn.target_system,
                   self.conn.target_component, mav.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY_MASK,
                   0.0, 0.0, 0.0, vn_mps + bn, ve_mps + be, vd_mps + bd, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _vertical_mps(self, down_m: float) -> float:
        vd = self.m.altitude_kp * (self.room.down_m - down_m)
        lim = self.m.max_vertical_speed_mps
        return max(-lim, min(lim, vd))

    def _send_grid_velocity(self, vx_mps: float, vy_mps: float) -> None:
        """A grid-frame horizontal command, clipped to the fence, rotated to NED, altitude held."""
        n, e, d = self.tel.ned_m
        x, y = self.room.ned_to_grid(n, e)
        vx, vy = clamp_velocity_to_box(self.room, x, y, vx_mps, vy_mps, self.m.fence_margin_m,
                                       self.m.fence_lookahead_s)
        vn, ve = self.room.grid_vel_to_ned(vx, vy)
        self._send_setpoint_ned(vn, ve, self._vertical_mps(d))

    def _send_hold(self) -> None:
        """Hover: hold the altitude and, once a hold point is set, the horizontal position on a gentle P
        term (zero velocity alone drifts wherever the autopilot's velocity estimate is off)."""
        hold = self._hold_grid_m
        if self.tel.ned_m is None:
            self._send_setpoint_ned(0.0, 0.0, self._vertical_mps(self.room.down_m))
            return
        if hold is None:
            self._send_setpoint_ned(0.0, 0.0, self._vertical_mps(self.tel.ned_m[2]))
            return
        x, y = self._grid_pos()
        ux, uy = HOLD_KP * (hold[0] - x), HOLD_KP * (hold[1] - y)
        speed = math.hypot(ux, uy)
        if speed > HOLD_MAX_SPEED_MPS:
            ux, uy = ux * HOLD_MAX_SPEED_MPS / speed, uy * HOLD_MAX_SPEED_MPS / speed
        self._send_grid_velocity(ux, uy)

    def _keep(self) -> None:
        """The keeper thread: GCS heartbeat at 1 Hz of vehicle time; hold setpoints to fill gaps."""
        last_hb = 0.0
        while not self._stop.is_set():
            ratio = self._clock_ratio
            gap_s = min(0.2, max(0.002, 1.5 / (self.position_rate_hz * ratio)))
            self._stop.wait(gap_s / 2.0)
            now = time.monotonic()
            try:
                if now - last_hb >= min(1.0, 1.0 / ratio):
                    last_hb = now
                    self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                               mav.MAV_STATE_ACTIVE)
                if self._streaming and now - self._last_setpoint_wall > gap_s:
                    self._send_hold()
            except Exception:  # the keeper must outlive any glitch; the main loop sees a dead link itself
                pass

    # ------------------------------------------------------------------ waiting
    def _wait(self, done: Callable[[], bool], what: str, wall_s: Optional[float] = None,
              vehicle_s: Optional[float] = None, fail: bool = True, progress: Optional[Callable[[], str]] = None,
              check: Optional[Callable[[], None]] = None) -> bool:
        """Pump until ``done()``; give up after ``wall_s`` of wall time or ``vehicle_s`` of vehicle time
        (a vehicle-time wait also ends after the same wall time plus the link timeout: vehicle clocks
        never run slower than the wall). ``check()`` may raise to abort."""
        start_wall = time.monotonic()
        start_vehicle = self.tel.t_boot_s
        limit_wall = wall_s if wall_s is not None else vehicle_s + self.m.link_timeout_s + 2.0
        next_progress = start_wall + PROGRESS_EVERY_S
        seq = self.tel.position_seq
        while not done():
            self._pump(0.05)
            if self._streaming and self.tel.position_seq != seq:
                seq = self.tel.position_seq
                self._send_hold()  # while we wait, the stream rides on the position stream: hold
            if check is not None:
                check()
            now = time.monotonic()
            over_vehicle = (vehicle_s is not None and start_vehicle is not None and self.tel.t_boot_s is not None
                            and self.tel.t_boot_s - start_vehicle > vehicle_s)
            if now - start_wall > limit_wall or over_vehicle:
                if not fail:
                    return False
                limit = f"{vehicle_s:g} s of vehicle time" if vehicle_s is not None else f"{wall_s:g} s"
                said = f" (autopilot: {self.tel.texts[-1]})" if self.tel.texts else ""
                raise BackendError(f"timed out after {limit} waiting for {what}{said}")
            if progress is not None and now >= next_progress:
                next_progress = now + PROGRESS_EVERY_S
                self.on_info(f"still waiting for {what} ({now - start_wall:.0f} s): {progress()}")
        return True

    def _mode_is(self, custom_mode: int) -> bool:
        if self.firmware == PX4:  # PX4 packs main and sub mode in the top two bytes
            return (self.tel.custom_mode & 0xFFFF0000) == (custom_mode & 0xFFFF0000)
        return self.tel.custom_mode == custom_mode

    def _set_mode(self, custom_mode: int) -> None:
        name = mode_name(self.firmware, custom_mode)
        if self._mode_is(custom_mode):
            return
        if self.firmware == PX4:
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            self._command(mav.MAV_CMD_DO_SET_MODE, f"the mode change to {name}",
                          mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        else:
            self._command(mav.MAV_CMD_DO_SET_MODE, f"the mode change to {name}",
                          mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
        self.tel.heartbeat_wall = 0.0
        # confirmed by the HEARTBEAT, not only by the ACK
        self._wait(lambda: self.tel.heartbeat_wall > 0.0 and self._mode_is(custom_mode),
                   f"a HEARTBEAT confirming {name}", wall_s=self.m.command_timeout_s)

    @property
    def _control_mode(self) -> int:
        return px4_custom_mode(PX4_MAIN_OFFBOARD) if self.firmware == PX4 else AC_GUIDED

    # ------------------------------------------------------------------ state
    def _altitude_m(self) -> float:
        """Height above the floor (where the vehicle stood before takeoff; the origin's level until then)."""
        return self.room.height_m(self.tel.ned_m[2])

    def _set_floor(self) -> None:
        """Take the floor as where the vehicle stands now (disarmed, on the ground): a barometric altitude
        drifts, so the local origin's level is not the floor (PX4 SITL sits 0.5 m off it)."""
        down = self.tel.ned_m[2]
        self.room = dataclasses.replace(self.room, floor_down_m=down)
        if abs(down) > ON_GROUND_M:
            self.on_info(f"the floor is where the vehicle stands: {-down:.2f} m above the local origin's level; "
                         f"flying at {self.room.altitude_m:g} m above it (down {self.room.down_m:.2f} m)")

    @property
    def live_position_m(self) -> Optional[tuple[float, float]]:
        """The latest LOCAL_POSITION_NED in grid metres (takeoff, moves, landing alike)."""
        return None if self.tel.ned_m is None else self._grid_pos()

    def _grid_pos(self) -> tuple[float, float]:
        n, e, _ = self.tel.ned_m
        return self.room.ned_to_grid(n, e)

    def _battery_problem(self) -> Optional[str]:
        t, m = self.tel, self.m
        if t.battery_pct is not None and t.battery_pct < m.battery_min_pct:
            return f"battery at {t.battery_pct:.0f}% is below the {m.battery_min_pct:g}% minimum"
        if m.battery_min_v is not None and t.battery_v is not None and t.battery_v < m.battery_min_v:
            return f"battery at {t.battery_v:.2f} V is below the {m.battery_min_v:g} V minimum"
        return None

    def _ekf_problem(self) -> Optional[str]:
        """What the estimator says is wrong with the position it gives (None: fine, or never reported)."""
        return ekf_problem(self.firmware, self.tel.ekf_flags)

    def _check_flight(self) -> None:
        """Raise _Fault on a fence breach, low battery or a failed estimator; MoveFailed if the vehicle
        left our control."""
        self._check_fence_and_battery()
        ekf = self._ekf_problem()
        if ekf:
            raise _Fault("position_lost", f"position estimate lost: {ekf}")
        if self._streaming and self.tel.heartbeat_wall and not (self.tel.armed and self._mode_is(self._control_mode)):
            now = mode_name(self.firmware, self.tel.custom_mode)
            state = "armed" if self.tel.armed else "disarmed"
            self._streaming = False
            self._released = True  # someone else flies it now: uavq sends no more commands
            who = "a pilot or a failsafe took over" if self.tel.armed else \
                "a failsafe, a crash or an autopilot reboot"
            raise MoveFailed(f"the vehicle left {mode_name(self.firmware, self._control_mode)} (now {now}, {state}): "
                             f"{who}; nothing was committed", reason="interrupted", safe=False)

    def _check_fence_and_battery(self) -> None:
        if self.tel.ned_m is not None:
            x, y = self._grid_pos()
            alt = self._altitude_m()
            margin = self.m.fence_margin_m
            if not self.room.inside(x, y, margin) or alt > self.room.altitude_m + margin:
                raise _Fault("fence", f"geofence: the vehicle is at grid ({x:.2f}, {y:.2f}) m, {alt:.2f} m up, "
                                      f"outside the grid's box + {margin:g} m")
        problem = self._battery_problem()
        if problem:
            raise _Fault("low_battery", problem)

    # ------------------------------------------------------------------ the protocol
    def begin(self, cell: Cell, resume_state: dict | None, on_info=None) -> None:
        """Connect, preflight, take off (or take over a vehicle hovering at altitude), fly to ``cell``.
        ``resume_state`` is ignored: a real vehicle is wherever it is."""
        if on_info is not None:
            self.on_info = on_info
        if self._link_lost:
            raise BackendError(f"the MAVLink link {self.url} was lost; reconnect with a new command")
        if self._released:
            raise BackendError("the vehicle was taken over by a pilot or a failsafe; start a new command")
        self._ended = False
        try:
            self._connect()
            if not self._airborne:
                self._preflight_and_takeoff()
            try:
                self._reposition(cell)
            except MoveFailed as exc:
                if exc.reason != "timeout":
                    raise
                self._abort("timeout", f"repositioning to cell {format_cell(cell)} failed: {exc}")
        except KeyboardInterrupt:
            self._abort("interrupted", "interrupted (Ctrl-C) before the first move")
        except _LinkLost as exc:
            self._lost(exc)
        except _Fault as exc:
            self._abort(exc.reason, str(exc))
        except BackendError:
            self._make_safe()
            raise

    def _make_safe(self) -> None:
        """After a refusal during begin: disarm a vehicle left armed on the ground, land a flying one."""
        self._streaming = False
        if self.conn is None or not self.tel.armed or self.tel.ned_m is None:
            return
        try:
            if self._altitude_m() <= ON_GROUND_M:
                self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "disarming", 0.0)
                self._wait(lambda: not self.tel.armed, "the disarm", wall_s=self.m.command_timeout_s, fail=False)
            else:
                self._land_and_wait()
        except (_LinkLost, BackendError, KeyboardInterrupt):
            pass

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        if self.conn is None or not self._airborne:
            raise BackendError("begin() first: the vehicle is not flying under uavq")
        if not self.grid.is_free(target):
            raise BackendError(f"cell {format_cell(target)} is not a free cell of the grid")
        try:
            return self._fly_to(target)
        except KeyboardInterrupt:
            self._abort("interrupted", f"interrupted (Ctrl-C) during the move to {format_cell(target)}")
        except _LinkLost as exc:
            self._lost(exc)
        except _Fault as exc:
            self._abort(exc.reason, f"{exc} during the move to {format_cell(target)}")

    def end(self, land: bool = True) -> None:
        """Hover; land and wait for the disarm unless ``land`` is False (then PX4 is switched to
        AUTO.LOITER, which holds without a setpoint stream; ArduPilot holds in GUIDED)."""
        self._ended = True
        if self.conn is None or self._link_lost or self._released or not self._airborne:
            return
        try:
            self._send_hold()
            if land:
                self._land_and_wait()
            else:
                self._streaming = False
                if self.firmware == PX4:
                    self._set_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER))
                self.on_info("left hovering at the flight altitude (--no-land)")
        except _LinkLost as exc:
            self._link_lost = True
            self._streaming = False
            raise BackendError(f"link lost while ending the flight: {exc}") from None
        except KeyboardInterrupt:
            raise MoveFailed("interrupted (Ctrl-C) while landing: the landing was commanded",
                             reason="interrupted", safe=False) from None

    def close(self) -> None:
        """Stop every stream uavq started and release the link. A vehicle still flying under uavq
        without :meth:`end` (an exception elsewhere) is told to land first."""
        if self.conn is None:
            return
        if self._airborne and not self._ended and not self._link_lost and not self._released:
            try:
                self._send_hold()
                self._land_and_wait()
            except (Exception, KeyboardInterrupt):
                pass
        self._streaming = False
        self._stop.set()
        if self._keeper is not None:
            self._keeper.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass
        self.conn = None

    # ------------------------------------------------------------------ flight phases
    def _legacy_streams(self) -> None:
        """Older ArduPilot refuses or ignores SET_MESSAGE_INTERVAL: ask the classic way
        (REQUEST_DATA_STREAM) once, as soon as it says so, or after 2 s without a position."""
        if self.firmware != ARDUPILOT or self._legacy_sent or self.tel.ned_m is not None:
            return
        refused = self.tel.acks.get(mav.MAV_CMD_SET_MESSAGE_INTERVAL) in (
            mav.MAV_RESULT_UNSUPPORTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED)
        if refused or time.monotonic() - self._streams_asked_at > 2.0:
            self._legacy_sent = True
            for stream in (mav.MAV_DATA_STREAM_POSITION, mav.MAV_DATA_STREAM_EXTENDED_STATUS):
                self._send(self.conn.mav.request_data_stream_send, self.conn.target_system,
                           self.conn.target_component, stream, int(self.position_rate_hz), 1)

    def _wait_position(self) -> None:
        self._waiting_position = True
        try:
            self._wait(lambda: self.tel.ned_m is not None, "a local position estimate (LOCAL_POSITION_NED)",
                       wall_s=self.m.position_timeout_s, check=self._legacy_streams,
                       progress=lambda: "the EKF needs its origin / external navigation")
        finally:
            self._waiting_position = False

    def _wait_ekf(self) -> None:
        """A healthy estimator before flying: wait for its first report (an autopilot that sends none is
        flown on LOCAL_POSITION_NED alone, and said so), then for its position flags."""
        if not self._wait(lambda: self.tel.ekf_flags is not None, "an estimator status report",
                          wall_s=EKF_REPORT_WAIT_S, fail=False):
            self.on_info("no EKF status report from the autopilot: relying on LOCAL_POSITION_NED alone")
            return
        if not self._wait(lambda: self._ekf_problem() is None, "a healthy EKF", wall_s=self.m.position_timeout_s,
                          fail=False, progress=lambda: self._ekf_problem() or ""):
            raise BackendError(f"preflight: {self._ekf_problem()}; check the mocap feed / external navigation")

    def _preflight_and_takeoff(self) -> None:
        self._wait_position()
        self._wait_ekf()
        self._wait(lambda: self.tel.battery_pct is not None or self.tel.battery_v is not None,
                   "a battery report (SYS_STATUS)", wall_s=self.m.command_timeout_s, fail=False)
        problem = self._battery_problem()
        alt = self._altitude_m()
        if problem and self.tel.armed and alt > ON_GROUND_M:
            raise _Fault("low_battery", f"preflight: {problem}")  # already flying: land it
        if problem:
            raise BackendError(f"preflight: {problem}; swap the battery and try again")
        at_altitude = abs(alt - self.room.altitude_m) <= self.m.altitude_tolerance_m
        if self.tel.armed and at_altitude:
            self.on_info(f"taking over a vehicle hovering at {alt:.2f} m")
            self._take_control()
        elif self.tel.armed and alt > ON_GROUND_M:
            raise BackendError(f"preflight: the vehicle is armed {alt:.2f} m up, neither on the ground nor "
                               f"hovering at the flight altitude {self.room.altitude_m:g} m; land it first")
        else:
            self._set_floor()
            self._check_outside_fence_on_ground()
            self._wait_prearm()
            self._take_control()
            self._arm()
            self._takeoff()
        self._airborne = True

    def _check_outside_fence_on_ground(self) -> None:
        x, y = self._grid_pos()
        if not self.room.inside(x, y, self.m.fence_margin_m):
            raise BackendError(f"preflight: the vehicle stands at grid ({x:.2f}, {y:.2f}) m, outside the grid's box "
                               f"+ {self.m.fence_margin_m:g} m: check origin_n_m/origin_e_m/heading_deg")

    def _wait_prearm(self) -> None:
        bit = mav.MAV_SYS_STATUS_PREARM_CHECK
        if not self.tel.sensors_present & bit:
            return  # PX4 does not report it: its arming answer will explain a failure
        ok = self._wait(lambda: bool(self.tel.sensors_health & bit), "the pre-arm checks",
                        wall_s=self.m.prearm_timeout_s, fail=False,
                        progress=lambda: self.tel.texts[-1] if self.tel.texts else "no STATUSTEXT yet")
        if not ok:
            self.on_info("pre-arm checks still failing; trying to arm anyway")

    def _take_control(self) -> None:
        """GUIDED, or OFFBOARD with the hold setpoint stream already running (PX4 demands it). Hovers
        hold the spot where control was taken until the first move."""
        self._hold_grid_m = self._grid_pos()
        if self.firmware == PX4:
            self._streaming = True
            self._send_hold()
            for attempt in range(3):
                # PX4 accepts OFFBOARD (and arming in it) only after about a second of steady setpoints
                self._wait(lambda: False, "the setpoint stream warm-up", vehicle_s=PX4_OFFBOARD_WARMUP_S,
                           fail=False)
                try:
                    self._set_mode(self._control_mode)
                    break
                except CommandRefused as exc:
                    if exc.result != mav.MAV_RESULT_TEMPORARILY_REJECTED or attempt == 2:
                        raise
                    self.on_info("PX4 is not ready for OFFBOARD yet; streaming a little longer")
        self._set_mode(self._control_mode)
        if self.firmware != PX4 and self.tel.armed:
            self._streaming = True

    def _arm(self) -> None:
        self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "arming", 1.0)
        self._wait(lambda: self.tel.armed, "the armed flag in HEARTBEAT", wall_s=self.m.command_timeout_s)
        self.on_info(f"armed ({self.firmware})")

    def _takeoff(self) -> None:
        """ArduPilot: MAV_CMD_NAV_TAKEOFF in GUIDED, no setpoint until the altitude is reached (one would
        abort the takeoff). PX4: an OFFBOARD climb on the altitude P term (AUTO.TAKEOFF needs a home
        position that mocap-only setups often lack)."""
        target = self.room.altitude_m
        if self.firmware == ARDUPILOT:
            self._command(mav.MAV_CMD_NAV_TAKEOFF, "the takeoff", 0, 0, 0, math.nan, math.nan, math.nan, target)
        self.on_info(f"taking off to {target:g} m")
        # reached and no longer climbing: a setpoint during ArduPilot's takeoff would abort it
        reached = lambda: (self._altitude_m() >= target - self.m.altitude_tolerance_m  # noqa: E731
                           and abs(self.tel.vel_ned_mps[2]) < 0.1)
        self._wait(reached, f"the takeoff to {target:g} m", vehicle_s=self.m.takeoff_timeout_s,
                   check=self._check_takeoff,
                   progress=lambda: f"{self._altitude_m():.2f} m")
        self._streaming = True

    def _check_takeoff(self) -> None:
        if not self.tel.armed:
            raise BackendError("the vehicle disarmed during the takeoff"
                               + (f" (autopilot: {self.tel.texts[-1]})" if self.tel.texts else ""))
        self._check_fence_and_battery()

    def _reposition(self, cell: Cell) -> None:
        """Fly to ``cell``'s centre before the first learning step (not a learning step). From inside the
        grid the flight goes cell by cell around obstacle cells, never across them."""
        if not self.grid.is_free(cell):
            raise BackendError(f"cell {format_cell(cell)} is not a free cell of the grid")
        x, y = self._grid_pos()
        tx, ty = cell_center_m(cell, self.room.cell_size_m)
        if math.hypot(tx - x, ty - y) > self.ctl.radius_m:
            self.on_info(f"repositioning to cell {format_cell(cell)} (not a learning step)")
        here = self.room.ned_to_cell(*self.tel.ned_m[:2])
        # from outside the grid (or an obstacle cell), or with no free path, the flight is straight
        for waypoint in (self.grid.path(here, cell) or [here, cell])[1:-1]:
            self._fly_to(waypoint)
        self._fly_to(cell)

    def _fly_to(self, cell: Cell) -> Move:
        """One PID move to ``cell``'s centre, a control tick per LOCAL_POSITION_NED."""
        target_m = cell_center_m(cell, self.room.cell_size_m)
        self._hold_grid_m = target_m  # a gap in the stream (a commit) hovers towards the target, then over it
        mc = MoveController(self.pid, target_m, self.ctl.radius_m, self.ctl.dwell_s, self.ctl.move_timeout_s)
        self._pump(0.0)  # drain: control only on fresh samples
        seq = self.tel.position_seq
        while True:
            while self.tel.position_seq == seq:
                self._pump(0.05)
                if not self.tel.armed:  # disarmed under us (the heartbeat says so before any position does)
                    self._check_flight()
                now = time.monotonic()
                if (now - self.tel.position_wall > self.m.link_timeout_s
                        and now - self.tel.rx_wall < self.m.link_timeout_s / 2.0):
                    # the estimate is gone while the rest of the telemetry still arrives: land. A link that
                    # went silent as a whole is the pump's to call (link_lost): its last position came within
                    # a sample of its last message, so this never fires first
                    raise _Fault("position_lost", f"no LOCAL_POSITION_NED from {self.url} for "
                                                  f"{self.m.link_timeout_s:g} s (position estimate lost)")
            seq = self.tel.position_seq
            self._check_flight()
            x, y = self._grid_pos()
            try:
                cmd = mc.tick(self.tel.t_boot_s, x, y)
            except TimeoutError as exc:
                self._send_hold()
                raise MoveFailed(f"move to cell {format_cell(cell)} timed out: {exc}; the vehicle is hovering",
                                 reason="timeout", trajectory=mc.trajectory) from None
            if cmd is None:
                break
            self._send_grid_velocity(*cmd)
        self._send_hold()  # zero velocity the moment the move completes
        self.last_cell = cell
        vx, vy = self.room.ned_vel_to_grid(*self.tel.vel_ned_mps[:2])
        return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                    end_pos_m=(x, y), end_vel_mps=(vx, vy))

    def _land_and_wait(self) -> None:
        """Stop streaming, land (ArduPilot LAND mode, PX4 MAV_CMD_NAV_LAND) and wait for the disarm."""
        self._streaming = False
        if self.firmware == PX4:
            self._command(mav.MAV_CMD_NAV_LAND, "landing", 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        else:
            self._set_mode(AC_LAND)
        self.on_info("landing")
        self._wait(lambda: not self.tel.armed, "the landing and disarm", vehicle_s=self.m.land_timeout_s,
                   progress=lambda: f"{self._altitude_m():.2f} m up" if self.tel.ned_m else "")
        self._airborne = False
        self.on_info("landed and disarmed")

    def _abort(self, reason: str, message: str) -> NoReturn:
        """Make the vehicle safe (stop, land, disarm), then raise MoveFailed."""
        safe = True
        if self._airborne or self.tel.armed:
            try:
                if self._streaming:
                    self._send_setpoint_ned(0.0, 0.0, 0.0)
                self._land_and_wait()
                message += "; the vehicle landed"
            except KeyboardInterrupt:
                message += "; landing commanded (not waited for)"
                safe = False
            except (_LinkLost, BackendError) as exc:
                message += f"; landing could not be confirmed: {exc}"
                safe = False
        # what to do next (swap the battery, run train-episode NAME) is the CLI's to say: it knows the session
        raise MoveFailed(message, reason=reason, safe=safe) from None

    def _lost(self, exc: Exception) -> NoReturn:
        self._link_lost = True
        self._streaming = False
        # no more GCS heartbeats: should the link come back, the autopilot's failsafe must stay in charge
        self._stop.set()
        raise MoveFailed(f"link lost: {exc}; the move was abandoned and not committed, the autopilot's GCS "
                         f"failsafe has the vehicle", reason="link_lost", safe=False) from None

    # ------------------------------------------------------------------ preflight report
    def preflight(self, on_info=None, wait_s: float = 3.0, until_ready: bool = False) -> dict:
        """Connect and report link, firmware, mode, armed state, position estimate, EKF and battery,
        without flying. Waits up to ``wait_s`` (wall) for the telemetry; with ``until_ready``, until
        nothing stands in the way of a flight (then ``wait_s`` is the deadline), saying what is pending
        whenever that changes and every few seconds."""
        if on_info is not None:
            self.on_info = on_info
        try:
            self._connect()
            # GPS_RAW_INT only to say what the GPS is doing while waiting (a mocap lab has none: not asked for again)
            self._command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GPS_RAW_INT, 1e6)
            have_all = lambda: (self.tel.ned_m is not None and self.tel.ekf_flags is not None  # noqa: E731
                                and (self.tel.battery_pct is not None or self.tel.battery_v is not None))
            if until_ready:
                said = {"text": None, "at": 0.0}

                def pending() -> bool:
                    problems = self._readiness()["problems"]
                    text = "; ".join(problems)
                    now = time.monotonic()
                    if problems and (text != said["text"] or now - said["at"] >= PROGRESS_EVERY_S):
                        said.update(text=text, at=now)
                        extra = f" (GPS: {self.tel.gps})" if self.tel.gps else ""
                        self.on_info(f"waiting: {text}{extra}")
                    return not problems

                self._wait(pending, "the vehicle to be ready", wall_s=wait_s, fail=False, check=self._legacy_streams)
            else:
                self._wait(have_all, "telemetry", wall_s=wait_s, fail=False, check=self._legacy_streams)
        except _LinkLost as exc:
            raise BackendError(f"link lost during preflight: {exc}") from None
        return self._readiness()

    def _readiness(self) -> dict:
        """The preflight report of what the vehicle says now; ``problems`` lists what would stop a flight."""
        t = self.tel
        problems = []
        report = {"link": self.url, "system_id": self.conn.target_system, "firmware": self.firmware,
                  "version": t.version, "mode": mode_name(self.firmware, t.custom_mode), "armed": t.armed,
                  "battery_pct": t.battery_pct, "battery_v": t.battery_v, "position_ned_m": None,
                  "position_grid_m": None, "nearest_cell": None, "room": self.room.describe(),
                  "landed_state": {None: None, 0: "undefined", 1: "on ground", 2: "in air", 3: "taking off",
                                   4: "landing"}.get(t.landed_state, str(t.landed_state)),
                  "gps": t.gps, "statustext": list(t.texts)}
        if t.ned_m is None:
            problems.append("no local position estimate (LOCAL_POSITION_NED)")
        else:
            x, y = self._grid_pos()
            report["position_ned_m"] = [round(v, 3) for v in t.ned_m]
            report["position_grid_m"] = [round(x, 3), round(y, 3)]
            report["nearest_cell"] = list(self.room.ned_to_cell(t.ned_m[0], t.ned_m[1]))
            if not t.armed:  # the floor is where it stands (a barometer's estimate is not 0 on the ground)
                report["room"] = dataclasses.replace(self.room, floor_down_m=t.ned_m[2]).describe()
            else:
                alt = self._altitude_m()
                if abs(alt - self.room.altitude_m) > self.m.altitude_tolerance_m and alt > ON_GROUND_M:
                    problems.append(f"armed {alt:.2f} m up: neither on the ground nor at the flight altitude")
            if not self.room.inside(x, y, self.m.fence_margin_m):
                problems.append("the vehicle is outside the grid's box + fence margin")
        battery = self._battery_problem()
        if battery:
            problems.append(battery)
        if t.battery_pct is None and t.battery_v is None:
            problems.append("no battery report (SYS_STATUS)")
        ekf = self._ekf_problem()
        report["ekf_flags"] = t.ekf_flags
        report["ekf"] = "not reported" if t.ekf_flags is None else (ekf or "healthy")
        if ekf:
            problems.append(ekf)
        if t.sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK and not t.sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK:
            # only a "PreArm: ..." line says why; the latest other STATUSTEXT would be a non sequitur
            prearm = [text for text in t.texts if text.lower().startswith("prearm")]
            problems.append("pre-arm checks failing" + (f" ({prearm[-1]})" if prearm else ""))
        report["problems"] = problems
        report["ready"] = not problems
        return report
