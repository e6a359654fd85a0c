"""Lost messages between uavq and the vehicle: the MAVLink command protocol and "never a vehicle left flying".

Every test here puts the lossy relay (tests/relay.py: real TCP sockets on 127.0.0.1, whole MAVLink frames
dropped) between uavq's MAVLink backend and a real mavsim process, and drops what a bad radio would: a
command on its way up, its COMMAND_ACK on its way down, every command of one kind, or a random fraction
with a seed. The outcome is judged on the vehicle's own record (mavsim's events and its exit state) and by
what the relay saw: each ends disarmed on the ground, or uavq says the vehicle is not confirmed safe.
"""

from __future__ import annotations

import math

import pytest

from conftest import run_uavq
from mavlink_helpers import bounded_fleet, room_config
from relay import TO_GCS, TO_VEHICLE, Relay, command_is, mode_is
from uavq_cli.config import build_config
from uavq_cli.drone.backend import MavlinkBackend
from uavq_cli.drone.firmware import firmware_named
from uavq_cli.drone.protocol import mav
from uavq_cli.errors import BackendError, MoveFailed
from uavq_cli.session import create_session, open_for_training
from uavq_cli.training import train

pytestmark = pytest.mark.mavlink

TEST_BOUND_S = 60
AC_GUIDED, AC_LAND = mav.COPTER_MODE_GUIDED, mav.COPTER_MODE_LAND
PX4_OFFBOARD_MAIN, PX4_AUTO_MAIN = 6, 4


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


@pytest.fixture
def relays():
    made: list[Relay] = []

    def make(vehicle) -> Relay:
        r = Relay.tcp(vehicle.port)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


@pytest.fixture
def udp_relays(fleet):
    """``start(firmware)`` → (a mavsim vehicle that sends its UDP to a relay, as PX4 SITL's offboard link does,
    that relay)."""
    made: list[Relay] = []

    def start(firmware: str):
        r = Relay.udp(0)
        made.append(r)
        return fleet.start(firmware=firmware, send_to_port=r.vehicle_port), r

    yield start
    for r in made:
        r.close()


def backend(url: str, **mavlink) -> MavlinkBackend:
    return MavlinkBackend(build_config(room_config(**mavlink)), url)


def fly_one_move(url: str, **mavlink) -> list[str]:
    """Take off, fly one cell, land: the info lines said."""
    said: list[str] = []
    with backend(url, **mavlink) as b:
        b.begin((1, 1), None, on_info=said.append)
        b.fly_move((2, 1), (1, 0))
        b.end()
    return said


def landed_and_disarmed(vehicle) -> dict:
    state = vehicle.final_state()
    assert not state["armed"] and state["d_m"] == 0.0, state
    return state


def confirmations(sent) -> list[int]:
    return [m.confirmation for m in sent]


# ---------------------------------------------------------------- one message lost, both firmwares
# each flight loses the first of each of these (a command on its way up, an ACK on its way down), all in one
# flight to keep the suite short; ArduPilot over TCP, PX4 over UDP with the vehicle sending to the relay's
# port, as PX4 SITL's offboard link runs
ONE_LOST = {
    "ardupilot": [(TO_VEHICLE, "COMMAND_LONG", mode_is(AC_GUIDED), "the GUIDED mode command"),
                  (TO_GCS, "COMMAND_ACK", command_is(mav.MAV_CMD_COMPONENT_ARM_DISARM), "the arming ACK"),
                  (TO_VEHICLE, "COMMAND_LONG", command_is(mav.MAV_CMD_NAV_TAKEOFF), "the takeoff"),
                  (TO_VEHICLE, "COMMAND_LONG", mode_is(AC_LAND), "the LAND mode command")],
    "px4": [(TO_VEHICLE, "COMMAND_LONG", mode_is(PX4_OFFBOARD_MAIN), "the OFFBOARD mode command"),
            (TO_GCS, "COMMAND_ACK", command_is(mav.MAV_CMD_COMPONENT_ARM_DISARM), "the arming ACK"),
            (TO_VEHICLE, "COMMAND_LONG", command_is(mav.MAV_CMD_NAV_LAND), "the NAV_LAND"),
            (TO_GCS, "COMMAND_ACK", command_is(mav.MAV_CMD_NAV_LAND), "the (resent) NAV_LAND's ACK")],
}


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_the_first_of_each_command_or_ack_lost_is_resent_and_the_flight_ends_landed(fleet, relays, udp_relays,
                                                                                   firmware):
    v, relay = (fleet.start(firmware=firmware), None) if firmware == "ardupilot" else udp_relays(firmware)
    relay = relay or relays(v)
    cases = [(relay.drop(way, kind, nth=1, where=where), relay.watch(TO_VEHICLE, "COMMAND_LONG", where), kind, what)
             for way, kind, where, what in ONE_LOST[firmware]]
    fly_one_move(relay.url)
    state = landed_and_disarmed(v)
    assert state["guided_s"] > 0.5, state  # the move was flown on setpoints
    for rule, sent, kind, what in cases:
        assert rule.dropped == 1, f"{what} was never dropped"
        if kind == "COMMAND_LONG":  # the command protocol: sent again, its confirmation counted
            assert confirmations(sent)[:2] == [0, 1], (what, confirmations(sent))
        else:  # an ACK lost: the vehicle's state (armed, the mode) answered, or the resend's ACK did
            assert confirmations(sent)[0] == 0, (what, confirmations(sent))
    names = [e["event"] for e in v.events()]
    assert "offboard_lost" not in names and names.count("arm") == 1, names  # no failsafe, one arm
    if firmware == "ardupilot":
        assert names.count("takeoff") == 1, names


