"""mavsim's firmware rules: what ArduCopter and PX4 do differently (modes, takeoff, setpoint timeouts,
the estimator's report), one :class:`VehicleRules` class per firmware, and the timings they share."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Optional

from ..firmware import FIRMWARE_KEYS, ArduPilotGuided, Firmware, PX4Offboard, firmware_named
from ..protocol import mav, mavutil

if TYPE_CHECKING:
    from .server import Server
    from .vehicle import Vehicle

SETPOINT_TIMEOUT_AC_S = 3.0     # ArduCopter GUID_TIMEOUT
OFFBOARD_LOSS_PX4_S = 1.0       # PX4 COM_OF_LOSS_T; also how long a pause starts a new setpoint stream
DISARM_AFTER_TOUCHDOWN_S = 2.0
AC_DISARM_DELAY_S = 10.0        # ArduCopter disarms an armed vehicle left on the ground
PX4_TAKEOFF_DEFAULT_M = 2.5     # PX4's MIS_TAKEOFF_ALT, for a NAV_TAKEOFF without an altitude
CLIMB_MPS, LAND_MPS = 1.0, 0.5
TAU_Z_S = 0.3
PHYSICS_DT_S = 0.01
MAX_LAG_S = 0.1                 # vehicle time the simulation may fall behind its speed-up before slipping
BOOT_S = 1.5                    # vehicle seconds a reboot stays silent
CELLS = 4                       # a 4S pack: 14.0 V empty .. 16.8 V full
# ---------------------------------------------------------------- what each firmware's autopilot does
class VehicleRules(ABC):
    """How one firmware's autopilot behaves, as mavsim models it. Stateless: each rule reads and changes
    the :class:`Vehicle` it is given. ``fw`` is the shared :mod:`~uavq_cli.drone.firmware` object (mode
    numbers, names and packing, the autopilot id)."""

    fw: Firmware
    boot_mode: int                    # the mode after boot
    pilot_mode: int                   # where a pilot's mode switch puts it (--pilot-takeover-after-s)
    modes: frozenset[int]             # the modes MAV_CMD_DO_SET_MODE may ask for
    version: tuple[int, int, int]     # AUTOPILOT_VERSION's flight software version
    reports_prearm: bool              # SYS_STATUS carries MAV_SYS_STATUS_PREARM_CHECK
    setpoint_aborts_takeoff: bool
    disarm_unflown_after_s: Optional[float]  # an armed vehicle never taken off disarms after this long

    def refuse_mode(self, v: "Vehicle", mode: int) -> Optional[int]:
        """A MAV_RESULT refusing a change to ``mode`` now (having said why), or None."""
        return None

    def entering(self, v: "Vehicle", mode: int) -> None:
        """The vehicle is about to switch to ``mode`` (from another one)."""

    @abstractmethod
    def takeoff_alt_m(self, v: "Vehicle", alt_m: float) -> Optional[float]:
        """The altitude a NAV_TAKEOFF climbs to, or None to refuse it (having said why)."""

    def accepts_setpoint(self, v: "Vehicle") -> bool:
        return True

    def setpoint_rules(self, v: "Vehicle", sp_age_s: float) -> None:
        """What the autopilot does when the setpoints stop, each physics step while armed."""

    def after_takeoff(self, v: "Vehicle") -> None:
        """The NAV_TAKEOFF climb has reached its altitude."""

    def disarmed_by_landing(self, v: "Vehicle") -> None:
        """The vehicle has disarmed by itself after touching down."""

    def estimator_flags(self, v: "Vehicle", flags: int) -> int:
        """The flags of a healthy estimator with a position, as this firmware's reports them."""
        return flags

    @abstractmethod
    def send_estimator(self, server: "Server", flags: int) -> None:
        """Send the estimator report this firmware streams, with ``flags``."""


