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
from .config import ControllerConfig, SimConfig
from .errors import BackendError, MoveFailed
from .flight import Move, MoveController, MoveController3
from .grid import Cell, Grid, cell_center_3d_m, cell_center_m, format_cell
from .pid import PID, PID3, body_to_inertial, inertial_to_body
from .records import StopReason, VehicleState


TRAJECTORY_RATE_HZ = 10.0


def record_every(rate_hz: float) -> int:
    """Control ticks per kept trajectory sample: moves are stored at about 10 Hz (plus their arrival
    sample), enough to draw a 3 s move and half the cost of encoding every 20 Hz tick."""
    return max(1, int(round(rate_hz / TRAJECTORY_RATE_HZ)))


class KinematicSim:
    """Horizontal point-mass state in the grid frame: position (m) and velocity (m/s)."""

    __slots__ = ("x", "y", "vx", "vy", "tau_s", "wind_x", "wind_y", "_lag")

    def __init__(self, tau_s: float, x_m: float = 0.0, y_m: float = 0.0, vx_mps: float = 0.0,
                 vy_mps: float = 0.0, wind_mps: tuple[float, float] = (0.0, 0.0)):
        self.tau_s = tau_s
        self.x, self.y, self.vx, self.vy = x_m, y_m, vx_mps, vy_mps
        self.wind_x, self.wind_y = wind_mps
        self._lag = (None, None, 0.0, 0.0)  # (dt_s, tau_s, k, frac) of the last step: the tick is constant

    def step(self, cmd_vx_mps: float, cmd_vy_mps: float, dt_s: float, gust=(0.0, 0.0)) -> None:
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


def fly_sim_move(sim: KinematicSim, pid: PID, target_m: tuple[float, float], ctl: ControllerConfig,
                 yaw_rad: float = 0.0, rng: np.random.Generator | None = None,
                 gust_std_mps: float = 0.0, noise_std_m: float = 0.0,
                 max_time_s: float | None = None) -> Move:
    """Fly ``sim`` to ``target_m`` under ``pid`` at the controller's rate; raise MoveFailed on timeout.

    With ``max_time_s`` the move is flown for that long whether or not it arrives (step responses)."""
    dt = 1.0 / ctl.rate_hz
    mc = MoveController(pid, target_m, ctl.radius_m, ctl.dwell_s,
                        ctl.move_timeout_s if max_time_s is None else math.inf,
                        record_every=1 if max_time_s is not None else record_every(ctl.rate_hz))
    noisy = rng is not None and (gust_std_mps > 0 or noise_std_m > 0)
    t = 0.0
    zero = (0.0, 0.0)
    rotate = yaw_rad != 0.0
    while True:
        if noisy:
            mx = sim.x + rng.normal(0.0, noise_std_m) if noise_std_m else sim.x
            my = sim.y + rng.normal(0.0, noise_std_m) if noise_std_m else sim.y
        else:
            mx, my = sim.x, sim.y
        try:
            cmd = mc.tick(t, mx, my)
        except TimeoutError as exc:
            raise MoveFailed(f"simulated move timed out: {exc}", reason=StopReason.TIMEOUT,
                             trajectory=mc.trajectory) from None
        if cmd is None and max_time_s is None:
            break
        if max_time_s is not None:
            if t >= max_time_s:
                break
            if cmd is None:  # keep flying the step response after arrival
                cmd = pid.update(target_m[0] - mx, target_m[1] - my, dt)
        if rotate:  # the paper's frame change: inertial command → body command → what the body does
            bx, by = inertial_to_body(cmd[0], cmd[1], yaw_rad)
            cx, cy = body_to_inertial(bx, by, yaw_rad)
        else:
            cx, cy = cmd
        gust = (rng.normal(0.0, gust_std_mps), rng.normal(0.0, gust_std_mps)) if noisy and gust_std_mps else zero
        sim.step(cx, cy, dt, gust)
        t += dt
    return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                end_pos_m=(sim.x, sim.y), end_vel_mps=(sim.vx, sim.vy))


