"""The safety checks: geofence, battery, estimator and readiness, as plain functions of the vehicle's
telemetry, the room and the session's limits (:class:`~uavq_cli.config.MavlinkConfig`). No I/O.

In flight a failed check is a :class:`Fault` — the flight sequence lands the vehicle, then fails the
move with the fault's stop reason. Before a flight, :func:`readiness` lists what would stop one.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from ..config import MavlinkConfig
from ..records import StopReason
from .firmware import Firmware
from .protocol import landed_state_name, mav
from .room import Room, Sample
from .telemetry import Telemetry

ON_GROUND_M = 0.3  # an armed vehicle this close to the floor is on the ground, m


class Fault(Exception):
    """A safety condition seen in flight: the vehicle must be landed before the move fails (``reason``)."""

    def __init__(self, reason: StopReason, message: str):
        super().__init__(message)
        self.reason = StopReason(reason)


def grid_position_m(tel: Telemetry, room: Room) -> tuple[float, float]:
    """The latest LOCAL_POSITION_NED in grid metres (there must be one)."""
    n, e, _ = tel.ned_m
    return room.ned_to_grid(n, e)


def height_m(tel: Telemetry, room: Room) -> float:
    """Height above the floor of the latest position (there must be one), m."""
    return room.height_m(tel.ned_m[2])


def battery_problem(tel: Telemetry, limits: MavlinkConfig) -> Optional[str]:
    """The battery below the session's minimum charge or voltage, in words (None: fine or unknown)."""
    if tel.battery_pct is not None and tel.battery_pct < limits.battery_min_pct:
        return f"battery at {tel.battery_pct:.0f}% is below the {limits.battery_min_pct:g}% minimum"
    if limits.battery_min_v is not None and tel.battery_v is not None and tel.battery_v < limits.battery_min_v:
        return f"battery at {tel.battery_v:.2f} V is below the {limits.battery_min_v:g} V minimum"
    return None


def fence_problem(tel: Telemetry, room: Room, limits: MavlinkConfig, sample: Optional[Sample] = None) -> Optional[str]:
    """The measured position (``sample``: the latest, converted already) outside the grid's box (or above the
    flight altitude) + the fence margin."""
    if sample is None:
        if tel.ned_m is None:
            return None
        sample = room.sample(tel.ned_m)
    x, y, alt = sample.x_m, sample.y_m, sample.height_m
    margin = limits.fence_margin_m
    if not room.inside(x, y, margin) or alt > room.top_altitude_m + margin:
        return (f"geofence: the vehicle is at grid ({x:.2f}, {y:.2f}) m, {alt:.2f} m up, outside the grid's box "
                f"+ {margin:g} m")
    return None


def check_fence_and_battery(tel: Telemetry, room: Room, limits: MavlinkConfig, sample: Optional[Sample] = None) -> None:
    """Raise a FENCE or LOW_BATTERY Fault."""
    fence = fence_problem(tel, room, limits, sample)
    if fence:
        raise Fault(StopReason.FENCE, fence)
    battery = battery_problem(tel, limits)
    if battery:
        raise Fault(StopReason.LOW_BATTERY, battery)


# the largest EKF velocity/position variance (test ratio) a takeoff is made on; ArduPilot's own EKF failsafe
# acts at FS_EKF_THRESH 0.8
EKF_VARIANCE_MAX = 0.5


def ekf_takeoff_problem(tel: Telemetry, firmware: Firmware) -> Optional[str]:
    """What keeps the estimator from a takeoff (None: nothing): its flags, read as the firmware means them,
    then its variances. With healthy flags an EKF can still be reconverging (ArduPilot after a gap in its
    position source, e.g. the mocap poses between two uavq commands: "EKF variance", lane switches), and a
    takeoff then flies on a position that may jump. In flight only the flags count (check_in_flight)."""
    problem = firmware.ekf_problem(tel.ekf_flags)
    if problem is None and tel.ekf_variance is not None and tel.ekf_variance > EKF_VARIANCE_MAX:
        problem = (f"the EKF's velocity/position variance is {tel.ekf_variance:.2f}, above {EKF_VARIANCE_MAX:g} "
                   f"(still reconverging)")
    return problem


