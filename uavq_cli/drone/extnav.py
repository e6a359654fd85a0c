"""Flying without GPS: what uavq does for a vehicle whose position comes from motion capture.

:class:`ExternalNav` is the flight sequence's one helper for it, on one :class:`~.link.Link`:

- **EKF origin and home.** A vehicle with no GPS (the session streams mocap, or the autopilot is configured
  without one: :attr:`~.firmware.Firmware.gps_params`, ArduPilot GPS1_TYPE 0) has no EKF origin until it
  is given one, and ArduPilot refuses to arm without a home ("AHRS: waiting for home"). Once the mocap
  poses have settled in the EKF, uavq sends the session's ``gps_origin`` as SET_GPS_GLOBAL_ORIGIN, then
  MAV_CMD_DO_SET_HOME (COMMAND_INT) at the same point, each again every couple of seconds until the
  vehicle reports it back (GPS_GLOBAL_ORIGIN, HOME_POSITION). A GPS vehicle keeps its own origin, even
  while GPS_RAW_INT says "no GPS" (what a GPS still being probed after boot reports: ArduPilot keeps the
  first origin it gets until it reboots, so one given then would stay kilometres off once the GPS fixes);
  so does PX4, which needs none (:attr:`~.firmware.Firmware.takes_origin`). :meth:`origin_case` says which
  case a vehicle is, in one line.
- **The mocap bridge** (:mod:`.mocap`), started when the link opens and stopped when it closes: every
  pose goes to the autopilot as the firmware's external-navigation message, timestamped on the vehicle's
  clock; :meth:`flight_problem` is what the flight sequence lands the vehicle on.
- **The autopilot's parameters** for external navigation (:attr:`~.firmware.Firmware.extnav_params`):
  read and named by preflight, written only by :meth:`write_params`, which the user asks for.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Optional

from ..config import MavlinkConfig
from ..errors import BackendError
from .link import Link
from .mocap import Bridge, Pose, connect_wait_s, open_source
from .params import get_param, set_param
from .protocol import mav

ORIGIN_RESEND_S = 2.0   # wall seconds between attempts at the origin and home until the vehicle confirms
# vehicle seconds of poses before the estimator's word counts: an EKF that lost the stream (the last
# command's) keeps its old flags for seconds, then starts again from the first new pose ("Arm: Need
# Position Estimate" if armed right then)
MOCAP_SETTLE_S = 3.0
# the EKF has taken the mocap's position when its own horizontal position is this close to the latest pose
# (PX4, after landing without poses, dead-reckons metres away and needs a while to reset to them again)
MOCAP_AGREE_M = 0.3


class ExternalNav:
    """Origin, home, mocap bridge and parameters for one link (see the module docstring)."""

    def __init__(self, link: Link, cfg: MavlinkConfig, on_info: Callable[[str], None]):
        self.link, self.cfg = link, cfg
        self.on_info = on_info
        self.bridge: Optional[Bridge] = None
        self._origin_sent_at = self._home_sent_at = 0.0
        self._origin_said = False
        #: the vehicle's GPS setting as it reports it (:attr:`~.firmware.Firmware.gps_params`): (name, value),
        #: None until read or when it reports none of them; read by :meth:`start` when the origin hangs on it
        self.gps_setting: Optional[tuple[str, float]] = None
        self._gps_read = False
        self.params: dict[str, Optional[float]] = {}  # read by read_params: name → value (None: unknown)

    @property
    def tel(self):
        return self.link.tel

    # ------------------------------------------------------------------ starting and stopping
    def start(self) -> None:
        """After the link opened: ask what it knows of its origin, home and GPS; start the bridge."""
        link = self.link
        link.streams.once_a_second(mav.MAVLINK_MSG_ID_GPS_RAW_INT)
        for msg_id in (mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mav.MAVLINK_MSG_ID_HOME_POSITION):
            link.command_nowait(mav.MAV_CMD_REQUEST_MESSAGE, msg_id)
        if not self._gps_read and not self.cfg.mocap and link.firmware.takes_origin:
            self._gps_read = True  # a parameter that changes only with a reboot: once per backend
            self.gps_setting = self.read_gps_setting()
            self.on_info(f"EKF origin: {self.origin_case()}")
        if self.cfg.mocap and self.bridge is None:
            wait_s = connect_wait_s(self.cfg.mocap)
            if wait_s:  # a source may take a while to answer, or never: say what uavq waits for, and how long
                self.on_info(f"connecting to mocap {self.cfg.mocap} (up to {wait_s:g} s)")
            source = open_source(self.cfg.mocap, self.cfg.mocap_frame, self.cfg.mocap_body, self.cfg.gps_origin)
            self.bridge = Bridge(source, self._send_pose, self.cfg.mocap_timeout_s, self.cfg.mocap_min_rate_hz,
                                 self.cfg.mocap_jump_m, clock_ratio=lambda: self.tel.clock.rate)
            self.on_info(f"streaming mocap {source.describe} to the autopilot as external navigation "
                         f"({source.frame} frame)")

    def close(self) -> None:
        if self.bridge is not None:
            self.bridge.close()
            self.bridge = None

    def _send_pose(self, pose: Pose) -> None:
        t = self.tel.clock.at(pose.t_wall)
        if t is None or self.link.conn is None or self.link.firmware is None:
            return  # the vehicle's clock is not known yet: a pose without a time would be fused wrongly
        self.link.firmware.send_pose(self.link, int(t * 1e6), pose.ned_m, pose.q_ned, 0)

    # ------------------------------------------------------------------ origin and home
    def read_gps_setting(self) -> Optional[tuple[str, float]]:
        """The first of the firmware's :attr:`~.firmware.Firmware.gps_params` the autopilot reports, with
        its value (None: it reports none of them)."""
        for name in self.link.firmware.gps_params:
            value = get_param(self.link, name)
            if value is not None:
                return name, value
        return None

    @property
    def responsible(self) -> bool:
        """Whether the origin and home are uavq's to give: the session streams mocap (indoors), or the
        autopilot is configured without GPS. Never on GPS_RAW_INT's "no GPS" alone (a GPS being probed)."""
        if self.link.firmware is None or not self.link.firmware.takes_origin:
            return False
        return bool(self.cfg.mocap) or (self.gps_setting is not None and self.gps_setting[1] == 0)

    def origin_case(self) -> str:
        """Whose EKF origin this vehicle flies on, and why, in one line (the preflight report's)."""
        fw = self.link.firmware
        lat, lon, alt = self.cfg.gps_origin
        given = f"uavq sets the EKF origin and home to {lat:.6f},{lon:.6f}, {alt:g} m (gps_origin)"
        if fw is None:
            return "unknown (no autopilot yet)"
        if not fw.takes_origin:
            return f"{fw.name} takes none from uavq" + (": it flies on the mocap alone" if self.cfg.mocap else "")
        if self.cfg.mocap:
            return f"indoors (--mocap): {given}"
        if self.gps_setting is None:
            return (f"the vehicle's own ({' / '.join(fw.gps_params)} not reported, so uavq cannot tell it has "
                    f"no GPS and gives it none)")
        name, value = self.gps_setting
        if value == 0:
            return f"no GPS ({name} 0): {given}"
        return f"the vehicle's own, from its GPS ({name} {value:g})"

    def tend(self) -> None:
        """Called from every wait before a flight: send the origin, then the home, until confirmed."""
        if not self.responsible or not self.settled():
            return  # an origin given before the EKF fuses the poses puts PX4's local frame kilometres off
        now = time.monotonic()
        lat, lon, alt = self.cfg.gps_origin
        tel, link = self.tel, self.link
        if tel.origin is None:
            if now - self._origin_sent_at >= ORIGIN_RESEND_S:
                self._origin_sent_at = now
                if not self._origin_said:
                    self._origin_said = True
                    self.on_info(f"no global position: setting the EKF origin and home to {lat:.6f},{lon:.6f}, "
                                 f"{alt:g} m (gps_origin)")
                link.send_raw(link.conn.mav.set_gps_global_origin_send, link.conn.target_system, int(lat * 1e7),
                              int(lon * 1e7), int(alt * 1000), int(time.time() * 1e6))
                link.command_nowait(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            return
        if tel.home is None and now - self._home_sent_at >= ORIGIN_RESEND_S:
            self._home_sent_at = now
            # COMMAND_INT: COMMAND_LONG's float32 would put the home ~0.5 m off (a longitude of 149° has 7 digits)
            link.send_raw(link.conn.mav.command_int_send, link.conn.target_system, link.conn.target_component,
                          mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 0, int(lat * 1e7),
                          int(lon * 1e7), float(alt))
            link.command_nowait(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)

    def origin_problems(self) -> list[str]:
        if not self.responsible:
            return []
        problems = []
        if self.tel.origin is None:
            problems.append("no EKF origin yet (SET_GPS_GLOBAL_ORIGIN sent, not confirmed)")
        elif self.link.firmware.needs_home and self.tel.home is None:
            problems.append("no home position yet (MAV_CMD_DO_SET_HOME sent, not confirmed): the autopilot "
                            "refuses to arm without one")
        return problems

    # ------------------------------------------------------------------ the mocap stream
    def flight_problem(self) -> Optional[str]:
        """What is wrong with the mocap stream now, worded for the stop line (None: fine, or no mocap)."""
        if self.bridge is None:
            return None
        return self.bridge.problem

    def disagreement_m(self) -> Optional[float]:
        """How far the EKF's horizontal position is from the latest mocap pose, m (None: either is missing)."""
        last = None if self.bridge is None else self.bridge.stats().last
        if last is None or self.tel.ned_m is None:
            return None
        return math.hypot(self.tel.ned_m[0] - last.ned_m[0], self.tel.ned_m[1] - last.ned_m[1])

    def settled(self) -> bool:
        """Whether the autopilot has had poses for MOCAP_SETTLE_S of vehicle time and its EKF agrees with
        them (True without mocap)."""
        b = self.bridge
        if b is None:
            return True
        if b.first_sent_wall is None or (time.monotonic() - b.first_sent_wall) * self.tel.clock.rate < MOCAP_SETTLE_S:
            return False
        d = self.disagreement_m()
        return d is not None and d <= MOCAP_AGREE_M

    def agreement_problem(self) -> Optional[str]:
        d = self.disagreement_m()
        if d is None or d <= MOCAP_AGREE_M:
            return None
        return (f"the EKF's position is {d:.2f} m from the mocap's (not fused yet, or the axes disagree: check "
                f"--mocap-frame, --origin and --heading)")

    def wait_settled(self, wall_s: float) -> None:
        """Before a flight: until the autopilot has had MOCAP_SETTLE_S of poses (BackendError when the stream
        has a problem at the deadline)."""
        if self.bridge is None:
            return
        if not self.link.wait(self.settled, "the mocap stream to settle in the EKF", wall_s=wall_s, fail=False,
                              check=self.tend,
                              progress=lambda: self.flight_problem() or self.agreement_problem() or ""):
            why = self.flight_problem() or self.agreement_problem() or "no pose reached the autopilot"
            raise BackendError(f"preflight: {why}")

    def arming_problems(self) -> list[str]:
        """What stands between this vehicle and arming, of uavq's part: the origin and home, the stream."""
        stream = self.flight_problem()
        return self.origin_problems() + ([stream] if stream else [])

    def have_first_poses(self) -> bool:
        """Enough to report on the stream: a rate window of poses and the vehicle's clock rate known (a
        SITL's runs faster) — True without mocap."""
        return self.bridge is None or (self.bridge.has_rate_window and self.tel.clock.known)

    # ------------------------------------------------------------------ parameters
    def read_params(self) -> None:
        for name in self.link.firmware.extnav_params:
            self.params[name] = get_param(self.link, name)

    def param_problems(self) -> list[str]:
        """The external-navigation parameters that are not set for it, each with what to set (only when
        the session streams mocap: a GPS vehicle needs none of them)."""
        if not self.cfg.mocap or not self.params:
            return []
        wrong = []
        for name, (ok, want, why) in self.link.firmware.extnav_params.items():
            value = self.params.get(name)
            if value is None:
                wrong.append(f"{name} unknown (not reported)")
            elif value not in ok:
                wrong.append(f"{name} is {value:g}, set {want:g} ({why})")
        if not wrong:
            return []
        return [f"the autopilot is not set up for external navigation: {'; '.join(wrong)} "
                f"(uavq preflight NAME --write-params sets them; then reboot the autopilot)"]

    def write_params(self) -> list[str]:
        """Set every external-navigation parameter that is not one of its working values to the
        recommended one, each read back; one line per parameter written."""
        said = []
        for name, (ok, want, why) in self.link.firmware.extnav_params.items():
            value = get_param(self.link, name)
            if value is None:
                raise BackendError(f"the autopilot does not report {name}: is this {self.link.firmware.name} "
                                   f"set up for external navigation at all?")
            if value in ok:
                continue
            set_param(self.link, name, want)
            self.params[name] = want
            said.append(f"{name}: {value:g} → {want:g} ({why})")
        return said

    def report(self):
        """For the preflight report: the mocap stream as the bridge sees it (a :class:`.safety.MocapReport`),
        None without one."""
        from .safety import MocapReport

        if self.bridge is None:
            return None
        st = self.bridge.stats()
        return MocapReport(source=self.bridge.source.describe, frame=self.bridge.source.frame, poses=st.poses,
                           sent=st.sent, rate_hz=None if st.rate_hz is None else round(st.rate_hz, 1),
                           age_s=None if st.age_s is None else round(st.age_s, 3),
                           jitter_ms=None if st.jitter_ms is None else round(st.jitter_ms, 2),
                           position_ned_m=None if st.last is None else [round(v, 3) for v in st.last.ned_m],
                           problem=self.bridge.problem)
