"""The PID position controller the paper flies every action with (Kp 0.8, Ki 0, Kd 0.9 by default).

It turns the position error to a target (metres, inertial/grid frame) into a velocity command (m/s, same
frame): ``u = Kp·e + Ki·∫e dt + Kd·de/dt`` per axis, the speed clamped to ``max_speed_mps``. One controller
for every room: the error has three axes (x, y and the altitude); in the paper's flat room the altitude's
error is always 0, so its command is 0 and x and y get exactly the floats of a 2-D controller (every term the
third axis adds is an exact ``+ 0.0``). Plain floats, no numpy: it runs once per control tick and must cost
a microsecond, not ten.
"""

from __future__ import annotations

import math


class PID:
    """A PID on a 3-D position error with an output speed clamp and integral anti-wind-up.

    Anti-wind-up is two guards: the integral's magnitude never exceeds ``integral_limit_m_s`` (m·s), and
    it does not grow while the output is saturated. The derivative starts at zero on the first tick after
    ``reset`` (no derivative kick when the target jumps to the next cell).
    """

    __slots__ = ("kp", "ki", "kd", "max_speed_mps", "integral_limit_m_s", "_ix", "_iy", "_iz", "_px", "_py",
                 "_pz", "_primed")

    def __init__(self, kp: float, ki: float, kd: float, max_speed_mps: float = 1.0,
                 integral_limit_m_s: float = 1.0):
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.max_speed_mps = float(max_speed_mps)
        self.integral_limit_m_s = float(integral_limit_m_s)
        self.reset()

    def reset(self) -> None:
        self._ix = self._iy = self._iz = 0.0
        self._px = self._py = self._pz = 0.0
        self._primed = False

    def update(self, ex_m: float, ey_m: float, ez_m: float, dt_s: float) -> tuple[float, float, float]:
        """One control tick: position error (target − position, m) → velocity command (m/s)."""
        if self._primed and dt_s > 0.0:
            dx = (ex_m - self._px) / dt_s
            dy = (ey_m - self._py) / dt_s
            dz = (ez_m - self._pz) / dt_s
        else:
            dx = dy = dz = 0.0
        self._px, self._py, self._pz, self._primed = ex_m, ey_m, ez_m, True
        ix, iy, iz = self._ix, self._iy, self._iz
        if self.ki != 0.0 and dt_s > 0.0:
            ix += ex_m * dt_s
            iy += ey_m * dt_s
            iz += ez_m * dt_s
            mag = math.hypot(ix, iy, iz)
            if mag > self.integral_limit_m_s:
                lim = self.integral_limit_m_s
                ix, iy, iz = ix * lim / mag, iy * lim / mag, iz * lim / mag
        ux = self.kp * ex_m + self.ki * ix + self.kd * dx
        uy = self.kp * ey_m + self.ki * iy + self.kd * dy
        uz = self.kp * ez_m + self.ki * iz + self.kd * dz
        sq = ux * ux + uy * uy + uz * uz
        if sq > self.max_speed_mps * self.max_speed_mps:
            scale = self.max_speed_mps / math.sqrt(sq)
            ux, uy, uz = ux * scale, uy * scale, uz * scale
        else:
            # only integrate while unsaturated: a saturated output must not wind the integral up
            self._ix, self._iy, self._iz = ix, iy, iz
        return ux, uy, uz


def inertial_to_body(ux: float, uy: float, yaw_rad: float) -> tuple[float, float]:
    """Rotate an inertial-frame velocity into the body frame of a vehicle with heading ``yaw_rad``.

    ``yaw_rad`` is the angle from the grid's x axis to the body's forward axis, counter-clockwise.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * ux + s * uy, -s * ux + c * uy


def body_to_inertial(bx: float, by: float, yaw_rad: float) -> tuple[float, float]:
    """Inverse of :func:`inertial_to_body`."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * bx - s * by, s * bx + c * by
