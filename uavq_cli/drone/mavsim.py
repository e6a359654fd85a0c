"""A MAVLink 2 vehicle simulator for testing the MAVLink backend without hardware.

``python -m uavq_cli.drone.mavsim --listen tcp:127.0.0.1:0 --firmware ardupilot --speedup 20`` starts a
simulated multicopter that speaks real MAVLink 2 bytes over TCP or UDP on 127.0.0.1 only. It prints
one line, ``mavsim listening on tcp:127.0.0.1:PORT``, then runs until SIGTERM/SIGINT. Connect with
``tcp:127.0.0.1:PORT`` or, for ``udp:``, ``udpout:127.0.0.1:PORT`` (the simulator answers whoever
wrote to it last, like an autopilot's UDP port). ``--send-to udp:127.0.0.1:PORT`` instead pushes to a
GCS listening with ``udpin:127.0.0.1:PORT``, as a telemetry radio or MAVLink router does.
``--listen serial`` opens a pseudo-terminal and prints ``mavsim listening on serial:/dev/pts/N``: connect
with ``/dev/pts/N:57600`` (a serial device through pyserial; the baud is accepted and has no effect).

What it implements, as ArduCopter or PX4 would (``--firmware``; one :class:`VehicleRules` class per
firmware, whose mode numbers, names and packing are the backend's own, from :mod:`uavq_cli.drone.firmware`):

- HEARTBEAT (1 Hz vehicle time) with the firmware's ``autopilot`` id and its custom-mode encoding
  (ArduCopter: GUIDED 4 / LOITER 5 / LAND 9 / BRAKE 17; PX4: ``main << 16 | sub << 24``, OFFBOARD 6,
  AUTO.TAKEOFF/LOITER/LAND 4.2/4.3/4.6; OFFBOARD only after 1 s of setpoints); MAV_CMD_DO_SET_MODE,
  arm/disarm, NAV_TAKEOFF, NAV_LAND, each answered with COMMAND_ACK; refusals explain themselves in
  STATUSTEXT.
- Only HEARTBEAT, STATUSTEXT and COMMAND_ACK until asked: LOCAL_POSITION_NED, SYS_STATUS,
  BATTERY_STATUS, EXTENDED_SYS_STATE and the estimator's health (EKF_STATUS_REPORT on ArduPilot,
  ESTIMATOR_STATUS on PX4) follow MAV_CMD_SET_MESSAGE_INTERVAL (vehicle time), or, with
  ``--legacy-streams``, only REQUEST_DATA_STREAM; AUTOPILOT_VERSION answers MAV_CMD_REQUEST_MESSAGE.
- Velocity setpoints (SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, velocity-only mask) move the vehicle:
  horizontally with :class:`uavq_cli.sim.KinematicSim` (north as its x, east as its y), vertically with
  a first-order lag. ArduCopter ignores them outside GUIDED, aborts a takeoff on one, and stops after
  3 s (vehicle time) without one; PX4 enters OFFBOARD only while they stream and falls back to
  AUTO.LOITER after 1 s without one.
- LAND descends and disarms 2 s after touchdown. Without a GCS heartbeat for ``--gcs-timeout-s`` while
  armed, the GCS failsafe lands (the indoor setting docs/drone.md recommends).
- ``--speedup``: the vehicle clock (``time_boot_ms`` and every vehicle timeout) runs that many times
  faster than the wall clock.
- Faults, timed in vehicle seconds since arming: ``--drop-link-after-s`` (radio goes silent),
  ``--battery-low-after-s`` (charge falls to ``--battery-low-pct``), ``--pilot-takeover-after-s`` (the
  mode switch goes to LOITER/POSCTL), ``--position-lost-after-s`` (LOCAL_POSITION_NED stops while the
  heartbeat goes on), ``--drift-after-s`` with
  ``--drift-mps`` (a wind pushing the vehicle east, out of the fence), ``--refuse-arm TEXT``,
  ``--refuse-mode``, ``--refuse-takeoff``; ``--position-delay-s`` withholds the position estimate
  (the EKF origin) for a while after boot; ``--ekf-bad-after-s`` (the EKF drops to constant-position
  mode while LOCAL_POSITION_NED goes on), ``--ekf-bad`` (so from boot), ``--no-ekf-report``;
  ``--reboot-at-s`` (a reboot at that vehicle time since boot: silent for a moment, then disarmed, a clock
  from 0, every stream interval forgotten), ``--ignore-first-intervals`` (each first stream request is
  acknowledged and lost).
- ``--events FILE``: one JSON line per event (mode change, arm, takeoff, setpoint timeout, land,
  disarm, faults, and an ``exit`` line with the final state) for tests to check what was commanded.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import Optional

from ..sim import KinematicSim
from .firmware import FIRMWARE_KEYS, ArduPilotGuided, Firmware, PX4Offboard, firmware_named
from .protocol import VELOCITY_ONLY_MASK, mav, mavutil, open_connection, speak_mavlink2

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


@dataclass(frozen=True)
class Options:
    """mavsim's command line, one typed field per option (:func:`build_parser` says what each means)."""

    listen: str
    send_to: Optional[str]
    firmware: str
    speedup: float
    tau_s: float
    start_n: float
    start_e: float
    battery_pct: float
    battery_low_after_s: Optional[float]
    battery_low_pct: float
    drop_link_after_s: Optional[float]
    drift_after_s: Optional[float]
    drift_mps: float
    pilot_takeover_after_s: Optional[float]
    position_lost_after_s: Optional[float]
    ignore_first_intervals: bool
    reboot_at_s: Optional[float]
    ekf_bad_after_s: Optional[float]
    ground_down_m: float
    velocity_bias: tuple[float, float]
    ekf_bad: bool
    ekf_variance_until_s: Optional[float]
    no_ekf_report: bool
    refuse_arm: Optional[str]
    refuse_mode: bool
    refuse_takeoff: bool
    position_delay_s: float
    legacy_streams: bool
    gcs_timeout_s: float
    events: Optional[str]

    @classmethod
    def parse(cls, argv: list[str] | None = None) -> "Options":
        ns = build_parser().parse_args(argv)
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls)})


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
        server._send(server.conn.mav.ekf_status_report_send, flags, var, var, 0.1, 0.1, 0.0)


