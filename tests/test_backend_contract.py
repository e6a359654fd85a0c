"""The Backend contract (uavq_cli/backend.py), one suite run against every backend: the kinematic
simulator, mavsim as ArduCopter and as PX4, and the real ArduCopter and PX4 SITL firmware.

The training loop knows nothing but this contract, so what it promises is checked here the same way on
each: nothing is known before ``begin``; ``begin`` leaves the vehicle hovering over the asked cell;
``fly_move`` returns a Move that ended inside the arrival radius d of the target cell's centre, with a
trajectory that ends where the move ended; a move to a cell that is not free is refused with a
BackendError and flies nothing; ``begin`` again while flying only repositions (around obstacles);
``end`` lands; ``close`` may be called twice. On the MAVLink backends the autopilot itself (mavsim's
event log, SITL's own second link) must report the vehicle disarmed at the end. The SITL backends fly
the session's shared vehicle of each firmware (tests/sitl.py), handed over in a checked known state.
"""

from __future__ import annotations

import math

import pytest

from mavlink_helpers import TEST_MAVLINK, bounded_fleet
from sitl import ALTITUDE_M, FENCE_MARGIN_M, SITL_WAITS
from uavq_cli.backend import make_backend
from uavq_cli.config import SessionConfig
from uavq_cli.errors import BackendError
from uavq_cli.flight import Move
from uavq_cli.grid import cell_center_m
from uavq_cli.records import VehicleState

ROOM = {"grid": {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2], "obstacles": [[2, 2]]}}
BACKENDS = ["sim", "mavsim-ardupilot", "mavsim-px4",
            # the real firmware: each firmware's shared vehicle, on its xdist group's worker (tests/sitl.py)
            pytest.param("sitl-ardupilot", marks=[pytest.mark.sitl, pytest.mark.xdist_group("sitl-ardupilot")]),
            pytest.param("sitl-px4", marks=[pytest.mark.sitl, pytest.mark.xdist_group("sitl-px4")])]
BOUND_S = {"sim": 60, "mavsim": 120, "sitl": 240}


def _config(kind: str, firmware: str | None, url: str | None) -> SessionConfig:
    data = dict(ROOM)
    if kind != "sim":
        mavlink = dict(TEST_MAVLINK, connect=url, fence_margin_m=FENCE_MARGIN_M[firmware])
        if kind == "sitl":  # the real firmware needs its real waits: EKF convergence, pre-arm checks
            mavlink.update(SITL_WAITS)
            data["grid"] = {**data["grid"], "altitude_m": ALTITUDE_M[firmware]}  # (PX4 SIH's height: tests/sitl.py)
            # (with the paper's --move pid: flown --move trajectory in a full run on a loaded machine, load 7-9, the
            # reversal 3,2 -> 3,1 on ArduCopter went 1.19 m past its cell's centre and the geofence landed it,
            # 2026-12-25: reported, not yet understood; the other SITL tests fly trajectory)
        data.update(backend="mavlink", mavlink=mavlink)
    return SessionConfig.model_validate(data)


@pytest.fixture(params=BACKENDS)
def flown(request, tmp_path):
    """``(backend, config, disarmed)``: a fresh backend of each kind, its vehicle, and a check that the
    vehicle's own side reports it disarmed (None for the simulator). Every vehicle is stopped after."""
    kind, _, firmware = request.param.partition("-")
    if kind == "sim":
        cfg = _config("sim", None, None)
        yield make_backend(cfg), cfg, None
        return
    with bounded_fleet(tmp_path, BOUND_S[kind]) as fleet:
        if kind == "mavsim":
            vehicle = fleet.start(firmware=firmware)
            cfg = _config(kind, firmware, vehicle.url)
            yield make_backend(cfg, "mavlink", vehicle.url), cfg, lambda: not vehicle.final_state()["armed"]
            return
        ap = request.getfixturevalue("sitl_pool").get(firmware)  # disarmed, landed, in the 3x2 room: checked
        cfg = _config(kind, firmware, ap.url)

        def disarmed() -> bool:
            link = ap.aux()
            try:
                return link.wait_disarmed(30.0)
            finally:
                link.close()

        yield make_backend(cfg, "mavlink", ap.url), cfg, disarmed


def _assert_over(position_m, cell, cfg: SessionConfig) -> None:
    target = cell_center_m(cell, cfg.grid.cell_size_m)
    assert position_m is not None
    assert math.hypot(position_m[0] - target[0], position_m[1] - target[1]) <= cfg.controller.radius_m + 1e-9, \
        (position_m, cell)


def _assert_arrived(move: Move, cell, cfg: SessionConfig) -> None:
    target = cell_center_m(cell, cfg.grid.cell_size_m)
    assert isinstance(move, Move) and move.target_m == target
    _assert_over(move.end_pos_m, cell, cfg)
    assert move.flight_time_s > 0.0 and move.trajectory
    times = [t_ms for t_ms, _, _ in move.trajectory]
    assert times == sorted(times) and times[0] == 0
    _, x_mm, y_mm = move.trajectory[-1]  # the arrival sample is the last one kept
    assert (x_mm, y_mm) == (round(move.end_pos_m[0] * 1000.0), round(move.end_pos_m[1] * 1000.0))


