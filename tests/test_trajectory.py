"""--move trajectory: the profiles stay inside the limits in any number of axes and start where the vehicle
is; the supervisor holds the target when the vehicle falls behind and a move that never arrives still times
out; on the simulator every move arrives inside d, never leaves the room, and takes well under the PID's
time (simulated seconds, a property of the model); init and set take --move and --max-accel as flight
settings, and refuse bad limits with nothing written."""

import json
import math

import numpy as np
import pytest
from conftest import assert_one_line_error, load

from uavq_cli.config import ControllerConfig, FlightConfig, SessionConfig
from uavq_cli.flight import MoveController
from uavq_cli.pid import PID
from uavq_cli.sim import FALL_BEHIND_M, KinematicSim, fly_sim_move
from uavq_cli.trajectory import MinimumJerk, ProfileFollower, Trapezoid, plan_move

CTL = ControllerConfig()


def _dense(profile, n=2000):
    ts = np.linspace(0.0, profile.duration_s * 1.05, n)
    sp = [profile.at(float(t)) for t in ts]
    return (np.array([s[0] for s in sp]), np.array([s[1] for s in sp]), np.array([s[2] for s in sp]))


@pytest.mark.parametrize("kind", [MinimumJerk, Trapezoid])
@pytest.mark.parametrize("p0,v0,target", [
    ((0.0, 0.0), (0.0, 0.0), (1.0, 0.0)),
    ((0.1, -0.05), (0.6, 0.2), (0.0, 1.0)),          # turning: moving along x, the next cell is along y
    ((0.0, 0.0), (-0.5, 0.0), (1.0, 0.0)),          # moving away from the target
    ((0.0, 0.0, 1.0), (0.0, 0.3, 0.0), (0.0, 1.0, 2.0)),  # a room with levels: the same code in 3 axes
])
def test_profiles_start_at_the_vehicle_end_at_rest_on_the_target_and_respect_the_limits(kind, p0, v0, target):
    vmax, amax = 1.0, 2.0
    prof = kind(p0, v0, target, vmax, amax)
    p, v, a = _dense(prof)
    assert p.shape[1] == len(p0)
    np.testing.assert_allclose(p[0], p0, atol=1e-12)
    np.testing.assert_allclose(p[-1], target, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-12)
    if kind is MinimumJerk:  # the whole velocity vector; the trapezoid takes its component along the line
        np.testing.assert_allclose(v[0], v0, atol=1e-12)
    speed, accel = np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)
    assert speed.max() <= max(vmax, math.hypot(*v0)) * 1.01
    assert accel.max() <= amax * 1.01
    # the position is the integral of the velocity (a profile an autopilot can track, not a jump)
    dt = prof.duration_s * 1.05 / (len(p) - 1)
    assert np.abs(np.diff(p, axis=0) - (v[:-1] + v[1:]) / 2 * dt).max() < 1e-3


@pytest.mark.parametrize("p0,v0,a0,target", [
    ((0.0, 0.0), (0.55, 0.0), (-1.8, 0.0), (1.0, 0.0)),           # still braking from the last move, going on
    ((0.1, -0.05), (0.6, 0.2), (-1.5, -0.4), (0.0, 1.0)),         # braking, the next cell along y
    ((0.0, 0.0, 1.0), (0.0, 0.3, 0.1), (0.0, -1.0, 0.5), (0.0, 1.0, 2.0)),  # three axes
])
def test_a_minimum_jerk_move_starts_with_the_vehicle_s_acceleration_and_stays_inside_the_limits(p0, v0, a0, target):
    """A vehicle still braking from its last move: the quintic starts with its position, velocity *and*
    acceleration (no step an autopilot's jerk-limited shaping must undo), and still ends at rest on the target
    inside the limits."""
    vmax, amax = 1.0, 2.0
    prof = plan_move(p0, v0, target, vmax, amax, a0_mps2=a0)
    p, v, a = _dense(prof)
    np.testing.assert_allclose(p[0], p0, atol=1e-12)
    np.testing.assert_allclose(v[0], v0, atol=1e-12)
    np.testing.assert_allclose(a[0], a0, atol=1e-9)
    np.testing.assert_allclose(p[-1], target, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-12)
    assert np.linalg.norm(v, axis=1).max() <= vmax * 1.01
    assert np.linalg.norm(a, axis=1).max() <= amax * 1.01
    dt = prof.duration_s * 1.05 / (len(p) - 1)
    assert np.abs(np.diff(p, axis=0) - (v[:-1] + v[1:]) / 2 * dt).max() < 1e-3
    assert np.abs(np.diff(v, axis=0) - (a[:-1] + a[1:]) / 2 * dt).max() < 1e-3


