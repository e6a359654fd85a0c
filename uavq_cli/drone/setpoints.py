"""What uavq tells the autopilot to fly: a grid-frame velocity command or a hover, as a local NED
velocity setpoint (north, east, down m/s). Pure functions of the room, the latest position and the
session's settings (:class:`~uavq_cli.config.MavlinkConfig`); the link sends the result.

- Every horizontal command is clipped so that ``fence_lookahead_s`` of it never aims outside the grid's
  box + ``fence_margin_m`` (:func:`~uavq_cli.drone.room.clamp_velocity_to_box`), then rotated to NED.
- The vertical axis is a P term (``altitude_kp``, clamped to ``max_vertical_speed_mps``) holding the
  flight altitude.
- A hover pulls back to its hold point (the cell flown to, or where control was taken) on a gentle P
  term: zero velocity alone drifts wherever the autopilot's velocity estimate is off.

In a room with altitude levels the PID commands the vertical velocity too: it is clamped to
``max_vertical_speed_mps`` and clipped so that ``fence_lookahead_s`` of it stays between the safe floor and the
top level + ``fence_margin_m``; a hover holds its hold point's level altitude. The paper's flat room keeps
its one altitude on the P term (the PID's vertical command is 0 there: a flat room's third axis is 0).

``--move trajectory`` sends the profile's whole setpoint instead (:func:`trajectory_setpoint`): position,
velocity and acceleration in local NED, for the autopilot's own position controller to track. Its position
is kept inside the grid's box (and, with levels, the altitude band) on every axis, the velocity and
acceleration along a clamped axis dropped: a profile never aims past the fence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from ..config import MavlinkConfig
from .room import Room, Sample, clamp_velocity_to_box

HOLD_KP = 0.8                # (m/s)/m: a hover pulls back to its hold point
HOLD_MAX_SPEED_MPS = 0.5

Ned = tuple[float, float, float]
# one full setpoint in local NED: position (m), velocity (m/s), acceleration (m/s²)
NedSetpoint = tuple[Ned, Ned, Ned]


def vertical_mps(room: Room, down_m: float, cfg: MavlinkConfig) -> float:
    """The down velocity that holds the flight altitude from a local NED ``down_m``."""
    vd = cfg.altitude_kp * (room.down_m - down_m)
    lim = cfg.max_vertical_speed_mps
    return max(-lim, min(lim, vd))


def _down_mps(room: Room, at: Sample, vz_up_mps: float, cfg: MavlinkConfig) -> float:
    """The down velocity to send from position ``at``: a flat room holds its altitude (:func:`vertical_mps`);
    a room with levels flies ``vz_up_mps``, clipped to the altitude fence."""
    if room.levels is None:
        return vertical_mps(room, at.ned_m[2], cfg)
    return -_clip_vertical(room, at.height_m, vz_up_mps, cfg)


def velocity_setpoint(room: Room, at: Sample, cmd_mps: tuple[float, float, float], cfg: MavlinkConfig) -> Ned:
    """A grid-frame command ``(vx, vy, vz up)`` from position ``at`` (:meth:`Room.sample`): horizontally clipped
    to the fence and rotated to NED, vertically as :func:`_down_mps` says."""
    vx, vy = clamp_velocity_to_box(room, at.x_m, at.y_m, cmd_mps[0], cmd_mps[1], cfg.fence_margin_m,
                                   cfg.fence_lookahead_s)
    vn, ve = room.grid_vel_to_ned(vx, vy)
    return vn, ve, _down_mps(room, at, cmd_mps[2], cfg)


def hold_setpoint(room: Room, ned_m: Optional[Ned], hold_m: Optional[tuple[float, ...]],
                  cfg: MavlinkConfig) -> Ned:
    """Hover: once a hold point is set (grid x, y; with levels also the height above the floor), pull back to
    it; the altitude held (with levels: the hold point's, else the lowest level's). No position yet: zero
    velocity; no hold point: zero horizontal velocity."""
    if ned_m is None:
        return 0.0, 0.0, 0.0
    at = room.sample(ned_m)
    vz = 0.0
    if room.levels is not None:
        target_h = room.altitude_m if hold_m is None else hold_m[2]
        vz = cfg.altitude_kp * (target_h - at.height_m)
    if hold_m is None:
        return 0.0, 0.0, _down_mps(room, at, vz, cfg)
    ux, uy = HOLD_KP * (hold_m[0] - at.x_m), HOLD_KP * (hold_m[1] - at.y_m)
    speed = math.hypot(ux, uy)
    if speed > HOLD_MAX_SPEED_MPS:
        ux, uy = ux * HOLD_MAX_SPEED_MPS / speed, uy * HOLD_MAX_SPEED_MPS / speed
    return velocity_setpoint(room, at, (ux, uy, vz), cfg)


def trajectory_setpoint(room: Room, setpoint: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]],
                        cfg: MavlinkConfig) -> NedSetpoint:
    """A profile's setpoint ``(position, velocity, acceleration)`` in the room's axes (grid x, y and, with
    levels, the height above the floor) → local NED. The position is clipped to the grid's box (with levels,
    to the safe floor .. the top level), zeroing velocity and acceleration on a clipped axis; a flat room's
    setpoint holds its one altitude (no vertical velocity or acceleration)."""
    p, v, a = ([*xs, 0.0] if len(xs) == 2 else list(xs) for xs in setpoint)
    x0, x1, y0, y1 = room.box_m()
    lo, hi = ((room.altitude_m, room.altitude_m) if room.levels is None
              else (room.safe_floor_m, room.top_altitude_m + cfg.fence_margin_m))
    for i, (low, high) in enumerate(((x0, x1), (y0, y1), (lo, hi))):
        if not low <= p[i] <= high:
            p[i] = min(max(p[i], low), high)
            v[i] = a[i] = 0.0
    n, e = room.grid_to_ned(p[0], p[1])
    vn, ve = room.grid_vel_to_ned(v[0], v[1])
    an, ae = room.grid_vel_to_ned(a[0], a[1])  # (a rotation: the same for any vector)
    return (n, e, room.floor_down_m - p[2]), (vn, ve, -v[2]), (an, ae, -a[2])


@dataclass(frozen=True)
class Hover:
    """What a hover holds, handed to the link (which sends it while anything else waits and on any gap in the
    setpoint stream): the room, the hold point (None: zero horizontal velocity) and the settings. Immutable:
    the link's keeper thread reads it while the flight sequence replaces it."""

    room: Room
    hold_m: Optional[tuple[float, ...]]
    cfg: MavlinkConfig
    #: ``--move trajectory``: a hold point is held as a full setpoint (the point, at rest) by the autopilot's own
    #: position controller, as the moves' setpoints are; the velocity hover only before there is a hold point
    position_hold: bool = False

    def setpoint(self, ned_m: Optional[Ned]) -> Ned:
        return hold_setpoint(self.room, ned_m, self.hold_m, self.cfg)

    def full_setpoint(self) -> Optional[NedSetpoint]:
        """The hold as a full setpoint (:attr:`position_hold` and a hold point), else None."""
        if not self.position_hold or self.hold_m is None:
            return None
        rest = (0.0,) * len(self.hold_m)
        return trajectory_setpoint(self.room, (self.hold_m, rest, rest), self.cfg)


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
