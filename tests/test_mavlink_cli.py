"""`uavq` itself over MAVLink, as a user runs it: real CLI subprocesses against real mavsim processes."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time

import pytest

from conftest import run_uavq, subprocess_env, uavq_argv
from mavlink_helpers import SPEEDUP, bounded_fleet
from uavq_cli.session import open_session

pytestmark = pytest.mark.mavlink

TEST_BOUND_S = 180  # a hang guard (SIGALRM), generous under load


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


def uavq(root, *args, timeout=120):
    return run_uavq(root, *args, timeout=timeout)


def init(root, url, firmware_extra=()):
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", url,
             *firmware_extra)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_train_episode_battery_swap_and_preflight_through_the_cli(root, fleet, firmware):
    v1 = fleet.start("--battery-low-after-s", "12", firmware=firmware)
    init(root, v1.url)

    r = uavq(root, "preflight", "s", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ready"] and rep["firmware"] == ("PX4" if firmware == "px4" else "ArduPilot")
    assert rep["ekf"] == "healthy" and rep["ekf_flags"] & 8  # EKF_POS_HORIZ_REL

    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "swap the battery" in errors[0].lower() and "uavq train-episode s" in errors[0]
    assert not v1.final_state()["armed"]
    s = open_session(root, "s")
    k, cell = s.k, s.cell
    s.close()
    assert k >= 1

    # new battery = a new vehicle process somewhere else on the floor; --connect overrides the session's URL
    v2 = fleet.start("--start-n", "0.4", "--start-e", "-0.3", firmware=firmware)
    r = uavq(root, "train-episode", "s", "--quiet", "--connect", v2.url)
    assert r.returncode == 0, r.stderr
    assert f"resuming episode 1 at step {k} from cell {cell[0]},{cell[1]}" in r.stderr
    assert "repositioning" in r.stderr
    s = open_session(root, "s")
    assert len(s.episodes) == 1 and s.episode == 2
    s.close()
    state = v2.final_state()
    assert not state["armed"] and state["d_m"] == 0.0

    r = uavq(root, "status", "s")
    assert r.returncode == 0 and "cell 1,1 at N 0.00 E 0.00" in r.stdout


def test_ctrl_c_lands_and_exits_130(root, fleet):
    v = fleet.start(speedup=10.0)
    init(root, v.url)
    p = subprocess.Popen(uavq_argv("train-episode", "s", "--quiet"), env=subprocess_env(root),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert v.wait_for_event("takeoff_done") is not None
    time.sleep(0.3)  # into the first moves
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted" in err
    state = v.final_state()
    assert not state["armed"] and state["d_m"] == 0.0


def test_preflight_without_a_vehicle_is_one_line(root):
    r = uavq(root, "init", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:9")
    assert r.returncode == 0
    r = uavq(root, "preflight", "s")
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: cannot open MAVLink link tcp:127.0.0.1:9")


def test_preflight_and_training_refuse_an_unaided_ekf(root, fleet):
    v = fleet.start("--ekf-bad", firmware="px4")
    init(root, v.url)
    cfg_path = root / "s" / "config.json"  # mavlink.* settings are edited in the session's config
    cfg = json.loads(cfg_path.read_text())
    cfg["mavlink"]["position_timeout_s"] = 1.0  # the EKF is not going to recover: do not wait 120 s
    cfg_path.write_text(json.dumps(cfg))
    r = uavq(root, "preflight", "s")
    assert r.returncode == 1, r.stderr
    assert "EKF" in r.stdout and "no horizontal position" in r.stdout and "not ready" in r.stdout, r.stdout
    r = uavq(root, "train-episode", "s", "--quiet")
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode != 0 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "no horizontal position" in errors[0] and "mocap" in errors[0], errors[0]
    assert "arm" not in v.names()


def test_preflight_table_and_not_ready_exit(root, fleet):
    v = fleet.start("--battery-pct", "20", firmware="px4")
    init(root, v.url)
    r = uavq(root, "preflight", "s")
    assert r.returncode == 1, r.stderr
    for word in ("PX4 1.15.2", "POSCTL, disarmed", "nearest cell 1,1", "20%", "not ready", "below the 25% minimum"):
        assert word in r.stdout, r.stdout
    assert "armed" not in v.names()


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_learned_on_the_simulator_flown_on_the_drone(root, fleet, firmware):
    """Train a session on the built-in simulator, then fly its greedy policy over MAVLink."""
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2")
    assert r.returncode == 0, r.stderr
    r = uavq(root, "train-episode", "s", "--until-converged", "--quiet")
    assert r.returncode == 0, r.stderr
    v = fleet.start(firmware=firmware)
    r = uavq(root, "fly-policy", "s", "--backend", "mavlink", "--connect", v.url)
    assert r.returncode == 0, (r.stdout, r.stderr)
    state = v.final_state()
    assert not state["armed"] and abs(state["e_m"] - 2.0) < 0.4 and abs(state["n_m"] - 1.0) < 0.4, state


def test_a_serial_link_trains_an_episode(root, fleet):
    """A serial device (here a pseudo-terminal, opened through pyserial like a telemetry radio on
    /dev/ttyUSB0) carries the same training as UDP and TCP."""
    v = fleet.start(transport="serial")
    assert v.url.startswith("/dev/") and v.url.endswith(":57600")
    init(root, v.url)
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"at {v.url}" in r.stderr  # "connected to ArduPilot 4.5.7 at /dev/pts/N:57600 ..."
    s = open_session(root, "s")
    assert len(s.episodes) == 1 and s.total_steps >= 3
    s.close()
    state = v.final_state()
    assert not state["armed"] and state["setpoints"] > 0 and state["bad_setpoints"] == 0


def test_a_missing_serial_device_is_one_line(root):
    r = uavq(root, "init", "s", "--backend", "mavlink", "--connect", "/dev/ttyUSB-uavq-none:57600")
    assert r.returncode == 0
    r = uavq(root, "preflight", "s")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: cannot open MAVLink link /dev/ttyUSB-uavq-none:57600"), lines[0]


def test_an_autopilot_without_set_message_interval_streams_on_request_data_stream(root, fleet):
    """Older ArduPilot answers SET_MESSAGE_INTERVAL with UNSUPPORTED: uavq asks with REQUEST_DATA_STREAM
    at once (no 2 s wait) and trains as usual."""
    v = fleet.start("--legacy-streams")
    init(root, v.url)
    r = uavq(root, "preflight", "s", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["ready"]
    r = uavq(root, "train-episode", "s")  # not --quiet: it drops "still waiting" lines
    assert r.returncode == 0, r.stderr
    assert "still waiting" not in r.stderr
    events = v.events()
    asked = [e for e in events if e["event"] == "data_stream"]
    assert {e["stream"] for e in asked} == {6, 2} and all(e["start"] and e["rate_hz"] >= 10 for e in asked)
    # asked on the refusal, not after the 2 s fallback (40 s of vehicle time at this speed-up)
    refused = [e for e in events if e["event"] == "message_interval_refused"]
    assert refused and asked[0]["t_s"] - refused[0]["t_s"] < 1.0 * SPEEDUP, (refused[0], asked[0])
    state = v.final_state()
    assert not state["armed"] and state["setpoints"] > 0


def test_ctrl_c_during_the_takeoff_exits_130_with_the_next_step_said(root, fleet):
    """A Ctrl-C before the first learning move (the takeoff) is an interruption like one during a move:
    exit 130, one line that says nothing was in flight and how to continue (it used to exit 1 with the
    backend's bare message)."""
    v = fleet.start(speedup=2.0)
    init(root, v.url)
    p = subprocess.Popen(uavq_argv("train-episode", "s", "--quiet"), env=subprocess_env(root),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert v.wait_for_event("takeoff") is not None
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "no learning move was in flight" in errors[0], err
    assert "uavq train-episode s" in errors[0], errors[0]
    state = v.final_state()
    assert not state["armed"]


def test_preflight_wait_says_what_is_pending_and_exits_by_readiness(root, fleet):
    """`preflight --wait` on a vehicle that never gets a position estimate says what it waits for and
    exits 1 at its deadline with the reasons; on a ready vehicle it exits 0. (The wait through a vehicle
    that becomes ready is flown on ArduCopter SITL, which always boots without one: test_sitl.py.)"""
    v = fleet.start("--position-delay-s", "100000")
    init(root, v.url)
    r = uavq(root, "preflight", "s", "--wait", "2")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "not ready" in r.stdout and "no local position estimate" in r.stdout, r.stdout
    assert f"waiting for a heartbeat on {v.url}" in r.stderr and "waiting: no local position estimate" in r.stderr
    v2 = fleet.start()
    r = uavq(root, "preflight", "s", "--wait", "30", "--connect", v2.url)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "ready to fly" in r.stdout


@pytest.mark.parametrize("argv, expected", [
    (["preflight", "s", "--wait"], ["preflight", "s", "--wait", "120"]),
    (["preflight", "--wait", "s"], ["preflight", "--wait", "120", "s"]),
    (["preflight", "s", "--wait", "--json"], ["preflight", "s", "--wait", "120", "--json"]),
    (["preflight", "s", "--wait", "30"], ["preflight", "s", "--wait", "30"]),
    (["train-episode", "s", "--wait"], ["train-episode", "s", "--wait"]),  # only preflight has it
])
def test_a_bare_wait_gets_the_default_deadline(argv, expected):
    from uavq_cli.cli.drone import bare_wait_default

    assert bare_wait_default(argv) == expected


def test_heartbeat_timeout_is_an_option_and_the_wait_is_said(root):
    """No autopilot on the port: the wait is named with its deadline, and --heartbeat-timeout sets it."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    r = uavq(root, "init", "s", "--backend", "mavlink", "--connect", f"udpin:127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    r = uavq(root, "preflight", "s", "--heartbeat-timeout", "0.5")
    assert r.returncode == 1, r.stderr
    assert "waiting for a heartbeat" in r.stderr and "0.5 s" in r.stderr
    assert f"no autopilot HEARTBEAT from udpin:127.0.0.1:{port} within 0.5 s" in r.stderr
    r = uavq(root, "train-episode", "s", "--quiet", "--heartbeat-timeout", "0.5")
    assert r.returncode != 0 and "within 0.5 s" in r.stderr


def test_a_pilot_takeover_says_the_vehicle_is_not_confirmed_safe(root, fleet):
    """The mode switch flipped mid-flight: uavq lets go (it is the pilot's vehicle now), commits nothing
    half flown, exits 1 (not 130: nobody pressed Ctrl-C), and its one error line ends by saying the vehicle
    is not confirmed safe and what to do once it is down."""
    v = fleet.start("--pilot-takeover-after-s", "8", speedup=10.0)
    init(root, v.url)
    r = uavq(root, "train-episode", "s", "--episodes", "5", "--quiet")
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, r.stderr
    line = errors[0]
    assert "a pilot or a failsafe took over" in line and "once the pilot or the failsafe has landed it" in line
    assert line.endswith("THE VEHICLE IS NOT CONFIRMED SAFE: watch it, and take over with the RC transmitter or a "
                         "ground station if it is still flying"), line
    # uavq sent no more commands: no LAND (nor any mode) over the pilot. Once uavq's heartbeat is gone the
    # autopilot's own GCS failsafe may land it later (2 s of wall time here, which a busy machine can take
    # before this line runs): that is the autopilot's call, not uavq's, and says why in its own event
    state = v.final_state()
    events = v.events()
    after = events[[e["event"] for e in events].index("pilot_takeover") + 1:]
    modes = [e["mode"] for e in after if e["event"] == "mode"]
    lands = [e["why"] for e in after if e["event"] == "land"]
    assert (modes, lands) in (([], []), (["LAND"], ["gcs_failsafe"])), (modes, lands)
    assert state["mode"] == ("LAND" if lands else "LOITER"), state["mode"]


def test_a_landed_low_battery_stop_says_nothing_of_safety(root, fleet):
    v = fleet.start("--battery-low-after-s", "8", speedup=10.0)
    init(root, v.url)
    r = uavq(root, "train-episode", "s", "--episodes", "5", "--quiet")
    assert r.returncode == 1, r.stderr
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")][0]
    assert "the vehicle landed" in line and "swap the battery, then run: uavq train-episode s" in line, line
    assert "NOT CONFIRMED SAFE" not in line
    assert not v.final_state()["armed"]


def test_a_3d_session_preflights_and_trains_through_the_cli(root, fleet):
    """A room with altitude levels over MAVLink, as a user runs it: preflight lists the levels and the
    altitude fence, train-episode flies the levels."""
    v = fleet.start(firmware="px4")
    r = uavq(root, "init", "s", "--grid", "2x1x2", "--start", "1,1,1", "--goal", "2,1,2", "--level-spacing", "1",
             "--backend", "mavlink", "--connect", v.url)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "preflight", "s")
    assert r.returncode == 0, (r.stdout, r.stderr)
    text = " ".join(r.stdout.split())  # the table wraps long rows
    assert "2 at 1, 2 m above the floor" in text and "safe floor 0.5 m to 2.5 m" in text, r.stdout
    assert "nearest cell 1,1,1" in text
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    s = open_session(root, "s")
    assert s.episode == 2 and s.cell == (1, 1, 1)
    s.close()
    assert v.final_state()["max_alt_m"] > 1.7


def test_preflight_wait_says_a_pending_mocap_once_not_at_every_tick_of_its_counter(root, fleet):
    """With --mocap and no pose coming, what preflight --wait waits for reads "no pose from mocap … in 1.3 s", a
    counter: a line is said when what is pending changes and every few seconds, not each time the counter moves
    (it printed ~10 lines a second)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free port for the mocap to listen on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # set up for external navigation, so that only the poses are pending (and no unreported parameter is waited on)
    v = fleet.start(*[f for p in ("GPS1_TYPE=0", "VISO_TYPE=1", "EK3_SRC1_POSXY=6", "EK3_SRC1_VELXY=6",
                                  "EK3_SRC1_POSZ=1", "EK3_SRC1_VELZ=6") for f in ("--param", p)])
    init(root, v.url, ("--mocap", f"udp:{port}"))
    r = uavq(root, "preflight", "s", "--wait", "2")
    assert r.returncode == 1, (r.stdout, r.stderr)
    waiting = [ln for ln in r.stderr.splitlines() if ln.startswith("waiting: ")]
    assert waiting and any("no pose from mocap" in ln for ln in waiting), r.stderr
    shapes = {re.sub(r"\d+(\.\d+)?", "#", ln) for ln in waiting}
    assert len(waiting) <= 2 * len(shapes), waiting  # each thing waited for said once, and at most once again
