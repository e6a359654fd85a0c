"""Teams (docs/teams.md): the compute of a committed learning step with 4 vehicles sharing the room against
one vehicle's, on the simulator (the paper's algorithm, 5x5), every step journalled and made durable: one
vehicle's each with its own fsync, a team's a round at a time, one fsync for the round's records (its group
commit, docs/session-format.md).

What is counted: all CPU (``time.process_time``, user and system: the fsync waits are the disk's, not
compute) of a training run, open to close, divided by the learning steps it committed. For the team that
includes each step's share of its rounds' planning (the draws, the reservations, the flight back's route)
and of the commits, and the team's flights back to the starts: a vehicle that reached the goal flies back
cell by cell, each move simulated and journalled (a ``return``), because that is what keeps it apart from
the others on the way; nothing is learned from those moves, but a team must fly them. For one vehicle it
includes its flight back after each episode too (one simulated reposition, not journalled). Nothing is left
out of either side. Rounds of both interleaved, the target on the median of the per-round ratios; a last,
instrumented pass of each says where the time goes (not used for the ratio)."""

from __future__ import annotations

import functools
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from uavq_cli.backend import make_backend  # noqa: E402
from uavq_cli.config import SessionConfig  # noqa: E402
from uavq_cli.session import create_session, open_for_training  # noqa: E402
from uavq_cli.training import train  # noqa: E402

STEPS = 2000
ROUNDS = 5
TARGET = 1.2


def cpu_per_step_s(root: Path, vehicles: int, steps: int = STEPS) -> tuple[float, float, int]:
    """CPU seconds per committed learning step, per journalled move (a team's flights back to its starts
    counted too), and the journalled moves."""
    data = {}
    if vehicles > 1:
        data["team"] = {"vehicles": vehicles, "starts": [[5, 1], [1, 5], [3, 3]][:vehicles - 1]}
    cfg = SessionConfig.model_validate(data)
    name = f"bench-{vehicles}"
    create_session(root, name, cfg, force=True)
    t = time.process_time()
    s = open_for_training(root, name)
    try:
        with make_backend(s.config) as be:
            result = train(s, be, episodes=10**9, max_steps=steps)
        moves = s.journal_records - 1  # (the header)
    finally:
        s.close()
    cpu = time.process_time() - t
    shutil.rmtree(root / name)
    return cpu / result.steps, cpu / moves, moves


# where the time goes: (label, module, attribute) wrapped for the instrumented pass, outermost first
PARTS = [("flights (simulated moves, a team's flights back and one vehicle's reposition)", "uavq_cli.sim",
          "SimBackend.fly_move"),
         ("", "uavq_cli.sim", "SimBackend.begin"),
         ("learning steps' commits (Q update, journal line; one vehicle's fsync)", "uavq_cli.training",
          "commit_flown_step"),
         ("flights back's commits (journal line)", "uavq_cli.session.core", "Session.commit_return"),
         ("a team's round fsync (one per round, for all its records)", "uavq_cli.storage", "Journal.end_group"),
         ("planning the rounds (draws, ε-greedy, reservations, the route back; one vehicle draws and chooses in the rest)", "uavq_cli.training", "plan_round")]


def breakdown(root: Path, vehicles: int) -> tuple[dict, float]:
    """CPU per learning step in each of :data:`PARTS` (µs), and in all, from one run with them wrapped."""
    import importlib

    acc: dict = {}
    undo = []
    for label, mod_name, attr in PARTS:
        mod = importlib.import_module(mod_name)
        owner, name = (getattr(mod, attr.split(".")[0]), attr.split(".")[1]) if "." in attr else (mod, attr)
        f = getattr(owner, name)
        key = label or PARTS[0][0]

        def timed(*a, _f=f, _key=key, **k):
            t = time.process_time()
            try:
                return _f(*a, **k)
            finally:
                acc[_key] = acc.get(_key, 0.0) + time.process_time() - t

        setattr(owner, name, functools.wraps(f)(timed))
        undo.append((owner, name, f))
    try:
        per_step, _, _ = cpu_per_step_s(root, vehicles)
    finally:
        for owner, name, f in undo:
            setattr(owner, name, f)
    steps = STEPS + (vehicles - 1 if vehicles > 1 else 0)  # (a team's last round may land up to N - 1 more)
    return {k: v / steps * 1e6 for k, v in acc.items()}, per_step * 1e6


def main() -> None:
    one, four = [], []
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        for _ in range(ROUNDS):
            one.append(cpu_per_step_s(root, 1))
            four.append(cpu_per_step_s(root, 4))
        split1, all1 = breakdown(root, 1)
        split4, all4 = breakdown(root, 4)
    ratio = statistics.median(f[0] / o[0] for f, o in zip(four, one))
    per_move = statistics.median(f[1] / o[1] for f, o in zip(four, one))
    moves_per_step = statistics.median(f[2] for f in four) / STEPS
    print("## Teams: compute per step, 4 vehicles against 1\n")
    print("| measure | value | baseline | ratio | target |")
    print("|---|---|---|---|---|")
    print(f"| CPU per committed step, 4 vehicles, 5x5, {STEPS:,}-step runs, µs | "
          f"{statistics.median(f[0] for f in four) * 1e6:,.0f} | "
          f"1 vehicle: {statistics.median(o[0] for o in one) * 1e6:,.0f} µs | {ratio:.2f} | ≤ {TARGET} |")
    print(f"| CPU per journalled move (steps and a team's flights back), µs | "
          f"{statistics.median(f[1] for f in four) * 1e6:,.0f} | "
          f"1 vehicle: {statistics.median(o[1] for o in one) * 1e6:,.0f} µs | {per_move:.2f} | — |")
    print(f"\nMedian of {ROUNDS} interleaved rounds. {'Met' if ratio <= TARGET else 'NOT met'}. Per-step compute is "
          f"all CPU of the run (user and system) over the learning steps committed: for the team its share of the "
          f"rounds' planning and commits and its flights back to the starts, which a team must fly cell by cell "
          f"and journal to keep its vehicles apart ({moves_per_step:.2f} journalled moves per learning step here), "
          f"where one vehicle flies straight back, simulated but not journalled (bench/bench_teams.py's docstring). "
          f"The second row is the cost per journalled move.\n")
    print("Where the time goes, µs per learning step (one instrumented run of each, after the rounds; the "
          "wrappers' own cost included):\n")
    print("| part | 1 vehicle | 4 vehicles |")
    print("|---|---:|---:|")
    for label, *_ in PARTS:
        if label:
            print(f"| {label} | {split1.get(label, 0.0):,.0f} | {split4.get(label, 0.0):,.0f} |")
    rest1, rest4 = all1 - sum(split1.values()), all4 - sum(split4.values())
    print(f"| the rest (the training loop, loading, snapshots) | {rest1:,.0f} | {rest4:,.0f} |")
    print(f"| all | {all1:,.0f} | {all4:,.0f} |\n")


if __name__ == "__main__":
    main()
