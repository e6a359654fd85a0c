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

from .config import ControllerConfig, SimConfig
from .errors import MoveFailed
from .flight import Move, MoveController
from .grid import Cell, cell_center_m
from .pid import PID, body_to_inertial, inertial_to_body
from .records import StopReason, VehicleState


TRAJECTORY_RATE_HZ = 10.0


def record_every(rate_hz: float) -> int:
    """Control ticks per kept trajectory sample: moves are stored at about 10 Hz (plus their arrival
    sample), enough to draw a 3 s move and half the cost of encoding every 20 Hz tick."""
    return max(1, int(round(rate_hz / TRAJECTORY_RATE_HZ)))


class KinematicSim:
    """Horizontal point-mass state in the grid frame: position (m) and velocity (m/s)."""

    __slots__ = ("x", "y", "vx", "vy", "tau_s", "wind_x", "wind_y")

    def __init__(self, tau_s: float, x_m: float = 0.0, y_m: float = 0.0, vx_mps: float = 0.0,
                 vy_mps: float = 0.0, wind_mps: tuple[float, float] = (0.0, 0.0)):
        self.tau_s = tau_s
        self.x, self.y, self.vx, self.vy = x_m, y_m, vx_mps, vy_mps
        self.wind_x, self.wind_y = wind_mps

    def step(self, cmd_vx_mps: float, cmd_vy_mps: float, dt_s: float, gust=(0.0, 0.0)) -> None:
        """Advance ``dt_s`` under a constant inertial velocity command (exact for the lag)."""
        k = 1.0 - math.exp(-dt_s / self.tau_s)
        vx0, vy0 = self.vx, self.vy
        self.vx = vx0 + (cmd_vx_mps - vx0) * k
        self.vy = vy0 + (cmd_vy_mps - vy0) * k
        # exact position integral of the exponential approach over the tick
        frac = 1.0 - self.tau_s * k / dt_s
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


def fly_sim_move_fast(sim: KinematicSim, pid: PID, target_m: tuple[float, float], ctl: ControllerConfig,
                      yaw_rad: float = 0.0) -> Move:
    """:func:`fly_sim_move` without noise or gusts, with the PID, the move controller and the lag fused
    into one loop of local variables. It computes the same floats in the same order as the general
    path (tests/test_sim.py checks they agree exactly); it exists because a simulated move must cost
    far less than the fsync that commits it. Leaves ``pid`` in the state the general path would."""
    dt = 1.0 / ctl.rate_hz
    kp, ki, kd, vmax, ilim = pid.kp, pid.ki, pid.kd, pid.max_speed_mps, pid.integral_limit_ms
    tx, ty = target_m
    r2, dwell, timeout = ctl.radius_m * ctl.radius_m, ctl.dwell_s, ctl.move_timeout_s
    tau = sim.tau_s
    k = 1.0 - math.exp(-dt / tau)
    frac = 1.0 - tau * k / dt
    wx, wy = sim.wind_x, sim.wind_y
    x, y, vx, vy = sim.x, sim.y, sim.vx, sim.vy
    rotate = yaw_rad != 0.0
    c, sn = math.cos(yaw_rad), math.sin(yaw_rad)
    hypot, sqrt = math.hypot, math.sqrt
    vmax2 = vmax * vmax
    no_i = ki == 0.0
    traj: list[tuple[int, int, int]] = []
    append = traj.append
    every = record_every(ctl.rate_hz)
    n = 0
    ix = iy = px = py = 0.0
    primed = False
    inside_since = None
    last_t = None
    t = 0.0
    while True:
        step_dt = 0.0 if last_t is None else t - last_t
        last_t = t
        recorded = n % every == 0
        n += 1
        if recorded:
            append((int(t * 1000.0), round(x * 1000.0), round(y * 1000.0)))
        ex, ey = tx - x, ty - y
        if ex * ex + ey * ey <= r2:
            if inside_since is None:
                inside_since = t
            if t - inside_since >= dwell:
                if not recorded:
                    append((int(t * 1000.0), round(x * 1000.0), round(y * 1000.0)))
                break
        else:
            inside_since = None
        if t > timeout:
            raise MoveFailed(f"simulated move timed out: did not arrive within {timeout:g} s (still "
                             f"{((ex * ex + ey * ey) ** 0.5):.2f} m from the target)", reason=StopReason.TIMEOUT,
                             trajectory=traj)
        # --- PID.update, inlined
        if primed and step_dt > 0.0:
            ddx = (ex - px) / step_dt
            ddy = (ey - py) / step_dt
        else:
            ddx = ddy = 0.0
        px, py, primed = ex, ey, True
        if no_i:  # Ki = 0 (the paper's gains): the integral term is exactly zero
            ux = kp * ex + kd * ddx
            uy = kp * ey + kd * ddy
        else:
            nix, niy = ix, iy
            if step_dt > 0.0:
                nix += ex * step_dt
                niy += ey * step_dt
                mag = hypot(nix, niy)
                if mag > ilim:
                    nix, niy = nix * ilim / mag, niy * ilim / mag
            ux = kp * ex + ki * nix + kd * ddx
            uy = kp * ey + ki * niy + kd * ddy
        sq = ux * ux + uy * uy
        if sq > vmax2:
            scale = vmax / sqrt(sq)
            ux, uy = ux * scale, uy * scale
        elif not no_i:
            ix, iy = nix, niy
        if rotate:  # inertial → body → inertial, as fly_sim_move does
            bx, by = c * ux + sn * uy, -sn * ux + c * uy
            ux, uy = c * bx - sn * by, sn * bx + c * by
        # --- KinematicSim.step, inlined
        vx0, vy0 = vx, vy
        vx = vx0 + (ux - vx0) * k
        vy = vy0 + (uy - vy0) * k
        x += (vx0 + (ux - vx0) * frac + wx) * dt
        y += (vy0 + (uy - vy0) * frac + wy) * dt
        t += dt
    sim.x, sim.y, sim.vx, sim.vy = x, y, vx, vy
    pid._ix, pid._iy, pid._px, pid._py, pid._primed = ix, iy, px, py, primed
    return Move(target_m=target_m, flight_time_s=(last_t or 0.0), trajectory=traj,
                end_pos_m=(x, y), end_vel_mps=(vx, vy))


