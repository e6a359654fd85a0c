"""mavsim's command line: the options it runs with, one typed field each, and the parser that says what each
means."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields
from typing import Optional

from ..firmware import FIRMWARE_KEYS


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
    die_after_s: Optional[float]
    drift_after_s: Optional[float]
    drift_mps: float
    snag_after_s: Optional[float]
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
    position_max_hz: Optional[float]
    gcs_timeout_s: float
    events: Optional[str]
    home: tuple[float, float, float]
    gps_probe_s: float
    param: Optional[list[str]]
    sysid: int

    @classmethod
    def parse(cls, argv: list[str] | None = None) -> "Options":
        ns = build_parser().parse_args(argv)
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls)})


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers N,E, got {text!r}") from None
    return a, b


def _home(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    return lat, lon, alt


def _system_id(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 1 to 255, got {text!r}")
    return int(text)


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
    p.add_argument("--die-after-s", type=float, default=None,
                   help="the process SIGKILLs itself this long after arming, s (a vehicle that dies mid-move: no "
                        "goodbye on the link)")
    p.add_argument("--drift-after-s", type=float, default=None,
                   help="a wind starts pushing the vehicle east this long after arming, s")
    p.add_argument("--drift-mps", type=float, default=3.0, help="the drift wind, m/s [3]")
    p.add_argument("--snag-after-s", type=float, default=None,
                   help="the vehicle stops moving over the ground this long after arming (caught on something, or "
                        "standing on a floor its height estimate says is a metre below), still reported in the "
                        "air, s")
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
    p.add_argument("--position-max-hz", type=float, default=None,
                   help="LOCAL_POSITION_NED no faster than this (vehicle time) whatever is asked, as on a link "
                        "whose byte budget (PX4's MAV_X_RATE) or baud rate cannot carry more, Hz [no limit]")
    p.add_argument("--gcs-timeout-s", type=float, default=5.0,
                   help="GCS failsafe: land when armed and no GCS heartbeat for this long, s [5]")
    p.add_argument("--events", default=None, metavar="FILE", help="append one JSON line per event to FILE")
    p.add_argument("--home", type=_home, default=(-35.363261, 149.165230, 584.0), metavar="LAT,LON,ALT",
                   help="where the vehicle stands, as its GPS fixes it [ArduPilot's test field, -35.363261,149.16523,584]")
    p.add_argument("--gps-probe-s", type=float, default=0.0,
                   help='GPS_RAW_INT says "no GPS" this long after boot while the driver probes, then a 3D fix; '
                        "the EKF keeps the first origin it gets, from SET_GPS_GLOBAL_ORIGIN or that fix, s [0]")
    p.add_argument("--param", action="append", default=None, metavar="NAME=VALUE",
                   help="a boot parameter (PARAM_REQUEST_READ / PARAM_SET answer it): GPS1_TYPE=0 (ArduPilot) or "
                        "EKF2_GPS_CTRL=0 (PX4) is a vehicle without GPS; NAME= removes one (GPS1_TYPE= GPS_TYPE=0: an "
                        "older ArduPilot) [GPS1_TYPE 1, EKF2_GPS_CTRL 7]")
    p.add_argument("--sysid", type=_system_id, default=1, metavar="N",
                   help="the vehicle's MAVLink system id, 1 to 255: it sends as N and, as ArduPilot and PX4 do, "
                        "ignores a message addressed to another system (several vehicles behind one router) [1]")
    return p
