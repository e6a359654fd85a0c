"""The moves a MAVLink vehicle flies, and its hover: one PID move to a cell's centre (at its level's altitude,
with levels) with a control tick per fresh LOCAL_POSITION_NED and the vehicle's ``time_boot_ms`` as the clock,
answered with one velocity setpoint (:mod:`.setpoints`); between moves, and whenever the stream has a gap,
the hover towards the hold point.

``--move trajectory`` (:class:`~uavq_cli.config.FlightConfig`): the same move, the same ticks and arrival rule,
but steered by a :class:`~uavq_cli.trajectory.ProfileFollower` in the PID's place. Each move is planned from the
vehicle's position, ground velocity and acceleration (its velocity's change over the latest ticks), and each
tick's profile setpoint, taken :data:`SETPOINT_LEAD_S` ahead of the vehicle's clock for the firmware, goes out as
one position + velocity + acceleration setpoint (:func:`.setpoints.trajectory_setpoint`; the acceleration zero
where :data:`ACCEL_FEED_FORWARD` says so) that the autopilot's own position controller tracks. The hover, the gap
filling and the hold below the minimum rate are the PID's (after such a hold the move is planned again from where
the vehicle is).

:class:`Mover` is what :class:`~.backend.MavlinkBackend` flies with once airborne; the backend's flight
check (fence, battery, estimator, mode) runs on every sample, and raises to end the move.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Callable, Optional

from ..config import ControllerConfig, FlightConfig, MavlinkConfig
from ..errors import BackendError, MoveFailed
from ..flight import Move, MoveController
from ..grid import Cell, Grid, cell_center_m, format_cell
from ..pid import PID
from ..records import StopReason
from ..trajectory import DEFAULT_PROFILE, FALL_BEHIND_M, ProfileFollower, plan_move
from .link import Link
from .room import Room, Sample
from .safety import Fault
from .setpoints import Hover, trajectory_setpoint, velocity_setpoint
from .streams import MIN_POSITION_RATE_HZ
from .velocity_bias import SetpointTrim

# How far ahead of the vehicle's clock a profiled move's setpoint is streamed, per firmware (vehicle s): the lag
# of the autopilot's own tracking, measured (docs/moves.md). ArduCopter GUIDED shapes the target it is sent with
# its jerk limit (PSC_JERK_XY, 5 m/s³ by default) before its position controller tracks it; on 4.7 SITL the
# vehicle ran 0.35-0.45 s behind the setpoint on moves from rest, and 0.3 s ahead took the median move from 1.70 s
# to 1.50 s with no overshoot (0.45 s: no better). PX4 1.16 SITL's ground velocity follows the setpoint's
# velocity 0.15-0.2 s late (cross-correlated per tick over 18 moves): 0.2 s ahead, with the trim below at 2/s,
# took its median / p90 from 1.80-1.88 / 2.35-2.75 s to 1.55-1.65 / 1.90-2.20 s (5 runs; one move in 72 went
# 0.18 m past its target); 0.3 s was no better, and a lead alone, untrimmed, worse (0.3 s: 0.22 m overshoot).
SETPOINT_LEAD_S = {"ardupilot": 0.6, "px4": 0.2}
# Whether a profiled move's setpoint carries the profile's acceleration as a feed-forward, per firmware. Not to
# ArduCopter: GUIDED integrates the target it was last sent forward with that acceleration until the next one
# comes (AC_PosControl's input_pos_vel_accel, up to GUID_TIMEOUT, 3 s), so a companion computer that stalls for a
# second mid-move has the target run away at a growing speed (on SITL at 10x under load: 1.19 m past a cell, the
# geofence landed it). Without it a stall runs on at the last velocity, as the paper's velocity commands do; the
# longer lead makes up the lag: 4.7 SITL, 18 moves, median / p90 1.50 / 1.70 s twice (with it, lead 0.3 s:
# 1.50-1.55 / 1.70-1.80 s; without it at lead 0.3 s 1.63 / 2.05 s, 0.45 s 1.55 / 1.90 s). PX4 holds its last
# setpoint (no integration) until its offboard-loss failsafe.
ACCEL_FEED_FORWARD = {"ardupilot": False, "px4": True}
# The position trim of a profiled move, per firmware: (gain 1/s, bound m), uavq_cli.drone.velocity_bias.SetpointTrim.
# PX4 flies MPC_XY_P × (setpoint − position) + the feed-forward against a velocity estimate that SIH leaves 0.2-0.65
# m/s off its position's motion, changing within seconds: the offset correction follows it about a second late
# and the vehicle stands (what is left) / MPC_XY_P off. The trim, the integral of the setpoint's lead over the vehicle
# reset each move, aims it that much further: on PX4 1.16 SITL the p90 went from 2.8-3.55 s to 2.05-2.55 s (gain 1),
# and with the 0.2 s lead above gain 2 beat gain 1 (docs/moves.md). The bound stays under half a cell (below, at
# most TRIM_BOUND_CELLS of one): past it a trimmed setpoint for an edge cell lies outside the grid's box, where
# trajectory_setpoint clips it and drops its braking feed-forward (bound 0.6 m on 1 m cells, PX4 SITL: up to 0.41 m
# of overshoot and a 5.6 s move). Gain 0: none (ArduCopter tracks its setpoint; its lag is the lead's).
SETPOINT_TRIM = {"ardupilot": (0.0, 0.0), "px4": (2.0, 0.4)}
TRIM_BOUND_CELLS = 0.4
# the start acceleration of a profiled move is the velocity's change over at least this long (vehicle time, s),
# from the latest control ticks; none when those are older than ACCEL_WINDOW_MAX_S (a pause, a hold)
ACCEL_WINDOW_S = 0.1
ACCEL_WINDOW_MAX_S = 0.4
# two control ticks further apart than this (vehicle s; ten samples at the minimum rate) had no supervision
# between them: that time does not count towards the move's timeout (flight.MoveController's max_gap_s). A
# stream under the minimum rate is the hold's (_hold_while_slow); a link silent for link_timeout_s is lost
UNSUPERVISED_GAP_S = 10.0 / MIN_POSITION_RATE_HZ
# A move whose vehicle has not moved STILL_M over the ground (the room's axes) in STILL_S of supervised flight (the
# ticks' own intervals; a gap past UNSUPERVISED_GAP_S, when nothing was commanded, neither counts nor restarts it),
# while it is more than STILL_FAR_D times d from its target, ends at once instead of at its timeout: the vehicle is
# standing on something while its autopilot thinks it flies (PX4 SIH, whose height estimate read high, flew "1 m
# up" on its floor for 24 s, frozen, until the 30 s timeout), or it is caught (a tether, a net). A vehicle near its
# target with a steady error (a PD settling an offset away) is never judged still: twice d is 0.6 m
STILL_S = 5.0
STILL_M = 0.1
STILL_FAR_D = 2.0


class Mover:
    """Moves and the hover over one link (see the module docstring). ``room`` is replaced when the floor is
    taken where the vehicle stands; ``check_flight(sample)`` raises to end a move."""

    def __init__(self, link: Link, room: Room, grid: Grid, controller_cfg: ControllerConfig,
                 mavlink_cfg: MavlinkConfig, check_flight: Callable[[Optional[Sample]], None],
                 flight: Optional[FlightConfig] = None):
        self.link, self.grid = link, grid
        self.flight = flight or FlightConfig()
        self.profiled = self.flight.move == "trajectory"
        self.profile = DEFAULT_PROFILE  # (bench/sitl_fit.py flies the trapezoid too, to measure one against the other)
        self.controller_cfg, self.mavlink_cfg = controller_cfg, mavlink_cfg
        self._room, self._hold_m = room, None
        self.check_flight = check_flight
        ctl = controller_cfg
        self.pid = PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)
        # a room with altitude levels: every move is flown on the 3-D error (the vertical velocity setpoint
        # from the PID), arriving inside the sphere of radius d; a flat room at its one altitude
        self.three_d = grid.dims == 3
        self.last_cell: Optional[Cell] = None
        self._vel_ticks: deque = deque(maxlen=8)  # (vehicle time s, velocity) of the latest control ticks
        self._trim: Optional[SetpointTrim] = None  # a profiled move's position trim (SETPOINT_TRIM), if any
        self._no_accel: Optional[tuple[float, ...]] = None  # the zero acceleration sent instead (ACCEL_FEED_FORWARD)
        self._push_hover()

    # the room and the hold point are handed to the link as a Hover whenever either changes (one way: the
    # link never calls back)
    @property
    def room(self) -> Room:
        return self._room

    @room.setter
    def room(self, room: Room) -> None:
        self._room = room
        self._push_hover()

    @property
    def hold_m(self) -> Optional[tuple[float, ...]]:
        """Where a hover holds, grid m (with levels: x, y and the height above the floor)."""
        return self._hold_m

    @hold_m.setter
    def hold_m(self, hold_m: Optional[tuple[float, ...]]) -> None:
        self._hold_m = hold_m
        self._push_hover()

    def _push_hover(self) -> None:
        self.link.hover = Hover(self._room, self._hold_m, self.mavlink_cfg, position_hold=self.profiled)

    @property
    def tel(self):
        return self.link.tel

    # ------------------------------------------------------------------ where it is, where it holds
    def position_m(self, at: Optional[Sample] = None) -> tuple[float, ...]:
        """Where the vehicle is (``at``, or the latest position) in the room's axes: grid x, y (m) and, with
        levels, the height above the floor."""
        at = at or self.room.sample(self.tel.ned_m)
        return (at.x_m, at.y_m, at.height_m) if self.three_d else (at.x_m, at.y_m)

    def velocity_m(self) -> tuple[float, ...]:
        """The vehicle's latest velocity over the ground in the room's axes (m/s): the estimate less its measured
        offset from the position's motion (:mod:`.velocity_bias`)."""
        (vn, ve, vd), (bn, be, bd) = self.tel.vel_ned_mps, self.tel.vel_bias_ned_mps
        vel = self.room.ned_vel_to_grid(vn - bn, ve - be)
        return (*vel, bd - vd) if self.three_d else vel

    def target_m(self, cell: Cell) -> tuple[float, ...]:
        """The centre of ``cell`` in grid m, with levels at its level's height above the floor."""
        x, y = cell_center_m(cell, self.room.cell_size_m)
        return (x, y, self.room.level_altitude_m(cell[2])) if self.three_d else (x, y)

    def hold_here(self) -> None:
        """Hold where the vehicle is (control just taken); with levels, at the level nearest to it (the lowest,
        on the ground)."""
        at, room = self.room.sample(self.tel.ned_m), self.room
        hold = (at.x_m, at.y_m)
        if self.three_d:
            z = min(range(1, room.levels + 1), key=lambda k: abs(room.level_altitude_m(k) - at.height_m))
            hold = (*hold, room.level_altitude_m(z))
        self.hold_m = hold

    def send_hold(self) -> None:
        self.link.send_hold()

    # ------------------------------------------------------------------ flying
    def reposition(self, cell: Cell, on_info: Callable[[str], None]) -> None:
        """Fly to ``cell``'s centre before the first learning step (not a learning step). From inside the
        grid the flight goes cell by cell around obstacle cells, never across them."""
        if not self.grid.is_free(cell):
            raise BackendError(f"cell {format_cell(cell)} is not a free cell of the grid")
        far_m = math.dist(self.position_m(), self.target_m(cell))
        here = self.room.ned_to_cell(*self.tel.ned_m)  # (x, y), or (x, y, level) in a room with levels
        if far_m > self.controller_cfg.radius_m:
            on_info(f"repositioning to cell {format_cell(cell)} (not a learning step)")
        # from outside the grid (or an obstacle cell), or with no free path, the flight is straight
        for waypoint in (self.grid.path(here, cell) or [here, cell])[1:-1]:
            self.fly_to(waypoint)
        self.fly_to(cell)

    def fly_to(self, cell: Cell) -> Move:
        """One PID move to ``cell``'s centre (at its level's altitude in a room with levels), a control tick
        per LOCAL_POSITION_NED; arrival inside the radius d (the sphere, with levels)."""
        ctl, tel = self.controller_cfg, self.tel
        target_m = self.target_m(cell)
        self.hold_m = target_m  # a gap in the stream (a commit) hovers towards the target, then over it
        self.link.pump(0.0)  # drain: control only on fresh samples (and plan from the latest)
        mc = MoveController(self._steer(target_m), target_m, ctl.radius_m, ctl.dwell_s, ctl.move_timeout_s,
                            max_gap_s=UNSUPERVISED_GAP_S)
        try:
            pos = self._fly(mc, cell, target_m)
        finally:
            self.link.track = None  # (a profiled move's setpoint fills gaps only while it flies)
        self.send_hold()  # zero velocity (a trajectory: the target, held) the moment the move completes
        self.last_cell = cell
        vel = self.room.ned_vel_to_grid(*tel.vel_ned_mps[:2])
        if self.three_d:
            vel = (*vel, -tel.vel_ned_mps[2])
        return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                    end_pos_m=pos, end_vel_mps=vel)

    def _fly(self, mc: MoveController, cell: Cell, target_m: tuple[float, ...]) -> tuple[float, ...]:
        """The control ticks of one move until it arrives (raises when it fails); where it ended."""
        tel = self.tel
        seq = tel.position_seq
        still = None  # (position, supervised s since): where the vehicle last moved STILL_M from, and how long ago
        while True:
            seq = self.wait_fresh_position(seq)
            if self.link.streams.position_too_slow():
                seq = self._hold_while_slow(mc, cell, seq)
                still = None
                if self.profiled:  # the profile's clock stood still while the vehicle hovered: plan again
                    mc.pid = self._steer(target_m)
            at = self.room.sample(tel.ned_m)  # the sample this tick runs on, converted once
            self.check_flight(at)
            pos = self.position_m(at)
            try:
                cmd = mc.tick(tel.t_boot_s, *pos)
            except TimeoutError as exc:
                raise self._ended(mc, f"move to cell {format_cell(cell)} timed out: {exc}; the vehicle is "
                                      f"hovering") from None
            if cmd is None:
                break
            if still is None or math.dist(pos, still[0]) > STILL_M:
                still = (pos, 0.0)
            else:
                still = (still[0], still[1] + mc.supervised_dt_s)  # (a gap's time: unseen, not counted)
                if still[1] >= STILL_S and (short_m := math.dist(pos, target_m)) > \
                        STILL_FAR_D * self.controller_cfg.radius_m:
                    raise self._ended(
                        mc, f"move to cell {format_cell(cell)} stopped: the vehicle has not moved {STILL_M:g} m in "
                            f"{still[1]:.1f} s, {short_m:.2f} m short of its target, although its "
                            f"autopilot says it flies: it stands on the floor (a height estimate that reads high: "
                            f"fly higher, docs/drone.md) or is caught on something")
            if self.profiled:
                self._vel_ticks.append((tel.t_boot_s, self.velocity_m()))
                if self._trim is not None:  # (the fall-back's hold of the target too)
                    cmd = (self._trim.update(tel.t_boot_s, cmd[0], pos), cmd[1], cmd[2])
                if self._no_accel is not None:
                    cmd = (cmd[0], cmd[1], self._no_accel)
                self.link.track = sp = trajectory_setpoint(self.room, cmd, self.mavlink_cfg)
                self.link.send_setpoint_pva_ned(sp)
            else:
                self.link.send_setpoint_ned(*velocity_setpoint(self.room, at, cmd, self.mavlink_cfg))
        return pos

    def _ended(self, mc: MoveController, text: str) -> MoveFailed:
        """A move that ends without arriving (timed out, standing still, held too long): the autopilot holds the
        target from here (no profile filling the gaps), and the MoveFailed to raise, its trajectory so far."""
        self.link.track = None
        self.send_hold()
        return MoveFailed(text, reason=StopReason.TIMEOUT, trajectory=mc.trajectory, safe=True)

    def _steer(self, target_m: tuple[float, ...]):
        """What steers a move to ``target_m``: the paper's PID, or (``--move trajectory``) a profile planned from
        the vehicle's latest position, ground velocity and acceleration inside ``--max-speed`` and ``--max-accel``,
        streamed the firmware's lead ahead."""
        if not self.profiled:
            return self.pid
        pos, ctl = self.position_m(), self.controller_cfg
        speed = ctl.max_speed_mps
        if len(pos) == 3 and abs(target_m[2] - pos[2]) > ctl.radius_m:
            # a climb or a descent (a level change, a reposition after the takeoff) keeps the PID's vertical clamp:
            # at --max-speed ArduCopter SITL rose 0.5 m past a level, to the altitude fence
            speed = min(speed, self.mavlink_cfg.max_vertical_speed_mps)
        vel = self.velocity_m()
        plan = plan_move(pos, vel, target_m, speed, self.flight.max_accel_mps2, self.profile,
                         a0_mps2=self._acceleration(vel))
        fw = self.link.firmware.key if self.link.firmware else None  # (None: the tables' defaults)
        gain_per_s, bound_m = SETPOINT_TRIM.get(fw, (0.0, 0.0))
        bound_m = min(bound_m, TRIM_BOUND_CELLS * self.room.cell_size_m)
        self._trim = SetpointTrim(gain_per_s, bound_m) if gain_per_s > 0.0 else None  # each move its own
        self._no_accel = None if ACCEL_FEED_FORWARD.get(fw, True) else (0.0,) * len(pos)
        return ProfileFollower(plan, FALL_BEHIND_M, SETPOINT_LEAD_S.get(fw, 0.0))

    def _acceleration(self, vel: tuple[float, ...]) -> Optional[tuple[float, ...]]:
        """The vehicle's acceleration now (m/s², the room's axes) from its velocity ``vel`` against the newest
        control tick at least :data:`ACCEL_WINDOW_S` older, at most ``--max-accel`` in size; None without such
        a tick (the first move, after a pause)."""
        now = self.tel.t_boot_s
        for t, v in reversed(self._vel_ticks):
            dt = now - t
            if dt >= ACCEL_WINDOW_S:
                if dt > ACCEL_WINDOW_MAX_S or len(v) != len(vel):
                    return None
                acc = [(a - b) / dt for a, b in zip(vel, v)]
                norm, limit = math.sqrt(sum(x * x for x in acc)), self.flight.max_accel_mps2
                return tuple(x * limit / norm for x in acc) if norm > limit else tuple(acc)
        return None

    def _hold_while_slow(self, mc: MoveController, cell: Cell, seq: int) -> int:
        """LOCAL_POSITION_NED arrives under the minimum control rate (another ground station lowered it; the
        link asks again): fly no move on it. Hover where the vehicle is, on every sample, until the rate is
        back; the move's clock then goes on (its timeout extended by the hold, no derivative across the gap).
        Held longer than a move's timeout: the move fails, hovering. Returns the sample the move resumes on."""
        tel, streams = self.tel, self.link.streams
        start_s, target_m = tel.t_boot_s, self.hold_m
        self.hold_m = self.position_m()
        self.link.track = None  # the hover fills the gaps now (a profiled move plans again after it)
        try:
            while streams.position_too_slow():
                at = self.room.sample(tel.ned_m)
                self.check_flight(at)
                self.send_hold()
                if tel.t_boot_s - start_s > self.controller_cfg.move_timeout_s:
                    raise self._ended(
                        mc, f"move to cell {format_cell(cell)} held {tel.t_boot_s - start_s:.1f} s: "
                            f"LOCAL_POSITION_NED stayed at {tel.position_rate_hz:.1f} Hz, under the "
                            f"{MIN_POSITION_RATE_HZ:g} Hz minimum (another ground station setting its rate, or a link "
                            f"too slow for it); the vehicle is hovering")
                seq = self.wait_fresh_position(seq)
        finally:
            self.hold_m = target_m
        mc.timeout_s += tel.t_boot_s - start_s
        mc.last_t = None  # the first tick after the hold takes no derivative across it
        return seq

    def wait_fresh_position(self, seq: int) -> int:
        """Pump until a LOCAL_POSITION_NED newer than ``seq`` arrives; its sequence number. Every move waits
        here for the sample its next control tick runs on."""
        tel, link_timeout_s = self.tel, self.mavlink_cfg.link_timeout_s
        # wake at least every 3 control periods (vehicle time) without a sample, so that a stream another ground
        # station slowed is noticed and asked for again (the link's Streams.keep) before its next slow sample
        wake_s = min(0.05, 3.0 / (self.link.position_rate_hz * tel.clock_ratio))
        while tel.position_seq == seq:
            self.link.pump(wake_s)
            if not tel.armed:  # disarmed under us (the heartbeat says so before any position does)
                self.check_flight()
            now = time.monotonic()
            if now - tel.position_wall > link_timeout_s and now - tel.rx_wall < link_timeout_s / 2.0:
                # the estimate is gone while the rest of the telemetry still arrives: land. A link that went
                # silent as a whole is the pump's to call (link_lost): its last position came within a
                # sample of its last message, so this never fires first
                raise Fault(StopReason.POSITION_LOST, f"no LOCAL_POSITION_NED from {self.link.url} for "
                                                      f"{link_timeout_s:g} s (position estimate lost)")
        return tel.position_seq
