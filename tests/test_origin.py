"""Whose EKF origin a vehicle flies on (issue 29): uavq gives one only indoors (a mocap session) or to an
autopilot configured without GPS, never on the "no GPS" a GPS reports while its driver probes after boot.

Real ``uavq preflight`` processes against real mavsim processes: mavsim models the GPS probe, the EKF that
keeps the first origin it gets (uavq_cli/drone/mavsim/gps.py) and the GPS parameters uavq reads."""

from __future__ import annotations

import json

import pytest

from conftest import run_uavq
from mavlink_helpers import bounded_fleet

pytestmark = pytest.mark.mavlink

TEST_BOUND_S = 90
ZURICH = (47.397742, 8.545594, 488.0)   # far from the default gps_origin, ArduPilot's test field in Australia
DEFAULT_GPS_ORIGIN = (-35.363261, 149.16523, 584.0)
SPEEDUP = 20.0
PROBE_S = 100.0  # vehicle seconds of "no GPS" after boot: 5 s of wall time, uavq connects well inside it


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


def preflight_until_ready(root, url: str, *extra: str) -> tuple[int, dict, str]:
    r = run_uavq(root, "init", "s", "--grid", "3x2", "--goal", "3,2", "--backend", "mavlink", "--connect", url,
                 *extra)
    assert r.returncode == 0, r.stderr
    r = run_uavq(root, "preflight", "s", "--wait", "60", "--json", timeout=80)
    return r.returncode, json.loads(r.stdout), r.stderr


def origins_given(v) -> list[dict]:
    """The SET_GPS_GLOBAL_ORIGIN the vehicle took from a ground station (its events)."""
    return [e for e in v.events() if e["event"] == "origin" and e.get("source") == "gcs"]


def test_a_gps_vehicle_connected_during_its_gps_probe_keeps_its_own_origin(root, fleet):
    """The issue's failure: GPS_RAW_INT says "no GPS" while the driver probes; uavq used to give the
    session's gps_origin then, the EKF kept it, and once the GPS fixed in Zurich the position was thousands
    of km off ("outside the grid's box", exit 1). Now the vehicle's own origin stays and preflight is ready."""
    v = fleet.start("--home", ",".join(str(x) for x in ZURICH), "--gps-probe-s", f"{PROBE_S:g}",
                    speedup=SPEEDUP)
    rc, rep, err = preflight_until_ready(root, v.url)
    assert origins_given(v) == [], "uavq gave a GPS vehicle an EKF origin"
    assert rc == 0 and rep["ready"], (rep["problems"], err)
    assert rep["origin"] == pytest.approx(list(ZURICH), abs=1e-6)
    assert max(abs(c) for c in rep["position_ned_m"][:2]) < 0.01
    assert rep["origin_case"] == "the vehicle's own, from its GPS (GPS1_TYPE 1)"


@pytest.mark.parametrize("param", ["GPS1_TYPE=0", "GPS_TYPE=0"])
def test_an_ardupilot_configured_without_gps_gets_the_session_s_origin_and_home(root, fleet, param):
    """No GPS at all (GPS1_TYPE 0, or GPS_TYPE 0 on firmware before GPS1_TYPE): no origin, no position and
    no arming until uavq gives the session's gps_origin; then preflight is ready."""
    flags = ["--param", param] + (["--param", "GPS1_TYPE="] if param.startswith("GPS_TYPE") else [])
    v = fleet.start(*flags, speedup=SPEEDUP)
    rc, rep, err = preflight_until_ready(root, v.url)
    assert rc == 0 and rep["ready"], (rep["problems"], err)
    assert len(origins_given(v)) == 1
    assert rep["origin"] == pytest.approx(list(DEFAULT_GPS_ORIGIN), abs=1e-6)
    assert rep["home"] == pytest.approx(list(DEFAULT_GPS_ORIGIN), abs=1e-3)
    assert rep["origin_case"].startswith(f"no GPS ({param.split('=')[0]} 0): uavq sets the EKF origin and home")


def test_px4_gets_no_origin_with_or_without_gps(root, fleet):
    v = fleet.start("--param", "EKF2_GPS_CTRL=0", firmware="px4", speedup=SPEEDUP)
    rc, rep, err = preflight_until_ready(root, v.url)
    assert rc == 0 and rep["ready"], (rep["problems"], err)
    assert origins_given(v) == []
    assert rep["origin_case"] == "PX4 takes none from uavq"