@pytest.mark.mavlink
def test_every_backend_keeps_the_contract(flown):
    backend, cfg, disarmed = flown
    info: list[str] = []
    try:
        assert backend.live_position_m is None                    # nothing is known before begin
        with pytest.raises(BackendError):
            backend.fly_move((2, 1), (1, 0))                      # and nothing flies

        backend.begin((1, 1), None, info.append)
        _assert_over(backend.live_position_m, (1, 1), cfg)

        first = backend.fly_move((2, 1), (1, 0))
        _assert_arrived(first, (2, 1), cfg)
        _assert_over(backend.live_position_m, (2, 1), cfg)

        with pytest.raises(BackendError):
            backend.fly_move((2, 2), (1, 1))                      # an obstacle cell: refused, nothing flown
        _assert_over(backend.live_position_m, (2, 1), cfg)

        _assert_arrived(backend.fly_move((3, 1), (1, 1)), (3, 1), cfg)
        _assert_arrived(backend.fly_move((3, 2), (1, 2)), (3, 2), cfg)

        last = backend.fly_move((3, 1), (1, 3))
        _assert_arrived(last, (3, 1), cfg)
        # back to the start while flying: a reposition from where the last committed move left it
        backend.begin((1, 1), VehicleState(last.end_pos_m, last.end_vel_mps), info.append)
        _assert_over(backend.live_position_m, (1, 1), cfg)
        backend.end(land=True)
    finally:
        backend.close()
    backend.close()                                               # closing twice is harmless
    if disarmed is not None:
        assert disarmed(), "the autopilot still reports the vehicle armed"


# ---------------------------------------------------------------- a room with altitude levels (issue 12)
ROOM_3D = {"grid": {"width": 3, "height": 2, "levels": 2, "start": [1, 1, 1], "goal": [3, 2, 2],
                    "obstacles": [[2, 2, 2]], "level_spacing_m": 1.0}}


@pytest.fixture(params=["sim", "mavsim-ardupilot", "mavsim-px4"])
def flown3(request, tmp_path):
    kind, _, firmware = request.param.partition("-")
    if kind == "sim":
        cfg = SessionConfig.model_validate(ROOM_3D)
        yield make_backend(cfg), cfg, None
        return
    with bounded_fleet(tmp_path, BOUND_S[kind]) as fleet:
        vehicle = fleet.start(firmware=firmware)
        cfg = SessionConfig.model_validate({**ROOM_3D, "backend": "mavlink", "mavlink": dict(
            TEST_MAVLINK, connect=vehicle.url, fence_margin_m=FENCE_MARGIN_M[firmware])})
        yield make_backend(cfg, "mavlink", vehicle.url), cfg, lambda: not vehicle.final_state()["armed"]


def _centre3(cell, cfg: SessionConfig) -> tuple[float, float, float]:
    x, y = cell_center_m(cell, cfg.grid.cell_size_m)
    return x, y, cfg.grid.level_altitude_m(cell[2])


def _assert_arrived3(move: Move, cell, cfg: SessionConfig) -> None:
    target = _centre3(cell, cfg)
    assert move.target_m == target and len(move.end_pos_m) == len(move.end_vel_mps) == 3
    assert math.dist(move.end_pos_m, target) <= cfg.controller.radius_m + 1e-9, (move.end_pos_m, cell)
    times = [s[0] for s in move.trajectory]
    assert times == sorted(times) and times[0] == 0 and all(len(s) == 4 for s in move.trajectory)
    assert tuple(move.trajectory[-1][1:]) == tuple(round(v * 1000.0) for v in move.end_pos_m)


@pytest.mark.mavlink
def test_every_backend_keeps_the_contract_in_a_room_with_levels(flown3):
    backend, cfg, disarmed = flown3
    try:
        backend.begin((1, 1, 1), None)
        assert math.dist(backend.live_position_m, _centre3((1, 1, 1), cfg)) <= cfg.controller.radius_m + 1e-9
        _assert_arrived3(backend.fly_move((2, 1, 1), (1, 0)), (2, 1, 1), cfg)
        _assert_arrived3(backend.fly_move((2, 1, 2), (1, 1)), (2, 1, 2), cfg)      # Up
        with pytest.raises(BackendError):
            backend.fly_move((2, 2, 2), (1, 2))                                     # an obstacle on level 2
        last = backend.fly_move((3, 1, 2), (1, 2))
        _assert_arrived3(last, (3, 1, 2), cfg)
        # back to the start, a level down, while flying: a reposition
        backend.begin((1, 1, 1), VehicleState(last.end_pos_m, last.end_vel_mps))
        assert math.dist(backend.live_position_m, _centre3((1, 1, 1), cfg)) <= cfg.controller.radius_m + 1e-9
        backend.end(land=True)
    finally:
        backend.close()
    if disarmed is not None:
        assert disarmed(), "the autopilot still reports the vehicle armed"
