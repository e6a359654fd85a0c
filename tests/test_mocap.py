"""The motion-capture side of flying indoors (uavq_cli.drone.mocap), without an autopilot: the frames,
the one-line UDP format over real sockets on 127.0.0.1, the bridge's stale / slow / jump verdicts,
libmotioncapture's own mock, the vehicle clock poses are stamped on, and ``uavq mocap`` / the settings.
The autopilots' side is tests/test_sitl_mocap.py, on their own firmware."""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import pytest

from conftest import run_uavq
from uavq_cli.drone.mocap import (Bridge, MotionCaptureSource, UdpLineSource, euler_from_quat, parse_line,
                                  parse_source, to_ned)
from uavq_cli.drone.telemetry import VehicleClock
from uavq_cli.errors import InvalidConfig


def approx(a, b, tol=1e-9):
    return all(abs(x - y) <= tol for x, y in zip(a, b))


# ---------------------------------------------------------------------------------------------- frames
@pytest.mark.parametrize("frame, ned", [("yup", (1, 3, -2)), ("zup", (1, -2, -3)), ("enu", (2, 1, -3)),
                                        ("ned", (1, 2, 3))])
def test_each_frame_puts_a_point_where_its_axes_say(frame, ned):
    assert approx(to_ned(frame, (1.0, 2.0, 3.0))[0], ned)


def test_a_body_at_rest_in_the_mocap_s_axes_faces_mocap_x_which_is_north():
    for frame in ("yup", "zup", "ned"):
        _, q = to_ned(frame, (0, 0, 0), (1.0, 0.0, 0.0, 0.0))
        assert approx(euler_from_quat(q), (0.0, 0.0, 0.0)), frame
    _, q = to_ned("enu", (0, 0, 0), (1.0, 0.0, 0.0, 0.0))  # a ROS body at rest faces east (ENU x)
    assert approx(euler_from_quat(q), (0.0, 0.0, math.pi / 2))


@pytest.mark.parametrize("frame, axis", [("zup", (0, 0, 1)), ("yup", (0, 1, 0))])
def test_a_body_turned_left_about_the_up_axis_heads_west(frame, axis):
    """A quarter turn anticlockwise seen from above (about the mocap's up axis): yaw -90° in NED."""
    h = math.sqrt(0.5)
    q = (h, *(h * a for a in axis))
    _, q_ned = to_ned(frame, (0, 0, 0), q)
    roll, pitch, yaw = euler_from_quat(q_ned)
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9 and abs(yaw + math.pi / 2) < 1e-9


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The inverse of uavq's euler_from_quat (a test helper: uavq itself never builds a quaternion)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def test_euler_and_quaternion_round_trip():
    for rpy in [(0.1, -0.2, 2.5), (-0.3, 0.4, -1.0)]:
        assert approx(euler_from_quat(quat_from_euler(*rpy)), rpy, 1e-12)


# ---------------------------------------------------------------------------------------------- the format
def test_a_line_is_body_time_position_and_an_optional_quaternion():
    p = parse_line("uav 12.5 1 2 3", "zup", None, t_wall=7.0)
    assert p.ned_m == (1.0, -2.0, -3.0) and p.q_ned is None and p.t_source_s == 12.5 and p.raw_m == (1.0, 2.0, 3.0)
    p = parse_line("uav 0 0 0 0 1 0 0 0\n", "zup", "uav", t_wall=7.0)
    assert approx(p.q_ned, (1.0, 0.0, 0.0, 0.0))
    assert parse_line("other 0 0 0 0", "zup", "uav", t_wall=0.0) is None


@pytest.mark.parametrize("line, says", [("uav 0 1 2", "4 fields"), ("uav 0 1 2 x", "not a number"),
                                        ("uav 0 1 2 nan", "not finite"), ("uav 0 1 2 3 1 0 0", "8 fields"),
                                        ("uav 0 1e308 2 3", r"1e\+308 m from the mocap's origin is beyond any"),
                                        ("uav 0 1 2 -10000.5", "beyond any capture volume")])
