"""Train one episode on a real autopilot (ArduCopter or PX4 SITL) through a link that loses a random
fraction of the MAVLink messages each way, and say how it went: the issue-29 measurement.

Each run boots a fresh SITL vehicle, puts the tests' lossy relay (tests/relay.py: whole frames dropped at
random from a seeded generator, both ways) between it and uavq, and runs the real CLI: `uavq init`, then
`uavq train-episode -n 1` — once more if the first try fails (one retry allowed: a lab runs the command
again). Printed: one markdown row per firmware and loss, with the outcome of each try, the frames dropped
and passed, the steps committed and the wall time; and whether the vehicle ended disarmed (its own link).

Needs UAVQ_ARDUCOPTER_SITL / UAVQ_PX4_SITL as the tests do. Usage:
    python bench/lossy_link.py [--firmwares ardupilot,px4] [--losses 0.02,0.10,0.30] [--seed 29]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from relay import Relay  # noqa: E402
from sitl import Autopilot, take_flying_slot  # noqa: E402

UAVQ = str(Path(sys.executable).parent / "uavq")
FENCE_MARGIN_M = {"ardupilot": "0.5", "px4": "1.0"}  # as tests/sitl.py gives each firmware's rooms


def one(firmware: str, loss: float, seed: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="uavq-lossy-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, UAVQ_SESSIONS_DIR=str(tmp / "sessions"))
        env.pop("COLUMNS", None)
        ap = Autopilot(firmware, tmp)
        relay = None
        row = {"firmware": firmware, "loss": loss, "seed": seed, "tries": []}
        try:
            ap.start()
            port = int(ap.url.rsplit(":", 1)[1])
            relay = Relay.tcp(port) if ap.url.startswith("tcp:") else Relay.udp(port)
            stats = relay.random_loss(loss, seed)
            run = lambda *a: subprocess.run([UAVQ, *a], env=env, capture_output=True, text=True, timeout=600)  # noqa: E731
            r = run("init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", relay.url)
            assert r.returncode == 0, r.stderr
            r = run("set", "s", "--fence-margin", FENCE_MARGIN_M[firmware])
            assert r.returncode == 0, r.stderr
            t0 = time.monotonic()
            for attempt in range(2):
                t = time.monotonic()
                r = run("train-episode", "s", "-n", "1", "--quiet")
                err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
                row["tries"].append({"exit": r.returncode, "s": round(time.monotonic() - t, 1),
                                     "error": err[0] if err else None})
                if r.returncode == 0:
                    break
            row["wall_s"] = round(time.monotonic() - t0, 1)
            r = run("status", "s", "--json")
            status = json.loads(r.stdout) if r.returncode == 0 else {}
            row["steps"] = sum(status.get("episode_steps", []))
            row["episodes"] = status.get("episodes_completed")
            row["dropped"], row["passed"] = stats.dropped, stats.passed
            relay.close()
            relay = None
            link = ap.aux()
            try:
                row["disarmed"] = link.wait_disarmed(60.0)
            finally:
                link.close()
        finally:
            if relay is not None:
                relay.close()
            ap.release()
        return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--firmwares", default="ardupilot,px4")
    p.add_argument("--losses", default="0.02,0.10,0.30")
    p.add_argument("--seed", type=int, default=29)
    a = p.parse_args()
    slot = take_flying_slot(wait=True)
    print("| firmware | loss | seed | tries (exit, s) | frames dropped / passed | steps | episodes | disarmed |")
    print("|---|---|---|---|---|---|---|---|")
    for fw in a.firmwares.split(","):
        for i, loss in enumerate(float(x) for x in a.losses.split(",")):
            row = one(fw, loss, a.seed + i)  # each run its own seed: a repeated loss is another draw
            tries = "; ".join(f"{t['exit']}, {t['s']} s" + (f" ({t['error']})" if t["error"] else "") for t in row["tries"])
            print(f"| {fw} | {loss:.0%} | {a.seed + i} | {tries} | {row.get('dropped')} / {row.get('passed')} | {row.get('steps')} | "
                  f"{row.get('episodes')} | {row.get('disarmed')} |", flush=True)
    os.close(slot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
