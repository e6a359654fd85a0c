"""Grid ↔ local NED mapping, hand-computed."""

import math

import pytest

from uavq_cli.config import SessionConfig
from uavq_cli.drone.room import Room, clamp_velocity_to_box, room_from_config


def room(heading_deg=90.0, on=0.0, oe=0.0, cs=1.0, w=5, h=5, alt=1.5):
    return Room(on, oe, heading_deg, alt, cs, w, h)


def test_default_heading_maps_grid_north_to_ned_north():
    r = room_from_config(SessionConfig())
    assert r.heading_deg == 90.0
    n, e, d = r.cell_to_ned((1, 2))  # one cell "North" of (1, 1)
    assert (round(n, 9), round(e, 9), d) == (1.0, 0.0, -1.0)
    n, e, _ = r.cell_to_ned((2, 1))  # one cell "East"
    assert (round(n, 9), round(e, 9)) == (0.0, 1.0)


def test_heading_zero_puts_grid_x_north_and_y_west():
    r = room(heading_deg=0.0, on=2.0, oe=-1.0, cs=0.5)
    assert r.cell_to_ned((3, 1))[:2] == pytest.approx((3.0, -1.0))  # x 1 m → north
    assert r.cell_to_ned((1, 3))[:2] == pytest.approx((2.0, -2.0))  # y 1 m → west


def test_roundtrip_and_velocity_at_an_odd_heading():
    r = room(heading_deg=33.0, on=4.0, oe=-7.0)
    for x, y in ((0, 0), (1.2, -3.4), (4, 4)):
        n, e = r.grid_to_ned(x, y)
        assert r.ned_to_grid(n, e) == pytest.approx((x, y))
        vn, ve = r.grid_vel_to_ned(x, y)
        assert r.ned_vel_to_grid(vn, ve) == pytest.approx((x, y))
        assert math.hypot(vn, ve) == pytest.approx(math.hypot(x, y))
    assert r.ned_to_cell(*r.grid_to_ned(2.1, 0.9)) == (3, 2)


def test_box_and_fence():
    r = room(w=3, h=2, cs=2.0)
    assert r.box_m() == (-1.0, 5.0, -1.0, 3.0)
    assert r.box_m(0.5) == (-1.5, 5.5, -1.5, 3.5)
    assert r.inside(5.4, 0.0, 0.5) and not r.inside(5.6, 0.0, 0.5)
    assert r.down_m == -1.5


def test_clamp_never_aims_outside_and_never_adds_speed():
    r = room(w=2, h=1)  # box x [-0.5, 1.5], y [-0.5, 0.5]
    # inside, aiming far out east: clipped to reach the edge (+margin 0) in the lookahead
    assert clamp_velocity_to_box(r, 1.0, 0.0, 2.0, 0.0, 0.0, 1.0) == pytest.approx((0.5, 0.0))
    # inward commands pass untouched
    assert clamp_velocity_to_box(r, 1.0, 0.0, -1.0, 0.2, 0.0, 1.0) == (-1.0, 0.2)
    # outside the box: a zero command stays zero, an outward one is removed
    assert clamp_velocity_to_box(r, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0) == (0.0, 0.0)
    assert clamp_velocity_to_box(r, 2.0, 0.0, 1.0, 0.0, 0.0, 1.0) == (0.0, 0.0)
    assert clamp_velocity_to_box(r, 2.0, 0.0, -0.3, 0.0, 0.0, 1.0) == (-0.3, 0.0)
