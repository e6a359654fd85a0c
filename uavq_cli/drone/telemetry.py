"""What the vehicle last said: the :class:`Telemetry` record and the decoding of each message into it.

:class:`TelemetryDecoder` folds every message from the autopilot into one :class:`Telemetry`, measures
how fast the vehicle's clock runs against the wall clock, learns the velocity estimate's offset
(:mod:`.velocity_bias`) and notices a reboot (the vehicle's clock going back). It sends nothing and
shows nothing: a STATUSTEXT comes back from :meth:`~TelemetryDecoder.decode` for the link to show.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from .protocol import mav
from .px4_events import ArmingReport
from .velocity_bias import VelocityBias

GPS_FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D fix", 3: "3D fix", 4: "DGPS fix", 5: "RTK float", 6: "RTK fixed",
                 7: "static", 8: "PPP"}
UNKNOWN_U16 = 65535  # SYS_STATUS.voltage_battery, BATTERY_STATUS.voltages: not measured
STREAM_COMMANDS = {mav.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL"}  # commands that set a stream's rate
# LOCAL_POSITION_NED's rate is measured over its last few intervals (vehicle time): few enough that a drop to
# 4 Hz shows on its first slow sample, enough that one lost packet at 20 Hz does not
POSITION_RATE_INTERVALS = 3


class VehicleClock:
    """The vehicle's clock (``time_boot_ms``) read at any wall time, from the messages that carry it:
    the rate it runs at against the wall (a SITL runs faster) from the samples of the last seconds, its
    offset from the least-delayed of them (a message arrives late, never early). What a mocap pose's
    timestamp is put on, so the autopilot matches it with its own state of that moment."""

    WINDOW_S = 5.0

    def __init__(self) -> None:
        self._samples: list[tuple[float, float]] = []  # (wall, vehicle) s

    def reset(self) -> None:
        self._samples = []

    def add(self, wall: float, vehicle_s: float) -> None:
        self._samples.append((wall, vehicle_s))
        while self._samples and wall - self._samples[0][0] > self.WINDOW_S:
            self._samples.pop(0)

    @property
    def known(self) -> bool:
        """Whether the samples span enough wall time for a rate."""
        s = self._samples
        return len(s) >= 2 and s[-1][0] - s[0][0] >= 0.3

    @property
    def rate(self) -> float:
        """Vehicle seconds per wall second (1 until :attr:`known`)."""
        s = self._samples
        if not self.known:
            return 1.0
        return max(1.0, (s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0]))

    def at(self, wall: float) -> Optional[float]:
        """The vehicle's time at wall time ``wall``, s (None before it has said any)."""
        if not self._samples:
            return None
        rate = self.rate
        offset = max(v - rate * w for w, v in self._samples)
        return offset + rate * wall


@dataclass
class Telemetry:
    """The vehicle's state as it last reported it. Times: ``*_wall`` are time.monotonic(), ``t_boot_s``
    is vehicle time (its ``time_boot_ms``); positions and velocities local NED, m and m/s."""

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
    clock_ratio: float = 1.0  # vehicle seconds per wall second, measured from LOCAL_POSITION_NED (never < 1)
    battery_pct: Optional[float] = None
    battery_v: Optional[float] = None
    sensors_present: int = 0
    sensors_health: int = 0
    landed_state: Optional[int] = None
    boot_s: Optional[float] = None  # the latest time_boot_ms seen (SYSTEM_TIME, LOCAL_POSITION_NED), s
    rx_by_id: dict[int, float] = field(default_factory=dict)  # message id → wall time last received
    ekf_flags: Optional[int] = None  # EKF_STATUS_REPORT / ESTIMATOR_STATUS flags; None: never reported
    # the larger of EKF_STATUS_REPORT's velocity and horizontal position variances: ArduPilot's normalised
    # innovation test ratios (1 is the gate; its EKF failsafe acts at FS_EKF_THRESH 0.8). None: not reported
    ekf_variance: Optional[float] = None
    version: Optional[str] = None
    gps: Optional[str] = None  # GPS_RAW_INT in words, when the autopilot sends it
    texts: list[str] = field(default_factory=list)
    prearm_text: Optional[str] = None  # the latest "PreArm: ..." / "Arm: ..." STATUSTEXT (ArduPilot's reasons)
    #                                    or arming/health check EVENT (PX4's)
    acks: dict[int, int] = field(default_factory=dict)  # command → MAV_RESULT of its latest COMMAND_ACK
    clock: VehicleClock = field(default_factory=VehicleClock)
    gps_fix: Optional[int] = None        # GPS_RAW_INT.fix_type (0: no GPS at all)
    origin: Optional[tuple[float, float, float]] = None  # GPS_GLOBAL_ORIGIN: lat, lon (deg), alt (m)
    home: Optional[tuple[float, float, float]] = None    # HOME_POSITION: lat, lon (deg), alt (m)
    params: dict[str, tuple[float, int]] = field(default_factory=dict)  # PARAM_VALUE: name → (raw value, type)
    # the time_boot_ms of the latest LOCAL_POSITION_NED samples, s (for position_rate_hz)
    position_times_s: deque = field(default_factory=lambda: deque(maxlen=POSITION_RATE_INTERVALS + 1))
    # other ground stations seen on this link: (system, component) → how they showed ("heartbeat",
    # "REQUEST_DATA_STREAM", "SET_MESSAGE_INTERVAL", ...), in the order first seen
    others: dict[tuple[int, int], list[str]] = field(default_factory=dict)
    # MESSAGE_INTERVAL (the answer to MAV_CMD_GET_MESSAGE_INTERVAL): message id → (interval µs, wall time)
    intervals_us: dict[int, tuple[int, float]] = field(default_factory=dict)

    @property
    def has_battery_report(self) -> bool:
        return self.battery_pct is not None or self.battery_v is not None

    @property
    def position_rate_hz(self) -> Optional[float]:
        """LOCAL_POSITION_NED's rate over its last few intervals, in vehicle time (the autopilot's intervals
        are vehicle time), Hz; None until that many samples have come."""
        times = self.position_times_s
        if len(times) < times.maxlen:
            return None
        span_s = times[-1] - times[0]
        return float("inf") if span_s <= 0.0 else (len(times) - 1) / span_s

    def saw_other(self, who: tuple[int, int], how: str) -> None:
        """Note another ground station (its system and component) and how it showed."""
        seen = self.others.setdefault(who, [])
        if how not in seen:
            seen.append(how)


