"""sim: the move loop equals a written-out oracle bit for bit, the step response shows the paper's
P-only overshoot and PD settling, timeouts are reported failures, resume and seeded noise are exact."""

import math
import random

import numpy as np
import pytest

from uavq_cli.config import ControllerConfig, SimConfig
from uavq_cli.errors import MoveFailed
from uavq_cli.flight import Move
from uavq_cli.pid import PID
from uavq_cli.records import StopReason, VehicleState
from uavq_cli.sim import KinematicSim, SimBackend, fly_sim_move, record_every


def _pid(ctl: ControllerConfig) -> PID:
    return PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)


def _reference_move(sim: KinematicSim, pid: PID, target_m: tuple[float, float], ctl: ControllerConfig,
                      yaw_rad: float = 0.0) -> Move:
    """An oracle for :func:`fly_sim_move` without noise: the PID, the move controller and the lag written out
    as one loop of local variables (uavq's own fused fast path until the general path was fast enough),
    computing the same floats in the same order. Leaves ``pid`` in the state the general path would."""
    dt = 1.0 / ctl.rate_hz
    kp, ki, kd, vmax, ilim = pid.kp, pid.ki, pid.kd, pid.max_speed_mps, pid.integral_limit_m_s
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



def _fly_both(ctl, tau, start, vel, target, wind, yaw):
    sa = KinematicSim(tau, start, vel, wind_mps=wind)
    sb = KinematicSim(tau, start, vel, wind_mps=wind)
    pa, pb = _pid(ctl), _pid(ctl)
    out = []
    for sim, pid, fly in ((sa, pa, fly_sim_move), (sb, pb, _reference_move)):
        try:
            out.append(fly(sim, pid, target, ctl, yaw))
        except MoveFailed as exc:
            out.append(("failed", exc.reason, exc.trajectory))
    return out, (sa, pa), (sb, pb)


def test_the_move_loop_is_bit_identical_to_the_written_out_oracle():
    r = random.Random(20240611)
    arrived = failed = 0
    for _ in range(150):
        ctl = ControllerConfig(kp=r.uniform(0.2, 3.0), ki=r.choice([0.0, r.uniform(0.0, 1.5)]),
                               kd=r.uniform(0.0, 2.0), radius_m=r.uniform(0.05, 0.5),
                               dwell_s=r.choice([0.0, r.uniform(0.0, 1.0)]), max_speed_mps=r.uniform(0.3, 3.0),
                               integral_limit_m_s=r.uniform(0.1, 2.0), rate_hz=r.choice([10.0, 20.0, 50.0, 33.3]),
                               move_timeout_s=r.uniform(2.0, 20.0))
        tau = r.uniform(0.05, 3.0)
        start = (r.uniform(-1, 3), r.uniform(-1, 3))
        vel = (r.uniform(-1, 1), r.uniform(-1, 1))
        target = (float(r.randint(0, 3)), float(r.randint(0, 3)))
        wind = r.choice([(0.0, 0.0), (r.uniform(-0.2, 0.2), r.uniform(-0.2, 0.2))])
        yaw = r.choice([0.0, math.radians(r.uniform(-180, 180))])
        (a, b), (sa, pa), (sb, pb) = _fly_both(ctl, tau, start, vel, target, wind, yaw)
        if isinstance(a, tuple):
            failed += 1
            assert a == b  # same reason, same trajectory up to the timeout
            continue
        arrived += 1
        assert not isinstance(b, tuple)
        assert a.trajectory == b.trajectory
        assert a.end_pos_m == b.end_pos_m and a.end_vel_mps == b.end_vel_mps
        assert a.flight_time_s == b.flight_time_s and a.target_m == b.target_m
        assert (sa.x, sa.y, sa.vx, sa.vy) == (sb.x, sb.y, sb.vx, sb.vy)
        assert (pa._ix, pa._iy, pa._px, pa._py, pa._primed) == (pb._ix, pb._iy, pb._px, pb._py, pb._primed)
    assert arrived > 100 and failed >= 1  # both outcomes were compared


def _step_overshoot(ctl: ControllerConfig, seconds: float = 25.0) -> tuple[float, float]:
    """Fly a 1 m step along x for ``seconds``; return (overshoot beyond the target, final error), m."""
    sim = KinematicSim(SimConfig().tau_s)
    move = fly_sim_move(sim, _pid(ctl), (1.0, 0.0), ctl, max_time_s=seconds)
    xs = [x_mm / 1000.0 for _, x_mm, _ in move.trajectory]
    assert move.flight_time_s == pytest.approx(seconds, abs=1.0 / ctl.rate_hz)
    return max(xs) - 1.0, abs(sim.x - 1.0)