def check_in_flight(tel: Telemetry, room: Room, limits: MavlinkConfig, firmware: Firmware,
                    sample: Optional[Sample] = None) -> None:
    """Raise a Fault on a fence breach, a low battery or an estimator without a position (``sample``: the
    latest position, converted already)."""
    if sample is None and tel.ned_m is not None:
        sample = room.sample(tel.ned_m)
    check_fence_and_battery(tel, room, limits, sample)
    if room.levels is not None and sample is not None:  # in flight (not taking off or landing): the floor
        alt = sample.height_m
        if alt < room.safe_floor_m:
            raise Fault(StopReason.FENCE, f"geofence: the vehicle is {alt:.2f} m up, below the safe floor "
                                          f"{room.safe_floor_m:g} m")
    ekf = firmware.ekf_problem(tel.ekf_flags)
    if ekf:
        raise Fault(StopReason.POSITION_LOST, f"position estimate lost: {ekf}")


def level_problems(room: Room, limits: MavlinkConfig) -> list[str]:
    """A room with levels: every level must fly above the safe floor and inside the altitude fence (the top
    level + the margin), with room for the arrival sphere between them. Init validates the same; a config
    edited since is caught here, before a flight."""
    problems = []
    for z in range(1, room.levels + 1):
        alt = room.level_altitude_m(z)
        if alt < room.safe_floor_m:
            problems.append(f"level {z} flies at {alt:g} m, below the safe floor {room.safe_floor_m:g} m")
    top = room.top_altitude_m + limits.fence_margin_m
    if room.ceiling_m is not None and top > room.ceiling_m:
        problems.append(f"the altitude fence (level {room.levels} at {room.top_altitude_m:g} m + the "
                        f"{limits.fence_margin_m:g} m margin) reaches above the ceiling {room.ceiling_m:g} m")
    return problems


def prearm_failing(tel: Telemetry) -> bool:
    """The autopilot reports its pre-arm checks and they fail (PX4 does not report them)."""
    bit = mav.MAV_SYS_STATUS_PREARM_CHECK
    return bool(tel.sensors_present & bit) and not tel.sensors_health & bit


@dataclasses.dataclass(frozen=True)
class MocapReport:
    """The mocap stream as uavq's bridge sees it before a flight: its source and frame, poses read and sent
    on, their rate (Hz), the latest one's age (s), the jitter (ms), the latest position (NED, m) and the
    bridge's verdict (None: flyable)."""

    source: str
    frame: str
    poses: int
    sent: int
    rate_hz: Optional[float]
    age_s: Optional[float]
    jitter_ms: Optional[float]
    position_ned_m: Optional[list[float]]
    problem: Optional[str]


