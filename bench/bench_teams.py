"""Teams (docs/teams.md): the compute of a committed learning step with 4 vehicles sharing the room against
one vehicle's, on the simulator (the paper's algorithm, 5x5), every step journalled and fsynced. CPU seconds
(``time.process_time``: the fsync waits are the disk's, not compute) over the whole run, open to close, per
committed step; rounds of both interleaved, the target on the median of the per-round ratios."""

from __future__ import annotations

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


def cpu_per_step_s(root: Path, vehicles: int, steps: int = STEPS) -> tuple[float, float]:
    """CPU seconds per committed learning step, and per flown move (a team's flights back to its starts,
    journalled, counted too)."""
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
    return cpu / result.steps, cpu / moves


def main() -> None:
    one, four = [], []
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        for _ in range(ROUNDS):
            one.append(cpu_per_step_s(root, 1))
            four.append(cpu_per_step_s(root, 4))
    ratio = statistics.median(f[0] / o[0] for f, o in zip(four, one))
    per_move = statistics.median(f[1] / o[1] for f, o in zip(four, one))
    print("## Teams: compute per step, 4 vehicles against 1\n")
    print("| measure | value | baseline | ratio | target |")
    print("|---|---|---|---|---|")
    print(f"| CPU per committed step, 4 vehicles, 5x5, {STEPS:,}-step runs, µs | "
          f"{statistics.median(f[0] for f in four) * 1e6:,.0f} | "
          f"1 vehicle: {statistics.median(o[0] for o in one) * 1e6:,.0f} µs | {ratio:.2f} | ≤ {TARGET} |")
    print(f"| CPU per journalled move (steps and a team's flights back), µs | "
          f"{statistics.median(f[1] for f in four) * 1e6:,.0f} | "
          f"1 vehicle: {statistics.median(o[1] for o in one) * 1e6:,.0f} µs | {per_move:.2f} | — |")
    print(f"\nMedian of {ROUNDS} interleaved rounds. {'Met' if ratio <= TARGET else 'NOT met'}. A team's vehicle flies "
          f"back to its start cell by cell, each move journalled (docs/teams.md), where one vehicle flies straight "
          f"back unjournalled: the second row is the cost per journalled move.\n")


if __name__ == "__main__":
    main()
