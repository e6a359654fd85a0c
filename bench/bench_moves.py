"""Move benchmarks for issue 30: uavq's compute per control tick flying `--move trajectory` (the profile's
setpoint and the supervisor) against the paper's PD (`--move pid`), in the same run, and a trajectory
move's planning, once per move. Prints a markdown section."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from uavq_cli.config import ControllerConfig, FlightConfig  # noqa: E402
from uavq_cli.flight import MoveController  # noqa: E402
from uavq_cli.pid import PID  # noqa: E402
from uavq_cli.sim import FALL_BEHIND_M, KinematicSim, fly_sim_move  # noqa: E402
from uavq_cli.drone.moves import SETPOINT_LEAD_S  # noqa: E402
from uavq_cli.trajectory import ProfileFollower, plan_move  # noqa: E402

REPEATS = 9
MOVES = 400
CTL = ControllerConfig()


def _samples(move: str) -> list[tuple[float, float, float]]:
    """The (t, x, y) samples a 1-cell move from rest flown this way feeds its controller, every tick."""
    sim = KinematicSim(1.5)
    pid = PID(CTL.kp, CTL.ki, CTL.kd, CTL.max_speed_mps, CTL.integral_limit_m_s)
    m = fly_sim_move(sim, pid, (1.0, 0.0), CTL, max_time_s=None, flight=FlightConfig(move))
    dt = 1.0 / CTL.rate_hz
    n = int(round(m.flight_time_s / dt)) + 1
    # positions between the kept samples (10 Hz) are interpolated: the controller's cost does not depend on them
    pts = m.trajectory
    out = []
    for i in range(n):
        t_ms = i * dt * 1000.0
        j = min(range(len(pts)), key=lambda k: abs(pts[k][0] - t_ms))
        out.append((i * dt, pts[j][1] / 1000.0, pts[j][2] / 1000.0))
    return out


def tick_cpu_us(move: str, samples) -> float:
    """CPU per control tick of uavq's own loop (MoveController.tick with the PID, or with the profile's
    supervisor), µs: the vehicle model is left out (on a drone it is the autopilot)."""
    pid = PID(CTL.kp, CTL.ki, CTL.kd, CTL.max_speed_mps, CTL.integral_limit_m_s)
    plan = plan_move((0.0, 0.0), (0.0, 0.0), (1.0, 0.0), CTL.max_speed_mps, 2.0)
    ticks = 0
    t0 = time.process_time()
    for _ in range(MOVES):
        # (the drone's supervisor, streaming ArduCopter's lead ahead, as on a drone)
        steer = pid if move == "pid" else ProfileFollower(plan, FALL_BEHIND_M, max(SETPOINT_LEAD_S.values()))
        mc = MoveController(steer, (1.0, 0.0), CTL.radius_m, CTL.dwell_s, CTL.move_timeout_s, record_every=2)
        for t, x, y in samples:
            ticks += 1
            if mc.tick(t, x, y) is None:
                break
    return (time.process_time() - t0) / ticks * 1e6


def plan_cpu_us(n: int = 300) -> float:
    """CPU per trajectory plan (once a move), from a turning start (moving across the new line), µs."""
    t0 = time.process_time()
    for i in range(n):
        plan_move((0.05, 0.1), (0.0, 0.4 + 1e-3 * i), (1.0, 0.0), CTL.max_speed_mps, 2.0)
    return (time.process_time() - t0) / n * 1e6


def main() -> None:
    pid_s, traj_s = _samples("pid"), _samples("trajectory")
    pid_us, traj_us, ratios, plans = [], [], [], []
    for _ in range(REPEATS):  # interleaved: a burst of load on the machine hits both alike
        p = tick_cpu_us("pid", pid_s)
        t = tick_cpu_us("trajectory", traj_s)
        pid_us.append(p)
        traj_us.append(t)
        ratios.append(t / p)
        plans.append(plan_cpu_us())
    med = statistics.median
    ticks_per_move = len(traj_s)
    print("## Moves: compute per control tick, trajectory vs the paper's PD (issue 30)\n")
    print("Command: `python bench/bench_moves.py` (run by `make bench`).\n")
    print("| measure | value | baseline (same run) | ratio | target |")
    print("|---|---|---|---|---|")
    print(f"| CPU per control tick, `--move trajectory` (MoveController + ProfileFollower + the setpoint), µs | "
          f"{med(traj_us):.2f} | `--move pid` (MoveController + PID): {med(pid_us):.2f} µs | {med(ratios):.2f} | "
          f"≤ 1.5 |")
    print(f"| CPU per trajectory plan (minimum-jerk, once a move, from a turning start), µs | {med(plans):.0f} | "
          f"one move's ticks ({ticks_per_move} at 20 Hz) of the PID: {med(pid_us) * ticks_per_move:.0f} µs | "
          f"{med(plans) / (med(pid_us) * ticks_per_move):.1f} | well under a 50 ms tick |")
    print(f"\nPer tick: medians of {REPEATS} interleaved runs of {MOVES} 1-cell moves each, fed the positions of "
          f"a move flown that way on the simulator (the vehicle model itself not timed: on a drone it is the "
          f"autopilot); the ratio is the median of the runs' own ratios "
          f"({', '.join(f'{r:.2f}' for r in ratios)}). Plans: {REPEATS} runs of 300.\n")


if __name__ == "__main__":
    main()