def test_every_takeoff_lost_until_arducopter_disarms_itself_is_armed_and_sent_again(fleet, relays):
    """ArduCopter disarms a vehicle armed and not taken off after DISARM_DELAY (1 s of wall time at SITL's
    10x): every takeoff lost until then (seen at 30 % loss) is answered by arming again, once."""
    v = fleet.start(firmware="ardupilot")
    relay = relays(v)
    beats = relay.watch(TO_GCS, "HEARTBEAT", lambda m: m.type != mav.MAV_TYPE_GCS)
    armed = lambda m: bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)  # noqa: E731

    def not_yet_disarmed_by_itself(m) -> bool:
        first_armed = next((i for i, b in enumerate(beats) if armed(b)), None)
        return first_armed is None or all(armed(b) for b in beats[first_armed:])

    rule = relay.drop(TO_VEHICLE, "COMMAND_LONG",
                      where=lambda m: m.command == mav.MAV_CMD_NAV_TAKEOFF and not_yet_disarmed_by_itself(m))
    said = fly_one_move(relay.url)
    assert rule.dropped >= 1
    names = [e["event"] for e in v.events()]
    assert names.count("arm") == 2 and "not taken off" in [e.get("why") for e in v.events()], names
    assert "the vehicle disarmed itself before the takeoff got through; arming again" in said, said
    landed_and_disarmed(v)


def test_a_takeoff_resent_for_a_lost_ack_is_refused_and_judged_by_the_climb(fleet, relays):
    """ArduCopter answers a takeoff resent while the first one climbs with FAILED (seen on SITL): uavq takes
    the climb as the answer, and never reads the refusal as a failed takeoff. (The climb is kept out of sight
    until the resend, so that the refusal is what uavq hears first.)"""
    v = fleet.start(firmware="ardupilot")
    relay = relays(v)
    takeoffs = relay.watch(TO_VEHICLE, "COMMAND_LONG", command_is(mav.MAV_CMD_NAV_TAKEOFF))
    relay.drop(TO_GCS, "COMMAND_ACK", nth=1, where=command_is(mav.MAV_CMD_NAV_TAKEOFF))
    for kind in ("LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"):
        relay.drop(TO_GCS, kind, where=lambda m: len(takeoffs) == 1)
    acks = relay.watch(TO_GCS, "COMMAND_ACK", command_is(mav.MAV_CMD_NAV_TAKEOFF))
    fly_one_move(relay.url)
    assert confirmations(takeoffs)[:2] == [0, 1], confirmations(takeoffs)
    results = [m.result for m in acks]
    assert results[:2] == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_FAILED], results
    names = [e["event"] for e in v.events()]
    assert names.count("takeoff") == 1 and "takeoff_done" in names, names
    landed_and_disarmed(v)


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_a_landing_command_lost_every_time_lands_the_other_way(fleet, relays, firmware):
    """Every one of the firmware's usual landing commands lost (ArduCopter: the LAND mode; PX4: NAV_LAND):
    uavq asks the other way (ArduCopter NAV_LAND, PX4 AUTO.LAND) and PX4 keeps its setpoints until then."""
    v = fleet.start(firmware=firmware)
    relay = relays(v)
    usual = mode_is(AC_LAND) if firmware == "ardupilot" else command_is(mav.MAV_CMD_NAV_LAND)
    rule = relay.drop(TO_VEHICLE, "COMMAND_LONG", where=usual)
    fly_one_move(relay.url)
    assert rule.dropped >= 2
    landed_and_disarmed(v)
    names = [e["event"] for e in v.events()]
    assert "offboard_lost" not in names, names  # no failsafe: the setpoints streamed until it landed


@pytest.mark.parametrize("firmware", ["px4"])  # ArduPilot's not-safe line: the CLI test below
def test_a_landing_never_taken_ends_not_confirmed_safe_with_the_vehicle_s_last_word(fleet, relays, firmware):
    v = fleet.start(firmware=firmware)
    relay = relays(v)
    fw = firmware_named(firmware)
    relay.drop(TO_VEHICLE, "COMMAND_LONG", where=command_is(mav.MAV_CMD_NAV_LAND))
    relay.drop(TO_VEHICLE, "COMMAND_LONG", where=lambda m: m.command == mav.MAV_CMD_DO_SET_MODE
               and fw.mode_from_set_mode_params(m.param2, m.param3) == fw.land_mode)
    with backend(relay.url, command_timeout_s=1.0) as b:
        b.begin((1, 1), None)
        with pytest.raises(MoveFailed) as ei:
            b.end()
    assert not ei.value.safe
    text = str(ei.value)
    assert "the landing could not be confirmed" in text and "the vehicle was last seen armed" in text, text


