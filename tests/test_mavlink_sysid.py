"""Vehicles on one link told apart by system id (docs/teams.md "Behind one router"): real mavsim processes
with their own ``--sysid`` behind ONE TCP endpoint (tests/relay.py's Router: every client gets every
vehicle's frames, and every vehicle every client's), flown by real ``uavq`` processes through that one URL."""

from __future__ import annotations

import json

import pytest

from conftest import assert_one_line_error, journal_records, run_uavq, run_uavq as uavq
from mavlink_helpers import bounded_fleet
from relay import Router
from test_sitl import autopilots  # noqa: F401 (a fixture: the SITL test at the end)

TEST_BOUND_S = 240  # a hang guard (SIGALRM), generous under load
V2_AT_NED = (7.0, -3.0)  # vehicle 2 stands elsewhere on its own frame: whose setpoints flew whom shows


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


def test_system_ids_are_one_per_vehicle_in_range_and_let_vehicles_share_only_a_tcp_url(cli, root):
    url, other = "tcp:127.0.0.1:9", "tcp:127.0.0.1:19"
    team = ("init", "t", "--vehicles", "2", "--backend", "mavlink")
    assert cli(*team, "--connect", url, "--connect", url, "--sysid", "1", "--sysid", "2").exit_code == 0
    mavlink = json.loads((root / "t" / "config.json").read_text())["mavlink"]
    assert (mavlink["connect"], mavlink["connects"], mavlink["system_id"], mavlink["system_ids"]) == (
        url, [url], 1, [2])
    for args, says in (
            (("--connect", url, "--connect", url), f"--connect {url} is given for vehicles 1 and 2"),
            (("--connect", url, "--connect", url, "--sysid", "3", "--sysid", "3"), "--sysid 3 is given twice"),
            (("--connect", url, "--connect", other, "--sysid", "1"), "--sysid given 1 times for 2 vehicles"),
            (("--connect", url, "--connect", other, "--sysid", "0", "--sysid", "2"), "--sysid 0: a MAVLink system id is"),
            (("--connect", url, "--connect", other, "--sysid", "1", "--sysid", "256"), "--sysid 256: a MAVLink system id"),
            (("--connect", url, "--connect", other, "--sysid", "1", "--sysid", "255"), "that is uavq's own system id"),
            (("--connect", "udpin:0.0.0.0:14550", "--connect", "udpin:0.0.0.0:14550", "--sysid", "1", "--sysid", "2"),
             "only a TCP link"),
            (("--connect", url, "--connect", url, "--sysid", "1", "--sysid", "2", "--mocap", "udp:5005",
              "--mocap-body", "a", "--mocap-body", "b"), "with --mocap: a pose"),
    ):
        assert_one_line_error(cli("init", "u", *team[2:], *args), 2, says)
        assert not (root / "u").exists()
    assert_one_line_error(cli("init", "u", "--sysid", "1"), 2, "the simulator has no MAVLink system ids")
    # a different pair of vehicles in the same session: overridden at train-episode, checked the same way
    journal_before = (root / "t" / "journal.jsonl").read_bytes()
    assert_one_line_error(cli("train-episode", "t", "--sysid", "1"), 2, "--sysid given 1 times for a team of 2")
    assert_one_line_error(cli("train-episode", "t", "--sysid", "4", "--sysid", "4"), 2, "--sysid 4 is given twice")
    assert_one_line_error(cli("train-episode", "t", "--sysid", "4", "--sysid", "300"), 2, "--sysid 300")
    assert_one_line_error(cli("train-episode", "t", "--backend", "sim", "--sysid", "4", "--sysid", "5"), 2,
                          "the simulator has no MAVLink system ids")
    assert (root / "t" / "journal.jsonl").read_bytes() == journal_before  # nothing flown, nothing written
    # without --sysid, a session's config has no system ids at all (its config.json is as it always was)
    assert cli("init", "one", "--backend", "mavlink", "--connect", url).exit_code == 0
    assert not {"system_id", "system_ids"} & set(json.loads((root / "one" / "config.json").read_text())["mavlink"])
    assert_one_line_error(cli("train-episode", "one", "--sysid", "1", "--sysid", "2"), 2,
                          "--sysid given 2 times for a session of 1 vehicle")
    assert_one_line_error(cli("fly-policy", "one", "--sysid", "0"), 2, "--sysid 0: a MAVLink system id is 1 to 255")
    assert_one_line_error(cli("fly-policy", "one", "--sysid", "255"), 2, "that is uavq's own system id")


