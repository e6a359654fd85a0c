"""mavsim's GPS, EKF origin and home, and the parameters that configure them. No I/O.

As ArduPilot does (docs/indoors.md, /work/shared/MAVLINK.md): a vehicle configured with a GPS (ArduPilot
GPS1_TYPE, PX4 EKF2_GPS_CTRL not 0) reports "no GPS" (GPS_RAW_INT fix_type 0) while its driver probes after
boot (``--gps-probe-s``), then a 3D fix at ``--home``; the EKF keeps the **first** origin it gets — from
SET_GPS_GLOBAL_ORIGIN or from that first fix — until a reboot, so an origin given during the probe puts
every later LOCAL_POSITION_NED as far off as ``--home`` is from it. Configured without GPS, it has no
origin or home until it is given them (SET_GPS_GLOBAL_ORIGIN, MAV_CMD_DO_SET_HOME), and ArduPilot gives no
position estimate and refuses to arm until then ("PreArm: AHRS: waiting for home").
"""

from __future__ import annotations

from typing import Optional

from ..frames import geodetic_to_ned
from ..protocol import mav

# name → (boot value, MAV_PARAM_TYPE) of each firmware's parameters mavsim knows
DEFAULT_PARAMS = {
    "ardupilot": {"GPS1_TYPE": (1.0, mav.MAV_PARAM_TYPE_INT8)},        # 1: AUTO
    "px4": {"EKF2_GPS_CTRL": (7.0, mav.MAV_PARAM_TYPE_INT32)},         # lon/lat, altitude, 3D velocity
}
# the parameter saying whether there is a GPS (0: none), newest name first (ArduPilot before GPS1_TYPE: GPS_TYPE)
GPS_PARAMS = {"ardupilot": ("GPS1_TYPE", "GPS_TYPE"), "px4": ("EKF2_GPS_CTRL",)}
SATELLITES = 10


def parse_param(text: str) -> tuple[str, Optional[float]]:
    """``NAME=VALUE`` → (NAME, VALUE); ``NAME=`` → (NAME, None): the firmware has no such parameter (an older
    one). ValueError saying why otherwise."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"expected NAME=VALUE, got {text!r}")
    return name.strip().upper(), (float(value) if value.strip() else None)


class Gps:
    """One vehicle's GPS, origin, home and parameters (reset by a reboot: a new one)."""

    def __init__(self, firmware: str, home: tuple[float, float, float], probe_s: float,
                 params: tuple[str, ...] = ()):
        self.firmware = firmware
        self.params: dict[str, tuple[float, int]] = dict(DEFAULT_PARAMS[firmware])
        for text in params:
            name, value = parse_param(text)
            if value is None:
                self.params.pop(name, None)
                continue
            kind = self.params.get(name, (0.0, mav.MAV_PARAM_TYPE_INT8 if name.endswith("_TYPE")
                                          else mav.MAV_PARAM_TYPE_REAL32))[1]
            self.params[name] = (value, kind)
        self.true_home = home       # where the vehicle stands: what its GPS fixes
        self.probe_s = probe_s
        self.origin: Optional[tuple[float, float, float]] = None
        self.home: Optional[tuple[float, float, float]] = None
        self.origin_from: Optional[str] = None  # "gps" | "gcs"
        self.changed: list[str] = []            # "origin" / "home" since the server last sent them

    @property
    def configured(self) -> bool:
        for name in GPS_PARAMS[self.firmware]:
            if name in self.params:
                return self.params[name][0] != 0
        return True  # none of them: a GPS as the firmware's default

    def fixed(self, t_s: float) -> bool:
        return self.configured and t_s >= self.probe_s

    def fix_type(self, t_s: float) -> int:
        return mav.GPS_FIX_TYPE_3D_FIX if self.fixed(t_s) else mav.GPS_FIX_TYPE_NO_GPS

    def step(self, t_s: float) -> None:
        """The first fix gives the EKF its origin, unless it has one already, and the home."""
        if self.fixed(t_s):
            if self.origin is None:
                self.origin, self.origin_from = self.true_home, "gps"
                self.changed.append("origin")
            if self.home is None:
                self.home = self.true_home
                self.changed.append("home")

    def set_origin(self, lat: float, lon: float, alt: float) -> bool:
        """SET_GPS_GLOBAL_ORIGIN: taken only when there is none yet (True then)."""
        if self.origin is not None:
            return False
        self.origin, self.origin_from = (lat, lon, alt), "gcs"
        self.changed.append("origin")
        return True

    def set_home(self, lat: float, lon: float, alt: float) -> None:
        self.home = (lat, lon, alt)
        self.changed.append("home")

    def offset_ned(self, t_s: float) -> tuple[float, float, float]:
        """Where the GPS puts the vehicle's start in the EKF's local frame: 0 with the GPS's own origin,
        as far off as the true home is from an origin given before the fix; 0 without a GPS fix."""
        if self.origin is None or not self.fixed(t_s):
            return 0.0, 0.0, 0.0
        return geodetic_to_ned(*self.true_home, self.origin)

    def has_position(self) -> bool:
        """ArduPilot's EKF gives LOCAL_POSITION_NED only once it has an origin; PX4's without one."""
        return self.firmware != "ardupilot" or self.origin is not None
