"""uavq against the autopilots' own firmware: ArduPilot Copter SITL and PX4 SITL (SIH), through the CLI.

Every test flies the session's shared autopilot of its firmware (tests/sitl.py SharedAutopilots: one boot
per firmware, handed to each test disarmed, landed, in the 3x2 room (or over the origin), with its parameters and mode as
booted, all checked on the vehicle's own link), or boots its own where it needs one (a battery swap, a
kill, boot parameters); every process has its own temporary directory, instance number and ports and is
always stopped. Each test runs the real ``uavq`` command as a user does, and checks the outcome against
what the autopilot itself says on a second MAVLink link: armed or not, and which parameters it runs.
Each firmware's tests are one pytest-xdist group, so they share one worker and its vehicle while the other
firmware flies beside them on another worker.
These decide whether a MAVLink behaviour works; mavsim (test_mavlink*.py) injects the faults SITL cannot.

Skipped, with a reason saying how to point uavq at a build, unless ``UAVQ_ARDUCOPTER_SITL`` /
``UAVQ_PX4_SITL`` are set (``.ci/run`` sets them from ../shared/sitl).
"""

from __future__ import annotations

import csv
import io
import math
import signal
import socket
import statistics
import struct
import subprocess
import time
from contextlib import contextmanager
from typing import Optional

import pytest

from conftest import run_uavq, subprocess_env, uavq_argv
from processes import Background
from sitl import ALTITUDE_M, Autopilot, companion_priority, companion_thread_priority
from uavq_cli.session import open_session

pytestmark = pytest.mark.sitl
# one xdist group per firmware: its tests run in order on one worker, sharing that worker's vehicle
FIRMWARES = [pytest.param(fw, marks=pytest.mark.xdist_group(f"sitl-{fw}")) for fw in ("ardupilot", "px4")]
TEST_BOUND_S = 240  # every test here is cut off (SIGALRM) after this much wall time
RADIUS_M = 0.3


@contextmanager
def bounded(seconds: int):
    def _too_long(signum, frame):
        raise TimeoutError(f"test exceeded {seconds} s")

    old = signal.signal(signal.SIGALRM, _too_long)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture
def autopilots(tmp_path, sitl_pool):
    """``autopilots(firmware)`` → the session's shared vehicle of that firmware, in its checked known
    state (on the ground in the tests' 3x2 room; ``at_origin=True``: over cell 1,1, for a smaller room;
    ``flies=False``: for a test on the ground only, tainted or not, wherever it stands: SharedAutopilots.get);
    ``autopilots(firmware, fresh=True, speedup=None, home=None, **params)`` → a vehicle booted for this test
    (a full battery; those boot parameters; its own clock speed-up; ArduPilot: booted at ``home``,
    LAT,LON,ALT,HEADING), stopped afterwards."""
    made: list[Autopilot] = []

    def start(firmware: str, fresh: bool = False, speedup: Optional[float] = None, home: Optional[str] = None,
              at_origin: bool = False, flies: bool = True, **params) -> Autopilot:
        if not (fresh or params or speedup or home):
            return sitl_pool.get(firmware, at_origin=at_origin, flies=flies)
        workdir = tmp_path / f"fresh-{len(made) + 1}"  # (two fresh vehicles of one firmware: a directory each)
        workdir.mkdir()
        ap = Autopilot(firmware, workdir, params, speedup, home)
        made.append(ap)
        return ap.start()

    with bounded(TEST_BOUND_S):
        try:
            yield start
        finally:
            for ap in made:
                ap.release()


def uavq(root, *args, timeout=180):
    t0 = time.monotonic()
    r = run_uavq(root, *args, timeout=timeout, preexec_fn=companion_priority)
    # whole, in the failed test's captured output: an assertion message shows only the start of a long stderr
    print(f"$ uavq {' '.join(args)}  -> exit {r.returncode} after {time.monotonic() - t0:.1f} s\n{r.stdout}{r.stderr}",
          flush=True)
    return r


def errors_of(r) -> list[str]:
    return [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]


# PX4 SITL's takeoff wanders up to ~0.5 m, and once, on a machine running three test suites at a time, a
# metre (its velocity estimate is off by 0.2-0.5 m/s there: docs/drone.md); these rooms are 2 cells deep,
# so its sessions get a 1 m fence margin, set with `uavq set` as a lab would for its own vehicle
FENCE_MARGIN_M = {"ardupilot": None, "px4": "1.0"}


