"""Planning compute per flown step (issue 8): what `--planning dyna|sweep` costs beside a move's flight.

For each grid (5x5, 10x10, 100x100) and planning mode, a seeded learner runs the training loop's decisions
(qlearning's ε-greedy choice and update, then ``Planner.plan`` on the model learned so far) for a number of
flown steps, timing every ``plan`` call alone. A run's figure is the median over its steps; the table shows
the median of the runs' medians (and the median of their p90s). Nothing is flown: the flight itself costs
seconds per move (~2.8 s on the simulator), the number to compare with. Prints a markdown section.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uavq_cli.grid import Grid  # noqa: E402
from uavq_cli.planning import Model, Planner, proof  # noqa: E402
from uavq_cli.qlearning import choose_action, q_update  # noqa: E402

GRIDS = [(5, 5, 600, 7), (10, 10, 1000, 5), (100, 100, 3000, 3)]  # width, height, flown steps per run, runs
MODES = [("dyna", 50), ("sweep", 20), ("sweep", 0), ("rmax", 0)]
TARGET_10X10_MS = 10.0


def plan_times(grid: Grid, mode: str, n: int, steps: int, seed: int,
               epsilon: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Seconds and backups of each ``plan`` call over ``steps`` flown steps (episodes restart at the start)."""
    h = grid.height
    c_count = grid.width * h
    q = np.zeros((c_count, 4))
    model = Model(c_count)
    planner = Planner(mode, n, 0.1, 0.9, seed, goal=(grid.goal[0] - 1) * h + (grid.goal[1] - 1),
                      start=(grid.start[0] - 1) * h + (grid.start[1] - 1), shape=(grid.width, h))
    rng = np.random.default_rng(seed)
    idx = lambda cell: (cell[0] - 1) * h + (cell[1] - 1)  # noqa: E731
    cell = grid.start
    start = idx(grid.start)
    out = np.empty(steps)
    backups = np.empty(steps, dtype=np.int64)
    for i in range(steps):
        u0, u1 = rng.random(2)
        c = idx(cell)
        a = choose_action(q[c].tolist(), epsilon, u0, u1)
        cell2 = grid.step(cell, a)
        done = cell2 == grid.goal
        r = 100.0 if done else -1.0
        c2 = idx(cell2)
        q[c, a] = q_update(float(q[c, a]), r, max(q[c2].tolist()), 0.1, 0.9, done)
        model.add(c, a, c2, r, done, i + 1)
        t = time.perf_counter()
        backups[i] = planner.plan(q, model, c, a, i)
        if mode == "rmax":  # and the proof train-episode --until-converged checks after every step
            proof(q, model, start, with_moves=False)
        out[i] = time.perf_counter() - t
        cell = grid.start if done else cell2
    return out, backups


def main() -> None:
    print("## Planning compute per flown step (bench/bench_planning.py)\n")
    print("Command: `python bench/bench_planning.py` (run by `make bench`). ε = 0.1, α 0.1, γ 0.9, goal in the far "
          "corner; each run flies (without flight) the given number of steps from seed 0, 1, ...; every `plan` "
          "call is timed alone.\n")
    print("| grid | planning | flown steps × runs | median ms per flown step | p90 ms | mean ms | backups per step, mean (value iteration: sweeps × tried pairs; rmax: table entries written) | median against sweep N=0, same run |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    ten = None
    only = set(sys.argv[1:])  # e.g. `rmax`: that mode and the baseline only
    for w, h, steps, runs in GRIDS:
        grid = Grid(w, h, (1, 1), (w, h))
        base = None
        for mode, n in MODES:
            if only and mode not in only and (mode, n) != ("sweep", 0):
                continue
            meds, p90s, means, backups = [], [], [], []
            for seed in range(runs):
                t, b = plan_times(grid, mode, n, steps, seed)
                t = t * 1000
                backups.append(float(b.mean()))
                meds.append(float(np.median(t)))
                p90s.append(float(np.percentile(t, 90)))
                means.append(float(t.mean()))
            med = statistics.median(meds)
            if (w, mode, n) == (10, "sweep", 0):
                ten = med
            if (mode, n) == ("sweep", 0):
                base = med
            label = "rmax (+ the proof check)" if mode == "rmax" else (
                f"{mode} N={n}" + (" (value iteration)" if mode == "sweep" and n == 0 else ""))
            ratio = f"{med / base:.2f}×" if base else "—"
            print(f"| {w}x{h} | {label} | {steps} × {runs} | {med:.3f} | {statistics.median(p90s):.3f} | "
                  f"{statistics.median(means):.3f} | {statistics.median(backups):.0f} | {ratio} |", flush=True)
    print(f"\nTarget: planning compute on 10x10 under {TARGET_10X10_MS:g} ms median per flown step; "
          f"measured with value iteration (the costliest mode): **{ten:.3f} ms**. A flown move takes seconds.\n")


if __name__ == "__main__":
    main()