class KinematicSim3:
    """:class:`KinematicSim` with a vertical axis (a room with levels): position (m, z the altitude above the
    floor) and velocity (m/s), the same first-order lag on every axis; the steady wind is horizontal."""

    __slots__ = ("x", "y", "z", "vx", "vy", "vz", "tau_s", "wind_x", "wind_y", "_lag")

    def __init__(self, tau_s: float, pos_m: tuple[float, float, float], vel_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 wind_mps: tuple[float, float] = (0.0, 0.0)):
        self.tau_s = tau_s
        self.x, self.y, self.z = pos_m
        self.vx, self.vy, self.vz = vel_mps
        self.wind_x, self.wind_y = wind_mps
        self._lag = (None, None, 0.0, 0.0)

    def step(self, cmd_vx_mps: float, cmd_vy_mps: float, cmd_vz_mps: float, dt_s: float,
             gust=(0.0, 0.0, 0.0)) -> None:
        """Advance ``dt_s`` under a constant inertial 3-D velocity command (exact for the lag)."""
        lag_dt, lag_tau, k, frac = self._lag
        if dt_s != lag_dt or self.tau_s != lag_tau:
            k = 1.0 - math.exp(-dt_s / self.tau_s)
            frac = 1.0 - self.tau_s * k / dt_s
            self._lag = (dt_s, self.tau_s, k, frac)
        vx0, vy0, vz0 = self.vx, self.vy, self.vz
        self.vx = vx0 + (cmd_vx_mps - vx0) * k
        self.vy = vy0 + (cmd_vy_mps - vy0) * k
        self.vz = vz0 + (cmd_vz_mps - vz0) * k
        self.x += (vx0 + (cmd_vx_mps - vx0) * frac + self.wind_x + gust[0]) * dt_s
        self.y += (vy0 + (cmd_vy_mps - vy0) * frac + self.wind_y + gust[1]) * dt_s
        self.z += (vz0 + (cmd_vz_mps - vz0) * frac + gust[2]) * dt_s


def fly_sim_move3(sim: KinematicSim3, pid: PID3, target_m: tuple[float, float, float], ctl: ControllerConfig,
                  yaw_rad: float = 0.0, rng: np.random.Generator | None = None,
                  gust_std_mps: float = 0.0, noise_std_m: float = 0.0) -> Move:
    """:func:`fly_sim_move` in a room with levels: the PID on the 3-D error, arrival inside the sphere of
    radius d around ``target_m``; the yaw rotates the horizontal command only. Raises MoveFailed on timeout."""
    dt = 1.0 / ctl.rate_hz
    mc = MoveController3(pid, target_m, ctl.radius_m, ctl.dwell_s, ctl.move_timeout_s,
                         record_every=record_every(ctl.rate_hz))
    noisy = rng is not None and (gust_std_mps > 0 or noise_std_m > 0)
    t = 0.0
    zero = (0.0, 0.0, 0.0)
    rotate = yaw_rad != 0.0
    while True:
        if noisy and noise_std_m:
            mx, my, mz = (sim.x + rng.normal(0.0, noise_std_m), sim.y + rng.normal(0.0, noise_std_m),
                          sim.z + rng.normal(0.0, noise_std_m))
        else:
            mx, my, mz = sim.x, sim.y, sim.z
        try:
            cmd = mc.tick(t, mx, my, mz)
        except TimeoutError as exc:
            raise MoveFailed(f"simulated move timed out: {exc}", reason=StopReason.TIMEOUT,
                             trajectory=mc.trajectory) from None
        if cmd is None:
            break
        cx, cy, cz = cmd
        if rotate:
            bx, by = inertial_to_body(cx, cy, yaw_rad)
            cx, cy = body_to_inertial(bx, by, yaw_rad)
        gust = (tuple(rng.normal(0.0, gust_std_mps, 3).tolist()) if noisy and gust_std_mps else zero)
        sim.step(cx, cy, cz, dt, gust)
        t += dt
    return Move(target_m=target_m, flight_time_s=mc.elapsed_s, trajectory=mc.trajectory,
                end_pos_m=(sim.x, sim.y, sim.z), end_vel_mps=(sim.vx, sim.vy, sim.vz))


