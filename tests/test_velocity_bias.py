"""The velocity estimate's offset from the position's motion (uavq_cli.drone.velocity_bias), by hand."""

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
