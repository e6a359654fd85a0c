"""Issue 20's measurements: over 300 seeds, rmax (the recommended mode) against today's best mode, sweep N = 0,
at ε 0, 0.1 and 0.5 in the 5x5 room, the 10x10 room and the walled 8x6 room; each row is exactly
`uavq reproduce --planning MODE --epsilon E --seeds 300 --episodes EP --json` (run_seeds + summarize, the same
code). Prints markdown rows: seeds converged, flown moves to converge, moves to proof, the moves
`train-episode --until-converged` flies (the proof rule or --patience 10), batteries, compute per flown step."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uavq_cli.analysis.reproduce import run_seeds, summarize  # noqa: E402
from uavq_cli.config import SessionConfig  # noqa: E402

WALLED8 = {"width": 8, "height": 6, "goal": (8, 1),
           "obstacles": [(3, 3), (3, 4), (3, 5), (3, 6), (5, 1), (5, 2), (5, 3), (5, 4)]}
ROOMS = [("5x5", {}, 50), ("10x10", {"width": 10, "height": 10, "goal": (10, 10)}, 40),
         ("8x6 walled", WALLED8, 50)]
MODES = [("rmax", 0), ("sweep", 0)]


def fmt(p) -> str:
    if p["median"] is None:
        return "—"
    return f"{p['median']:g} ({p['p10']:g}–{p['p90']:g})"


def main(seeds: int = 300) -> None:
    only = sys.argv[1:] or None
    print("| room | ε | planning | seeds converged | flown moves to converge, median (p10–p90) | moves to proof "
          "(seeds) | moves until --until-converged stops, median (p10–p90) (seeds) | batteries to stop, median "
          "(p90) | compute ms per flown step | s |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, room, episodes in ROOMS:
        if only and name not in only:
            continue
        grid = SessionConfig.model_validate({"grid": room}).grid.to_grid()
        for eps in (0.0, 0.1, 0.5):
            for mode, n in MODES:
                t = time.perf_counter()
                d = summarize(run_seeds(grid, range(seeds), episodes=episodes, epsilon=eps, planning=mode,
                                        planning_steps=n))
                uc = d["until_converged"]
                label = "rmax" if mode == "rmax" else f"sweep N={n}"
                print(f"| {name} | {eps:g} | {label} | {d['seeds_converged']}/{seeds} | {fmt(d['real_steps_to_converge'])} | "
                      f"{fmt(d['moves_to_proof'])} ({d['seeds_proved']}) | {fmt(uc['moves'])} ({uc['seeds_stopped']}) | "
                      f"{uc['batteries']['median']:g} ({uc['batteries']['p90']:g}) | "
                      f"{d['planning']['compute_ms_per_flown_step']:.3f} | {time.perf_counter() - t:.0f} |", flush=True)


if __name__ == "__main__":
    main()