def test_p_only_overshoots_and_paper_pd_settles():
    pd = ControllerConfig()  # Kp 0.8, Ki 0, Kd 0.9
    assert (pd.kp, pd.ki, pd.kd, pd.radius_m) == (0.8, 0.0, 0.9, 0.3)
    p_only = ControllerConfig(kd=0.0)
    over_p, _ = _step_overshoot(p_only)
    over_pd, err_pd = _step_overshoot(pd)
    assert over_p > 0.1               # visibly overshoots the cell centre
    assert over_p > over_pd
    assert over_pd < pd.radius_m      # the PD never leaves the arrival radius once past the target
    assert err_pd < 0.01              # and settles


def test_default_move_arrives_within_radius_and_dwell():
    ctl = ControllerConfig()
    sim = KinematicSim(SimConfig().tau_s)
    move = fly_sim_move(sim, _pid(ctl), (1.0, 0.0), ctl)
    assert math.hypot(sim.x - 1.0, sim.y) <= ctl.radius_m
    assert 1.0 < move.flight_time_s < 10.0
    t = [s[0] for s in move.trajectory]
    ticks = round(move.flight_time_s * ctl.rate_hz) + 1
    every = record_every(ctl.rate_hz)  # stored at ~10 Hz, and the arrival sample always
    assert every == 2 and t[0] == 0 and t == sorted(t)
    assert len(t) == len(range(0, ticks, every)) + (0 if (ticks - 1) % every == 0 else 1)
    assert t[-1] == int(move.flight_time_s * 1000.0)
    # the last dwell_s of the trajectory is inside the radius
    inside = [math.hypot(x / 1000 - 1.0, y / 1000) <= ctl.radius_m + 1e-3 for tm, x, y in move.trajectory
              if tm >= (move.flight_time_s - ctl.dwell_s) * 1000 - 1]
    assert inside and all(inside)


@pytest.mark.parametrize("fly", [fly_sim_move, _reference_move])
def test_move_that_cannot_arrive_times_out(fly):
    ctl = ControllerConfig(kp=0.01, kd=0.0, move_timeout_s=2.0)
    sim = KinematicSim(1.5)
    with pytest.raises(MoveFailed) as info:
        fly(sim, _pid(ctl), (1.0, 0.0), ctl)
    assert info.value.reason == "timeout"
    assert "did not arrive within 2 s" in str(info.value)
    assert info.value.trajectory and info.value.trajectory[-1][0] >= 2000


def test_backend_timeout_is_a_move_failure():
    be = SimBackend(SimConfig(), ControllerConfig(kp=0.01, kd=0.0, move_timeout_s=1.0), 1.0, seed=0)
    be.begin((1, 1), None)
    with pytest.raises(MoveFailed, match="timed out"):
        be.fly_move((2, 1), (1, 0))


def test_begin_resumes_from_the_recorded_vehicle_state():
    be = SimBackend(SimConfig(), ControllerConfig(), 1.0, seed=0)
    be.begin((2, 1), VehicleState((1.1, 0.05), (0.2, -0.1)))
    v = be.vehicle
    assert (v.x, v.y, v.vx, v.vy) == (1.1, 0.05, 0.2, -0.1)  # inside the radius: no reposition
    # and the next move continues from it exactly, as an uninterrupted vehicle would
    ref = KinematicSim(SimConfig().tau_s, (1.1, 0.05), (0.2, -0.1))
    expected = fly_sim_move(ref, _pid(ControllerConfig()), (2.0, 0.0), ControllerConfig())
    got = be.fly_move((3, 1), (1, 3))
    assert got.trajectory == expected.trajectory and got.end_pos_m == expected.end_pos_m


def test_begin_without_state_hovers_at_the_cell_and_far_state_is_flown_back():
    be = SimBackend(SimConfig(), ControllerConfig(), 1.0, seed=0)
    be.begin((3, 2), None)
    assert (be.vehicle.x, be.vehicle.y, be.vehicle.vx, be.vehicle.vy) == (2.0, 1.0, 0.0, 0.0)
    be.begin((1, 1), VehicleState((4.0, 4.0), (0.0, 0.0)))  # e.g. at the goal, back to the start
    assert math.hypot(be.vehicle.x, be.vehicle.y) <= ControllerConfig().radius_m


