"""The Gymnasium environment's step cost (issue 22), against Gymnasium's FrozenLake in the same run.

- flight off (``flight="none"``: a move simply arrives, the tabular room alone) against ``FrozenLake-v1`` 5x5
  with no holes, not slippery: both made by ``gym.make`` (so with the same standard wrappers), both stepped
  with the same random actions, resetting at the end of each episode. Target: within 2x of FrozenLake.
- flight on the PID simulator (``flight="sim"``): CPU per move through the environment against a session's
  move on the same simulator (the learner's transition, then ``SimBackend.fly_move``, as ``train`` makes a
  move, without the agent's learning and the journal's fsync). Target: the same cost (the environment adds
  Gymnasium's standard wrappers and its info only).

Medians of interleaved repeats; a ratio is the median of each round's own ratio. Prints a markdown section.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import uavq_cli.env  # noqa: E402,F401
from uavq_cli.backend import make_backend  # noqa: E402
from uavq_cli.config import SessionConfig  # noqa: E402
from uavq_cli.learner import Learner  # noqa: E402

DESC = ["SFFFF", "FFFFF", "FFFFF", "FFFFF", "FFFFG"]


def steps_per_s(env, n: int, seed: int = 0) -> float:
    """Wall time per step of ``n`` random steps (episodes reset as they end), over the whole loop."""
    actions = np.random.default_rng(seed).integers(4, size=n).tolist()
    env.reset(seed=seed)
    t = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t) / n


def sim_move_cpu_s(n: int) -> tuple[float, float]:
    """CPU per move: through the environment on the simulator, and a session's move on the same simulator."""
    env = gym.make("uavq/Room-v0", grid="5x5", flight="sim", max_episode_steps=10**9)
    env.reset(seed=0)
    t = time.process_time()
    for i in range(n):
        env.step(3 if (i // 4) % 2 == 0 else 1)  # East four times, West four times: one-cell moves, none off the grid
    env_s = (time.process_time() - t) / n
    env.close()
    cfg = SessionConfig()
    learner = Learner.of(cfg)
    with make_backend(cfg) as b:
        b.begin((1, 1), None)
        actions = [3 if (i // 4) % 2 == 0 else 1 for i in range(n)]
        cell = (1, 1)
        t = time.process_time()
        for k, a in enumerate(actions):  # the room's move, then its flight: what train does to make a move
            cell, _, _ = learner.transition(cell, a)
            b.fly_move(cell, (1, k))
        session_s = (time.process_time() - t) / n
    return env_s, session_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=int, default=100000)
    ap.add_argument("--moves", type=int, default=400)
    args = ap.parse_args()
    lake = gym.make("FrozenLake-v1", desc=DESC, is_slippery=False)
    room = gym.make("uavq/Room-v0", grid="5x5", flight="none")
    lake_s, room_s, ratios, env_m, ses_m, move_ratios = [], [], [], [], [], []
    for r in range(args.rounds):
        a, b = steps_per_s(lake, args.steps, r), steps_per_s(room, args.steps, r)
        lake_s.append(a)
        room_s.append(b)
        ratios.append(b / a)
        e, s = sim_move_cpu_s(args.moves)
        env_m.append(e)
        ses_m.append(s)
        move_ratios.append(e / s)
    med = statistics.median
    print("## The Gymnasium environment (bench/bench_env.py)\n")
    print(f"Command: `python bench/bench_env.py --rounds {args.rounds} --steps {args.steps} --moves {args.moves}` "
          f"(run by `make bench`), Gymnasium {gym.__version__}. {args.rounds} interleaved rounds; each ratio is the "
          f"median of the rounds' own ratios.\n")
    print("| measure | uavq/Room-v0 | baseline (same run) | ratio | target |")
    print("|---|---:|---:|---:|---|")
    print(f"| step, flight off (`flight=\"none\"`), µs (wall, random actions, resets included) | {med(room_s) * 1e6:.1f} | "
          f"FrozenLake-v1 5x5, not slippery: {med(lake_s) * 1e6:.1f} | {med(ratios):.2f} | ≤ 2: "
          f"**{'yes' if med(ratios) <= 2 else 'no'}** |")
    print(f"| CPU per move on the PID simulator (`flight=\"sim\"`), µs | {med(env_m) * 1e6:.0f} | a session's move on "
          f"the same simulator (transition + SimBackend.fly_move): {med(ses_m) * 1e6:.0f} | {med(move_ratios):.2f} | ≈ 1 |")
    print(f"\nPer round: flight-off ratios {', '.join(f'{x:.2f}' for x in ratios)}; move ratios "
          f"{', '.join(f'{x:.2f}' for x in move_ratios)}.\n")


if __name__ == "__main__":
    main()