# The SITL tests fly --move trajectory (the autopilot's own position controller tracks each move: about half
# the PID's time, issue 30) unless what they test is the paper's PID itself: the level change below flies the
# paper's default --move pid end to end on both firmwares. A test's own --move in ``extra`` wins (the last given).
MOVE = ("--move", "trajectory")


def init(root, ap: Autopilot, *extra: str, name: str = "s") -> None:
    r = uavq(root, "init", name, "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", ap.url,
             "--altitude", f"{ALTITUDE_M[ap.firmware]:g}", *MOVE, *extra)
    assert r.returncode == 0, r.stderr
    set_fence(root, ap.firmware, name)


def set_fence(root, firmware: str, name: str = "s") -> None:
    if FENCE_MARGIN_M[firmware]:
        r = uavq(root, "set", name, "--fence-margin", FENCE_MARGIN_M[firmware])
        assert r.returncode == 0, r.stderr


def flown_steps(root) -> list[dict]:
    r = uavq(root, "history", "s")
    assert r.returncode == 0, r.stderr
    return list(csv.DictReader(io.StringIO(r.stdout)))


def assert_every_committed_move_arrived(root) -> int:
    """Every step in the journal is a move that arrived: it ends inside d of its cell's centre (a move
    cut short by a fault, a Ctrl-C or a dead link must not be there). Returns the number of steps."""
    steps = flown_steps(root)
    for st in steps:
        tx, ty = int(st["x2"]) - 1.0, int(st["y2"]) - 1.0  # 1 m cells, cell 1,1 at the origin
        d = math.hypot(float(st["end_x_m"]) - tx, float(st["end_y_m"]) - ty)
        assert d <= RADIUS_M + 1e-9, (st, d)
    return len(steps)


def assert_landed_and_disarmed(ap: Autopilot) -> None:
    link = ap.aux()
    try:
        assert link.wait_disarmed(30.0), "the autopilot still reports ARMED"
    finally:
        link.close()