def test_a_team_behind_one_router_learns_the_room_each_vehicle_flown_by_its_own_setpoints_only(root, fleet):
    v1 = fleet.start("--sysid", "1")
    v2 = fleet.start("--sysid", "2", "--start-n", str(V2_AT_NED[0]), "--start-e", str(V2_AT_NED[1]))
    with Router([v1.port, v2.port]) as router:
        # one vehicle picked out of the router by its id; a wrong id names the ids heard there
        r = uavq(root, "init", "one", "--backend", "mavlink", "--connect", router.url, "--sysid", "2")
        assert r.returncode == 0, r.stderr
        r = uavq(root, "preflight", "one", "--json")
        assert json.loads(r.stdout)["system_id"] == 2, (r.stdout, r.stderr)
        assert uavq(root, "init", "wrong", "--backend", "mavlink", "--connect", router.url, "--sysid", "9",
                    "--heartbeat-timeout", "3").returncode == 0
        r = uavq(root, "preflight", "wrong", "--json")
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode != 0 and len(lines) == 1, r.stderr
        assert "no HEARTBEAT from system 9" in lines[0] and "systems 1, 2 (--sysid)" in lines[0], lines[0]

        r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
                 "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
                 "--connect", router.url, "--connect", router.url, "--sysid", "1", "--sysid", "2")
        assert r.returncode == 0, r.stderr
        before = max(router.addressed)  # the preflights' connections: the team's are numbered after them
        # a few rounds show the addressing (the SITL test below learns the room to its proof behind the router)
        r = uavq(root, "train-episode", "t", "--max-steps", "8", "--quiet")
        assert r.returncode == 0, r.stderr
        assert "vehicle 2: room frame anchored here: cell 3,1 at local NED N 7.00 E -3.00" in r.stderr, r.stderr
        recs = journal_records(root, "t")
        assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}
        assert not [x for x in recs if x.get("t") == "lost"]
        assert uavq(root, "check", "t").returncode == 0
        # uavq's side: each of the team's connections addressed its setpoints and commands to one system, and
        # the two connections to the two systems
        for kind in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"):
            targets = {c: t for c, t in router.clients_addressing(kind).items() if c > before}
            assert sorted(tuple(t) for t in targets.values()) == [(1,), (2,)], (kind, targets)

    # the vehicles' side: each was sent the other's setpoints (the router forwards everything) and executed
    # only its own: it landed over its own last committed cell, in its own frame
    cells = {1: (1, 1), 2: (3, 1)}
    for x in recs:
        if x.get("t") in ("step", "return"):
            cells[x["vehicle"]] = tuple(x["s2"])
    for v, me, other, (n0, e0), start in ((v1, 1, 2, (0.0, 0.0), (1, 1)), (v2, 2, 1, V2_AT_NED, (3, 1))):
        v.final_state()  # stopped: its exit event is written
        exit_event = [e for e in v.events() if e["event"] == "exit"][-1]
        state, ignored = exit_event["state"], exit_event["not_for_me"]
        assert ignored.get(f"SET_POSITION_TARGET_LOCAL_NED {other}", 0) > 0, ignored
        assert ignored.get(f"COMMAND_LONG {other}", 0) > 0, ignored
        assert not [k for k in ignored if k.endswith(f" {me}")], ignored
        assert not state["armed"] and state["d_m"] == 0.0
        cell = cells[me]
        want_e, want_n = e0 + (cell[0] - start[0]), n0 + (cell[1] - start[1])  # x east, y north, 1 m cells
        assert abs(state["e_m"] - want_e) < 0.45 and abs(state["n_m"] - want_n) < 0.45, (state, cell)


