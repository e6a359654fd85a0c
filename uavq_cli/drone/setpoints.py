"""What uavq tells the autopilot to fly: a grid-frame velocity command or a hover, as a local NED
velocity setpoint (north, east, down m/s). Pure functions of the room, the latest position and the
session's settings (:class:`~uavq_cli.config.MavlinkConfig`); the link sends the result.

- Every horizontal command is clipped so that ``fence_lookahead_s`` of it never aims outside the grid's
  box + ``fence_margin_m`` (:func:`~uavq_cli.drone.room.clamp_velocity_to_box`), then rotated to NED.
- The vertical axis is a P term (``altitude_kp``, clamped to ``max_vertical_speed_mps``) holding the
  flight altitude.
- A hover pulls back to its hold point (the cell flown to, or where control was taken) on a gentle P
  term: zero velocity alone drifts wherever the autopilot's velocity estimate is off.

In a room with altitude levels the PID commands the vertical velocity too (:func:`grid_velocity_setpoint3`):
it is clamped to ``max_vertical_speed_mps`` and clipped so that ``fence_lookahead_s`` of it stays between the
safe floor and the top level + ``fence_margin_m``; a hover holds its hold point's level altitude.
"""

from __future__ import annotations

import math
from typing import Optional

from ..config import MavlinkConfig
from .room import Room, clamp_velocity_to_box

HOLD_KP = 0.8                # (m/s)/m: a hover pulls back to its hold point
HOLD_MAX_SPEED_MPS = 0.5

Ned = tuple[float, float, float]


def vertical_mps(room: Room, down_m: float, cfg: MavlinkConfig) -> float:
    """The down velocity that holds the flight altitude from a local NED ``down_m``."""
    vd = cfg.altitude_kp * (room.down_m - down_m)
    lim = cfg.max_vertical_speed_mps
    return max(-lim, min(lim, vd))


def grid_velocity_setpoint(room: Room, ned_m: Ned, vx_mps: float, vy_mps: float, cfg: MavlinkConfig) -> Ned:
    """A grid-frame horizontal command from position ``ned_m``: clipped to the fence, rotated to NED,
    altitude held."""
    n, e, d = ned_m
    x, y = room.ned_to_grid(n, e)
    vx, vy = clamp_velocity_to_box(room, x, y, vx_mps, vy_mps, cfg.fence_margin_m, cfg.fence_lookahead_s)
    vn, ve = room.grid_vel_to_ned(vx, vy)
    return vn, ve, vertical_mps(room, d, cfg)


def hold_setpoint(room: Room, ned_m: Optional[Ned], hold_grid_m: Optional[tuple[float, float]],
                  cfg: MavlinkConfig) -> Ned:
    """Hover: hold the altitude and, once a hold point (grid m) is set, the horizontal position (no
    position yet: zero velocity)."""
    if ned_m is None:
        return 0.0, 0.0, vertical_mps(room, room.down_m, cfg)
    if hold_grid_m is None:
        return 0.0, 0.0, vertical_mps(room, ned_m[2], cfg)
    x, y = room.ned_to_grid(ned_m[0], ned_m[1])
    ux, uy = HOLD_KP * (hold_grid_m[0] - x), HOLD_KP * (hold_grid_m[1] - y)
    speed = math.hypot(ux, uy)
    if speed > HOLD_MAX_SPEED_MPS:
        ux, uy = ux * HOLD_MAX_SPEED_MPS / speed, uy * HOLD_MAX_SPEED_MPS / speed
    return grid_velocity_setpoint(room, ned_m, ux, uy, cfg)


def _clip_vertical(room: Room, height_m: float, vz_up_mps: float, cfg: MavlinkConfig) -> float:
    """An upward velocity clamped to the vertical speed limit and clipped so that ``fence_lookahead_s`` of it
    stays inside the altitude fence (the safe floor .. the top level + the margin). Only the outward part
    is removed: outside the band the vehicle may only move back towards it."""
    lim = cfg.max_vertical_speed_mps
    vz = max(-lim, min(lim, vz_up_mps))
    lo, hi = room.safe_floor_m, room.top_altitude_m + cfg.fence_margin_m
    ahead = height_m + vz * cfg.fence_lookahead_s
    if vz > 0.0 and ahead > hi:
        vz = max(0.0, (hi - height_m) / cfg.fence_lookahead_s)
    elif vz < 0.0 and ahead < lo:
        vz = min(0.0, (lo - height_m) / cfg.fence_lookahead_s)
    return vz


def grid_velocity_setpoint3(room: Room, ned_m: Ned, vx_mps: float, vy_mps: float, vz_up_mps: float,
                            cfg: MavlinkConfig) -> Ned:
    """A room with levels: a grid-frame 3-D command (``vz_up_mps`` up, from the PID) from position ``ned_m``,
    horizontally clipped to the fence and rotated to NED, vertically clamped and clipped to the altitude
    fence (:func:`_clip_vertical`). NED down is minus up."""
    n, e, d = ned_m
    x, y = room.ned_to_grid(n, e)
    vx, vy = clamp_velocity_to_box(room, x, y, vx_mps, vy_mps, cfg.fence_margin_m, cfg.fence_lookahead_s)
    vn, ve = room.grid_vel_to_ned(vx, vy)
    return vn, ve, -_clip_vertical(room, room.height_m(d), vz_up_mps, cfg)


def hold_setpoint3(room: Room, ned_m: Optional[Ned], hold_m: Optional[tuple[float, float, float]],
                   cfg: MavlinkConfig) -> Ned:
    """A room with levels: hover at ``hold_m`` = (grid x, grid y, height above the floor), the vertical on
    the ``altitude_kp`` P term as the 2-D hover holds its one altitude (no hold point: zero horizontal
    velocity, the lowest level's altitude)."""
    target_h = room.altitude_m if hold_m is None else hold_m[2]
    if ned_m is None:
        return 0.0, 0.0, 0.0
    h = room.height_m(ned_m[2])
    vz = cfg.altitude_kp * (target_h - h)
    if hold_m is None:
        return 0.0, 0.0, -_clip_vertical(room, h, vz, cfg)
    x, y = room.ned_to_grid(ned_m[0], ned_m[1])
    ux, uy = HOLD_KP * (hold_m[0] - x), HOLD_KP * (hold_m[1] - y)
    speed = math.hypot(ux, uy)
    if speed > HOLD_MAX_SPEED_MPS:
        ux, uy = ux * HOLD_MAX_SPEED_MPS / speed, uy * HOLD_MAX_SPEED_MPS / speed
    return grid_velocity_setpoint3(room, ned_m, ux, uy, vz, cfg)
