"""PX4's arming and health checks in its own words: EVENT messages (id 410, which pymavlink cannot decode)
sent as real MAVLink 2 bytes over a loopback UDP socket to uavq's link, decoded and quoted as ArduPilot's
"PreArm:" lines are."""

import socket
import struct
import threading
import time

from pymavlink.dialects.v20 import all as mav
from pymavlink.generator.mavcrc import x25crc

from uavq_cli.config import MavlinkConfig
from uavq_cli.drone.link import Link
from uavq_cli.drone.px4_events import PX4_CHECKS, event_text

HOME_NOT_SET = 79408       # check_modes_home_position, "Home position not set"
WIND_TOO_HIGH = 11413600   # check_wind_too_high, "Wind speed is above limit ({3:.1m/s})"
EVENT_CRC_EXTRA = 160      # MAVLink common.xml's EVENT, as pymavlink's generator computes it


def event_frame(seq: int, event_id: int, args: bytes = b"", *, sysid=1, compid=1, corrupt=False) -> bytes:
    """One MAVLink 2 EVENT frame built from the message's definition (payload trimmed of trailing zeros,
    as MAVLink 2 senders do), with an X.25 CRC computed by pymavlink's own CRC code."""
    payload = struct.pack("<IIHBBB", event_id, 12345, seq, 0, 0, 6) + args.ljust(40, b"\0")
    payload = payload.rstrip(b"\0") or b"\0"
    header = bytes([len(payload), 0, 0, seq & 0xFF, sysid, compid]) + (410).to_bytes(3, "little")
    crc = x25crc(header + payload)
    crc.accumulate([EVENT_CRC_EXTRA])
    value = crc.crc ^ (0xFFFF if corrupt else 0)
    return b"\xfd" + header + payload + value.to_bytes(2, "little")


class FakePx4:
    """A PX4-looking sender on 127.0.0.1: HEARTBEATs (pymavlink-encoded) every 0.1 s, plus frames on demand."""

    def __init__(self, port: int, on_arm=()):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.to = ("127.0.0.1", port)
        self.enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.enc.robust_parsing = True
        self.on_arm = list(on_arm)  # frames sent after refusing an arm (MAV_RESULT_DENIED)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)
        self.thread.start()

    def _beat(self):
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        next_beat = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_beat:
                hb = self.enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                               mav.MAV_STATE_STANDBY)
                self.sock.sendto(hb.pack(self.enc), self.to)
                next_beat = time.monotonic() + 0.1
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG" and msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    ack = self.enc.command_ack_encode(msg.command, mav.MAV_RESULT_DENIED)
                    self.sock.sendto(ack.pack(self.enc), self.to)
                    self.stop.wait(0.3)  # on PX4 SITL the report came after the ACK, later than 0.1 s
                    for frame in self.on_arm:
                        self.sock.sendto(frame, self.to)

    def send(self, frame: bytes):
        self.sock.sendto(frame, self.to)

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


OFFBOARD = 16384  # navigation_mode_group_t's offboard bit: the mode uavq flies PX4 in
MISSION = 8192    # (not a mode uavq flies)
SUMMARY = 11047904  # commander_arming_check_summary: a new report of failing checks


def test_px4_check_events_are_rendered_in_px4s_words():
    assert event_text((1 << 24) | HOME_NOT_SET, struct.pack("<IB", OFFBOARD, 0)) == "Home position not set"
    wind = struct.pack("<IBf", OFFBOARD, 0, 12.345)  # modes, health component index, then the wind speed
    assert event_text((1 << 24) | WIND_TOO_HIGH, wind) == "Wind speed is above limit (12.3 m/s)"
    assert event_text(HOME_NOT_SET, b"") is None  # component 0: not PX4's namespace
    assert event_text((1 << 24) | 1, b"") is None  # not a check uavq knows: no guessed sentence
    assert event_text((1 << 24) | SUMMARY, b"") is None  # the report's frame, not a check
    assert len(PX4_CHECKS) > 100


