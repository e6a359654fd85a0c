"""The velocity estimate's offset from the position's motion (uavq_cli.drone.velocity_bias), by hand."""

import math

import pytest

from uavq_cli.drone.velocity_bias import VelocityBias


def test_the_first_sample_only_primes_it():
    b = VelocityBias(tau_s=1.0)
    assert b.update(0.0, (0.0, 0.0, 0.0), (0.3, 0.0, 0.0)) == (0.0, 0.0, 0.0)


def test_one_step_moves_a_tenth_of_the_way_at_dt_over_tau():
    b = VelocityBias(tau_s=0.5)
    b.update(0.0, (0.0, 0.0, 0.0), (0.3, 0.0, -0.1))
    # 0.05 s later: it says 0.3 m/s north but moved 0.005 m (0.1 m/s): offset 0.2; k = 0.05/0.5 = 0.1
    # east: says 0, moved 0: offset 0; down: says -0.1, moved 0: offset -0.1
    bn, be, bd = b.update(0.05, (0.005, 0.0, 0.0), (0.3, 0.0, -0.1))
    assert bn == pytest.approx(0.02) and be == 0.0 and bd == pytest.approx(-0.01)


def test_a_steady_offset_is_learned_and_clamped():
    b = VelocityBias(tau_s=1.0, limit_mps=0.5)
    t, n = 0.0, 0.0
    for _ in range(200):  # 10 s at 20 Hz: it reports 0.3 m/s more than it moves (0.1 m/s)
        b.update(t, (n, 0.0, 0.0), (0.4, 0.0, 0.0))
        t, n = t + 0.05, n + 0.1 * 0.05
    assert b.bias_ned_mps[0] == pytest.approx(0.3, abs=1e-3)
    for _ in range(200):  # a 2 m/s offset is clamped at the limit
        b.update(t, (n, 0.0, 0.0), (2.1, 0.0, 0.0))
        t, n = t + 0.05, n + 0.1 * 0.05
    assert b.bias_ned_mps[0] == 0.5