# Both vehicles of the SITL router test run at 4x, not the shared vehicles' 10x: behind one router every link
# receives both vehicles' telemetry, and at 10x that is twenty vehicles' worth for uavq to decode per link, and for
# the test's router thread to copy, on a loaded 2-core machine. There it fell behind (2 of 3 full runs on
# 2026-12-25): positions reached uavq seconds late, in bursts, moves began with the vehicle already at their
# target, one lasted 202 s of the vehicle's clock, and both batteries ran out. A real router at 1x carries a tenth.
ROUTER_SPEEDUP = 4.0


@pytest.mark.sitl
@pytest.mark.xdist_group("sitl-ardupilot")
def test_two_arducopters_behind_one_router_learn_the_room_by_their_system_ids(root, autopilots):
    """The same on ArduCopter's own firmware: a vehicle with system id 1 and one booted with MAV_SYSID 2, 2 m
    east of it in one world, both behind the Router: ArduCopter's own MAVLink routing leaves aside what is
    addressed to the other (tests/test_sitl_team.py flies the pair on a link each)."""
    from concurrent.futures import ThreadPoolExecutor

    from sitl import HOME, home_offset
    from test_sitl import assert_landed_and_disarmed, uavq as sitl_uavq

    lat, lon = (float(v) for v in HOME.split(",")[:2])  # where a fresh vehicle stands
    v1 = autopilots("ardupilot", fresh=True, speedup=ROUTER_SPEEDUP)
    v2 = autopilots("ardupilot", speedup=ROUTER_SPEEDUP, home=home_offset(lat, lon, 584.0, 0.0, 2.0),
                    MAV_SYSID=2)  # cell 3,1
    for ap, name in ((v1, "v1"), (v2, "v2")):
        assert sitl_uavq(root, "init", name, "--backend", "mavlink", "--connect", ap.url).returncode == 0
    with ThreadPoolExecutor(2) as pool:  # both EKFs converge at once (a SITL's clock starts with its first link)
        done = list(pool.map(lambda name: run_uavq(root, "preflight", name, "--wait", "150"), ["v1", "v2"]))
    for r in done:
        assert r.returncode == 0, (r.stdout, r.stderr)
    with Router([int(v1.url.rsplit(":", 1)[1]), int(v2.url.rsplit(":", 1)[1])]) as router:
        r = sitl_uavq(root, "init", "t", "--grid", "3x3", "--vehicles", "2", "--start", "1,1", "--start", "3,1",
                      "--planning", "rmax", "--epsilon", "0", "--move", "trajectory", "--backend", "mavlink",
                      "--connect", router.url, "--connect", router.url, "--sysid", "1", "--sysid", "2")
        assert r.returncode == 0, r.stderr
        r = sitl_uavq(root, "train-episode", "t", "--until-converged", "--quiet", timeout=240)
        assert r.returncode == 0, r.stderr
        assert "proved optimal" in r.stdout, r.stdout
        assert "(system 2)" in r.stderr, r.stderr  # vehicle 2's link found ArduCopter 2 through the router
        for kind in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"):
            targets = router.clients_addressing(kind)
            assert sorted(tuple(t) for t in targets.values()) == [(1,), (2,)], (kind, targets)
    assert uavq(root, "check", "t").returncode == 0
    recs = journal_records(root, "t")
    assert {x["vehicle"] for x in recs if x.get("t") == "step"} == {1, 2}
    assert not [x for x in recs if x.get("t") == "lost"]
    for ap in (v1, v2):
        assert_landed_and_disarmed(ap)
