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