class SimBackend(Owned):
    """The kinematic simulator behind the Backend protocol."""

    name = "sim"

    def __init__(self, sim_cfg: SimConfig, ctl_cfg: ControllerConfig, cell_size_m: float, seed: int,
                 speed: float | None = None, grid: Grid | None = None,
                 levels_m: tuple[float, float] | None = None):
        """``speed``: fly at that many times real time (sleeping out each move's flight time), so a person
        can watch; None flies as fast as the CPU allows. Pacing changes nothing that is learned.
        ``grid``: moves to cells that are not free in it are refused, as a drone refuses them.
        ``levels_m``: a room with levels, ``(lowest level's altitude, level spacing)`` in m: cells are
        ``(x, y, z)`` and every move is flown in 3-D (:func:`fly_sim_move3`)."""
        self.sim_cfg, self.ctl_cfg, self.cell_size_m, self.seed = sim_cfg, ctl_cfg, cell_size_m, seed
        self.grid = grid
        self.speed = speed
        self.levels_m = levels_m
        pid_cls = PID if levels_m is None else PID3
        self.pid = pid_cls(ctl_cfg.kp, ctl_cfg.ki, ctl_cfg.kd, ctl_cfg.max_speed_mps, ctl_cfg.integral_limit_m_s)
        self.vehicle: KinematicSim | None = None
        self.live_position_m: tuple[float, float] | None = None
        self._noisy = sim_cfg.gust_std_mps > 0 or sim_cfg.noise_std_m > 0

    def begin(self, cell: Cell, resume_state: VehicleState | None, on_info=None) -> None:
        if self.levels_m is not None:
            return self._begin3(cell, resume_state)
        cx, cy = cell_center_m(cell, self.cell_size_m)
        x, y, vx, vy = cx, cy, 0.0, 0.0
        if resume_state:  # continue exactly where the last committed move left the vehicle
            x, y = resume_state.pos_m
            vx, vy = resume_state.vel_mps
        self.vehicle = KinematicSim(self.sim_cfg.tau_s, x, y, vx, vy,
                                    (self.sim_cfg.wind_x_mps, self.sim_cfg.wind_y_mps))
        far_m = math.hypot(x - cx, y - cy)
        if far_m > self.ctl_cfg.radius_m:  # reposition (e.g. back to the start): flown, not learned
            ctl = self.ctl_cfg.model_copy(update={
                "move_timeout_s": self.ctl_cfg.move_timeout_s + 3.0 * far_m / self.ctl_cfg.max_speed_mps})
            fly_sim_move(self.vehicle, self.pid, (cx, cy), ctl, math.radians(self.sim_cfg.yaw_deg))
        self.live_position_m = (self.vehicle.x, self.vehicle.y)

    def _center3(self, cell: Cell) -> tuple[float, float, float]:
        return cell_center_3d_m(cell, self.cell_size_m, *self.levels_m)

    def _begin3(self, cell: Cell, resume_state: VehicleState | None) -> None:
        if len(cell) != 3:
            raise BackendError(f"cell {format_cell(cell)} is not a cell of a room with levels")
        c = self._center3(cell)
        pos, vel = c, (0.0, 0.0, 0.0)
        if resume_state:
            pos, vel = tuple(resume_state.pos_m), tuple(resume_state.vel_mps)
        self.vehicle = KinematicSim3(self.sim_cfg.tau_s, pos, vel, (self.sim_cfg.wind_x_mps, self.sim_cfg.wind_y_mps))
        far_m = math.dist(pos, c)
        if far_m > self.ctl_cfg.radius_m:  # reposition (e.g. back to the start): flown, not learned
            ctl = self.ctl_cfg.model_copy(update={
                "move_timeout_s": self.ctl_cfg.move_timeout_s + 3.0 * far_m / self.ctl_cfg.max_speed_mps})
            fly_sim_move3(self.vehicle, self.pid, c, ctl, math.radians(self.sim_cfg.yaw_deg))
        self.live_position_m = (self.vehicle.x, self.vehicle.y, self.vehicle.z)

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        move = self._fly(target, tag)
        if self.speed:  # play the flight back in (scaled) real time; Ctrl-C here interrupts the move: not committed
            t0 = time.monotonic()
            for t_ms, *pos_mm in move.trajectory:
                wait_s = t0 + t_ms / 1000.0 / self.speed - time.monotonic()
                if wait_s > 0:
                    time.sleep(wait_s)
                self.live_position_m = tuple(p / 1000.0 for p in pos_mm)
            rest_s = t0 + move.flight_time_s / self.speed - time.monotonic()
            if rest_s > 0:
                time.sleep(rest_s)
        self.live_position_m = move.end_pos_m
        return move

    def _fly(self, target: Cell, tag: tuple[int, int]) -> Move:
        if self.vehicle is None:
            raise BackendError("begin() first: the simulated vehicle is not flying")
        if self.grid is not None and not self.grid.is_free(target):
            raise BackendError(f"cell {format_cell(target)} is not a free cell of the grid")
        yaw = math.radians(self.sim_cfg.yaw_deg)
        rng = np.random.default_rng([self.seed, 1, tag[0], tag[1]]) if self._noisy else None
        if self.levels_m is not None:
            return fly_sim_move3(self.vehicle, self.pid, self._center3(target), self.ctl_cfg, yaw, rng,
                                 self.sim_cfg.gust_std_mps, self.sim_cfg.noise_std_m)
        return fly_sim_move(self.vehicle, self.pid, cell_center_m(target, self.cell_size_m), self.ctl_cfg, yaw,
                            rng, self.sim_cfg.gust_std_mps, self.sim_cfg.noise_std_m)

    def end(self, land: bool = True) -> None:
        pass

    def close(self) -> None:
        pass