def test_events_over_a_real_socket_reach_the_preflight_as_px4s_arming_reasons():
    """A report as PX4 SITL sends one when an arm is refused before its estimator is ready (seen there:
    the summary, then "Navigation error: No valid position estimate", "No valid mission available", "No
    offboard signal", ...): the checks blocking OFFBOARD are the arming reasons; each check is shown."""
    port = _free_udp_port()
    px4 = FakePx4(port)
    link = Link(f"udpin:127.0.0.1:{port}", MavlinkConfig(), 20.0)
    said = []
    link.on_info = said.append

    def pump_until(what, done):
        deadline = time.monotonic() + 30
        while not done() and time.monotonic() < deadline:
            link.pump(0.1)
        assert done(), (what, link.tel.prearm_text, said)

    try:
        link.open()  # finds the PX4 heartbeat
        assert link.firmware.name == "PX4"
        px4.send(event_frame(1, (1 << 24) | SUMMARY))
        px4.send(event_frame(2, (1 << 24) | 1, struct.pack("<IB", OFFBOARD, 0)))  # no words for it
        px4.send(event_frame(3, (1 << 24) | HOME_NOT_SET, struct.pack("<IB", OFFBOARD, 0), corrupt=True))
        px4.send(event_frame(4, (1 << 24) | WIND_TOO_HIGH, struct.pack("<IBf", OFFBOARD, 0, 9.81)))
        px4.send(event_frame(5, (1 << 24) | 377561, struct.pack("<IB", MISSION, 0)))  # No valid mission
        pump_until("the mission check", lambda: any("mission" in s for s in said))
        assert link.tel.prearm_text == "Wind speed is above limit (9.8 m/s)"
        assert [s for s in said if s.startswith("autopilot: ")] == [
            "autopilot: Wind speed is above limit (9.8 m/s)", "autopilot: No valid mission available"]
        px4.send(event_frame(6, (1 << 24) | HOME_NOT_SET, struct.pack("<IB", OFFBOARD | MISSION, 0)))
        pump_until("the home check", lambda: "Home position not set" in (link.tel.prearm_text or ""))
        assert link.tel.prearm_text == "Wind speed is above limit (9.8 m/s); Home position not set"
        px4.send(event_frame(7, (1 << 24) | SUMMARY))  # the next report: nothing fails any more
        pump_until("the next report", lambda: link.tel.prearm_text is None)
    finally:
        link.close()
        px4.close()


def test_a_refused_arm_quotes_px4s_checks():
    """The arm refusal names PX4's reasons, which follow its DENIED answer as events (on PX4 SITL, a refused
    arm said only "arming refused by the autopilot (temporarily rejected)" and the reasons came after)."""
    from types import SimpleNamespace

    import pytest

    from uavq_cli.drone.preflight import Preflight
    from uavq_cli.drone.protocol import CommandRefused

    port = _free_udp_port()
    report = [event_frame(1, (1 << 24) | SUMMARY),
              event_frame(2, (1 << 24) | 13835193, struct.pack("<IB", OFFBOARD, 0)),  # no position estimate
              event_frame(3, (1 << 24) | 377561, struct.pack("<IB", MISSION, 0))]
    px4 = FakePx4(port, on_arm=report)
    link = Link(f"udpin:127.0.0.1:{port}", MavlinkConfig(), 20.0)
    said = []
    link.on_info = said.append
    try:
        link.open()
        with pytest.raises(CommandRefused) as refused:
            Preflight.arm(SimpleNamespace(link=link, tel=link.tel, info=said.append))
        # quoted either with the answer (if the events came in time) or after it, from the report: never lost
        assert str(refused.value).startswith("arming refused by the autopilot (denied)"), str(refused.value)
        assert str(refused.value).count("Navigation error: No valid position estimate") == 1, str(refused.value)
    finally:
        link.close()
        px4.close()
