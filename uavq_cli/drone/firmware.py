"""The two autopilot firmwares uavq flies, one class each behind one small interface.

Where ArduPilot Copter and PX4 differ, they differ here and nowhere else: the HEARTBEAT ``autopilot``
id; how a flight mode is packed into ``custom_mode``, named and asked for; the mode uavq flies setpoints
in (GUIDED, OFFBOARD), lands in, and leaves a hover in; how control is taken (PX4's OFFBOARD wants
setpoints streaming first), how the vehicle takes off and lands; which estimator report it sends and what
its flags mean. The flight sequence (:mod:`.backend`) calls these methods and never asks which firmware it
has; mavsim models the same two firmwares from the autopilot's side with the same constants.

The mode numbers and names are pymavlink's (``COPTER_MODE_*``, ``mode_mapping_acm``,
``PX4_CUSTOM_*_MODE_*``, ``interpret_px4_mode``), read when a firmware object is made (see
:mod:`.protocol` for why ``mavutil`` is not imported with this module). The firmware objects are made
once, on first use, by :func:`firmware_for_autopilot` / :func:`firmware_named`.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Optional

from .protocol import CommandRefused, mav, mavutil

if TYPE_CHECKING:
    from .link import Link

FIRMWARE_KEYS = ("ardupilot", "px4")  # mavsim --firmware, test parameters
# both firmwares' estimators need these for a position uavq can fly on (EKF_STATUS_REPORT and
# ESTIMATOR_STATUS share the EKF_* bits)
EKF_NEEDED = {mav.EKF_ATTITUDE: "attitude", mav.EKF_POS_HORIZ_REL: "horizontal position"}
CLIMBING_MPS = 0.2  # an upward velocity estimate above this is a takeoff under way, m/s


class Firmware(ABC):
    """One autopilot firmware as uavq flies it. Mode arguments are HEARTBEAT ``custom_mode`` values."""

    key: str            # "ardupilot" | "px4"
    name: str           # "ArduPilot" | "PX4", as reports say it
    autopilot: int      # HEARTBEAT.autopilot (MAV_AUTOPILOT_*)
    control_mode: int   # the mode uavq flies its velocity setpoints in
    land_mode: int      # the mode the vehicle lands in
    estimator_msg_id: int  # the estimator health report it streams
    legacy_streams: bool = False  # honours REQUEST_DATA_STREAM when SET_MESSAGE_INTERVAL is refused
    params_bytewise: bool = False  # integer parameters travel as their bytes in PARAM_VALUE's float (PX4)
    needs_home: bool = False       # refuses to arm without a home position (ArduPilot: "AHRS: waiting for home")
    runs_prearm_checks: bool = False  # MAV_CMD_RUN_PREARM_CHECKS makes it say its PreArm reasons now (ArduPilot)
    takes_origin: bool = True      # without GPS, uavq gives it an EKF origin and home (see PX4Offboard)

    @abstractmethod
    def mode_name(self, custom_mode: int) -> str:
        """A readable flight mode."""

    def mode_is(self, custom_mode: int, wanted: int) -> bool:
        """Whether the vehicle's ``custom_mode`` is the mode ``wanted``."""
        return custom_mode == wanted

    @abstractmethod
    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's param2.. for ``custom_mode`` (param1 is MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)."""

    @abstractmethod
    def mode_from_set_mode_params(self, param2: float, param3: float) -> int:
        """The custom mode a MAV_CMD_DO_SET_MODE asks for (the autopilot's side of :meth:`set_mode_params`)."""

    def ekf_problem(self, flags: Optional[int]) -> Optional[str]:
        """What an estimator report says is wrong with the position it gives, read the way this firmware
        means it (None: fine, or never reported)."""
        if flags is None:
            return None
        own = self._estimator_says(flags)
        if own:
            return own
        missing = [what for bit, what in EKF_NEEDED.items() if not flags & bit]
        if missing:
            return f"the EKF has no {' and no '.join(missing)} estimate (flags 0x{flags:04x})"
        return None

    def _estimator_says(self, flags: int) -> Optional[str]:
        """This firmware's own reading of the flags, before the bits both need (None: nothing to say)."""
        return None

    # ---- driving a link: the steps of the flight sequence that differ between firmwares
    @abstractmethod
    def take_control(self, link: "Link") -> None:
        """Put the vehicle in :attr:`control_mode` with uavq's setpoints flowing as this firmware needs."""

    @abstractmethod
    def take_off(self, link: "Link", altitude_m: float) -> None:
        """Start the climb of an armed vehicle to ``altitude_m`` above the floor (the caller waits)."""

    @abstractmethod
    def land(self, link: "Link", other_way: bool = False) -> None:
        """Command the landing, this firmware's usual way or (``other_way``) its other one: the caller keeps
        the setpoints streaming until :meth:`landing` says the autopilot has it, then waits for the disarm."""

    def landing(self, link: "Link") -> bool:
        """The autopilot has the landing: its HEARTBEAT is in :attr:`land_mode`."""
        return link.tel.heartbeat_wall > 0.0 and link.in_mode(self.land_mode)

    @abstractmethod
    def leave_hovering(self, link: "Link") -> None:
        """Hand a hovering vehicle to a mode that holds without uavq's setpoints."""

    # ---- external navigation (a mocap lab, no GPS)
    #: the parameters an external-navigation set-up needs: name → (the values that do, what to set, why)
    extnav_params: dict[str, tuple[tuple[float, ...], float, str]] = {}
    #: the parameter that says whether the vehicle has a GPS at all (0: none), newest name first: the one
    #: the autopilot reports is read. GPS_RAW_INT's "no GPS" cannot say it: a GPS still being probed after
    #: boot reports that too
    gps_params: tuple[str, ...] = ()

    @abstractmethod
    def send_pose(self, link: "Link", usec: int, ned_m, q_ned, reset_counter: int) -> None:
        """Send one mocap pose (local NED, m; the body's FRD quaternion in NED, or None) as this firmware's
        external-navigation message, timestamped ``usec`` on the vehicle's clock."""

    def __repr__(self) -> str:
        return f"<firmware {self.name}>"


