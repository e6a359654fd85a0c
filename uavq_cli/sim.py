"""The built-in kinematic simulator: a quadrotor-like response to velocity commands.

The body's velocity follows the commanded velocity with a first-order lag of time constant ``tau_s``
(the attitude loop of a real quadrotor makes its speed lag the command), plus steady wind and seeded
gusts; the position the controller sees carries seeded noise. The PID's command is computed in the
grid (inertial) frame and rotated into the body frame by the yaw, as the paper does for the AR.Drone;
the simulator rotates it back. With the default lag, P-only control overshoots the cell and the
paper's PD gains settle inside the arrival radius.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .backend import Owned
from .config import ControllerConfig, FlightConfig, SimConfig
from .errors import BackendError, MoveFailed
from .flight import Move, MoveController
from .grid import Cell, Grid, format_cell, room_center_m
from .pid import PID, body_to_inertial, inertial_to_body
from .records import StopReason, VehicleState
from .trajectory import DEFAULT_PROFILE, FALL_BEHIND_M, ProfileFollower, plan_move


TRAJECTORY_RATE_HZ = 10.0


def record_every(rate_hz: float) -> int:
    """Control ticks per kept trajectory sample: moves are stored at about 10 Hz (plus their arrival
    sample), enough to draw a 3 s move and half the cost of encoding every 20 Hz tick."""
    return max(1, int(round(rate_hz / TRAJECTORY_RATE_HZ)))


class KinematicSim:
    """Point-mass state in the grid frame: position (m) and velocity (m/s) on x, y and z (the altitude).

    ``pos_m`` has the room's axes: ``(x, y)`` for the paper's flat room, flown at a constant altitude (z stays
    0: its command, velocity and gusts are 0, so every z term is an exact 0 and x, y carry the floats a 2-D
    model computes), or ``(x, y, z)`` in a room with levels. The same first-order lag on every axis; the
    steady wind is horizontal.
    """

    __slots__ = ("x", "y", "z", "vx", "vy", "vz", "tau_s", "wind_x", "wind_y", "flat", "_lag")

    def __init__(self, tau_s: float, pos_m: tuple[float, ...] = (0.0, 0.0), vel_mps: tuple[float, ...] | None = None,
                 wind_mps: tuple[float, float] = (0.0, 0.0)):
        self.tau_s = tau_s
        self.flat = len(pos_m) == 2
        self.x, self.y, self.z = (*pos_m, 0.0) if self.flat else pos_m
        vel = vel_mps or (0.0,) * len(pos_m)
        self.vx, self.vy, self.vz = (*vel, 0.0) if self.flat else vel
        self.wind_x, self.wind_y = wind_mps
        self._lag = (None, None, 0.0, 0.0)  # (dt_s, tau_s, k, frac) of the last step: the tick is constant

    @property
    def pos_m(self) -> tuple[float, ...]:
        return (self.x, self.y) if self.flat else (self.x, self.y, self.z)

    @property
    def vel_mps(self) -> tuple[float, ...]:
        return (self.vx, self.vy) if self.flat else (self.vx, self.vy, self.vz)

    def step(self, cmd_vx_mps: float, cmd_vy_mps: float, cmd_vz_mps: float, dt_s: float,
             gust=(0.0, 0.0, 0.0)) -> None:
        """Advance ``dt_s`` under a constant inertial velocity command (exact for the lag)."""
        lag_dt, lag_tau, k, frac = self._lag
        if dt_s != lag_dt or self.tau_s != lag_tau:
            k = 1.0 - math.exp(-dt_s / self.tau_s)
            # the exact position integral of the exponential approach over the tick
            frac = 1.0 - self.tau_s * k / dt_s
            self._lag = (dt_s, self.tau_s, k, frac)
        vx0, vy0 = self.vx, self.vy
        self.vx = vx0 + (cmd_vx_mps - vx0) * k
        self.vy = vy0 + (cmd_vy_mps - vy0) * k
        self.x += (vx0 + (cmd_vx_mps - vx0) * frac + self.wind_x + gust[0]) * dt_s
        self.y += (vy0 + (cmd_vy_mps - vy0) * frac + self.wind_y + gust[1]) * dt_s
        if not self.flat:  # (a flat room's z terms are all exact zeros: skipped, not computed)
            vz0 = self.vz
            self.vz = vz0 + (cmd_vz_mps - vz0) * k
            self.z += (vz0 + (cmd_vz_mps - vz0) * frac + gust[2]) * dt_s


# the model of an autopilot's horizontal position gain, (m/s)/m: about the autopilots' own defaults (PX4's
# MPC_XY_P 0.95, ArduCopter's position P 1)
AUTOPILOT_POS_P = 1.0


class PositionTracker:
    """A model of an autopilot's own position controller tracking ``(position, velocity, acceleration)``
    setpoints (``--move trajectory``) through the body's velocity lag ``tau_s``: the velocity it commands is
    ``v_sp + tau·a_sp + Kp·(p_sp − p) + Kv·(v_sp − v)``. The ``tau·a_sp`` term is the acceleration
    feed-forward (a body that lags its command by tau then accelerates exactly as the setpoint does), and Kv
    makes the tracking error critically damped (``1 + Kv = 2·√(Kp·tau)``), so a vehicle on the profile stays
    on it and one pushed off it returns without ringing."""

    __slots__ = ("tau_s", "kp", "kv")

    def __init__(self, tau_s: float, pos_p: float = AUTOPILOT_POS_P):
        self.tau_s, self.kp = tau_s, pos_p
        self.kv = max(0.0, 2.0 * math.sqrt(pos_p * tau_s) - 1.0)

    def command(self, setpoint, pos_m, vel_mps) -> tuple[float, float, float]:
        """The inertial velocity command (three axes, vz 0 in a flat room) for one tick."""
        tau, kp, kv = self.tau_s, self.kp, self.kv
        u = [v + tau * a + kp * (p - x) + kv * (v - w)
             for p, v, a, x, w in zip(*setpoint, pos_m, vel_mps)]
        return (u[0], u[1], u[2] if len(u) == 3 else 0.0)




def fly_sim_move(sim: KinematicSim, pid: PID, target_m: tuple[float, ...], ctl: ControllerConfig,
                 yaw_rad: float = 0.0, rng: np.random.Generator | None = None,
                 gust_std_mps: float = 0.0, noise_std_m: float = 0.0,
                 max_time_s: float | None = None, flight: FlightConfig | None = None,
                 profile: str = DEFAULT_PROFILE) -> Move:
    """Fly ``sim`` to ``target_m`` (the room's axes) under ``pid`` at the controller's rate; raise MoveFailed on
    timeout. The yaw rotates the horizontal command only; position noise and gusts are drawn per axis of the
    room, x first.

    ``flight`` with ``move="trajectory"``: the move is a ``profile`` (:mod:`uavq_cli.trajectory`) from the
    vehicle's position and velocity inside ``ctl.max_speed_mps`` and ``flight.max_accel_mps2``, tracked by
    :class:`PositionTracker`; ``pid`` is not used.

    With ``max_time_s`` the move is flown for that long whether or not it arrives (step responses)."""
    dt = 1.0 / ctl.rate_hz
    tracker = None
    if flight is not None and flight.move == "trajectory":
        plan = plan_move(sim.pos_m, sim.vel_mps, target_m, ctl.max_speed_mps, flight.max_accel_mps2, profile)
        pid = ProfileFollower(plan, FALL_BEHIND_M)
        tracker = PositionTracker(sim.tau_s)
    mc = MoveController(pid, target_m, ctl.radius_m, ctl.dwell_s,
                        ctl.move_timeout_s if max_time_s is None else math.inf,
                        record_every=1 if max_time_s is not None else record_every(ctl.rate_hz))
    noisy = rng is not None and (gust_std_mps > 0 or noise_std_m > 0)
    flat = sim.flat
    t = 0.0
    zero = (0.0, 0.0, 0.0)
    rotate = yaw_rad != 0.0
    while True:
        mx, my, mz = sim.x, sim.y, sim.z
        if noisy and noise_std_m:
            mx, my = mx + rng.normal(0.0, noise_std_m), my + rng.normal(0.0, noise_std_m)
            if not flat:
                mz += rng.normal(0.0, noise_std_m)
        try:
            cmd = mc.tick(t, mx, my, mz)
        except TimeoutError as exc:
            raise MoveFailed(f"simulated move timed out: {exc}", reason=StopReason.TIMEOUT,
                             trajectory=mc.trajectory) from None
        if cmd is None and max_time_s is None:
            break
        if max_time_s is not None:
            if t >= max_time_s:
                break
            if cmd is None:  # keep flying the step response after arrival
                cmd = pid.update(mc.tx - mx, mc.ty - my, mc.tz - mz, dt)
        if tracker is not None:
            cx, cy, cz = tracker.command(cmd, (mx, my) if flat else (mx, my, mz), sim.vel_mps)
        else:
            cx, cy, cz = cmd
        if rotate:  # the paper's frame change: inertial command → body command → what the body does
            bx, by = inertial_to_body(cx, cy, yaw_rad)
            cx, cy = body_to_inertial(bx, by, yaw_rad)
        if noisy and gust_std_mps:
            gust = (rng.normal(0.0, gust_std_mps), rng.normal(0.0, gust_std_mps),
                    0.0 if flat else rng.normal(0.0, gust_std_mps))
        else:
            gust = zero
        sim.step(cx, cy, cz, dt, gust)
        t += dt
    return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                end_pos_m=sim.pos_m, end_vel_mps=sim.vel_mps)


class SimBackend(Owned):
    """The kinematic simulator behind the Backend protocol."""

    name = "sim"

    def __init__(self, sim_cfg: SimConfig, ctl_cfg: ControllerConfig, cell_size_m: float, seed: int,
                 speed: float | None = None, grid: Grid | None = None,
                 levels_m: tuple[float, float] | None = None, flight: FlightConfig | None = None,
                 vehicle: int = 0):
        """``speed``: fly at that many times real time (sleeping out each move's flight time), so a person
        can watch; None flies as fast as the CPU allows. Pacing changes nothing that is learned.
        ``grid``: moves to cells that are not free in it are refused, as a drone refuses them.
        ``levels_m``: a room with levels, ``(lowest level's altitude, level spacing)`` in m: cells are
        ``(x, y, z)`` and every move is flown in 3-D.
        ``flight``: how moves are flown (None: the paper's PID, as ``FlightConfig()``).
        ``vehicle``: a team's vehicle (0-based): its gusts and noise are its own draws."""
        self.sim_cfg, self.ctl_cfg, self.cell_size_m, self.seed = sim_cfg, ctl_cfg, cell_size_m, seed
        self.grid = grid
        self.speed = speed
        self.levels_m = levels_m
        self.flight = flight
        self.pid = PID(ctl_cfg.kp, ctl_cfg.ki, ctl_cfg.kd, ctl_cfg.max_speed_mps, ctl_cfg.integral_limit_m_s)
        self.vehicle: KinematicSim | None = None
        self.live_position_m: tuple[float, ...] | None = None
        self._noisy = sim_cfg.gust_std_mps > 0 or sim_cfg.noise_std_m > 0
        self._stream = [vehicle] if vehicle else []

    def _center(self, cell: Cell) -> tuple[float, ...]:
        if len(cell) != (2 if self.levels_m is None else 3):
            raise BackendError(f"cell {format_cell(cell)} is not a cell of this room"
                               + ("" if self.levels_m is None else " (a room with levels)"))
        return room_center_m(cell, self.cell_size_m, self.levels_m)

    def begin(self, cell: Cell, resume_state: VehicleState | None, on_info=None) -> None:
        c = self._center(cell)
        pos, vel = c, None
        if resume_state:  # continue exactly where the last committed move left the vehicle
            pos, vel = tuple(resume_state.pos_m), tuple(resume_state.vel_mps)
        self.vehicle = KinematicSim(self.sim_cfg.tau_s, pos, vel, (self.sim_cfg.wind_x_mps, self.sim_cfg.wind_y_mps))
        far_m = math.dist(pos, c)
        if far_m > self.ctl_cfg.radius_m:  # reposition (e.g. back to the start): flown, not learned
            ctl = self.ctl_cfg.model_copy(update={
                "move_timeout_s": self.ctl_cfg.move_timeout_s + 3.0 * far_m / self.ctl_cfg.max_speed_mps})
            fly_sim_move(self.vehicle, self.pid, c, ctl, math.radians(self.sim_cfg.yaw_deg), flight=self.flight)
        self.live_position_m = self.vehicle.pos_m

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        move = self._fly(target, tag)
        if self.speed:  # play the flight back in (scaled) real time; Ctrl-C here interrupts the move: not committed
            play_back([(self, move)], self.speed)
        self.live_position_m = move.end_pos_m
        return move

    def _fly(self, target: Cell, tag: tuple[int, int]) -> Move:
        if self.vehicle is None:
            raise BackendError("begin() first: the simulated vehicle is not flying")
        if self.grid is not None and not self.grid.is_free(target):
            raise BackendError(f"cell {format_cell(target)} is not a free cell of the grid")
        yaw = math.radians(self.sim_cfg.yaw_deg)
        rng = np.random.default_rng([self.seed, 1, tag[0], tag[1], *self._stream]) if self._noisy else None
        return fly_sim_move(self.vehicle, self.pid, self._center(target), self.ctl_cfg, yaw, rng,
                            self.sim_cfg.gust_std_mps, self.sim_cfg.noise_std_m, flight=self.flight)

    def end(self, land: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


def play_back(flights, speed: float, sleep=time.sleep, clock=time.monotonic) -> None:
    """Play flown moves back side by side at ``speed`` times real time: ``flights`` are ``(backend, Move)``
    pairs, each backend's ``live_position_m`` following its move's trajectory, all from the same instant;
    returns once the longest flight's time has passed (scaled), every vehicle at its move's end. One move is
    one vehicle's paced flight; a team's round is its moves flown at once, so the round lasts its longest
    flight. Ctrl-C here interrupts the moves (none is committed yet). ``sleep``/``clock``: time's, or a
    test's."""
    t0 = clock()
    samples = sorted(((t_ms, i, pos_mm) for i, (_, m) in enumerate(flights) for t_ms, *pos_mm in m.trajectory),
                     key=lambda smp: smp[:2])
    for t_ms, i, pos_mm in samples:
        wait_s = t0 + t_ms / 1000.0 / speed - clock()
        if wait_s > 0:
            sleep(wait_s)
        flights[i][0].live_position_m = tuple(p / 1000.0 for p in pos_mm)
    rest_s = t0 + max((m.flight_time_s for _, m in flights), default=0.0) / speed - clock()
    if rest_s > 0:
        sleep(rest_s)
    for backend, m in flights:
        backend.live_position_m = m.end_pos_m


def sample_move_times(grid: Grid, ctl: ControllerConfig, sim_cfg: SimConfig, flight: FlightConfig,
                      cell_size_m: float = 1.0, levels_m: tuple[float, float] | None = None, moves: int = 300,
                      seed: int = 0) -> np.ndarray:
    """Flight seconds of ``moves`` chained moves of a seeded random walk over ``grid``'s free cells from its
    start, flown on the simulator as ``flight`` says (each move from where the last one left the vehicle, as
    a session flies them): the move-time model ``reproduce`` turns moves into flight time with. Without
    gusts or noise, whatever ``sim_cfg`` has (a mean, not a draw)."""
    rng = np.random.default_rng([seed, 30])
    cell = tuple(grid.start)
    sim = KinematicSim(sim_cfg.tau_s, room_center_m(cell, cell_size_m, levels_m))
    pid = PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)
    out = np.empty(moves)
    for i in range(moves):
        options = [c for c in (grid.step(cell, a) for a in range(grid.n_actions)) if c != cell and grid.is_free(c)]
        cell = options[int(rng.integers(len(options)))]
        out[i] = fly_sim_move(sim, pid, room_center_m(cell, cell_size_m, levels_m), ctl, flight=flight).flight_time_s
    return out
