"""pid: P, D and I terms by hand, the speed clamp, anti-wind-up, and the paper's frame rotation."""

import math
import random

import pytest

from uavq_cli.pid import PID, body_to_inertial, inertial_to_body


def test_p_only_is_kp_times_error():
    pid = PID(0.8, 0.0, 0.0, max_speed_mps=10.0)
    assert pid.update(0.5, -0.25, 0.0, 0.05) == pytest.approx((0.4, -0.2, 0.0), abs=1e-15)
    assert pid.update(1.0, 2.0, 0.0, 0.05) == pytest.approx((0.8, 1.6, 0.0), abs=1e-15)


def test_derivative_zero_on_first_tick_then_difference_quotient():
    pid = PID(0.0, 0.0, 0.9, max_speed_mps=100.0)
    assert pid.update(1.0, 0.5, 0.0, 0.05) == (0.0, 0.0, 0.0)          # no derivative kick
    ux, uy, uz = pid.update(0.9, 0.6, 0.0, 0.05)
    assert ux == pytest.approx((0.9 - 1.0) / 0.05 * 0.9, abs=1e-12)   # -1.8
    assert uy == pytest.approx((0.6 - 0.5) / 0.05 * 0.9, abs=1e-12)   # +1.8
    pid.reset()
    assert pid.update(5.0, 5.0, 0.0, 0.05) == (0.0, 0.0, 0.0)          # reset primes again
    assert pid.update(5.0, 5.0, 0.0, 0.0) == (0.0, 0.0, 0.0)           # dt = 0 gives no derivative


def test_pd_sum():
    pid = PID(0.8, 0.0, 0.9, max_speed_mps=100.0)
    pid.update(1.0, 0.0, 0.0, 0.05)
    ux, uy, uz = pid.update(0.95, 0.0, 0.0, 0.05)
    assert ux == pytest.approx(0.8 * 0.95 + 0.9 * (-0.05 / 0.05), abs=1e-12)
    assert uy == 0.0


def test_speed_clamp_keeps_direction():
    pid = PID(1.0, 0.0, 0.0, max_speed_mps=1.0)
    ux, uy, uz = pid.update(3.0, 4.0, 0.0, 0.05)                       # 5 m/s wanted
    assert math.hypot(ux, uy) == pytest.approx(1.0, abs=1e-12)
    assert (ux, uy) == pytest.approx((0.6, 0.8), abs=1e-12)
    assert pid.update(0.3, -0.4, 0.0, 0.05) == pytest.approx((0.3, -0.4, 0.0))  # under the clamp: untouched


def test_integral_by_hand():
    pid = PID(0.0, 2.0, 0.0, max_speed_mps=100.0, integral_limit_m_s=10.0)
    assert pid.update(1.0, 0.0, 0.0, 0.5) == pytest.approx((2.0 * 0.5, 0.0, 0.0))
    assert pid.update(1.0, -2.0, 0.0, 0.5) == pytest.approx((2.0 * 1.0, 2.0 * -1.0, 0.0))
    assert (pid._ix, pid._iy) == pytest.approx((1.0, -1.0))


def test_integral_clamped_at_limit():
    pid = PID(0.0, 1.0, 0.0, max_speed_mps=100.0, integral_limit_m_s=0.5)
    for _ in range(100):
        ux, uy, uz = pid.update(3.0, 4.0, 0.0, 0.1)
    assert math.hypot(pid._ix, pid._iy) == pytest.approx(0.5, abs=1e-12)
    assert (pid._ix, pid._iy) == pytest.approx((0.3, 0.4), abs=1e-12)  # clamped along the error
    assert (ux, uy) == pytest.approx((0.3, 0.4), abs=1e-12)


def test_integral_does_not_grow_while_saturated():
    pid = PID(1.0, 1.0, 0.0, max_speed_mps=1.0, integral_limit_m_s=100.0)
    for _ in range(200):
        ux, uy, uz = pid.update(5.0, 0.0, 0.0, 0.05)                   # kp*e alone is 5 m/s: saturated
        assert math.hypot(ux, uy) == pytest.approx(1.0)
    assert (pid._ix, pid._iy) == (0.0, 0.0)
    # unsaturated, it integrates again
    pid.update(0.1, 0.0, 0.0, 0.05)
    assert pid._ix == pytest.approx(0.005)


def test_the_third_axis_by_hand():
    """A room with levels: the altitude's error gets the same terms, and the clamp and the integral bound are
    on the 3-D magnitudes."""
    pid = PID(0.8, 0.0, 0.9, max_speed_mps=100.0)
    assert pid.update(0.0, 0.0, 1.0, 0.05) == pytest.approx((0.0, 0.0, 0.8))
    assert pid.update(0.0, 0.0, 0.9, 0.05)[2] == pytest.approx(0.8 * 0.9 + 0.9 * (-0.1 / 0.05))
    clamped = PID(1.0, 0.0, 0.0, max_speed_mps=1.0).update(2.0, 0.0, 2.0, 0.05)
    assert clamped == pytest.approx((math.sqrt(0.5), 0.0, math.sqrt(0.5)))
    bounded = PID(0.0, 1.0, 0.0, max_speed_mps=100.0, integral_limit_m_s=0.5)
    for _ in range(100):
        bounded.update(0.0, 3.0, 4.0, 0.1)
    assert (bounded._ix, bounded._iy, bounded._iz) == pytest.approx((0.0, 0.3, 0.4), abs=1e-12)


