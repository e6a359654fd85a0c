"""The bench's ratios for two trees in one run: a refactor's "every ratio at least as good as before",
measured the only way a shared, noisy machine allows, with both trees interleaved round by round.

Each tree is a plain copy of a git revision (``git archive REV | tar -x -C DIR``), measured by its *own*
bench functions in a child process whose ``sys.path`` starts at that tree, so neither tree's code can
measure the other. The measures are the ones bench_core, bench_analysis and bench_rooms3d report:

- ``reproduce``: ``run_seeds`` over the paper's 5x5 (1000 seeds x 100 episodes), seconds (median of 3
  runs in one process). The bench's
  "reproduce vs Gymnasium" divides the same Gymnasium loop by it, so the two trees' ratio is the ratio
  of these times.
- ``rooms``: ``reproduce`` time per Q-update, 4x4x3 over 8x6 (bench_rooms3d's ratio; median of 3 pairs);
- ``step3d``: durable training's per-step cost, 4x4x3 over 8x6 (1500-step runs);
- ``size``: durable training's step cost, 1000x1000 over 5x5 (20,000-step runs);
- ``durable``: durable training's 5x5 steps per second over the machine's append+fsync rate (higher is
  better: the table gives its inverse, so that below 1 is better there as everywhere);
- ``move``: CPU per simulated one-cell move, µs (median of 3 runs of 2000 moves);
- ``status``: ``uavq status`` wall time over ``python -c "import typer, rich, pydantic, numpy"``, as
  ``make bench`` measures it: under PYTHONDONTWRITEBYTECODE (set on these machines) the tree's own modules
  are compiled from source on every run, while the baseline's site-packages come with bytecode;
- ``status-pyc``: the same on a copy of the tree whose bytecode was compiled once, as any Python that may
  write its ``__pycache__`` runs it from the second time on.

Usage: python bench/ab_trees.py OLD_DIR NEW_DIR [--rounds 5] [--measures reproduce,rooms,...] [--labels A,B]
(``make bench-ab OLD=REV`` archives REV and HEAD and writes docs/benchmarks-ab.md.) Prints a markdown
section: each tree's median and the median of the per-round new/old ratios (below 1: the new tree is better).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MEASURES = ("reproduce", "rooms", "step3d", "size", "durable", "move", "status", "status-pyc")

CHILD = r'''
import json, os, shutil, statistics, subprocess, sys, tempfile, time
from pathlib import Path
tree, measure = Path(sys.argv[1]), sys.argv[2]
sys.path[:0] = [str(tree), str(tree / "bench")]
out = {}
if measure == "reproduce":
    from uavq_cli.analysis.reproduce import run_seeds
    from uavq_cli.config import SessionConfig
    grid = SessionConfig().grid.to_grid()
    times = []
    for _ in range(3):
        t = time.perf_counter()
        run_seeds(grid, range(1000), episodes=100)
        times.append(time.perf_counter() - t)
    out["value"] = statistics.median(times)
elif measure == "rooms":
    import bench_rooms3d as b
    ratios = []
    for _ in range(3):
        r2, _ = b.reproduce_rate(b.ROOM_2D, 1000, 100)
        r3, _ = b.reproduce_rate(b.ROOM_3D, 1000, 100)
        ratios.append(r2 / r3)
    out["value"] = statistics.median(ratios)
elif measure in ("step3d", "size"):
    tmp = Path(tempfile.mkdtemp(prefix="uavq-ab-", dir=tree / "sessions"))
    try:
        if measure == "step3d":
            import bench_rooms3d as b
            c2 = b.step_cost_ms(tmp, b.ROOM_2D, 1500)
            c3 = b.step_cost_ms(tmp, b.ROOM_3D, 1500)
            out["value"] = c3 / c2
        else:
            import bench_core as b
            small = b.durable_training_rate(tmp, steps=20_000, grid=(5, 5))
            big = b.durable_training_rate(tmp, steps=20_000, grid=(1000, 1000))
            out["value"] = small / big
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
elif measure == "durable":
    import bench_core as b
    tmp = Path(tempfile.mkdtemp(prefix="uavq-ab-", dir=tree / "sessions"))
    try:
        f0 = b.fsync_append_rate(tmp)
        rate = b.durable_training_rate(tmp, steps=3000, grid=(5, 5))
        out["value"] = statistics.median([f0, b.fsync_append_rate(tmp)]) / rate  # fsync over training: lower is better
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
elif measure == "move":
    import bench_core as b
    out["value"] = statistics.median([b.move_cpu_us() for _ in range(3)])
elif measure == "status":
    tmp = Path(tempfile.mkdtemp(prefix="uavq-ab-", dir=tree / "sessions"))
    env = dict(os.environ, UAVQ_SESSIONS_DIR=str(tmp), PYTHONPATH=str(tree))
    uavq = [sys.executable, "-m", "uavq_cli.cli"]
    run = lambda cmd: subprocess.run(cmd, check=True, env=env, cwd=tree, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
    try:
        run(uavq + ["init", "st"])
        run(uavq + ["train-episode", "st", "-n", "40", "--quiet"])
        imp, st = [], []
        for _ in range(11):
            t = time.perf_counter(); run([sys.executable, "-c", "import typer, rich, pydantic, numpy"])
            imp.append(time.perf_counter() - t)
            t = time.perf_counter(); run(uavq + ["status", "st"])
            st.append(time.perf_counter() - t)
        out["value"] = statistics.median(st) / statistics.median(imp)
        out["status_ms"] = statistics.median(st) * 1000
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
print(json.dumps(out))
'''


def measure(tree: Path, what: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", CHILD, str(tree), what], env=env, cwd=tree, capture_output=True,
                       text=True)
    if r.returncode != 0:
        raise SystemExit(f"{tree} {what}: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--measures", default=",".join(MEASURES))
    ap.add_argument("--labels", default="", help="names for the two trees in the table, e.g. two revisions")
    args = ap.parse_args()
    old, new = args.old.resolve(), args.new.resolve()
    for tree in (old, new):
        (tree / "sessions").mkdir(exist_ok=True)
    wanted = [m for m in args.measures.split(",") if m]
    compiled = {}
    if "status-pyc" in wanted:  # a copy with bytecode, so the plain trees stay without
        for tree in (old, new):
            copy = Path(tempfile.mkdtemp(prefix=f"{tree.name}-pyc-", dir=tree.parent))
            shutil.copytree(tree / "uavq_cli", copy / "uavq_cli")
            (copy / "sessions").mkdir()
            subprocess.run([sys.executable, "-m", "compileall", "-q", str(copy / "uavq_cli")], check=True)
            compiled[tree] = copy
    vals = {m: {"old": [], "new": []} for m in wanted}
    t0 = time.perf_counter()
    for i in range(args.rounds):  # interleaved, the order alternating, so drift hits both trees alike
        for m in wanted:
            order = (("old", old), ("new", new)) if i % 2 == 0 else (("new", new), ("old", old))
            for label, tree in order:
                if m == "status-pyc":
                    vals[m][label].append(measure(compiled[tree], "status")["value"])
                else:
                    vals[m][label].append(measure(tree, m)["value"])
        print(f"round {i + 1}/{args.rounds} done, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for copy in compiled.values():
        shutil.rmtree(copy)
    med = statistics.median
    names = args.labels.split(",") if args.labels else [old.name, new.name]
    print("## Two trees in one run (bench/ab_trees.py)\n")
    print(f"Written on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, Python {platform.python_version()}, "
          f"{os.cpu_count()} cores. Old: {names[0]}; new: {names[1]}. {args.rounds} rounds, each measuring both trees "
          "(the order alternating) with the tree's own bench functions; the last column is the median of the rounds' "
          "new/old ratios: below 1, the new tree is better. reproduce is seconds for 1000 seeds x 100 episodes on "
          "5x5 (the Gymnasium ratio's denominator); rooms, step3d, size and status are the bench's own ratios (3-D "
          "over 2-D reproduce per update, 3-D over 2-D durable step, 1000x1000 over 5x5 durable step, status over "
          "the import baseline; status-pyc with bytecode compiled once); durable is the append+fsync rate over the "
          "5x5 durable training rate (the bench's ratio inverted, so that lower is better here too); move is the "
          "CPU of one simulated move, µs.\n")
    print("| measure | old | new | new / old (median of rounds) | per round |")
    print("|---|---:|---:|---:|---|")
    for m in wanted:
        o, n = vals[m]["old"], vals[m]["new"]
        per = [b / a for a, b in zip(o, n)]
        print(f"| {m} | {med(o):.3f} | {med(n):.3f} | {med(per):.3f} | {', '.join(f'{x:.2f}' for x in per)} |")


if __name__ == "__main__":
    main()
