"""The MAVLink backend against real mavsim processes on 127.0.0.1 (real MAVLink 2 bytes, TCP and UDP).

Each test is bounded: the vehicle runs --speedup times faster than the wall clock, the backend's
timeouts are short (mavlink_helpers.TEST_MAVLINK) and every vehicle is stopped in teardown.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from mavlink_helpers import REPO, bounded_fleet, fly_laps_until_it_fails, room_config
from processes import Background
from uavq_cli.config import build_config
from uavq_cli.errors import BackendError, MoveFailed
from uavq_cli.records import StopReason
from uavq_cli.drone.backend import MavlinkBackend
from uavq_cli.drone.firmware import PX4Offboard, firmware_named
from uavq_cli.drone.link import parse_connect
from uavq_cli.drone.protocol import VELOCITY_ONLY_MASK, landed_state_name, result_name
from uavq_cli.session import create_session, open_for_training, open_session
from uavq_cli.training import TrainingCallback, TrainingInterrupted, train


class Infos(TrainingCallback):
    """Collects the info lines a training run tells."""

    def __init__(self, into: list):
        self.into = into

    def on_info(self, text):
        self.into.append(text)

pytestmark = pytest.mark.mavlink

FIRMWARES = ("ardupilot", "px4")
TEST_BOUND_S = 180  # every test here is cut off (SIGALRM) after this much wall time: a hang guard, generous under load


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


def backend(cfg_dict: dict, url: str) -> MavlinkBackend:
    return MavlinkBackend(build_config(cfg_dict), url)


def session(tmp_path, **mavlink):
    root = tmp_path / "sessions"
    create_session(root, "s", build_config(room_config(**mavlink)))
    return root


def train_until_stopped(root, url: str):
    """One episode of session ``s`` over MAVLink at ``url``, which must end early: the TrainingInterrupted it
    ended with, and the session's step counter at that moment (what it had committed)."""
    with open_for_training(root, "s") as s:
        with pytest.raises(TrainingInterrupted) as ei:
            with MavlinkBackend(s.config, url) as backend:
                train(s, backend, episodes=1)
        return ei.value, s.k


def landed_and_disarmed(vehicle) -> dict:
    state = vehicle.final_state()
    assert not state["armed"], state
    assert state["d_m"] == 0.0, state
    assert state["bad_setpoints"] == 0, state
    return state


# ---------------------------------------------------------------- pure pieces
def test_mode_names_and_urls():
    ardupilot, px4 = firmware_named("ArduPilot"), firmware_named("PX4")
    assert ardupilot.mode_name(4) == "GUIDED" and ardupilot.mode_name(9) == "LAND"
    assert px4.mode_name(PX4Offboard.custom_mode(6)) == "OFFBOARD"
    assert px4.mode_name(PX4Offboard.custom_mode(4, 6)) == "AUTO.LAND"
    # pymavlink (>= 2.4.50) decodes PX4's custom_mode by itself; the two AUTO sub modes it does not name
    # are ours, anything else unknown says its number
    assert [px4.mode_name(PX4Offboard.custom_mode(main, sub)) for main, sub in
            [(3, 0), (4, 2), (4, 3), (4, 4), (4, 5), (4, 1), (4, 9), (4, 12), (0, 0), (42, 0)]] == \
        ["POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "AUTO.RTL", "AUTO.READY", "AUTO.PRECLAND",
         "AUTO.12", "main0", "main42"]
    assert px4.mode_is(PX4Offboard.custom_mode(6) | 0x1234, px4.control_mode) and not px4.mode_is(0, px4.control_mode)
    assert ardupilot.mode_name(17) == "BRAKE" and ardupilot.mode_name(99) == "mode99"
    assert firmware_named("px4") is px4 and firmware_named("ardupilot") is ardupilot
    assert VELOCITY_ONLY_MASK == 0x0DC7  # built from pymavlink's POSITION_TARGET_TYPEMASK_* flags
    assert result_name(1) == "temporarily rejected" and result_name(0) == "accepted"
    assert landed_state_name(1) == "on ground" and landed_state_name(None) is None
    assert parse_connect("tcp:127.0.0.1:5760") == ("tcp:127.0.0.1:5760", 115200)
    assert parse_connect("/dev/ttyACM0:921600") == ("/dev/ttyACM0", 921600)
    assert parse_connect("/dev/ttyUSB0,57600") == ("/dev/ttyUSB0", 57600)


def test_sim_path_does_not_import_pymavlink():
    code = ("import sys, uavq_cli.cli, uavq_cli.backend, uavq_cli.training, uavq_cli.drone.room, uavq_cli.cli.drone;"
            "assert 'pymavlink' not in sys.modules, 'pymavlink imported'")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=30)