def test_a_flat_room_is_a_zero_third_axis():
    """The paper's flat room passes a zero altitude error: its command's third axis is exactly 0, whatever the
    gains (so x and y carry a 2-D controller's floats; tests/test_sim.py checks those bit for bit)."""
    pid = PID(0.8, 0.5, 0.9, max_speed_mps=1.0)
    r = random.Random(3)
    for _ in range(500):
        assert pid.update(r.uniform(-3, 3), r.uniform(-3, 3), 0.0, 0.05)[2] == 0.0


def test_zero_gains_give_zero():
    assert PID(0.0, 0.0, 0.0).update(3.0, -2.0, 0.0, 0.05) == (0.0, 0.0, 0.0)


def test_frame_rotation_90_degrees_by_hand():
    # body forward axis along grid +y: an inertial +x (East) velocity is to the body's right (-y body)
    bx, by = inertial_to_body(1.0, 0.0, math.pi / 2)
    assert (bx, by) == pytest.approx((0.0, -1.0), abs=1e-15)
    bx, by = inertial_to_body(0.0, 1.0, math.pi / 2)         # North is straight ahead
    assert (bx, by) == pytest.approx((1.0, 0.0), abs=1e-15)
    assert body_to_inertial(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0), abs=1e-15)
    assert inertial_to_body(0.3, -0.7, 0.0) == (0.3, -0.7)
    assert inertial_to_body(1.0, 0.0, math.pi) == pytest.approx((-1.0, 0.0), abs=1e-15)


@pytest.mark.parametrize("yaw_deg", [0.0, 17.0, 90.0, -135.0, 359.0])
def test_frame_round_trip(yaw_deg):
    yaw = math.radians(yaw_deg)
    for v in [(0.3, -0.7), (1.0, 0.0), (-2.5, 4.0)]:
        b = inertial_to_body(*v, yaw)
        assert math.hypot(*b) == pytest.approx(math.hypot(*v), abs=1e-12)  # a rotation keeps speed
        assert body_to_inertial(*b, yaw) == pytest.approx(v, abs=1e-12)


def test_a_gap_between_ticks_is_not_move_time_but_a_move_that_never_arrives_still_times_out():
    """flight.MoveController's max_gap_s: 40 s without a tick (a stalled loop) does not end the move; its
    dwell inside d afterwards does. The time it spends supervising still counts, and the gaps extend the
    timeout by at most its own 30 s: a vehicle that stays outside d times out at 60 s, after 20 s of ticks
    that followed a 40 s gap."""
    from uavq_cli.flight import MoveController

    mc = MoveController(PID(0.8, 0.0, 0.9, 1.0), (1.0, 0.0), 0.3, 0.2, 30.0, max_gap_s=1.0)
    for k in range(10):
        assert mc.tick(0.05 * k, 0.05 * k, 0.0) is not None
    t = 40.0
    while mc.tick(t, 1.0, 0.0) is not None:  # the gap, then inside d: arrives after the dwell
        t += 0.05
    assert 40.2 <= t < 40.3

    mc = MoveController(PID(0.8, 0.0, 0.9, 1.0), (1.0, 0.0), 0.3, 0.2, 30.0, max_gap_s=1.0)
    t = 0.0
    with pytest.raises(TimeoutError):
        while t < 200.0:
            mc.tick(t, 0.0, 0.0)
            t += 40.0 if abs(t - 5.0) < 1e-9 else 0.05
    assert 60.0 < t < 60.2  # 5 s of ticks, a 40 s gap (30 s of it not counted), 15 s of ticks

    # what a supervisor counts as supervised time (drone.moves' stillness watch): a tick's interval, not a gap's
    mc = MoveController(PID(0.8, 0.0, 0.9, 1.0), (1.0, 0.0), 0.3, 0.2, 30.0, max_gap_s=1.0)
    supervised = []
    for t in (0.0, 0.05, 40.05, 40.1):
        mc.tick(t, 0.0, 0.0)
        supervised.append(mc.supervised_dt_s)
    assert supervised == pytest.approx([0.0, 0.05, 0.0, 0.05])

    old = MoveController(PID(0.8, 0.0, 0.9, 1.0), (1.0, 0.0), 0.3, 0.2, 30.0)  # without: the gap is move time
    old.tick(0.0, 0.0, 0.0)
    with pytest.raises(TimeoutError):
        old.tick(40.0, 1.0, 0.0)
