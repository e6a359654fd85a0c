"""``--move trajectory`` over MAVLink (issue 30): the full setpoint uavq streams, and real training episodes
flown on mavsim processes whose modelled autopilot tracks it. The same on the autopilots' own firmware is
tests/test_sitl.py's."""

from __future__ import annotations

import math
import statistics

import pytest

from conftest import run_uavq
from mavlink_helpers import bounded_fleet
from uavq_cli.config import MavlinkConfig
from uavq_cli.drone.protocol import POS_VEL_ACC_MASK, mav
from uavq_cli.drone.room import Room
from uavq_cli.drone.setpoints import trajectory_setpoint
from uavq_cli.session import open_session

TEST_BOUND_S = 180
RADIUS_M = 0.3
CFG = MavlinkConfig()


def test_the_full_setpoint_mask_uses_position_velocity_and_acceleration_and_ignores_only_the_heading():
    assert POS_VEL_ACC_MASK == 0x0C00  # /work/shared/MAVLINK.md, ArduCopter "Use Pos+Vel+Accel"
    ignored = [name for name in dir(mav) if name.startswith("POSITION_TARGET_TYPEMASK_")
               and name.endswith("_IGNORE") and getattr(mav, name) & POS_VEL_ACC_MASK]
    assert sorted(ignored) == ["POSITION_TARGET_TYPEMASK_YAW_IGNORE", "POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE"]


def test_a_profile_setpoint_is_rotated_to_ned_at_the_flight_altitude():
    room = Room(origin_n_m=10.0, origin_e_m=-5.0, heading_deg=90.0, altitude_m=1.0, cell_size_m=1.0, width=3,
                height=2, floor_down_m=-0.5)
    (n, e, d), vel, acc = trajectory_setpoint(room, ((1.0, 0.5), (0.8, -0.2), (2.0, 1.0)), CFG)
    # heading 90: grid x is east, grid y north; down is the floor's less the flight altitude
    assert (n, e, d) == pytest.approx((10.0 + 0.5, -5.0 + 1.0, -1.5))
    assert vel == pytest.approx((-0.2, 0.8, 0.0)) and acc == pytest.approx((1.0, 2.0, 0.0))


def test_a_profile_setpoint_never_aims_past_the_grid_s_box():
    room = Room(0.0, 0.0, 0.0, 1.0, 1.0, 3, 2)  # heading 0: grid x north, grid y west (east = −y)
    (n, e, _), (vn, ve, _), (an, ae, _) = trajectory_setpoint(room, ((2.9, -0.2), (1.0, -0.5), (-2.0, 1.0)), CFG)
    assert n == pytest.approx(2.5) and vn == 0.0 and an == 0.0  # past x's edge: clamped, its motion dropped
    assert e == pytest.approx(0.2) and ve == pytest.approx(0.5) and ae == pytest.approx(-1.0)  # inside: as asked


def test_a_room_with_levels_keeps_the_profile_s_height_inside_the_altitude_band():
    room = Room(0.0, 0.0, 0.0, 1.0, 1.0, 2, 2, floor_down_m=0.0, levels=2, level_spacing_m=1.0, safe_floor_m=0.5)
    (_, _, d), (_, _, vd), (_, _, ad) = trajectory_setpoint(room, ((0.0, 0.0, 1.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0)),
                                                            CFG)
    assert d == pytest.approx(-1.5) and vd == pytest.approx(-0.4) and ad == pytest.approx(-1.0)  # up is −down
    (_, _, d), (_, _, vd), _ = trajectory_setpoint(room, ((0.0, 0.0, 9.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)), CFG)
    assert d == pytest.approx(-(2.0 + CFG.fence_margin_m)) and vd == 0.0


def _committed_moves(root, name: str) -> list:
    s = open_session(root, name)
    try:
        return list(s.read_steps())
    finally:
        s.close()


@pytest.mark.mavlink
@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_a_trajectory_episode_is_tracked_by_the_autopilot_and_each_move_is_shorter_than_the_pid_s(
        root, tmp_path, firmware):
    """A training episode with ``--move trajectory`` on mavsim: uavq streams full setpoints (none refused by the
    vehicle), every committed move ends inside d of its cell's centre in the positions the vehicle reported,
    and the moves take less vehicle time than the same episode flown with the paper's PID."""
    times = {}
    with bounded_fleet(tmp_path, TEST_BOUND_S) as fleet:
        for move in ("pid", "trajectory"):
            v = fleet.start(firmware=firmware)
            r = run_uavq(root, "init", move, "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect",
                         v.url, "--seed", "3", "--move", move, timeout=120)
            assert r.returncode == 0, r.stderr
            r = run_uavq(root, "train-episode", move, "--quiet", timeout=150)
            assert r.returncode == 0, (r.stdout, r.stderr)
            steps = _committed_moves(root, move)
            assert len(steps) >= 3
            for st in steps:
                target = (st.s2[0] - 1.0, st.s2[1] - 1.0)
                assert math.dist(st.vehicle.pos_m, target) <= RADIUS_M + 1e-9, (move, st)
            times[move] = [st.flight_s for st in steps if st.s2 != st.s]  # a bump into a wall flies nowhere
            state = v.final_state()
            assert not state["armed"] and state["bad_setpoints"] == 0, state
            assert (state["trajectory_setpoints"] > 0) == (move == "trajectory"), state
            # once the moves fly full setpoints, so do the hover and the gap filling: a velocity-only setpoint
            # among them would switch the autopilot to velocity control mid-move (ArduCopter brakes)
            assert state["velocity_after_trajectory"] == 0, state
    assert statistics.median(times["trajectory"]) < 0.75 * statistics.median(times["pid"]), times


@pytest.mark.mavlink
def test_px4_s_profiled_moves_arrive_when_its_velocity_estimate_is_off_by_more_than_the_correction_follows(tmp_path):
    """PX4 SITL's velocity estimate was seen 0.65 m/s off its position's motion, past the 0.5 m/s the offset
    correction (uavq_cli.drone.velocity_bias.VelocityBias) follows, and PX4's position controller flies its velocity
    feed-forward against that estimate, so the vehicle stands (what is left) / MPC_XY_P off each setpoint. mavsim as
    PX4 with a 0.75 m/s offset: without the move's position trim (SetpointTrim) the first move stood 0.6 m off its
    target until its timeout; trimmed, every move arrives inside d, in at most 6 of the 8 s allowed."""
    from mavlink_helpers import TEST_MAVLINK
    from uavq_cli.config import build_config
    from uavq_cli.drone.backend import MavlinkBackend

    cfg = build_config({"grid": {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2]}, "backend": "mavlink",
                        "mavlink": dict(TEST_MAVLINK), "flight": {"move": "trajectory"},
                        "controller": {"move_timeout_s": 8.0}})
    with bounded_fleet(tmp_path, TEST_BOUND_S) as fleet:
        v = fleet.start("--velocity-bias", "0.75,0.0", firmware="px4")
        b = MavlinkBackend(cfg, v.url)
        try:
            b.begin((1, 1), None)
            times = []
            for k, cell in enumerate([(2, 1), (2, 2), (1, 2), (1, 1)]):
                move = b.fly_move(cell, (1, k))
                assert math.dist(move.end_pos_m, move.target_m) <= RADIUS_M, (cell, move.end_pos_m)
                times.append(move.flight_time_s)
            b.end()
        finally:
            b.close()
        assert max(times) <= 6.0, times
        assert not v.final_state()["armed"]
