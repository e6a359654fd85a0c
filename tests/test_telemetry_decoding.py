"""What uavq takes from the autopilot's messages, as real MAVLink 2 bytes packed and parsed by pymavlink,
through uavq's decoder:

- a COMMAND_ACK answers uavq's command only when it is addressed to uavq, its system *and* its component (or
  0, an autopilot that does not say): a MAVProxy or QGroundControl beside uavq shares the usual GCS system
  id 255, so an ACK to its own command (same command, other component) must not end uavq's wait;
- a STATUSTEXT longer than 50 characters comes in chunks and is said once, whole."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from uavq_cli.drone.telemetry import Telemetry, TelemetryDecoder

UAVQ = (255, mav.MAV_COMP_ID_MISSIONPLANNER)


def _ack_bytes(target_system: int, target_component: int, result: int) -> bytes:
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    return enc.command_ack_encode(mav.MAV_CMD_NAV_TAKEOFF, result, 0, 0, target_system, target_component).pack(enc)


def _decoded(raw: bytes):
    parser = mav.MAVLink(None)
    msgs = parser.parse_buffer(raw)
    assert msgs and msgs[0].get_type() == "COMMAND_ACK"
    return msgs[0]


@pytest.mark.parametrize("target, ours", [
    (UAVQ, True),
    ((0, 0), True),                                  # an autopilot that fills in no target
    ((255, 0), True),
    ((255, mav.MAV_COMP_ID_UDP_BRIDGE), False),      # another GCS on system 255 (MAVProxy-style component)
    ((255, 191), False),
    ((254, mav.MAV_COMP_ID_MISSIONPLANNER), False),  # another GCS's system id
])
def test_only_an_ack_addressed_to_uavq_answers_its_command(target, ours):
    tel = Telemetry()
    dec = TelemetryDecoder(tel, *UAVQ)
    dec.decode(_decoded(_ack_bytes(*target, mav.MAV_RESULT_DENIED)), now=1.0)
    assert (mav.MAV_CMD_NAV_TAKEOFF in tel.acks) is ours


def _statustext(text: str, text_id: int = 0, chunk_seq: int = 0):
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = enc.statustext_encode(mav.MAV_SEVERITY_WARNING, text.encode(), text_id, chunk_seq).pack(enc)
    msgs = mav.MAVLink(None).parse_buffer(raw)
    assert msgs and msgs[0].get_type() == "STATUSTEXT"
    return msgs[0]


def test_a_long_statustext_in_chunks_is_said_whole():
    """PX4 sends a reason longer than 50 characters as chunks of one id (MAVLink: a null, or a chunk shorter
    than 50, ends it); uavq says it once, whole, not as two fragments."""
    long = "Preflight Fail: Accel Sensor 0 missing, check the sensor's wiring and its calibration"
    first, rest = long[:50], long[50:]
    tel = Telemetry()
    dec = TelemetryDecoder(tel, *UAVQ)
    assert dec.decode(_statustext(first, text_id=7, chunk_seq=0), now=1.0) is None
    assert dec.decode(_statustext(rest, text_id=7, chunk_seq=1), now=1.1) == long
    assert tel.texts == [long]
    assert dec.decode(_statustext("Takeoff detected"), now=1.2) == "Takeoff detected"
    assert tel.texts == [long, "Takeoff detected"]


def test_a_chunked_statustext_whose_end_is_lost_is_said_as_far_as_it_came():
    tel = Telemetry()
    dec = TelemetryDecoder(tel, *UAVQ)
    assert dec.decode(_statustext("x" * 50, text_id=9, chunk_seq=0), now=1.0) is None
    assert dec.decode(_statustext("Disarmed by landing"), now=1.1) == "Disarmed by landing"
    assert tel.texts == ["x" * 50 + " …", "Disarmed by landing"]
