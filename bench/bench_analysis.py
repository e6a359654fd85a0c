"""Benchmark of ``uavq reproduce`` (and ``uavq tune``) against a standard Gymnasium tabular Q-learning loop.

Prints a markdown section to stdout (the Makefile concatenates the bench outputs into docs/benchmarks.md).

- reproduce: ``run_seeds`` over the paper's setup (5x5, (1,1) → (5,5), α 0.1, γ 0.9, default ε) for N seeds
  × E episodes, the median of R repeated runs.
- baseline: the textbook Q-learning loop on Gymnasium ``FrozenLake-v1`` 5x5 with no holes, not slippery
  (``gym.make``, so with its standard wrappers), ε-greedy with the same random tie-breaking, doing the
  same number of learning steps as one reproduce run, in the same process; median of R runs.

The ratio is baseline time / reproduce time for the same number of Q-updates. Gymnasium is a benchmark-only
dependency (``pip install gymnasium``); without it the baseline is skipped and said so.

Usage: python bench/bench_analysis.py [--seeds 1000] [--episodes 100] [--repeat 5] [--baseline-repeat 3]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uavq_cli.config import DEFAULT_EPSILON, ControllerConfig  # noqa: E402
from uavq_cli.grid import Grid  # noqa: E402
from uavq_cli.analysis.reproduce import run_seeds, summarize  # noqa: E402
from uavq_cli.analysis.tune import compare  # noqa: E402

ALPHA, GAMMA = 0.1, 0.9
DESC = ["SFFFF", "FFFFF", "FFFFF", "FFFFF", "FFFFG"]


def frozenlake_q_learning(n_steps: int, epsilon: float, seed: int = 0) -> tuple[float, int]:
    """Tabular Q-learning for ``n_steps`` env steps on FrozenLake 5x5; returns (seconds, episodes)."""
    import gymnasium as gym

    env = gym.make("FrozenLake-v1", desc=DESC, is_slippery=False)
    rng = np.random.default_rng(seed)
    q = np.zeros((env.observation_space.n, env.action_space.n))
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    episodes = 0
    for _ in range(n_steps):
        u = rng.random(2)
        row = q[obs]
        if u[0] < epsilon:
            a = int(u[1] * 4)
        else:
            best = np.flatnonzero(row == row.max())
            a = int(best[int(u[1] * len(best))])
        obs2, r, terminated, truncated, _ = env.step(a)
        future = 0.0 if terminated else GAMMA * q[obs2].max()
        q[obs, a] = (1 - ALPHA) * q[obs, a] + ALPHA * (r + future)
        obs = obs2
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return dt, episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline-repeat", type=int, default=3)
    args = ap.parse_args()

    grid = Grid(5, 5, (1, 1), (5, 5))
    times = []
    runs = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        runs = run_seeds(grid, range(args.seeds), episodes=args.episodes, alpha=ALPHA, gamma=GAMMA,
                         epsilon=DEFAULT_EPSILON)
        times.append(time.perf_counter() - t0)
    summary = summarize(runs)
    n_steps = summary["total_learning_steps"]
    t_rep = statistics.median(times)

    cmd = (f"python bench/bench_analysis.py --seeds {args.seeds} --episodes {args.episodes} "
           f"--repeat {args.repeat} --baseline-repeat {args.baseline_repeat}")
    print("## Reproduce and tune (bench/bench_analysis.py)\n")
    print(f"Command: `{cmd}` on Python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}.\n")
    etc, fes, rsc = (summary[k] for k in ("episodes_to_converge", "first_episode_steps", "real_steps_to_converge"))
    print(f"`uavq reproduce` of the paper's setup, {args.seeds} seeds × {args.episodes} episodes "
          f"(ε = {DEFAULT_EPSILON}): episodes to converge median {etc['median']:g} (p10–p90 "
          f"{etc['p10']:g}–{etc['p90']:g}; paper 39 sim / 38 real), first-episode steps median "
          f"{fes['median']:g} ({fes['p10']:g}–{fes['p90']:g}), steps flown to converge median "
          f"{rsc['median']:g} ({rsc['p10']:g}–{rsc['p90']:g}), {summary['seeds_converged']}/{args.seeds} "
          f"converged.\n")
    print("| loop | Q-updates | seconds (median) | Q-updates/s | runs |")
    print("|---|---:|---:|---:|---:|")
    print(f"| uavq `run_seeds`, numpy lockstep over {args.seeds} seeds | {n_steps:,} | {t_rep:.3f} | "
          f"{n_steps / t_rep:,.0f} | {args.repeat} |")
    try:
        import gymnasium
    except ImportError:
        print("\nGymnasium is not installed (`pip install gymnasium`): FrozenLake baseline skipped.\n")
        gymnasium = None
    if gymnasium is not None:
        base = [frozenlake_q_learning(n_steps, DEFAULT_EPSILON, seed=i) for i in range(args.baseline_repeat)]
        t_base = statistics.median(b[0] for b in base)
        print(f"| Gymnasium {gymnasium.__version__} FrozenLake-v1 5x5 no holes, not slippery, scalar loop | "
              f"{n_steps:,} | {t_base:.3f} | {n_steps / t_base:,.0f} | {args.baseline_repeat} |")
        print(f"\n**reproduce is {t_base / t_rep:.1f}× faster** than the Gymnasium tabular loop for the same "
              f"number of Q-updates (ratio of medians, same run).\n")

    t_tune = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        before, after = compare(ControllerConfig())
        t_tune.append(time.perf_counter() - t0)
    print(f"`uavq tune` core (two 10 s step responses at 20 Hz, no PNG): {statistics.median(t_tune) * 1000:.1f} ms "
          f"median of {args.repeat}; P-only overshoot {before.overshoot_m:.3f} m, PD overshoot "
          f"{after.overshoot_m:.3f} m.\n")


if __name__ == "__main__":
    main()
