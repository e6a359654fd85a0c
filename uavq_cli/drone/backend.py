"""The MAVLink drone backend: fly a session on ArduPilot Copter (GUIDED) or PX4 (OFFBOARD).

:class:`MavlinkBackend` is the flight sequence — preflight, takeoff (or taking over a vehicle hovering at
the flight altitude), repositioning, moves, landing, and making the vehicle safe when something fails —
over the pieces of this package: the :mod:`.link` (connection, pump, heartbeat, commands, waits), its
:mod:`.telemetry`, the :mod:`.firmware` (where ArduPilot and PX4 differ), the :mod:`.safety` checks, the
:mod:`.setpoints` it sends and the :mod:`.room` that places the grid in the autopilot's local NED frame; the
steps before the first move are :class:`~.preflight.Preflight`'s, the moves and the hover :class:`~.moves.Mover`'s.

Every move is the same :class:`~uavq_cli.flight.MoveController` the simulator uses, driven by each
LOCAL_POSITION_NED message with the vehicle's own ``time_boot_ms`` as the clock (so a simulator running
faster than real time flies the same way), and answered with one velocity-only setpoint. While it waits
(mode change, arm, climb) and whenever the setpoint stream has a gap, the link sends the backend's hover.

Safety (docs/drone.md): a geofence clips every setpoint and lands the vehicle if the measured position
leaves the grid's box plus a margin; low battery, a lost position estimate and Ctrl-C land it; a silent
link abandons the move and leaves the vehicle to the autopilot's GCS failsafe; a pilot or failsafe taking
the vehicle out of uavq's mode stops uavq without a command. Every failure raises MoveFailed (never
committed, with its StopReason and whether the vehicle was left safe) or BackendError, each with one line.
Every path that gives up on a flight lands while the link lives (docs/drone.md "Landing, and making the
vehicle safe"): the landing asked for again and the other way, the setpoints streaming until the autopilot
has it, then the disarm waited for; a begin that fails with the vehicle armed disarms or lands it, and when
that cannot be confirmed raises MoveFailed (not safe) with the vehicle's last word instead of BackendError.
Commands follow the MAVLink command protocol (:meth:`.link.Link.command`).
"""

from __future__ import annotations

from typing import Callable, NoReturn, Optional

from ..backend import Owned
from ..config import SessionConfig
from ..errors import BackendError, MoveFailed
from ..flight import Move
from ..grid import Cell, format_cell
from ..records import StopReason, VehicleState
from . import safety
from .extnav import ExternalNav
from .link import Link, LinkLost, Rebooted
from .moves import Mover
from .preflight import Preflight
from .protocol import CommandRefused, mav
from .room import Room, Sample, anchored_at, room_from_config
from .safety import ON_GROUND_M, Fault
from .streams import MIN_POSITION_RATE_HZ
from .telemetry import Telemetry

LAND_ROUNDS = 2  # the landing is asked for this many times each way before uavq gives up on it