def test_a_malformed_line_says_what_is_wrong(line, says):
    with pytest.raises(ValueError, match=says):
        parse_line(line, "yup", None, 0.0)


@pytest.mark.parametrize("spec", ["udp", "udp:x", "udp:70000", "vicon:1.2.3.4", "sitl:", "sitl:nonsense",
                                  "motioncapture:"])
def test_a_source_that_is_not_one_is_one_line(spec):
    with pytest.raises(InvalidConfig, match="not a mocap source"):
        parse_source(spec)


def test_the_sources_a_user_writes():
    assert parse_source("udp:5005") == ("udp", ("127.0.0.1", 5005))
    assert parse_source("udp:0.0.0.0:5005") == ("udp", ("0.0.0.0", 5005))
    assert parse_source("motioncapture:optitrack:192.168.1.10") == ("motioncapture", ("optitrack", "192.168.1.10"))
    assert parse_source("motioncapture:mock") == ("motioncapture", ("mock", None))
    assert parse_source("sitl:tcp:127.0.0.1:5763") == ("sitl", ("tcp:127.0.0.1:5763",))


# ---------------------------------------------------------------------------------------------- the bridge
class Sender:
    """Sends the one-line format to a port from a thread: ``hz`` lines a second, x growing 1 cm a line;
    ``stop()`` ends the stream, ``jump_m`` is added to every later x."""

    def __init__(self, port: int, hz: float = 100.0, body: str = "uav"):
        self.port, self.period, self.body = port, 1.0 / hz, body
        self.jump_m, self.count = 0.0, 0
        self.extra: list[str] = []
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            while self.extra:
                self._sock.sendto(self.extra.pop(0).encode(), ("127.0.0.1", self.port))
            x = 0.01 * self.count + self.jump_m
            self._sock.sendto(f"{self.body} {time.monotonic():.4f} {x:.4f} 1.0 0.5".encode(), ("127.0.0.1", self.port))
            self.count += 1
            self._stop.wait(self.period)

    def stop(self):
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()


def until(cond, timeout_s: float = 60.0) -> bool:  # a deadline for the event, generous under load
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def udp_bridge():
    made = []

    def make(timeout_s=1.0, min_rate_hz=20.0, jump_m=0.3, frame="zup"):
        src = UdpLineSource("127.0.0.1", 0, frame=frame, body="uav")
        sent = []
        b = Bridge(src, sent.append, timeout_s, min_rate_hz, jump_m)
        made.append(b)
        return src, b, sent

    yield make
    for b in made:
        b.close()


def test_every_pose_is_sent_on_in_ned_and_the_stream_is_measured(udp_bridge):
    src, bridge, sent = udp_bridge()
    sender = Sender(src.port, hz=100.0)
    try:
        assert until(lambda: bridge.stats().rate_hz is not None and len(sent) >= 40)
        assert bridge.problem is None
        assert all(p.ned_m[1:] == (-1.0, -0.5) for p in sent)  # zup: y 1 → east -1, z 0.5 → down -0.5
        xs = [p.ned_m[0] for p in sent]
        assert xs == sorted(xs)
        st = bridge.stats()
        assert st.poses >= st.sent >= 40 and 5.0 < st.rate_hz < 1000.0 and st.jitter_ms is not None
    finally:
        sender.stop()


def test_a_stream_that_stops_is_a_problem_once_the_bridge_has_looked_and_found_nothing(udp_bridge):
    src, bridge, sent = udp_bridge(timeout_s=0.3)
    sender = Sender(src.port)
    assert until(lambda: len(sent) >= 10)
    sender.stop()
    assert until(lambda: bridge.problem is not None and "stopped" in bridge.problem), bridge.problem
    assert f"none from udp:127.0.0.1:{src.port}" in bridge.problem and "limit 0.3 s" in bridge.problem


