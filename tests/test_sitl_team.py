"""A team on the autopilots' own firmware (issue 31): two ArduCopter SITL vehicles learn one 3x3 room to a proved
policy, side by side, in one world.

Vehicle 1 is the session's shared ArduCopter (tests/sitl.py), standing over its origin; vehicle 2 is booted for
the test as its own instance (``-I``) with ``--home`` 2 m east of where vehicle 1 stands (read on vehicle 1's
own link), so it really stands on its start cell, 3,1, in the same world: the distances between them are
physical. Each vehicle's room frame is anchored where it stands. A second link to each autopilot streams its own
GLOBAL_POSITION_INT during the whole run, and the test asserts the two never came closer than K·cell − 2d.
The kill of a vehicle mid-move is tested on mavsim (tests/test_team_mavlink.py), which kills on the vehicle's
own clock.
"""

from __future__ import annotations

import json
import os

import pytest

from sitl import SPEEDUP, WorldPositions, closest_approach_m, home_offset
from test_sitl import assert_landed_and_disarmed, autopilots, uavq  # noqa: F401 (a fixture)

pytestmark = [pytest.mark.sitl, pytest.mark.xdist_group("sitl-ardupilot")]

CELL_M, RADIUS_M, SEPARATION = 1.0, 0.3, 1


def preflight(root, ap, name):
    """A one-vehicle session's ``preflight --wait`` on ``ap``: until its EKF has a position (so its
    GLOBAL_POSITION_INT is its place in the world); a fresh ArduCopter also opens the test's link, SERIAL1,
    only once its main link is connected."""
    r = uavq(root, "init", name, "--backend", "mavlink", "--connect", ap.url)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "preflight", name, "--wait", "150")
    assert r.returncode == 0, (r.stdout, r.stderr)


def test_two_arducopters_learn_a_room_to_a_proved_policy_and_never_come_close(root, autopilots):
    v1 = autopilots("ardupilot")
    preflight(root, v1, "v1")
    lat, lon = world_fix(v1)
    v2 = autopilots("ardupilot", home=home_offset(lat, lon, 584.0, 0.0, 2.0 * CELL_M))  # cell 3,1: 2 m east
    assert v2.instance != v1.instance
    preflight(root, v2, "v2")

    r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
             "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
             "--connect", v1.url, "--connect", v2.url)
    assert r.returncode == 0, r.stderr

    with WorldPositions(v1, (lat, lon)) as w1, WorldPositions(v2, (lat, lon)) as w2:
        r = uavq(root, "train-episode", "t", "--until-converged", "--quiet", timeout=240)
    assert r.returncode == 0, r.stderr
    assert "proved optimal" in r.stdout, r.stdout
    assert uavq(root, "check", "t").returncode == 0

    status = json.loads(uavq(root, "status", "t", "--json").stdout)
    assert status["proof"]["proved"]
    recs = [json.loads(ln.split(" ", 1)[1]) for ln in (root / "t" / "journal.jsonl").read_text().splitlines()]
    assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}  # both learned the one table

    # both watched all along, both flew (samples from before the takeoff to after the landing)
    assert len(w1.samples) > 100 and len(w2.samples) > 100, (len(w1.samples), len(w2.samples))
    # one world: standing on their start cells before the take-off, 2 m apart, as the homes put them
    (_, n1, e1, _, _), (_, n2, e2, _, _) = w1.samples[0], w2.samples[0]
    assert abs(n2 - n1) < 0.3 and abs(e2 - e1 - 2.0 * CELL_M) < 0.3, (w1.samples[0], w2.samples[0])
    closest, pairs = closest_approach_m(w1, w2, SPEEDUP["ardupilot"])
    assert pairs > 200
    assert closest >= SEPARATION * CELL_M - 2 * RADIUS_M, closest
    print(f"closest approach {closest:.2f} m over {pairs} pairs of samples")
    for ap in (v1, v2):
        assert_landed_and_disarmed(ap)


def world_fix(ap) -> tuple[float, float]:
    """Where ``ap`` stands in the world (its GLOBAL_POSITION_INT, on the test's link), LAT, LON in degrees."""
    link = ap.aux()
    try:
        here = link.request("GLOBAL_POSITION_INT")
    finally:
        link.close()
    return here.lat / 1e7, here.lon / 1e7


MIXED_SPEEDUP = 4.0  # PX4 SIH's (tests/sitl.py): both clocks at one rate, so the two fly one world's time


@pytest.mark.own_vehicle
@pytest.mark.skipif(not os.environ.get("UAVQ_SITL_TEAM"),
                    reason="a mixed ArduCopter + PX4 team is too long for the suite's PX4 lane: make sitl-team "
                           "runs it (UAVQ_SITL_TEAM=1, with UAVQ_ARDUCOPTER_SITL and UAVQ_PX4_SITL set)")
def test_a_mixed_arducopter_and_px4_team_learns_a_room_to_a_proved_policy(root, autopilots):
    """PX4 SIH boots where its SIH puts it; ArduCopter is booted 2 m east of where PX4 stands, at PX4's
    clock rate. The same room, the same checks as the two ArduCopters'."""
    px4 = autopilots("px4", fresh=True)
    preflight(root, px4, "v1")
    lat, lon = world_fix(px4)
    copter = autopilots("ardupilot", speedup=MIXED_SPEEDUP, home=home_offset(lat, lon, 489.4, 0.0, 2.0 * CELL_M))
    preflight(root, copter, "v2")

    r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
             "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
             "--connect", px4.url, "--connect", copter.url)
    assert r.returncode == 0, r.stderr
    r = uavq(root, "set", "t", "--fence-margin", "1.0")  # PX4 SITL's take-off wanders (tests/test_sitl.py)
    assert r.returncode == 0, r.stderr

    with WorldPositions(px4, (lat, lon)) as w1, WorldPositions(copter, (lat, lon)) as w2:
        r = uavq(root, "train-episode", "t", "--until-converged", timeout=600)
    assert r.returncode == 0, r.stderr
    assert "proved optimal" in r.stdout, r.stdout
    assert uavq(root, "check", "t").returncode == 0
    recs = [json.loads(ln.split(" ", 1)[1]) for ln in (root / "t" / "journal.jsonl").read_text().splitlines()]
    assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}
    (_, n1, e1, _, _), (_, n2, e2, _, _) = w1.samples[0], w2.samples[0]
    print(f"on the ground: PX4 at N {n1:.2f} E {e1:.2f} m, ArduCopter at N {n2:.2f} E {e2:.2f} m")
    closest, pairs = closest_approach_m(w1, w2, MIXED_SPEEDUP)
    print(f"closest approach {closest:.2f} m over {pairs} pairs of samples")
    assert pairs > 200 and closest >= SEPARATION * CELL_M - 2 * RADIUS_M, closest
    for ap in (px4, copter):
        assert_landed_and_disarmed(ap)