def _noisy_backend(seed=5):
    return SimBackend(SimConfig(gust_std_mps=0.05, noise_std_m=0.02), ControllerConfig(), 1.0, seed=seed)


def _noisy_move(tag, seed=5):
    be = _noisy_backend(seed)
    be.begin((1, 1), None)
    return be.fly_move((2, 1), tag)


def test_noisy_sim_is_deterministic_per_tag():
    a, b = _noisy_move((3, 7)), _noisy_move((3, 7))
    assert a.trajectory == b.trajectory and a.end_pos_m == b.end_pos_m and a.flight_time_s == b.flight_time_s
    c = _noisy_move((3, 8))
    assert c.end_pos_m != a.end_pos_m and c.trajectory != a.trajectory
    assert _noisy_move((3, 7), seed=6).end_pos_m != a.end_pos_m  # the session seed matters too
    quiet = SimBackend(SimConfig(), ControllerConfig(), 1.0, seed=5)
    quiet.begin((1, 1), None)
    assert quiet.fly_move((2, 1), (3, 7)).end_pos_m != a.end_pos_m


def test_steady_wind_pushes_the_vehicle():
    ctl = ControllerConfig(kd=0.0)
    calm, windy = KinematicSim(1.5), KinematicSim(1.5, wind_mps=(0.0, 0.2))
    fly_sim_move(calm, _pid(ctl), (0.0, 0.0), ctl, max_time_s=5.0)
    fly_sim_move(windy, _pid(ctl), (0.0, 0.0), ctl, max_time_s=5.0)
    assert calm.y == 0.0 and windy.y > 0.05


def test_lag_step_is_exact_for_a_constant_command():
    sim = KinematicSim(1.5)
    for _ in range(20):
        sim.step(1.0, 0.0, 0.0, 0.05)
    t = 1.0
    assert sim.vx == pytest.approx(1.0 - math.exp(-t / 1.5), abs=1e-12)
    assert sim.x == pytest.approx(t - 1.5 * (1.0 - math.exp(-t / 1.5)), abs=1e-12)


def test_rng_none_with_noise_settings_is_quiet():
    ctl = ControllerConfig()
    a = fly_sim_move(KinematicSim(1.5), _pid(ctl), (1.0, 0.0), ctl, rng=None, gust_std_mps=1.0, noise_std_m=1.0)
    b = fly_sim_move(KinematicSim(1.5), _pid(ctl), (1.0, 0.0), ctl)
    assert a.trajectory == b.trajectory
    rng = np.random.default_rng(0)
    c = fly_sim_move(KinematicSim(1.5), _pid(ctl), (1.0, 0.0), ctl, rng=rng, gust_std_mps=0.1)
    assert c.trajectory != a.trajectory


def test_a_paced_simulator_moves_its_live_position_through_the_flight():
    """With --sim-speed the live view watches the UAV cross the room, not jump from cell to cell."""
    import threading
    import time

    be = SimBackend(SimConfig(), ControllerConfig(), 1.0, seed=0, speed=20.0)
    be.begin((1, 1), None)
    assert be.live_position_m == (0.0, 0.0)
    seen, done = [], threading.Event()

    def watch():
        while not done.is_set():
            seen.append(be.live_position_m)
            time.sleep(0.005)

    w = threading.Thread(target=watch)
    w.start()
    t0 = time.monotonic()
    move = be.fly_move((2, 1), (1, 0))
    elapsed = time.monotonic() - t0
    done.set()
    w.join()
    assert elapsed >= move.flight_time_s / 20.0 * 0.9  # still paced as before
    between = {p for p in seen if 0.05 < p[0] < 0.7}  # strictly on the way from x = 0 to the 0.3 m radius
    assert len(between) >= 5, sorted(between)
    assert [p[0] for p in seen] == sorted(p[0] for p in seen)  # it only moves forward along x
    assert be.live_position_m == move.end_pos_m


def test_an_unpaced_simulator_reports_where_each_move_ended():
    be = SimBackend(SimConfig(), ControllerConfig(), 1.0, seed=0)
    be.begin((1, 1), None)
    move = be.fly_move((1, 2), (1, 0))
    assert be.live_position_m == move.end_pos_m and math.dist(move.end_pos_m, (0.0, 1.0)) < 0.3
