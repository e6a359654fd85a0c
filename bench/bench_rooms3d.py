"""Rooms with altitude levels (issue 12) against the 2-D room at the same number of cells: 4x4x3 = 48 cells
vs 8x6 = 48. Durable training's per-step cost on the simulator, the CPU of one simulated move, and
``reproduce`` throughput (Q-updates per second), each as medians of interleaved runs and the ratio 3-D / 2-D
(target ≤ 1.5 for the per-step cost and for reproduce). Prints a markdown section.

Usage: python bench/bench_rooms3d.py [--rounds 7] [--steps 1500] [--seeds 1000] [--episodes 100]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from uavq_cli.analysis.reproduce import run_seeds  # noqa: E402
from uavq_cli.backend import make_backend  # noqa: E402
from uavq_cli.config import SessionConfig  # noqa: E402
from uavq_cli.pid import PID  # noqa: E402
from uavq_cli.session import create_session, open_for_training  # noqa: E402
from uavq_cli.sim import KinematicSim, fly_sim_move  # noqa: E402
from uavq_cli.training import train  # noqa: E402

ROOM_3D = {"width": 4, "height": 4, "levels": 3, "start": [1, 1, 1], "goal": [4, 4, 3]}
ROOM_2D = {"width": 8, "height": 6, "start": [1, 1], "goal": [8, 6]}


def med(xs):
    return statistics.median(xs)


def step_cost_ms(root: Path, room: dict, steps: int) -> float:
    """Wall time per committed (fsynced) training step on the simulator, ms: open, ``steps`` steps
    (moves, updates, journal appends and fsyncs, episode ends, snapshots), close."""
    cfg = SessionConfig.model_validate({"grid": room})
    name = "b3" if "levels" in room else "b2"
    create_session(root, name, cfg, force=True)
    t = time.perf_counter()
    s = open_for_training(root, name)
    try:
        result = train(s, make_backend(cfg), episodes=10**9, max_steps=steps)
    finally:
        s.close()
    elapsed = time.perf_counter() - t
    shutil.rmtree(root / name)
    assert result.steps == steps
    return elapsed / steps * 1000


def move_cpu_us(three_d: bool, n: int = 2000) -> float:
    """CPU per simulated one-cell move from rest, µs: horizontal in 2-D, Up one 0.5 m level in 3-D."""
    cfg = SessionConfig()
    c = cfg.controller
    if three_d:
        sim, pid = KinematicSim(cfg.sim.tau_s, (0.0, 0.0, 1.0)), PID(c.kp, c.ki, c.kd, c.max_speed_mps)
        t = time.process_time()
        for _ in range(n):
            sim.x = sim.y = sim.vx = sim.vy = sim.vz = 0.0
            sim.z = 1.0
            fly_sim_move(sim, pid, (1.0, 0.0, 1.0), c)
        return (time.process_time() - t) / n * 1e6
    sim, pid = KinematicSim(cfg.sim.tau_s), PID(c.kp, c.ki, c.kd, c.max_speed_mps)
    t = time.process_time()
    for _ in range(n):
        sim.x = sim.y = sim.vx = sim.vy = 0.0
        fly_sim_move(sim, pid, (1.0, 0.0), c)
    return (time.process_time() - t) / n * 1e6


def reproduce_rate(room: dict, seeds: int, episodes: int) -> tuple[float, int]:
    """``run_seeds`` Q-updates per second and the Q-updates of one run."""
    grid = SessionConfig.model_validate({"grid": room}).grid.to_grid()
    t = time.perf_counter()
    runs = run_seeds(grid, range(seeds), episodes=episodes)
    dt = time.perf_counter() - t
    return runs.total_learning_steps / dt, runs.total_learning_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    (ROOT / "sessions").mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="uavq-bench3d-", dir=ROOT / "sessions"))
    try:
        c2, c3, m2, m3, r2, r3 = [], [], [], [], [], []
        for i in range(args.rounds):  # interleaved, the order alternating: load on the machine hits both alike
            order = (False, True) if i % 2 == 0 else (True, False)
            for three in order:
                (c3 if three else c2).append(step_cost_ms(tmp, ROOM_3D if three else ROOM_2D, args.steps))
                (m3 if three else m2).append(move_cpu_us(three))
                rate, n = reproduce_rate(ROOM_3D if three else ROOM_2D, args.seeds, args.episodes)
                (r3 if three else r2).append(rate)
                if three:
                    n3 = n
                else:
                    n2 = n
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    step_ratio = med([b / a for a, b in zip(c2, c3)])   # per-round ratios, then their median
    move_ratio = med([b / a for a, b in zip(m2, m3)])
    rep_ratio = med([a / b for a, b in zip(r2, r3)])    # time per Q-update, 3-D over 2-D

    cmd = (f"python bench/bench_rooms3d.py --rounds {args.rounds} --steps {args.steps} --seeds {args.seeds} "
           f"--episodes {args.episodes}")
    print("## Rooms with altitude levels vs the 2-D room at 48 cells (bench/bench_rooms3d.py)\n")
    print(f"Command: `{cmd}` (run by `make bench`). 4x4x3 (1,1,1) → (4,4,3) against 8x6 (1,1) → (8,6), the "
          "paper's learning settings.\n")
    print("| measure | 2-D 8x6 | 3-D 4x4x3 | ratio 3-D / 2-D | target |")
    print("|---|---:|---:|---:|---|")
    print(f"| durable training on the simulator, ms per committed step ({args.steps}-step runs) | {med(c2):.3f} | "
          f"{med(c3):.3f} | {step_ratio:.2f} | ≤ 1.5 |")
    print(f"| CPU per simulated 1-cell move (PID, move controller, lag), µs | {med(m2):.0f} | {med(m3):.0f} | "
          f"{move_ratio:.2f} | — |")
    print(f"| `reproduce` ({args.seeds} seeds × {args.episodes} episodes), Q-updates/s | {med(r2):,.0f} | "
          f"{med(r3):,.0f} | {rep_ratio:.2f} (time per update) | ≤ 1.5 |")
    e2, e3 = [r / n2 * args.seeds * args.episodes for r in r2], [r / n3 * args.seeds * args.episodes for r in r3]
    print(f"| `reproduce`, episodes/s (each ends in a greedy-policy check) | {med(e2):,.0f} | {med(e3):,.0f} | "
          f"{med([a / b for a, b in zip(e2, e3)]):.2f} (time per episode) | — |")
    print(f"\n{args.rounds} interleaved rounds; each ratio is the median of the rounds' own ratios (per-step: "
          f"{', '.join(f'{b / a:.2f}' for a, b in zip(c2, c3))}; reproduce: "
          f"{', '.join(f'{a / b:.2f}' for a, b in zip(r2, r3))}). One reproduce run is {n2:,} Q-updates in 2-D "
          f"and {n3:,} in 3-D (the 8x6 room's shortest path is 12 moves, the 4x4x3 room's 8: its episodes are "
          "longer), so throughput, not run time, is compared: per Q-update, and per episode (every episode "
          "ends in a greedy-policy check, whose cost is amortised over fewer updates in the shorter 3-D "
          "episodes).\n")


if __name__ == "__main__":
    main()
