"""mavsim's MAVLink side: the link (TCP, UDP, a pseudo-terminal), the message loop that answers as an
autopilot would, and the command line."""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time

from ..protocol import mav, mavutil, open_connection, speak_mavlink2
from .gps import SATELLITES
from .rules import BOOT_S, CELLS, MAX_LAG_S, PHYSICS_DT_S
from .options import Options
from .vehicle import Vehicle

# the longest the loop sleeps, vehicle time, when no stream falls due sooner
MAX_SLEEP_S = 0.05

def open_pty_link(source_system: int = 1, source_component: int = 1):
    """The vehicle's end of a pseudo-terminal, as a pymavlink connection speaking MAVLink 2: the GCS
    opens the other end as a serial device (``/dev/pts/N:57600``) through pyserial, exactly as it would a
    telemetry radio on ``/dev/ttyUSB0``. Like a radio, bytes written while nobody listens (or faster than
    the line drains) are dropped. (The class is made here: ``mavutil`` is not imported with this module.)"""
    import termios
    import tty

    class PtyLink(mavutil().mavfile):
        def __init__(self):
            master, self.slave_fd = os.openpty()
            tty.setraw(self.slave_fd, termios.TCSANOW)  # no echo, no line editing, no CR/NL translation
            os.set_blocking(master, False)
            self.device = os.ttyname(self.slave_fd)  # held open too, so the master never reads EIO
            super().__init__(master, self.device, source_system=source_system, source_component=source_component)

        def recv(self, n=None):
            try:
                return os.read(self.fd, n or 4096)
            except (BlockingIOError, OSError):
                return b""

        def write(self, buf):
            try:
                os.write(self.fd, buf)
            except (BlockingIOError, OSError):
                pass  # the line is full: a radio drops it too

        def close(self):
            for fd in (self.fd, self.slave_fd):
                try:
                    os.close(fd)
                except OSError:
                    pass

    return speak_mavlink2(PtyLink())


def parse_address(text: str, option: str = "--listen") -> tuple[str, str, int]:
    """``udp:HOST:PORT`` or ``tcp:HOST:PORT`` on loopback → (kind, host, port)."""
    try:
        kind, host, port = text.split(":")
        port_n = int(port)
    except ValueError:
        raise SystemExit(f"mavsim: {option} {text!r}: expected udp:127.0.0.1:PORT or tcp:127.0.0.1:PORT") from None
    if kind not in ("udp", "tcp"):
        raise SystemExit(f"mavsim: {option} {text!r}: the transport must be udp or tcp")
    if host not in ("127.0.0.1", "localhost"):
        raise SystemExit("mavsim: talks on 127.0.0.1 only")
    return kind, "127.0.0.1", port_n


