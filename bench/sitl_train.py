"""Train a session on a real autopilot (ArduCopter or PX4 SITL) from `uavq init` to a converged policy,
swapping the battery whenever the autopilot's own monitor says it is low, and write the transcript.

This is what a lab does between battery swaps, with the SITL process as the vehicle: each battery is a
fresh SITL process (a new battery on the same field); every command is the real `uavq` CLI. The
transcript (commands, their output, and a summary of moves, batteries and times) goes to the output
file, for docs/drone.md.

Needs UAVQ_ARDUCOPTER_SITL / UAVQ_PX4_SITL as the tests do. Usage:
    python bench/sitl_train.py ardupilot|px4 OUT.md [uavq init options...]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from sitl import Autopilot  # noqa: E402

UAVQ = str(Path(sys.executable).parent / "uavq")
MAX_BATTERIES = 60


def main() -> int:
    firmware, out = sys.argv[1], Path(sys.argv[2])
    init_opts = sys.argv[3:]
    log: list[str] = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="uavq-sitl-train-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, UAVQ_SESSIONS_DIR=str(tmp / "sessions"))
        env.pop("COLUMNS", None)
        ap = Autopilot(firmware, tmp)

        def run(*args: str, show: bool = True) -> subprocess.CompletedProcess:
            # one stream, as a terminal shows it: progress (stderr) and verdicts (stdout) in the order they came
            r = subprocess.run([UAVQ, *args], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT if show else subprocess.PIPE, text=True)
            if show:
                r.stderr = r.stdout
                log.append(f"$ uavq {' '.join(args)}")
                text = "\n".join(ln for ln in r.stdout.splitlines() if not ln.startswith("autopilot:"))
                log.append(text.rstrip())
            print(f"uavq {' '.join(args)} -> {r.returncode}", file=sys.stderr, flush=True)
            return r

        try:
            ap.start()
            url = ap.url
            run("init", "lab", "--backend", "mavlink", "--connect", url, *init_opts)
            run("preflight", "lab", "--wait")
            batteries, converged = 0, False
            while batteries < MAX_BATTERIES and not converged:
                batteries += 1
                r = run("train-episode", "lab", "--until-converged")  # a pipe: one line per episode
                if r.returncode == 0:
                    converged = "converged" in r.stdout + r.stderr
                    break
                if "swap the battery" not in r.stderr:
                    log.append(f"(stopped: not a battery swap, exit {r.returncode})")
                    break
                ap.stop()  # the battery swap: a fresh vehicle on the same field
                ap.start()
                log.append("# battery swapped (a fresh SITL process)")
            run("status", "lab")
            run("fly-policy", "lab")
            status = json.loads(run("status", "lab", "--json", show=False).stdout)
        finally:
            ap.release()
    wall_s = time.monotonic() - t_start
    summary = (f"{firmware}: {status['total_steps']} moves flown in {status['episodes_completed']} episodes, "
               f"{batteries} batteries, {status['total_flight_time_s']:.0f} s of vehicle flight time in the moves, "
               f"{wall_s / 60:.1f} min of wall time at {ap.speedup:g}x; converged: {converged}")
    print(summary, file=sys.stderr)
    out.write_text("```console\n" + "\n".join(log) + "\n```\n\n" + summary + "\n")
    return 0 if converged else 1


if __name__ == "__main__":
    sys.exit(main())
