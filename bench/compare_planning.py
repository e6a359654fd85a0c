"""The planning comparison of docs/planning.md: `uavq reproduce --json` for every room, mode and ε, in one run.

Each row is one real `uavq reproduce` command (printed beside it); the paper's algorithm (`--planning none`)
runs in the same invocation of this script, so every ratio is against a baseline measured in the same run.
Prints the markdown tables on stdout and writes the raw JSON of every run to the path given (optional).

Usage: python bench/compare_planning.py [raw.json]   (about 15 minutes on one core; not part of make bench)
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
UAVQ = [sys.executable, "-m", "uavq_cli.cli"]
WALL = ["--obstacle", "4,1", "--obstacle", "4,2", "--obstacle", "4,3", "--obstacle", "4,4", "--obstacle", "4,5"]
ROOMS = {  # name: (room options, seeds and episodes for none, for planning)
    "5x5 (the paper's room)": ([], (1000, 100), (300, 50)),
    "10x10": (["--grid", "10x10", "--goal", "10,10"], (200, 300), (100, 40)),
    "7x7 with a wall (4,1)–(4,5), goal 7,1": (["--grid", "7x7", "--goal", "7,1", *WALL], (200, 300), (200, 40)),
}
MODES = [("none", None), ("dyna", 10), ("dyna", 50), ("dyna", 200), ("sweep", 5), ("sweep", 20), ("sweep", 0)]
EPSILONS = {"0.5": ["--epsilon", "0.5"], "0.1": ["--epsilon", "0.1"]}
EXTRA_EPSILONS = {"0.05": ["--epsilon", "0.05"], "0.2": ["--epsilon", "0.2"],
                  "0.5×0.7^(e−1) ≥ 0.05": ["--epsilon", "0.5", "--epsilon-decay", "0.7", "--epsilon-min", "0.05"]}
BATTERY_MOVES = 110


def run(args: list[str]) -> tuple[dict, float]:
    t = time.perf_counter()
    out = subprocess.run(UAVQ + ["reproduce", *args, "--json"], check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout), time.perf_counter() - t


def fmt(v) -> str:
    if v is None:
        return "—"
    return f"{v:.0f}" if float(v).is_integer() else f"{v:.1f}"


def main() -> None:
    raw = []
    print("| room | ε | planning | command (`uavq reproduce ...`) | seeds converged | episodes to converge, median (p90) "
          "| flown moves to converge, median (p10–p90) | × fewer than none | batteries (110 moves), median (p90) "
          "| planning compute per flown step, ms | wall s |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for room, (room_args, base_size, plan_size) in ROOMS.items():
        eps_sets = dict(EPSILONS)
        if not room.startswith("7x7"):
            eps_sets.update(EXTRA_EPSILONS)
        base = None
        for eps_name, eps_args in eps_sets.items():
            modes = MODES if eps_name in EPSILONS else [("sweep", 0)]
            for mode, n in modes:
                seeds, episodes = base_size if mode == "none" else plan_size
                args = [*room_args, *eps_args, "--seeds", str(seeds), "--episodes", str(episodes)]
                if mode != "none":
                    args += ["--planning", mode, "--planning-steps", str(n)]
                d, wall = run(args)
                raw.append({"room": room, "epsilon": eps_name, "args": args, "summary": d, "wall_s": wall})
                rs, ep, bat = d["real_steps_to_converge"], d["episodes_to_converge"], d["batteries_to_converge"]
                if mode == "none" and eps_name == "0.5":
                    base = rs["median"]
                ratio = f"{base / rs['median']:.1f}×" if base and rs["median"] else "—"
                label = "none" if mode == "none" else f"{mode} N={n}"
                print(f"| {room} | {eps_name} | {label} | `{' '.join(args)}` | {d['seeds_converged']}/{d['seeds']} | "
                      f"{fmt(ep['median'])} ({fmt(ep['p90'])}) | {fmt(rs['median'])} ({fmt(rs['p10'])}–{fmt(rs['p90'])}) | "
                      f"{ratio} | {fmt(bat['median'])} ({fmt(bat['p90'])}) | "
                      f"{d['planning']['compute_ms_per_flown_step']:.3f} | {wall:.0f} |", flush=True)
    if len(sys.argv) > 1:
        Path(sys.argv[1]).write_text(json.dumps(raw, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
