"""The grid room in the vehicle's local NED frame: cells and grid-frame metres ↔ north/east/down.

The grid frame is the one ``grid.py`` uses: cell (1, 1)'s centre at (0, 0), +x along the grid's x axis
("East" in the paper), +y along its y axis ("North"), metres. The room places that frame in the
autopilot's local NED frame with four numbers from :class:`~uavq_cli.config.MavlinkConfig` and the
grid's altitude:

- ``origin_n_m``, ``origin_e_m``: local NED north/east of cell (1, 1)'s centre, m;
- ``heading_deg``: heading of the grid's x axis, degrees clockwise from north (90 = grid x is east,
  so the grid's "North" action flies north);
- ``altitude_m``: flight height above the floor; the flight ``down`` is ``floor_down_m - altitude_m``.

A room with altitude levels (``levels`` set) flies level z of a cell ``(x, y, z)`` at ``altitude_m + (z - 1)
* level_spacing_m`` above the floor; its altitude fence is the safe floor ``safe_floor_m`` below and the top
level plus the fence margin above.

The floor is where the vehicle stands before takeoff (``floor_down_m``, local NED down of the vehicle at
rest), measured by the MAVLink backend on the ground: a barometer's estimate drifts (PX4's sits 0.5 m
off the origin's level on the ground), so the origin's level is only the floor until a measurement says
otherwise.

The grid's y axis points 90° counter-clockwise (seen from above) from its x axis, so with heading h
a grid-frame vector (x, y) is ``north = x·cos h + y·sin h``, ``east = x·sin h − y·cos h``. That matrix
is its own inverse. Pure functions, no I/O; the MAVLink backend, ``status`` and ``preflight`` share it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from typing import NamedTuple, Optional

from ..grid import Cell, cell_center_m, level_altitude_m, nearest_cell


class Sample(NamedTuple):
    """One local NED position in the room's terms, converted once (:meth:`Room.sample`): every check and
    setpoint of a control tick reads it rather than converting the position again."""

    ned_m: tuple[float, float, float]
    x_m: float         # grid frame
    y_m: float
    height_m: float    # above the floor


@dataclass(frozen=True)
class Room:
    """Where the grid sits in local NED. Build it with :func:`room_from_config`."""

    origin_n_m: float
    origin_e_m: float
    heading_deg: float
    altitude_m: float
    cell_size_m: float
    width: int
    height: int
    floor_down_m: float = 0.0
    levels: Optional[int] = None     # a room with altitude levels; None: the 2-D room at altitude_m
    level_spacing_m: float = 0.5
    safe_floor_m: float = 0.0        # a room with levels: the altitude fence's bottom, m above the floor
    ceiling_m: Optional[float] = None  # a room with levels: the fence's top must stay below it, m

    @property
    def _cs(self) -> tuple[float, float]:
        h = math.radians(self.heading_deg)
        return math.cos(h), math.sin(h)

    @property
    def down_m(self) -> float:
        """Local NED down of the flight altitude, m (negative: above the origin)."""
        return self.floor_down_m - self.altitude_m

    def level_altitude_m(self, z: int) -> float:
        """Height above the floor of level ``z`` (a room with levels), m."""
        return level_altitude_m(z, self.altitude_m, self.level_spacing_m)

    @property
    def top_altitude_m(self) -> float:
        """The highest flight altitude: the top level's, or the one flight altitude of a 2-D room, m."""
        return self.altitude_m if self.levels is None else self.level_altitude_m(self.levels)

    def nearest_level_error_m(self, height_m: float) -> float:
        """How far ``height_m`` is from the nearest flight altitude (any level), m."""
        if self.levels is None:
            return abs(height_m - self.altitude_m)
        return min(abs(height_m - self.level_altitude_m(z)) for z in range(1, self.levels + 1))

    def height_m(self, down_m: float) -> float:
        """Height above the floor of a local NED ``down``, m."""
        return self.floor_down_m - down_m

    def sample(self, ned_m: tuple[float, float, float]) -> Sample:
        """A local NED position → grid x, y and the height above the floor, once."""
        x, y = self.ned_to_grid(ned_m[0], ned_m[1])
        return Sample(ned_m, x, y, self.height_m(ned_m[2]))

    def grid_to_ned(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Grid-frame position (m) → local NED (north_m, east_m)."""
        c, s = self._cs
        return self.origin_n_m + x_m * c + y_m * s, self.origin_e_m + x_m * s - y_m * c

    def ned_to_grid(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Local NED (north_m, east_m) → grid-frame position (x_m, y_m)."""
        c, s = self._cs
        dn, de = north_m - self.origin_n_m, east_m - self.origin_e_m
        return dn * c + de * s, dn * s - de * c

    def grid_vel_to_ned(self, vx_mps: float, vy_mps: float) -> tuple[float, float]:
        """Grid-frame velocity (m/s) → (v_north_mps, v_east_mps)."""
        c, s = self._cs
        return vx_mps * c + vy_mps * s, vx_mps * s - vy_mps * c

    def ned_vel_to_grid(self, vn_mps: float, ve_mps: float) -> tuple[float, float]:
        """(v_north_mps, v_east_mps) → grid-frame velocity (m/s)."""
        c, s = self._cs
        return vn_mps * c + ve_mps * s, vn_mps * s - ve_mps * c

    def cell_to_ned(self, cell: Cell) -> tuple[float, float, float]:
        """Centre of ``cell`` at flight altitude (its level's, with levels) in local NED: (north_m, east_m, down_m)."""
        n, e = self.grid_to_ned(*cell_center_m(cell, self.cell_size_m))
        if len(cell) == 3:
            return n, e, self.floor_down_m - self.level_altitude_m(cell[2])
        return n, e, self.down_m

    def ned_to_cell(self, north_m: float, east_m: float, down_m: Optional[float] = None) -> Cell:
        """The cell whose centre is nearest (not clipped to the grid); with levels and ``down_m`` given, the
        nearest level too (1 .. levels: on the ground, the lowest): ``(x, y, z)``."""
        x, y = nearest_cell(*self.ned_to_grid(north_m, east_m), self.cell_size_m)
        if self.levels is None or down_m is None:
            return x, y
        z = int(round((self.height_m(down_m) - self.altitude_m) / self.level_spacing_m)) + 1
        return x, y, min(max(z, 1), self.levels)

    def box_m(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """The grid's floor area in the grid frame, grown by ``margin_m``: (x_min, x_max, y_min, y_max).

        The cells' edges are half a cell outside the outer cell centres."""
        half = self.cell_size_m / 2.0 + margin_m
        return (-half, (self.width - 1) * self.cell_size_m + half,
                -half, (self.height - 1) * self.cell_size_m + half)

    def inside(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        x0, x1, y0, y1 = self.box_m(margin_m)
        return x0 <= x_m <= x1 and y0 <= y_m <= y1

    def describe(self) -> dict:
        """The mapping as plain numbers (for ``status`` and ``preflight``)."""
        n1, e1, d1 = self.cell_to_ned((1, 1))
        nw, ew, _ = self.cell_to_ned((self.width, self.height))
        levels = {} if self.levels is None else {
            "levels": self.levels, "level_altitudes_m": [round(self.level_altitude_m(z), 3)
                                                         for z in range(1, self.levels + 1)],
            "safe_floor_m": self.safe_floor_m, "ceiling_m": self.ceiling_m}
        return {**levels,
            "origin_ned_m": [round(self.origin_n_m, 3), round(self.origin_e_m, 3)],
            "heading_deg": self.heading_deg,
            "altitude_m": self.altitude_m,
            "floor_down_m": round(self.floor_down_m, 3),
            "down_m": round(d1, 3),
            "cell_size_m": self.cell_size_m,
            "cell_1_1_ned_m": [round(n1, 3), round(e1, 3), round(d1, 3)],
            "cell_far_ned_m": [round(nw, 3), round(ew, 3), round(d1, 3)],
        }


def anchored_at(room: Room, north_m: float, east_m: float, cell: Cell) -> Room:
    """``room`` moved (not turned) so that ``cell``'s centre is at local NED ``north_m``, ``east_m``: a team
    vehicle's room frame, anchored where the vehicle stands on its own cell (each autopilot's local NED origin
    is its own, where it booted or got its EKF origin; the grid's heading stays the session's)."""
    dn, de = dataclasses.replace(room, origin_n_m=0.0, origin_e_m=0.0).grid_to_ned(
        *cell_center_m(cell[:2], room.cell_size_m))
    return dataclasses.replace(room, origin_n_m=north_m - dn, origin_e_m=east_m - de)


def room_from_config(cfg) -> Room:
    """The Room of a :class:`~uavq_cli.config.SessionConfig`."""
    g, m = cfg.grid, cfg.mavlink
    if g.levels is not None:
        return Room(m.origin_n_m, m.origin_e_m, m.heading_deg, g.altitude_m, g.cell_size_m, g.width, g.height,
                    levels=g.levels, level_spacing_m=g.level_spacing_m, safe_floor_m=g.floor_m, ceiling_m=g.ceiling_m)
    return Room(m.origin_n_m, m.origin_e_m, m.heading_deg, g.altitude_m, g.cell_size_m, g.width, g.height)


def clamp_velocity_to_box(room: Room, x_m: float, y_m: float, vx_mps: float, vy_mps: float,
                          margin_m: float, lookahead_s: float) -> tuple[float, float]:
    """Limit a grid-frame velocity command so that ``lookahead_s`` of it never aims outside the grid box
    plus ``margin_m``: the point ``p + v·lookahead`` is clipped to the box and the velocity recomputed.

    A vehicle already outside the box is only allowed to move back towards it."""
    x0, x1, y0, y1 = room.box_m(margin_m)
    px, py = x_m + vx_mps * lookahead_s, y_m + vy_mps * lookahead_s
    cx, cy = min(max(px, x0), x1), min(max(py, y0), y1)
    if cx == px and cy == py:
        return vx_mps, vy_mps
    nvx, nvy = (cx - x_m) / lookahead_s, (cy - y_m) / lookahead_s
    # clipping only removes the outward part of the command: it never adds speed or reverses an axis
    return _shrink(vx_mps, nvx), _shrink(vy_mps, nvy)


def _shrink(v: float, clipped: float) -> float:
    if v == 0.0 or (clipped > 0.0) != (v > 0.0):
        return 0.0
    return math.copysign(min(abs(v), abs(clipped)), v)


def mapping_summary(cfg) -> str:
    """One line describing where the grid sits in local NED (for ``status``)."""
    r = room_from_config(cfg)
    n1, e1, _ = r.cell_to_ned((1, 1))
    nw, ew, _ = r.cell_to_ned((r.width, r.height))
    flown = (f"flown {r.altitude_m:g} m above the floor" if r.levels is None else
             f"levels flown {r.altitude_m:g} to {r.top_altitude_m:g} m above the floor (safe floor {r.safe_floor_m:g} m)")
    if cfg.team.vehicles > 1 and cfg.mavlink.mocap is None:  # a team outdoors: each vehicle's own frame
        return (f"each vehicle's room anchored where it stands before takeoff, over the cell it begins on (a team, "
                f"docs/teams.md); grid x heading {r.heading_deg:g}°, {r.cell_size_m:g} m cells, {flown}")
    return (f"cell 1,1 at N {n1:.2f} E {e1:.2f} m, cell {r.width},{r.height} at N {nw:.2f} E {ew:.2f} m, "
            f"grid x heading {r.heading_deg:g}°, {r.cell_size_m:g} m cells, {flown} "
            f"(where the vehicle stands before takeoff)")


def unconfirmed_mapping_warning(name: str, cfg, backend: Optional[str]) -> Optional[str]:
    """A warning when session ``name``, made for the simulator, is flown on a drone (``backend``, the run's
    override) with the grid → room mapping nobody gave (MavlinkConfig's defaults: cell 1,1 at local NED 0,0,
    the grid's x axis east); it is taken silently otherwise."""
    from ..config import MavlinkConfig

    if (backend or cfg.backend) != "mavlink" or cfg.backend == "mavlink":
        return None
    m, default = cfg.mavlink, MavlinkConfig()
    if (m.origin_n_m, m.origin_e_m, m.heading_deg) != (default.origin_n_m, default.origin_e_m, default.heading_deg):
        return None
    return (f"warning: session {name} was made for the simulator and its grid → room mapping was never given: "
            f"flying with cell 1,1 at local NED {default.origin_n_m:g},{default.origin_e_m:g} and the grid's x axis "
            f"heading {default.heading_deg:g}° (east); set the real one with: uavq set {name} --origin N,E "
            f"--heading DEG --backend mavlink")
