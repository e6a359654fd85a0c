"""A GPS vehicle keeps its own EKF origin (issue 29), on ArduCopter's own firmware.

ArduCopter booted in Zurich, far from the session's default gps_origin (ArduPilot's test field in
Australia), its simulated GPS switched off at boot (SIM_GPS1_ENABLE 0) so that its GPS driver keeps probing
and GPS_RAW_INT says "no GPS" for as long as the test wants: uavq's preflight connects during that probe,
says what it waits for, and only then the GPS comes up. uavq used to give the vehicle the session's
gps_origin on that "no GPS"; ArduPilot keeps the first origin it gets, so once the GPS fixed the local
position was thousands of kilometres off and preflight never became ready. Now the vehicle's origin is its
own (read back on the test's own link), preflight is ready, and it flies: takeoff, one move, land.
"""

from __future__ import annotations

import subprocess
import threading

import pytest

from conftest import subprocess_env, uavq_argv
from sitl import companion_priority
from test_sitl import (assert_every_committed_move_arrived, assert_landed_and_disarmed, autopilots,  # noqa: F401
                       init, uavq)

pytestmark = [pytest.mark.sitl, pytest.mark.own_vehicle]

ZURICH = (47.397742, 8.545594, 488.0)
WAIT_S = 120.0  # generous, for a loaded 2-core machine


@pytest.mark.xdist_group("sitl-ardupilot")
def test_an_ardupilot_homed_far_from_gps_origin_keeps_its_own_origin_through_the_gps_probe_and_flies(
        root, autopilots):
    ap = autopilots("ardupilot", fresh=True, home=",".join(str(v) for v in ZURICH) + ",0", SIM_GPS1_ENABLE=0)
    init(root, ap)  # the default gps_origin: -35.363261,149.165230,584
    env = dict(subprocess_env(root), COLUMNS="500")  # one line a message: the waiting line is read below
    proc = subprocess.Popen(uavq_argv("preflight", "s", "--wait", f"{WAIT_S:g}"), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=companion_priority)
    lines: list[str] = []
    seen_no_gps = threading.Event()

    def read_stderr() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "(GPS: no GPS)" in line:  # uavq's waiting line: GPS_RAW_INT says "no GPS" (the probe)
                seen_no_gps.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        assert seen_no_gps.wait(WAIT_S), f"preflight never saw the GPS say 'no GPS': {''.join(lines)}"
        link = ap.aux()
        try:
            # the driver may have moved on to "no fix" (1) meanwhile; a fix it cannot have
            assert link.request("GPS_RAW_INT").fix_type <= 1, "the GPS fixed while switched off"
            link.set_param("SIM_GPS1_ENABLE", 1)  # the GPS comes up: ArduPilot takes its fix's origin
            out = proc.communicate(timeout=WAIT_S + 30)[0]
            origin = link.request("GPS_GLOBAL_ORIGIN")
        finally:
            link.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(10)
    err = "".join(lines)
    assert proc.returncode == 0, (out, err)
    assert "ready to fly" in out, out
    assert "EKF origin: the vehicle's own, from its GPS (GPS1_TYPE 1)" in err, err
    assert "setting the EKF origin" not in err, err
    assert abs(origin.latitude / 1e7 - ZURICH[0]) < 1e-3 and abs(origin.longitude / 1e7 - ZURICH[1]) < 1e-3, origin

    r = uavq(root, "train-episode", "s", "--max-steps", "1", "--quiet")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "setting the EKF origin" not in r.stderr, r.stderr
    assert_landed_and_disarmed(ap)
    assert assert_every_committed_move_arrived(root) == 1