def test_a_takeoff_that_fails_in_the_air_is_landed_and_disarmed(fleet, relays):
    """The takeoff gives up in the air (its wait timed out) and the first LAND is lost: uavq keeps at it
    until the vehicle is down and disarmed, and says so only then."""
    v = fleet.start(firmware="ardupilot")
    relay = relays(v)
    relay.drop(TO_VEHICLE, "COMMAND_LONG", nth=1, where=mode_is(AC_LAND))
    said: list[str] = []
    with backend(relay.url, takeoff_timeout_s=0.5) as b:
        with pytest.raises(BackendError) as ei:
            b.begin((1, 1), None, on_info=said.append)
    assert not isinstance(ei.value, MoveFailed) and "the takeoff" in str(ei.value)
    assert "landed and disarmed" in said, said
    state = landed_and_disarmed(v)
    assert state["max_alt_m"] > 0.1, state  # it was in the air


def test_a_link_that_holds_every_frame_past_the_move_s_timeout_then_bursts_them_loses_no_move(fleet, relays):
    """A link that delivers nothing for 4 s of wall time and then all it held at once (a radio through a
    fade, a router starved of CPU): at mavsim's 10x that is 40 s of the vehicle's clock, past the move's 30 s
    timeout (by 10 s: a loaded machine may slip mavsim's clock a little), with the vehicle flying on its last
    setpoint meanwhile. The move goes on from the burst's newest
    sample and arrives; the time uavq did not supervise is not counted against it (it was, and such a move
    failed with "did not arrive within 30 s (still 0.01 m from the target)": seen behind a loaded router on
    ArduCopter SITL). The link timeout is raised past the stall, as a lab with such a link would."""
    from mavlink_helpers import SPEEDUP

    v = fleet.start("--gcs-timeout-s", "1000")  # (the vehicle's own heartbeat failsafe is not this test's)
    relay = relays(v)
    with backend(relay.url, link_timeout_s=10.0) as b:
        b.begin((1, 1), None)
        stall = relay.stall(TO_VEHICLE, "SET_POSITION_TARGET_LOCAL_NED", nth=10, seconds=4.0)  # inside the move
        move = b.fly_move((2, 1), (1, 0))
        b.end()
    assert stall.began is not None and stall.ended is not None
    timeout_s = build_config(room_config()).controller.move_timeout_s
    assert stall.seconds * SPEEDUP > timeout_s
    assert move.flight_time_s > timeout_s  # the stall was inside the move, and the move still arrived
    tx, ty = move.target_m
    assert math.dist(move.end_pos_m, (tx, ty)) <= 0.3
    landed_and_disarmed(v)


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_a_random_tenth_lost_each_way_still_trains_an_episode(tmp_path, fleet, relays, firmware):
    v = fleet.start(firmware=firmware)
    relay = relays(v)
    loss = relay.random_loss(0.10, seed=29)
    root = tmp_path / "sessions"
    create_session(root, "s", build_config(room_config()))
    with open_for_training(root, "s") as s:
        with MavlinkBackend(s.config, relay.url) as b:
            result = train(s, b, episodes=1)
    assert len(result.episodes_finished) == 1
    assert loss.dropped > 20, loss
    landed_and_disarmed(v)


def test_the_cli_says_not_confirmed_safe_when_a_failed_takeoff_cannot_be_landed(root, fleet, relays):
    """The issue's case through `uavq train-episode`: the takeoff gives up in the air and no landing command
    gets through. One error line, exit 1, ending in capitals with the vehicle's last word before them."""
    v = fleet.start(firmware="ardupilot")
    relay = relays(v)
    relay.drop(TO_VEHICLE, "COMMAND_LONG", where=mode_is(AC_LAND))
    relay.drop(TO_VEHICLE, "COMMAND_LONG", where=command_is(mav.MAV_CMD_NAV_LAND))
    r = run_uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", relay.url)
    assert r.returncode == 0, r.stderr
    r = run_uavq(root, "set", "s", "--takeoff-timeout", "0.5", "--command-timeout", "1", "--link-timeout", "1")
    assert r.returncode == 0, r.stderr
    r = run_uavq(root, "train-episode", "s", "--quiet", timeout=50)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 1 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    line = errors[0]
    assert "the takeoff" in line and "the vehicle was last seen armed" in line, line
    assert line.endswith("THE VEHICLE IS NOT CONFIRMED SAFE: watch it, and take over with the RC transmitter or a "
                         "ground station if it is still flying"), line
