"""A team of vehicles learning one room (docs/teams.md), on the simulator: init's starts, the reservations that
keep vehicles apart (checked from the journal over many seeds and rooms), the yield rule that breaks
deadlocks without ever learning a "blocked by a drone" transition, and a team session stopped and resumed
anywhere equal to one flown in one go, its journal replayed by check and rebuild."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

from conftest import assert_one_line_error, load, make_session, state_of, assert_same_state
from uavq_cli.backend import make_backend
from uavq_cli.integrity import check_session
from uavq_cli.session import open_for_training
from uavq_cli.team import cell_distance, vehicle_starts
from uavq_cli.training import plan_round, train


def _train(root, name, **kw):
    with open_for_training(root, name) as s, make_backend(s.config) as be:
        return train(s, be, **kw)


def _records(root, name):
    lines = (root / name / "journal.jsonl").read_text().splitlines()
    return [json.loads(line[9:]) for line in lines[1:]]


# ---------------------------------------------------------------------------------------------- init

def test_init_spreads_starts_and_a_one_vehicle_config_has_no_team_key(cli, root):
    r = cli("init", "t", "--vehicles", "4", "--grid", "6x6")
    assert r.exit_code == 0, r.output
    cfg = json.loads((root / "t" / "config.json").read_text())
    starts = [tuple(cfg["grid"]["start"])] + [tuple(c) for c in cfg["team"]["starts"]]
    assert len(set(starts)) == 4 and (6, 6) not in starts
    assert min(cell_distance(a, b) for i, a in enumerate(starts) for b in starts[i + 1:]) >= 2  # spread out
    assert cli("init", "one").exit_code == 0
    assert "team" not in json.loads((root / "one" / "config.json").read_text())
    assert cfg["team"]["rule"] == "wait"  # a new team's default rule
    assert cli("init", "n", "--vehicles", "2", "--team-rule", "naive").exit_code == 0
    # naive is what a team from before the rules has: no key, so its config.json (and journal seal) stay as they were
    assert "rule" not in json.loads((root / "n" / "config.json").read_text())["team"]
    assert load(root, "n").config.team.rule == "naive"


@pytest.mark.parametrize("args,says", [
    (["--vehicles", "2", "--start", "1,1", "--start", "1,1"], "same cell"),
    (["--vehicles", "2", "--start", "1,1", "--start", "5,5"], "is the goal"),
    (["--vehicles", "2", "--start", "1,1", "--start", "3,3", "--obstacle", "3,3"], "obstacle"),
    (["--vehicles", "3", "--start", "1,1", "--start", "2,2"], "--start given 2 times for 3 vehicles"),
    (["--vehicles", "2", "--start", "1,1", "--start", "2,2", "--separation", "2"], "nearer than 2 cells"),
    (["--vehicles", "2", "--start", "1,1", "--start", "9,9"], "not a cell of the room"),
    (["--vehicles", "9", "--grid", "3x3", "--separation", "2"], "no free cells for 9 vehicles"),
    (["--separation", "2"], "--separation is for a team"),
    (["--vehicles", "2", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14550"],
     "--connect given 1 times for 2 vehicles"),
    (["--vehicles", "2", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14550", "--connect",
      "udpin:127.0.0.1:14560", "--connect", "udpin:127.0.0.1:14570"], "--connect given 3 times for 2 vehicles"),
    (["--vehicles", "2", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14550", "--connect",
      "udpin:127.0.0.1:14560", "--mocap", "udp:5005", "--mocap-body", "a"], "one --mocap-body per vehicle"),
    (["--team-rule", "wait"], "--team-rule is for a team"),
    (["--vehicles", "2", "--team-rule", "polite"], "--team-rule polite: expected one of naive, wait, claims"),
])
def test_init_refuses_starts_that_are_not_free_distinct_and_apart(cli, root, args, says):
    r = cli("init", "t", *args)
    assert_one_line_error(r, 2, says)
    assert not (root / "t").exists()


def test_a_team_on_mavlink_is_refused_a_link_count_that_is_not_one_per_vehicle(cli, root):
    assert cli("init", "t", "--vehicles", "2").exit_code == 0
    assert_one_line_error(cli("train-episode", "t", "--backend", "mavlink", "--connect", "udpin:127.0.0.1:14550"), 2,
                          "--connect given 1 times for a team of 2 vehicles")
    assert (root / "t" / "journal.jsonl").read_bytes().count(b"\n") == 1  # the header alone: nothing flown


# ---------------------------------------------------------------------------------------------- never meet

ROOMS = [
    {"grid": {"width": 4, "height": 4, "goal": [4, 4]}},
    {"grid": {"width": 5, "height": 5, "obstacles": [[3, 2], [3, 3], [3, 4]]}},
    {"grid": {"width": 3, "height": 6, "goal": [3, 6], "obstacles": [[2, 3]]}},
    {"grid": {"width": 6, "height": 6, "goal": [6, 6]}},
    {"grid": {"width": 3, "height": 3, "levels": 3, "start": [1, 1, 1], "goal": [3, 3, 3]}},  # with levels
]


def _never_closer(records, starts, separation):
    """From the journal alone: no committed move of any vehicle ends nearer than ``separation`` to a cell
    another vehicle holds (its last committed cell) at that moment; a learning step's transition is the
    room's own. The vehicles' moves and returns counted."""
    held = list(starts)
    moves = 0
    for rec in records:
        v = rec["vehicle"] - 1
        assert tuple(rec["s"]) == held[v], rec
        s2 = tuple(rec["s2"])
        for w, c in enumerate(held):
            if w != v:
                assert cell_distance(s2, c) >= separation, (rec, held)
        held[v] = s2
        moves += 1
    return moves


@pytest.mark.parametrize("room", range(len(ROOMS)))
@pytest.mark.parametrize("vehicles,separation", [(2, 1), (3, 1), (4, 1), (2, 2)])
def test_no_committed_move_enters_a_cell_another_vehicle_holds(root, room, vehicles, separation):
    from uavq_cli.cli.create import _build_config
    from uavq_cli.session import create_session
    from uavq_cli.team import spread_starts

    base = _build_config({**ROOMS[room]})
    try:
        starts = spread_starts(base.grid.to_grid(), base.grid.start, vehicles, separation)
    except ValueError:
        pytest.skip("the room has no room for this team")
    for seed in range(3):
        name = f"r{room}-{vehicles}-{separation}-{seed}"
        cfg = _build_config({**ROOMS[room], "learning": {"seed": seed},
                             "team": {"vehicles": vehicles, "separation": separation,
                                      "starts": [list(c) for c in starts[1:]]}})
        create_session(root, name, cfg)
        _train(root, name, episodes=4)
        recs = _records(root, name)
        assert _never_closer(recs, starts, separation) == len(recs)
        steps = [r for r in recs if r["t"] == "step"]
        assert {r["vehicle"] for r in steps} == set(range(1, vehicles + 1))  # every vehicle learned
        s = load(root, name)
        assert len(s.episodes) >= 4 and s.total_steps == len(steps)


# ---------------------------------------------------------------------------------------------- deadlocks

def _corridor(root, q_east=1.0):
    """A 4x1 corridor, goal at its east end; vehicle 1 at 1,1, vehicle 2 at 2,1, ε = 0 and vehicle 1's
    greedy action East (into vehicle 2's cell)."""
    make_session(root, "c", grid={"width": 4, "height": 1, "start": [1, 1], "goal": [4, 1]},
                 learning={"epsilon": 0.0}, team={"vehicles": 2, "starts": [[2, 1]]})
    s = open_for_training(root, "c")
    s.q[0, 0, 3] = q_east  # (1,1) East
    return s


def test_a_blocked_vehicle_yields_to_the_rooms_own_transition_never_a_blocked_one(root):
    s = _corridor(root)
    try:
        moves = plan_round(s)
        m1 = next(m for m in moves if m.v == 0)
        # East is refused (vehicle 2 holds 2,1): in a corridor every other action runs into a wall, so it
        # stays, and what it learns is that wall, the room's own transition
        assert m1.a != 3 and m1.s2 == (1, 1) == s.grid.step((1, 1), m1.a)
        assert all(m.s2 != (1, 1) for m in moves if m.v == 1)  # and nobody enters its cell
    finally:
        s.close()


def test_a_yielding_vehicle_makes_way_rather_than_holding_its_cell(root):
    # vehicle 1 has finished at the goal 3,3 and flies back; vehicles 2 and 3 crowd the goal's neighbours and
    # want the goal: they move aside (not into a wall), and vehicle 1 gets out the next round
    make_session(root, "g", grid={"width": 3, "height": 3, "start": [1, 1], "goal": [3, 3]},
                 learning={"epsilon": 0.0}, team={"vehicles": 3, "starts": [[3, 1], [1, 3]]})
    s = open_for_training(root, "g")
    try:
        t1, t2, t3 = s.tracks
        t1.cell, t1.episode = (3, 3), 2   # back from the goal: k = 0 away from its start
        t2.cell, t3.cell = (3, 2), (2, 3)
        s.q[2, 1, 0] = 50.0  # 3,2 North, to the goal
        s.q[1, 2, 3] = 50.0  # 2,3 East, to the goal
        moves = {m.v: m for m in plan_round(s)}
        assert 0 not in moves  # boxed in this round: it waits
        assert moves[1].s2 != (3, 2) and moves[1].s2 != (3, 3)
        assert moves[2].s2 != (2, 3) and moves[2].s2 != (3, 3)
    finally:
        s.close()


def test_a_boxed_in_vehicle_waits_and_its_draws_are_undone(root):
    # vehicle 1 in the middle of a 3x3 room, the other four on its four sides: no action of its is free
    make_session(root, "b", grid={"width": 3, "height": 3, "start": [2, 2], "goal": [3, 3]},
                 team={"vehicles": 5, "starts": [[1, 2], [3, 2], [2, 1], [2, 3]]})
    s = open_for_training(root, "b")
    try:
        before = s.tracks[0].rng.bit_generator.state
        moves = plan_round(s)
        assert 0 not in [m.v for m in moves]  # it waits: a wait is not a step
        assert s.tracks[0].rng.bit_generator.state == before  # and draws nothing
        assert moves and all(m.s2 == s.grid.step(m.s, m.a) and m.s2 != (2, 2) for m in moves)
        targets = [m.s2 for m in moves if m.s2 != m.s]
        assert len(targets) == len(set(targets))  # no two bound for one cell
    finally:
        s.close()


# ---------------------------------------------------------------------------------------------- the rules

def _face_to_face(root, rule):
    """Vehicles 1 at 2,2 and 2 at 3,2 in a 3x3 room, ε = 0, each one's greedy move into the other's cell."""
    make_session(root, rule, grid={"width": 3, "height": 3, "start": [2, 2], "goal": [3, 3]},
                 learning={"epsilon": 0.0}, team={"vehicles": 2, "starts": [[3, 2]], "rule": rule})
    s = open_for_training(root, rule)
    s.q[1, 1, 3] = 5.0  # 2,2 East
    s.q[2, 1, 1] = 5.0  # 3,2 West
    return s


@pytest.mark.parametrize("rule", ["naive", "wait"])
def test_two_vehicles_that_want_each_others_cells_yield_both_naive_and_one_waits_by_the_wait_rule(root, rule):
    s = _face_to_face(root, rule)
    try:
        state2 = s.tracks[1].rng.bit_generator.state
        moves = {m.v: m for m in plan_round(s)}
        assert moves[0].s2 not in ((2, 2), (3, 2))  # vehicle 1 (first to decide) makes way
        if rule == "naive":  # vehicle 2 too: next round both come back, and so on (a livelock)
            assert moves[1].s2 not in ((2, 2), (3, 2))
        else:  # vehicle 2 waits for the cell vehicle 1 is leaving: not a step, its draws undone
            assert 1 not in moves and s.tracks[1].rng.bit_generator.state == state2
    finally:
        s.close()


def _rmax_team(root, name, seed, vehicles, rule):
    from uavq_cli.cli.create import _build_config
    from uavq_cli.session import create_session
    from uavq_cli.team import spread_starts

    base = _build_config({"planning": {"mode": "rmax"}, "learning": {"epsilon": 0.0, "seed": seed}})
    starts = spread_starts(base.grid.to_grid(), base.grid.start, vehicles, 1)
    create_session(root, name, _build_config({"planning": {"mode": "rmax"}, "learning": {"epsilon": 0.0, "seed": seed},
                                              "team": {"vehicles": vehicles, "rule": rule,
                                                       "starts": [list(c) for c in starts[1:]]}}))


def test_the_naive_rule_can_livelock_and_the_wait_rule_proves_the_same_seed(root):
    # 5x5, rmax at ε 0, two vehicles, seed 20: under the naive rule the vehicles trade yields round after
    # round and the proof never comes (7,948 rounds in 8,000 steps when measured); waiting, it comes in ~70
    _rmax_team(root, "naive", 20, 2, "naive")
    _rmax_team(root, "wait", 20, 2, "wait")
    stuck = _train(root, "naive", episodes=1000, max_steps=600, stop_on_proof=True)
    s = load(root, "naive")
    assert stuck.stopped == "max_steps" and not s.proof().proved
    assert max(t.k for t in s.tracks) > 400  # an episode that does not end: the vehicles hold each other's ways
    done = _train(root, "wait", episodes=1000, max_steps=600, stop_on_proof=True)
    assert done.stopped == "proved" and load(root, "wait").round < 100


@pytest.mark.parametrize("vehicles,seeds", [(2, [0, 1, 2, 3, 10, 20]), (4, [0, 1, 9, 10, 22])])
def test_every_seed_proves_the_room_with_the_default_rule(root, vehicles, seeds):
    # rmax at ε 0 in the 5x5 room, seeds the naive rule fails among them (2 vehicles: 20; 4: 10 and 22)
    from uavq_cli.team import DEFAULT_TEAM_RULE

    for seed in seeds:
        _rmax_team(root, f"s{seed}", seed, vehicles, DEFAULT_TEAM_RULE)
        result = _train(root, f"s{seed}", episodes=100, max_steps=2000, stop_on_proof=True)
        s = load(root, f"s{seed}")
        assert result.stopped == "proved" and s.greedy_optimal_now(), (seed, result.stopped)
        assert s.round < 80, (seed, s.round)  # one vehicle needs ~103 moves


@pytest.mark.parametrize("rule,room,vehicles,separation", [("wait", 1, 2, 2), ("claims", 1, 3, 1)])
def test_the_rules_keep_vehicles_apart_and_resume_exactly(root, rule, room, vehicles, separation):
    from uavq_cli.cli.create import _build_config
    from uavq_cli.session import create_session
    from uavq_cli.team import spread_starts

    base = _build_config({**ROOMS[room]})
    starts = spread_starts(base.grid.to_grid(), base.grid.start, vehicles, separation)
    data = {**ROOMS[room], "planning": {"mode": "rmax"}, "learning": {"seed": room, "epsilon": 0.1},
            "team": {"vehicles": vehicles, "separation": separation, "rule": rule,
                     "starts": [list(c) for c in starts[1:]]}}
    for name in (f"ref{room}", f"bit{room}"):
        create_session(root, name, _build_config(data))
    _train(root, f"ref{room}", episodes=5)
    while len(load(root, f"bit{room}").episodes) < 5:
        _train(root, f"bit{room}", episodes=5 - len(load(root, f"bit{room}").episodes), max_steps=17)
    recs = _records(root, f"ref{room}")
    assert _never_closer(recs, starts, separation) == len(recs)
    assert (root / f"bit{room}" / "journal.jsonl").read_bytes() == (root / f"ref{room}" / "journal.jsonl").read_bytes()
    assert_same_state(state_of(load(root, f"bit{room}")), state_of(load(root, f"ref{room}")))
    report = check_session(root, f"bit{room}")
    assert all(f.status == "ok" for f in report.findings), report.findings
    if rule == "claims":  # the claims were in play: the same team under wait flies otherwise
        create_session(root, "w", _build_config({**data, "team": {**data["team"], "rule": "wait"}}))
        _train(root, "w", episodes=5)
        assert (root / "w" / "journal.jsonl").read_bytes() != (root / f"ref{room}" / "journal.jsonl").read_bytes()


# ---------------------------------------------------------------------------------------------- durable

@pytest.mark.parametrize("planning", [None, {"mode": "rmax"}])
def test_a_team_stopped_and_resumed_anywhere_equals_one_run_and_checks(root, cli, planning):
    extra = {"team": {"vehicles": 3, "starts": [[5, 1], [1, 5]]}, "learning": {"seed": 4}}
    if planning is not None:
        extra.update(planning=planning, learning={"seed": 4, "epsilon": 0.0})
    make_session(root, "ref", **extra)
    make_session(root, "bit", **extra)
    _train(root, "ref", episodes=24)
    rnd = random.Random(5)
    while len(load(root, "bit").episodes) < 24:
        left = 24 - len(load(root, "bit").episodes)
        _train(root, "bit", episodes=min(left, rnd.randint(1, 3)), max_steps=rnd.randint(1, 40))
    assert (root / "bit" / "journal.jsonl").read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()
    ref, bit = load(root, "ref"), load(root, "bit")
    assert_same_state(state_of(bit), state_of(ref))
    assert [t.to_json() for t in bit.tracks] == [t.to_json() for t in ref.tracks]
    for name in ("ref", "bit"):
        report = check_session(root, name)
        assert all(f.status == "ok" for f in report.findings), report.findings
    assert cli("rebuild", "bit").exit_code == 0
    assert [t.to_json() for t in load(root, "bit").tracks] == [t.to_json() for t in ref.tracks]
    # the journal: every record tagged, rounds in order, a round's first record naming the others in flight
    recs = _records(root, "ref")
    assert all("vehicle" in r and "round" in r for r in recs)
    assert any(r.get("plan") for r in recs) and any(r["t"] == "return" for r in recs)
    rounds = [r["round"] for r in recs]
    assert rounds == sorted(rounds) and ref.round == rounds[-1]
    status = json.loads(cli("status", "ref", "--json").stdout)
    assert [v["vehicle"] for v in status["vehicles"]] == [1, 2, 3]
    hist = cli("history", "ref").stdout.splitlines()
    assert hist[0].startswith("vehicle,episode,k,")


def test_a_damaged_team_record_is_named_by_check(root):
    make_session(root, "t", team={"vehicles": 2, "starts": [[5, 1]]})
    _train(root, "t", episodes=1)
    from conftest import chained_line

    path = root / "t" / "journal.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    rec = json.loads(lines[1][9:])
    rec["vehicle"] = 2 if rec["vehicle"] == 1 else 1  # the first step said to be the other vehicle's
    forged = chained_line(rec, lines[0])
    path.write_bytes(lines[0] + forged)
    report = check_session(root, "t")
    bad = [f for f in report.findings if f.status == "damaged"]
    assert any("vehicle 2 episode 1 step 0" in f.detail and "does not follow on" in f.detail for f in bad), bad


def test_vehicle_starts_are_the_configs(root):
    make_session(root, "t", team={"vehicles": 3, "starts": [[5, 1], [1, 5]]})
    s = load(root, "t")
    assert vehicle_starts(s.config) == [(1, 1), (5, 1), (1, 5)] == [t.start for t in s.tracks]
    assert len({t.rng.bit_generator.state["state"]["state"] for t in s.tracks}) == 3  # three streams


# ---------------------------------------------------------------------------------------------- reproduce

def test_reproduce_vehicles_reports_the_teams_elapsed_moves_beside_one_vehicles(cli):
    r = cli("reproduce", "--planning", "rmax", "--epsilon", "0", "--vehicles", "2", "--seeds", "3", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    rows = d["per_seed"]
    assert [row["seed"] for row in rows] == [0, 1, 2]
    assert d["seeds_converged"] == 3 and d["one_vehicle"]["seeds_converged"] == 3
    team = [row["team"] for row in rows]
    # elapsed moves: side by side counted once, so fewer than both vehicles' moves, and at least each one's
    assert all(max(t["per_vehicle"]) <= t["moves"] < t["steps"] == sum(t["per_vehicle"]) for t in team)
    assert d["until_converged"]["moves"]["median"] == float(np.median([t["moves"] for t in team]))
    one = [row["one"]["moves"] for row in rows]
    assert d["elapsed_ratio_median"] == round(float(np.median([t["moves"] for t in team]) / np.median(one)), 4)
    assert d["elapsed_ratio_median"] < 0.75  # two vehicles learn the room in well under one's time
    assert_one_line_error(cli("reproduce", "--vehicles", "2", "--move", "pid"), 2, "--vehicles")


def test_the_gymnasium_environment_refuses_a_team_session_and_config_lists_the_team(root, cli):
    from uavq_cli.errors import InvalidConfig

    make_session(root, "t", team={"vehicles": 2, "starts": [[5, 1]]})
    gym = pytest.importorskip("gymnasium")  # noqa: F841
    from uavq_cli.env import RoomEnv

    with pytest.raises(InvalidConfig, match="a team of 2 vehicles"):
        RoomEnv(session=(root, "t"))
    r = cli("config", "t", "--json")
    assert r.exit_code == 0, r.output
    assert '"team"' in r.stdout and '"vehicles"' in r.stdout


def test_a_team_s_status_makes_no_one_vehicle_estimate_of_the_moves_left(cli, root):
    """status's moves left go on with one vehicle's learning; for a team it says plainly there is no estimate
    rather than print one vehicle's number. Its flown seconds are every vehicle's together, and each
    vehicle's own (its own battery) is said beside them."""
    assert cli("init", "t", "--vehicles", "2").exit_code == 0
    assert cli("train-episode", "t", "-n", "1", "--quiet").exit_code == 0
    r = cli("status", "t", "--json")
    assert r.exit_code == 0, r.output
    flight = json.loads(r.output)["flight"]
    assert flight["left"]["moves"] is None and "team" in flight["left"]["basis"]
    s = load(root, "t")
    assert flight["moves_flown"] == s.total_steps and abs(flight["flown_s"] - s.total_flight_s) < 0.01
    # each vehicle flies on a battery of its own: its own seconds, which add up to the team's
    per = flight["vehicles"]
    assert [v["vehicle"] for v in per] == [1, 2] and all(v["flown_s"] > 0 for v in per)
    assert abs(sum(v["flown_s"] for v in per) - flight["flown_s"]) < 0.01
    text = cli("status", "t").output
    assert "each vehicle" in text and "vehicle 2 " in text
    assert cli("init", "one").exit_code == 0  # one vehicle: no per-vehicle block (its JSON as before)
    assert "vehicles" not in json.loads(cli("status", "one", "--json").output)["flight"]


@pytest.mark.parametrize("rule", ["wait", "claims"])
def test_a_team_s_status_says_its_separation_and_rule(cli, root, rule):
    assert cli("init", "t", "--vehicles", "2", "--separation", "2", "--team-rule", rule).exit_code == 0
    r = cli("status", "t", "--json")
    assert json.loads(r.output)["team"] == {"separation": 2, "rule": rule}
    assert f"2 vehicles, separation 2, rule {rule}" in cli("status", "t").output


def test_a_team_s_show_q_says_where_every_vehicle_is_on_the_one_table(cli, root):
    assert cli("init", "t", "--vehicles", "3", "--grid", "4x4").exit_code == 0
    assert cli("train-episode", "t", "-n", "1", "--quiet").exit_code == 0
    s = load(root, "t")
    cells = [tuple(t.cell) for t in s.tracks]
    data = json.loads(cli("show-q", "t", "--json").output)
    assert [(v["vehicle"], tuple(v["cell"]), tuple(v["start"])) for v in data["vehicles"]] == [
        (v + 1, cells[v], tuple(t.start)) for v, t in enumerate(s.tracks)]
    text = cli("show-q", "t", "--format", "policy").output
    assert all(f"vehicle {v + 1} at {c[0]},{c[1]}" in text for v, c in enumerate(cells)), text
    assert cli("init", "one").exit_code == 0  # one vehicle: its show-q is as it always was (tests/test_golden.py)
    assert "vehicles" not in json.loads(cli("show-q", "one", "--json").output)
