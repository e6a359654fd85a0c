"""Everything before the first move of a flight: the readiness report, the waits (position estimate, EKF,
battery, the mocap stream and EKF origin, the pre-arm checks), arming and the takeoff.

:class:`Preflight` works on the :class:`~.link.Link` and the :class:`~.extnav.ExternalNav` the backend owns;
:class:`~.backend.MavlinkBackend` runs its steps in order (``_preflight_and_takeoff``) and owns what comes
after (moves, landing, making safe). Every wait answers position samples with the backend's hover (the
link's hold) and tends the preflight (:meth:`Preflight.tend`); a refusal is a one-line BackendError.
"""

from __future__ import annotations

import dataclasses
import re
import time
from typing import Callable, Optional

from ..backend import Progress
from ..config import MavlinkConfig
from ..errors import BackendError
from . import safety
from .extnav import ExternalNav
from .link import PROGRESS_EVERY_S, Link
from .protocol import CommandRefused, mav
from .room import Room
from .safety import ON_GROUND_M

PREARM_POKE_EVERY_S = 5.0   # preflight asks ArduPilot to run its pre-arm checks (and say why) this often
EKF_REPORT_WAIT_S = 2.0     # wall seconds to wait for a first estimator report before going without it


class Preflight:
    """The preflight and takeoff steps over one link (see the module docstring)."""

    def __init__(self, link: Link, extnav: ExternalNav, mavlink_cfg: MavlinkConfig, url: str):
        self.link, self.extnav, self.cfg, self.url = link, extnav, mavlink_cfg, url
        self._prearm_poked = 0.0

    @property
    def tel(self):
        return self.link.tel

    def info(self, text: str) -> None:
        self.link.on_info(text)

    # ------------------------------------------------------------------ the report
    def report(self, room: Room, wait_s: float, until_ready: bool) -> safety.Readiness:
        """Link, firmware, mode, armed state, position estimate, EKF and battery, without flying (the link
        open). Waits up to ``wait_s`` (wall) for the telemetry; with ``until_ready``, until nothing stands in
        the way of a flight (then ``wait_s`` is the deadline), saying what is pending whenever that changes
        and every few seconds."""
        link, ext = self.link, self.extnav
        ext.start()  # GPS_RAW_INT too: what the GPS is doing, and whether there is one
        if self.cfg.mocap:
            ext.read_params()
        if until_ready:
            said = {"text": None, "at": 0.0}

            def pending() -> bool:
                problems = self.readiness(room).problems
                if not problems and not ext.have_first_poses():
                    problems = ["measuring the mocap stream"]  # a report on a rate window, not on 3 poses
                text = "; ".join(problems)
                shape = re.sub(r"\d+(\.\d+)?", "#", text)  # a counter in it ("no pose … in 3.4 s") is no change
                now = time.monotonic()
                if problems and (shape != said["text"] or now - said["at"] >= PROGRESS_EVERY_S):
                    said.update(text=shape, at=now)
                    extra = f" (GPS: {self.tel.gps})" if self.tel.gps else ""
                    self.info(Progress(f"waiting: {text}{extra}"))
                return not problems

            link.wait(pending, "the vehicle to be ready", wall_s=wait_s, fail=False, check=self.tend)
        else:
            # the telemetry, and with mocap the first poses and the vehicle's clock rate: one deadline for all
            have_all = lambda: (self.tel.ned_m is not None and self.tel.ekf_flags is not None  # noqa: E731
                                and self.tel.has_battery_report and ext.have_first_poses())
            link.wait(have_all, "telemetry", wall_s=wait_s, fail=False, check=self.tend)
            # a last word from the autopilot on arming (ArduPilot says its PreArm reasons when asked)
            link.wait(lambda: False, "the pre-arm checks", wall_s=0.5, fail=False, check=self.tend)
        return self.readiness(room)

    def readiness(self, room: Room) -> safety.Readiness:
        ext, tel = self.extnav, self.tel
        report = safety.readiness(tel, self.link.firmware, room, self.cfg).with_link(self.url, self.link.system_id)
        mocap = ext.flight_problem() or ext.agreement_problem()
        extra = ext.origin_problems() + ([mocap] if mocap else []) + ext.param_problems()
        return report.with_extnav(self.cfg.gps_origin, None if tel.origin is None else list(tel.origin),
                                  None if tel.home is None else list(tel.home), ext.report(), ext.params, extra,
                                  origin_case=ext.origin_case())

    def tend(self) -> None:
        """Every wait before a flight: the classic streams if needed, the origin and home, and (ArduPilot,
        disarmed) its pre-arm checks run now and then so their reasons come as STATUSTEXT."""
        self.link.streams.legacy()
        self.extnav.tend()
        now = time.monotonic()
        if self.link.firmware.runs_prearm_checks and not self.tel.armed and now - self._prearm_poked >= PREARM_POKE_EVERY_S:
            self._prearm_poked = now
            self.link.command_nowait(mav.MAV_CMD_RUN_PREARM_CHECKS)

    # ------------------------------------------------------------------ the waits
    def wait_position(self) -> None:
        """A local position estimate; a reboot of the autopilot meanwhile (a parameter change, a USB replug) is
        waited out, its streams asked for again."""
        self.link.expect_reboot = True
        try:
            self.link.wait(lambda: self.tel.ned_m is not None, "a local position estimate (LOCAL_POSITION_NED)",
                           wall_s=self.cfg.position_timeout_s, check=self.tend,
                           progress=lambda: "; ".join(self.extnav.arming_problems())
                           or "the EKF needs its origin / external navigation")
        finally:
            self.link.expect_reboot = False

    def _ekf_problem(self) -> Optional[str]:
        return safety.ekf_takeoff_problem(self.tel, self.link.firmware)

    def wait_ekf(self) -> None:
        """A healthy estimator before flying: wait for its first report (an autopilot that sends none is
        flown on LOCAL_POSITION_NED alone, and said so), then for its position flags and variances."""
        if not self.link.wait(lambda: self.tel.ekf_flags is not None, "an estimator status report",
                              wall_s=EKF_REPORT_WAIT_S, fail=False):
            self.info("no EKF status report from the autopilot: relying on LOCAL_POSITION_NED alone")
            return
        if self.tel.ekf_variance is not None and self.tel.ekf_variance > safety.EKF_VARIANCE_MAX:
            self.info(f"waiting for the EKF's variance ({self.tel.ekf_variance:.2f}) to come below "
                      f"{safety.EKF_VARIANCE_MAX:g}")
        if not self.link.wait(lambda: self._ekf_problem() is None, "a healthy EKF",
                              wall_s=self.cfg.position_timeout_s, fail=False, check=self.tend,
                              progress=lambda: self._ekf_problem() or ""):
            raise BackendError(f"preflight: {self._ekf_problem()}; check the mocap feed / external navigation")

    def wait_battery_report(self) -> None:
        self.link.wait(lambda: self.tel.has_battery_report, "a battery report (SYS_STATUS)",
                       wall_s=self.cfg.command_timeout_s, fail=False)

    def floor_here(self, room: Room) -> Room:
        """The room with its floor where the vehicle stands now (disarmed, on the ground): a barometric
        altitude drifts, so the local origin's level is not the floor (PX4 SITL sits 0.5 m off it)."""
        down = self.tel.ned_m[2]
        room = dataclasses.replace(room, floor_down_m=down)
        if abs(down) > ON_GROUND_M:
            self.info(f"the floor is where the vehicle stands: {-down:.2f} m above the local origin's level; "
                      f"flying at {room.altitude_m:g} m above it (down {room.down_m:.2f} m)")
        return room

    def check_inside_fence(self, room: Room) -> None:
        """On the ground: refuse a vehicle standing outside the grid's box + the fence margin."""
        x, y = safety.grid_position_m(self.tel, room)
        margin = self.cfg.fence_margin_m
        if not room.inside(x, y, margin):
            raise BackendError(f"preflight: the vehicle stands at grid ({x:.2f}, {y:.2f}) m, outside the grid's box "
                               f"+ {margin:g} m: check origin_n_m/origin_e_m/heading_deg")

    def wait_extnav(self) -> None:
        """No GPS: the origin and home confirmed, and the mocap stream healthy, before arming."""
        ext = self.extnav
        if not ext.responsible and ext.bridge is None:
            return
        ok = self.link.wait(lambda: not ext.arming_problems(), "the EKF origin, home and mocap stream",
                            wall_s=self.cfg.prearm_timeout_s, fail=False, check=self.tend,
                            progress=lambda: "; ".join(ext.arming_problems()))
        if not ok:
            raise BackendError(f"preflight: {'; '.join(ext.arming_problems())}")

    def wait_prearm(self) -> None:
        if not self.tel.sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK:
            return  # PX4 does not report it: its arming answer will explain a failure
        ok = self.link.wait(lambda: not safety.prearm_failing(self.tel), "the pre-arm checks",
                            wall_s=self.cfg.prearm_timeout_s, fail=False, check=self.tend,
                            progress=lambda: self.tel.texts[-1] if self.tel.texts else "no STATUSTEXT yet")
        if not ok:
            self.info("pre-arm checks still failing; trying to arm anyway")

    # ------------------------------------------------------------------ arming and the takeoff
    def arm(self) -> None:
        try:
            self.link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, "arming", 1.0, done=lambda: self.tel.armed)
        except CommandRefused as exc:  # quote the autopilot's reasons: ArduPilot's PreArm line, PX4's checks
            self.link.wait(lambda: False, "the autopilot's reasons", wall_s=0.5, fail=False)  # PX4's come after
            why = self.tel.prearm_text
            if why and why not in str(exc):
                raise CommandRefused(f"{exc} — the autopilot's checks: {why}", exc.result) from None
            raise
        self.link.wait(lambda: self.tel.armed, "the armed flag in HEARTBEAT", wall_s=self.cfg.command_timeout_s)
        self.info(f"armed ({self.link.firmware.name})")

    def take_off(self, room: Room, check: Callable[[], None]) -> None:
        """The firmware's takeoff, then a wait until the flight altitude is reached and the climb has
        stopped (a setpoint during ArduPilot's takeoff would abort it); ``check`` runs on every sample of
        the climb (it raises to abort). From then on uavq streams."""
        target = room.altitude_m
        try:
            self.link.firmware.take_off(self.link, target)
        except BackendError:
            if self.tel.armed:
                raise
            # disarmed meanwhile: ArduCopter disarms a vehicle armed and not taken off after DISARM_DELAY (10 s;
            # 1 s of wall time under SITL's 10x), and on a lossy link the takeoff's sends can all be lost until
            # then (seen at 30 % loss). Once more from the arm: the vehicle is on the ground, disarmed
            self.info("the vehicle disarmed itself before the takeoff got through; arming again")
            self.arm()
            self.link.firmware.take_off(self.link, target)
        self.info(f"taking off to {target:g} m")
        tolerance = self.cfg.altitude_tolerance_m
        height = lambda: safety.height_m(self.tel, room)  # noqa: E731
        reached = lambda: height() >= target - tolerance and abs(self.tel.vel_ned_mps[2]) < 0.1  # noqa: E731
        self.link.wait(reached, f"the takeoff to {target:g} m", vehicle_s=self.cfg.takeoff_timeout_s,
                       check=check, progress=lambda: f"{height():.2f} m")
        self.link.streaming = True
