"""Indoors, no GPS, the position from motion capture, on the autopilots' own firmware (issue 17).

Each firmware boots its own vehicle with GPS off and its estimator on external navigation (ArduCopter:
GPS1_TYPE 0, VISO_TYPE 1, EK3_SRC1_* ExternalNav; PX4 SIH: no simulated GPS, EKF2_GPS_CTRL 0,
EKF2_EV_CTRL 3, EKF2_HGT_REF 3). The pose reaches the autopilot only through uavq's own bridge:

- from the simulator's truth (``--mocap sitl:URL``: ArduPilot's SIM_STATE on its SERIAL2, PX4 SIH's
  ground-truth MAVLink instance), to train a room to a converged policy and fly it;
- from a relay in the test (``--mocap udp:PORT``, the plain one-line format, Z-up like a Vicon), which
  reads the same truth and can cut the stream or make it jump, to show that uavq lands on each fault,
  commits nothing half flown and resumes at the last committed cell.

Whether the autopilot would arm is asked of the autopilot itself (a second link, tests/sitl.py), so the
preflight verdict is checked against the firmware's own decision, not against what uavq believes.
"""

from __future__ import annotations

import re
import socket
import threading
import time

import pytest

from sitl import ALTITUDE_M, GPS_ORIGIN, companion_thread_priority
from test_sitl import (MOVE, assert_every_committed_move_arrived, assert_landed_and_disarmed,  # noqa: F401
                       autopilots, set_fence, train_then, uavq)
from uavq_cli.drone.firmware import firmware_named
from uavq_cli.drone.mocap import SitlTruthSource
from uavq_cli.drone.protocol import mav
from uavq_cli.session import open_session

pytestmark = [pytest.mark.sitl, pytest.mark.own_vehicle]

# GPS off, the estimator on external navigation, as docs/indoors.md sets them (read back by preflight)
EXTNAV_PARAMS = {
    "ardupilot": {"GPS1_TYPE": 0, "VISO_TYPE": 1, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_POSZ": 6,
                  "EK3_SRC1_VELZ": 0},
    "px4": {"SENS_EN_GPSSIM": 0, "SYS_HAS_GPS": 0, "EKF2_GPS_CTRL": 0, "EKF2_EV_CTRL": 3, "EKF2_HGT_REF": 3},
}
# ArduCopter at 2x, not the suite's 10x: 50 poses a second of vehicle time are 100 a second of wall time here,
# and a companion delayed by the machine's load is late by twice as much vehicle time, not ten times. At 5x
# and 3x, in full-suite runs on 2 cores (never alone), ArduCopter's EKF3 switched lanes ("EKF variance") and
# its position jumped out of the fence in 3 of 5 runs
SPEEDUP = {"ardupilot": 2.0, "px4": 4.0}
# the limits in vehicle seconds: 2 s are 0.5-1 s of wall time at these speed-ups, well before either EKF
# gives up on its own (ArduCopter ~7 s, PX4's EKF2_NOAID_TOUT 5 s, whose failsafe would take the vehicle);
# 10 Hz, a fifth of the truth's 50 Hz: a rate is measured over 30 poses, a fraction of a second of wall time
# here, which a loaded machine's scheduling must not turn into a landing (tests/test_mocap.py tests the verdict)
MOCAP_LIMITS = ("--mocap-timeout", "2", "--mocap-min-rate", "10", "--mocap-jump", "0.3")


def extnav_vehicle(autopilots, firmware: str):
    return autopilots(firmware, fresh=True, speedup=SPEEDUP[firmware], **EXTNAV_PARAMS[firmware])


def init_indoors(root, ap, mocap: str, *extra: str) -> None:
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", ap.url,
             "--mocap", mocap, "--gps-origin", GPS_ORIGIN[ap.firmware], *MOCAP_LIMITS, *MOVE,
             "--altitude", f"{ALTITUDE_M[ap.firmware]:g}", *extra)
    assert r.returncode == 0, r.stderr
    set_fence(root, ap.firmware)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TruthRelay:
    """The SITL's truth, sent on as the UDP one-line format in a Z-up frame (Vicon's): ``cut()`` stops the
    stream, ``jump(m)`` moves every later pose ``m`` metres north (a tracking swap)."""

    def __init__(self, ap, port: int):
        lat, lon, alt = (float(v) for v in GPS_ORIGIN[ap.firmware].split(","))
        self.source = SitlTruthSource(ap.truth_url, ref=(lat, lon, alt))
        self.port, self.sent = port, 0
        self.cutoff = threading.Event()
        self.offset_n_m = 0.0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        companion_thread_priority()
        while not self._stop.is_set():
            pose = self.source.read(0.1)
            if pose is None or self.cutoff.is_set():
                continue
            n, e, d = pose.ned_m
            w, x, y, z = pose.q_ned
            # NED → Z-up (x north, y west, z up), the body's FRD → FLU alike: a half turn about x
            line = f"uav {time.monotonic():.4f} {n + self.offset_n_m:.4f} {-e:.4f} {-d:.4f} {w:.6f} {x:.6f} {-y:.6f} {-z:.6f}"
            self._sock.sendto(line.encode(), ("127.0.0.1", self.port))
            self.sent += 1

    def cut(self) -> None:
        self.cutoff.set()

    def resume(self) -> None:
        self.cutoff.clear()

    def jump(self, metres: float) -> None:
        self.offset_n_m += metres

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.source.close()
        self._sock.close()