STATUSTEXT_CHARS = 50  # a STATUSTEXT's text field; a longer text comes in chunks


def _joined(chunks: dict[int, str]) -> str:
    """A chunked STATUSTEXT's text: its chunks in ``chunk_seq`` order."""
    return "".join(chunks[k] for k in sorted(chunks)).strip()


class TelemetryDecoder:
    """Decodes the messages of one autopilot into ``tel``.

    ``autopilot_component`` is the component whose HEARTBEAT is the vehicle's (set by the link when it
    finds the autopilot); COMMAND_ACKs addressed to another GCS than (``gcs_system_id``, ``gcs_component_id``) are not ours
    (0 in either field: an autopilot that does not say, taken as ours).
    ``reboot`` is set to (clock before, clock after), in vehicle seconds, when the vehicle's clock goes
    back; the link takes it from there."""

    def __init__(self, tel: Telemetry, gcs_system_id: int, gcs_component_id: int = mav.MAV_COMP_ID_MISSIONPLANNER):
        self.tel = tel
        self.gcs_system_id, self.gcs_component_id = gcs_system_id, gcs_component_id
        self.autopilot_component: Optional[int] = None
        self.reboot: Optional[tuple[float, float]] = None
        self._vel_bias = VelocityBias()
        self._clock_anchor: Optional[tuple[float, float]] = None  # (wall, vehicle) s of the last ratio sample
        self._px4_checks = ArmingReport()
        self._chunked: Optional[tuple[int, dict[int, str]]] = None  # (id, {chunk_seq: text}) of a long STATUSTEXT

    def _statustext(self, msg) -> Optional[str]:
        """The whole text of a STATUSTEXT, or None while a long one is still coming: a text longer than its 50
        characters comes as chunks of one ``id`` (non-zero), ``chunk_seq`` 0, 1, ..., the last one with a null
        (shorter than 50) — PX4 sends its long reasons so. A chunked text whose last chunk never comes is kept
        (``texts``) as far as it came, with "…", when the next text begins."""
        piece = msg.text
        last = "\x00" in piece or len(piece) < STATUSTEXT_CHARS
        piece = piece.split("\x00", 1)[0]
        text_id = getattr(msg, "id", 0)
        if self._chunked is not None and self._chunked[0] != text_id:
            unfinished = _joined(self._chunked[1])
            if unfinished:
                self.tel.texts = (self.tel.texts + [unfinished + " …"])[-10:]
            self._chunked = None
        if not text_id:
            return piece.strip() or None
        if self._chunked is None:
            self._chunked = (text_id, {})
        self._chunked[1][getattr(msg, "chunk_seq", 0)] = piece
        if not last:
            return None
        whole, self._chunked = _joined(self._chunked[1]), None
        return whole or None

    def decode(self, msg, now: float) -> Optional[str]:
        """Fold one message (received at wall time ``now``) into the telemetry; return the text of a
        STATUSTEXT, for the user to see."""
        t = self.tel
        t.rx_wall = now
        t.rx_by_id[msg.get_msgId()] = now
        kind = msg.get_type()
        if kind in ("SYSTEM_TIME", "LOCAL_POSITION_NED"):
            self._clock(msg.get_msgId(), msg.time_boot_ms / 1000.0, now)
            t.clock.add(now, msg.time_boot_ms / 1000.0)
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() == self.autopilot_component:
                armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                if armed and not t.armed:
                    # on the ground the estimate's offset is another one (PX4 reads 0.2 m/s at rest):
                    # learn the airborne one afresh rather than push the liftoff sideways with it
                    self._vel_bias.reset()
                t.armed = armed
                t.custom_mode = msg.custom_mode
                t.heartbeat_wall = now
        elif kind == "LOCAL_POSITION_NED":
            self._position(msg, now)
        elif kind == "SYS_STATUS":
            t.sensors_present, t.sensors_health = msg.onboard_control_sensors_present, msg.onboard_control_sensors_health
            if msg.battery_remaining >= 0:
                t.battery_pct = float(msg.battery_remaining)
            if msg.voltage_battery != UNKNOWN_U16:
                t.battery_v = msg.voltage_battery / 1000.0
        elif kind == "BATTERY_STATUS":
            if msg.battery_remaining >= 0:
                t.battery_pct = float(msg.battery_remaining)
            if t.battery_v is None:
                cells = [v for v in msg.voltages if v not in (UNKNOWN_U16, 0)]
                if cells:
                    t.battery_v = sum(cells) / 1000.0
        elif kind == "EXTENDED_SYS_STATE":
            t.landed_state = msg.landed_state
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            t.ekf_flags = msg.flags
            if kind == "EKF_STATUS_REPORT":
                t.ekf_variance = max(msg.velocity_variance, msg.pos_horiz_variance)
        elif kind == "COMMAND_ACK":
            if msg.target_system in (0, self.gcs_system_id) and msg.target_component in (0, self.gcs_component_id):
                # (not an answer to another GCS: a MAVProxy beside uavq shares its system id 255, not its component)
                t.acks[msg.command] = msg.result
            if (msg.command in STREAM_COMMANDS and msg.target_system != 0
                    and (msg.target_system, msg.target_component) != (self.gcs_system_id, self.gcs_component_id)):
                # the autopilot answering someone else's stream request: another GCS sets rates here
                t.saw_other((msg.target_system, msg.target_component), f"an answer to its {STREAM_COMMANDS[msg.command]}")
        elif kind == "STATUSTEXT":
            text = self._statustext(msg)
            if text:
                t.texts = (t.texts + [text])[-10:]
                if text.lower().startswith(("prearm", "arm:")):
                    t.prearm_text = text
                return text
        elif kind == "EVENT":  # PX4 says why it will not arm as events (drone/px4_events.py), in its words
            text = self._px4_checks.feed(msg.id, msg.arguments)
            t.prearm_text = self._px4_checks.blocking
            if text:
                t.texts = (t.texts + [text])[-10:]
                return text
        elif kind == "PARAM_VALUE":
            t.params[msg.param_id.rstrip("\x00")] = (msg.param_value, msg.param_type)
        elif kind == "MESSAGE_INTERVAL":
            t.intervals_us[msg.message_id] = (msg.interval_us, now)
        elif kind == "GPS_GLOBAL_ORIGIN":
            t.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif kind == "HOME_POSITION":
            t.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif kind == "GPS_RAW_INT":
            t.gps_fix = msg.fix_type
            fix = GPS_FIX_NAMES.get(msg.fix_type, f"fix type {msg.fix_type}")
            t.gps = fix if msg.fix_type <= 1 else f"{fix}, {msg.satellites_visible} satellites"
        elif kind == "AUTOPILOT_VERSION":
            v = msg.flight_sw_version
            t.version = f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
        return None

    def decode_other(self, msg) -> None:
        """A message from another system than the autopilot (a router forwards what other ground stations
        send): note a ground station's heartbeat and its stream requests (:attr:`Telemetry.others`)."""
        kind, who = msg.get_type(), (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS:
                self.tel.saw_other(who, "heartbeat")
        elif kind == "REQUEST_DATA_STREAM":
            self.tel.saw_other(who, f"REQUEST_DATA_STREAM at {msg.req_message_rate} Hz")
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command in STREAM_COMMANDS:
            self.tel.saw_other(who, STREAM_COMMANDS[msg.command])

    def _clock(self, msg_id: int, boot_s: float, now: float) -> None:
        t = self.tel
        if t.boot_s is not None and boot_s < t.boot_s - 1.0:  # the clock went back: a reboot
            self.reboot = (t.boot_s, boot_s)
            t.ned_m, t.ekf_flags, t.sensors_health = None, None, 0
            t.origin = t.home = None
            t.clock.reset()
            t.rx_by_id = {msg_id: now}
            t.position_times_s.clear()
            self._clock_anchor = None
            self._vel_bias.reset()
        t.boot_s = boot_s

    def _position(self, msg, now: float) -> None:
        t = self.tel
        t_s = msg.time_boot_ms / 1000.0
        if self._clock_anchor is None:
            self._clock_anchor = (now, t_s)
        elif now - self._clock_anchor[0] >= 0.1:
            ratio = (t_s - self._clock_anchor[1]) / (now - self._clock_anchor[0])
            t.clock_ratio = max(1.0, ratio)
            self._clock_anchor = (now, t_s)
        t.t_boot_s = t_s
        times = t.position_times_s
        if times and t_s < times[-1]:  # the clock went back (a reboot): measure afresh
            times.clear()
        times.append(t_s)
        t.ned_m = (msg.x, msg.y, msg.z)
        t.vel_ned_mps = (msg.vx, msg.vy, msg.vz)
        t.vel_bias_ned_mps = self._vel_bias.update(t_s, t.ned_m, t.vel_ned_mps)
        t.position_wall = now
        t.position_seq += 1
