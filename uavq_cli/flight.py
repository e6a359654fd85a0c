"""One flown move: PID control to a target until inside the arrival radius for the dwell time.

Both backends drive the same :class:`MoveController`: the simulator from its own clock, the MAVLink
backend from each LOCAL_POSITION_NED message and the vehicle's ``time_boot_ms``. The controller never
sleeps or reads a clock; time is whatever the caller says it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .pid import PID


@dataclass
class Move:
    """The record of a completed move. Trajectory samples are ``(t_ms, x_mm, y_mm)`` in the grid frame (and
    ``z_mm``, the altitude, in a room with levels), t from the start of the move; positions and velocities
    have the room's number of axes."""

    target_m: tuple[float, ...]
    flight_time_s: float
    trajectory: list[tuple[int, ...]] = field(default_factory=list)
    end_pos_m: tuple[float, ...] = (0.0, 0.0)
    end_vel_mps: tuple[float, ...] = (0.0, 0.0)


class MoveController:
    """Feeds position samples to a PID; says when the vehicle has arrived or the move has timed out.

    ``target_m`` has the room's axes: ``(x, y)`` in the paper's flat room, ``(x, y, z)`` in a room with
    levels (arrival is then inside the sphere of ``radius_m``, the paper's sphere of radius d).
    ``tick(t_s, x_m, y_m, z_m)`` returns the inertial velocity command ``(vx, vy, vz)`` (m/s) to send, or None
    once the vehicle has stayed within ``radius_m`` of the target for ``dwell_s``; in a flat room ``z_m`` is
    left out and the command's vz is 0. It raises TimeoutError after ``timeout_s`` of move time without
    arriving. With ``max_gap_s``, the time between two ticks further apart than that is not move time: the
    loop was not supervising the move (a companion computer that stalled, a link that held its samples back
    and delivered them in one burst; at a SITL's 10x a 3 s stall is 30 s of the vehicle's clock), so it
    extends the timeout instead of ending a move the vehicle may well have flown meanwhile; by at most the
    timeout's own length in all, so that a link that keeps delivering its samples late still ends the move.
    ``supervised_dt_s`` is the last tick's interval when it was move time (0 after such a gap, and at the first
    tick), for a supervisor that counts supervised time by the same rule.

    A flat room is one level flown at a constant altitude: its third axis is 0 throughout, which adds exact
    zeros to every sum, so x and y carry the floats a 2-D controller computes.
    """

    __slots__ = ("pid", "tx", "ty", "tz", "flat", "r2", "dwell_s", "timeout_s", "t0", "inside_since", "trajectory",
                 "last_t", "record_every", "n", "max_gap_s", "gap_allowance_s", "supervised_dt_s")

    def __init__(self, pid: PID, target_m: tuple[float, ...], radius_m: float, dwell_s: float,
                 timeout_s: float, record_every: int = 1, max_gap_s: float | None = None):
        """``record_every``: keep every n-th position sample in the trajectory (and always the last);
        ``max_gap_s``: see the class docstring (None: every second between ticks is move time)."""
        self.pid = pid
        pid.reset()
        self.flat = len(target_m) == 2
        self.tx, self.ty, self.tz = (*target_m, 0.0) if self.flat else target_m
        self.r2 = radius_m * radius_m
        self.dwell_s = dwell_s
        self.timeout_s = timeout_s
        self.t0: float | None = None
        self.inside_since: float | None = None
        self.last_t: float | None = None
        self.trajectory: list[tuple[int, ...]] = []
        self.record_every = max(1, int(record_every))
        self.n = 0
        self.max_gap_s = max_gap_s
        self.gap_allowance_s = timeout_s  # (what is left of the extension the gaps may take)
        self.supervised_dt_s = 0.0

    def _sample(self, rel: float, x_m: float, y_m: float, z_m: float) -> tuple[int, ...]:
        if self.flat:
            return int(rel * 1000.0), round(x_m * 1000.0), round(y_m * 1000.0)
        return int(rel * 1000.0), round(x_m * 1000.0), round(y_m * 1000.0), round(z_m * 1000.0)

    def tick(self, t_s: float, x_m: float, y_m: float, z_m: float = 0.0) -> tuple[float, float, float] | None:
        if self.t0 is None:
            self.t0 = t_s
        rel = t_s - self.t0
        dt = 0.0 if self.last_t is None else t_s - self.last_t
        self.last_t = t_s
        if self.max_gap_s is not None and dt > self.max_gap_s:
            extra = min(dt, self.gap_allowance_s)
            self.gap_allowance_s -= extra
            self.timeout_s += extra
            self.supervised_dt_s = 0.0
        else:
            self.supervised_dt_s = dt
        recorded = self.n % self.record_every == 0
        self.n += 1
        if recorded:  # (written out, not a call: this runs on every other control tick)
            self.trajectory.append((int(rel * 1000.0), round(x_m * 1000.0), round(y_m * 1000.0)) if self.flat else
                                   (int(rel * 1000.0), round(x_m * 1000.0), round(y_m * 1000.0), round(z_m * 1000.0)))
        ex, ey, ez = self.tx - x_m, self.ty - y_m, self.tz - z_m
        d2 = ex * ex + ey * ey + ez * ez
        if d2 <= self.r2:
            if self.inside_since is None:
                self.inside_since = rel
            if rel - self.inside_since >= self.dwell_s:
                if not recorded:  # the arrival sample is always kept
                    self.trajectory.append(self._sample(rel, x_m, y_m, z_m))
                return None
        else:
            self.inside_since = None
        if rel > self.timeout_s:
            raise TimeoutError(f"did not arrive within {self.timeout_s:g} s (still {d2 ** 0.5:.2f} m from the target)")
        return self.pid.update(ex, ey, ez, dt)

    @property
    def elapsed_s(self) -> float:
        return 0.0 if self.t0 is None or self.last_t is None else self.last_t - self.t0