class PX4Rules(VehicleRules):
    """PX4: OFFBOARD only after a second of setpoints, and left for AUTO.LOITER 1 s (COM_OF_LOSS_T) after
    they stop; NAV_TAKEOFF climbs in AUTO.TAKEOFF, then loiters; no pre-arm report; ESTIMATOR_STATUS, with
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
        if v.in_guided() and sp_age_s > OFFBOARD_LOSS_PX4_S:
            v.event("offboard_lost")
            v.set_mode(self.fw.hover_mode)

    def after_takeoff(self, v: "Vehicle") -> None:
        v.set_mode(self.fw.hover_mode)

    def estimator_flags(self, v: "Vehicle", flags: int) -> int:
        if v.landed and not v.armed:
            # PX4's EKF2 sets CONST_POS_MODE whenever the vehicle is at rest, with a good position
            # (0x03ff on the ground, seen on PX4 SITL)
            flags |= mav.EKF_CONST_POS_MODE | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_AGL | mav.EKF_PRED_POS_HORIZ_ABS
        return flags

    def send_estimator(self, server: "Server", flags: int) -> None:
        server._send(server.conn.mav.estimator_status_send, int(server.vehicle.t_s * 1e6), flags, 0.1, 0.1, 0.1, 0.1,
                     0.0, 0.0, 0.05, 0.05)


RULES = {"ardupilot": ArduCopterRules, "px4": PX4Rules}
assert tuple(RULES) == FIRMWARE_KEYS


class Vehicle:
    """The simulated multicopter's state and rules, advanced in vehicle time. No I/O."""

    def __init__(self, options: Options):
        self.options = options
        self.rules: VehicleRules = RULES[options.firmware]()
        self.fw = self.rules.fw
        self.t_s = 0.0
        self.sim = KinematicSim(options.tau_s, options.start_n, options.start_e)
        self.d_m, self.vd_mps = 0.0, 0.0
        self.armed = False
        self.armed_at_s: float | None = None
        self.ever_airborne = False
        self.mode = self.rules.boot_mode
        self.sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.sp_at_s = -math.inf
        self.sp_stream_since_s = math.inf
        self.sp_timed_out = True
        self.takeoff_d_m: float | None = None
        self.touchdown_at_s: float | None = None
        self.link_up = True
        self.gcs_hb_at_s: float | None = None
        self.battery_pct = float(options.battery_pct)
        self.events: list[dict] = []
        self.texts: list[tuple[int, str]] = []
        self.drifting = False
        self.took_over = False
        self.max_sp_gap_s = 0.0      # longest wait between setpoints while flying on them, s
        self.max_alt_m = 0.0
        self.guided_s = 0.0          # time flown on velocity setpoints, s
        self.position_lost = False
        self.ekf_const_pos = bool(options.ekf_bad)  # the estimator lost its aiding; LOCAL_POSITION_NED goes on
        self.battery_low_fired = False
        self.setpoints = 0
        self.bad_setpoints = 0

    # ---- helpers
    def event(self, name: str, **data) -> None:
        self.events.append({"t_s": round(self.t_s, 3), "event": name, **data})

    def text(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def mode_name(self, mode: int | None = None) -> str:
        mode = self.mode if mode is None else mode
        return self.fw.mode_name(mode) if mode in self.rules.modes else str(mode)

    def set_mode(self, mode: int) -> None:
        if mode != self.mode:
            self.mode = mode
            self.event("mode", mode=self.mode_name())

    @property
    def position_valid(self) -> bool:
        return self.t_s >= self.options.position_delay_s and not self.position_lost

    @property
    def landed(self) -> bool:
        return self.d_m >= -0.05

    @property
    def armed_s(self) -> float:
        return 0.0 if self.armed_at_s is None else self.t_s - self.armed_at_s

    def in_guided(self) -> bool:
        return self.mode == self.fw.control_mode

    def landing(self) -> bool:
        return self.mode == self.fw.land_mode

    def start_land(self, why: str) -> None:
        self.takeoff_d_m = None
        self.set_mode(self.fw.land_mode)
        self.event("land", why=why)

    def battery_v(self) -> float:
        return CELLS * (3.5 + 0.7 * max(0.0, min(100.0, self.battery_pct)) / 100.0)

    def disarm(self, why: str) -> None:
        if self.armed:
            self.armed, self.armed_at_s = False, None
            self.takeoff_d_m = None
            self.event("disarm", why=why)

    # ---- commands: return a MAV_RESULT
    def do_set_mode(self, p1: float, p2: float, p3: float) -> int:
        if self.options.refuse_mode:
            self.text(mav.MAV_SEVERITY_WARNING, "Flight mode change failed")
            return mav.MAV_RESULT_DENIED
        mode = self.fw.mode_from_set_mode_params(p2, p3)
        if mode not in self.rules.modes:
            return mav.MAV_RESULT_UNSUPPORTED
        refused = self.rules.refuse_mode(self, mode)
        if refused is not None:
            return refused
        if mode != self.mode:
            self.rules.entering(self, mode)
        self.set_mode(mode)
        if self.landing():
            self.takeoff_d_m = None
            self.event("land", why="mode")
        return mav.MAV_RESULT_ACCEPTED

    def arm(self, p1: float, p2: float) -> int:
        if p1 >= 0.5:
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            if self.options.refuse_arm:
                self.text(mav.MAV_SEVERITY_CRITICAL, f"PreArm: {self.options.refuse_arm}"[:50])
                return mav.MAV_RESULT_DENIED
            if not self.position_valid:
                self.text(mav.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                return mav.MAV_RESULT_DENIED
            if self.battery_pct < 10:
                self.text(mav.MAV_SEVERITY_CRITICAL, "PreArm: Battery below minimum arming capacity")
                return mav.MAV_RESULT_DENIED
            self.armed, self.armed_at_s = True, self.t_s
            self.touchdown_at_s = None
            self.event("arm", mode=self.mode_name())
            return mav.MAV_RESULT_ACCEPTED
        if self.armed and not self.landed and int(p2) != 21196:
            self.text(mav.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying")
            return mav.MAV_RESULT_DENIED
        self.disarm("command")
        return mav.MAV_RESULT_ACCEPTED

    def takeoff(self, alt_m: float) -> int:
        if self.options.refuse_takeoff:
            self.text(mav.MAV_SEVERITY_CRITICAL, "Takeoff refused")
            return mav.MAV_RESULT_DENIED
        if not self.armed or not self.landed:
            return mav.MAV_RESULT_FAILED
        alt_m = self.rules.takeoff_alt_m(self, alt_m)
        if alt_m is None:
            return mav.MAV_RESULT_FAILED
        self.takeoff_d_m = -abs(alt_m)
        self.event("takeoff", alt_m=abs(alt_m))
        return mav.MAV_RESULT_ACCEPTED

    def setpoint(self, frame: int, mask: int, vn: float, ve: float, vd: float) -> None:
        if frame != mav.MAV_FRAME_LOCAL_NED or mask != VELOCITY_ONLY_MASK:
            self.bad_setpoints += 1
            self.event("bad_setpoint", frame=frame, mask=mask)
            return
        if not self.rules.accepts_setpoint(self):
            return  # ArduCopter silently ignores setpoints outside GUIDED
        self.setpoints += 1
        if self.armed and not self.landed and self.t_s - self.sp_at_s < 1.0:
            self.max_sp_gap_s = max(self.max_sp_gap_s, self.t_s - self.sp_at_s)
        if self.t_s - self.sp_at_s > OFFBOARD_LOSS_PX4_S:  # a new stream: PX4 wants a second of it before OFFBOARD
            self.sp_stream_since_s = self.t_s
        if self.rules.setpoint_aborts_takeoff and self.takeoff_d_m is not None:
            self.takeoff_d_m = None
            self.event("takeoff_aborted", by="setpoint")
        self.sp, self.sp_at_s = (vn, ve, vd), self.t_s
        if self.sp_timed_out:
            self.sp_timed_out = False

    # ---- physics and vehicle rules
    def step(self, dt_s: float) -> None:
        self.t_s += dt_s
        self._faults()
        self._rules()
        cmd = self._command()
        if self.armed and not (self.landed and cmd[2] >= 0.0):
            self.ever_airborne = self.ever_airborne or not self.landed
            self.sim.step(cmd[0], cmd[1], dt_s)
        else:  # on the ground: no horizontal motion
            self.sim.vx = self.sim.vy = 0.0
        k = 1.0 - math.exp(-dt_s / TAU_Z_S)
        self.vd_mps += ((cmd[2] if self.armed else 0.0) - self.vd_mps) * k
        self.d_m += self.vd_mps * dt_s
        if self.d_m >= 0.0:
            self.d_m = 0.0
            self.vd_mps = min(self.vd_mps, 0.0)
        self.max_alt_m = max(self.max_alt_m, -self.d_m)
        if self.armed and not self.landed and self.in_guided() and not self.sp_timed_out:
            self.guided_s += dt_s

    def _faults(self) -> None:
        o = self.options
        if self.armed_at_s is None:
            return
        if o.drop_link_after_s is not None and self.link_up and self.armed_s >= o.drop_link_after_s:
            self.link_up = False
            self.event("link_dropped")
        if o.battery_low_after_s is not None and not self.battery_low_fired and self.armed_s >= o.battery_low_after_s:
            self.battery_low_fired = True
            self.battery_pct = min(self.battery_pct, o.battery_low_pct)
            self.event("battery_low", pct=self.battery_pct)
        if o.pilot_takeover_after_s is not None and not self.took_over and self.armed_s >= o.pilot_takeover_after_s:
            self.took_over = True
            self.set_mode(self.rules.pilot_mode)
            self.event("pilot_takeover")
        if o.position_lost_after_s is not None and not self.position_lost and self.armed_s >= o.position_lost_after_s:
            self.position_lost = True
            self.text(mav.MAV_SEVERITY_CRITICAL, "EKF variance")
            self.event("position_lost")
        if o.ekf_bad_after_s is not None and not self.ekf_const_pos and self.armed_s >= o.ekf_bad_after_s:
            self.ekf_const_pos = True
            self.text(mav.MAV_SEVERITY_CRITICAL, "EKF3 IMU0 lane switch: no position aiding")
            self.event("ekf_bad")
        if o.drift_after_s is not None and not self.drifting and self.armed_s >= o.drift_after_s:
            self.drifting = True
            self.sim.wind_y = o.drift_mps  # east
            self.event("drift", east_mps=o.drift_mps)

    def _rules(self) -> None:
        if not self.armed:
            return
        self.rules.setpoint_rules(self, self.t_s - self.sp_at_s)
        gcs_age = math.inf if self.gcs_hb_at_s is None else self.t_s - self.gcs_hb_at_s
        if not self.landed and not self.landing() and gcs_age > self.options.gcs_timeout_s:
            self.text(mav.MAV_SEVERITY_CRITICAL, "GCS Failsafe")
            self.start_land("gcs_failsafe")
        if self.takeoff_d_m is not None and self.d_m <= self.takeoff_d_m + 0.02:
            self.event("takeoff_done", alt_m=round(-self.d_m, 3))
            self.takeoff_d_m = None
            self.rules.after_takeoff(self)
        if self.landed and self.ever_airborne or self.landed and self.landing():
            if self.touchdown_at_s is None:
                self.touchdown_at_s = self.t_s
                self.event("touchdown", n_m=round(self.sim.x, 3), e_m=round(self.sim.y, 3))
            elif self.t_s - self.touchdown_at_s >= DISARM_AFTER_TOUCHDOWN_S:
                self.disarm("landed")
                self.ever_airborne = False
        else:
            self.touchdown_at_s = None
        delay = self.rules.disarm_unflown_after_s
        if (delay is not None and self.armed and self.landed and not self.ever_airborne and self.takeoff_d_m is None
                and self.armed_s > delay):
            self.disarm("not taken off")

    def _command(self) -> tuple[float, float, float]:
        """The velocity (north, east, down) m/s the vehicle's own controller is flying."""
        if self.landing():
            return 0.0, 0.0, LAND_MPS
        if self.takeoff_d_m is not None:  # climb, slowing down over the last metre like a real autopilot
            return 0.0, 0.0, -min(CLIMB_MPS, 1.5 * (self.d_m - self.takeoff_d_m) + 0.05)
        if self.in_guided() and not self.sp_timed_out:
            # the autopilot holds its velocity *estimate* at the setpoint: an estimate that reads
            # true + bias flies setpoint − bias over the ground (PX4 SITL: 0.2-0.5 m/s for seconds)
            bn, be = self.options.velocity_bias
            return self.sp[0] - bn, self.sp[1] - be, self.sp[2]
        # holding position: brake the horizontal velocity, hold altitude
        return 0.0, 0.0, 0.0

    def state(self) -> dict:
        return {"t_s": round(self.t_s, 3), "armed": self.armed, "mode": self.mode_name(),
                "n_m": round(self.sim.x, 3), "e_m": round(self.sim.y, 3), "d_m": round(self.d_m, 3),
                "battery_pct": round(self.battery_pct, 1), "link_up": self.link_up,
                "setpoints": self.setpoints, "bad_setpoints": self.bad_setpoints,
                "max_setpoint_gap_s": round(self.max_sp_gap_s, 3), "max_alt_m": round(self.max_alt_m, 3),
                "guided_s": round(self.guided_s, 3),
                "last_setpoint_ned_mps": [round(v, 3) for v in self.sp]}


def open_pty_link(source_system: int = 1, source_component: int = 1):
    """The vehicle's end of a pseudo-terminal, as a pymavlink connection speaking MAVLink 2: the GCS
    opens the other end as a serial device (``/dev/pts/N:57600``) through pyserial, exactly as it would a
    telemetry radio on ``/dev/ttyUSB0``. Like a radio, bytes written while nobody listens (or faster than
    the line drains) are dropped. (The class is made here: ``mavutil`` is not imported with this module.)"""
    import termios
    import tty

    class PtyLink(mavutil().mavfile):
        def __init__(self):
            master, self.slave_fd = os.openpty()
            tty.setraw(self.slave_fd, termios.TCSANOW)  # no echo, no line editing, no CR/NL translation
            os.set_blocking(master, False)
            self.device = os.ttyname(self.slave_fd)  # held open too, so the master never reads EIO
            super().__init__(master, self.device, source_system=source_system, source_component=source_component)

        def recv(self, n=None):
            try:
                return os.read(self.fd, n or 4096)
            except (BlockingIOError, OSError):
                return b""

        def write(self, buf):
            try:
                os.write(self.fd, buf)
            except (BlockingIOError, OSError):
                pass  # the line is full: a radio drops it too

        def close(self):
            for fd in (self.fd, self.slave_fd):
                try:
                    os.close(fd)
                except OSError:
                    pass

    return speak_mavlink2(PtyLink())


def parse_address(text: str, option: str = "--listen") -> tuple[str, str, int]:
    """``udp:HOST:PORT`` or ``tcp:HOST:PORT`` on loopback → (kind, host, port)."""
    try:
        kind, host, port = text.split(":")
        port_n = int(port)
    except ValueError:
        raise SystemExit(f"mavsim: {option} {text!r}: expected udp:127.0.0.1:PORT or tcp:127.0.0.1:PORT") from None
    if kind not in ("udp", "tcp"):
        raise SystemExit(f"mavsim: {option} {text!r}: the transport must be udp or tcp")
    if host not in ("127.0.0.1", "localhost"):
        raise SystemExit("mavsim: talks on 127.0.0.1 only")
    return kind, "127.0.0.1", port_n


class Server:
    """The vehicle's MAVLink side: one connection, streams, command handling."""

    STREAMABLE = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_SYS_STATUS,
                  mav.MAVLINK_MSG_ID_BATTERY_STATUS, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                  mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
                  mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS, mav.MAVLINK_MSG_ID_SYSTEM_TIME}

    def __init__(self, options: Options):
        self.options = options
        if options.send_to:  # like a telemetry radio or router pushing to a GCS's udpin port
            kind, host, port = parse_address(options.send_to, "--send-to")
            if kind != "udp":
                raise SystemExit("mavsim: --send-to takes udp:127.0.0.1:PORT")
            self.conn = open_connection(f"udpout:{host}:{port}", source_system=1, source_component=1)
            self.address = f"udp:{host}:{port}"
        elif options.listen == "serial":  # a pseudo-terminal, opened by the GCS as a serial device
            self.conn = open_pty_link()
            self.address = f"serial:{self.conn.device}"
        else:
            kind, host, port = parse_address(options.listen)
            url = f"{'udpin' if kind == 'udp' else 'tcpin'}:{host}:{port}"
            self.conn = open_connection(url, source_system=1, source_component=1)
            sock = self.conn.port if kind == "udp" else self.conn.listen
            self.address = f"{kind}:{host}:{sock.getsockname()[1]}"
        self.vehicle = Vehicle(options)
        self.intervals_s: dict[int, float] = {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self.next_s: dict[int, float] = {mav.MAVLINK_MSG_ID_HEARTBEAT: 0.0}
        self.events_file = open(options.events, "a", encoding="utf-8") if options.events else None
        self.stop = False
        self.rebooted = False
        self.ignored_once: set[int] = set()

    # ---- output
    def _send(self, fn, *a, **kw) -> None:
        if self.vehicle.link_up:
            try:
                fn(*a, **kw)
            except OSError:
                pass

    def flush_events(self) -> None:
        if self.events_file:
            for e in self.vehicle.events:
                self.events_file.write(json.dumps(e, sort_keys=True) + "\n")
            self.events_file.flush()
        self.vehicle.events.clear()

    def send_texts(self) -> None:
        for sev, text in self.vehicle.texts:
            self._send(self.conn.mav.statustext_send, sev, text.encode()[:50])
        self.vehicle.texts.clear()

    def send_stream(self, msg_id: int) -> None:
        v, m = self.vehicle, self.conn.mav
        t_ms = int(v.t_s * 1000) & 0xFFFFFFFF
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
            status = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
            self._send(m.heartbeat_send, mav.MAV_TYPE_QUADROTOR, v.fw.autopilot, base, v.mode, status)
        elif msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if v.position_valid:
                bn, be = self.options.velocity_bias
                self._send(m.local_position_ned_send, t_ms, v.sim.x, v.sim.y, v.d_m + self.options.ground_down_m,
                           v.sim.vx + bn, v.sim.vy + be, v.vd_mps)
        elif msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            prearm = mav.MAV_SYS_STATUS_PREARM_CHECK
            present = prearm if v.rules.reports_prearm else 0
            health = prearm if (v.rules.reports_prearm and v.position_valid and not self.options.refuse_arm) else 0
            self._send(m.sys_status_send, present, present, health, 200, int(v.battery_v() * 1000), 1000,
                       int(round(v.battery_pct)), 0, 0, 0, 0, 0, 0)
        elif msg_id == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            cell_mv = int(v.battery_v() / CELLS * 1000)
            self._send(m.battery_status_send, 0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500,
                       [cell_mv] * CELLS + [65535] * 6, 100, -1, -1, int(round(v.battery_pct)))
        elif msg_id in (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS):
            if v.ekf_const_pos:  # no position aiding: ArduPilot's EKF3 says so with CONST_POS_MODE (0x00a7)
                flags = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS | mav.EKF_CONST_POS_MODE
            elif v.position_valid:
                healthy = (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT | mav.EKF_POS_HORIZ_REL
                           | mav.EKF_POS_VERT_ABS | mav.EKF_PRED_POS_HORIZ_REL)
                flags = v.rules.estimator_flags(v, healthy)
            else:  # no origin / external navigation yet
                flags = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS
            v.rules.send_estimator(self, flags)
        elif msg_id == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            self._send(m.system_time_send, 0, t_ms)
        elif msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mav.MAV_LANDED_STATE_ON_GROUND if v.landed else mav.MAV_LANDED_STATE_IN_AIR
            self._send(m.extended_sys_state_send, mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def send_version(self) -> None:
        major, minor, patch = self.vehicle.rules.version
        sw = (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        self._send(self.conn.mav.autopilot_version_send, caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    # ---- input
    def handle(self, msg) -> None:
        v = self.vehicle
        if not v.link_up:
            return  # the radio is gone: nothing arrives either
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS:
                v.gcs_hb_at_s = v.t_s
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            v.setpoint(msg.coordinate_frame, msg.type_mask, msg.vx, msg.vy, msg.vz)
        elif kind == "COMMAND_LONG":
            self.command(msg)
        elif kind == "REQUEST_DATA_STREAM":
            self.data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)

    # the classic stream groups (ArduPilot's STREAM_POSITION and STREAM_EXTENDED_STATUS), for GCSs that
    # ask with REQUEST_DATA_STREAM instead of SET_MESSAGE_INTERVAL
    DATA_STREAMS = {mav.MAV_DATA_STREAM_POSITION: (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,),
                    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (mav.MAVLINK_MSG_ID_SYS_STATUS,)}

    def data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        groups = self.DATA_STREAMS.values() if stream_id == mav.MAV_DATA_STREAM_ALL else (
            [self.DATA_STREAMS[stream_id]] if stream_id in self.DATA_STREAMS else [])
        self.vehicle.event("data_stream", stream=stream_id, rate_hz=rate_hz, start=bool(start))
        for ids in groups:
            for msg_id in ids:
                if start and rate_hz > 0:
                    self.intervals_s[msg_id] = 1.0 / rate_hz
                    self.next_s[msg_id] = self.vehicle.t_s
                else:
                    self.intervals_s.pop(msg_id, None)

    def command(self, msg) -> None:
        v, c = self.vehicle, msg.command
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        if c == mav.MAV_CMD_DO_SET_MODE:
            result = v.do_set_mode(p[0], p[1], p[2])
        elif c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = v.arm(p[0], p[1])
        elif c == mav.MAV_CMD_NAV_TAKEOFF:
            result = v.takeoff(p[6])
        elif c == mav.MAV_CMD_NAV_LAND:
            if v.armed:
                v.start_land("command")
            result = mav.MAV_RESULT_ACCEPTED
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            v.event("message_interval", msg_id=msg_id)
            if self.options.ignore_first_intervals and msg_id not in self.ignored_once:
                self.ignored_once.add(msg_id)  # acknowledged, then forgotten: as if the request was lost
                self._send(self.conn.mav.command_ack_send, c, mav.MAV_RESULT_ACCEPTED, 0, 0, msg.get_srcSystem(),
                           msg.get_srcComponent())
                return
            if self.options.legacy_streams:
                v.event("message_interval_refused", msg_id=msg_id)
            ekf_ids = (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS)
            if (msg_id not in self.STREAMABLE or self.options.legacy_streams
                    or (msg_id in ekf_ids and self.options.no_ekf_report)):
                result = mav.MAV_RESULT_UNSUPPORTED
            else:
                if interval_us < 0:
                    self.intervals_s.pop(msg_id, None)
                elif interval_us == 0:
                    if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
                        self.intervals_s[msg_id] = 1.0
                    else:
                        self.intervals_s.pop(msg_id, None)
                else:
                    self.intervals_s[msg_id] = max(interval_us / 1e6, 0.002)
                    self.next_s[msg_id] = v.t_s
                result = mav.MAV_RESULT_ACCEPTED
        elif c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or int(p[0]) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                result = mav.MAV_RESULT_ACCEPTED
                self._send(self.conn.mav.command_ack_send, c, result, 0, 0, msg.get_srcSystem(),
                           msg.get_srcComponent())
                self.send_version()
                return
            result = mav.MAV_RESULT_UNSUPPORTED
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        self._send(self.conn.mav.command_ack_send, c, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.send_texts()

    def reboot(self) -> None:
        """Power-cycle the autopilot where it stands: disarmed, default mode, a clock from 0, and every
        stream interval forgotten (HEARTBEAT only), as after a real reboot."""
        old = self.vehicle
        old.event("reboot", state=old.state())
        self.flush_events()
        self.vehicle = Vehicle(self.options)
        self.vehicle.sim.x, self.vehicle.sim.y = old.sim.x, old.sim.y
        self.vehicle.battery_pct = old.battery_pct
        self.rebooted = True
        self.intervals_s = {mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self.next_s = {mav.MAVLINK_MSG_ID_HEARTBEAT: 0.0}

    # ---- the loop
    def read_inputs(self) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except OSError:
                return
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA":
                self.handle(msg)

    def run(self) -> None:
        speedup = self.options.speedup
        wall0 = time.monotonic()
        v = self.vehicle
        while not self.stop:
            self.read_inputs()  # first: what arrived while we were busy happened before the physics below
            now_v = (time.monotonic() - wall0) * speedup
            if now_v - v.t_s > MAX_LAG_S:
                # starved of CPU: let the vehicle clock slip (as SITL does) rather than jump ahead
                wall0 += (now_v - v.t_s - PHYSICS_DT_S) / speedup
                now_v = v.t_s + PHYSICS_DT_S
            if self.options.reboot_at_s is not None and not self.rebooted and v.t_s >= self.options.reboot_at_s:
                self.reboot()
                v = self.vehicle
                wall0 = time.monotonic() + BOOT_S / speedup  # silent while it boots, then a clock from 0
                continue
            while v.t_s + PHYSICS_DT_S <= now_v:
                v.step(PHYSICS_DT_S)
                for msg_id, interval in self.intervals_s.items():
                    if v.t_s >= self.next_s.get(msg_id, 0.0):
                        self.send_stream(msg_id)
                        nxt = self.next_s.get(msg_id, 0.0) + interval
                        self.next_s[msg_id] = nxt if nxt > v.t_s else v.t_s + interval
            self.send_texts()
            if v.events:
                self.flush_events()
            self.read_inputs()
            wait_v = v.t_s + PHYSICS_DT_S - (time.monotonic() - wall0) * speedup
            try:
                self.conn.select(min(max(wait_v / speedup, 0.0), 0.01))
            except (OSError, ValueError):
                time.sleep(0.001)
        v.event("exit", state=v.state())
        self.flush_events()
        try:
            self.conn.close()
        except OSError:
            pass


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers N,E, got {text!r}") from None
    return a, b


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m uavq_cli.drone.mavsim",
                                description="A MAVLink 2 multicopter simulator on 127.0.0.1 for testing uavq's "
                                            "MAVLink backend (ArduCopter- or PX4-style). Times are vehicle "
                                            "seconds; fault times count from arming.")
    p.add_argument("--listen", default="tcp:127.0.0.1:5760",
                   help="udp:127.0.0.1:PORT or tcp:127.0.0.1:PORT (PORT 0 picks a free one), or serial "
                        "(a pseudo-terminal; connect to the /dev/pts/N it prints, with any baud) [tcp:127.0.0.1:5760]")
    p.add_argument("--send-to", default=None, metavar="udp:127.0.0.1:PORT",
                   help="instead of listening, send to a GCS listening there (connect it with udpin:127.0.0.1:PORT)")
    p.add_argument("--firmware", choices=FIRMWARE_KEYS, default="ardupilot", help="mode encoding and rules")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicle clock / wall clock [1]")
    p.add_argument("--tau-s", type=float, default=1.5,
                   help="horizontal velocity lag, s (KinematicSim); ArduCopter 4.7 SITL's one-cell moves fit 1.45 "
                        "(docs/sitl-fit.md) [1.5]")
    p.add_argument("--start-n", type=float, default=0.0, help="start position north, m [0]")
    p.add_argument("--start-e", type=float, default=0.0, help="start position east, m [0]")
    p.add_argument("--battery-pct", type=float, default=95.0, help="battery charge at boot, %% [95]")
    p.add_argument("--battery-low-after-s", type=float, default=None,
                   help="the charge falls to --battery-low-pct this long after arming, s")
    p.add_argument("--battery-low-pct", type=float, default=15.0, help="charge after the fall, %% [15]")
    p.add_argument("--drop-link-after-s", type=float, default=None,
                   help="the link goes silent (both ways) this long after arming, s")
    p.add_argument("--drift-after-s", type=float, default=None,
                   help="a wind starts pushing the vehicle east this long after arming, s")
    p.add_argument("--drift-mps", type=float, default=3.0, help="the drift wind, m/s [3]")
    p.add_argument("--pilot-takeover-after-s", type=float, default=None,
                   help="a pilot flips the mode switch (ArduPilot LOITER, PX4 POSCTL) this long after arming, s")
    p.add_argument("--position-lost-after-s", type=float, default=None,
                   help="the position estimate is lost (LOCAL_POSITION_NED stops) this long after arming, s")
    p.add_argument("--ignore-first-intervals", action="store_true",
                   help="acknowledge the first SET_MESSAGE_INTERVAL for each message but stream nothing (a lost "
                        "request)")
    p.add_argument("--reboot-at-s", type=float, default=None,
                   help="the autopilot reboots once at this vehicle time after boot, s: silent for a moment, then "
                        "disarmed, in its default mode, with a clock from 0 and no streams but HEARTBEAT")
    p.add_argument("--ekf-bad-after-s", type=float, default=None,
                   help="the EKF falls back to constant-position mode this long after arming, s (LOCAL_POSITION_NED "
                        "keeps streaming, no longer meaningful)")
    p.add_argument("--ground-down-m", type=float, default=0.0,
                   help="the estimated down of the vehicle standing on the floor, m: a barometer's drift (PX4 SITL "
                        "sits 0.3-0.6 m off the origin's level) [0]")
    p.add_argument("--velocity-bias", type=_pair, default=(0.0, 0.0), metavar="N,E",
                   help="the velocity estimate reads the true velocity plus this (north, east), m/s, and the "
                        "vehicle flies its estimate at the setpoint (PX4 SITL: 0.2-0.5 m/s) [0,0]")
    p.add_argument("--ekf-bad", action="store_true", help="the EKF is in constant-position mode from boot")
    p.add_argument("--ekf-variance-until-s", type=float, default=None,
                   help="ArduPilot: EKF_STATUS_REPORT's velocity and position variances are 0.9 (flags healthy) "
                        "until this vehicle time, s")
    p.add_argument("--no-ekf-report", action="store_true",
                   help="send no EKF_STATUS_REPORT / ESTIMATOR_STATUS (refuse their SET_MESSAGE_INTERVAL)")
    p.add_argument("--refuse-arm", default=None, metavar="TEXT", help='refuse arming with STATUSTEXT "PreArm: TEXT"')
    p.add_argument("--refuse-mode", action="store_true", help="refuse every mode change")
    p.add_argument("--refuse-takeoff", action="store_true", help="refuse NAV_TAKEOFF")
    p.add_argument("--position-delay-s", type=float, default=0.0,
                   help="no position estimate (EKF origin) until this vehicle time after boot, s [0]")
    p.add_argument("--legacy-streams", action="store_true",
                   help="refuse SET_MESSAGE_INTERVAL (UNSUPPORTED); stream only on REQUEST_DATA_STREAM, as older "
                        "ArduPilot does")
    p.add_argument("--gcs-timeout-s", type=float, default=5.0,
                   help="GCS failsafe: land when armed and no GCS heartbeat for this long, s [5]")
    p.add_argument("--events", default=None, metavar="FILE", help="append one JSON line per event to FILE")
    return p


def main(argv: list[str] | None = None) -> int:
    options = Options.parse(argv)
    if options.speedup <= 0:
        raise SystemExit("mavsim: --speedup must be positive")
    server = Server(options)

    def _stop(signum, frame):
        server.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    sys.stdout.write(f"mavsim {'sending to' if options.send_to else 'listening on'} {server.address}\n")
    sys.stdout.flush()
    server.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