class ArduPilotGuided(Firmware):
    """ArduPilot Copter flown in GUIDED: takes off with MAV_CMD_NAV_TAKEOFF, lands in LAND, and holds in
    GUIDED by itself (GUID_TIMEOUT ends a velocity command, not the mode). Its EKF3 sets CONST_POS_MODE
    only when it has no position aiding (flags 0x00a7 before the GPS/EKF origin)."""

    key, name = "ardupilot", "ArduPilot"
    autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    control_mode = mav.COPTER_MODE_GUIDED
    land_mode = mav.COPTER_MODE_LAND
    estimator_msg_id = mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT
    legacy_streams = True
    needs_home = True
    runs_prearm_checks = True

    def __init__(self) -> None:
        self._names = mavutil().mode_mapping_acm

    def mode_name(self, custom_mode: int) -> str:
        return self._names.get(custom_mode, f"mode{custom_mode}")

    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        return (custom_mode,)

    def mode_from_set_mode_params(self, param2: float, param3: float) -> int:
        return int(param2)

    def _estimator_says(self, flags: int) -> Optional[str]:
        if flags & mav.EKF_CONST_POS_MODE:
            return f"the EKF is in constant-position mode: no position aiding (flags 0x{flags:04x})"
        return None

    def take_control(self, link: "Link") -> None:
        link.set_mode(self.control_mode)
        if link.tel.armed:  # in the air already: hold it from now on (on the ground the takeoff comes first)
            link.streaming = True

    def take_off(self, link: "Link", altitude_m: float) -> None:
        # no setpoint until the altitude is reached: one would abort the takeoff. A takeoff resent because its
        # ACK was lost is refused (FAILED, seen on SITL: "can't take off again" once the first one climbs),
        # so the vehicle's own state says whether it took: EXTENDED_SYS_STATE TAKEOFF / IN_AIR, or climbing
        tel = link.tel
        climbing = lambda: (tel.armed and (tel.landed_state in (mav.MAV_LANDED_STATE_TAKEOFF,  # noqa: E731
                                                                 mav.MAV_LANDED_STATE_IN_AIR)
                                           or tel.vel_ned_mps[2] < -CLIMBING_MPS))
        link.command(mav.MAV_CMD_NAV_TAKEOFF, "the takeoff", 0, 0, 0, math.nan, math.nan, math.nan, altitude_m,
                     done=climbing)

    def land(self, link: "Link", other_way: bool = False) -> None:
        if other_way:  # ArduCopter takes MAV_CMD_NAV_LAND as a switch to LAND too
            link.command(mav.MAV_CMD_NAV_LAND, "landing (MAV_CMD_NAV_LAND)", 0, 0, 0, math.nan, math.nan, math.nan,
                         math.nan, done=lambda: self.landing(link))
        else:
            link.set_mode(self.land_mode)

    def leave_hovering(self, link: "Link") -> None:
        pass  # GUIDED holds the position without setpoints

    gps_params = ("GPS1_TYPE", "GPS_TYPE")  # 0 None, 1 AUTO, ...; GPS_TYPE before ArduPilot 4.6

    # GPS off, EKF3 on ExternalNav (ArduPilot's "Non-GPS navigation": VisionPosition): each needs a reboot
    extnav_params = {
        "GPS1_TYPE": ((0.0,), 0.0, "no GPS (a GPS indoors fixes nothing and fails the pre-arm checks)"),
        "VISO_TYPE": ((1.0,), 1.0, "visual odometry from MAVLink (VISION_POSITION_ESTIMATE)"),
        "EK3_SRC1_POSXY": ((6.0,), 6.0, "EKF3 horizontal position from ExternalNav"),
        "EK3_SRC1_VELXY": ((0.0, 6.0), 0.0, "horizontal velocity: none or ExternalNav"),
        "EK3_SRC1_POSZ": ((1.0, 6.0), 6.0, "height from the barometer or ExternalNav"),
        "EK3_SRC1_VELZ": ((0.0, 6.0), 0.0, "vertical velocity: none or ExternalNav"),
    }

    def send_pose(self, link: "Link", usec: int, ned_m, q_ned, reset_counter: int) -> None:
        from .frames import euler_from_quat

        roll, pitch, yaw = euler_from_quat(q_ned) if q_ned is not None else (0.0, 0.0, 0.0)
        link.send_raw(link.conn.mav.vision_position_estimate_send, usec, *ned_m, roll, pitch, yaw,
                      [math.nan] + [0.0] * 20, reset_counter)


