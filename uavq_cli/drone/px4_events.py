"""PX4's own words for its arming and health checks, from its EVENT messages (MAVLink id 410).

PX4 (1.14+) says why it will not arm as *events*, not as STATUSTEXT: an EVENT carries an event id and up to
40 bytes of arguments, and the words are in PX4's events metadata (``all_events.json``, which a ground
station fetches with the component-information protocol). pymavlink has no EVENT class, so the frame
arrives as an ``UNKNOWN_410`` message (bad data in older versions): :func:`event_of_frame` checks it (MAVLink 2 framing, its CRC with EVENT's CRC_EXTRA)
and :class:`ArmingReport` renders it with :data:`PX4_CHECKS`, the "arming_check" and "health" groups of
that metadata (the words PX4's ``health_and_arming_checks`` report), so the preflight can quote PX4's
reasons for refusing to arm as it quotes ArduPilot's ``PreArm:``. An event not in the table is not shown: a guessed sentence would be worse.

The table is derived from the metadata PX4's build writes (``etc/extras/all_events.json.xz`` of the PX4
SITL build in shared/sitl, PX4-Autopilot at 5b6e44161209, 1.16.0-dev; BSD-3-Clause). An event's id is a
hash of its name, so it stays the same from one PX4 version to the next while the check keeps its name.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import NamedTuple, Optional

EVENT_MSG_ID = 410
EVENT_CRC_EXTRA = 160  # from EVENT's fields in MAVLink's common.xml, computed as pymavlink's generator does
EVENT_PAYLOAD_LEN = 53  # id, event_time_boot_ms (uint32), sequence (uint16), dest. component, system,
#                         log_levels (uint8), arguments (uint8[40]): MAVLink 2 trims trailing zero bytes
PX4_COMPONENT = 1  # the wire id is (component << 24) | the metadata's 24-bit key; 1 is the "px4" namespace

# 24-bit key → (PX4's message, the struct codes of its arguments after the two every check has: the modes it
# blocks, a navigation_mode_group_t bitfield (uint32), and its health component's index (uint8)); little-endian
PX4_CHECKS: dict[int, tuple[str, str]] = {
    79408: ('Home position not set', ''),
    124285: ('Geofence RTL requires valid home', ''),
    143019: ('Geofence violation: approaching or outside geofence', ''),
    276785: ('Press safety button first', ''),
    377561: ('No valid mission available', ''),
    453929: ('No manual control input', ''),
    516062: ('GPS Vertical Position Error too high', ''),
    810921: ('Waypoint above maximum height', ''),
    1049276: ('GPS Horizontal Position Error too high', ''),
    1326449: ('Gyro {3} uncalibrated', 'B'),
    1802995: ('Airspeed too high', 'ff'),
    1871713: ('Mode not suitable for arming', ''),
    1917030: ('RC calibration for channel {3} invalid: TRIM greater than MAX ({4} greater than {5})', 'Bhh'),
    2088119: ('Poor GPS Quality', ''),
    2228586: ('Remaining flight time low', ''),
    2229864: ('Power redundancy not met', 'BB'),
    2481841: ('Gyro {3} inconsistent', 'Bff'),
    2627595: ('Critical battery', ''),
    3061044: ('Accel {3} inconsistent', 'Bff'),
    3087815: ('No offboard signal', ''),
    3603209: ('Stopping compass use', ''),
    3613628: ('High Accelerometer Bias', 'Bfff'),
    4065583: ('Geofence violation: exceeding maximum distance to Home', ''),
    4261821: ('Failure triggered by external system', ''),
    4549029: ('Altitude failure detected', ''),
    4975227: ('GPS Horizontal Speed Drift too high', ''),
    5049764: ('Low battery', ''),
    5273740: ('Compass inconsistent by {3} degrees', 'h'),
    5444856: ('Accelerometer {3} uncalibrated', 'B'),
    5704353: ('Arm authorization denied', ''),
    5717196: ('GPS Horizontal Position Drift too high', ''),
    5943233: ('Found {3} compass (required: {4})', 'BB'),
    6054338: ('Waiting for estimator to initialize', ''),
    6258044: ('Estimator fault due to Compass {3}', 'B'),
    6491364: ('Home position required', ''),
    6558257: ('GPS Vertical Speed Drift too high', ''),
    6659180: ('RC calibration for channel {3} invalid: DZ greater than {4}', 'BH'),
    6801787: ('No connection to the ground control station', ''),
    6979701: ('RC calibration for channel {3} invalid: MIN less than {4}', 'BH'),
    7662152: ('USB connected', ''),
    7847312: ('RC calibration for channel {3} invalid: MAX greater than {4}', 'BH'),
    7884377: ('RTL switch engaged', ''),
    7959667: ('Vehicle is in safety configuration', ''),
    8441780: ('Open Drone ID system not ready', ''),
    8495477: ('RC calibration for channel {3} invalid: TRIM less than MIN ({4} less than {5})', 'Bhh'),
    8538897: ('Attitude failure detected', ''),
    8658530: ('GPS reports multiple spoofing indicated', ''),
    8713942: ('GPS signal spoofed', ''),
    8902208: ('Horizontal velocity unstable', ''),
    9077977: ('Kill switch engaged', ''),
    9171208: ('Vertical velocity unstable', ''),
    9307221: ('High Gyro Bias', 'Bfff'),
    9608226: ('Estimator not using GPS', ''),
    9634798: ('Height estimate not stable', ''),
    9643369: ('Angular velocity not valid', ''),
    9697819: ('Horizontal position unstable', ''),
    9815168: ('Mode is unresponsive', ''),
    9965819: ('GNSS heading not reliable', ''),
    10011251: ('Navigation error: No valid global position estimate', ''),
    10161216: ('Open Drone ID system missing', ''),
    10198977: ('GPS PDOP too high', ''),
    10450063: ('No valid attitude estimate', ''),
    10678671: ('GPS Speed Accuracy too low', ''),
    10960133: ('Position estimate has low accuracy', ''),
    10996333: ('Missing FMU SD Card', ''),
    11344647: ('Emergency battery level', ''),
    11413600: ('Wind speed is above limit ({3:.1m/s})', 'f'),
    11497430: ('GPS Vertical Position Drift too high', ''),
    12276004: ('Global position estimate required', ''),
    12369553: ('GPS fix too low', ''),
    12689900: ('Navigation error: No valid altitude estimate', ''),
    12754954: ('Flight termination active', ''),
    12780289: ('GPS reports critical jamming state', ''),
    12805643: ('Mission cannot be completed', ''),
    13017122: ('Avoidance system not ready', ''),
    13094458: ('Not enough GPS Satellites', ''),
    13528143: ('Vehicle is in transition state', ''),
    13835193: ('Navigation error: No valid position estimate', ''),
    13923616: ('Geofence violation: exceeding maximum altitude above Home', ''),
    14200647: ('Vehicle is not in multicopter mode', ''),
    14644618: ('Maximum flight time reached', ''),
    14748737: ('Mode is not registered', ''),
    15180799: ('VTOL fixed-wing system failure detected. Verify reason for failure, '
               'and reboot the vehicle once confirmed safe', ''),
    15399315: ('GPS reports spoofing indicated', ''),
    15713375: ('Strong magnetic interference', 'ffff'),
    16158540: ('Landing gear switch set in UP position', ''),
    16642797: ('Heading estimate not stable', ''),
    16716537: ('Compass {3} uncalibrated', 'B'),
    16745468: ('Attitude failure detected', ''),
    666479: ('Motor failure detected', ''),
    1058956: ('CPU load too high: {3:.1}%', 'f'),
    1670367: ('Avionics Power low: {3:.2} Volt', 'ff'),
    3189229: ('No valid data from barometer {3}', 'B'),
    3568720: ('Gyro sensor {3} missing', 'B'),
    4448091: ('Crash dumps present on SD card', ''),
    4643123: ('Airspeed invalid', ''),
    4877352: ('Imbalanced propeller detected', ''),
    5095593: ('Barometer {3} missing', 'B'),
    5699115: ('Overcurrent detected for the peripheral 5V supply', ''),
    6410608: ('No valid data from Compass {3}', 'B'),
    6948489: ('ESC {3}: {4}', 'BBB'),
    6962647: ('Overcurrent detected for the hipower 5V supply', ''),
    7214714: ('System power unavailable', ''),
    7908333: ('Power module not connected', ''),
    8227839: ('Accelerometer sensor {3} missing', 'B'),
    8544646: ('No valid data from distance sensor {3}', 'B'),
    8799553: ('Battery {3} disconnected', 'B'),
    9191449: ('ESC telemetry missing', ''),
    9266821: ('No CPU and RAM load information', ''),
    9493632: ('No airspeed data', ''),
    10318274: ('Battery {3} missing', 'B'),
    11478328: ('No valid data from Gyro {3}', 'B'),
    13344346: ('Battery unhealthy', ''),
    13372152: ('Parachute system not ready', ''),
    14221469: ('Distance sensor {3} missing', 'B'),
    14421482: ('RAM usage too high: {3:.1}%', 'f'),
    14566046: ('ESC {3} offline', 'B'),
    15289843: ('Avionics Power high: {3:.2} Volt', 'ff'),
    15388760: ('Compass sensor {3} missing', 'B'),
    15602498: ('Battery {3}: {4}. {5}', 'BBB'),
    15793174: ('ESC failure', ''),
    15965684: ('Parachute system missing', ''),
    16230031: ('No valid data from Accelerometer {3}', 'B'),
}
ARMING_SUMMARY = 11047904  # commander_arming_check_summary: PX4's next report of failing checks begins
OFFBOARD_MODES = 16384     # navigation_mode_group_t's "offboard" bit: the mode uavq flies PX4 in

_PLACEHOLDER = re.compile(r"\{(\d+)(?::(\.\d+)?([^}]*))?\}")


@dataclass(frozen=True)
class Event:
    """One EVENT message, decoded from its frame; ``get_type``/``get_msgId``/``get_srcSystem``/
    ``get_srcComponent`` as a pymavlink message has them, so the link treats it as one."""

    src_system: int
    src_component: int
    id: int
    event_time_boot_ms: int
    sequence: int
    log_levels: int
    arguments: bytes

    def get_type(self) -> str:
        return "EVENT"

    def get_msgId(self) -> int:  # noqa: N802 (pymavlink's name)
        return EVENT_MSG_ID

    def get_srcSystem(self) -> int:  # noqa: N802
        return self.src_system

    def get_srcComponent(self) -> int:  # noqa: N802
        return self.src_component


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def event_of_frame(frame: bytes) -> Optional[Event]:
    """The EVENT in one whole MAVLink 2 ``frame`` (pymavlink hands it over undecoded: it knows no message
    410 and so could not check its CRC), or None if it is not one or its checksum is wrong."""
    frame = bytes(frame)
    if len(frame) < 12 or frame[0] != 0xFD:
        return None
    n = frame[1]
    if int.from_bytes(frame[7:10], "little") != EVENT_MSG_ID or len(frame) < 12 + n or n > EVENT_PAYLOAD_LEN:
        return None
    crc = _x25(bytes([EVENT_CRC_EXTRA]), _x25(frame[1:10 + n]))
    if crc != int.from_bytes(frame[10 + n:12 + n], "little"):
        return None
    payload = frame[10:10 + n].ljust(EVENT_PAYLOAD_LEN, b"\0")
    eid, t_ms, seq = struct.unpack_from("<IIH", payload)
    return Event(src_system=frame[5], src_component=frame[6], id=eid, event_time_boot_ms=t_ms, sequence=seq,
                 log_levels=payload[12], arguments=payload[13:53])


def _fill(message: str, values: tuple) -> str:
    def one(m: re.Match) -> str:
        i = int(m.group(1)) - 1
        if not 0 <= i < len(values):
            return m.group(0)
        v, precision, unit = values[i], m.group(2), (m.group(3) or "").strip()
        text = f"{v:{precision}f}" if precision and isinstance(v, float) else f"{v:g}" if isinstance(v, float) \
            else str(v)
        return f"{text} {unit}" if unit else text

    return _PLACEHOLDER.sub(one, message)


class Check(NamedTuple):
    """One failing check PX4 reported: its words (arguments filled in) and the modes it blocks."""

    text: str
    modes: int


def check_of(event_id: int, arguments: bytes) -> Optional[Check]:
    """The check that event ``event_id`` reports, in PX4's words; None for an event of another component,
    or one not in :data:`PX4_CHECKS` (no guessed sentence)."""
    if event_id >> 24 != PX4_COMPONENT or (event_id & 0xFFFFFF) not in PX4_CHECKS:
        return None
    message, codes = PX4_CHECKS[event_id & 0xFFFFFF]
    try:
        values = struct.unpack_from("<IB" + codes, bytes(arguments).ljust(40, b"\0"))
    except struct.error:  # pragma: no cover - every table entry fits in 40 bytes
        return Check(message, 0)
    return Check(_fill(message, values), values[0])


def event_text(event_id: int, arguments: bytes) -> Optional[str]:
    """:func:`check_of`'s words alone."""
    check = check_of(event_id, arguments)
    return None if check is None else check.text


class ArmingReport:
    """PX4's latest report of failing checks, as its events arrive: a report starts with the arming check
    summary event and lists each failing check after it. :attr:`blocking` is, in PX4's words, what stops
    the mode uavq flies in (OFFBOARD) — the reason an arm is refused — or None."""

    def __init__(self) -> None:
        self._blocking: list[str] = []

    @property
    def blocking(self) -> Optional[str]:
        return "; ".join(self._blocking) or None

    def feed(self, event_id: int, arguments: bytes) -> Optional[str]:
        """Take one EVENT; the words to show the user (a failing check), else None."""
        if event_id == (PX4_COMPONENT << 24) | ARMING_SUMMARY:
            self._blocking = []
            return None
        check = check_of(event_id, arguments)
        if check is None:
            return None
        if check.modes & OFFBOARD_MODES and check.text not in self._blocking:
            self._blocking.append(check.text)
        return check.text