@pytest.mark.parametrize("a0", [(-0.3, -1.0), (0.0, -2.0)])
def test_a_minimum_jerk_move_never_runs_away_with_a_start_acceleration_the_limits_cannot_absorb(a0):
    """A vehicle arriving fast (1 m/s) and still accelerating away from the next target (PX4 SITL, its velocity
    estimate's change over the last ticks): no quintic through that acceleration stays inside the limits, and
    the slowest one, 23 s long, ran up to 22 m away (the grid's edge clipped it, the move lost 3 s). The move
    starts from the velocity alone instead: it turns back within the limits and stays near its cells."""
    p0, v0, target, vmax, amax = (1.0, 1.96), (-0.32, -0.98), (2.0, 2.0), 1.0, 2.0
    prof = plan_move(p0, v0, target, vmax, amax, a0_mps2=a0)
    p, v, a = _dense(prof)
    np.testing.assert_allclose(p[0], p0, atol=1e-12)
    np.testing.assert_allclose(v[0], v0, atol=1e-12)
    np.testing.assert_allclose(p[-1], target, atol=1e-9)
    assert prof.duration_s < 5.0, prof.duration_s
    assert np.linalg.norm(p - np.array(target), axis=1).max() < 1.5  # from 1.0 m away at the start
    assert np.linalg.norm(v, axis=1).max() <= math.hypot(*v0) * 1.01 and np.linalg.norm(a, axis=1).max() <= amax * 1.01


def test_a_lead_streams_the_profile_ahead_and_a_vehicle_on_the_profile_never_falls_back():
    """``lead_s``: the setpoint is the profile's at t + lead (for an autopilot that lags its setpoint); a vehicle
    exactly on the profile (at t) never falls back although the setpoint runs more than ``behind_m`` ahead of it,
    and a vehicle that never moves falls back once the setpoint is ``behind_m`` + lead × the speed limit on."""
    prof = plan_move((0.0, 0.0), (0.0, 0.0), (2.0, 0.0), 1.5, 3.0)
    lead = 0.6
    on = ProfileFollower(prof, behind_m=0.5, lead_s=lead)
    t, ahead = 0.0, 0.0
    while t < prof.duration_s + 0.5:
        x, y = prof.at(t)[0]
        sp = on.update(2.0 - x, -y, 0.0, 0.05 if t > 0 else 0.0)
        assert on.t_s == pytest.approx(t + lead) and np.allclose(np.array(sp), np.array(prof.at(t + lead)), atol=1e-9)
        ahead = max(ahead, sp[0][0] - x)
        t += 0.05
    assert not on.fell_back and ahead > 0.5
    still = ProfileFollower(prof, behind_m=0.5, lead_s=lead)
    t = 0.0
    while not still.fell_back:
        still.update(2.0, 0.0, 0.0, 0.05 if t > 0 else 0.0)
        t += 0.05
    bound = 0.5 + lead * 1.5
    assert prof.at(t - 0.1 + lead)[0][0] <= bound < prof.at(t - 0.05 + lead)[0][0]


def test_minimum_jerk_is_as_short_as_its_limits_allow():
    """At rest over 1 m the quintic's duration is the larger of its speed bound (1.875·D/v) and its
    acceleration bound (√(5.77·D/a)), to the 1 % step it searches with."""
    for vmax, amax in ((1.0, 2.0), (3.0, 1.0)):
        bound = max(1.875 / vmax, math.sqrt(10 / math.sqrt(3) / amax))
        d = MinimumJerk((0.0, 0.0), (0.0, 0.0), (1.0, 0.0), vmax, amax).duration_s
        assert bound * 0.999 <= d <= bound * 1.011
    assert Trapezoid((0.0, 0.0), (0.0, 0.0), (1.0, 0.0), 1.0, 2.0).duration_s == pytest.approx(1.5)


def test_a_vehicle_that_falls_behind_holds_the_target_and_a_move_that_never_arrives_times_out():
    prof = plan_move((0.0, 0.0), (0.0, 0.0), (1.0, 0.0), 1.0, 2.0)
    follower = ProfileFollower(prof, behind_m=0.5)
    mc = MoveController(follower, (1.0, 0.0), 0.3, 0.2, timeout_s=5.0)
    t, last = 0.0, None
    with pytest.raises(TimeoutError, match="did not arrive within 5 s"):
        while True:  # the vehicle never moves (a heavy frame, a gust it cannot beat)
            sp = mc.tick(t, 0.0, 0.0)
            if follower.fell_back:
                assert sp == ((1.0, 0.0), (0.0, 0.0), (0.0, 0.0))  # hold the target at rest
            else:
                last = t
            t += 0.05
    # it fell back once the profile was half a metre ahead of the vehicle, not before
    p_at_fallback = prof.at(last + 0.05)[0][0]
    assert follower.fell_back and prof.at(last)[0][0] <= 0.5 < p_at_fallback