class PX4Offboard(Firmware):
    """PX4 flown in OFFBOARD. ``custom_mode = main << 16 | sub << 24``. OFFBOARD is accepted only after
    about a second of steady setpoints, and left when they stop; the takeoff is an OFFBOARD climb on the
    altitude term (AUTO.TAKEOFF needs a home position mocap-only setups often lack), the landing
    MAV_CMD_NAV_LAND, a hover without uavq AUTO.LOITER. Its EKF2 sets CONST_POS_MODE whenever the vehicle is
    at rest, with a perfectly good position (flags 0x03ff on the ground), so that bit says nothing here:
    its accelerometer-error bit does."""

    key, name = "px4", "PX4"
    autopilot = mav.MAV_AUTOPILOT_PX4
    estimator_msg_id = mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS
    params_bytewise = True
    offboard_warmup_s = 1.2  # vehicle seconds of setpoints before asking for OFFBOARD
    # AUTO sub modes pymavlink's interpret_px4_mode does not name (it says UNKNOWN)
    AUTO_NAMES_PYMAVLINK_LACKS = {1: "READY", 9: "PRECLAND"}

    def __init__(self) -> None:
        mu = self._mavutil = mavutil()
        self.main_auto = mu.PX4_CUSTOM_MAIN_MODE_AUTO
        self.control_mode = self.custom_mode(mu.PX4_CUSTOM_MAIN_MODE_OFFBOARD)
        self.land_mode = self.custom_mode(mu.PX4_CUSTOM_MAIN_MODE_AUTO, mu.PX4_CUSTOM_SUB_MODE_AUTO_LAND)
        self.hover_mode = self.custom_mode(mu.PX4_CUSTOM_MAIN_MODE_AUTO, mu.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)

    @staticmethod
    def custom_mode(main: int, sub: int = 0) -> int:
        """PX4's HEARTBEAT.custom_mode of a main and sub mode."""
        return (main << 16) | (sub << 24)

    @staticmethod
    def split(custom_mode: int) -> tuple[int, int]:
        """(main, sub) of a custom mode."""
        return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF

    def mode_name(self, custom_mode: int) -> str:
        main, sub = self.split(custom_mode)
        name = self._mavutil.interpret_px4_mode(0, custom_mode)  # decodes custom_mode alone since 2.4.50
        if main == self.main_auto:
            return "AUTO." + (name if name != "UNKNOWN" else self.AUTO_NAMES_PYMAVLINK_LACKS.get(sub, str(sub)))
        return name if name != "UNKNOWN" else f"main{main}"

    def mode_is(self, custom_mode: int, wanted: int) -> bool:
        return (custom_mode & 0xFFFF0000) == (wanted & 0xFFFF0000)  # main and sub mode, the top two bytes

    def set_mode_params(self, custom_mode: int) -> tuple[float, ...]:
        return self.split(custom_mode)

    def mode_from_set_mode_params(self, param2: float, param3: float) -> int:
        return self.custom_mode(int(param2), int(param3))

    def _estimator_says(self, flags: int) -> Optional[str]:
        if flags & mav.ESTIMATOR_ACCEL_ERROR:
            return f"the EKF reports an accelerometer error (flags 0x{flags:04x})"
        return None

    def take_control(self, link: "Link") -> None:
        link.streaming = True
        link.send_hold()
        for attempt in range(3):
            link.wait(lambda: False, "the setpoint stream warm-up", vehicle_s=self.offboard_warmup_s, fail=False)
            try:
                link.set_mode(self.control_mode)
                return
            except CommandRefused as exc:
                if exc.result != mav.MAV_RESULT_TEMPORARILY_REJECTED or attempt == 2:
                    raise
                link.on_info("PX4 is not ready for OFFBOARD yet; streaming a little longer")

    def take_off(self, link: "Link", altitude_m: float) -> None:
        pass  # the hold setpoints, streaming since take_control, climb it on the altitude term

    def land(self, link: "Link", other_way: bool = False) -> None:
        if other_way:
            link.set_mode(self.land_mode)  # AUTO.LAND
        else:  # accepted, it puts PX4 in AUTO.LAND: that HEARTBEAT is the answer too, should the ACK be lost
            link.command(mav.MAV_CMD_NAV_LAND, "landing", 0, 0, 0, math.nan, math.nan, math.nan, math.nan,
                         done=lambda: self.landing(link))

    def leave_hovering(self, link: "Link") -> None:
        link.set_mode(self.hover_mode)

    # No EKF origin from uavq: PX4 flies OFFBOARD, arms and lands on external vision without one, and with
    # one, EKF2 (1.16) shifts its local frame's z by the origin's altitude whenever the vision stream starts
    # again after a gap (every new uavq command): seen on SITL as LOCAL_POSITION_NED z = 489.4 m on the ground
    takes_origin = False

    gps_params = ("EKF2_GPS_CTRL",)  # a bitmask of what EKF2 fuses from GPS (0: nothing, default 7)

    # EKF2 on external vision, GPS not fused (EKF2_EV_CTRL bits: 1 horizontal position, 2 vertical position,
    # 4 velocity, 8 yaw; any with the horizontal position does)
    extnav_params = {
        "EKF2_EV_CTRL": (tuple(float(v) for v in range(1, 16, 2)), 3.0,
                         "fuse external vision: horizontal and vertical position"),
        "EKF2_HGT_REF": ((3.0, 0.0), 3.0, "height from vision (3) or the barometer (0)"),
        "EKF2_GPS_CTRL": ((0.0,), 0.0, "do not fuse GPS"),
    }

    def send_pose(self, link: "Link", usec: int, ned_m, q_ned, reset_counter: int) -> None:
        nan = math.nan
        q = list(q_ned) if q_ned is not None else [nan, 0.0, 0.0, 0.0]
        m = link.conn.mav
        link.send_raw(m.odometry_send, usec, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *ned_m, q,
                      nan, nan, nan, nan, nan, nan, [nan] + [0.0] * 20, [nan] + [0.0] * 20, reset_counter,
                      mav.MAV_ESTIMATOR_TYPE_VISION, 100)  # EKF2 ignores MAV_ESTIMATOR_TYPE_MOCAP (its own topic)


@functools.cache
def _firmwares() -> tuple[Firmware, ...]:
    return ArduPilotGuided(), PX4Offboard()


def firmware_for_autopilot(autopilot: int) -> Optional[Firmware]:
    """The firmware whose HEARTBEAT says ``autopilot`` (MAV_AUTOPILOT_*); None for any other."""
    return next((f for f in _firmwares() if f.autopilot == autopilot), None)


def firmware_named(name: str) -> Firmware:
    """The firmware of a key (``ardupilot``, ``px4``) or name (``ArduPilot``, ``PX4``)."""
    for f in _firmwares():
        if name in (f.key, f.name):
            return f
    raise KeyError(f"no firmware {name!r}: uavq flies {', '.join(FIRMWARE_KEYS)}")
