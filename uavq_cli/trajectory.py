"""A move flown along a path inside the vehicle's limits (``--move trajectory``), beyond the paper.

The paper flies every action with its PD behind a speed clamp (:mod:`uavq_cli.pid`). Here each move is
instead a *profile*: a path in time from where the vehicle is (position and velocity) to the target cell's
centre, never faster than ``max_speed_mps`` nor harder than ``max_accel_mps2``. At any time ``t`` (s from the
start of the move) it gives the setpoint, position, velocity and acceleration, that an autopilot's own
position controller tracks (the drone side streams them as SET_POSITION_TARGET_LOCAL_NED; the simulator
models such a controller, :mod:`uavq_cli.sim`). uavq's loop only supervises.

One concept for every room: positions and velocities are vectors of the room's axes, 2 (x, y) or 3
(x, y, z), the same code for both. Two profiles, measured against each other in docs/moves.md:

- :class:`MinimumJerk`: a quintic per axis from the current position and velocity (and, if given,
  acceleration) to rest at the target, its duration the shortest one (to 1 %) whose speed and acceleration
  stay inside the limits. Smooth (no step in the acceleration an autopilot must follow) and it starts from
  the vehicle's whole velocity vector, whatever its direction. The default.
- :class:`Trapezoid`: time-optimal on the straight line (bang-coast-bang: full acceleration, cruise at the
  speed limit, full braking), starting from the velocity's component along the line; a velocity across the
  line is left for the autopilot to correct.

:class:`ProfileFollower` supervises one move: it reads the vehicle's position on every tick, and if the
vehicle falls behind the profile by more than a bound (a gust, a heavy frame) it holds the target instead
(setpoint: the target, at rest) for the rest of the move. Arrival and timeout stay the paper's rule, in
:class:`uavq_cli.flight.MoveController`. No MAVLink here, no clock and no printing; numpy only when a
profile is planned (once a move), plain floats on each control tick.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

PROFILES = ("minimum-jerk", "trapezoid")
DEFAULT_PROFILE = "minimum-jerk"
# the peak speed and acceleration of the rest-to-rest quintic over a distance D and a time T
_MJ_PEAK_SPEED = 1.875        # × D / T
_MJ_PEAK_ACCEL = 10.0 / math.sqrt(3.0)  # × D / T², 5.7735
_SAMPLES = 48                 # points a candidate quintic is checked at against the limits
# how far behind its profile a vehicle may fall before the move holds the target instead, m (the simulator's
# and a drone's moves alike)
FALL_BEHIND_M = 0.5

Setpoint = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]  # position, velocity, acceleration


class MinimumJerk:
    """A quintic per axis: at t=0 the vehicle's position, velocity and acceleration (``a0_mps2``, none if not
    given), at ``duration_s`` the target at rest; held at the target after. Axes: ``len(p0_m)`` (2 or 3).

    Every axis's quintic in τ = t/T is ``p0 + w·τ + q/2·τ² + c3·τ³ + c4·τ⁴ + c5·τ⁵`` with w = v0·T and
    q = a0·T²; each axis keeps that polynomial's coefficients in τ (and its derivatives', in t), so a control
    tick is three short Horner evaluations per axis (:func:`_evaluator`). A start acceleration makes the
    setpoint continue what the vehicle is doing (a vehicle still braking from its last move): an autopilot
    that shapes its own target with a jerk limit (ArduCopter's PSC_JERK_XY) otherwise spends the first part
    of the move undoing the step (docs/moves.md)."""

    __slots__ = ("duration_s", "target_m", "speed_limit_mps", "at", "_flat", "_inv_t", "_axes", "_rest")

    def __init__(self, p0_m: Sequence[float], v0_mps: Sequence[float], target_m: Sequence[float],
                 max_speed_mps: float, max_accel_mps2: float, a0_mps2: Sequence[float] | None = None):
        p0, v0, pf = (np.asarray(v, dtype=float) for v in (p0_m, v0_mps, target_m))
        a0 = np.zeros_like(p0) if a0_mps2 is None else np.asarray(a0_mps2, dtype=float)
        self.target_m = tuple(float(x) for x in pf)
        dist = float(np.linalg.norm(pf - p0))
        # a vehicle already moving faster (or accelerating harder) than the limits slows down inside the move:
        # never refuse it
        vmax = self.speed_limit_mps = max(max_speed_mps, float(np.linalg.norm(v0)))
        amax = max(max_accel_mps2, float(np.linalg.norm(a0)))
        lo = max(_MJ_PEAK_SPEED * dist / vmax, math.sqrt(_MJ_PEAK_ACCEL * dist / amax),
                 float(np.linalg.norm(v0)) / amax, 1e-3)
        duration = _shortest_within(p0, v0, a0, pf, lo, vmax, amax)
        if duration is None and a0.any():
            # a start acceleration the limits cannot absorb (a vehicle accelerating away from the target): a
            # longer quintic only carries it further (its term grows with T², seen on PX4 SITL as a 23 s profile
            # that ran 2.4 m the wrong way, to the grid's edge), so the move starts from the velocity alone
            a0 = np.zeros_like(p0)
            duration = _shortest_within(p0, v0, a0, pf, lo, vmax, amax)
        if duration is None:  # (not met: 1.01^256 ≈ 13 times the bound) the slowest candidate
            duration = lo * 1.01 ** 255
        self.duration_s = duration
        self._flat = len(p0) == 2
        it = self._inv_t = 1.0 / duration
        it2 = it * it
        axes = []
        for x0, w, q, d in zip(p0.tolist(), (v0 * duration).tolist(), (a0 * duration * duration).tolist(),
                               (pf - p0).tolist()):
            c1, c2 = w, 0.5 * q                                                 # in τ
            c3, c4, c5 = 10.0 * d - 6.0 * w - 1.5 * q, 8.0 * w - 15.0 * d + 1.5 * q, 6.0 * d - 3.0 * w - 0.5 * q
            axes.append((x0, c1, c2, c3, c4, c5,                                             # position
                         c1 * it, 2.0 * c2 * it, 3.0 * c3 * it, 4.0 * c4 * it, 5.0 * c5 * it,  # velocity, m/s
                         2.0 * c2 * it2, 6.0 * c3 * it2, 12.0 * c4 * it2, 20.0 * c5 * it2))    # acceleration
        if self._flat:
            axes.append((0.0,) * 15)
        self._axes = tuple(axes)
        z = (0.0,) * len(p0)
        self._rest = (self.target_m, z, z)
        #: ``at(t_s)``: the setpoint at ``t_s`` s (≥ 0) from the start of the move (the target at rest once it
        #: is over)
        self.at = _evaluator(self._axes, duration, it, self._rest, self._flat)


def _evaluator(axes: tuple, duration_s: float, inv_t: float, rest: Setpoint, flat: bool):
    """The setpoint function of one quintic, ``at(t_s)``: its coefficients bound in a closure (the fastest
    way CPython reads a number, once per control tick: no attribute or tuple unpacking), the same Horner
    evaluations for every axis; a flat room's third axis (all zeros) is not computed."""
    (x0, x1, x2, x3, x4, x5, xv0, xv1, xv2, xv3, xv4, xa0, xa1, xa2, xa3), \
        (y0, y1, y2, y3, y4, y5, yv0, yv1, yv2, yv3, yv4, ya0, ya1, ya2, ya3), \
        (z0, z1, z2, z3, z4, z5, zv0, zv1, zv2, zv3, zv4, za0, za1, za2, za3) = axes

    if flat:
        def at(t_s: float) -> Setpoint:
            if t_s >= duration_s:
                return rest
            u = t_s * inv_t
            return ((x0 + u * (x1 + u * (x2 + u * (x3 + u * (x4 + u * x5)))),
                     y0 + u * (y1 + u * (y2 + u * (y3 + u * (y4 + u * y5))))),
                    (xv0 + u * (xv1 + u * (xv2 + u * (xv3 + u * xv4))),
                     yv0 + u * (yv1 + u * (yv2 + u * (yv3 + u * yv4)))),
                    (xa0 + u * (xa1 + u * (xa2 + u * xa3)), ya0 + u * (ya1 + u * (ya2 + u * ya3))))
        return at

    def at(t_s: float) -> Setpoint:
        if t_s >= duration_s:
            return rest
        u = t_s * inv_t
        return ((x0 + u * (x1 + u * (x2 + u * (x3 + u * (x4 + u * x5)))),
                 y0 + u * (y1 + u * (y2 + u * (y3 + u * (y4 + u * y5)))),
                 z0 + u * (z1 + u * (z2 + u * (z3 + u * (z4 + u * z5))))),
                (xv0 + u * (xv1 + u * (xv2 + u * (xv3 + u * xv4))),
                 yv0 + u * (yv1 + u * (yv2 + u * (yv3 + u * yv4))),
                 zv0 + u * (zv1 + u * (zv2 + u * (zv3 + u * zv4)))),
                (xa0 + u * (xa1 + u * (xa2 + u * xa3)), ya0 + u * (ya1 + u * (ya2 + u * ya3)),
                 za0 + u * (za1 + u * (za2 + u * za3))))
    return at


def _shortest_within(p0, v0, a0, pf, lo: float, vmax: float, amax: float):
    """The first duration of lo·1.01^k (k < 256) whose quintic stays inside the limits (≈ the shortest: most
    moves meet it in the first few), or None."""
    for first, end in ((0, 8), (8, 64), (64, 256)):
        durations = lo * 1.01 ** np.arange(first, end)
        ok = np.flatnonzero(_within(_quintic(p0, v0, a0, pf, durations), durations, vmax, amax))
        if ok.size:
            return float(durations[ok[0]])
    return None


def _quintic(p0, v0, a0, pf, T: np.ndarray) -> np.ndarray:
    """Coefficients (candidates × 6 × axes) of the quintics from (p0, v0, a0) to (pf, 0, 0) in each of the
    durations ``T``."""
    T = T[:, None]
    d = pf - p0
    c3 = (20 * d - 12 * v0 * T - 3 * a0 * T * T) / (2 * T ** 3)
    c4 = (-30 * d + 16 * v0 * T + 3 * a0 * T * T) / (2 * T ** 4)
    c5 = (12 * d - 6 * v0 * T - a0 * T * T) / (2 * T ** 5)
    return np.stack([np.broadcast_to(p0, c3.shape), np.broadcast_to(v0, c3.shape),
                     np.broadcast_to(a0 / 2, c3.shape), c3, c4, c5], axis=1)


def _within(coef: np.ndarray, T: np.ndarray, vmax: float, amax: float) -> np.ndarray:
    """Per candidate, whether its speed and acceleration stay inside the limits at :data:`_SAMPLES` times."""
    t = (np.linspace(0.0, 1.0, _SAMPLES)[None, :] * T[:, None])[:, :, None]  # candidates × samples × 1
    c = coef[:, :, None, :]                                                  # candidates × 6 × 1 × axes
    v = c[:, 1] + t * (2 * c[:, 2] + t * (3 * c[:, 3] + t * (4 * c[:, 4] + t * 5 * c[:, 5])))
    a = 2 * c[:, 2] + t * (6 * c[:, 3] + t * (12 * c[:, 4] + t * 20 * c[:, 5]))
    return (((v * v).sum(axis=2).max(axis=1) <= vmax * vmax * 1.0001)
            & ((a * a).sum(axis=2).max(axis=1) <= amax * amax * 1.0001))


class Trapezoid:
    """Time-optimal on the straight line from ``p0_m`` to the target: accelerate at ``max_accel_mps2`` to at
    most ``max_speed_mps``, cruise, brake to rest exactly at the target; the initial speed is the velocity's
    component along the line (negative: away from the target, braked first)."""

    __slots__ = ("duration_s", "target_m", "speed_limit_mps", "_p0", "_u", "_s0", "_t1", "_t2", "_vc", "_a", "_len")

    def __init__(self, p0_m: Sequence[float], v0_mps: Sequence[float], target_m: Sequence[float],
                 max_speed_mps: float, max_accel_mps2: float):
        p0, v0, pf = (np.asarray(v, dtype=float) for v in (p0_m, v0_mps, target_m))
        self.target_m = tuple(float(x) for x in pf)
        self._p0 = tuple(float(x) for x in p0)
        length = float(np.linalg.norm(pf - p0))
        self._len = length
        self._u = tuple(float(x) for x in (pf - p0) / length) if length > 0 else (0.0,) * len(p0)
        s0 = float(np.dot(v0, self._u)) if length > 0 else 0.0
        a, vmax = max_accel_mps2, max(max_speed_mps, abs(s0))
        self._a, self._s0, self.speed_limit_mps = a, s0, vmax
        # peak speed vc reached at t1, braking from t2 to the end: the distance under the speed profile is the
        # length (with vc² = a·L + s0²/2 when the speed limit is not reached: a triangle)
        vc = min(vmax, math.sqrt(max(a * length + 0.5 * s0 * s0, 0.0)))
        if vc < s0:  # too fast to stop in time at full braking: brake all the way (ends past nothing: clamped)
            vc = s0
        t1 = (vc - s0) / a
        d_acc = (vc * vc - s0 * s0) / (2 * a)
        d_dec = vc * vc / (2 * a)
        cruise = max(length - d_acc - d_dec, 0.0)
        self._vc = vc
        self._t1 = t1
        self._t2 = t1 + (cruise / vc if vc > 0 else 0.0)
        self.duration_s = self._t2 + vc / a

    def _along(self, t: float) -> tuple[float, float, float]:
        """Distance along the line, speed and acceleration at ``t``."""
        a, s0, vc, t1, t2 = self._a, self._s0, self._vc, self._t1, self._t2
        if t <= t1:
            return s0 * t + 0.5 * a * t * t, s0 + a * t, a
        d1 = s0 * t1 + 0.5 * a * t1 * t1
        if t <= t2:
            return d1 + vc * (t - t1), vc, 0.0
        r = t - t2
        return min(d1 + vc * (t2 - t1) + vc * r - 0.5 * a * r * r, self._len), vc - a * r, -a

    def at(self, t_s: float) -> Setpoint:
        if t_s >= self.duration_s:
            z = (0.0,) * len(self.target_m)
            return self.target_m, z, z
        s, v, a = self._along(max(t_s, 0.0))
        u = self._u
        return (tuple(p + s * ui for p, ui in zip(self._p0, u)), tuple(v * ui for ui in u),
                tuple(a * ui for ui in u))


def plan_move(p0_m: Sequence[float], v0_mps: Sequence[float], target_m: Sequence[float], max_speed_mps: float,
              max_accel_mps2: float, profile: str = DEFAULT_PROFILE, a0_mps2: Sequence[float] | None = None):
    """The profile of one move (``profile``: one of :data:`PROFILES`) from the vehicle's position and velocity
    (and, for the minimum-jerk path, its acceleration ``a0_mps2``) to ``target_m``, all in the room's axes."""
    if profile == "minimum-jerk":
        return MinimumJerk(p0_m, v0_mps, target_m, max_speed_mps, max_accel_mps2, a0_mps2)
    if profile == "trapezoid":
        return Trapezoid(p0_m, v0_mps, target_m, max_speed_mps, max_accel_mps2)
    raise ValueError(f"no trajectory profile {profile!r}: choose {' or '.join(PROFILES)}")


class ProfileFollower:
    """The supervisor of one profiled move, in the place of the PID in :class:`uavq_cli.flight.MoveController`
    (the same ``reset`` and ``update(ex, ey, ez, dt)``, the error to the target in three axes): it keeps the
    move's time and returns the setpoint to send, ``(position, velocity, acceleration)`` in the room's axes.

    ``lead_s``: the setpoint streamed is the profile's at the move's time + ``lead_s``, for an autopilot that
    tracks its setpoint that much late (:data:`uavq_cli.drone.moves.SETPOINT_LEAD_S`, measured).

    If the vehicle is ever more than ``behind_m`` from the profile's position (plus, with a lead, the distance
    the profile can run in the lead at its speed limit), it can no longer keep up: the setpoint becomes the
    target at rest for the rest of the move (``fell_back`` says so), which the autopilot's position controller
    holds; the arrival rule and the move's timeout are MoveController's."""

    __slots__ = ("profile", "behind_m", "lead_s", "t_s", "fell_back", "_b2", "_flat", "_t3", "_hold", "_at")

    def __init__(self, profile, behind_m: float, lead_s: float = 0.0):
        self.profile = profile
        self._at = profile.at
        self.behind_m = float(behind_m)
        self.lead_s = float(lead_s)
        # streamed ahead, the setpoint is up to lead × the profile's speed limit ahead of a vehicle exactly on the
        # profile: that much more is allowed, so falling behind is still judged against where the profile is now
        # (no second evaluation on every tick)
        bound = self.behind_m + self.lead_s * profile.speed_limit_mps
        self._b2 = bound * bound
        self._flat = len(profile.target_m) == 2
        self._t3 = (*profile.target_m, 0.0) if self._flat else profile.target_m
        z = (0.0,) * len(profile.target_m)
        self._hold = (profile.target_m, z, z)
        self.reset()

    def reset(self) -> None:
        self.t_s = self.lead_s  # the profile's time of the setpoint streamed: the move's time + the lead
        self.fell_back = False

    def update(self, ex_m: float, ey_m: float, ez_m: float, dt_s: float) -> Setpoint:
        t = self.t_s = self.t_s + dt_s
        if self.fell_back:
            return self._hold
        sp = self._at(t)
        # the vehicle is at target − error: its distance to the setpoint's position
        tx, ty, tz = self._t3
        p = sp[0]
        dx, dy = p[0] - tx + ex_m, p[1] - ty + ey_m
        lag2 = dx * dx + dy * dy
        if not self._flat:
            dz = p[2] - tz + ez_m
            lag2 += dz * dz
        if lag2 > self._b2:
            self.fell_back = True
            return self._hold
        return sp