def _walk(n, move, seed=0, levels=False, gust=0.0, noise=0.0, flight=None):
    """``n`` moves of a seeded random walk over a 5x5 room of 1 m cells (5x5x3 with levels) on the
    simulator, each move chained from where the last one left the vehicle."""
    rng = np.random.default_rng(seed)
    dims = 3 if levels else 2
    size = (5, 5, 3)[:dims]
    cell = (0,) * dims
    sim = KinematicSim(1.5, tuple(float(c) for c in cell))
    pid = PID(CTL.kp, CTL.ki, CTL.kd, CTL.max_speed_mps, CTL.integral_limit_m_s)
    flight = flight or FlightConfig(move=move)
    noisy = rng if gust or noise else None
    moves = []
    for _ in range(n):
        while True:
            axis, step = int(rng.integers(dims)), int(rng.choice((-1, 1)))
            nxt = tuple(c + (step if i == axis else 0) for i, c in enumerate(cell))
            if all(0 <= c < s for c, s in zip(nxt, size)):
                break
        target = tuple(float(c) for c in nxt)
        moves.append(fly_sim_move(sim, pid, target, CTL, 0.0, noisy, gust, noise, flight=flight))
        cell = nxt
    return moves, size


@pytest.mark.parametrize("levels", [False, True])
def test_on_the_simulator_trajectory_moves_arrive_stay_in_the_room_and_take_under_half_the_pid_time(levels):
    traj, size = _walk(150, "trajectory", levels=levels)
    pid, _ = _walk(150, "pid", levels=levels)
    t = np.array([m.flight_time_s for m in traj])
    for m in traj:
        assert math.dist(m.end_pos_m, m.target_m) <= CTL.radius_m  # every move ends inside d
        pts = np.array(m.trajectory)[:, 1:] / 1000.0
        # never outside the room's cells (the fence is half a metre further out)
        assert (pts >= -0.5).all() and (pts <= np.array(size) - 0.5).all()
    median, p90 = np.percentile(t, [50, 90])
    assert median <= 1.6 and p90 <= 2.0, (median, p90)
    assert median < 0.5 * np.median([m.flight_time_s for m in pid])


def test_with_gusts_and_noise_every_move_still_arrives_inside_d_and_never_overshoots_by_d():
    for m in _walk(150, "trajectory", seed=3, gust=0.3, noise=0.02)[0]:
        assert math.dist(m.end_pos_m, m.target_m) <= CTL.radius_m + 0.1  # measured inside d; true within noise
        pts = np.array(m.trajectory)[:, 1:] / 1000.0
        start = pts[0]
        u = (np.array(m.target_m) - start) / np.linalg.norm(np.array(m.target_m) - start)
        assert ((pts - np.array(m.target_m)) @ u).max() < CTL.radius_m


def test_a_harder_acceleration_limit_flies_shorter_moves():
    slow = [m.flight_time_s for m in _walk(60, "trajectory", flight=FlightConfig("trajectory", 1.0))[0]]
    fast = [m.flight_time_s for m in _walk(60, "trajectory", flight=FlightConfig("trajectory", 4.0))[0]]
    assert np.median(fast) < np.median(slow)


def test_the_fall_back_bound_is_beyond_the_arrival_radius():
    assert FALL_BEHIND_M > CTL.radius_m


# --- config and CLI ---

def test_the_paper_default_leaves_no_flight_section_in_config_json_and_a_chosen_one_round_trips():
    assert "flight" not in SessionConfig().model_dump(mode="json")
    cfg = SessionConfig.model_validate({"flight": {"move": "trajectory", "max_accel_mps2": 3.0}})
    assert cfg.model_dump(mode="json")["flight"] == {"move": "trajectory", "max_accel_mps2": 3.0}
    from uavq_cli.config import learning_digest
    assert learning_digest(cfg) == learning_digest(SessionConfig())  # a flight setting: nothing learned


@pytest.mark.parametrize("value,says", [("0", "greater than 0"), ("-1", "greater than 0"), ("nan", "a finite number"),
                                        ("inf", "a finite number"), ("25", "less than or equal to 20")])