def wait_for_steps(root, n: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Until the session's journal holds ``n`` committed steps (the training process keeps running)."""
    journal = root / "s" / "journal.jsonl"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if journal.exists() and journal.read_bytes().count(b'"t":"step"') >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"training ended early ({proc.returncode}): {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"no {n} committed steps within {timeout_s:g} s")


def train_then(root, act, steps: int = 2) -> tuple[int, str, str, list[str]]:
    """Start ``uavq train-episode s --episodes 20``, call ``act(p)`` once the journal holds ``steps`` committed
    steps (the vehicle is flying its moves then), and return its exit code, stdout, stderr and ``error:``
    lines (all of it also in the test's captured output, as :func:`uavq` does)."""
    t0 = time.monotonic()
    p = subprocess.Popen(uavq_argv("train-episode", "s", "--episodes", "20", "--quiet"), env=subprocess_env(root),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=companion_priority)
    try:
        wait_for_steps(root, steps, p)
        act(p)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    print(f"$ uavq train-episode s --episodes 20 --quiet (acted on after {steps} steps) -> exit {p.returncode} "
          f"after {time.monotonic() - t0:.1f} s\n{out}{err}", flush=True)
    return p.returncode, out, err, [ln for ln in err.splitlines() if ln.startswith("error:")]


# In the order they share their firmware's vehicle: the level change first (its 1x1 room needs the origin, where a
# boot leaves the vehicle), the ones that boot a fresh one (a battery swap, a kill) next, and last the ones whose
# EKF or parameters cannot be put back.
@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_level_change_really_climbs_and_descends_on_the_autopilot(root, autopilots, firmware):
    """A room with altitude levels on ArduCopter and PX4 SITL (issue 12): one column of two levels 1 m apart, the
    episode starting on the upper level and its goal on the lower. After the takeoff to level 1 the vehicle
    climbs to level 2 (where the first move begins) and the episode ends with a journalled Down move; both
    are checked in the positions the autopilot itself reported (LOCAL_POSITION_NED, as the journal holds
    them), and every committed move ends inside the sphere of radius d around its cell's centre. Flown with the
    paper's --move pid (the default), end to end: the paper's controller stays covered on both firmwares."""
    ap = autopilots(firmware, at_origin=True)  # a 1x1 room: over its one cell
    r = uavq(root, "init", "s", "--grid", "1x1x2", "--start", "1,1,2", "--goal", "1,1,1", "--level-spacing", "1",
             "--ceiling", "3.5", "--backend", "mavlink", "--connect", ap.url)
    assert r.returncode == 0, r.stderr
    set_fence(root, firmware)
    r = uavq(root, "preflight", "s", "--wait", "150")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "2 at 1, 2 m above the floor" in " ".join(r.stdout.split()), r.stdout
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    assert_landed_and_disarmed(ap)
    s = open_session(root, "s")
    steps = list(s.read_steps())
    s.close()
    assert steps and all(len(st.s) == 3 for st in steps)
    for st in steps:  # every committed move arrived, in 3-D
        target = (0.0, 0.0, 1.0 + (st.s2[2] - 1) * 1.0)
        assert math.dist(st.vehicle.pos_m, target) <= RADIUS_M + 1e-9, (st, target)
    first_z_m = steps[0].trajectory[0][3] / 1000.0
    assert abs(first_z_m - 2.0) <= RADIUS_M + 0.1, first_z_m  # it climbed from the takeoff's 1 m to level 2
    down = steps[-1]
    assert down.a == 5 and down.s[2] == 2 and down.s2 == (1, 1, 1) and down.done, down
    zs = [sample[3] / 1000.0 for sample in down.trajectory]
    assert zs[0] > 1.6 and min(zs) <= 1.0 + RADIUS_M and abs(down.vehicle.pos_m[2] - 1.0) <= RADIUS_M, zs


# the paper's PID on these vehicles, 1 m cells: a median move of 3.2 s on ArduCopter SITL, 3.85 s on PX4 (issue 30)
PID_MEDIAN_MOVE_S = {"ardupilot": 3.2, "px4": 3.85}


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_trajectory_moves_are_tracked_by_the_autopilot_and_take_less_time_than_the_pid_s(root, autopilots, firmware):
    """``--move trajectory`` (issue 30): each move streamed as position + velocity + acceleration setpoints that the
    autopilot's own position controller tracks. One episode of the 3x2 room: every committed move ends inside d
    of its cell's centre in the positions the autopilot reported; the moves to another cell take a median of
    vehicle time (the journal's, from LOCAL_POSITION_NED's time_boot_ms) under the paper's PID's on that vehicle."""
    ap = autopilots(firmware)
    init(root, ap, "--move", "trajectory", "--seed", "3")
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    assert_landed_and_disarmed(ap)
    assert assert_every_committed_move_arrived(root) >= 3
    s = open_session(root, "s")
    times_s = sorted(st.flight_s for st in s.read_steps() if st.s2 != st.s)  # a bump into a wall flies nowhere
    s.close()
    assert len(times_s) >= 3
    median_s, p90_s = statistics.median(times_s), times_s[min(len(times_s) - 1, int(0.9 * len(times_s)))]
    print(f"{firmware} --move trajectory: {len(times_s)} moves to another cell, vehicle time median {median_s:.2f} s, "
          f"p90 {p90_s:.2f} s, max {times_s[-1]:.2f} s: {[round(t, 2) for t in times_s]}", flush=True)
    # Faster than the paper's PID on that vehicle, always (about half its time). Issue 30's target itself (median
    # <= 1.6 s, p90 <= 2.0 s) is a speed target: it is measured by `make sitl-fit` (docs/sitl-fit.md), not asserted
    # here. The SITL clock runs 10x (ArduCopter) and 4x (PX4) the wall's, so a loaded machine that runs uavq's loop
    # late adds vehicle time to every move: a quiet ArduCopter's median is 1.50-1.55 s, a loaded CI run's was 1.601.
    assert median_s < PID_MEDIAN_MOVE_S[firmware], times_s


# ArduCopter only: what is tested here is uavq's (the session's backend and URL overridden for one flight,
# preflight's default deadline); PX4 flies a learned policy in the indoor journey (tests/test_sitl_mocap.py),
# and mavsim as PX4 flies this very path (tests/test_mavlink_cli.py). The PX4 lane is the suite's longest.
@pytest.mark.parametrize("firmware", FIRMWARES[:1])
def test_a_session_trained_on_the_simulator_flies_its_policy_on_the_autopilot(root, autopilots, firmware):
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", *MOVE)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "train-episode", "s", "--until-converged", "--quiet")
    assert r.returncode == 0, r.stderr
    set_fence(root, firmware)
    ap = autopilots(firmware)
    r = uavq(root, "preflight", "s", "--connect", ap.url, "--wait")  # a bare --wait: the default deadline
    assert r.returncode == 0, (r.stdout, r.stderr)
    r = uavq(root, "fly-policy", "s", "--backend", "mavlink", "--connect", ap.url)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "3 steps (shortest 3) — optimal" in r.stdout, r.stdout
    assert_landed_and_disarmed(ap)


@pytest.mark.parametrize("firmware", FIRMWARES[:1])  # ArduCopter (issue 22)
def test_an_outside_agent_flies_a_whole_episode_through_the_gymnasium_environment(root, autopilots, firmware):
    """An outside agent, written against the Gymnasium API alone, flies a whole episode of uavq/Room-v0 on
    ArduCopter SITL (issue 22): reset takes off and flies to the start, each step is a PID move flown on the
    autopilot and journalled into a session, the goal terminates the episode with +100, close lands. The
    autopilot's own link then says disarmed, and every journalled move ended inside d of its cell."""
    gym = pytest.importorskip("gymnasium")
    import uavq_cli.env  # noqa: F401
    from sitl import SITL_WAITS

    ap = autopilots(firmware)
    cfg = {"grid": {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2]},
           "flight": {"move": MOVE[1]}, "mavlink": {"connect": ap.url, **SITL_WAITS}}
    env = gym.make("uavq/Room-v0", config=cfg, flight="mavlink", connect=ap.url, session=(root, "s"))
    try:
        obs, info = env.reset()
        assert info["cell"] == (1, 1)
        for action, cell in ((3, (2, 1)), (3, (3, 1)), (0, (3, 2))):  # East, East, North: the shortest path
            obs, reward, terminated, truncated, info = env.step(action)
            assert info["cell"] == cell and info["flight_s"] > 0.0, info
        assert (reward, terminated, truncated) == (100.0, True, False)
        print("\n".join(env.unwrapped.info_lines))
    finally:
        env.close()
    assert_landed_and_disarmed(ap)
    assert assert_every_committed_move_arrived(root) == 3
    with open_session(root, "s") as s:
        assert [e.steps for e in s.episodes] == [3]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_ctrl_c_in_flight_lands_disarms_and_commits_nothing_half_flown(root, autopilots, firmware):
    ap = autopilots(firmware)
    init(root, ap)
    code, out, err, errors = train_then(root, lambda p: p.send_signal(signal.SIGINT))
    assert code == 130, (out, err)
    assert len(errors) == 1 and "interrupted" in errors[0], err
    assert_landed_and_disarmed(ap)
    assert assert_every_committed_move_arrived(root) >= 2


