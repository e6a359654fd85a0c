"""``uavq check`` and ``uavq rebuild`` of a long session (issue 18): a 10x10 room trained for 100,000 steps,
checked and rebuilt by the real CLI in subprocesses, their wall time and peak memory (the child's
``ru_maxrss``) against reading the journal once and against a Python that only imports the same module,
measured in the same run. Prints a markdown section.

The session is trained here, by the real trainer, in a folder under /dev/shm when there is one (the
steps are the same on any disk; a tmpfs fsync costs nothing, so 100,000 steps take about a minute of
CPU rather than two of fsyncs), then checked and rebuilt where it lies: the time measured is the reading
and the replay, not the disk.
"""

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

from uavq_cli.backend import make_backend  # noqa: E402
from uavq_cli.config import SessionConfig  # noqa: E402
from uavq_cli.session import create_session, open_for_training  # noqa: E402
from uavq_cli.training import train  # noqa: E402

STEPS = 100_000
REPEATS = 5
TARGET_S, TARGET_MB = 4.0, 150.0


def med(xs):
    return statistics.median(xs)


def run(argv, env) -> tuple[float, float]:
    """(wall s, peak resident MB) of a child process."""
    t = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    err = proc.stderr.read().decode()
    proc.stderr.close()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}): {err}")
    return wall, usage.ru_maxrss / 1024


def read_once(path: Path) -> float:
    t = time.perf_counter()
    with open(path, "rb") as fh:
        while fh.read(1 << 20):
            pass
    return time.perf_counter() - t


def main() -> None:
    base = "/dev/shm" if os.path.isdir("/dev/shm") else None
    tmp = Path(tempfile.mkdtemp(prefix="uavq-bench-integrity-", dir=base))
    try:
        cfg = SessionConfig.model_validate({"grid": {"width": 10, "height": 10, "goal": [10, 10]}})
        create_session(tmp, "big", cfg)
        t = time.perf_counter()
        s = open_for_training(tmp, "big")
        try:
            result = train(s, make_backend(s.config), episodes=10**9, max_steps=STEPS)
        finally:
            s.close()
        train_s = time.perf_counter() - t
        assert result.steps == STEPS
        journal = tmp / "big" / "journal.jsonl"
        size_mb = journal.stat().st_size / 1e6
        env = dict(os.environ, UAVQ_SESSIONS_DIR=str(tmp))
        uavq = [sys.executable, "-m", "uavq_cli.cli"]
        reads, checks, rebuilds, bare = [], [], [], []
        for i in range(REPEATS):  # interleaved: a burst of load on the machine hits every measure alike
            reads.append(read_once(journal))
            bare.append(run([sys.executable, "-c", "import uavq_cli.integrity"], env))
            checks.append(run(uavq + ["check", "big"], env))
            shutil.copytree(tmp / "big", tmp / f"copy{i}")
            rebuilds.append(run(uavq + ["rebuild", f"copy{i}"], env))
            shutil.rmtree(tmp / f"copy{i}")
        subprocess.run(uavq + ["check", "big"], env=env, check=True, stdout=subprocess.DEVNULL)
        read_s = med(reads)
        bare_s, bare_mb = med(w for w, _ in bare), med(m for _, m in bare)
        rows = []
        for what, runs in (("`uavq check`", checks), ("`uavq rebuild` (of a copy)", rebuilds)):
            wall, mb = med(w for w, _ in runs), med(m for _, m in runs)
            ok = "yes" if wall <= TARGET_S and mb <= TARGET_MB else "**no**"
            rows.append(f"| {what} | {wall:.2f} s | {mb:.0f} MB | {wall / read_s:,.0f}× the read, "
                        f"{wall - bare_s:.2f} s past the import | ≤ {TARGET_S:g} s, ≤ {TARGET_MB:g} MB: {ok} |")
        print("## Check and rebuild of a 100,000-step session (bench/bench_integrity.py)\n")
        print(f"Command: `python bench/bench_integrity.py` (run by `make bench`). A 10x10 session trained by the real "
              f"trainer for {STEPS:,} steps ({train_s:.0f} s here, on {'tmpfs' if base else 'the temp folder'}); "
              f"its journal is {size_mb:.1f} MB.\n")
        print("| command | wall (median) | peak memory (median) | against the baselines | target |")
        print("|---|---|---|---|---|")
        print("\n".join(rows))
        print(f"\nBaselines, same run: reading the journal once in 1 MiB blocks {read_s * 1000:.0f} ms (from the page "
              f"cache); a Python that only imports `uavq_cli.integrity` {bare_s:.2f} s and {bare_mb:.0f} MB. "
              f"{REPEATS} interleaved repeats; peak memory is the child's `ru_maxrss`. Before the streaming check the same "
              "check took 8.7 s and 742 MB (every record held in memory; the generator rebuilt per step).\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