def test_init_refuses_an_acceleration_limit_no_multirotor_flies_with_nothing_written(cli, root, value, says):
    assert_one_line_error(cli("init", "s", "--move", "trajectory", f"--max-accel={value}"), 2, f"--max-accel: Input should be {says}")
    assert list(root.iterdir()) == []


def test_init_refuses_an_unknown_move_kind(cli, root):
    assert_one_line_error(cli("init", "s", "--move", "bang"), 2, "--move: Input should be 'pid' or 'trajectory'")
    assert list(root.iterdir()) == []


def test_set_switches_a_trained_session_to_trajectory_moves_without_touching_what_it_learned(cli, root):
    assert cli("init", "s").exit_code == 0
    assert cli("train-episode", "s", "--quiet").exit_code == 0
    before = {p.name: p.read_bytes() for p in (root / "s").iterdir() if p.name not in ("config.json", "state.json")}
    config_before = (root / "s" / "config.json").read_bytes()
    assert_one_line_error(cli("set", "s", "--max-accel", "0"), 2, "--max-accel: Input should be greater than 0")
    assert (root / "s" / "config.json").read_bytes() == config_before
    r = cli("set", "s", "--move", "trajectory", "--max-accel", "2.5")
    assert r.exit_code == 0, r.output
    assert "flight.move: pid → trajectory" in r.stdout and "nothing learned was touched" in r.stdout
    assert {p.name: p.read_bytes() for p in (root / "s").iterdir()
            if p.name not in ("config.json", "state.json")} == before
    assert load(root).config.flight == FlightConfig("trajectory", 2.5)
    chk = cli("check", "s")
    assert chk.exit_code == 0 and "is sound" in chk.stdout, chk.output
    r = cli("train-episode", "s", "--json")
    assert r.exit_code == 0, r.output
    assert "is sound" in cli("check", "s").stdout
    r = cli("set", "s", "--move", "pid", "--max-accel", "2")  # back to the paper: the section leaves the file
    assert r.exit_code == 0 and "flight" not in json.loads((root / "s" / "config.json").read_text())


def test_a_trajectory_session_flies_its_episodes_in_fewer_seconds_per_move(cli, root):
    for name, move in (("p", "pid"), ("t", "trajectory")):
        assert cli("init", name, "--move", move, "--seed", "4").exit_code == 0
        assert cli("train-episode", name, "--quiet").exit_code == 0
    per_move = {}
    for name in ("p", "t"):
        st = json.loads(cli("status", name, "--json").stdout)
        per_move[name] = sum(st["episode_flight_time_s"]) / sum(st["episode_steps"])
    assert per_move["t"] < 0.6 * per_move["p"], per_move


def test_reproduce_reports_flight_seconds_and_batteries_of_each_move_kind_side_by_side(cli, root):
    base = ("reproduce", "--seeds", "12", "--planning", "rmax", "--epsilon", "0", "--json")
    plain = json.loads(cli(*base).stdout)
    assert "flight" not in plain  # the paper's report stays as it was unless asked
    r = cli(*base, "--move", "pid", "--move", "trajectory")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    learned = lambda out: {k: v for k, v in out.items() if k not in ("flight", "planning")}  # (planning: its CPU)
    assert learned(d) == learned(plain)  # what was learned is the same
    f = d["flight"]
    battery_s = f["battery_model"]["flight_s_per_battery"]
    assert battery_s == pytest.approx(110 * 3.2)
    for move in ("pid", "trajectory"):
        est = f[move]
        assert est["move_s"]["moves_sampled"] == 300
        # each seed's flight is its moves times the mean move: the median follows the median of the moves
        assert est["flight_s_to_proof"]["median"] == pytest.approx(d["moves_to_proof"]["median"]
                                                                   * est["move_s"]["mean"], rel=1e-3)
        assert est["battery_fraction_to_converge"]["median"] == pytest.approx(
            est["flight_s_to_converge"]["median"] / battery_s, abs=1e-3)
    assert f["trajectory"]["move_s"]["median"] <= 1.6 and f["trajectory"]["move_s"]["p90"] <= 2.0
    assert f["trajectory"]["flight_s_to_converge"]["median"] < 0.6 * f["pid"]["flight_s_to_converge"]["median"]
    assert f["trajectory"]["batteries_to_converge"]["p90"] <= f["pid"]["batteries_to_converge"]["p90"]
    assert_one_line_error(cli(*base, "--move", "trajectory", "--max-accel", "-2"), 2, "--max-accel")