class SimBackend:
    """The kinematic simulator behind the Backend protocol."""

    name = "sim"

    def __init__(self, sim_cfg: SimConfig, ctl_cfg: ControllerConfig, cell_size_m: float, seed: int,
                 speed: float | None = None):
        """``speed``: fly at that many times real time (sleeping out each move's flight time), so a person
        can watch; None flies as fast as the CPU allows. Pacing changes nothing that is learned."""
        self.sim_cfg, self.ctl_cfg, self.cell_size_m, self.seed = sim_cfg, ctl_cfg, cell_size_m, seed
        self.speed = speed
        self.pid = PID(ctl_cfg.kp, ctl_cfg.ki, ctl_cfg.kd, ctl_cfg.max_speed_mps, ctl_cfg.integral_limit_ms)
        self.vehicle: KinematicSim | None = None
        self.live_position_m: tuple[float, float] | None = None
        self._noisy = sim_cfg.gust_std_mps > 0 or sim_cfg.noise_std_m > 0

    def begin(self, cell: Cell, resume_state: VehicleState | None, on_info=None) -> None:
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
            fly_sim_move_fast(self.vehicle, self.pid, (cx, cy), ctl, math.radians(self.sim_cfg.yaw_deg))
        self.live_position_m = (self.vehicle.x, self.vehicle.y)

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        move = self._fly(target, tag)
        if self.speed:  # play the flight back in (scaled) real time; Ctrl-C here interrupts the move: not committed
            t0 = time.monotonic()
            for t_ms, x_mm, y_mm in move.trajectory:
                wait_s = t0 + t_ms / 1000.0 / self.speed - time.monotonic()
                if wait_s > 0:
                    time.sleep(wait_s)
                self.live_position_m = (x_mm / 1000.0, y_mm / 1000.0)
            rest_s = t0 + move.flight_time_s / self.speed - time.monotonic()
            if rest_s > 0:
                time.sleep(rest_s)
        self.live_position_m = move.end_pos_m
        return move

    def _fly(self, target: Cell, tag: tuple[int, int]) -> Move:
        assert self.vehicle is not None, "begin() first"
        yaw = math.radians(self.sim_cfg.yaw_deg)
        if not self._noisy:
            return fly_sim_move_fast(self.vehicle, self.pid, cell_center_m(target, self.cell_size_m),
                                     self.ctl_cfg, yaw)
        rng = np.random.default_rng([self.seed, 1, tag[0], tag[1]])
        return fly_sim_move(self.vehicle, self.pid, cell_center_m(target, self.cell_size_m), self.ctl_cfg,
                            math.radians(self.sim_cfg.yaw_deg), rng, self.sim_cfg.gust_std_mps,
                            self.sim_cfg.noise_std_m)

    def end(self, land: bool = True) -> None:
        pass

    def close(self) -> None:
        pass
