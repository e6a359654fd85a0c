"""Run every bench/bench_*.py and write their markdown sections into one file (docs/benchmarks.md).

Each script prints a markdown section on stdout. Usage: python bench/run.py docs/benchmarks.md
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/benchmarks.md")
    parts = [
        "# uavq benchmarks\n",
        f"Written by `make bench` on {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
        f"Python {platform.python_version()}, {os.cpu_count()} cores, {platform.machine()}. "
        "The machines are shared and noisy: every number is a median of repeats, and every target is a ratio "
        "against a baseline measured in the same run.\n",
    ]
    failed = []
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"running {script.name} ...", file=sys.stderr, flush=True)
        proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
        sys.stderr.write(proc.stderr)
        if proc.returncode != 0:
            failed.append(script.name)
            parts.append(f"## {script.name}\n\nFAILED (exit {proc.returncode}).\n")
        else:
            parts.append(proc.stdout)
    out.write_text("\n".join(parts))
    print(f"wrote {out}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