class MavlinkBackend(Owned):
    """A MAVLink autopilot behind the Backend protocol. ``connect`` is a pymavlink URL (``tcp:HOST:PORT``,
    ``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``, ``/dev/ttyACM0:57600``). Nothing happens until
    :meth:`begin` (or :meth:`preflight`)."""

    name = "mavlink"

    def __init__(self, cfg: SessionConfig, connect: str, anchor: bool = False):
        self.cfg, self.url = cfg, connect
        #: a team vehicle outdoors (docs/teams.md): its room frame is anchored where it stands, on the cell it
        #: begins on, rather than at the session's origin in its autopilot's local NED frame
        self.anchor = anchor
        self._begin_cell: Optional[Cell] = None
        self.mavlink_cfg = cfg.mavlink
        self.controller_cfg = ctl = cfg.controller
        self.grid = cfg.grid.to_grid()
        self.link = Link(connect, cfg.mavlink, position_rate_hz=max(ctl.rate_hz, MIN_POSITION_RATE_HZ))
        # the moves and the hover (the link sends the hover while anything else waits)
        self.moves = Mover(self.link, room_from_config(cfg), self.grid, ctl, cfg.mavlink, self._check_flight,
                           flight=cfg.flight)
        # no GPS: the EKF origin, home and the mocap bridge (nothing happens without mocap or GPS configured off)
        self.extnav = ExternalNav(self.link, cfg.mavlink, on_info=lambda text: self.on_info(text))
        self.checks = Preflight(self.link, self.extnav, cfg.mavlink, connect)  # everything before the takeoff
        self._airborne = False
        self._link_lost = False
        self._released = False
        self._ended = False

    @property
    def room(self) -> Room:
        """The grid in the autopilot's local NED frame (its floor where the vehicle stood before takeoff)."""
        return self.moves.room

    @room.setter
    def room(self, room: Room) -> None:
        self.moves.room = room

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
        return self.moves.position_m()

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
        self._begin_cell = cell
        try:
            self.link.open()
            self.extnav.start()
            if not self._airborne:
                self._preflight_and_takeoff()
            try:
                self.moves.reposition(cell, self.on_info)
            except MoveFailed as exc:
                if exc.reason != StopReason.TIMEOUT:
                    raise
                self._abort(StopReason.TIMEOUT, f"repositioning to cell {format_cell(cell)} failed: {exc}")
        except KeyboardInterrupt:
            self._abort(StopReason.INTERRUPTED, "interrupted (Ctrl-C) before the first move")
        except Rebooted as exc:  # under uavq a lost vehicle; on the ground, say so and make it safe
            if self._airborne or self.tel.armed:
                self._lost(exc)
            self._make_safe()
            raise BackendError(exc.on_ground) from None
        except LinkLost as exc:
            self._lost(exc)
        except Fault as exc:
            self._abort(exc.reason, str(exc))
        except BackendError as exc:
            doubt = self._make_safe()
            if doubt is not None:  # never a silent doubt: the CLI's line ends THE VEHICLE IS NOT CONFIRMED SAFE
                raise MoveFailed(f"{exc}; {doubt}", reason=StopReason.FAILED, safe=False) from None
            raise

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        if self.link.conn is None or not self._airborne:
            raise BackendError("begin() first: the vehicle is not flying under uavq")
        if not self.grid.is_free(target):
            raise BackendError(f"cell {format_cell(target)} is not a free cell of the grid")
        try:
            return self.moves.fly_to(target)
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
            self.moves.send_hold()
            if land:
                self._land_and_wait()
            else:
                self.link.streaming = False
                self.firmware.leave_hovering(self.link)
                self.on_info("left hovering at the flight altitude (--no-land)")
        except LinkLost as exc:
            self._link_lost = True
            self.link.go_silent()  # should the link come back, the autopilot's failsafe must stay in charge
            raise MoveFailed(f"link lost while ending the flight: {exc}; the autopilot's GCS failsafe has the "
                             f"vehicle", reason=StopReason.LINK_LOST, safe=False) from None
        except KeyboardInterrupt:
            raise MoveFailed("interrupted (Ctrl-C) while landing: the landing was commanded",
                             reason=StopReason.INTERRUPTED, safe=False) from None
        except BackendError as exc:
            raise MoveFailed(f"the landing could not be confirmed: {exc}; {self._vehicle_words(str(exc))}",
                             reason=StopReason.FAILED, safe=False) from None

    def close(self) -> None:
        """Stop every stream uavq started and release the link. A vehicle still flying under uavq
        without :meth:`end` (an exception elsewhere) is told to land first."""
        if self.link.conn is None:
            return
        if self._airborne and not self._ended and not self._link_lost and not self._released:
            try:
                self.moves.send_hold()
                self._land_and_wait()
            except (Exception, KeyboardInterrupt) as exc:  # another error is on its way out: say this one here
                try:
                    self.on_info(f"the landing could not be confirmed ({exc or type(exc).__name__}); "
                                 f"{self._vehicle_words(str(exc))}: the vehicle is NOT CONFIRMED SAFE")
                except Exception:
                    pass
        self.extnav.close()
        self.link.close()

    # ------------------------------------------------------------------ preflight report
    def preflight(self, on_info=None, wait_s: float = 3.0, until_ready: bool = False) -> safety.Readiness:
        """Connect and report link, firmware, mode, armed state, position estimate, EKF and battery,
        without flying (:meth:`.preflight.Preflight.report`)."""
        if on_info is not None:
            self.on_info = on_info
        try:
            self.link.open()
            return self.checks.report(self.room, wait_s, until_ready)
        except Rebooted as exc:
            raise BackendError(exc.on_ground) from None
        except LinkLost as exc:
            raise BackendError(f"link lost during preflight: {exc}") from None

    def write_params(self) -> list[str]:
        """Connect and set the autopilot's external-navigation parameters (each read back); what changed."""
        try:
            self.link.open()
            return self.extnav.write_params()
        except Rebooted as exc:
            raise BackendError(exc.on_ground) from None
        except LinkLost as exc:
            raise BackendError(f"link lost while writing parameters: {exc}") from None

    # ------------------------------------------------------------------ flight phases
    def _preflight_and_takeoff(self) -> None:
        checks = self.checks
        self.extnav.wait_settled(self.mavlink_cfg.position_timeout_s)
        checks.wait_position()
        checks.wait_ekf()
        checks.wait_battery_report()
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
            self._anchor_here()
            self._take_control()
        elif self.tel.armed and alt > ON_GROUND_M:
            raise BackendError(f"preflight: the vehicle is armed {alt:.2f} m up, neither on the ground nor "
                               f"hovering at the flight altitude {self.room.altitude_m:g} m; land it first")
        else:
            self.room = checks.floor_here(self.room)
            self._anchor_here()
            checks.check_inside_fence(self.room)
            checks.wait_extnav()
            checks.wait_prearm()
            self._take_control()
            checks.arm()
            checks.take_off(self.room, self._check_takeoff)
        self._airborne = True

    def _anchor_here(self) -> None:
        """A team vehicle outdoors: the room frame anchored where the vehicle is now, over the cell it
        begins on (:attr:`anchor`)."""
        if not self.anchor or self._begin_cell is None:
            return
        n, e = self.tel.ned_m[:2]
        self.room = anchored_at(self.room, n, e, self._begin_cell)
        self.on_info(f"room frame anchored here: cell {format_cell(self._begin_cell)} at local NED N {n:.2f} E {e:.2f}")

    def interrupt(self, on: bool = True) -> None:
        """Ctrl-C for a vehicle flown on another thread (a team's, :class:`~uavq_cli.backend.Fleet`): its
        flight stops as one vehicle's does on SIGINT, with the landing (``on`` False: forget an unused one)."""
        if on:
            self.link.interrupt.set()
        else:
            self.link.interrupt.clear()

    def _take_control(self) -> None:
        """The firmware's control mode with the hold setpoints flowing as it needs them. Hovers hold the
        spot where control was taken until the first move."""
        self.moves.hold_here()
        self.firmware.take_control(self.link)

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

    def _check_flight(self, at: Optional[Sample] = None) -> None:
        """Raise Fault on a fence breach, low battery or a failed estimator; MoveFailed (TAKEN_OVER) if the
        vehicle left uavq's control mode."""
        safety.check_in_flight(self.tel, self.room, self.mavlink_cfg, self.firmware, at)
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
        """Land the firmware's way and wait for the disarm: :meth:`_hand_over_landing`, then the setpoints
        stop and the wait is for the armed flag to clear (BackendError when it does not in time)."""
        self._hand_over_landing()
        self.link.streaming = False
        self.on_info("landing")
        self.link.wait(lambda: not self.tel.armed, "the landing and disarm", vehicle_s=self.mavlink_cfg.land_timeout_s,
                       progress=lambda: f"{self._altitude_m():.2f} m up" if self.tel.ned_m else "")
        self._airborne = False
        self.on_info("landed and disarmed")

    def _hand_over_landing(self) -> None:
        """Until the autopilot has the landing (its HEARTBEAT in the firmware's land mode, or disarmed): the
        firmware's landing command (resent by the command protocol while no ACK comes), then its other way
        (the LAND mode itself), LAND_ROUNDS times each. Meanwhile the hold setpoints keep streaming if they
        were: PX4 leaves OFFBOARD for its offboard-loss failsafe when they stop (seen on SITL after a lost
        NAV_LAND, which landed the vehicle 0.9 m off). BackendError, with what the autopilot said, when it
        never takes it."""
        fw, tel = self.firmware, self.tel
        has_it = lambda: not tel.armed or fw.landing(self.link)  # noqa: E731
        problems: list[str] = []
        for attempt in range(2 * LAND_ROUNDS):
            if has_it():
                return
            try:
                fw.land(self.link, other_way=attempt % 2 == 1)
            except CommandRefused as exc:
                problems.append(str(exc))
                continue
            except BackendError as exc:  # no answer: the link is lossy, or the autopilot busy
                problems.append(str(exc))
                continue
            if self.link.wait(has_it, "a HEARTBEAT in the landing mode", wall_s=self.mavlink_cfg.command_timeout_s,
                              fail=False):
                return
            problems.append(f"the autopilot accepted the landing, but its HEARTBEAT stayed in "
                            f"{fw.mode_name(tel.custom_mode)}")
        if not has_it():
            raise BackendError(f"the autopilot did not take the landing after {2 * LAND_ROUNDS} tries: {problems[-1]}")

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
            except LinkLost as exc:
                self._link_lost = True
                self.link.go_silent()
                message += f"; landing could not be confirmed, the link is lost: {exc}"
                safe = False
            except BackendError as exc:
                message += f"; landing could not be confirmed: {exc}; {self._vehicle_words(str(exc))}"
                safe = False
        # what to do next (swap the battery, run train-episode NAME) is the CLI's to say: it knows the session
        raise MoveFailed(message, reason=reason, safe=safe) from None

    def _lost(self, exc: Exception) -> NoReturn:
        self._link_lost = True
        self.link.go_silent()  # should the link come back, the autopilot's failsafe must stay in charge
        since = self._state_after_reboot() if isinstance(exc, Rebooted) else ""
        raise MoveFailed(f"link lost: {exc}{since}; the move was abandoned and not committed, the autopilot's GCS "
                         f"failsafe has the vehicle", reason=StopReason.LINK_LOST, safe=False) from None

    def _state_after_reboot(self) -> str:
        """What a rebooted autopilot says of itself in its first HEARTBEAT since (the armed flag and mode uavq
        holds are from before the reboot; which of the clock going back and that HEARTBEAT comes first is the
        link's order), waited for up to the link timeout; uavq sends nothing meanwhile."""
        tel = self.tel
        tel.heartbeat_wall = 0.0
        try:
            seen = self.link.wait(lambda: tel.heartbeat_wall > 0.0, "the autopilot's HEARTBEAT after its reboot",
                                  wall_s=self.mavlink_cfg.link_timeout_s, fail=False)
        except (LinkLost, BackendError):
            seen = False
        if not seen:
            return "; no HEARTBEAT since"
        mode = f", in {self.firmware.mode_name(tel.custom_mode)}" if self.firmware else ""
        return f"; since then it says it is {'armed' if tel.armed else 'disarmed'}{mode}"

    def _make_safe(self) -> Optional[str]:
        """After a failure during begin, while the link lives: disarm a vehicle left armed on the ground (a
        refused disarm, e.g. a takeoff already under way, falls through to the landing), land a flying one,
        until the HEARTBEAT says disarmed. None when it does (or the vehicle never armed); else why not, in
        words that end with the vehicle's last word on itself."""
        if self.link.conn is None or not self.tel.armed:
            self.link.streaming = False
            return None
        try:
            if self._link_lost:
                raise LinkLost("the link was lost")
            if not self._maybe_flying():
                try:
                    self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "disarming", 0.0, done=lambda: not self.tel.armed)
                    self.link.wait(lambda: not self.tel.armed, "the disarm", wall_s=self.mavlink_cfg.command_timeout_s,
                                   fail=False)
                except BackendError:
                    pass  # refused or unanswered: land it instead, which disarms it on the ground
                if not self.tel.armed:
                    self.link.streaming = False
                    self.on_info("disarmed")
                    return None
            self._land_and_wait()
            return None
        except KeyboardInterrupt:
            return f"interrupted (Ctrl-C) while making the vehicle safe; {self._vehicle_words()}"
        except LinkLost as exc:
            self._link_lost = True
            self.link.go_silent()
            return f"the vehicle could not be made safe, the link is lost ({exc}); {self._vehicle_words(str(exc))}"
        except BackendError as exc:
            return f"the vehicle could not be made safe: {exc}; {self._vehicle_words(str(exc))}"

    def _maybe_flying(self) -> bool:
        """Armed and off the ground, taking off or climbing, as far as the vehicle says."""
        tel = self.tel
        if tel.ned_m is None:
            return True
        return (self._altitude_m() > ON_GROUND_M or abs(tel.vel_ned_mps[2]) > 0.2
                or tel.landed_state in (mav.MAV_LANDED_STATE_TAKEOFF, mav.MAV_LANDED_STATE_IN_AIR,
                                        mav.MAV_LANDED_STATE_LANDING))

    def _vehicle_words(self, said_already: str = "") -> str:
        """The vehicle's last word on itself: armed or not, mode, height, and its latest STATUSTEXT (unless
        ``said_already`` quotes it)."""
        tel, fw = self.tel, self.firmware
        words = "armed" if tel.armed else "disarmed"
        if fw is not None:
            words += f", {fw.mode_name(tel.custom_mode)}"
        if tel.ned_m is not None:
            words += f", {self._altitude_m():.2f} m up"
        said = f"; the autopilot last said: {tel.texts[-1]}" if tel.texts and tel.texts[-1] not in said_already else ""
        return f"the vehicle was last seen {words}{said}"

    # ------------------------------------------------------------------ setpoints and state
    def _altitude_m(self) -> float:
        """Height above the floor (where the vehicle stood before takeoff; the origin's level until then)."""
        return safety.height_m(self.tel, self.room)
