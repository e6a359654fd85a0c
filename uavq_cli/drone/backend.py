"""The MAVLink drone backend: fly a session on ArduPilot Copter (GUIDED) or PX4 (OFFBOARD).

:class:`MavlinkBackend` is the flight sequence — preflight, takeoff (or taking over a vehicle hovering at
the flight altitude), repositioning, moves, landing, and making the vehicle safe when something fails —
over the pieces of this package: the :mod:`.link` (connection, pump, heartbeat, commands, waits), its
:mod:`.telemetry`, the :mod:`.firmware` (where ArduPilot and PX4 differ), the :mod:`.safety` checks, the
:mod:`.setpoints` it sends and the :mod:`.room` that places the grid in the autopilot's local NED frame.

Every move is the same :class:`~uavq_cli.flight.MoveController` the simulator uses, driven by each
LOCAL_POSITION_NED message with the vehicle's own ``time_boot_ms`` as the clock (so a simulator running
faster than real time flies the same way), and answered with one velocity-only setpoint. While it waits
(mode change, arm, climb) and whenever the setpoint stream has a gap, the link sends the backend's hover.

Safety (docs/drone.md): a geofence clips every setpoint and lands the vehicle if the measured position
leaves the grid's box plus a margin; low battery, a lost position estimate and Ctrl-C land it; a silent
link abandons the move and leaves the vehicle to the autopilot's GCS failsafe; a pilot or failsafe taking
the vehicle out of uavq's mode stops uavq without a command. Every failure raises MoveFailed (never
committed, with its StopReason and whether the vehicle was left safe) or BackendError, each with one line.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NoReturn, Optional

from ..backend import Owned
from ..config import SessionConfig
from ..errors import BackendError, MoveFailed
from ..flight import Move, MoveController
from ..grid import Cell, cell_center_m, format_cell
from ..pid import PID
from ..records import StopReason, VehicleState
from . import safety
from .extnav import ExternalNav
from .link import PROGRESS_EVERY_S, Link, LinkLost
from .protocol import mav
from .room import Room, room_from_config
from .safety import ON_GROUND_M, Fault
from .setpoints import hold_setpoint, velocity_setpoint
from .telemetry import Telemetry

MIN_SETPOINT_RATE_HZ = 10.0
PREARM_POKE_EVERY_S = 5.0   # preflight asks ArduPilot to run its pre-arm checks (and say why) this often
EKF_REPORT_WAIT_S = 2.0     # wall seconds to wait for a first estimator report before going without it


class MavlinkBackend(Owned):
    """A MAVLink autopilot behind the Backend protocol. ``connect`` is a pymavlink URL (``tcp:HOST:PORT``,
    ``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``, ``/dev/ttyACM0:57600``). Nothing happens until
    :meth:`begin` (or :meth:`preflight`)."""

    name = "mavlink"

    def __init__(self, cfg: SessionConfig, connect: str):
        self.cfg, self.url = cfg, connect
        self.mavlink_cfg = cfg.mavlink
        self.controller_cfg = ctl = cfg.controller
        self.room: Room = room_from_config(cfg)
        self.grid = cfg.grid.to_grid()
        # a room with altitude levels: every move is flown on the 3-D error (the vertical velocity setpoint
        # from the PID), arriving inside the sphere of radius d; a flat room at its one altitude
        self.three_d = self.grid.dims == 3
        self.pid = PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)
        self.link = Link(connect, cfg.mavlink, position_rate_hz=max(ctl.rate_hz, MIN_SETPOINT_RATE_HZ))
        self.link.hold = self._send_hold
        self.link.on_reboot = self._on_reboot
        # no GPS: the EKF origin, home and the mocap bridge (nothing happens without mocap or a "no GPS")
        self.extnav = ExternalNav(self.link, cfg.mavlink, on_info=lambda text: self.on_info(text))
        self._prearm_poked = 0.0
        self._airborne = False
        self._link_lost = False
        self._released = False
        self._ended = False
        self._waiting_position = False
        self.last_cell: Optional[Cell] = None
        # where a hover holds, grid m (with levels: x, y and the height above the floor)
        self._hold_grid_m: Optional[tuple[float, ...]] = None

    @property
    def tel(self) -> Telemetry:
        """What the vehicle last said."""
        return self.link.tel

    @property
    def firmware(self):
        return self.link.firmware

    @property
    def on_info(self) -> Callable[[str], None]:
        return self.link.on_info

    @on_info.setter
    def on_info(self, fn: Callable[[str], None]) -> None:
        self.link.on_info = fn

    @property
    def live_position_m(self) -> Optional[tuple[float, float]]:
        """The latest LOCAL_POSITION_NED in grid metres (takeoff, moves, landing alike); with levels
        ``(x, y, height above the floor)``."""
        if self.tel.ned_m is None:
            return None
        return self._grid_pos_m()

    # ------------------------------------------------------------------ the protocol
    def begin(self, cell: Cell, resume_state: VehicleState | None, on_info=None) -> None:
        """Connect, preflight, take off (or take over a vehicle hovering at altitude), fly to ``cell``.
        ``resume_state`` is ignored: a real vehicle is wherever it is."""
        if on_info is not None:
            self.on_info = on_info
        if self._link_lost:
            raise BackendError(f"the MAVLink link {self.url} was lost; reconnect with a new command")
        if self._released:
            raise BackendError("the vehicle was taken over by a pilot or a failsafe; start a new command")
        self._ended = False
        try:
            self.link.open()
            self.extnav.start()
            if not self._airborne:
                self._preflight_and_takeoff()
            try:
                self._reposition(cell)
            except MoveFailed as exc:
                if exc.reason != StopReason.TIMEOUT:
                    raise
                self._abort(StopReason.TIMEOUT, f"repositioning to cell {format_cell(cell)} failed: {exc}")
        except KeyboardInterrupt:
            self._abort(StopReason.INTERRUPTED, "interrupted (Ctrl-C) before the first move")
        except LinkLost as exc:
            self._lost(exc)
        except Fault as exc:
            self._abort(exc.reason, str(exc))
        except BackendError:
            self._make_safe()
            raise

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        if self.link.conn is None or not self._airborne:
            raise BackendError("begin() first: the vehicle is not flying under uavq")
        if not self.grid.is_free(target):
            raise BackendError(f"cell {format_cell(target)} is not a free cell of the grid")
        try:
            return self._fly_to(target)
        except KeyboardInterrupt:
            self._abort(StopReason.INTERRUPTED, f"interrupted (Ctrl-C) during the move to {format_cell(target)}")
        except LinkLost as exc:
            self._lost(exc)
        except Fault as exc:
            self._abort(exc.reason, f"{exc} during the move to {format_cell(target)}")

    def end(self, land: bool = True) -> None:
        """Hover; land and wait for the disarm unless ``land`` is False (then the vehicle is handed to a
        mode that holds without setpoints: PX4 AUTO.LOITER; ArduPilot holds in GUIDED)."""
        self._ended = True
        if self.link.conn is None or self._link_lost or self._released or not self._airborne:
            return
        try:
            self._send_hold()
            if land:
                self._land_and_wait()
            else:
                self.link.streaming = False
                self.firmware.leave_hovering(self.link)
                self.on_info("left hovering at the flight altitude (--no-land)")
        except LinkLost as exc:
            self._link_lost = True
            self.link.streaming = False
            raise BackendError(f"link lost while ending the flight: {exc}") from None
        except KeyboardInterrupt:
            raise MoveFailed("interrupted (Ctrl-C) while landing: the landing was commanded",
                             reason=StopReason.INTERRUPTED, safe=False) from None

    def close(self) -> None:
        """Stop every stream uavq started and release the link. A vehicle still flying under uavq
        without :meth:`end` (an exception elsewhere) is told to land first."""
        if self.link.conn is None:
            return
        if self._airborne and not self._ended and not self._link_lost and not self._released:
            try:
                self._send_hold()
                self._land_and_wait()
            except (Exception, KeyboardInterrupt):
                pass
        self.extnav.close()
        self.link.close()

    # ------------------------------------------------------------------ preflight report
    def preflight(self, on_info=None, wait_s: float = 3.0, until_ready: bool = False) -> safety.Readiness:
        """Connect and report link, firmware, mode, armed state, position estimate, EKF and battery,
        without flying. Waits up to ``wait_s`` (wall) for the telemetry; with ``until_ready``, until
        nothing stands in the way of a flight (then ``wait_s`` is the deadline), saying what is pending
        whenever that changes and every few seconds."""
        if on_info is not None:
            self.on_info = on_info
        link = self.link
        try:
            link.open()
            self.extnav.start()  # GPS_RAW_INT too: what the GPS is doing, and whether there is one
            if self.mavlink_cfg.mocap:
                self.extnav.read_params()
            # the telemetry, and with mocap the first poses and the vehicle's clock rate: one deadline for all
            have_all = lambda: (self.tel.ned_m is not None and self.tel.ekf_flags is not None  # noqa: E731
                                and self.tel.has_battery_report and self.extnav.have_first_poses())
            if until_ready:
                said = {"text": None, "at": 0.0}

                def pending() -> bool:
                    problems = self._readiness().problems
                    if not problems and not self.extnav.have_first_poses():
                        problems = ["measuring the mocap stream"]  # a report on a rate window, not on 3 poses
                    text = "; ".join(problems)
                    now = time.monotonic()
                    if problems and (text != said["text"] or now - said["at"] >= PROGRESS_EVERY_S):
                        said.update(text=text, at=now)
                        extra = f" (GPS: {self.tel.gps})" if self.tel.gps else ""
                        self.on_info(f"waiting: {text}{extra}")
                    return not problems

                link.wait(pending, "the vehicle to be ready", wall_s=wait_s, fail=False, check=self._tend_preflight)
            else:
                link.wait(have_all, "telemetry", wall_s=wait_s, fail=False, check=self._tend_preflight)
                # a last word from the autopilot on arming (ArduPilot says its PreArm reasons when asked)
                link.wait(lambda: False, "the pre-arm checks", wall_s=0.5, fail=False, check=self._tend_preflight)
        except LinkLost as exc:
            raise BackendError(f"link lost during preflight: {exc}") from None
        return self._readiness()

    def write_params(self) -> list[str]:
        """Connect and set the autopilot's external-navigation parameters (each read back); what changed."""
        try:
            self.link.open()
            return self.extnav.write_params()
        except LinkLost as exc:
            raise BackendError(f"link lost while writing parameters: {exc}") from None

    def _tend_preflight(self) -> None:
        """Every wait before a flight: the classic streams if needed, the origin and home, and (ArduPilot,
        disarmed) its pre-arm checks run now and then so their reasons come as STATUSTEXT."""
        self.link.legacy_streams()
        self.extnav.tend()
        now = time.monotonic()
        if self.firmware.runs_prearm_checks and not self.tel.armed and now - self._prearm_poked >= PREARM_POKE_EVERY_S:
            self._prearm_poked = now
            self.link.command_nowait(mav.MAV_CMD_RUN_PREARM_CHECKS)

    def _readiness(self) -> safety.Readiness:
        report = safety.readiness(self.tel, self.firmware, self.room, self.mavlink_cfg).with_link(
            self.url, self.link.system_id)
        mocap = self.extnav.flight_problem() or self.extnav.agreement_problem()
        extra = self.extnav.origin_problems() + ([mocap] if mocap else []) + self.extnav.param_problems()
        tel = self.tel
        return report.with_extnav(self.mavlink_cfg.gps_origin, None if tel.origin is None else list(tel.origin),
                                  None if tel.home is None else list(tel.home), self.extnav.report(),
                                  self.extnav.params, extra)

    # ------------------------------------------------------------------ flight phases
    def _preflight_and_takeoff(self) -> None:
        self.extnav.wait_settled(self.mavlink_cfg.position_timeout_s)
        self._wait_position()
        self._wait_ekf()
        self.link.wait(lambda: self.tel.has_battery_report, "a battery report (SYS_STATUS)",
                       wall_s=self.mavlink_cfg.command_timeout_s, fail=False)
        problem = safety.battery_problem(self.tel, self.mavlink_cfg)
        alt = self._altitude_m()
        if problem and self.tel.armed and alt > ON_GROUND_M:
            raise Fault(StopReason.LOW_BATTERY, f"preflight: {problem}")  # already flying: land it
        if problem:
            raise BackendError(f"preflight: {problem}; swap the battery and try again")
        # hovering at the flight altitude (with levels: at one of the levels', e.g. left there by --no-land)
        at_altitude = self.room.nearest_level_error_m(alt) <= self.mavlink_cfg.altitude_tolerance_m
        if self.tel.armed and at_altitude:
            self.on_info(f"taking over a vehicle hovering at {alt:.2f} m")
            self._take_control()
        elif self.tel.armed and alt > ON_GROUND_M:
            raise BackendError(f"preflight: the vehicle is armed {alt:.2f} m up, neither on the ground nor "
                               f"hovering at the flight altitude {self.room.altitude_m:g} m; land it first")
        else:
            self._set_floor()
            self._check_outside_fence_on_ground()
            self._wait_extnav()
            self._wait_prearm()
            self._take_control()
            self._arm()
            self._takeoff()
        self._airborne = True

    def _wait_position(self) -> None:
        self._waiting_position = True
        try:
            self.link.wait(lambda: self.tel.ned_m is not None, "a local position estimate (LOCAL_POSITION_NED)",
                           wall_s=self.mavlink_cfg.position_timeout_s, check=self._tend_preflight,
                           progress=self._position_progress)
        finally:
            self._waiting_position = False

    def _position_progress(self) -> str:
        return "; ".join(self.extnav.arming_problems()) or "the EKF needs its origin / external navigation"

    def _ekf_problem(self) -> Optional[str]:
        return safety.ekf_takeoff_problem(self.tel, self.firmware)

    def _wait_ekf(self) -> None:
        """A healthy estimator before flying: wait for its first report (an autopilot that sends none is
        flown on LOCAL_POSITION_NED alone, and said so), then for its position flags and variances."""
        if not self.link.wait(lambda: self.tel.ekf_flags is not None, "an estimator status report",
                              wall_s=EKF_REPORT_WAIT_S, fail=False):
            self.on_info("no EKF status report from the autopilot: relying on LOCAL_POSITION_NED alone")
            return
        if self.tel.ekf_variance is not None and self.tel.ekf_variance > safety.EKF_VARIANCE_MAX:
            self.on_info(f"waiting for the EKF's variance ({self.tel.ekf_variance:.2f}) to come below "
                         f"{safety.EKF_VARIANCE_MAX:g}")
        if not self.link.wait(lambda: self._ekf_problem() is None, "a healthy EKF",
                              wall_s=self.mavlink_cfg.position_timeout_s, fail=False, check=self._tend_preflight,
                              progress=lambda: self._ekf_problem() or ""):
            raise BackendError(f"preflight: {self._ekf_problem()}; check the mocap feed / external navigation")

    def _set_floor(self) -> None:
        """Take the floor as where the vehicle stands now (disarmed, on the ground): a barometric altitude
        drifts, so the local origin's level is not the floor (PX4 SITL sits 0.5 m off it)."""
        down = self.tel.ned_m[2]
        self.room = dataclasses.replace(self.room, floor_down_m=down)
        if abs(down) > ON_GROUND_M:
            self.on_info(f"the floor is where the vehicle stands: {-down:.2f} m above the local origin's level; "
                         f"flying at {self.room.altitude_m:g} m above it (down {self.room.down_m:.2f} m)")

    def _check_outside_fence_on_ground(self) -> None:
        x, y = self._grid_xy()
        margin = self.mavlink_cfg.fence_margin_m
        if not self.room.inside(x, y, margin):
            raise BackendError(f"preflight: the vehicle stands at grid ({x:.2f}, {y:.2f}) m, outside the grid's box "
                               f"+ {margin:g} m: check origin_n_m/origin_e_m/heading_deg")

    def _wait_extnav(self) -> None:
        """No GPS: the origin and home confirmed, and the mocap stream healthy, before arming."""
        ext = self.extnav
        if not ext.responsible and ext.bridge is None:
            return
        ok = self.link.wait(lambda: not ext.arming_problems(), "the EKF origin, home and mocap stream",
                            wall_s=self.mavlink_cfg.prearm_timeout_s, fail=False, check=self._tend_preflight,
                            progress=lambda: "; ".join(ext.arming_problems()))
        if not ok:
            raise BackendError(f"preflight: {'; '.join(ext.arming_problems())}")

    def _wait_prearm(self) -> None:
        if not self.tel.sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK:
            return  # PX4 does not report it: its arming answer will explain a failure
        ok = self.link.wait(lambda: not safety.prearm_failing(self.tel), "the pre-arm checks",
                            wall_s=self.mavlink_cfg.prearm_timeout_s, fail=False, check=self._tend_preflight,
                            progress=lambda: self.tel.texts[-1] if self.tel.texts else "no STATUSTEXT yet")
        if not ok:
            self.on_info("pre-arm checks still failing; trying to arm anyway")

    def _take_control(self) -> None:
        """The firmware's control mode with the hold setpoints flowing as it needs them. Hovers hold the
        spot where control was taken until the first move."""
        self._hold_grid_m = self._grid_xy()
        if self.three_d:  # hold the level nearest to where it is (the lowest, on the ground)
            h = self._altitude_m()
            z = min(range(1, self.room.levels + 1), key=lambda k: abs(self.room.level_altitude_m(k) - h))
            self._hold_grid_m = (*self._hold_grid_m, self.room.level_altitude_m(z))
        self.firmware.take_control(self.link)

    def _arm(self) -> None:
        self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "arming", 1.0)
        self.link.wait(lambda: self.tel.armed, "the armed flag in HEARTBEAT", wall_s=self.mavlink_cfg.command_timeout_s)
        self.on_info(f"armed ({self.firmware.name})")

    def _takeoff(self) -> None:
        """The firmware's takeoff, then a wait until the flight altitude is reached and the climb has
        stopped (a setpoint during ArduPilot's takeoff would abort it); from then on uavq streams."""
        target = self.room.altitude_m
        self.firmware.take_off(self.link, target)
        self.on_info(f"taking off to {target:g} m")
        tolerance = self.mavlink_cfg.altitude_tolerance_m
        reached = lambda: (self._altitude_m() >= target - tolerance  # noqa: E731
                           and abs(self.tel.vel_ned_mps[2]) < 0.1)
        self.link.wait(reached, f"the takeoff to {target:g} m", vehicle_s=self.mavlink_cfg.takeoff_timeout_s,
                       check=self._check_takeoff, progress=lambda: f"{self._altitude_m():.2f} m")
        self.link.streaming = True

    def _check_takeoff(self) -> None:
        if not self.tel.armed:
            raise BackendError("the vehicle disarmed during the takeoff"
                               + (f" (autopilot: {self.tel.texts[-1]})" if self.tel.texts else ""))
        safety.check_fence_and_battery(self.tel, self.room, self.mavlink_cfg)
        self._check_mocap()

    def _check_mocap(self) -> None:
        problem = self.extnav.flight_problem()
        if problem:
            raise Fault(StopReason.POSITION_LOST, f"position lost: {problem}")

    def _reposition(self, cell: Cell) -> None:
        """Fly to ``cell``'s centre before the first learning step (not a learning step). From inside the
        grid the flight goes cell by cell around obstacle cells, never across them."""
        if not self.grid.is_free(cell):
            raise BackendError(f"cell {format_cell(cell)} is not a free cell of the grid")
        far_m = math.dist(self._grid_pos_m(), self._target_m(cell))
        here = self.room.ned_to_cell(*self.tel.ned_m)  # (x, y), or (x, y, level) in a room with levels
        if far_m > self.controller_cfg.radius_m:
            self.on_info(f"repositioning to cell {format_cell(cell)} (not a learning step)")
        # from outside the grid (or an obstacle cell), or with no free path, the flight is straight
        for waypoint in (self.grid.path(here, cell) or [here, cell])[1:-1]:
            self._fly_to(waypoint)
        self._fly_to(cell)

    def _fly_to(self, cell: Cell) -> Move:
        """One PID move to ``cell``'s centre (at its level's altitude in a room with levels), a control tick
        per LOCAL_POSITION_NED; arrival inside the radius d (the sphere, with levels)."""
        ctl, tel = self.controller_cfg, self.tel
        target_m = self._target_m(cell)
        self._hold_grid_m = target_m  # a gap in the stream (a commit) hovers towards the target, then over it
        mc = MoveController(self.pid, target_m, ctl.radius_m, ctl.dwell_s, ctl.move_timeout_s)
        self.link.pump(0.0)  # drain: control only on fresh samples
        seq = tel.position_seq
        while True:
            seq = self._wait_fresh_position(seq)
            self._check_flight()
            pos = self._grid_pos_m()
            try:
                cmd = mc.tick(tel.t_boot_s, *pos)
            except TimeoutError as exc:
                self._send_hold()
                raise MoveFailed(f"move to cell {format_cell(cell)} timed out: {exc}; the vehicle is hovering",
                                 reason=StopReason.TIMEOUT, trajectory=mc.trajectory, safe=True) from None
            if cmd is None:
                break
            self.link.send_setpoint_ned(*velocity_setpoint(self.room, tel.ned_m, cmd, self.mavlink_cfg))
        self._send_hold()  # zero velocity the moment the move completes
        self.last_cell = cell
        vel = self.room.ned_vel_to_grid(*tel.vel_ned_mps[:2])
        if self.three_d:
            vel = (*vel, -tel.vel_ned_mps[2])
        return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                    end_pos_m=pos, end_vel_mps=vel)

    def _target_m(self, cell: Cell) -> tuple[float, ...]:
        """The centre of ``cell`` in grid m, with levels at its level's height above the floor."""
        x, y = cell_center_m(cell, self.room.cell_size_m)
        return (x, y, self.room.level_altitude_m(cell[2])) if self.three_d else (x, y)

    def _wait_fresh_position(self, seq: int) -> int:
        """Pump until a LOCAL_POSITION_NED newer than ``seq`` arrives; its sequence number. Every move (2-D
        and with levels) waits here for the sample its next control tick runs on."""
        tel, link_timeout_s = self.tel, self.mavlink_cfg.link_timeout_s
        while tel.position_seq == seq:
            self.link.pump(0.05)
            if not tel.armed:  # disarmed under us (the heartbeat says so before any position does)
                self._check_flight()
            now = time.monotonic()
            if now - tel.position_wall > link_timeout_s and now - tel.rx_wall < link_timeout_s / 2.0:
                # the estimate is gone while the rest of the telemetry still arrives: land. A link that went
                # silent as a whole is the pump's to call (link_lost): its last position came within a
                # sample of its last message, so this never fires first
                raise Fault(StopReason.POSITION_LOST, f"no LOCAL_POSITION_NED from {self.url} for "
                                                      f"{link_timeout_s:g} s (position estimate lost)")
        return tel.position_seq

    def _check_flight(self) -> None:
        """Raise Fault on a fence breach, low battery or a failed estimator; MoveFailed (TAKEN_OVER) if the
        vehicle left uavq's control mode."""
        safety.check_in_flight(self.tel, self.room, self.mavlink_cfg, self.firmware)
        self._check_mocap()
        fw, tel = self.firmware, self.tel
        if self.link.streaming and tel.heartbeat_wall and not (tel.armed and self.link.in_mode(fw.control_mode)):
            state = "armed" if tel.armed else "disarmed"
            self.link.streaming = False
            self._released = True  # someone else flies it now: uavq sends no more commands
            who = "a pilot or a failsafe took over" if tel.armed else "a failsafe, a crash or an autopilot reboot"
            raise MoveFailed(f"the vehicle left {fw.mode_name(fw.control_mode)} (now {fw.mode_name(tel.custom_mode)}, "
                             f"{state}): {who}; nothing was committed", reason=StopReason.TAKEN_OVER, safe=False)

    def _land_and_wait(self) -> None:
        """Stop streaming, land the firmware's way and wait for the disarm."""
        self.link.streaming = False
        self.firmware.land(self.link)
        self.on_info("landing")
        self.link.wait(lambda: not self.tel.armed, "the landing and disarm", vehicle_s=self.mavlink_cfg.land_timeout_s,
                       progress=lambda: f"{self._altitude_m():.2f} m up" if self.tel.ned_m else "")
        self._airborne = False
        self.on_info("landed and disarmed")

    # ------------------------------------------------------------------ when something fails
    def _abort(self, reason: StopReason, message: str) -> NoReturn:
        """Make the vehicle safe (stop, land, disarm), then raise MoveFailed."""
        safe = True
        if self._airborne or self.tel.armed:
            try:
                if self.link.streaming:
                    self.link.send_setpoint_ned(0.0, 0.0, 0.0)
                self._land_and_wait()
                message += "; the vehicle landed"
            except KeyboardInterrupt:
                message += "; landing commanded (not waited for)"
                safe = False
            except (LinkLost, BackendError) as exc:
                message += f"; landing could not be confirmed: {exc}"
                safe = False
        # what to do next (swap the battery, run train-episode NAME) is the CLI's to say: it knows the session
        raise MoveFailed(message, reason=reason, safe=safe) from None

    def _lost(self, exc: Exception) -> NoReturn:
        self._link_lost = True
        self.link.go_silent()  # should the link come back, the autopilot's failsafe must stay in charge
        raise MoveFailed(f"link lost: {exc}; the move was abandoned and not committed, the autopilot's GCS "
                         f"failsafe has the vehicle", reason=StopReason.LINK_LOST, safe=False) from None

    def _make_safe(self) -> None:
        """After a refusal during begin: disarm a vehicle left armed on the ground, land a flying one."""
        self.link.streaming = False
        if self.link.conn is None or not self.tel.armed or self.tel.ned_m is None:
            return
        try:
            if self._altitude_m() <= ON_GROUND_M:
                self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "disarming", 0.0)
                self.link.wait(lambda: not self.tel.armed, "the disarm", wall_s=self.mavlink_cfg.command_timeout_s,
                               fail=False)
            else:
                self._land_and_wait()
        except (LinkLost, BackendError, KeyboardInterrupt):
            pass

    def _on_reboot(self, what: str) -> None:
        """The autopilot rebooted: under uavq that is a lost vehicle; on the ground its streams are asked
        for again, and only a wait for its position estimate carries on."""
        if self._airborne or self.tel.armed:
            raise LinkLost(f"{what} with the vehicle under uavq")
        self.link.request_streams()  # a rebooted autopilot has forgotten every stream interval
        if not self._waiting_position:
            raise BackendError(f"{what} during the preflight; check it, then run the command again")
        self.on_info(f"{what}: asked for its streams again; waiting for its position estimate")

    # ------------------------------------------------------------------ setpoints and state
    def _send_hold(self) -> None:
        self.link.send_setpoint_ned(*hold_setpoint(self.room, self.tel.ned_m, self._hold_grid_m, self.mavlink_cfg))

    def _grid_xy(self) -> tuple[float, float]:
        return safety.grid_position_m(self.tel, self.room)

    def _grid_pos_m(self) -> tuple[float, ...]:
        """Where the vehicle is in the room's axes: grid x, y (m) and, with levels, the height above the floor."""
        x, y = safety.grid_position_m(self.tel, self.room)
        return (x, y, safety.height_m(self.tel, self.room)) if self.three_d else (x, y)

    def _altitude_m(self) -> float:
        """Height above the floor (where the vehicle stood before takeoff; the origin's level until then)."""
        return safety.height_m(self.tel, self.room)
