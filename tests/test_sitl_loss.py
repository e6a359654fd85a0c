"""Lost messages on the real firmware: the cases only ArduCopter SITL and PX4 SITL answer truly.

uavq's link runs through the lossy relay (tests/relay.py) to the session's shared vehicle of each firmware
(tests/sitl.py SharedAutopilots); each test is one short `uavq train-episode --max-steps 2` and checks the
outcome on the vehicle's own link. The whole drop matrix is on mavsim (test_mavlink_loss.py); here:

- ArduCopter, the takeoff's COMMAND_ACK lost and the climb out of sight until the resend: the real firmware
  refuses the resent takeoff (FAILED: it is already taking off), and uavq judges the takeoff by the climb;
  the first GUIDED and the first LAND mode commands are lost too.
- PX4, the first NAV_LAND lost: uavq keeps its setpoints streaming and resends it, so PX4's offboard-loss
  failsafe never takes the vehicle (before, 2.5 s without setpoints did: "Failsafe activated"); the first
  OFFBOARD mode command is lost too.
"""

from __future__ import annotations

import pytest

from relay import TO_GCS, TO_VEHICLE, Relay, command_is, mode_is
from sitl import ALTITUDE_M, companion_thread_priority
from test_sitl import MOVE, FIRMWARES, assert_landed_and_disarmed, autopilots, errors_of, set_fence, uavq  # noqa: F401 (a fixture)
from uavq_cli.drone.protocol import mav

pytestmark = pytest.mark.sitl


def relay_to(ap) -> Relay:
    port = int(ap.url.rsplit(":", 1)[1])
    if ap.url.startswith("tcp:"):
        return Relay.tcp(port, priority=companion_thread_priority)
    return Relay.udp(port, priority=companion_thread_priority)  # PX4: its offboard link sends to this port


def init_through(root, ap, relay: Relay) -> None:
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", relay.url,
             "--altitude", f"{ALTITUDE_M[ap.firmware]:g}", *MOVE)
    assert r.returncode == 0, r.stderr
    set_fence(root, ap.firmware)


@pytest.mark.parametrize("firmware", FIRMWARES[:1])
def test_arducopter_refuses_a_resent_takeoff_and_uavq_judges_it_by_the_climb(root, autopilots, firmware):
    ap = autopilots(firmware)
    with relay_to(ap) as relay:
        takeoffs = relay.watch(TO_VEHICLE, "COMMAND_LONG", command_is(mav.MAV_CMD_NAV_TAKEOFF))
        acks = relay.watch(TO_GCS, "COMMAND_ACK", command_is(mav.MAV_CMD_NAV_TAKEOFF))
        relay.drop(TO_GCS, "COMMAND_ACK", nth=1, where=command_is(mav.MAV_CMD_NAV_TAKEOFF))
        for kind in ("LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"):  # the climb unseen until the resend
            relay.drop(TO_GCS, kind, where=lambda m: len(takeoffs) == 1)
        modes = [relay.drop(TO_VEHICLE, "COMMAND_LONG", nth=1, where=mode_is(m))  # the first GUIDED, the first LAND
                 for m in (mav.COPTER_MODE_GUIDED, mav.COPTER_MODE_LAND)]
        init_through(root, ap, relay)
        r = uavq(root, "train-episode", "s", "--max-steps", "2", "--quiet")
    assert r.returncode == 0 and not errors_of(r), r.stderr
    assert [m.confirmation for m in takeoffs][:2] == [0, 1], [m.confirmation for m in takeoffs]
    results = [m.result for m in acks]
    assert results[:2] == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_FAILED], results
    assert [rule.dropped for rule in modes] == [1, 1]
    assert_landed_and_disarmed(ap)


@pytest.mark.parametrize("firmware", FIRMWARES[1:])
def test_px4_keeps_its_setpoints_through_a_lost_nav_land_and_lands_without_its_failsafe(root, autopilots, firmware):
    ap = autopilots(firmware)
    with relay_to(ap) as relay:
        lands = relay.watch(TO_VEHICLE, "COMMAND_LONG", command_is(mav.MAV_CMD_NAV_LAND))
        rule = relay.drop(TO_VEHICLE, "COMMAND_LONG", nth=1, where=command_is(mav.MAV_CMD_NAV_LAND))
        offboard = relay.drop(TO_VEHICLE, "COMMAND_LONG", nth=1, where=mode_is(6))  # the first OFFBOARD too
        init_through(root, ap, relay)
        r = uavq(root, "train-episode", "s", "--max-steps", "2")
    assert r.returncode == 0 and not errors_of(r), r.stderr
    assert rule.dropped == 1 and [m.confirmation for m in lands][:2] == [0, 1], [m.confirmation for m in lands]
    assert offboard.dropped == 1
    said = r.stdout + r.stderr
    assert "Failsafe activated" not in said and "landed and disarmed" in said, said
    assert_landed_and_disarmed(ap)