class Server:
    """The vehicle's MAVLink side: one connection, streams, command handling."""

    STREAMABLE = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_SYS_STATUS,
                  mav.MAVLINK_MSG_ID_BATTERY_STATUS, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                  mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
                  mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS, mav.MAVLINK_MSG_ID_SYSTEM_TIME,
                  mav.MAVLINK_MSG_ID_GPS_RAW_INT}

    def __init__(self, options: Options):
        self.options = options
        if options.send_to:  # like a telemetry radio or router pushing to a GCS's udpin port
            kind, host, port = parse_address(options.send_to, "--send-to")
            if kind != "udp":
                raise SystemExit("mavsim: --send-to takes udp:127.0.0.1:PORT")
            self.conn = open_connection(f"udpout:{host}:{port}", source_system=options.sysid, source_component=1)
            self.address = f"udp:{host}:{port}"
        elif options.listen == "serial":  # a pseudo-terminal, opened by the GCS as a serial device
            self.conn = open_pty_link(source_system=options.sysid)
            self.address = f"serial:{self.conn.device}"
        else:
            kind, host, port = parse_address(options.listen)
            url = f"{'udpin' if kind == 'udp' else 'tcpin'}:{host}:{port}"
            self.conn = open_connection(url, source_system=options.sysid, source_component=1)
            sock = self.conn.port if kind == "udp" else self.conn.listen
            self.address = f"{kind}:{host}:{sock.getsockname()[1]}"
        self.vehicle = Vehicle(options)
        self.intervals_s: dict[int, float] = {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self.next_s: dict[int, float] = {mav.MAVLINK_MSG_ID_HEARTBEAT: 0.0}
        self.capped_sent_s = float("-inf")  # when the last LOCAL_POSITION_NED went out under --position-max-hz
        self.events_file = open(options.events, "a", encoding="utf-8") if options.events else None
        self.stop = False
        self.rebooted = False
        self.ignored_once: set[int] = set()
        #: (message type, target system) of the messages addressed to another system, and how many: each is
        #: logged once as a "not_for_me" event (a router forwards every vehicle's traffic to every vehicle)
        self.not_for_me: dict[tuple[str, int], int] = {}
        self.deaf_until = 0.0  # wall time: a rebooting autopilot hears nothing until it has booted

    # ---- output
    def send(self, fn, *a, **kw) -> None:
        if self.vehicle.link_up:
            try:
                fn(*a, **kw)
            except OSError:
                pass

    def flush_events(self) -> None:
        if self.events_file:
            for e in self.vehicle.events:
                self.events_file.write(json.dumps(e, sort_keys=True) + "\n")
            self.events_file.flush()
        self.vehicle.events.clear()

    def send_texts(self) -> None:
        for sev, text in self.vehicle.texts:
            self.send(self.conn.mav.statustext_send, sev, text.encode()[:50])
        self.vehicle.texts.clear()

    def say_news(self) -> None:
        """Send what the vehicle has to say (its STATUSTEXTs, a new origin and home) and log its events."""
        v = self.vehicle
        self.send_texts()
        while v.gps.changed:  # ArduPilot says a new origin and home by itself
            self.send_gps_origin(v.gps.changed.pop(0))
        if v.events:
            self.flush_events()

    def send_stream(self, msg_id: int) -> None:
        v, m = self.vehicle, self.conn.mav
        t_ms = int(v.t_s * 1000) & 0xFFFFFFFF
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
            status = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
            self.send(m.heartbeat_send, mav.MAV_TYPE_QUADROTOR, v.fw.autopilot, base, v.mode, status)
        elif msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if v.position_valid:
                bn, be = self.options.velocity_bias
                on, oe, od = v.gps.offset_ned(v.t_s)  # an origin given before the GPS fixed puts it far off
                self.send(m.local_position_ned_send, t_ms, v.sim.x + on, v.sim.y + oe,
                           v.d_m + self.options.ground_down_m + od, v.sim.vx + bn, v.sim.vy + be, v.vd_mps)
        elif msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            prearm = mav.MAV_SYS_STATUS_PREARM_CHECK
            present = prearm if v.rules.reports_prearm else 0
            health = prearm if (v.rules.reports_prearm and v.position_valid and not self.options.refuse_arm) else 0
            self.send(m.sys_status_send, present, present, health, 200, int(v.battery_v() * 1000), 1000,
                       int(round(v.battery_pct)), 0, 0, 0, 0, 0, 0)
        elif msg_id == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            cell_mv = int(v.battery_v() / CELLS * 1000)
            self.send(m.battery_status_send, 0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500,
                       [cell_mv] * CELLS + [65535] * 6, 100, -1, -1, int(round(v.battery_pct)))
        elif msg_id in (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS):
            if v.ekf_const_pos:  # no position aiding: ArduPilot's EKF3 says so with CONST_POS_MODE (0x00a7)
                flags = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS | mav.EKF_CONST_POS_MODE
            elif v.position_valid:
                healthy = (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT | mav.EKF_POS_HORIZ_REL
                           | mav.EKF_POS_VERT_ABS | mav.EKF_PRED_POS_HORIZ_REL)
                flags = v.rules.estimator_flags(v, healthy)
            else:  # no origin / external navigation yet
                flags = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS
            v.rules.send_estimator(self, flags)
        elif msg_id == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            fix = v.gps.fix_type(v.t_s)
            lat, lon, alt = v.gps.true_home if fix else (0.0, 0.0, 0.0)
            self.send(m.gps_raw_int_send, int(v.t_s * 1e6), fix, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                       100 if fix else 65535, 100 if fix else 65535, 0, 65535, SATELLITES if fix else 0)
        elif msg_id == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            self.send(m.system_time_send, 0, t_ms)
        elif msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = (mav.MAV_LANDED_STATE_TAKEOFF if v.armed and v.takeoff_d_m is not None
                      else mav.MAV_LANDED_STATE_ON_GROUND if v.landed
                      else mav.MAV_LANDED_STATE_LANDING if v.landing() or v.failsafe_landing
                      else mav.MAV_LANDED_STATE_IN_AIR)
            self.send(m.extended_sys_state_send, mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def send_gps_origin(self, what: str) -> None:
        """GPS_GLOBAL_ORIGIN or HOME_POSITION, when the vehicle has it (``what``: "origin" | "home")."""
        g, m = self.vehicle.gps, self.conn.mav
        if what == "origin" and g.origin is not None:
            lat, lon, alt = g.origin
            self.send(m.gps_global_origin_send, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0)
        elif what == "home" and g.home is not None:
            lat, lon, alt = g.home
            self.send(m.home_position_send, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0, 0, 0,
                      [1.0, 0.0, 0.0, 0.0], 0, 0, 0)

    def send_param(self, name: str) -> None:
        """PARAM_VALUE of ``name`` (PX4: an integer's bytes in the float, as PX4 sends them)."""
        import struct

        g = self.vehicle.gps
        value, kind = g.params[name]
        raw = value
        if self.vehicle.fw.params_bytewise and kind != mav.MAV_PARAM_TYPE_REAL32:
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        names = sorted(g.params)
        self.send(self.conn.mav.param_value_send, name.encode(), raw, kind, len(names), names.index(name))

    def param_message(self, msg) -> None:
        """PARAM_REQUEST_READ / PARAM_SET of a parameter mavsim knows (others go unanswered, as an unknown
        name does on ArduPilot)."""
        import struct

        g = self.vehicle.gps
        name = msg.param_id.rstrip("\x00").upper()
        if name not in g.params:
            return
        if msg.get_type() == "PARAM_SET":
            kind = g.params[name][1]
            value = float(msg.param_value)
            if self.vehicle.fw.params_bytewise and kind != mav.MAV_PARAM_TYPE_REAL32:
                value = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
            g.params[name] = (value, kind)
            self.vehicle.event("param_set", name=name, value=value)
        self.send_param(name)

    def send_version(self) -> None:
        major, minor, patch = self.vehicle.rules.version
        sw = (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        self.send(self.conn.mav.autopilot_version_send, caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    # ---- input
    def handle(self, msg) -> None:
        v = self.vehicle
        if not v.link_up:
            return  # the radio is gone: nothing arrives either
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.options.sysid):  # another vehicle's, as MAVLink routing says: not executed
            if (kind, target) not in self.not_for_me:
                v.event("not_for_me", kind=kind, target=target)
            self.not_for_me[(kind, target)] = self.not_for_me.get((kind, target), 0) + 1
            return
        if kind == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS:
                v.gcs_hb_at_s = v.t_s
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            v.setpoint(msg.coordinate_frame, msg.type_mask, msg.vx, msg.vy, msg.vz,
                       pva=((msg.x, msg.y, msg.z), (msg.afx, msg.afy, msg.afz)))
        elif kind == "COMMAND_LONG":
            self.command(msg)
        elif kind == "REQUEST_DATA_STREAM":
            self.data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET"):
            self.param_message(msg)
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            if v.gps.set_origin(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0):
                v.event("origin", source="gcs", lat=msg.latitude / 1e7, lon=msg.longitude / 1e7)
                self.vehicle.text(mav.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        elif kind == "COMMAND_INT" and msg.command == mav.MAV_CMD_DO_SET_HOME:
            v.gps.set_home(msg.x / 1e7, msg.y / 1e7, float(msg.z))
            v.event("home", lat=msg.x / 1e7, lon=msg.y / 1e7)
            self.send(self.conn.mav.command_ack_send, msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0,
                      msg.get_srcSystem(), msg.get_srcComponent())

    # the classic stream groups (ArduPilot's STREAM_POSITION, STREAM_EXTENDED_STATUS and STREAM_EXTRA3, as far
    # as mavsim sends their messages), for GCSs that ask with REQUEST_DATA_STREAM instead of
    # SET_MESSAGE_INTERVAL. As on ArduPilot, a request sets the rate of every message of its group (ALL: of
    # every group) over any earlier SET_MESSAGE_INTERVAL, and a later SET_MESSAGE_INTERVAL over it: the last
    # request wins, whoever sent it (MAVProxy's --streamrate re-sends ALL at 4 Hz every 15 s)
    DATA_STREAMS = {mav.MAV_DATA_STREAM_POSITION: (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,),
                    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (mav.MAVLINK_MSG_ID_SYS_STATUS,),
                    mav.MAV_DATA_STREAM_EXTRA3: (mav.MAVLINK_MSG_ID_SYSTEM_TIME, mav.MAVLINK_MSG_ID_BATTERY_STATUS,
                                                 mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT)}

    def data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        groups = self.DATA_STREAMS.values() if stream_id == mav.MAV_DATA_STREAM_ALL else (
            [self.DATA_STREAMS[stream_id]] if stream_id in self.DATA_STREAMS else [])
        self.vehicle.event("data_stream", stream=stream_id, rate_hz=rate_hz, start=bool(start))
        for ids in groups:
            for msg_id in ids:
                if start and rate_hz > 0:
                    self.intervals_s[msg_id] = 1.0 / rate_hz
                    self.next_s[msg_id] = self.vehicle.t_s
                else:
                    self.intervals_s.pop(msg_id, None)

    def command(self, msg) -> None:
        v, c = self.vehicle, msg.command
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        if c == mav.MAV_CMD_DO_SET_MODE:
            result = v.do_set_mode(p[0], p[1], p[2])
        elif c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = v.arm(p[0], p[1])
        elif c == mav.MAV_CMD_NAV_TAKEOFF:
            result = v.takeoff(p[6])
        elif c == mav.MAV_CMD_NAV_LAND:
            if v.armed:
                v.start_land("command")
            result = mav.MAV_RESULT_ACCEPTED
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            v.event("message_interval", msg_id=msg_id)
            if self.options.ignore_first_intervals and msg_id not in self.ignored_once:
                self.ignored_once.add(msg_id)  # acknowledged, then forgotten: as if the request was lost
                self.send(self.conn.mav.command_ack_send, c, mav.MAV_RESULT_ACCEPTED, 0, 0, msg.get_srcSystem(),
                           msg.get_srcComponent())
                return
            if self.options.legacy_streams:
                v.event("message_interval_refused", msg_id=msg_id)
            ekf_ids = (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS)
            if (msg_id not in self.STREAMABLE or self.options.legacy_streams
                    or (msg_id in ekf_ids and self.options.no_ekf_report)):
                result = mav.MAV_RESULT_UNSUPPORTED
            else:
                if interval_us < 0:
                    self.intervals_s.pop(msg_id, None)
                elif interval_us == 0:
                    if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
                        self.intervals_s[msg_id] = 1.0
                    else:
                        self.intervals_s.pop(msg_id, None)
                else:
                    self.intervals_s[msg_id] = max(interval_us / 1e6, 0.002)
                    self.next_s[msg_id] = v.t_s
                result = mav.MAV_RESULT_ACCEPTED
        elif c == mav.MAV_CMD_GET_MESSAGE_INTERVAL and not self.options.legacy_streams:
            # as ArduPilot and PX4 answer it: MESSAGE_INTERVAL with the interval in force (whoever set it; -1:
            # not streamed), then the ACK
            msg_id = int(p[0])
            interval_s = self.intervals_s.get(msg_id)
            self.send(self.conn.mav.message_interval_send, msg_id,
                      -1 if interval_s is None else int(round(interval_s * 1e6)))
            result = mav.MAV_RESULT_ACCEPTED
        elif c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or int(p[0]) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                result = mav.MAV_RESULT_ACCEPTED
                self.send(self.conn.mav.command_ack_send, c, result, 0, 0, msg.get_srcSystem(),
                           msg.get_srcComponent())
                self.send_version()
                return
            wanted = {mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: "origin", mav.MAVLINK_MSG_ID_HOME_POSITION: "home"}
            if int(p[0]) in wanted:
                what = wanted[int(p[0])]
                known = (v.gps.origin if what == "origin" else v.gps.home) is not None
                result = mav.MAV_RESULT_ACCEPTED if known else mav.MAV_RESULT_FAILED
                self.send(self.conn.mav.command_ack_send, c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
                self.send_gps_origin(what)
                return
            result = mav.MAV_RESULT_UNSUPPORTED
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        self.send(self.conn.mav.command_ack_send, c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.send_texts()

    def reboot(self) -> None:
        """Power-cycle the autopilot where it stands: disarmed, default mode, a clock from 0, and every
        stream interval forgotten (HEARTBEAT only), as after a real reboot."""
        old = self.vehicle
        old.event("reboot", state=old.state())
        self.flush_events()
        self.vehicle = Vehicle(self.options)
        self.vehicle.sim.x, self.vehicle.sim.y = old.sim.x, old.sim.y
        self.vehicle.battery_pct = old.battery_pct
        self.rebooted = True
        self.intervals_s = {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self.next_s = {mav.MAVLINK_MSG_ID_HEARTBEAT: 0.0}
        self.capped_sent_s = float("-inf")  # a clock from 0 again

    # ---- the loop
    def read_inputs(self) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except OSError:
                return
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA" and time.monotonic() >= self.deaf_until:
                self.handle(msg)

    def _capped(self, msg_id: int) -> bool:
        """Whether stream ``msg_id`` is LOCAL_POSITION_NED under ``--position-max-hz``'s budget."""
        return msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED and bool(self.options.position_max_hz)

    def _stream_due(self, msg_id: int, interval_s: float) -> tuple[float, float]:
        """The vehicle time stream ``msg_id`` is next due, and its interval: LOCAL_POSITION_NED under
        ``--position-max-hz`` no sooner than the link's budget allows."""
        due_s = self.next_s.get(msg_id, 0.0)
        if self._capped(msg_id):
            interval_s = max(interval_s, 1.0 / self.options.position_max_hz)
            # a request asked again starts its stream at once (next_s), but the budget still holds: re-asks
            # 0.25 s apart on a 5 Hz link once made 0.05 s intervals, read as over 10 Hz
            due_s = max(due_s, self.capped_sent_s + interval_s)
        return due_s, interval_s

    def _next_wake_s(self) -> float:
        """The vehicle time the loop next has work at: the physics step on which a stream falls due or the
        reboot comes, and at least every MAX_SLEEP_S. The physics between is stepped on waking, step by step as
        ever, each step's streams and news (:meth:`say_news`) sent in the order they were made, only later on the
        wall clock (by at most MAX_SLEEP_S of vehicle time); a message arriving wakes the loop at once. (Waking
        for every 10 ms step cost mavsim twice the CPU while idle.)"""
        v = self.vehicle
        wake_s = v.t_s + MAX_SLEEP_S
        for msg_id, interval in self.intervals_s.items():
            wake_s = min(wake_s, self._stream_due(msg_id, interval)[0])
        if self.options.reboot_at_s is not None and not self.rebooted:
            wake_s = min(wake_s, self.options.reboot_at_s)
        steps = max(1, math.ceil((wake_s - v.t_s) / PHYSICS_DT_S - 1e-9))
        return v.t_s + steps * PHYSICS_DT_S

    def run(self) -> None:
        speedup = self.options.speedup
        wall0 = time.monotonic()
        v = self.vehicle
        woke_for_s = 0.0  # the vehicle time the loop last slept until
        while not self.stop:
            self.read_inputs()  # first: what arrived while we were busy happened before the physics below
            now_v = (time.monotonic() - wall0) * speedup
            behind_from_s = max(v.t_s, woke_for_s)  # (the sleep it chose is no lag)
            if now_v - behind_from_s > MAX_LAG_S:
                # starved of CPU: let the vehicle clock slip (as SITL does) rather than jump ahead
                wall0 += (now_v - behind_from_s - PHYSICS_DT_S) / speedup
                now_v = behind_from_s + PHYSICS_DT_S
            if self.options.reboot_at_s is not None and not self.rebooted and v.t_s >= self.options.reboot_at_s:
                self.reboot()
                v = self.vehicle
                wall0 = time.monotonic() + BOOT_S / speedup  # silent while it boots, then a clock from 0
                self.deaf_until = wall0  # and deaf: what was sent to the old boot (a stream request) is lost
                woke_for_s = 0.0
                continue
            while v.t_s + PHYSICS_DT_S <= now_v:
                v.step(PHYSICS_DT_S)
                for msg_id, interval in self.intervals_s.items():
                    due_s, interval = self._stream_due(msg_id, interval)
                    if v.t_s >= due_s:
                        if self._capped(msg_id):
                            self.capped_sent_s = v.t_s
                        self.send_stream(msg_id)
                        nxt = self.next_s.get(msg_id, 0.0) + interval
                        self.next_s[msg_id] = nxt if nxt > v.t_s else v.t_s + interval
                self.say_news()  # after the step's streams, before the next step's: the order a step-a-wake loop sent
            self.say_news()
            self.read_inputs()
            woke_for_s = self._next_wake_s()
            wait_v = woke_for_s - (time.monotonic() - wall0) * speedup
            try:
                self.conn.select(min(max(wait_v / speedup, 0.0), 0.01))
            except (OSError, ValueError):
                time.sleep(0.001)
        v.event("exit", state=v.state(), not_for_me={f"{k} {t}": n for (k, t), n in sorted(self.not_for_me.items())})
        self.flush_events()
        try:
            self.conn.close()
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    options = Options.parse(argv)
    if options.speedup <= 0:
        raise SystemExit("mavsim: --speedup must be positive")
    server = Server(options)

    def _stop(signum, frame):
        server.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    sys.stdout.write(f"mavsim {'sending to' if options.send_to else 'listening on'} {server.address}\n")
    sys.stdout.flush()
    server.run()
    return 0