# ArduCopter only: on PX4 each behaviour here is another test's, for a 35 s shorter PX4 lane (the suite's critical
# path): preflight --wait to ready on PX4 1.16, tests/test_sitl_battery.py; a fresh PX4 resuming the episode at its
# cell and finishing it, test_a_link_lost_mid_flight...; --max-steps' stop is uavq's own, not the firmware's
@pytest.mark.parametrize("firmware", FIRMWARES[:1])
def test_preflight_waits_then_trains_and_a_battery_swap_resumes_the_episode(root, autopilots, firmware):
    """A battery swap on a real autopilot with GPS: ``preflight --wait`` until the EKF and pre-arm checks
    are ready, a battery's worth of steps, a fresh vehicle (new process: new battery, same field) resuming
    the same episode at the same cell and finishing it. Training on to a converged policy and flying it
    on the autopilot is the indoor journey's (tests/test_sitl_mocap.py, both firmwares); a policy learned
    on the simulator and flown here is test_a_session_trained_on_the_simulator_flies_its_policy..."""
    ap = autopilots(firmware)
    # seed 7: the first episode is the shortest path's 3 moves (the default seed's flies 6), 2 before the swap
    init(root, ap, "--planning", "dyna", "--epsilon", "0.1", "--seed", "7")
    r = uavq(root, "preflight", "s", "--wait", "150")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "ready to fly" in r.stdout and f"waiting for a heartbeat on {ap.url}" in r.stderr, r.stderr
    assert ("ArduPilot 4.7" if firmware == "ardupilot" else "PX4 1.16") in r.stdout, r.stdout

    r = uavq(root, "train-episode", "s", "--max-steps", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "stopped after 2 steps (--max-steps)" in r.stderr + r.stdout, (r.stdout, r.stderr)
    assert_landed_and_disarmed(ap)
    s = open_session(root, "s")
    k, cell = s.k, s.cell
    s.close()
    assert k == 2  # the shortest path of this room is 3 moves: the episode is still open

    ap.stop()  # the battery swap: this vehicle is gone, a fresh one boots on the same field
    ap.start()
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"resuming episode 1 at step {k} from cell {cell[0]},{cell[1]}" in r.stderr, r.stderr
    s = open_session(root, "s")
    assert len(s.episodes) == 1 and s.episodes[0].steps >= 3 and s.episode == 2
    s.close()
    assert_landed_and_disarmed(ap)
    assert_every_committed_move_arrived(root)


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_link_lost_mid_flight_ends_non_zero_and_a_fresh_vehicle_resumes(root, autopilots, firmware):
    """The autopilot process is killed while uavq flies (a dead battery or a lost link, as the ground
    sees it): uavq ends non-zero with one line, commits nothing of the move in flight, and the next
    train-episode on a fresh vehicle resumes from the last committed cell and finishes the episode."""
    ap = autopilots(firmware)
    init(root, ap)
    code, out, err, errors = train_then(root, lambda p: ap.kill())
    assert code not in (0, None), (out, err)
    assert len(errors) == 1 and "Traceback" not in err, err
    assert "link" in errors[0] and "not committed" in errors[0], errors[0]
    steps = assert_every_committed_move_arrived(root)
    s = open_session(root, "s")
    episode, k, cell = s.episode, s.k, s.cell
    s.close()

    ap.start()
    r = uavq(root, "train-episode", "s", "--quiet")
    assert r.returncode == 0, r.stderr
    if k:
        assert f"resuming episode {episode} at step {k} from cell {cell[0]},{cell[1]}" in r.stderr, r.stderr
    assert assert_every_committed_move_arrived(root) > steps
    with open_session(root, "s") as s:  # the resumed episode is finished: its steps are the ones before and after
        assert [e.episode for e in s.episodes] == [episode] and s.episode == episode + 1, s.episodes
        assert s.episodes[0].steps == s.total_steps, (s.episodes, s.total_steps)
    assert_landed_and_disarmed(ap)


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_the_autopilot_s_own_battery_monitor_lands_the_vehicle_with_nothing_uncommitted(root, autopilots, firmware):
    """The autopilot's battery drains with flight (ArduCopter's monitor on a small simulated pack; PX4's
    battery simulator draining fast): uavq lands at the session's minimum and pauses the episode."""
    if firmware == "ardupilot":
        ap = autopilots(firmware, BATT_CAPACITY=600)  # the monitor counts 600 mAh: 1/5.5 of its 3300 mAh pack
    else:
        # the shared vehicle: PX4 SIH's simulated battery is full again whenever it is disarmed (100 % read after
        # every landing: tests/test_sitl_battery.py), so no boot of a second PX4 beside it is needed for a full one
        ap = autopilots(firmware)
        link = ap.aux()
        link.set_param("SIM_BAT_MIN_PCT", 5)
        link.set_param("SIM_BAT_DRAIN", 24)  # full to empty in 24 s of vehicle time: the 25 % minimum after 18 s
        link.close()
    init(root, ap)
    r = uavq(root, "train-episode", "s", "--episodes", "50", "--quiet")
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = errors_of(r)
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "battery" in errors[0] and "swap the battery" in errors[0].lower(), errors[0]
    assert_landed_and_disarmed(ap)
    steps = assert_every_committed_move_arrived(root)
    assert steps >= 1
    r = uavq(root, "status", "s")
    assert r.returncode == 0, r.stderr


# a position estimate that jumps 10 m mid-flight: ArduPilot's simulated GPS glitch (degrees of latitude),
# PX4's GPS antenna offset (body x, m), both set over MAVLink while uavq flies
POSITION_JUMP = {"ardupilot": ("SIM_GPS1_GLTCH_X", 0.0001), "px4": ("EKF2_GPS_POS_X", 10.0)}


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_the_geofence_lands_a_vehicle_whose_position_leaves_the_room(root, autopilots, firmware):
    """The position estimate jumps 10 m mid-flight. PX4's EKF2 follows the shifted antenna at once: the
    geofence lands the vehicle. ArduCopter's EKF3 either fuses the glitched GPS (the estimate leaves the
    room: the geofence) or first reports the glitch and drops its horizontal position (flags 0x8027:
    uavq lands for the lost estimate) — which of the two comes first is the EKF's, so either is right,
    as long as the vehicle lands and nothing half-flown is committed."""
    ap = autopilots(firmware)
    ap.taint("the geofence test jumped its position estimate")  # its EKF cannot be put back: reboot after
    init(root, ap)

    def jump(p):
        link = ap.aux()
        try:
            link.set_param(*POSITION_JUMP[firmware])
        finally:
            link.close()

    code, out, err, errors = train_then(root, jump)
    assert code == 1, (out, err)
    assert len(errors) == 1 and "Traceback" not in err, err
    assert "the vehicle landed" in errors[0], errors[0]
    if firmware == "px4" or "geofence" in errors[0]:
        assert "geofence: the vehicle is at grid" in errors[0], errors[0]
        assert "check the vehicle and the fence, then run: uavq train-episode s" in errors[0], errors[0]
    else:
        assert "position estimate lost: the EKF has no horizontal position estimate" in errors[0], errors[0]
    assert_landed_and_disarmed(ap)
    assert assert_every_committed_move_arrived(root) >= 2


class StillPoses(Background):
    """A mocap source on a free UDP port: the one-line format, 50 poses a second of a body standing still at
    the room's origin, from a thread at the companion's priority. A preflight without ``--wait`` gives the
    mocap up to 3 s to send its first poses (a rate window) and reports as soon as it has them: with nothing
    sent it waits the 3 s out, twice per test here."""

    JOIN_S = 5.0

    def __init__(self):
        super().__init__()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        self.port = probe.getsockname()[1]
        probe.close()  # uavq binds it; the poses go there
        self.source = f"udp:127.0.0.1:{self.port}"

    def _run(self) -> None:
        companion_thread_priority()
        while not self._stop.wait(0.02):
            self._sock.sendto(f"uav {time.monotonic():.4f} 0 0 0 1 0 0 0".encode(), ("127.0.0.1", self.port))

    def _close(self) -> None:
        self._sock.close()


# what a GPS vehicle's external-navigation parameters read, and what `preflight --write-params` makes them
EXTNAV_WRITES = {"ardupilot": {"GPS1_TYPE": (1, 0), "VISO_TYPE": (0, 1), "EK3_SRC1_POSXY": (3, 6),
                               "EK3_SRC1_VELXY": (3, 0), "EK3_SRC1_POSZ": (1, 1), "EK3_SRC1_VELZ": (3, 0)},
                 "px4": {"EKF2_EV_CTRL": (0, 3), "EKF2_HGT_REF": (1, 3), "EKF2_GPS_CTRL": (7, 0)}}


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_preflight_names_the_external_navigation_parameters_and_writes_them_only_when_asked(root, autopilots, firmware):
    """A session with a mocap source on a vehicle set up for GPS: preflight is not ready and names every
    external-navigation parameter that is off, with what to set; it writes nothing. ``--write-params``
    writes those (PX4's integer parameters in their bytewise encoding), reads each back and says to
    reboot; the autopilot's own link then reads the new values. (The vehicle keeps them: it is rebooted
    for the next test.)"""
    ap = autopilots(firmware, flies=False)  # (the geofence test's vehicle, tainted: it only talks to it on the ground)
    ap.taint("uavq wrote its external-navigation parameters")
    with StillPoses() as mocap:  # poses, so that preflight's wait for its first poses ends when they come
        init(root, ap, "--mocap", mocap.source)
        _names_and_writes_the_extnav_params(root, ap, firmware)


def _names_and_writes_the_extnav_params(root, ap: Autopilot, firmware: str) -> None:
    r = uavq(root, "preflight", "s")
    assert r.returncode == 1, (r.stdout, r.stderr)
    verdict = " ".join(r.stdout.split())
    assert "the autopilot is not set up for external navigation" in verdict, verdict
    for name, (now, want) in EXTNAV_WRITES[firmware].items():
        if now != want:
            assert f"{name} is {now}, set {want}" in verdict, (name, verdict)

    def read(link, name):
        raw = link.get_param(name)  # the raw float: PX4 sends its integer parameters bytewise
        return struct.unpack("<i", struct.pack("<f", raw))[0] if firmware == "px4" else raw

    link = ap.aux()
    try:
        assert {name: read(link, name) for name in EXTNAV_WRITES[firmware]} == \
            {name: now for name, (now, _) in EXTNAV_WRITES[firmware].items()}  # preflight wrote nothing
    finally:
        link.close()
    r = uavq(root, "preflight", "s", "--write-params")
    said = " ".join(r.stderr.split())
    assert "reboot the autopilot for them to take effect" in said, said
    link = ap.aux()
    try:
        for name, (now, want) in EXTNAV_WRITES[firmware].items():
            if now != want:
                assert f"{name}: {now} → {want}" in said, (name, said)
            assert read(link, name) == want, name
    finally:
        link.close()
