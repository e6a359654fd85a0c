"""A team on MAVLink (docs/teams.md): real `uavq` processes flying real mavsim processes over TCP on 127.0.0.1,
one autopilot per vehicle; the Fleet's rounds flown side by side; a vehicle killed mid-move."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time

import pytest

from conftest import journal_records, run_uavq as uavq, subprocess_env, uavq_argv
from mavlink_helpers import bounded_fleet

pytestmark = pytest.mark.mavlink

TEST_BOUND_S = 240  # a hang guard (SIGALRM), generous under load
# vehicle 2 sits somewhere on its own local NED frame: the team anchors its room frame where it stands
V2_AT_NED = (7.0, -3.0)


@pytest.fixture
def fleet(tmp_path):
    with bounded_fleet(tmp_path, TEST_BOUND_S) as f:
        yield f


RMAX = ("--planning", "rmax", "--epsilon", "0")


def init_team(root, urls, learning=RMAX):
    r = uavq(root, "init", "t", "--grid", "3x3", "--vehicles", str(len(urls)), "--start", "1,1", "--start", "3,1",
             *learning, "--move", "trajectory", "--backend", "mavlink", *[a for u in urls for a in ("--connect", u)])
    assert r.returncode == 0, r.stderr


def held_cells(records, n=2):
    """Each vehicle's cell after the journal's committed moves (steps and flights back)."""
    cells = {1: (1, 1), 2: (3, 1)}
    for r in records:
        if r.get("t") in ("step", "return"):
            cells[r["vehicle"]] = tuple(r["s2"])
    return cells


def test_a_team_of_two_learns_the_room_side_by_side_each_anchored_where_it_stands(root, fleet):
    v1 = fleet.start()
    v2 = fleet.start("--start-n", str(V2_AT_NED[0]), "--start-e", str(V2_AT_NED[1]))
    init_team(root, [v1.url, v2.url])
    cfg = json.loads((root / "t" / "config.json").read_text())
    assert cfg["mavlink"]["connect"] == v1.url and cfg["mavlink"]["connects"] == [v2.url]

    r = uavq(root, "train-episode", "t", "--until-converged", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "proved optimal" in r.stdout, r.stdout
    assert "vehicle 2: room frame anchored here: cell 3,1 at local NED N 7.00 E -3.00" in r.stderr, r.stderr
    recs = journal_records(root, "t")
    assert {r["vehicle"] for r in recs if r.get("t") == "step"} == {1, 2}
    assert not [r for r in recs if r.get("t") == "lost"]
    assert uavq(root, "check", "t").returncode == 0

    # each vehicle landed over its last committed cell, in its own frame: vehicle 2's cell 3,1 is where it stood
    cells = held_cells(recs)
    for v, (n0, e0), start in ((v1, (0.0, 0.0), (1, 1)), (v2, V2_AT_NED, (3, 1))):
        state = v.final_state()
        assert not state["armed"] and state["d_m"] == 0.0
        cell = cells[1 if v is v1 else 2]
        # the grid's x axis is east (heading 90), y north; cells 1 m apart
        want_e, want_n = e0 + (cell[0] - start[0]), n0 + (cell[1] - start[1])
        assert abs(state["e_m"] - want_e) < 0.45 and abs(state["n_m"] - want_n) < 0.45, (state, cell)


class _Rendezvous:
    """A backend whose move returns only once every vehicle of the round has started its own: flown one after
    another, the first would wait for the second until its deadline and fail."""

    def __init__(self, barrier, timeout_s):
        self.barrier, self.timeout_s = barrier, timeout_s

    def fly_move(self, target, tag):
        from uavq_cli.flight import Move

        self.barrier.wait(timeout=self.timeout_s)
        return Move(target_m=(0.0, 0.0), flight_time_s=1.0, trajectory=None, end_pos_m=(0.0, 0.0),
                    end_vel_mps=(0.0, 0.0))

    def interrupt(self, on=True):
        pass

    def close(self):
        pass


def test_the_fleet_flies_a_rounds_moves_at_the_same_time_on_real_vehicles_and_in_turn_on_the_simulator():
    from uavq_cli.backend import Fleet
    from uavq_cli.flight import Move

    barrier = threading.Barrier(3)
    out = Fleet([_Rendezvous(barrier, 60.0) for _ in range(3)], parallel=True).fly_round(
        [(v, (1, 1), (1, 0)) for v in range(3)])  # (returns as soon as all three have started)
    assert all(isinstance(o, Move) for o in out), out
    barrier = threading.Barrier(2)
    out = Fleet([_Rendezvous(barrier, 0.2) for _ in range(2)]).fly_round([(v, (1, 1), (1, 0)) for v in range(2)])
    assert all(isinstance(o, threading.BrokenBarrierError) for o in out), out  # one after another: never met


@pytest.mark.parametrize("on_loss", ["land-all", "continue"])
def test_a_vehicle_killed_mid_move_is_lost_and_nothing_committed_is(root, fleet, on_loss):
    v1 = fleet.start()
    # vehicle 2's autopilot SIGKILLs itself 20 s (its own clock, 2 s of wall time at 10x) after arming: after its
    # take-off and a few moves even if uavq stalls a second meanwhile, and long before the room is proved (28
    # rounds of at least 1.4 s each); vehicle 1 is then in its first episode (22 steps)
    v2 = fleet.start("--die-after-s", "20")
    init_team(root, [v1.url, v2.url])
    r = uavq(root, "train-episode", "t", "--until-converged", "--on-vehicle-loss", on_loss)
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "vehicle 2 was lost: link lost" in errors[0], errors[0]
    assert "put vehicle 2 back on cell" in errors[0] and errors[0].endswith("NOT CONFIRMED SAFE: watch it, and take "
                                                                             "over with the RC transmitter or a "
                                                                             "ground station if it is still flying")
    assert v2.proc.wait(30) == -signal.SIGKILL

    recs = journal_records(root, "t")
    lost = [r for r in recs if r.get("t") == "lost"]
    assert len(lost) == 1 and lost[0]["vehicle"] == 2 and lost[0]["reason"] == "link_lost", lost
    assert lost[0]["safe"] is False  # a lost link: nobody knows where it is
    # the move in flight was not committed: vehicle 2 holds the cell it left, and nothing of it came after
    v2_moves = [r for r in recs if r.get("t") in ("step", "return") and r["vehicle"] == 2]
    assert v2_moves and recs.index(v2_moves[-1]) < recs.index(lost[0])
    assert tuple(v2_moves[-1]["s2"]) == tuple(lost[0]["s"])
    assert uavq(root, "check", "t").returncode == 0
    status = json.loads(uavq(root, "status", "t", "--json").stdout)
    assert status["total_steps"] == sum(1 for r in recs if r.get("t") == "step")
    # status names the lost vehicle and why, after the run's closing snapshot too
    assert status["vehicles"][1]["lost"]["reason"] == "link_lost" and "lost" not in status["vehicles"][0]
    text = uavq(root, "status", "t").stdout
    assert "LOST in round" in text and "(link_lost)" in text, text

    v1_after = [r for r in recs[recs.index(lost[0]):] if r.get("t") == "step" and r["vehicle"] == 1]
    if on_loss == "continue":
        # vehicle 1 flew on alone to the end of its episode, then back to its start
        assert v1_after and v1_after[-1]["done"], v1_after[-1:]
        assert held_cells(recs)[1] == (1, 1)
        # it never flew into the cells vehicle 2 may still be in
        v1_cells = {tuple(x["s2"]) for x in recs[recs.index(lost[0]):] if x.get("vehicle") == 1 and "s2" in x}
        assert not v1_cells & {tuple(lost[0]["s"]), tuple(lost[0]["s2"])}
        assert "the others flew on and landed" in errors[0]
    else:
        assert not v1_after and "every other vehicle landed" in errors[0]
    state = v1.final_state()
    assert not state["armed"] and state["d_m"] == 0.0
    if on_loss == "continue":
        return
    # a new battery in each, each put back on its cell: the next train-episode flies both again from there
    held = held_cells(recs)
    v1b, v2b = fleet.start(), fleet.start()
    r = uavq(root, "train-episode", "t", "--max-steps", "2", "--quiet", "--connect", v1b.url, "--connect", v2b.url)
    assert r.returncode == 0, r.stderr
    assert (f"vehicle 2: room frame anchored here: cell {held[2][0]},{held[2][1]}" in r.stderr
            and f"vehicle 1: room frame anchored here: cell {held[1][0]},{held[1][1]}" in r.stderr), r.stderr
    after = journal_records(root, "t")[len(recs):]
    # each vehicle's first move of the run is from the cell it held (a team's rule may have one wait a round
    # for a cell the other is leaving, so which of them flew in the run's first round is not fixed)
    first: dict = {}
    for x in after:
        if x.get("t") in ("step", "return"):
            first.setdefault(x["vehicle"], tuple(x["s"]))
    assert first and all(first[v] == tuple(held[v]) for v in first), (first, held)
    status = json.loads(uavq(root, "status", "t", "--json").stdout)
    assert not [v for v in status["vehicles"] if "lost" in v]  # both flew again
    assert uavq(root, "check", "t").returncode == 0


def test_a_vehicle_whose_battery_runs_low_lands_and_frees_its_cells_while_the_other_flies_on(root, fleet):
    v1 = fleet.start()
    v2 = fleet.start("--battery-low-after-s", "20")  # 20 s of its clock after arming: a few moves in
    init_team(root, [v1.url, v2.url])
    r = uavq(root, "train-episode", "t", "--until-converged", "--on-vehicle-loss", "continue")
    assert r.returncode == 1, (r.stdout, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "vehicle 2 was lost" in errors[0] and "battery" in errors[0], errors
    assert "NOT CONFIRMED SAFE" not in errors[0]  # it landed: uavq saw it disarm
    recs = journal_records(root, "t")
    lost = [x for x in recs if x.get("t") == "lost"]
    assert [(x["vehicle"], x["reason"], x["safe"]) for x in lost] == [(2, "low_battery", True)], lost
    assert tuple(held_cells(recs[:recs.index(lost[0])])[2]) == tuple(lost[0]["s"])
    assert uavq(root, "check", "t").returncode == 0
    for v in (v1, v2):
        state = v.final_state()
        assert not state["armed"] and state["d_m"] == 0.0


def test_ctrl_c_lands_every_vehicle_of_the_team_and_commits_what_landed(root, fleet):
    v1, v2 = fleet.start(), fleet.start()
    init_team(root, [v1.url, v2.url], learning=("--epsilon", "0.5"))  # 1000 episodes: it is still flying at the ^C
    p = subprocess.Popen(uavq_argv("train-episode", "t", "-n", "1000", "--quiet"), env=subprocess_env(root),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and sum(1 for r in journal_records(root, "t") if r.get("t") == "step") < 2:
            assert p.poll() is None, p.communicate()
            time.sleep(0.02)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert uavq(root, "check", "t").returncode == 0
    assert not [r for r in journal_records(root, "t") if r.get("t") == "lost"]  # Ctrl-C is not a loss
    for v in (v1, v2):
        state = v.final_state()
        assert not state["armed"] and state["d_m"] == 0.0


def test_a_team_s_links_are_one_per_vehicle_at_init_and_at_train_episode(cli, root):
    from conftest import assert_one_line_error

    urls = ["tcp:127.0.0.1:9", "tcp:127.0.0.1:19"]
    assert cli("init", "t", "--vehicles", "2", "--backend", "mavlink", "--connect", urls[0], "--connect",
               urls[1]).exit_code == 0
    cfg = json.loads((root / "t" / "config.json").read_text())
    assert (cfg["mavlink"]["connect"], cfg["mavlink"]["connects"]) == (urls[0], urls[1:])
    journal_before = (root / "t" / "journal.jsonl").read_bytes()
    assert_one_line_error(cli("train-episode", "t", "--connect", urls[0]), 2, "--connect given 1 times for a team of 2")
    assert_one_line_error(cli("train-episode", "t", "--on-vehicle-loss", "panic"), 2, "choose land-all or continue")
    assert_one_line_error(cli("preflight", "t"), 2, "preflight checks one vehicle")
    assert_one_line_error(cli("train-episode", "t", "--connect", urls[0], "--connect", urls[0]), 2,
                          f"--connect {urls[0]} is given for vehicles 1 and 2")
    assert_one_line_error(cli("init", "u", "--vehicles", "2", "--backend", "mavlink", "--connect", urls[0],
                              "--connect", urls[0]), 2, f"--connect {urls[0]} is given for vehicles 1 and 2")
    assert not (root / "u").exists()
    assert (root / "t" / "journal.jsonl").read_bytes() == journal_before  # nothing flown, nothing written
    # a one-vehicle session's config has no per-vehicle lists (its config.json is as it always was)
    assert cli("init", "one", "--backend", "mavlink", "--connect", urls[0]).exit_code == 0
    assert set(json.loads((root / "one" / "config.json").read_text())["mavlink"]) >= {"connect"}
    assert not {"connects", "mocap_bodies"} & set(json.loads((root / "one" / "config.json").read_text())["mavlink"])
    assert_one_line_error(cli("train-episode", "one", "--connect", urls[0], "--connect", urls[1]), 2,
                          "--connect given 2 times for a session of one vehicle")
