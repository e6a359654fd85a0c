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

import socket
import threading
import time

import pytest

from sitl import GPS_ORIGIN
from test_sitl import (FIRMWARES, assert_every_committed_move_arrived, assert_landed_and_disarmed, autopilots,  # noqa: F401
                       set_fence, train_then, uavq, wait_for_steps)
from uavq_cli.drone.mocap import SitlTruthSource
from uavq_cli.drone.protocol import mav
from uavq_cli.session import open_session

pytestmark = pytest.mark.sitl

# GPS off, the estimator on external navigation, as docs/indoors.md sets them (read back by preflight)
EXTNAV_PARAMS = {
    "ardupilot": {"GPS1_TYPE": 0, "VISO_TYPE": 1, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_POSZ": 6,
                  "EK3_SRC1_VELZ": 0},
    "px4": {"SENS_EN_GPSSIM": 0, "SYS_HAS_GPS": 0, "EKF2_GPS_CTRL": 0, "EKF2_EV_CTRL": 3, "EKF2_HGT_REF": 3},
}
# ArduCopter at 5x, not the suite's 10x: 50 poses a second of vehicle time are 250 a second of wall time here
SPEEDUP = {"ardupilot": 5.0, "px4": 4.0}
# the limits in vehicle seconds: 2 s are 0.4-0.5 s of wall time at these speed-ups, well before either EKF
# gives up on its own (ArduCopter ~7 s, PX4's EKF2_NOAID_TOUT 5 s, whose failsafe would take the vehicle)
MOCAP_LIMITS = ("--mocap-timeout", "2", "--mocap-min-rate", "20", "--mocap-jump", "0.3")


def extnav_vehicle(autopilots, firmware: str):
    return autopilots(firmware, fresh=True, speedup=SPEEDUP[firmware], **EXTNAV_PARAMS[firmware])


def init_indoors(root, ap, mocap: str, *extra: str) -> None:
    r = uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", ap.url,
             "--mocap", mocap, "--gps-origin", GPS_ORIGIN[ap.firmware], *MOCAP_LIMITS, *extra)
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


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_without_gps_uavq_s_own_bridge_trains_a_room_to_its_policy_and_flies_it(root, autopilots, firmware):
    """Preflight on the no-GPS vehicle while no pose reaches it: not ready, saying why, and the autopilot
    itself refuses to arm. With uavq streaming the simulator's truth: ready (ArduCopter's EKF origin and
    home set by uavq), then trained from init to a converged policy (--planning dyna, as the GPS journey in
    test_sitl.py) and that policy flown, every committed move arrived."""
    ap = extnav_vehicle(autopilots, firmware)
    init_indoors(root, ap, f"udp:127.0.0.1:{free_udp_port()}", "--planning", "dyna", "--epsilon", "0.1")
    r = uavq(root, "preflight", "s", "--wait", "6")  # nothing sends to that port: no pose, ever
    assert r.returncode == 1, (r.stdout, r.stderr)
    verdict = " ".join(r.stdout.split())
    assert "not ready" in verdict and "no pose from mocap udp:127.0.0.1" in verdict, verdict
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
    if firmware == "ardupilot":  # uavq gave it the origin and home it cannot arm without
        assert "no global position: setting the EKF origin and home" in r.stderr, r.stderr
        assert "EKF origin -35.363261,149.165230" in out, out

    r = uavq(root, "train-episode", "s", "--until-converged", "--patience", "3", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "streaming mocap sitl:" in r.stderr, r.stderr
    assert "converged: the greedy policy has been optimal since episode" in r.stderr + r.stdout, (r.stdout, r.stderr)
    assert_every_committed_move_arrived(root)
    assert_landed_and_disarmed(ap)
    r = uavq(root, "fly-policy", "s")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "3 steps (shortest 3) — optimal" in r.stdout, r.stdout
    assert_landed_and_disarmed(ap)


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_mocap_stream_cut_or_jumping_mid_move_lands_and_the_next_run_resumes(root, autopilots, firmware):
    """The poses come from the test's relay (UDP, Z-up). Cut mid-move: uavq lands the vehicle, ends
    non-zero with one line naming the stopped stream, commits nothing of the move in flight; the next run
    resumes at the last committed cell. There, a 0.5 m jump of every pose (a tracking swap) lands it too."""
    ap = extnav_vehicle(autopilots, firmware)
    port = free_udp_port()
    init_indoors(root, ap, f"udp:127.0.0.1:{port}", "--mocap-frame", "zup")
    r = uavq(root, "preflight", "s")  # ArduCopter SITL runs (and opens its SERIAL2) once its SERIAL0 is connected
    assert r.returncode == 1 and "no pose from mocap" in " ".join(r.stdout.split()), r.stdout
    relay = TruthRelay(ap, port)
    try:
        code, out, err, errors = train_then(root, lambda p: relay.cut())
        print(f"$ uavq train-episode s (stream cut after 2 steps) -> exit {code}\n{out}{err}")
        assert code not in (0, None), (out, err)
        assert len(errors) == 1 and "Traceback" not in err, err
        assert "the mocap poses stopped" in errors[0] and "the vehicle landed" in errors[0], errors[0]
        assert_landed_and_disarmed(ap)
        k = assert_every_committed_move_arrived(root)
        s = open_session(root, "s")
        cell, kk, episode = s.cell, s.k, s.episode
        s.close()
        assert k >= 2

        relay.resume()
        p_before = relay.sent

        def swap(p) -> None:
            relay.jump(0.5)

        r_code, r_out, r_err, r_errors = _resume_then(root, swap, k + 1)
        print(f"$ uavq train-episode s (poses jump 0.5 m after a step) -> exit {r_code}\n{r_out}{r_err}")
        assert relay.sent > p_before
        assert f"resuming episode {episode} at step {kk} from cell {cell[0]},{cell[1]}" in r_err, r_err
        assert r_code not in (0, None), (r_out, r_err)
        assert len(r_errors) == 1, r_err
        assert "jumped 0.50 m" in r_errors[0] and "the vehicle landed" in r_errors[0], r_errors[0]
        assert_landed_and_disarmed(ap)
        assert_every_committed_move_arrived(root)
    finally:
        relay.close()


def _resume_then(root, act, steps: int):
    """train_then, waiting for ``steps`` committed steps in all (the run resumes a session with some)."""
    import subprocess

    from conftest import subprocess_env, uavq_argv

    p = subprocess.Popen(uavq_argv("train-episode", "s", "--episodes", "20", "--quiet"), env=subprocess_env(root),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_steps(root, steps, p)
        act(p)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, out, err, [ln for ln in err.splitlines() if ln.startswith("error:")]
