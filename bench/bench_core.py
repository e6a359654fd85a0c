"""Core benchmarks for issue 2: durable training vs the machine's own append+fsync limit, a simulated
move's CPU cost, step cost on a 1000x1000 grid vs 5x5, and `uavq status` start-up vs importing its
dependencies. Prints a markdown section."""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from uavq_cli.config import SessionConfig  # noqa: E402
from uavq_cli.pid import PID  # noqa: E402
from uavq_cli.session import create_session, open_for_training  # noqa: E402
from uavq_cli.sim import KinematicSim, SimBackend, fly_sim_move  # noqa: E402
from uavq_cli.training import train  # noqa: E402

REPEATS = 5
SIZE_ROUNDS, SIZE_STEPS = 3, 20_000  # 1000x1000 vs 5x5: long enough that a step's own cost shows
ROUNDS = 9  # fsync latency on a shared VM disk swings by 2x between runs: ratios are taken per round


def med(xs):
    return statistics.median(xs)


def fsync_append_rate(directory: Path, n: int = 400) -> float:
    """The machine's limit: appends of one ~100-byte line + fsync per second."""
    path = directory / "fsync-probe"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    line = b"x" * 99 + b"\n"
    t = time.perf_counter()
    for _ in range(n):
        os.write(fd, line)
        os.fsync(fd)
    dt = time.perf_counter() - t
    os.close(fd)
    path.unlink()
    return n / dt


def durable_training_rate(root: Path, steps: int = 3000, grid=(5, 5)) -> float:
    """Committed (fsynced) training steps per second on the simulator: ``steps`` over the whole time it
    took to open the session, train them (take-off, every move, every episode end and flight back to
    the start, the periodic snapshots, the final one) and close it."""
    name = f"bench-{grid[0]}x{grid[1]}"
    cfg = SessionConfig.model_validate({"grid": {"width": grid[0], "height": grid[1], "goal": grid}})
    create_session(root, name, cfg, force=True)
    t = time.perf_counter()
    s = open_for_training(root, name)
    try:
        be = SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed)
        result = train(s, be, episodes=10**9, max_steps=steps)
    finally:
        s.close()
    elapsed = time.perf_counter() - t
    shutil.rmtree(root / name)
    assert result.steps == steps
    return steps / elapsed


def move_cpu_us(n: int = 2000) -> float:
    """CPU per simulated one-cell move from rest (the PID, the move controller and the lag), µs."""
    cfg = SessionConfig()
    sim = KinematicSim(cfg.sim.tau_s)
    pid = PID(cfg.controller.kp, cfg.controller.ki, cfg.controller.kd, cfg.controller.max_speed_mps)
    t = time.process_time()
    for i in range(n):
        sim.x = sim.y = sim.vx = sim.vy = 0.0
        fly_sim_move(sim, pid, (1.0, 0.0), cfg.controller)
    return (time.process_time() - t) / n * 1e6


def wall(cmd, env=None) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    return time.perf_counter() - t


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="uavq-bench-", dir=ROOT / "sessions"))
    try:
        fs, tr5, tr1000 = [], [], []
        for _ in range(ROUNDS):  # interleaved rounds, so drift on a shared machine hits all three alike
            fs.append(fsync_append_rate(tmp))
            tr5.append(durable_training_rate(tmp, grid=(5, 5)))
            fs[-1] = med([fs[-1], fsync_append_rate(tmp)])  # the probe brackets the training
        big5, tr1000 = [], []
        for _ in range(SIZE_ROUNDS):  # long runs: opening and snapshotting a 32 MB table are part of the cost
            big5.append(durable_training_rate(tmp, steps=SIZE_STEPS, grid=(5, 5)))
            tr1000.append(durable_training_rate(tmp, steps=SIZE_STEPS, grid=(1000, 1000)))
        fsync_rate, rate5, rate1000 = med(fs), med(tr5), med(tr1000)
        durable_ratio = med([t / f for t, f in zip(tr5, fs)])   # per-round ratios, then their median
        size_ratio = med([a / b for a, b in zip(big5, tr1000)])
        moves, syncs = [], []
        for _ in range(REPEATS):  # interleaved too: a burst of load on the machine hits both alike
            moves.append(move_cpu_us())
            syncs.append(1e6 / fsync_append_rate(tmp))
        move_us, sync_us = med(moves), med(syncs)

        env = dict(os.environ, UAVQ_SESSIONS_DIR=str(tmp))
        uavq = [sys.executable, "-m", "uavq_cli.cli"]
        subprocess.run(uavq + ["init", "st"], check=True, env=env, stdout=subprocess.DEVNULL)
        subprocess.run(uavq + ["train-episode", "st", "-n", "40", "--quiet"], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        imp, st = [], []
        for _ in range(11):
            imp.append(wall([sys.executable, "-c", "import typer, rich, pydantic, numpy"]))
            st.append(wall(uavq + ["status", "st"], env=env))
        imp_s, st_s = med(imp), med(st)
        probe = ("import sys; sys.argv = ['uavq', 'status', 'st']\nfrom uavq_cli.cli import app\ntry:\n    app()\n"
                 "except SystemExit:\n    pass\nprint(' '.join(m for m in ('pymavlink', 'matplotlib', 'pydantic.main', "
                 "'rich.table') if m in sys.modules) or 'none', file=sys.stderr)")
        loaded = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                                check=True).stderr.strip().splitlines()[-1]

        print("## Core: durable training, move cost, grid size, start-up\n")
        print("Command: `python bench/bench_core.py` (run by `make bench`). Sessions live on the same file "
              "system as `sessions/`.\n")
        print("| measure | value | baseline (same run) | ratio | target |")
        print("|---|---|---|---|---|")
        print(f"| durable training on the simulator, 5x5, steps/s (every step fsynced) | {rate5:,.0f} | "
              f"append+fsync of one line: {fsync_rate:,.0f}/s | {durable_ratio:.2f} | ≥ 0.5 |")
        print(f"| durable training, 1000x1000 grid, {SIZE_STEPS:,}-step runs, steps/s | {rate1000:,.0f} | 5x5, same runs: "
              f"{med(big5):,.0f}/s | "
              f"step cost ×{size_ratio:.2f} | ≤ 2 |")
        print(f"| CPU per simulated 1-cell move (PID + MoveController + KinematicSim), µs | {move_us:.0f} | one "
              f"append+fsync: {sync_us:.0f} µs | {move_us / sync_us:.2f} | well under 1000 µs |")
        print(f"| `uavq status` wall time, ms | {st_s * 1000:.0f} | `python -c \"import typer, rich, pydantic, "
              f"numpy\"`: {imp_s * 1000:.0f} ms | {st_s / imp_s:.2f} | ≤ 1.5 |")
        print(f"\nHeavy modules loaded by `uavq status`: **{loaded}** (pymavlink comes with the MAVLink backend, "
              "matplotlib with `plot`/`tune`; pydantic's model machinery only when a config must be validated).")
        print(f"\nTraining and fsync: {ROUNDS} interleaved rounds; each ratio is the median of the rounds' own "
              f"ratios (per round: {', '.join(f'{t / f:.2f}' for t, f in zip(tr5, fs))}), the rates are medians. "
              "A training rate is 3000 steps over the whole time they took: opening the session, every move, "
              "Q update, journal append and fsync, every episode end and flight back to the start, the periodic "
              "snapshots and the final one, closing. Move CPU: medians of "
              f"{REPEATS} interleaved runs of 2000 moves each; status: 11 interleaved runs.\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