def test_mavsim_help_and_sigterm(fleet):
    out = subprocess.run([sys.executable, "-m", "uavq_cli.drone.mavsim", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and "--drop-link-after-s" in out.stdout
    v = fleet.start()
    v.proc.send_signal(signal.SIGTERM)
    assert v.proc.wait(5) == 0
    assert v.names()[-1] == "exit"


# ---------------------------------------------------------------- whole flights
class SchedulingStalls(Background):
    """While the block runs: the longest time this process went unscheduled, in wall seconds. A thread asks to
    sleep 5 ms at a time and keeps the most it overslept: the machine's scheduling (the whole process off its
    cores), which no code of uavq's causes, plus at most a GIL switch interval (5 ms) behind uavq's own thread.
    A pause of uavq's own (a blocking wait or write that stops its stream) leaves this thread running and is
    not counted."""

    TICK_S = 0.005
    JOIN_S = 5.0

    def __init__(self):
        super().__init__()
        self.max_s = 0.0

    def _run(self) -> None:
        before = time.monotonic()
        while not self._stop.wait(self.TICK_S):
            now = time.monotonic()
            self.max_s = max(self.max_s, now - before - self.TICK_S)
            before = now


# The longest gap between two setpoints while flying on them, in the vehicle's time: a setpoint is flown on until
# the next one comes (ArduCopter holds the last velocity up to GUID_TIMEOUT, PX4 up to COM_OF_LOSS_T), so at the
# 1 m/s top speed a 0.3 s gap carries the vehicle 0.3 m, the arrival radius d, past where uavq last put it. uavq's
# stream rides on the position stream (20 Hz: 0.05 s apart). What this process was not scheduled (measured, times
# the speed-up) is added: that gap is the machine's, as a stalled companion computer's would be, not uavq's
# (a loaded 2-core run saw 0.37 s at 4x).
MAX_SETPOINT_GAP_S = 0.3


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_whole_training_episode_over_mavlink(tmp_path, fleet, firmware):
    # at 4x, not mavsim's usual speed-up: the setpoint gaps below are vehicle time, and a busy machine's
    # scheduling stall (20 ms beside another suite) is 0.4 s of vehicle time at 20x but 0.08 s at 4x
    speedup = 4.0
    v = fleet.start(firmware=firmware, speedup=speedup)
    root = session(tmp_path)
    infos = []
    with open_for_training(root, "s") as s, SchedulingStalls() as stalls:
        with MavlinkBackend(s.config, v.url) as b:
            result = train(s, b, episodes=1, callback=Infos(infos))
    assert result.episodes_finished == [1]
    s = open_session(root, "s")
    assert s.episode == 2 and s.total_steps == result.steps >= 3
    s.close()
    state = landed_and_disarmed(v)
    # velocity setpoints at >= 10 Hz of vehicle time while flying on them, and no gap of uavq's own over
    # MAX_SETPOINT_GAP_S (the machine's stalls of this process, measured, aside)
    assert state["setpoints"] >= 10 * state["guided_s"] > 0, state
    assert state["max_setpoint_gap_s"] <= MAX_SETPOINT_GAP_S + speedup * stalls.max_s, (state, stalls.max_s)
    # altitude held near 1 m
    assert state["max_alt_m"] < 1.0 + 0.15, state
    # landed on the goal cell (3, 2): grid x = east 2 m, grid y = north 1 m with heading 90
    assert abs(state["e_m"] - 2.0) < 0.4 and abs(state["n_m"] - 1.0) < 0.4, state
    names = v.names()
    assert "arm" in names and "disarm" in names and "takeoff_aborted" not in names
    if firmware == "ardupilot":
        assert "takeoff" in names  # NAV_TAKEOFF, then GUIDED velocity control
    else:
        assert "takeoff" not in names  # PX4: an OFFBOARD climb
        modes = [e["mode"] for e in v.events() if e["event"] == "mode"]
        assert modes[:1] == ["OFFBOARD"] and "AUTO.LAND" in modes
    assert "setpoint_timeout" not in names and "offboard_lost" not in names
    # uavq's GCS heartbeat kept the autopilot's GCS failsafe quiet; the landing was uavq's
    assert [e["why"] for e in v.events() if e["event"] == "land"] in (["mode"], ["command"])
    assert any(t and "armed" in t for t in infos)


@pytest.mark.parametrize("firmware", ["ardupilot"])  # PX4's cycle: test_mavlink_cli.py
def test_battery_swap_cycle_resumes_the_episode_from_its_cell(tmp_path, fleet, firmware):
    root = session(tmp_path)
    v1 = fleet.start("--battery-low-after-s", "12", firmware=firmware)
    stopped, _ = train_until_stopped(root, v1.url)
    assert stopped.reason == "low_battery"
    assert "battery at" in str(stopped)  # what to do next is the CLI's line (test_mavlink_cli.py)
    landed_and_disarmed(v1)
    assert "land" in v1.names()
    s = open_session(root, "s")
    paused_cell, paused_k, episode = s.cell, s.k, s.episode
    s.close()
    assert episode == 1 and paused_k >= 1
    # a fresh vehicle (new battery, new process) standing on the take-off pad
    v2 = fleet.start("--start-n", "-0.3", "--start-e", "-0.2", firmware=firmware)
    with open_for_training(root, "s") as s:
        first = []

        class First(TrainingCallback):
            def on_step(self, session, record):
                if not first:
                    first.append(record)

        with MavlinkBackend(s.config, v2.url) as backend:
            result = train(s, backend, episodes=1, callback=First())
    assert result.episodes_finished == [1]
    assert first[0].episode == 1 and first[0].k == paused_k and first[0].s == paused_cell
    landed_and_disarmed(v2)


def test_no_land_leaves_it_hovering_and_the_next_command_takes_over(tmp_path, fleet):
    v = fleet.start("--gcs-timeout-s", "1000", firmware="px4")  # as if a second GCS kept its heartbeat up
    cfg = room_config()
    b = backend(cfg, v.url)
    b.begin((1, 1), None)
    b.fly_move((2, 1), (1, 0))
    b.end(land=False)
    b.close()
    b2 = backend(cfg, v.url)
    infos = []
    b2.begin((2, 1), None, infos.append)
    assert any("taking over" in i for i in infos), infos
    b2.fly_move((3, 1), (1, 1))
    b2.end(land=True)
    b2.close()
    names = v.names()
    assert names.count("arm") == 1 and "AUTO.LOITER" in [e.get("mode") for e in v.events()]
    landed_and_disarmed(v)


def test_udp_link_and_preflight_report(fleet):
    v = fleet.start("--battery-pct", "80", transport="udp")
    b = backend(room_config(), v.url)
    try:
        rep = b.preflight()
    finally:
        b.close()
    assert rep.firmware == "ArduPilot" and rep.version == "4.5.7" and rep.mode == "STABILIZE"
    assert rep.armed is False and rep.battery_pct == 80 and rep.nearest_cell == [1, 1]
    assert rep.ready is True, rep.problems
    assert "armed" not in v.names()


def test_udpin_with_the_vehicle_sending_to_us(fleet):
    """The usual field set-up: a radio or router pushes MAVLink to the GCS's udpin port."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    b = backend(room_config(), f"udpin:127.0.0.1:{port}")
    v = fleet.start(send_to_port=port, firmware="px4")
    assert v.url == f"udpin:127.0.0.1:{port}"
    b.begin((1, 1), None)
    b.fly_move((1, 2), (1, 0))
    b.end()
    b.close()
    landed_and_disarmed(v)


def test_vehicle_clock_drives_the_pid(fleet):
    """The same move takes the same vehicle time whatever the speed-up. (8x and 16x: at 30x a 20 Hz control
    loop needs 600 ticks a second of wall time, which a loaded 2-core machine running two SITLs beside it
    once did not give it: 3.2 s against 5.5 s.)"""
    times = []
    for speedup in (8.0, 16.0):
        v = fleet.start(speedup=speedup)
        b = backend(room_config(), v.url)
        b.begin((1, 1), None)
        times.append(b.fly_move((2, 1), (1, 0)).flight_time_s)
        b.end()
        b.close()
    assert abs(times[0] - times[1]) < 0.25 * times[0], times


# ---------------------------------------------------------------- faults
@pytest.mark.parametrize("firmware", FIRMWARES)
def test_fence_breach_lands_and_commits_nothing(tmp_path, fleet, firmware):
    root = session(tmp_path)
    v = fleet.start("--drift-after-s", "8", "--drift-mps", "3", firmware=firmware)
    stopped, k_committed = train_until_stopped(root, v.url)
    assert stopped.reason == "fence" and "geofence" in str(stopped)
    s = open_session(root, "s")
    assert s.k == k_committed and s.total_steps == k_committed
    s.close()
    # uavq itself commanded the landing (LAND mode / NAV_LAND), not a failsafe
    assert [e["why"] for e in v.events() if e["event"] == "land"] in (["mode"], ["command"])
    state = v.final_state()
    assert not state["armed"] and state["d_m"] == 0.0


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_vehicle_that_stops_moving_far_from_its_target_ends_the_move_at_once_and_lands(tmp_path, fleet, firmware):
    """mavsim --snag-after-s: 8 s after arming (in the episode's second or third move) the vehicle stops moving
    over the ground while its autopilot still says it flies, as PX4 SIH did standing on its floor under a height
    estimate that read high. uavq ends that move (or the next one) after drones.moves.STILL_S of stillness, not at
    the 30 s move timeout, says why in one line and lands; nothing half-flown is committed."""
    from uavq_cli.drone.moves import STILL_S

    root = session(tmp_path)
    v = fleet.start("--snag-after-s", "8", firmware=firmware)
    stopped, k_committed = train_until_stopped(root, v.url)
    said = str(stopped)
    assert stopped.reason == "timeout" and "the vehicle has not moved 0.1 m in" in said, said
    assert "stands on the floor" in said and "not committed" in said, said
    s = open_session(root, "s")
    assert s.k == k_committed and s.total_steps == k_committed
    s.close()
    events = v.events()
    snagged = next(e["t_s"] for e in events if e["event"] == "snagged")
    landed = next(e["t_s"] for e in events if e["event"] == "land" and e["t_s"] > snagged)
    assert landed - snagged < 2 * STILL_S + 4.0, (snagged, landed)  # at most a move's arrival, then STILL_S
    state = v.final_state()
    assert not state["armed"] and state["d_m"] == 0.0


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_link_drop_mid_move_abandons_it_and_the_failsafe_lands(tmp_path, fleet, firmware):
    root = session(tmp_path)
    v = fleet.start("--drop-link-after-s", "10", firmware=firmware, transport="udp")
    stopped, k_before = train_until_stopped(root, v.url)
    # abandoned as a lost link (within link_timeout_s of silence), not waited out as a move timeout
    assert stopped.reason == "link_lost" and "not committed" in str(stopped)
    s = open_session(root, "s")
    assert s.k == k_before
    s.close()
    # the autopilot's own failsafe lands it: ArduCopter's GCS failsafe; on PX4 its offboard-loss failsafe
    # (COM_OF_LOSS_T, 1 s without setpoints) comes before the GCS link loss, as on PX4 SITL
    assert v.wait_for_event("disarm") is not None
    first = {"ardupilot": "gcs_failsafe", "px4": "offboard_lost"}[firmware]
    assert [e["why"] for e in v.events() if e["event"] == "land"] == [first]


def test_vehicle_process_killed_mid_move_is_a_lost_link(fleet):
    v = fleet.start()
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    ctrl_c_in_flight(b, v.kill)
    with pytest.raises(MoveFailed) as ei:
        b.fly_move((2, 1), (1, 0))
    b.close()
    assert ei.value.reason == "link_lost" and not ei.value.safe


def ctrl_c_in_flight(b, act, samples: int = 3) -> None:
    """Run ``act`` (a real signal, a kill) from inside ``b``'s first move, on its ``samples``-th control sample:
    the event happens mid-move by construction, not by a timer racing the move (a timer once fired between two
    moves on a loaded machine: "interrupted between moves")."""
    real = b.moves.check_flight
    seen = [0]

    def check_flight(*args):
        real(*args)
        seen[0] += 1
        if seen[0] == samples:
            act()

    b.moves.check_flight = check_flight


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_ctrl_c_mid_move_lands_and_commits_nothing(tmp_path, fleet, firmware):
    root = session(tmp_path)
    v = fleet.start(firmware=firmware)
    with open_for_training(root, "s") as s:
        b = MavlinkBackend(s.config, v.url)
        b.begin(s.cell, None)
        ctrl_c_in_flight(b, lambda: os.kill(os.getpid(), signal.SIGINT))
        with pytest.raises(TrainingInterrupted) as ei, b:
            train(s, b, episodes=1)
        k_before = s.k
    assert ei.value.reason == "interrupted"
    assert "landed" in str(ei.value)
    s = open_session(root, "s")
    assert s.k == k_before
    s.close()
    landed_and_disarmed(v)


def test_refused_arm_is_a_clear_error_with_the_prearm_text(fleet):
    v = fleet.start("--refuse-arm", "Throttle too high")
    b = backend(room_config(prearm_timeout_s=0.5), v.url)
    infos = []
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None, infos.append)
    b.close()
    assert "arming refused" in str(ei.value) and "PreArm: Throttle too high" in str(ei.value)
    assert any("PreArm" in i for i in infos)
    assert "arm" not in v.names()


@pytest.mark.parametrize("flag,what", [("--refuse-mode", "mode change to GUIDED"),
                                       ("--refuse-takeoff", "takeoff refused")])
def test_refused_mode_or_takeoff_is_a_clear_error(fleet, flag, what):
    v = fleet.start(flag)
    b = backend(room_config(), v.url)
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None)
    b.close()
    assert what in str(ei.value)
    assert not v.final_state()["armed"]


def test_low_battery_at_preflight_refuses_to_fly(fleet):
    v = fleet.start("--battery-pct", "20")
    b = backend(room_config(), v.url)
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None)
    b.close()
    assert "20% is below the 25% minimum" in str(ei.value)
    assert "arm" not in v.names()


def test_no_heartbeat_names_the_address():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))  # a port nobody answers on
        url = f"udpout:127.0.0.1:{sock.getsockname()[1]}"
        b = backend(room_config(heartbeat_timeout_s=0.5), url)
        with pytest.raises(BackendError) as ei:
            b.begin((1, 1), None)
        b.close()
    assert f"no autopilot HEARTBEAT from {url} within 0.5 s" in str(ei.value)


def test_position_estimate_wait_reports_and_times_out(fleet):
    v = fleet.start("--position-delay-s", "1000", speedup=1.0)
    b = backend(room_config(position_timeout_s=1.0), v.url)
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None)
    b.close()
    assert "local position estimate" in str(ei.value)


# ---------------------------------------------------------------- more faults and paths
def test_pilot_takeover_stops_uavq_without_commanding_anything(fleet):
    v = fleet.start("--pilot-takeover-after-s", "6")
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    ei = fly_laps_until_it_fails(b)
    b.close()
    assert ei.value.reason == StopReason.TAKEN_OVER and "LOITER" in str(ei.value) and not ei.value.safe
    names = v.names()
    assert "pilot_takeover" in names and "land" not in names  # uavq respected the pilot
    state = v.final_state()
    assert state["mode"] == "LOITER" and state["armed"]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_lost_position_estimate_lands(fleet, firmware):
    """LOCAL_POSITION_NED stops while the link is up, and the estimator's next report says it has no
    position: whichever uavq notices first, the reason is the same (the test used to race the two)."""
    v = fleet.start("--position-lost-after-s", "6", firmware=firmware)
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    ei = fly_laps_until_it_fails(b)
    b.close()
    assert ei.value.reason == "position_lost", ei.value
    assert "position estimate lost" in str(ei.value) or "no horizontal position" in str(ei.value), ei.value
    assert "land" in v.names()
    assert not v.final_state()["armed"]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_an_ekf_without_position_aiding_mid_flight_lands(fleet, firmware):
    """LOCAL_POSITION_NED keeps coming, but the estimator says it is no longer aided (constant-position
    mode): the position is meaningless, so the move is abandoned and the vehicle landed."""
    v = fleet.start("--ekf-bad-after-s", "6", firmware=firmware)
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    ei = fly_laps_until_it_fails(b)
    b.close()
    assert ei.value.reason == "position_lost" and EKF_LOST_WORDS[firmware] in str(ei.value), ei.value
    assert ei.value.safe and "landed" in str(ei.value)
    names = v.names()
    assert "ekf_bad" in names and "land" in names[names.index("ekf_bad"):]
    assert not v.final_state()["armed"]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_an_unhealthy_ekf_is_refused_before_arming(fleet, firmware):
    v = fleet.start("--ekf-bad", firmware=firmware)
    b = backend(room_config(position_timeout_s=1.0), v.url)  # it is not going to recover: do not wait long
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None)
    b.close()
    assert str(ei.value).startswith("preflight: the EKF"), ei.value
    assert EKF_LOST_WORDS[firmware] in str(ei.value), ei.value
    assert "arm" not in v.names()


def test_an_ekf_still_reconverging_is_waited_for_before_arming(fleet):
    """Healthy flags but high velocity/position variances (ArduPilot's EKF3 after a gap in its position
    source: "EKF variance", a lane switch): uavq says so and arms only once they have come down."""
    v = fleet.start("--ekf-variance-until-s", "6")
    info: list[str] = []
    b = backend(room_config(), v.url)
    b.begin((1, 1), None, info.append)
    b.end(land=True)
    b.close()
    arm = next(e for e in v.events() if e["event"] == "arm")
    assert arm["t_s"] >= 6.0, arm
    assert any("waiting for the EKF's variance (0.90) to come below 0.5" in m for m in info), info


def test_an_ekf_whose_variances_stay_high_is_refused_before_arming(fleet):
    v = fleet.start("--ekf-variance-until-s", "1e9")
    b = backend(room_config(position_timeout_s=1.0), v.url)
    rep = b.preflight()  # uavq preflight says what the takeoff would wait for
    assert not rep.ready and rep.ekf.startswith("the EKF's velocity/position variance is 0.90"), rep
    with pytest.raises(BackendError) as ei:
        b.begin((1, 1), None)
    b.close()
    assert str(ei.value).startswith("preflight: the EKF's velocity/position variance is 0.90, above 0.5"), ei.value
    assert "arm" not in v.names()


# how each firmware's estimator says it has no position: ArduPilot with CONST_POS_MODE, PX4 (which sets
# that bit whenever the vehicle is at rest) by the missing horizontal-position bits
EKF_LOST_WORDS = {"ardupilot": "constant-position mode", "px4": "no horizontal position"}


@pytest.mark.parametrize("flags, firmware, problem", [
    (0x033F, "ArduPilot", None),                       # ArduCopter SITL, ready
    (0x00A7, "ArduPilot", "constant-position mode"),   # ArduCopter SITL before the GPS / EKF origin
    (0x03FF, "ArduPilot", "constant-position mode"),   # on ArduPilot the bit always means no aiding
    (0x03FF, "PX4", None),                             # PX4 SITL at rest on the ground: a good position
    (0x037F, "PX4", None),                             # PX4 in flight
    (0x00A7, "PX4", "no horizontal position"),         # PX4 without position aiding
    (0x0BFF, "PX4", "accelerometer error"),
    (None, "PX4", None),                               # never reported
])
def test_each_firmware_s_ekf_flags_read_as_that_firmware_means_them(flags, firmware, problem):
    said = firmware_named(firmware).ekf_problem(flags)
    assert (said is None) if problem is None else (problem in said), said


def test_a_px4_vehicle_at_rest_with_a_drifted_barometer_flies_from_where_it_stands(fleet):
    """PX4 SITL on the ground: ESTIMATOR_STATUS 0x03ff (CONST_POS_MODE while at rest) and local z 0.5 m
    below the origin's level. uavq takes the floor as where the vehicle stands and flies 1 m above it."""
    v = fleet.start("--ground-down-m", "0.5", firmware="px4")
    said = []
    b = backend(room_config(), v.url)
    rep = b.preflight()
    assert rep.ready, rep.problems
    assert rep.ekf == "healthy" and rep.ekf_flags & 0x80, rep  # CONST_POS_MODE set, and healthy
    assert rep.room["floor_down_m"] == pytest.approx(0.5, abs=0.05), rep.room
    b.begin((1, 1), None, said.append)
    b.fly_move((2, 1), (1, 0))
    assert b.tel.ned_m[2] == pytest.approx(0.5 - 1.0, abs=0.25), b.tel.ned_m  # 1 m above the floor
    b.end()
    b.close()
    assert any("the floor is where the vehicle stands" in s for s in said), said
    assert v.final_state()["max_alt_m"] == pytest.approx(1.0, abs=0.3)  # in truth, 1 m above the floor


def test_an_autopilot_without_estimator_reports_flies_on_local_position(fleet):
    v = fleet.start("--no-ekf-report")
    said = []
    b = backend(room_config(), v.url)
    b.begin((1, 1), None, said.append)
    move = b.fly_move((2, 1), (1, 0))
    x, y = b.live_position_m  # the live view's position: the latest LOCAL_POSITION_NED in grid metres
    assert abs(x - 1.0) < 0.35 and abs(y) < 0.35 and abs(x - move.end_pos_m[0]) < 0.2, (x, y, move.end_pos_m)
    b.end()
    b.close()
    assert any("no EKF status report" in s for s in said), said
    assert not v.final_state()["armed"]


def test_an_autopilot_rebooted_while_uavq_waits_for_its_position_is_waited_for_again(fleet, monkeypatch):
    """A reboot on the ground (a parameter change, a USB replug) makes the autopilot forget every stream
    interval: uavq notices the streams stop, asks again, sees the clock start over, and carries on."""
    import uavq_cli.drone.streams as streams_module

    v = fleet.start("--position-delay-s", "16", "--reboot-at-s", "15", speedup=5.0)
    # at 5x a stream gone for the default 2 s of wall time is 10 s of vehicle time: as long as the uptime
    # before the reboot, which would hide the clock going back. Watch 5x as fast, as at real time.
    monkeypatch.setattr(streams_module, "STREAM_REASK_S", 0.4)
    monkeypatch.setattr(streams_module, "STREAM_WATCH_EVERY_S", 0.2)
    said = []
    b = backend(room_config(position_timeout_s=30.0), v.url)
    b.begin((1, 1), None, said.append)
    b.fly_move((2, 1), (1, 0))
    b.end()
    b.close()
    assert any("stopped arriving: asked for every stream again" in s for s in said), said
    assert any(s.startswith("the autopilot rebooted (its clock went back from") for s in said), said
    names = v.names()
    assert "reboot" in names and "arm" in names[names.index("reboot"):]
    after = names[names.index("reboot"):]
    assert "message_interval" in after  # the streams were asked for again after the reboot
    assert not v.final_state()["armed"]


def test_a_reboot_in_flight_abandons_the_move_and_commits_nothing(tmp_path, fleet):
    root = session(tmp_path)
    v = fleet.start("--reboot-at-s", "12")  # after the takeoff, during the first moves
    stopped, k_before = train_until_stopped(root, v.url)
    assert "reboot" in v.names() and "not committed" in str(stopped)
    assert "disarmed" in str(stopped) and "autopilot reboot" in str(stopped), stopped
    s = open_session(root, "s")
    assert s.k == k_before
    s.close()


def test_a_lost_stream_request_is_sent_again(fleet):
    """The autopilot answered SET_MESSAGE_INTERVAL but the streams never came (a request lost on a lossy
    radio looks the same): uavq asks again instead of waiting out the position timeout."""
    v = fleet.start("--ignore-first-intervals", firmware="px4")  # PX4: no REQUEST_DATA_STREAM fallback either
    b = backend(room_config(position_timeout_s=20.0), v.url)
    said = []
    b.begin((1, 1), None, said.append)  # ready: not a position timeout (it would raise)
    b.close()
    asked = [e for e in v.events() if e["event"] == "message_interval" and e["msg_id"] == 32]
    assert len(asked) >= 2, asked  # LOCAL_POSITION_NED asked for twice or more


def test_ctrl_c_during_takeoff_lands(fleet):
    v = fleet.start(speedup=4.0)
    b = backend(room_config(), v.url)

    def interrupt_when_climbing():
        if v.wait_for_event("takeoff"):
            time.sleep(0.2)
            os.kill(os.getpid(), signal.SIGINT)

    t = threading.Thread(target=interrupt_when_climbing)
    t.start()
    with pytest.raises(MoveFailed) as ei:
        b.begin((1, 1), None)
    t.join()
    b.close()
    assert ei.value.reason == "interrupted" and "landed" in str(ei.value)
    assert not v.final_state()["armed"]


def test_reposition_goes_around_obstacles(fleet):
    cfg = room_config()
    cfg["grid"].update(obstacles=[[2, 1]])  # the path itself: test_grid.py
    v = fleet.start()
    b = backend(cfg, v.url)
    flown = []
    fly_to = b.moves.fly_to
    b.moves.fly_to = lambda cell: (flown.append(cell), fly_to(cell))[1]
    b.begin((1, 1), None)
    b.begin((3, 1), None)  # what the training loop does between episodes
    b.end()
    b.close()
    assert flown == [(1, 1), (1, 2), (2, 2), (3, 2), (3, 1)]
    landed_and_disarmed(v)


def test_long_waits_show_progress(fleet, monkeypatch):
    import uavq_cli.drone.link as link_module

    monkeypatch.setattr(link_module, "PROGRESS_EVERY_S", 0.2)
    v = fleet.start("--position-delay-s", "10", speedup=10.0)
    b = backend(room_config(), v.url)
    infos = []
    b.begin((1, 1), None, infos.append)
    b.end()
    b.close()
    assert any(i.startswith("still waiting for a local position estimate") for i in infos), infos
    landed_and_disarmed(v)


def test_low_battery_voltage_threshold_lands(fleet):
    v = fleet.start("--battery-low-after-s", "6", firmware="px4")
    b = backend(room_config(battery_min_pct=0, battery_min_v=15.0), v.url)
    b.begin((1, 1), None)
    ei = fly_laps_until_it_fails(b)
    b.close()
    assert ei.value.reason == "low_battery" and "V is below the 15 V minimum" in str(ei.value)
    assert ei.value.safe
    landed_and_disarmed(v)


def test_taking_over_a_hovering_vehicle_with_a_low_battery_lands_it(fleet):
    # a second GCS (QGroundControl, Mission Planner) keeps the autopilot's GCS failsafe quiet meanwhile
    v = fleet.start("--battery-low-after-s", "15", "--gcs-timeout-s", "1000")
    cfg = room_config()
    b = backend(cfg, v.url)
    b.begin((1, 1), None)
    b.end(land=False)
    b.close()
    assert v.wait_for_event("battery_low") is not None
    b2 = backend(cfg, v.url)
    with pytest.raises(MoveFailed) as ei:
        b2.begin((1, 1), None)
    b2.close()
    assert ei.value.reason == "low_battery" and "landed" in str(ei.value)
    landed_and_disarmed(v)


def test_no_land_then_no_gcs_the_autopilot_failsafe_lands(fleet):
    v = fleet.start()
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    b.end(land=False)
    b.close()
    assert v.wait_for_event("disarm") is not None
    assert [e["why"] for e in v.events() if e["event"] == "land"] == ["gcs_failsafe"]


def test_moves_stay_on_their_track_when_the_velocity_estimate_is_off(fleet):
    """PX4 SITL's velocity estimate differs from its position's motion by 0.2-0.5 m/s for seconds at a
    time, and PX4 flies the estimate at the setpoint: zero velocity drifted a metre during a takeoff and
    a PD move settled bias/Kp = 0.375 m off its target (outside d). With that error (0.3 m/s sideways
    to the first leg), the takeoff holds its spot and every move arrives inside d, close to its track."""
    v = fleet.start("--velocity-bias", "0.0,0.3", firmware="px4")
    b = backend(room_config(), v.url)
    b.begin((1, 1), None)
    x0, y0 = b.live_position_m
    assert math.hypot(x0, y0) <= 0.3, (x0, y0)
    for target in [(1, 2), (2, 2), (3, 2), (3, 1), (2, 1), (1, 1)]:
        move = b.fly_move(target, (0, 0))
        tx, ty = move.target_m
        assert math.hypot(move.end_pos_m[0] - tx, move.end_pos_m[1] - ty) <= 0.3
        assert move.flight_time_s < 8.0, move.flight_time_s  # a 1 m move: ~3 s; without the fix it times out
        sx, sy = move.trajectory[0][1] / 1000, move.trajectory[0][2] / 1000
        dx, dy = tx - sx, ty - sy
        length = math.hypot(dx, dy)
        cross = max(abs((x / 1000 - sx) * dy - (y / 1000 - sy) * dx) / length for _, x, y in move.trajectory)
        assert cross < 0.25, (target, cross)
    b.end()
    b.close()
    assert not v.final_state()["armed"]


# ---------------------------------------------------------------- rooms with altitude levels (issue 12)
ROOM_3D = {"width": 3, "height": 2, "levels": 2, "start": [1, 1, 1], "goal": [3, 2, 2], "level_spacing_m": 1.0}


def room_config_3d(**mavlink) -> dict:
    from mavlink_helpers import TEST_MAVLINK

    return {"grid": dict(ROOM_3D), "backend": "mavlink", "mavlink": {**TEST_MAVLINK, **mavlink}}


def test_3d_room_in_local_ned_and_its_altitude_fence():
    from uavq_cli.drone import safety
    from uavq_cli.drone.room import room_from_config
    from uavq_cli.drone.setpoints import hold_setpoint, velocity_setpoint
    from uavq_cli.drone.telemetry import Telemetry

    cfg = build_config(room_config_3d())
    room = room_from_config(cfg)
    assert room.cell_to_ned((1, 1, 1)) == (0.0, 0.0, -1.0) and room.cell_to_ned((1, 1, 2)) == (0.0, 0.0, -2.0)
    assert room.ned_to_cell(1.0, 2.0, -2.1) == (3, 2, 2) and room.ned_to_cell(1.0, 2.0) == (3, 2)
    m = cfg.mavlink
    # the vertical velocity is the PID's, clamped to the vertical limit ...
    assert velocity_setpoint(room, room.sample((0.0, 0.0, -1.0)), (0.0, 0.0, 2.0), m)[2] == -m.max_vertical_speed_mps
    # ... and clipped so that a look-ahead of it stays inside the fence: at the top + margin, no climb
    assert velocity_setpoint(room, room.sample((0.0, 0.0, -2.5)), (0.0, 0.0, 0.4), m)[2] == 0.0
    # at the safe floor, no descent; but back up towards the band it may go
    assert velocity_setpoint(room, room.sample((0.0, 0.0, -0.5)), (0.0, 0.0, -0.4), m)[2] == 0.0
    assert velocity_setpoint(room, room.sample((0.0, 0.0, -0.4)), (0.0, 0.0, 0.4), m)[2] < 0.0
    # a hover holds its level's altitude
    assert hold_setpoint(room, (0.0, 0.0, -1.8), (0.0, 0.0, 2.0), m)[2] < 0.0
    assert hold_setpoint(room, (0.0, 0.0, -2.2), (0.0, 0.0, 2.0), m)[2] > 0.0
    # in flight: above the top level + margin or below the safe floor is a fence breach
    tel = Telemetry(armed=True, ned_m=(0.0, 0.0, -2.6))
    with pytest.raises(safety.Fault, match="geofence"):
        safety.check_in_flight(tel, room, m, firmware_named("ardupilot"))
    tel = Telemetry(armed=True, ned_m=(0.0, 0.0, -0.4))
    with pytest.raises(safety.Fault, match="below the safe floor"):
        safety.check_in_flight(tel, room, m, firmware_named("ardupilot"))
    assert safety.level_problems(room, m) == []
    import dataclasses

    assert "below the safe floor" in safety.level_problems(dataclasses.replace(room, safe_floor_m=1.5), m)[0]
    assert "above the ceiling" in safety.level_problems(dataclasses.replace(room, ceiling_m=2.2), m)[0]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_level_change_climbs_and_descends_over_mavlink(fleet, firmware):
    """Up and Down are flown on the vertical velocity setpoint from the PID, arriving inside the sphere of
    radius d around the next level's centre; the heights are the ones the autopilot reports."""
    v = fleet.start(firmware=firmware)
    b = backend(room_config_3d(), v.url)
    b.begin((1, 1, 1), None)
    up = b.fly_move((1, 1, 2), (1, 0))
    heights = [s[3] / 1000.0 for s in up.trajectory]  # LOCAL_POSITION_NED's, as the grid frame's z
    assert abs(heights[0] - 1.0) < 0.25 and max(heights) > 1.7 and len(up.end_pos_m) == 3
    assert math.dist(up.end_pos_m, (0.0, 0.0, 2.0)) <= 0.3
    east = b.fly_move((2, 1, 2), (1, 1))
    assert math.dist(east.end_pos_m, (1.0, 0.0, 2.0)) <= 0.3 and abs(east.end_pos_m[2] - 2.0) < 0.3
    down = b.fly_move((2, 1, 1), (1, 2))
    assert min(s[3] for s in down.trajectory) < 1300 and math.dist(down.end_pos_m, (1.0, 0.0, 1.0)) <= 0.3
    rep = b.preflight()
    assert rep.room["levels"] == 2 and rep.room["level_altitudes_m"] == [1.0, 2.0]
    assert rep.nearest_cell == [2, 1, 1]
    b.end()
    b.close()
    state = landed_and_disarmed(v)
    assert 1.9 < state["max_alt_m"] < 2.0 + 0.5, state  # it climbed to level 2, never out of the fence


def test_whole_3d_training_episode_over_mavlink(tmp_path, fleet):
    v = fleet.start(firmware="ardupilot")
    root = tmp_path / "sessions"
    cfg = room_config_3d()
    cfg["grid"].update(width=2, height=1, goal=[2, 1, 2])
    create_session(root, "s", build_config(cfg))
    with open_for_training(root, "s") as s:
        with MavlinkBackend(s.config, v.url) as backend:
            result = train(s, backend, episodes=1)
    assert result.episodes_finished == [1]
    s = open_session(root, "s")
    steps = list(s.read_steps())
    s.close()
    assert steps[-1].s2 == (2, 1, 2) and all(len(r.vehicle.pos_m) == 3 for r in steps)
    state = landed_and_disarmed(v)
    assert state["max_alt_m"] > 1.7, state


def test_an_upper_case_udpin_url_listens_on_udp_and_hears_a_heartbeat():
    """`UDPIN:…` passes --connect's check; it is opened as the UDP listener it names (before issue 21's one
    grammar, the link handed it to pymavlink as a serial device): real bytes over a real socket."""
    import socket

    from pymavlink.dialects.v20 import common as mav2

    from uavq_cli.drone.protocol import open_connection

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a free port (the grammar refuses 0)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    device, baud = parse_connect(f"UDPIN:127.0.0.1:{port}")
    assert device == f"udpin:127.0.0.1:{port}"
    conn = open_connection(device, baud=baud, source_system=255)
    try:
        assert conn.port.getsockname()[1] == port
        sender = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        packet = sender.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(sender)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            msg = None
            for _ in range(50):  # UDP may drop; each try waits 0.1 s for the datagram
                s.sendto(packet, ("127.0.0.1", port))
                msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
                if msg is not None:
                    break
        assert msg is not None and msg.get_srcSystem() == 1
    finally:
        conn.close()