@dataclasses.dataclass(frozen=True)
class Readiness:
    """The preflight report (``uavq preflight``): what the vehicle says now and the problems that would stop a
    flight (``ready`` when there is none). ``room`` is :meth:`Room.describe` with the floor measured where
    the vehicle stands; the link, the EKF origin and home and the mocap come from the backend
    (:meth:`with_link`, :meth:`with_extnav`). :meth:`to_json` is ``preflight --json``."""

    firmware: str
    version: Optional[str]
    mode: str
    armed: bool
    battery_pct: Optional[float]
    battery_v: Optional[float]
    position_ned_m: Optional[list[float]]
    position_grid_m: Optional[list[float]]
    nearest_cell: Optional[list[int]]
    room: dict
    landed_state: Optional[str]
    gps: Optional[str]
    statustext: list[str]
    ekf_flags: Optional[int]
    ekf: str
    problems: list[str]
    link: Optional[str] = None
    system_id: Optional[int] = None
    gps_origin: Optional[list[float]] = None
    origin: Optional[list[float]] = None
    home: Optional[list[float]] = None
    mocap: Optional[MocapReport] = None
    extnav_params: dict = dataclasses.field(default_factory=dict)
    origin_case: Optional[str] = None  # whose EKF origin the vehicle flies on, and why (ExternalNav.origin_case)

    @property
    def ready(self) -> bool:
        return not self.problems

    def with_link(self, url: str, system_id: Optional[int]) -> "Readiness":
        return dataclasses.replace(self, link=url, system_id=system_id)

    def with_extnav(self, gps_origin, origin, home, mocap: Optional[MocapReport], extnav_params: dict,
                    problems: list[str], origin_case: Optional[str] = None) -> "Readiness":
        """The report with what the external-navigation side knows, and its ``problems`` added."""
        return dataclasses.replace(self, gps_origin=list(gps_origin), origin=origin, home=home, mocap=mocap,
                                   extnav_params=dict(extnav_params), problems=self.problems + list(problems),
                                   origin_case=origin_case)

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["mocap"] = None if self.mocap is None else dataclasses.asdict(self.mocap)
        d["statustext"], d["problems"] = list(self.statustext), list(self.problems)
        d["ready"] = self.ready
        return d


def readiness(tel: Telemetry, firmware: Firmware, room: Room, limits: MavlinkConfig) -> Readiness:
    """What the vehicle says now, as the preflight report shows it (:class:`Readiness`), its ``problems``
    what would stop a flight."""
    problems = []
    position_ned = position_grid = nearest = None
    described = room.describe()
    if tel.ned_m is None:
        problems.append("no local position estimate (LOCAL_POSITION_NED)")
    else:
        x, y = grid_position_m(tel, room)
        position_ned = [round(v, 3) for v in tel.ned_m]
        position_grid = [round(x, 3), round(y, 3)]
        nearest = list(room.ned_to_cell(*tel.ned_m))  # (x, y, z) with levels
        if not tel.armed:  # the floor is where it stands (a barometer's estimate is not 0 on the ground)
            described = dataclasses.replace(room, floor_down_m=tel.ned_m[2]).describe()
        else:
            alt = height_m(tel, room)
            if room.nearest_level_error_m(alt) > limits.altitude_tolerance_m and alt > ON_GROUND_M:
                problems.append(f"armed {alt:.2f} m up: neither on the ground nor at the flight altitude"
                                + ("" if room.levels is None else " of a level"))
        if not room.inside(x, y, limits.fence_margin_m):
            problems.append("the vehicle is outside the grid's box + fence margin")
    if room.levels is not None:
        problems.extend(level_problems(room, limits))
    battery = battery_problem(tel, limits)
    if battery:
        problems.append(battery)
    if not tel.has_battery_report:
        problems.append("no battery report (SYS_STATUS)")
    ekf = ekf_takeoff_problem(tel, firmware)
    if ekf:
        problems.append(ekf)
    if prearm_failing(tel):
        # only a "PreArm: ..." line says why; the latest other STATUSTEXT would be a non sequitur
        # (ArduPilot says "PreArm: ..." by itself, "Arm: ..." when asked with MAV_CMD_RUN_PREARM_CHECKS)
        problems.append("pre-arm checks failing" + (f" ({tel.prearm_text})" if tel.prearm_text else ""))
    return Readiness(firmware=firmware.name, version=tel.version, mode=firmware.mode_name(tel.custom_mode),
                     armed=tel.armed, battery_pct=tel.battery_pct, battery_v=tel.battery_v,
                     position_ned_m=position_ned, position_grid_m=position_grid, nearest_cell=nearest,
                     room=described, landed_state=landed_state_name(tel.landed_state), gps=tel.gps,
                     statustext=list(tel.texts), ekf_flags=tel.ekf_flags,
                     ekf="not reported" if tel.ekf_flags is None else (ekf or "healthy"), problems=problems)
