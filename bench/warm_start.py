"""Warm start measured (issue 8): flown moves to convergence for a session started from a simulator session
(`uavq init --from-session`) against one started from zero, both flown on the simulator with wind, gusts
and position noise. Every number comes from real `uavq` commands (printed), run in a temporary sessions root.

Usage: python bench/warm_start.py [--seeds 10]   (a few minutes; not part of make bench)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
UAVQ = [sys.executable, "-m", "uavq_cli.cli"]
ROOMS = {"5x5": [], "10x10": ["--grid", "10x10"]}
LEARN = ["--planning", "sweep", "--epsilon", "0.1"]
WEATHER = ["--wind", "0.15,-0.1", "--gust", "0.1", "--noise", "0.02"]  # stronger wind pushes the PD (Ki 0) out of d
TRAIN = ["--until-converged", "--patience", "10", "--quiet"]


def uavq(env, *args) -> str:
    return subprocess.run(UAVQ + [str(a) for a in args], env=env, check=True, capture_output=True, text=True,
                          cwd=ROOT).stdout


def moves_to_converge(env, name) -> tuple[int, int, float]:
    """(flown moves through the episode from which the policy stays optimal, all flown moves, their flight s)."""
    d = json.loads(uavq(env, "status", name, "--json"))
    conv = d["converged_at_episode"]
    return sum(d["episode_steps"][:conv]), d["total_steps"], sum(d["episode_flight_time_s"][:conv])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    print("| room | start | sessions | flown moves to converge, median (p10–p90) | flight to converge, min "
          "(median) | commands |")
    print("|---|---|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory(prefix="uavq-warm-") as tmp:
        env = dict(os.environ, UAVQ_SESSIONS_DIR=tmp)
        for room, room_args in ROOMS.items():
            uavq(env, "init", "simroom", *room_args, *LEARN, "--seed", 1000, "--force")
            uavq(env, "train-episode", "simroom", *TRAIN, "-n", 1000)
            src = moves_to_converge(env, "simroom")
            rows = {"from zero": [], "warm (--from-session simroom)": []}
            for seed in range(args.seeds):
                common = [*room_args, *LEARN, *WEATHER, "--seed", seed, "--force"]
                uavq(env, "init", "cold", *common)
                uavq(env, "init", "warm", *common, "--from-session", "simroom")
                for label, name in (("from zero", "cold"), ("warm (--from-session simroom)", "warm")):
                    uavq(env, "train-episode", name, *TRAIN, "-n", 1000)
                    moves, total, flight_s = moves_to_converge(env, name)
                    rows[label].append((moves, flight_s))
            cmd = {"from zero": f"`uavq init cold {' '.join(map(str, room_args + LEARN + WEATHER))} --seed S`",
                   "warm (--from-session simroom)": "the same with `--from-session simroom`"}
            for label, vals in rows.items():
                m = np.array([v[0] for v in vals], dtype=float)
                f = statistics.median(v[1] for v in vals) / 60
                p10, med, p90 = np.percentile(m, [10, 50, 90])
                print(f"| {room} | {label} | {len(vals)} | {med:.0f} ({p10:.0f}–{p90:.0f}) | {f:.1f} | {cmd[label]}, "
                      f"then `uavq train-episode NAME {' '.join(TRAIN)}` |", flush=True)
            print(f"| {room} | the simulator session it copies (no wind) | 1 | {src[0]} | — | `uavq init simroom "
                  f"{' '.join(map(str, room_args + LEARN))} --seed 1000` |", flush=True)


if __name__ == "__main__":
    main()