# Each in its own firmware's lane (xdist group), after the lane's shared vehicle is stopped: never two PX4
# SIH at once. Beside another PX4 on a loaded 2-core machine, PX4 SIH's own simulated sensors missed their
# deadlines ("Preflight Fail: No valid data from Baro 0") and its failsafe landed the vehicle mid-flight (its
# estimator and simulator threads are SCHED_FIFO already, so no priority helps): balancing the lanes by running
# this PX4 beside the other lane's cost a failure; the PX4 lane is the longer for it.
LANES = [pytest.param(fw, marks=pytest.mark.xdist_group(f"sitl-{fw}")) for fw in ("ardupilot", "px4")]


@pytest.mark.parametrize("firmware", LANES)
def test_indoors_without_gps_uavq_s_bridge_trains_flies_and_lands_on_every_mocap_fault(root, autopilots, firmware):
    """One no-GPS vehicle, from init to a flown policy and through the faults:

    1. no pose reaches it: preflight is not ready and says why, and the autopilot itself refuses to arm;
    2. uavq streams the simulator's truth: preflight ready (ArduCopter's EKF origin and home set by uavq,
       the external-navigation parameters read back), the room trained to a converged policy (--planning
       dyna, as the GPS journey in test_sitl.py) and that policy flown, every committed move arrived;
    3. the poses come from the test's relay (UDP, Z-up) and are cut mid-move: uavq lands the vehicle,
       ends non-zero with one line naming the stopped stream and commits nothing of the move in flight;
       the next run resumes at the last committed cell, and there a 0.5 m jump of every pose (a tracking
       swap) lands it too."""
    ap = extnav_vehicle(autopilots, firmware)
    port = free_udp_port()
    init_indoors(root, ap, f"udp:127.0.0.1:{port}", "--mocap-frame", "zup", "--planning", "dyna", "--epsilon", "0.1",
                 "--seed", "7")
    r = uavq(root, "preflight", "s")  # nothing sends to that port yet: no pose
    assert r.returncode == 1, (r.stdout, r.stderr)
    verdict = " ".join(r.stdout.split())
    assert "not ready" in verdict and f"no pose from mocap udp:127.0.0.1:{port}" in verdict, verdict
    # and the estimator has no position: ArduCopter sends no LOCAL_POSITION_NED, PX4 one without its xy flags
    assert ("no local position estimate" if firmware == "ardupilot" else "no horizontal position estimate") in verdict
    link = ap.aux()
    try:
        result, texts = link.try_arm()
    finally:
        link.close()
    assert result != mav.MAV_RESULT_ACCEPTED, (result, texts)  # the autopilot agrees: it will not arm

    r = uavq(root, "set", "s", "--mocap", f"sitl:{ap.truth_url}")
    assert r.returncode == 0, r.stderr
    r = uavq(root, "preflight", "s", "--wait", "60")
    assert r.returncode == 0, (r.stdout, r.stderr)
    out = " ".join(r.stdout.split())
    assert "ready to fly" in out and f"sitl:{ap.truth_url} (ned)" in out, out
    for name in firmware_named(firmware).extnav_params:  # as the autopilot reports them (PX4's integers bytewise)
        assert f"{name} {EXTNAV_PARAMS[firmware][name]}" in out, (name, out)
    if firmware == "ardupilot":  # uavq gave it the origin and home it cannot arm without
        assert "no global position: setting the EKF origin and home" in r.stderr, r.stderr
        assert "EKF origin -35.363261,149.165230" in out, out
    r = uavq(root, "train-episode", "s", "--until-converged", "--patience", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"streaming mocap sitl:{ap.truth_url}" in r.stderr, r.stderr
    # by the patience rule (seed 7: 6 moves, the shortest path twice; the default seed's 15 cost the PX4 lane 10 s),
    # or by the proof if the flown moves give it first (issue 20)
    said = r.stderr + r.stdout
    assert "converged: the greedy policy has been optimal since episode" in said or "proved optimal after" in said, said
    assert_every_committed_move_arrived(root)
    assert_landed_and_disarmed(ap)
    r = uavq(root, "fly-policy", "s")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "3 steps (shortest 3) — optimal" in r.stdout, r.stdout
    assert_landed_and_disarmed(ap)

    r = uavq(root, "set", "s", "--mocap", f"udp:127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    relay = TruthRelay(ap, port)
    try:
        k = assert_every_committed_move_arrived(root)
        code, out, err, errors = train_then(root, lambda p: relay.cut(), steps=k + 1)
        assert code not in (0, None), (out, err)
        assert len(errors) == 1 and "Traceback" not in err, err
        assert "position lost: the mocap poses stopped" in errors[0] and "the vehicle landed" in errors[0], errors[0]
        assert "not committed" in errors[0] and "uavq mocap s), then run: uavq train-episode s" in errors[0], errors[0]
        assert_landed_and_disarmed(ap)
        k = assert_every_committed_move_arrived(root)
        s = open_session(root, "s")
        cell, step, episode = s.cell, s.k, s.episode
        s.close()

        if firmware == "px4":
            # PX4 came down on its inertial estimate alone, which drifts: 1.9-4.8 m from the cell on this SITL,
            # outside the room (ArduCopter, whose EKF holds its last position longer, lands within half a metre).
            # As a lab would, the pilot carries it back to the start and switches it on again.
            ap.stop()
            ap.start()
        relay.resume()
        code, out, err, errors = train_then(root, lambda p: relay.jump(0.5), steps=k + 1)
        assert f"resuming episode {episode} at step {step} from cell {cell[0]},{cell[1]}" in err, err
        assert code not in (0, None), (out, err)
        assert len(errors) == 1, err
        # the 0.5 m, give or take what the vehicle moved between the two poses
        jumped = float(re.search(r"jumped (\d+\.\d+) m", errors[0]).group(1))
        assert 0.45 <= jumped <= 0.55 and "the vehicle landed" in errors[0], errors[0]
        assert_landed_and_disarmed(ap)
        assert_every_committed_move_arrived(root)
    finally:
        relay.close()

