"""mavsim's vehicle: the options it runs with and the simulated multicopter (physics, battery, faults)."""

from __future__ import annotations

import math

from ...sim import KinematicSim, PositionTracker
from ..protocol import POS_VEL_ACC_MASK, VELOCITY_ONLY_MASK, mav
from .gps import Gps
from .options import Options
from .rules import (CELLS, CLIMB_MPS, DISARM_AFTER_TOUCHDOWN_S, LAND_MPS, OFFBOARD_LOSS_PX4_S, RULES, TAU_Z_S,
                    VehicleRules)

# the vertical position gain of the modelled autopilot on a full setpoint, (m/s)/m (ArduCopter's PSC_POSZ_P 1)
Z_POS_P = 1.0


class Vehicle:
    """The simulated multicopter's state and rules, advanced in vehicle time. No I/O."""

    def __init__(self, options: Options):
        self.options = options
        self.rules: VehicleRules = RULES[options.firmware]()
        self.fw = self.rules.fw
        self.t_s = 0.0
        self.sim = KinematicSim(options.tau_s, (options.start_n, options.start_e))
        self.d_m, self.vd_mps = 0.0, 0.0
        self.armed = False
        self.armed_at_s: float | None = None
        self.ever_airborne = False
        self.mode = self.rules.boot_mode
        self.sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
        # a position + velocity + acceleration setpoint (``--move trajectory``): its position and acceleration
        # (north, east, down), tracked by the autopilot's position controller; None: fly the velocity ``sp``
        self.sp_pos_acc: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
        self.tracker = PositionTracker(options.tau_s)
        self.tracker_z = PositionTracker(TAU_Z_S, Z_POS_P)
        self.trajectory_setpoints = 0
        self.velocity_after_trajectory = 0  # velocity-only setpoints flown once full ones came (mixing the two)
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
        self.snagged = False
        self.took_over = False
        self.max_sp_gap_s = 0.0      # longest wait between setpoints while flying on them, s
        self.max_alt_m = 0.0
        self.guided_s = 0.0          # time flown on velocity setpoints, s
        self.position_lost = False
        self.failsafe_landing = False  # PX4's offboard-loss failsafe: descending in the mode it reports
        self.ekf_const_pos = bool(options.ekf_bad)  # the estimator lost its aiding; LOCAL_POSITION_NED goes on
        self.battery_low_fired = False
        self.setpoints = 0
        self.bad_setpoints = 0
        try:
            self.gps = Gps(options.firmware, options.home, options.gps_probe_s, tuple(options.param or ()))
        except ValueError as exc:
            raise SystemExit(f"mavsim: --param: {exc}") from None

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
        return (self.t_s >= self.options.position_delay_s and not self.position_lost
                and self.gps.has_position())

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
            self.failsafe_landing = False
            if why == "landed":
                self.rules.disarmed_by_landing(self)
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
            if self.fw.needs_home and self.gps.home is None:
                self.text(mav.MAV_SEVERITY_CRITICAL, "PreArm: AHRS: waiting for home")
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
        if not self.armed or not self.landed or self.takeoff_d_m is not None:
            # ArduCopter: no takeoff while one is under way or in the air (a resent takeoff is FAILED, seen on SITL)
            return mav.MAV_RESULT_FAILED
        alt_m = self.rules.takeoff_alt_m(self, alt_m)
        if alt_m is None:
            return mav.MAV_RESULT_FAILED
        self.takeoff_d_m = -abs(alt_m)
        self.event("takeoff", alt_m=abs(alt_m))
        return mav.MAV_RESULT_ACCEPTED

    def setpoint(self, frame: int, mask: int, vn: float, ve: float, vd: float, pva=None) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED: velocity only, or (mask :data:`POS_VEL_ACC_MASK`) position,
        velocity and acceleration, ``pva`` carrying the message's position and acceleration."""
        full = mask == POS_VEL_ACC_MASK and pva is not None
        if frame != mav.MAV_FRAME_LOCAL_NED or not (mask == VELOCITY_ONLY_MASK or full):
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
        if not full and self.trajectory_setpoints and not self.landing():
            self.velocity_after_trajectory += 1
        self.sp_pos_acc = pva if full else None
        self.trajectory_setpoints += full
        if self.sp_timed_out:
            self.sp_timed_out = False

    # ---- physics and vehicle rules
    def step(self, dt_s: float) -> None:
        self.t_s += dt_s
        self.gps.step(self.t_s)
        self._faults()
        self._rules()
        cmd = self._command()
        if self.armed and not (self.landed and cmd[2] >= 0.0) and not self.snagged:
            self.ever_airborne = self.ever_airborne or not self.landed
            self.sim.step(cmd[0], cmd[1], 0.0, dt_s)  # the vertical is its own model below
        else:  # on the ground (or snagged): no horizontal motion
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
        if o.die_after_s is not None and self.armed_s >= o.die_after_s:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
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
        if o.snag_after_s is not None and not self.snagged and self.armed_s >= o.snag_after_s:
            self.snagged = True
            self.event("snagged", n_m=round(self.sim.x, 3), e_m=round(self.sim.y, 3))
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
        if self.landed and self.ever_airborne or self.landed and (self.landing() or self.failsafe_landing):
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
        if self.landing() or self.failsafe_landing:
            return 0.0, 0.0, LAND_MPS
        if self.takeoff_d_m is not None:  # climb, slowing down over the last metre like a real autopilot
            return 0.0, 0.0, -min(CLIMB_MPS, 1.5 * (self.d_m - self.takeoff_d_m) + 0.05)
        if self.in_guided() and not self.sp_timed_out:
            # the autopilot holds its velocity *estimate* at the setpoint: an estimate that reads
            # true + bias flies setpoint − bias over the ground (PX4 SITL: 0.2-0.5 m/s for seconds)
            bn, be = self.options.velocity_bias
            if self.sp_pos_acc is not None:
                return self._track(bn, be)
            return self.sp[0] - bn, self.sp[1] - be, self.sp[2]
        # holding position: brake the horizontal velocity, hold altitude
        return 0.0, 0.0, 0.0

    def _track(self, bn: float, be: float) -> tuple[float, float, float]:
        """The velocity an autopilot's position controller flies on a full setpoint: sim.py's
        :class:`~uavq_cli.sim.PositionTracker` horizontally, closing its velocity term on the (biased) estimate
        it flies by; vertically the same tracker through the vertical lag."""
        (pn, pe, pd), (an, ae, ad) = self.sp_pos_acc
        s = self.sim
        un, ue, _ = self.tracker.command(((pn, pe), self.sp[:2], (an, ae)), (s.x, s.y), (s.vx + bn, s.vy + be))
        # the vertical through its own lag (TAU_Z_S), the same tracker (a second axis at rest: no 1-axis form)
        ud, _, _ = self.tracker_z.command(((pd, 0.0), (self.sp[2], 0.0), (ad, 0.0)), (self.d_m, 0.0), (self.vd_mps, 0.0))
        return un - bn, ue - be, ud

    def state(self) -> dict:
        return {"t_s": round(self.t_s, 3), "armed": self.armed, "mode": self.mode_name(),
                "n_m": round(self.sim.x, 3), "e_m": round(self.sim.y, 3), "d_m": round(self.d_m, 3),
                "battery_pct": round(self.battery_pct, 1), "link_up": self.link_up,
                "setpoints": self.setpoints, "bad_setpoints": self.bad_setpoints,
                "max_setpoint_gap_s": round(self.max_sp_gap_s, 3), "max_alt_m": round(self.max_alt_m, 3),
                "guided_s": round(self.guided_s, 3),
                "last_setpoint_ned_mps": [round(v, 3) for v in self.sp],
                "trajectory_setpoints": self.trajectory_setpoints,
                "velocity_after_trajectory": self.velocity_after_trajectory}