def test_a_stream_too_slow_is_a_problem(udp_bridge):
    src, bridge, sent = udp_bridge(timeout_s=5.0, min_rate_hz=20.0)
    sender = Sender(src.port, hz=5.0)
    try:
        assert until(lambda: bridge.stats().rate_hz is not None)
        assert "too slow" in bridge.problem and "under the 20 Hz minimum" in bridge.problem, bridge.problem
    finally:
        sender.stop()


def test_a_jump_latches_and_no_pose_after_it_reaches_the_autopilot(udp_bridge):
    src, bridge, sent = udp_bridge(timeout_s=5.0, jump_m=0.3)
    sender = Sender(src.port)
    try:
        assert until(lambda: len(sent) >= 10)
        sender.jump_m = 0.5
        assert until(lambda: bridge.fault is not None)
        n_then = len(sent)
        assert until(lambda: bridge.stats().poses >= n_then + 10)  # poses keep coming, none is sent on
        assert len(sent) == n_then
        assert all(b.ned_m[0] - a.ned_m[0] < 0.3 for a, b in zip(sent, sent[1:]))  # the jumped pose is not there
        assert "jumped 0.5" in bridge.problem and "tracking swap" in bridge.problem
        sender.jump_m = 0.0  # the track coming back does not clear it: a new command does
        time.sleep(0.1)
        assert bridge.fault is not None
    finally:
        sender.stop()


def test_malformed_lines_and_other_bodies_are_skipped_not_fatal(udp_bridge):
    src, bridge, sent = udp_bridge()
    sender = Sender(src.port)
    sender.extra += ["garbage", "uav 1 2", "other 0 9 9 9"]
    try:
        assert until(lambda: src.bad >= 2 and len(sent) >= 20)
        assert src.bad == 2 and "fields" in src.bad_reason
        assert all(p.ned_m[1] == -1.0 for p in sent)  # never the other body's
        assert bridge.problem is None
    finally:
        sender.stop()


def test_a_port_in_use_is_one_line():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with pytest.raises(Exception, match="cannot listen there"):
            UdpLineSource("127.0.0.1", s.getsockname()[1], "yup", None)


def test_libmotioncapture_s_own_mock_feeds_the_bridge():
    pytest.importorskip("motioncapture")
    src = MotionCaptureSource("mock", None, "yup", "uav")
    sent = []
    bridge = Bridge(src, sent.append, 1.0, 20.0, 0.3)
    try:
        assert until(lambda: len(sent) >= 5)
        assert sent[0].ned_m == (0.0, 0.0, 0.0) and approx(sent[0].q_ned, (1.0, 0.0, 0.0, 0.0))
    finally:
        bridge.close()


def test_without_the_library_the_source_says_how_to_install_it(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_motioncapture(name, *a, **k):
        if name == "motioncapture":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_motioncapture)
    with pytest.raises(Exception, match=r"pip install 'uavq\[mocap\]'"):
        MotionCaptureSource("optitrack", "10.0.0.1", "yup", None)


# ---------------------------------------------------------------------------------------------- the clock
def test_the_vehicle_clock_runs_at_the_measured_rate_from_the_least_delayed_sample():
    c = VehicleClock()
    assert c.at(0.0) is None and c.rate == 1.0
    for i in range(11):  # a SITL at 5x: vehicle = 100 + 5 * wall; every other message 20 ms late
        wall = 10.0 + 0.05 * i
        c.add(wall + (0.02 if i % 2 else 0.0), 100.0 + 5.0 * (wall - 10.0))
    assert c.known and abs(c.rate - 5.0) < 0.3
    assert abs(c.at(10.6) - 103.0) < 0.1


# ---------------------------------------------------------------------------------------------- the CLI
def _uavq(root, *args, timeout=60):
    return run_uavq(root, *args, timeout=timeout)