def test_an_estimate_that_agrees_with_its_position_has_no_bias():
    b = VelocityBias()
    for i in range(100):  # 1 m/s east, reported and moved alike (ArduCopter's EKF3)
        b.update(i * 0.05, (0.0, i * 0.05, 0.0), (0.0, 1.0, 0.0))
    assert b.bias_ned_mps == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_a_gap_in_the_stream_restarts_without_a_jump_and_reset_forgets():
    b = VelocityBias(tau_s=1.0, max_gap_s=0.5)
    b.update(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    # 2 s later the vehicle is 1 m away: a gap, not a velocity error
    assert b.update(2.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0)
    b.update(2.05, (1.0, 0.0, 0.0), (0.2, 0.0, 0.0))
    assert b.bias_ned_mps[0] == pytest.approx(0.05 * 0.1)  # offset 0.1 (mean of 0 and 0.2), k 0.05
    b.reset()
    assert b.bias_ned_mps == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------- the position trim of a profiled move
from uavq_cli.drone.velocity_bias import SetpointTrim  # noqa: E402


def test_the_trim_integrates_the_setpoint_s_lead_over_the_vehicle_and_starts_at_zero():
    trim = SetpointTrim(gain_per_s=2.0, bound_m=1.0)
    assert trim.update(0.0, (1.0, 0.0), (0.8, 0.1)) == (1.0, 0.0)  # the first tick only primes it
    # 0.05 s later the vehicle is still 0.2 m short in x and 0.1 m past in y: 2/s × 0.05 s × the error
    assert trim.update(0.05, (1.0, 0.0), (0.8, 0.1)) == pytest.approx((1.0 + 0.02, -0.01))
    assert trim.update(0.10, (1.0, 0.0), (0.8, 0.1)) == pytest.approx((1.0 + 0.04, -0.02))


def test_a_vehicle_standing_off_its_setpoint_is_aimed_past_it_until_it_stands_on_it():
    """A position controller Kp × (setpoint − position) flying an estimate b off: it stands b/Kp short. Trimmed,
    the vehicle closes on the setpoint itself (to a centimetre in 10 s)."""
    kp, b, dt = 0.95, 0.3, 0.05
    trim = SetpointTrim(gain_per_s=1.0, bound_m=0.5)
    x, t = 0.0, 0.0
    for _ in range(200):
        (sp,) = trim.update(t, (0.0,), (x,))
        x += (kp * (sp - x) - b) * dt  # moves at the setpoint's pull less the estimate's offset
        t += dt
    assert x == pytest.approx(0.0, abs=0.01)
    assert trim.trim_m[0] == pytest.approx(b / kp, abs=0.01)  # aimed b/Kp further


def test_the_trim_is_bounded_kept_over_a_gap_and_reset_per_move():
    trim = SetpointTrim(gain_per_s=10.0, bound_m=0.3)
    trim.update(0.0, (0.0, 0.0), (-1.0, -1.0))
    out = trim.update(0.05, (0.0, 0.0), (-1.0, -1.0))  # 0.5 m each way would be 0.71: cut to 0.3, same direction
    assert math.hypot(*out) == pytest.approx(0.3) and out[0] == pytest.approx(out[1])
    assert trim.update(0.10, (0.0, 0.0), (-1.0, -1.0)) == pytest.approx(out)  # no further than the bound
    assert trim.update(2.0, (0.0, 0.0), (5.0, 5.0)) == pytest.approx(out)  # a gap: kept, no step across it
    trim.reset()
    assert trim.update(2.05, (0.0, 0.0), (5.0, 5.0)) == (0.0, 0.0)


def _fly_late_tracker(lead_s: float, trim: tuple[float, float], late_s: float) -> list[tuple[float, float]]:
    """bench/sitl_fit.py's 18 one-cell moves (1 m cells, d 0.3 m, dwell 0.2 s, the default limits) flown as on a
    drone: each tick's profile setpoint (streamed ``lead_s`` ahead, its position trimmed at ``trim``) goes to the
    simulator's model of an autopilot's position controller (PositionTracker), which starts flying it only
    ``late_s`` after it was sent. (move time, overshoot past the target along the move) per move."""
    from collections import deque

    from uavq_cli.flight import MoveController
    from uavq_cli.sim import KinematicSim, PositionTracker
    from uavq_cli.trajectory import FALL_BEHIND_M, ProfileFollower, plan_move

    dt, sub, tau_s = 0.05, 5, 1.5
    sim, tracker = KinematicSim(tau_s, (0.0, 0.0)), PositionTracker(tau_s)
    sent: deque = deque()  # (vehicle time it takes effect, setpoint)
    flying, t, out = ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)), 0.0, []
    for cell in [(1, 0), (2, 0), (1, 0), (0, 0), (0, 1), (0, 0)] * 3:
        target, start = (float(cell[0]), float(cell[1])), (sim.x, sim.y)
        plan = plan_move(start, (sim.vx, sim.vy), target, 1.0, 2.0)
        mc = MoveController(ProfileFollower(plan, FALL_BEHIND_M, lead_s), target, 0.3, 0.2, 20.0)
        trimmer = SetpointTrim(*trim) if trim[0] > 0 else None
        length = math.dist(start, target)
        ux, uy = (target[0] - start[0]) / length, (target[1] - start[1]) / length
        over = 0.0
        while (cmd := mc.tick(t, sim.x, sim.y)) is not None:
            over = max(over, (sim.x - target[0]) * ux + (sim.y - target[1]) * uy)
            if trimmer is not None:
                cmd = (trimmer.update(t, cmd[0], (sim.x, sim.y)), cmd[1], cmd[2])
            sent.append((t + late_s, cmd))
            for _ in range(sub):
                while sent and sent[0][0] <= t + 1e-9:
                    flying = sent.popleft()[1]
                vx, vy, _ = tracker.command(flying, (sim.x, sim.y), (sim.vx, sim.vy))
                sim.step(vx, vy, 0.0, dt / sub)
                t += dt / sub
        out.append((mc.elapsed_s, over))
        flying, sent = (target, (0.0, 0.0), (0.0, 0.0)), deque()  # the hold of the target after the move
    return out


def test_px4_s_lead_and_trim_make_up_for_an_autopilot_that_tracks_its_setpoint_late():
    """PX4 1.16 SITL's ground velocity follows the setpoint's velocity 0.15-0.2 s late (cross-correlated per tick,
    docs/moves.md). Modelled as a position controller that flies each setpoint 0.2 s after it was sent, PX4's lead
    and trim (uavq_cli.drone.moves) bring the moves inside issue 30's target, median ≤ 1.6 s and p90 ≤ 2.0 s, with
    no overshoot; no lead and the trim at 1/s, the tables before, took 1.63 / 2.05 s."""
    from uavq_cli.drone.moves import SETPOINT_LEAD_S, SETPOINT_TRIM

    moves = _fly_late_tracker(SETPOINT_LEAD_S["px4"], SETPOINT_TRIM["px4"], late_s=0.2)
    times = sorted(m[0] for m in moves)
    median_s, p90_s = times[len(times) // 2 - 1:len(times) // 2 + 1], times[int(0.9 * len(times))]
    assert sum(median_s) / 2 <= 1.6 and p90_s <= 2.0, times
    assert max(m[1] for m in moves) <= 0.1, moves  # (well inside d)