class ArduCopterRules(VehicleRules):
    """ArduCopter: setpoints only in GUIDED (ignored otherwise, silently); one aborts a takeoff; a velocity
    command ends GUID_TIMEOUT after the last one; GUIDED and LOITER need a position; a vehicle armed and
    never taken off disarms by itself; the pre-arm checks are reported; EKF_STATUS_REPORT."""

    fw: ArduPilotGuided
    version = (4, 5, 7)
    reports_prearm = True
    setpoint_aborts_takeoff = True
    disarm_unflown_after_s = AC_DISARM_DELAY_S

    def __init__(self) -> None:
        self.fw = firmware_named("ardupilot")
        self.boot_mode = mav.COPTER_MODE_STABILIZE
        self.pilot_mode = mav.COPTER_MODE_LOITER
        self.modes = frozenset({mav.COPTER_MODE_STABILIZE, mav.COPTER_MODE_ALT_HOLD, mav.COPTER_MODE_GUIDED,
                                mav.COPTER_MODE_LOITER, mav.COPTER_MODE_LAND, mav.COPTER_MODE_BRAKE})

    def refuse_mode(self, v: "Vehicle", mode: int) -> Optional[int]:
        if mode in (mav.COPTER_MODE_GUIDED, mav.COPTER_MODE_LOITER) and not v.position_valid:
            v.text(mav.MAV_SEVERITY_WARNING, "Mode change failed: requires position")
            return mav.MAV_RESULT_FAILED
        return None

    def entering(self, v: "Vehicle", mode: int) -> None:
        if mode == self.fw.control_mode:
            v.sp_timed_out = True  # a fresh GUIDED holds until the first setpoint

    def takeoff_alt_m(self, v: "Vehicle", alt_m: float) -> Optional[float]:
        if v.mode != self.fw.control_mode:
            v.text(mav.MAV_SEVERITY_WARNING, "Takeoff requires GUIDED")
            return None
        return alt_m

    def accepts_setpoint(self, v: "Vehicle") -> bool:
        return v.mode == self.fw.control_mode

    def setpoint_rules(self, v: "Vehicle", sp_age_s: float) -> None:
        if v.in_guided() and not v.sp_timed_out and sp_age_s > SETPOINT_TIMEOUT_AC_S:
            v.sp_timed_out = True
            v.event("setpoint_timeout")

    def send_estimator(self, server: "Server", flags: int) -> None:
        # velocity and horizontal position variances high until --ekf-variance-until-s (an EKF reconverging
        # after a gap in its position source: healthy flags, "EKF variance")
        until = server.options.ekf_variance_until_s
        var = 0.9 if until is not None and server.vehicle.t_s < until else 0.1
        server.send(server.conn.mav.ekf_status_report_send, flags, var, var, 0.1, 0.1, 0.0)


class PX4Rules(VehicleRules):
    """PX4: OFFBOARD only after a second of setpoints, and left 1 s (COM_OF_LOSS_T) after they stop for its
    offboard-loss failsafe (descend and land, reporting POSCTL); NAV_TAKEOFF climbs in AUTO.TAKEOFF, then loiters; no pre-arm report; ESTIMATOR_STATUS, with
    CONST_POS_MODE whenever the vehicle is at rest (as PX4's EKF2 does)."""

    fw: PX4Offboard
    version = (1, 15, 2)
    reports_prearm = False
    setpoint_aborts_takeoff = False
    disarm_unflown_after_s = None

    def __init__(self) -> None:
        fw = self.fw = firmware_named("px4")
        mu = mavutil()
        self.boot_mode = self.pilot_mode = fw.custom_mode(mu.PX4_CUSTOM_MAIN_MODE_POSCTL)
        self.takeoff_mode = fw.custom_mode(mu.PX4_CUSTOM_MAIN_MODE_AUTO, mu.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF)
        self.modes = frozenset({self.boot_mode, fw.control_mode, self.takeoff_mode, fw.hover_mode, fw.land_mode})

    def refuse_mode(self, v: "Vehicle", mode: int) -> Optional[int]:
        if mode == self.fw.control_mode and (v.t_s - v.sp_at_s > OFFBOARD_LOSS_PX4_S
                                             or v.t_s - v.sp_stream_since_s < 1.0):
            v.text(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return mav.MAV_RESULT_TEMPORARILY_REJECTED
        return None

    def takeoff_alt_m(self, v: "Vehicle", alt_m: float) -> Optional[float]:
        v.set_mode(self.takeoff_mode)
        return PX4_TAKEOFF_DEFAULT_M if not math.isfinite(alt_m) else alt_m

    def setpoint_rules(self, v: "Vehicle", sp_age_s: float) -> None:
        # the offboard-loss failsafe as PX4 SITL (1.16-dev, no RC) does it: "Failsafe activated", a HEARTBEAT
        # in POSCTL (COM_OBL_RC_ACT 0) while it descends and lands where it is, then "Disarmed by landing"
        if v.in_guided() and sp_age_s > OFFBOARD_LOSS_PX4_S:
            v.event("offboard_lost")
            v.text(mav.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            v.set_mode(self.pilot_mode)
            if not v.landed:
                v.failsafe_landing = True
                v.event("land", why="offboard_lost")

    def disarmed_by_landing(self, v: "Vehicle") -> None:
        v.text(mav.MAV_SEVERITY_INFO, "Disarmed by landing")

    def after_takeoff(self, v: "Vehicle") -> None:
        v.set_mode(self.fw.hover_mode)

    def estimator_flags(self, v: "Vehicle", flags: int) -> int:
        if v.landed and not v.armed:
            # PX4's EKF2 sets CONST_POS_MODE whenever the vehicle is at rest, with a good position
            # (0x03ff on the ground, seen on PX4 SITL)
            flags |= mav.EKF_CONST_POS_MODE | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_AGL | mav.EKF_PRED_POS_HORIZ_ABS
        return flags

    def send_estimator(self, server: "Server", flags: int) -> None:
        server.send(server.conn.mav.estimator_status_send, int(server.vehicle.t_s * 1e6), flags, 0.1, 0.1, 0.1, 0.1,
                     0.0, 0.0, 0.05, 0.05)


RULES = {"ardupilot": ArduCopterRules, "px4": PX4Rules}
assert tuple(RULES) == FIRMWARE_KEYS
