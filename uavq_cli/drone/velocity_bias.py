"""How far an autopilot's velocity estimate is from the motion of its own position estimate.

A MAVLink autopilot flies a velocity setpoint by holding its *estimated* velocity at the setpoint. When
that estimate is off, the vehicle flies off by the same amount while the position estimate (fused from
GPS or motion capture) shows it: on PX4 SITL (SIH, simulated GPS with 0.4 m/s speed accuracy) the
velocity in LOCAL_POSITION_NED differs from the rate of change of the position in the same message by
0.2-0.5 m/s for seconds at a time. Commanded zero, the vehicle drifts a metre during a takeoff; a PD
move without an integral term settles ``bias / Kp`` off its target (0.375 m for 0.3 m/s and the paper's
Kp 0.8: outside d = 0.3 m, so moves wander for 20 s and leave their track).

:class:`VelocityBias` low-passes ``v_reported − Δposition/Δt`` per axis; adding it to every velocity
setpoint makes the vehicle move at the commanded rate over the ground. On an autopilot whose estimates
agree (ArduCopter's EKF3) it stays near zero and changes nothing. Pure arithmetic, no I/O.
"""

from __future__ import annotations

import math
from typing import Optional

Vec3 = tuple[float, float, float]


class VelocityBias:
    """A first-order low-pass (time constant ``tau_s``, vehicle time) of the velocity estimate's offset
    from the position estimate's rate of change, per NED axis, clamped to ``limit_mps``.

    Samples more than ``max_gap_s`` apart (a stream that paused, a reboot) restart the difference
    without updating the bias."""

    __slots__ = ("tau_s", "limit_mps", "max_gap_s", "bias_ned_mps", "_prev")

    def __init__(self, tau_s: float = 1.0, limit_mps: float = 0.5, max_gap_s: float = 0.5):
        self.tau_s, self.limit_mps, self.max_gap_s = float(tau_s), float(limit_mps), float(max_gap_s)
        self.reset()

    def reset(self) -> None:
        self.bias_ned_mps: Vec3 = (0.0, 0.0, 0.0)
        self._prev: Optional[tuple[float, Vec3, Vec3]] = None

    def update(self, t_s: float, pos_ned_m: Vec3, vel_ned_mps: Vec3) -> Vec3:
        """One LOCAL_POSITION_NED sample (vehicle time s, position m, velocity m/s) → the bias, m/s."""
        prev, self._prev = self._prev, (t_s, pos_ned_m, vel_ned_mps)
        if prev is None:
            return self.bias_ned_mps
        dt = t_s - prev[0]
        if not 0.0 < dt <= self.max_gap_s:
            return self.bias_ned_mps
        k = min(1.0, dt / self.tau_s)
        lim = self.limit_mps
        out = []
        for b, p, p0, v, v0 in zip(self.bias_ned_mps, pos_ned_m, prev[1], vel_ned_mps, prev[2]):
            # the mean reported velocity over the interval against the distance actually covered
            offset = 0.5 * (v + v0) - (p - p0) / dt
            b += k * (offset - b)
            out.append(max(-lim, min(lim, b)))
        self.bias_ned_mps = (out[0], out[1], out[2])
        return self.bias_ned_mps


class SetpointTrim:
    """What the bias correction leaves: a position trim for a profiled move's setpoints (``--move trajectory``).

    An autopilot whose position controller flies ``MPC_XY_P × (setpoint − position) + velocity feed-forward``
    against a velocity estimate that is ``b`` off the position's motion stands ``b / MPC_XY_P`` off its setpoint
    (PX4 1.16 SIH: an offset of up to 0.6 m/s, changing within seconds, that :class:`VelocityBias` follows about a
    second late). The trim is the integral of ``gain_per_s`` × (the setpoint's position − the vehicle's), per axis
    of the room, at most ``bound_m`` in size; added to the setpoint's position it aims the controller that much
    further, so the vehicle's *position* follows the profile whatever its velocity estimate says. One move's:
    :meth:`reset` at each move's start; it goes on while the move holds its target (a vehicle that fell behind
    an offset still has to be brought onto it; the bound keeps a gust from winding it up further), and is kept,
    not integrated, over a gap in the samples longer than ``max_gap_s``. Pure arithmetic, no I/O."""

    __slots__ = ("gain_per_s", "bound_m", "max_gap_s", "trim_m", "_t_s")

    def __init__(self, gain_per_s: float, bound_m: float, max_gap_s: float = 0.5):
        self.gain_per_s, self.bound_m, self.max_gap_s = float(gain_per_s), float(bound_m), float(max_gap_s)
        self.reset()

    def reset(self) -> None:
        self.trim_m: Optional[list[float]] = None
        self._t_s: Optional[float] = None

    def update(self, t_s: float, setpoint_m: tuple[float, ...], position_m: tuple[float, ...]) -> tuple[float, ...]:
        """One control tick (vehicle time s, the setpoint's position and the vehicle's, m, the same axes) → the
        setpoint's position shifted by the trim."""
        trim, last, self._t_s = self.trim_m, self._t_s, t_s
        if trim is None or len(trim) != len(setpoint_m):
            trim = self.trim_m = [0.0] * len(setpoint_m)
        elif last is not None and 0.0 < t_s - last <= self.max_gap_s:
            k = self.gain_per_s * (t_s - last)
            size2 = 0.0
            for i, (sp, p) in enumerate(zip(setpoint_m, position_m)):
                trim[i] += k * (sp - p)
                size2 += trim[i] * trim[i]
            if size2 > self.bound_m * self.bound_m:
                scale = self.bound_m / math.sqrt(size2)
                for i in range(len(trim)):
                    trim[i] *= scale
        return tuple(sp + s for sp, s in zip(setpoint_m, trim))