def test_uavq_mocap_shows_the_stream_in_metres_and_cells(root):
    port = _free_port()
    r = _uavq(root, "init", "s", "--grid", "3x2", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14999",
              "--mocap", f"udp:127.0.0.1:{port}", "--mocap-frame", "zup")
    assert r.returncode == 0, r.stderr
    sender = Sender(port, hz=100.0)
    try:
        r = _uavq(root, "mocap", "s", "--json", "--seconds", "1.5")
    finally:
        sender.stop()
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["source"] == f"udp:127.0.0.1:{port}" and d["frame"] == "zup" and d["problem"] is None
    assert d["poses"] > 20 and d["rate_hz"] > 20
    x, _, _ = d["position_mocap_m"]
    assert d["position_ned_m"][1:] == [-1.0, -0.5] and d["position_ned_m"][0] == x
    # grid x is east (heading 90): east -1 m is a cell west of cell 1,1, outside the grid
    assert d["position_grid_m"][0] == -1.0 and d["cell"][0] == 0 and d["in_grid"] is False

    r = _uavq(root, "mocap", "s", "--json", "--seconds", "0.5")  # nothing sends now
    assert r.returncode == 1
    assert "no pose from mocap" in json.loads(r.stdout)["problem"]


def test_uavq_mocap_calls_a_pose_beyond_any_room_a_problem_not_a_cell(root):
    """Poses of 1e308 m were "flyable", at a cell 309 digits long: such a line is not a pose (a bad line, with
    its reason), so the stream has none to fly on and the verdict says so."""
    port = _free_port()
    r = _uavq(root, "init", "s", "--grid", "3x2", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14999",
              "--mocap", f"udp:127.0.0.1:{port}", "--mocap-frame", "zup")
    assert r.returncode == 0, r.stderr
    stop = threading.Event()

    def send():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            while not stop.is_set():
                sock.sendto(f"uav {time.monotonic():.4f} 1e308 1.0 0.5".encode(), ("127.0.0.1", port))
                stop.wait(0.01)
    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        r = _uavq(root, "mocap", "s", "--json", "--seconds", "1.0")
    finally:
        stop.set()
        sender.join(2.0)
    d = json.loads(r.stdout)
    assert r.returncode == 1 and d["cell"] is None and d["poses"] == 0, d
    assert d["bad_lines"] > 0 and "no pose from mocap" in d["problem"], d


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_no_gps_settings_are_set_shown_and_refused_in_one_line(root):
    r = _uavq(root, "init", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:5760", "--mocap", "vicon")
    assert r.returncode != 0 and r.stderr.count("\n") == 1 and "not a mocap source" in r.stderr, r.stderr
    r = _uavq(root, "init", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:5760", "--gps-origin", "0,0,0")
    assert r.returncode != 0 and r.stderr.count("\n") == 1 and "not 0,0" in r.stderr, r.stderr
    r = _uavq(root, "init", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:5760", "--gps-origin", "47.1,8")
    assert r.returncode != 0 and "LAT,LON,ALT" in r.stderr, r.stderr
    r = _uavq(root, "init", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:5760")
    assert r.returncode == 0, r.stderr
    r = _uavq(root, "status", "s")
    assert "gps origin" in r.stdout and "-35.363261,149.165230, 584 m" in r.stdout and "mocap " not in r.stdout
    r = _uavq(root, "set", "s", "--mocap", "udp:5005", "--mocap-frame", "zup", "--gps-origin", "47.397743,8.545594,488")
    assert r.returncode == 0 and "mavlink.mocap: None → udp:5005" in r.stdout, r.stdout
    r = _uavq(root, "status", "s", "--json")
    m = json.loads(r.stdout)["mavlink"]
    assert m["mocap"] == "udp:5005" and m["mocap_frame"] == "zup" and m["gps_origin"] == [47.397743, 8.545594, 488.0]
    r = _uavq(root, "set", "s", "--mocap-frame", "xup")
    assert r.returncode != 0 and "--mocap-frame 'xup'" in r.stderr, r.stderr
    r = _uavq(root, "set", "s", "--mocap", "none")
    assert r.returncode == 0 and "udp:5005 → None" in r.stdout, r.stdout
