"""The front door without the autopilot firmware: most users' machine.

Every SITL test (marked ``sitl``) must skip at once there, saying why and how to point uavq at a build, and
take nothing machine-wide on its way out: no flying slot, no instance number, no vehicle directory. (A test
that took its flying slot before it checked for the firmware once made the next one trip over its half-made
vehicle and a third wait half an hour for a slot its own worker held.) This runs the SITL tests as a fresh
clone's ``make test`` would, in a real pytest process with the firmware variables unset, and checks what
that process reports and what it left in the lock directory it was given. CI sets the variables, so without
this test CI could never see the machine most users have.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from sitl import ENV_ARDUCOPTER, ENV_ARDUCOPTER_PARM, ENV_PX4

REPO = Path(__file__).resolve().parent.parent
# a deadline for the whole inner run, generous for a loaded 2-core machine; not a speed assertion
INNER_RUN_DEADLINE_S = 600


def test_without_the_firmware_every_sitl_test_skips_saying_why_and_takes_no_lock(tmp_path):
    locks = tmp_path / "locks"
    env = {k: v for k, v in os.environ.items()
           if k not in (ENV_ARDUCOPTER, ENV_ARDUCOPTER_PARM, ENV_PX4) and not k.startswith("PYTEST_XDIST")}
    env.update(UAVQ_SITL_LOCK_DIR=str(locks), UAVQ_TEST_TMP=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    # (plain asserts: rewriting every test file's asserts was half of this run's 5.5 CPU-s, for tests that skip)
    argv = [sys.executable, "-m", "pytest", "-m", "sitl", "-n", "0", "-rs", "-p", "no:cacheprovider",
            "--assert=plain", str(REPO / "tests")]
    try:
        r = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=INNER_RUN_DEADLINE_S)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"the SITL tests without firmware did not finish within {INNER_RUN_DEADLINE_S} s "
                             f"(a test waiting for a lock?): {exc.stdout!r}") from None
    out = r.stdout
    assert r.returncode == 0, out[-4000:] + r.stderr[-2000:]
    summary = out.strip().splitlines()[-1]
    counts = {kind: int(n) for n, kind in re.findall(r"(\d+) (\w+)", summary)}
    assert counts.get("skipped", 0) > 0 and set(counts) <= {"skipped", "deselected", "warnings", "warning"}, summary
    # every skip says which variable to set (pytest -rs: "SKIPPED [n] file:line: reason")
    reasons = [ln for ln in out.splitlines() if ln.startswith("SKIPPED")]
    assert reasons, out[-4000:]
    for line in reasons:
        assert ENV_ARDUCOPTER in line or ENV_PX4 in line, line
    # nothing machine-wide was taken: no slot, no instance lock (the lock directory is not even made)
    assert not locks.exists() or not any(locks.iterdir()), sorted(p.name for p in locks.iterdir())
