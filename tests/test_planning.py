"""Planning on the learned model: the pure functions with hand-computed numbers, then sessions that plan
(replay, interrupted steps, warm starts) and reproduce's exactness against them."""

import json

import numpy as np
import pytest
from conftest import assert_one_line_error, assert_same_state, load, make_session, state_of, train_here

from uavq_cli.config import SessionConfig
from uavq_cli.grid import Grid
from uavq_cli.planning import (Model, Planner, dyna, planning_rng, prioritized_sweep, value_iteration)
from uavq_cli.analysis.reproduce import run_seeds, summarize

N, W, S, E = 0, 1, 2, 3


def chain() -> Model:
    """Three cells in a row, 0 → 1 → 2 (the goal) by East; West from 0 runs into the wall."""
    m = Model(3)
    assert m.add(0, E, 1, -1.0, False)
    assert m.add(1, E, 2, 100.0, True)
    assert m.add(0, W, 0, -1.0, False)
    return m


def test_model_records_each_pair_once_with_its_predecessors():
    m = chain()
    assert not m.add(0, E, 1, -1.0, False)  # already known: the room is deterministic
    assert m.pairs == [(0, E), (1, E), (0, W)]
    # a blocked move leads back into its own cell: it is that cell's predecessor (its value follows the cell's)
    assert m.preds == {1: [(0, E)], 2: [(1, E)], 0: [(0, W)]}
    assert m.untried == [2, 3, 4] and m.order[0].tolist() == [-1, 2, -1, 0] and m.first_moves == [0, 0, 0]
    assert m.transitions()[2] == (0, W, 0, -1.0, False)
    assert m.nxt[2].tolist() == [-1, -1, -1, -1]   # nothing tried from the goal
    m.forget_last()
    assert m.pairs == [(0, E), (1, E)] and m.nxt[0, W] == -1 and 0 not in m.preds and m.untried[0] == 3
    m.forget_last()
    assert m.preds == {1: [(0, E)]} and len(m) == 1


def test_value_iteration_gives_the_exact_values_of_the_learned_model():
    q = np.zeros((3, 4))
    backups = value_iteration(q, chain(), gamma=0.9)
    assert q[1, E] == 100.0                          # terminal: the reward alone
    assert q[0, E] == pytest.approx(-1 + 0.9 * 100)  # 89
    assert q[0, W] == pytest.approx(-1 + 0.9 * 89)   # 79.1: into the wall, then the best from cell 0
    assert q[0, N] == 0.0 and q[1, W] == 0.0         # untried moves keep Q₀ = 0
    assert backups % 3 == 0 and backups >= 9         # whole sweeps over the 3 tried pairs


def test_value_iteration_with_gamma_one_and_a_cycle_stops_after_the_cap():
    m = Model(2)
    for c, a, c2 in ((0, E, 1), (1, W, 0), (0, W, 0), (0, N, 0), (0, S, 0), (1, N, 1), (1, S, 1), (1, E, 1)):
        m.add(c, a, c2, -1.0, False)
    q = np.zeros((2, 4))
    assert value_iteration(q, m, gamma=1.0, max_sweeps=50) == 50 * 8
    assert q.max() == -50.0  # no goal is known: every value sinks by one per sweep


def test_prioritized_sweep_backs_up_the_flown_pair_then_its_predecessors():
    q = np.zeros((3, 4))
    assert prioritized_sweep(q, chain(), 1, E, n=1, gamma=0.9) == 1  # the budget: one backup
    assert q[1, E] == 100.0 and q[0, E] == 0.0
    # (1,E) is settled; (0,E), into 1, is not, and then the blocked (0,W) into 0
    assert prioritized_sweep(q, chain(), 1, E, n=10, gamma=0.9) == 2
    assert q[0, E] == pytest.approx(89.0)
    q2 = np.zeros((3, 4))
    prioritized_sweep(q2, chain(), 1, E, n=10, gamma=0.9)
    # the wall move leads back into cell 0, whose value just changed: it is re-queued (issue 20)
    assert q2[0, E] == pytest.approx(89.0) and q2[0, W] == pytest.approx(-1 + 0.9 * 89)


def test_dyna_replays_q_learning_updates_with_alpha():
    m = Model(3)
    m.add(1, E, 2, 100.0, True)
    q = np.zeros((3, 4))
    assert dyna(q, m, 2, alpha=0.1, gamma=0.9, rng=np.random.default_rng(0)) == 2
    assert q[1, E] == pytest.approx(0.1 * 100 + 0.9 * 0.1 * 100)  # 10, then 0.9·10 + 0.1·100 = 19
    assert dyna(q, Model(3), 5, 0.1, 0.9, np.random.default_rng(0)) == 0  # an empty model plans nothing


def test_dyna_draws_depend_on_seed_and_step_only():
    a = planning_rng(3, 17).integers(0, 1000, 8)
    assert np.array_equal(a, planning_rng(3, 17).integers(0, 1000, 8))
    assert not np.array_equal(a, planning_rng(3, 18).integers(0, 1000, 8))
    assert not np.array_equal(a, planning_rng(4, 17).integers(0, 1000, 8))


# -- rmax and the proof --------------------------------------------------------------------------------

# the walled room of issue 20's tests and docs: 8x6, goal 8,1, two walls making the path wind (16 moves)
WALLED8 = {"width": 8, "height": 6, "goal": (8, 1),
           "obstacles": [(3, 3), (3, 4), (3, 5), (3, 6), (5, 1), (5, 2), (5, 3), (5, 4)]}
WALLED8_ARGS = ["--grid", "8x6", "--goal", "8,1"] + [x for o in WALLED8["obstacles"] for x in ("--obstacle", f"{o[0]},{o[1]}")]


def test_rmax_values_are_the_learned_models_with_untried_moves_as_a_move_and_a_half_to_the_goal():
    from uavq_cli.planning import rmax_values

    v = rmax_values(100.0, -1.0, 0.9, 12)
    assert v[2] == 100.0 and v[4] == -1 + 0.9 * 100 and v[3] == (v[2] + v[4]) / 2  # 100, 94.5, 89
    assert v[5] == -1 + 0.9 * v[3] and v[6] == -1 + 0.9 * v[4]
    assert all(a > b for a, b in zip(v[2:], v[3:]))  # strictly shorter is strictly better
    q = np.zeros((3, 4))
    m = chain()
    Planner("rmax", 0, 0.1, 0.9, goal=2).plan(q, m, 0, W, 2)
    assert q[1, E] == v[2]                      # the known move to the goal
    assert q[1, N] == q[0, N] == v[3]           # untried: as if one and a half moves from the goal
    assert q[0, E] == v[4]                      # into cell 1, a move from the goal
    assert q[0, W] == v[5]                      # blocked: back into cell 0, whose best is an untried move
    assert not q[2].any()                       # the goal's row is never written


def _fly(grid, mode, seed, epsilon, episodes, on_step, steps=0):
    """A learner flying ``grid`` as a session does (reproduce's loop), calling ``on_step(q, model, c, added)``
    after every step's planning."""
    from uavq_cli.analysis.reproduce import _flat, _tables
    from uavq_cli.qlearning import choose_action, q_update

    nxt, _, _ = _tables(grid)
    n_c, n_a = grid.n_cells, grid.n_actions
    start, goal = _flat(grid, grid.start), _flat(grid, grid.goal)
    planner = Planner(mode, steps, 0.1, 0.9, seed, goal=goal, start=start, shape=tuple(grid.shape))
    q = np.zeros((n_c, n_a))
    model = Model(n_c, n_a)
    rng = np.random.default_rng(seed)
    moves = 0
    for _ in range(episodes):
        c = start
        while True:
            u = rng.random(2)
            a = choose_action(q[c].tolist(), epsilon, u[0], u[1])
            c2 = int(nxt[c, a])
            done = c2 == goal
            r = 100.0 if done else -1.0
            q[c, a] = q_update(float(q[c, a]), r, float(q[c2].max()), 0.1, 0.9, done)
            moves += 1
            added = model.add(c, a, c2, r, done, moves)
            planner.plan(q, model, c, a, moves - 1)
            if on_step(q, model, c, added) is False:
                return
            c = c2
            if done:
                break


ROOMS = {
    "5x5": Grid(5, 5, (1, 1), (5, 5)),
    "walled 8x6": SessionConfig.model_validate({"grid": WALLED8}).grid.to_grid(),
    "7x7 wall": Grid(7, 7, (1, 1), (7, 1), frozenset((4, y) for y in range(1, 6))),
    "4x3 obstacles": Grid(4, 3, (1, 2), (4, 1), frozenset({(2, 2), (3, 1)})),
    "3x3x2": Grid(3, 3, (1, 1, 1), (3, 3, 2), frozenset({(2, 2, 1)}), 2),
}


@pytest.mark.parametrize("room", ["5x5", "walled 8x6", "3x3x2"])
def test_rmax_incremental_values_equal_a_recomputation_from_the_model(room):
    from uavq_cli.planning import exploration_order, full_rmax_dist, rmax_table, rmax_values

    from uavq_cli.analysis.reproduce import _flat

    grid = ROOMS[room]
    goal = _flat(grid, grid.goal)
    order = exploration_order(tuple(grid.shape), _flat(grid, grid.start), grid.n_actions)

    def check(q, model, c, added):
        dist = full_rmax_dist(model, goal)
        assert model.rmax.dist == dist
        q2 = q.copy()
        rmax_table(q2, model, dist, rmax_values(100.0, -1.0, 0.9, 2 * grid.n_cells + 8), goal, order)
        assert np.array_equal(q2, q)  # bit for bit: the table is a function of the model alone

    for seed in range(3):
        _fly(grid, "rmax", seed, 0.3, 4, check)


def test_rmax_as_if_tried_is_the_table_of_the_model_with_those_pairs_walls_and_touches_nothing():
    # a team's claims rule (docs/teams.md): the table a vehicle decides on while others fly untried pairs
    from uavq_cli.analysis.reproduce import _flat
    from uavq_cli.planning import rmax_table_as_if_tried

    grid = ROOMS["5x5"]
    goal, start = _flat(grid, grid.goal), _flat(grid, grid.start)
    planner = Planner("rmax", 0, 0.1, 0.9, goal=goal, start=start, shape=tuple(grid.shape))
    seen = []

    def check(q, model, c, added):
        untried = [(x, a) for x in range(model.n_cells) for a in range(4) if model.nxt[x, a] < 0 and x != goal]
        if len(untried) < 3:
            return False
        pairs = untried[:: max(1, len(untried) // 3)][:3]
        before_q, before_pairs, before_dist = q.copy(), list(model.pairs), list(model.rmax.dist)
        got = rmax_table_as_if_tried(q, model, pairs, planner)
        assert np.array_equal(q, before_q) and model.pairs == before_pairs and model.rmax.dist == before_dist
        walled = model.copy()
        for x, a in pairs:
            walled.add(x, a, x, -1.0, False)
        want = q.copy()
        planner.plan(want, walled, *walled.pairs[-1], len(walled.pairs))  # (no cache: the whole table)
        assert np.array_equal(got, want)
        for x, a in pairs:  # no longer worth an untried move's value where another vehicle is trying it
            assert got[x, a] < q[x, a]
        seen.append(len(model.pairs))

    _fly(grid, "rmax", 0, 0.0, 1, check)
    assert len(seen) > 20


@pytest.mark.parametrize("name", list(ROOMS))
def test_the_proof_is_never_wrong(name):
    """Every "proved" verdict, after every step of many seeds in five rooms (walls, obstacles, levels) and
    every planning mode, against BFS on the true room: the proved length is the shortest path's and the
    greedy policy is optimal; the model's proof, once given, is never taken back."""
    from uavq_cli.analysis.reproduce import _flat
    from uavq_cli.planning import proof, proved_length
    from uavq_cli.qlearning import greedy_is_optimal

    verdicts = {"proved": 0, "not": 0}
    for grid in (ROOMS[name],):
        dist = grid.distances_to_goal()
        start = _flat(grid, grid.start)
        shortest = int(dist[grid.index(grid.start)])
        for mode, steps, seeds in (("rmax", 0, range(9)), ("sweep", 0, range(4)), ("sweep", 5, range(2)),
                                   ("dyna", 10, range(2))):
            for seed in seeds:
                state = {"model_proved": False}

                def check(q, model, c, added):
                    length = proved_length(model, start)
                    if state["model_proved"]:
                        assert length == shortest  # monotone
                    if length is not None:
                        assert length == shortest, (name, mode, seed)
                        state["model_proved"] = True
                    p = proof(q, model, start, with_moves=False)
                    verdicts["proved" if p.proved else "not"] += 1
                    if p.proved:
                        assert greedy_is_optimal(q.reshape(*grid.shape, grid.n_actions), grid, dist), (name, mode, seed)

                _fly(grid, mode, seed, (0.0, 0.1, 0.5)[seed % 3], 6 if mode == "rmax" else 4, check, steps)
    assert verdicts["proved"] > 10 and verdicts["not"] > 10  # both verdicts were put to the test


def test_first_proof_moves_is_when_the_model_first_proved_it():
    from uavq_cli.planning import first_proof_moves, proved_length

    grid = ROOMS["5x5"]
    seen = {}

    def check(q, model, c, added):
        if "at" not in seen and proved_length(model, 0) is not None:
            seen["at"] = model.first_moves[-1]
        if "at" in seen:
            assert first_proof_moves(model, 0) == seen["at"]

    _fly(grid, "rmax", 4, 0.0, 6, check)
    assert seen["at"] > 90  # the 5x5 room needs nearly every pair tried (the cheapest proof walk is 98 moves)


def test_rmax_needs_rewards_under_which_shorter_is_better():
    from uavq_cli.config import build_config
    from uavq_cli.errors import InvalidConfig

    assert build_config({"planning": {"mode": "rmax"}}).planning.steps == 0
    for bad in ({"planning": {"mode": "rmax", "steps": 3}},
                {"planning": {"mode": "rmax"}, "rewards": {"step": 20.0}},
                {"planning": {"mode": "rmax"}, "learning": {"gamma": 0.0}}):
        with pytest.raises(InvalidConfig):
            build_config(bad)


def test_planner_modes():
    q = np.zeros((3, 4))
    assert Planner("none", 0, 0.1, 0.9).plan(q, chain(), 1, E, 0) == 0 and not q.any()
    Planner("sweep", 0, 0.1, 0.9).plan(q, chain(), 1, E, 0)
    assert q[0, E] == pytest.approx(89.0)


def test_planning_config_bounds():
    from uavq_cli.config import build_config
    from uavq_cli.errors import InvalidConfig

    assert build_config({}).planning.mode == "none"
    assert build_config({"planning": {"mode": "sweep"}}).planning.steps == 0
    for bad in ({"mode": "dyna", "steps": 0}, {"mode": "none", "steps": 3}, {"mode": "x"}, {"mode": "sweep", "steps": -1}):
        with pytest.raises(InvalidConfig):
            build_config({"planning": bad})


# -- sessions that plan ----------------------------------------------------------------------------

PLANS = [{"mode": "sweep", "steps": 0}, {"mode": "sweep", "steps": 5}, {"mode": "dyna", "steps": 20},
         {"mode": "rmax", "steps": 0}]


@pytest.mark.parametrize("planning", PLANS, ids=lambda p: f"{p['mode']}{p['steps']}")
def test_replaying_the_journal_re_runs_the_planning_bit_for_bit(root, planning):
    make_session(root, name="ref", learning={"seed": 2}, planning=planning)
    ref, _ = train_here(root, "ref", episodes=6)
    make_session(root, name="j", learning={"seed": 2}, planning=planning)
    train_here(root, "j", episodes=6, checkpoint="never")  # only the journal: every step replayed on load
    assert_same_state(state_of(load(root, "j")), ref)
    make_session(root, name="m", learning={"seed": 2}, planning=planning)
    while len(load(root, "m").episodes) < 6:  # battery swaps every 7 steps, each resume loading snapshot + tail
        train_here(root, "m", episodes=6 - len(load(root, "m").episodes), max_steps=7, checkpoint="due")
    assert_same_state(state_of(load(root, "m")), ref)
    assert (root / "m" / "journal.jsonl").read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()


def test_planning_changes_the_table_beyond_the_flown_pair(root):
    make_session(root, name="p", learning={"seed": 0}, planning={"mode": "sweep", "steps": 0})
    make_session(root, name="n", learning={"seed": 0})
    p, _ = train_here(root, "p", episodes=1)
    n, _ = train_here(root, "n", episodes=1)
    assert p["episodes"][0]["steps"] == n["episodes"][0]["steps"]  # the first episode flies the same moves...
    assert (p["q"] > 0).sum() > (n["q"] > 0).sum()                # ...but the goal's value has spread back


def test_an_interrupted_planning_step_is_not_committed_and_resumes_exactly(root, monkeypatch):
    from uavq_cli import planning as planning_mod
    from uavq_cli.training import TrainingInterrupted

    plan = {"mode": "sweep", "steps": 0}
    make_session(root, name="ref", learning={"seed": 5}, planning=plan)
    ref, _ = train_here(root, "ref", episodes=3)
    make_session(root, learning={"seed": 5}, planning=plan)
    real = planning_mod.Planner.plan
    calls = {"n": 0}

    def flaky(self, q, model, c, a, step_index):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return real(self, q, model, c, a, step_index)

    monkeypatch.setattr(planning_mod.Planner, "plan", flaky)
    with pytest.raises((KeyboardInterrupt, TrainingInterrupted)):
        train_here(root, episodes=3)
    assert load(root).total_steps == 24  # the 25th step's planning was cut: that step never happened
    monkeypatch.setattr(planning_mod.Planner, "plan", real)
    train_here(root, episodes=3 - len(load(root).episodes))
    assert_same_state(state_of(load(root)), ref)


def test_reproduce_with_planning_matches_real_sessions(tmp_path):
    episodes = 12
    cases = [({}, {}, PLANS[0], (0, 1, 2)), ({}, {"epsilon": 0.1}, PLANS[0], (3,)), ({}, {}, PLANS[1], (4, 5)),
             ({}, {"epsilon": 0.6, "epsilon_decay": 0.8, "epsilon_min": 0.05}, PLANS[2], (6, 7)),
             ({"width": 4, "height": 4, "goal": (4, 3), "obstacles": [(2, 2), (3, 2)]}, {}, PLANS[0], (8, 9))]
    _reproduce_matches_sessions(tmp_path, cases, episodes)


def test_reproduce_with_rmax_matches_real_sessions_and_until_converged(tmp_path):
    from uavq_cli.session import create_session, open_for_training, open_session
    from uavq_cli.sim import SimBackend
    from uavq_cli.training import converged_for, train

    _reproduce_matches_sessions(tmp_path, [({}, {"epsilon": 0.0}, PLANS[3], (10,)),
                                           (WALLED8, {"epsilon": 0.1}, PLANS[3], (12,))], 12)
    # what reproduce says --until-converged flies is what a session flies: it stops on the proof
    for grid_cfg, eps, plan, seed in (({}, 0.1, PLANS[3], 3), ({}, 0.1, PLANS[0], 4), (WALLED8, 0.0, PLANS[3], 5)):
        runs = run_seeds(SessionConfig.model_validate({"grid": grid_cfg}).grid.to_grid(), [seed], episodes=40,
                         epsilon=eps, planning=plan["mode"], planning_steps=plan["steps"])
        cfg = SessionConfig.model_validate({"grid": grid_cfg, "learning": {"epsilon": eps, "seed": seed},
                                            "planning": plan})
        name = f"u{seed}"
        create_session(tmp_path, name, cfg)
        with open_for_training(tmp_path, name) as s:
            result = train(s, SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, seed), episodes=40,
                           callback=converged_for(10), stop_on_proof=True)
        s = open_session(tmp_path, name)
        assert s.total_steps == runs.stop_moves[0] > 0, (plan, seed)
        p = s.proof()
        if result.stopped == "proved":
            assert p.proved and p.after_moves == runs.proof_moves[0] and p.steps == runs.optimal_steps
        assert s.greedy_optimal_now()


def _reproduce_matches_sessions(tmp_path, cases, episodes):
    from uavq_cli.session import create_session, open_for_training, open_session
    from uavq_cli.sim import SimBackend
    from uavq_cli.training import train

    for grid_cfg, learning, plan, seeds in cases:
        runs = run_seeds(SessionConfig.model_validate({"grid": grid_cfg}).grid.to_grid(), seeds, episodes=episodes,
                         epsilon=learning.get("epsilon", 0.5), epsilon_decay=learning.get("epsilon_decay", 1.0),
                         epsilon_min=learning.get("epsilon_min", 0.0), planning=plan["mode"],
                         planning_steps=plan["steps"])
        for i, seed in enumerate(seeds):
            cfg = SessionConfig.model_validate({"grid": grid_cfg, "learning": {**learning, "seed": seed},
                                                "planning": plan})
            name = f"s{seed}"
            create_session(tmp_path, name, cfg)
            with open_for_training(tmp_path, name) as s:
                train(s, SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, seed), episodes=episodes)
            s = open_session(tmp_path, name)
            assert [e.steps for e in s.episodes] == runs.steps[i].tolist(), (plan, seed)
            assert [e.greedy_optimal for e in s.episodes] == runs.optimal[i].tolist()
            assert np.array_equal(s.q, runs.q[i])


def test_reproduce_planning_summary_keeps_the_keys_and_adds_planning():
    runs = run_seeds(SessionConfig().grid.to_grid(), range(4), episodes=10, planning="sweep")
    d = summarize(runs)
    for key in ("episodes_to_converge", "real_steps_to_converge", "first_episode_steps", "batteries_to_converge"):
        assert set(d[key]) == {"median", "p10", "p90"}
    assert d["planning"]["mode"] == "sweep" and d["planning"]["steps"] == 0
    assert d["planning"]["compute_ms_per_flown_step"] > 0
    base = summarize(run_seeds(SessionConfig().grid.to_grid(), range(4), episodes=10))
    assert base["planning"] == {"mode": "none", "steps": 0, "compute_ms_per_flown_step": 0.0}


def test_progress_callback_sees_every_seed():
    seen = []
    run_seeds(SessionConfig().grid.to_grid(), range(3), episodes=2, planning="dyna", planning_steps=3,
              on_seed=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 3), (2, 3), (3, 3)]


# -- the CLI -------------------------------------------------------------------------------------------

def test_until_converged_stops_on_the_proof_and_status_says_so(cli, root):
    assert cli("init", "r", "--planning", "rmax", "--epsilon", "0", "--seed", "3").exit_code == 0
    d = json.loads(cli("status", "r", "--json").stdout)
    assert d["planning"] == {"mode": "rmax", "steps": 0}
    assert d["proof"] == {"proved": False, "after_moves": None, "steps": None}
    assert "not proved yet" in cli("status", "r").stdout
    r = cli("train-episode", "r", "--until-converged", "--quiet")
    assert r.exit_code == 0, r.output
    d = json.loads(cli("status", "r", "--json").stdout)
    n = d["proof"]["after_moves"]
    assert d["proof"] == {"proved": True, "after_moves": n, "steps": 8} and n == d["total_steps"]
    line = f"proved optimal after {n} moves: no further flight can improve it (8 steps from the start)"
    assert line in " ".join(r.stdout.split()) and line in " ".join(cli("status", "r").stdout.split())
    runs = run_seeds(SessionConfig().grid.to_grid(), [3], episodes=30, epsilon=0.0, planning="rmax")
    assert n == runs.proof_moves[0] == runs.stop_moves[0]
    # run again: nothing left to fly
    r = cli("train-episode", "r", "--until-converged", "--quiet")
    assert r.exit_code == 0 and "0 steps flown in this run" in r.stdout
    assert json.loads(cli("status", "r", "--json").stdout)["total_steps"] == n
    # the paper's algorithm has no model and no proof
    cli("init", "p")
    assert json.loads(cli("status", "p", "--json").stdout)["proof"] is None and "proof" not in cli("status", "p").stdout


def test_reproduce_reports_proof_and_until_converged(cli):
    r = cli("reproduce", "--seeds", "4", "--episodes", "20", "--planning", "rmax", "--epsilon", "0", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["seeds_proved"] == 4 and d["until_converged"]["seeds_stopped"] == 4
    assert d["moves_to_proof"] == d["until_converged"]["moves"] and d["until_converged"]["patience"] == 10
    assert set(d["until_converged"]["batteries"]) == {"median", "p10", "p90"}
    none = json.loads(cli("reproduce", "--seeds", "4", "--episodes", "60", "--json").stdout)
    assert "moves_to_proof" not in none and none["until_converged"]["seeds_stopped"] > 0
    r = cli("reproduce", "--seeds", "3", "--episodes", "10", "--planning", "rmax")
    assert r.exit_code == 0 and "moves to proof" in r.stdout and "--until-converged stops" in r.stdout, r.stdout


def test_init_stores_planning_and_status_shows_it(cli, root):
    r = cli("init", "p", "--planning", "dyna", "--planning-steps", "7")
    assert r.exit_code == 0 and "dyna, 7 replayed updates per flown step" in r.stdout, r.stdout
    assert json.loads((root / "p" / "config.json").read_text())["planning"] == {"mode": "dyna", "steps": 7}
    d = json.loads(cli("status", "p", "--json").stdout)
    assert d["planning"] == {"mode": "dyna", "steps": 7} and d["warm_start"] is None
    assert "dyna, 7 replayed" in cli("status", "p").stdout
    cli("init", "v", "--planning", "sweep")
    assert json.loads(cli("status", "v", "--json").stdout)["planning"] == {"mode": "sweep", "steps": 0}
    assert "value iteration" in cli("status", "v").stdout
    cli("init", "d", "--planning", "dyna")
    assert json.loads(cli("status", "d", "--json").stdout)["planning"]["steps"] == 50  # dyna's default N


@pytest.mark.parametrize("args,contains", [
    (["--planning", "magic"], "--planning"), (["--planning", "dyna", "--planning-steps", "0"], "--planning-steps"),
    (["--planning-steps", "4"], "need a planning mode"), (["--planning", "sweep", "--planning-steps", "-1"], "--planning-steps"),
    (["--planning", "rmax", "--planning-steps", "3"], "rmax takes no --planning-steps"),
    (["--planning", "rmax", "--step-reward", "20"], "shorter path is worth more"),
])
def test_bad_planning_options_are_one_line_exit_2(cli, root, args, contains):
    assert_one_line_error(cli("init", "x", *args), code=2, contains=contains)
    assert not (root / "x").exists()
    assert_one_line_error(cli("reproduce", "--seeds", "2", *args), code=2, contains=contains)


def test_a_session_from_before_planning_reads_and_trains_as_before(cli, root):
    import hashlib

    cli("init", "old", "--seed", "6")
    cfg_path, state_path = root / "old" / "config.json", root / "old" / "state.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["planning"], cfg["warm_start"]
    cfg_path.write_text(json.dumps(cfg))
    state = json.loads(state_path.read_text())
    state["config_sha256"] = hashlib.sha256(cfg_path.read_bytes()).hexdigest()  # as init would have written it
    for key in ("state_sha256", "q_sha256", "journal_last_crc32"):  # nor did that uavq seal its snapshots
        state.pop(key, None)
    state_path.write_text(json.dumps(state))
    d = json.loads(cli("status", "old", "--json").stdout)  # the fast read path
    assert d["planning"] == {"mode": "none", "steps": 0} and d["warm_start"] is None
    assert cli("train-episode", "old", "-n", "2", "--quiet").exit_code == 0
    cli("init", "new", "--seed", "6")
    cli("train-episode", "new", "-n", "2", "--quiet")
    assert (root / "old" / "journal.jsonl").read_bytes() == (root / "new" / "journal.jsonl").read_bytes()
    assert_same_state(state_of(load(root, "old")), state_of(load(root, "new")))


def test_reproduce_cli_with_planning_json(cli):
    r = cli("reproduce", "--seeds", "5", "--episodes", "10", "--planning", "sweep", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    runs = run_seeds(SessionConfig().grid.to_grid(), range(5), episodes=10, planning="sweep")
    assert d["real_steps_to_converge"] == summarize(runs)["real_steps_to_converge"]
    assert d["planning"]["mode"] == "sweep"
    r = cli("reproduce", "--seeds", "3", "--episodes", "5", "--planning", "dyna", "--planning-steps", "4")
    text = " ".join(r.stdout.split())  # rich wraps the title at the terminal's width
    assert r.exit_code == 0 and "planning dyna N=4" in text and "ms of compute per flown step" in text, text


# -- warm starts -----------------------------------------------------------------------------------------

def test_warm_start_copies_values_and_model_and_records_where_from(cli, root):
    assert cli("init", "sim", "--planning", "sweep", "--seed", "1").exit_code == 0
    assert cli("train-episode", "sim", "-n", "6", "--quiet").exit_code == 0
    src = load(root, "sim")
    r = cli("init", "lab", "--from-session", "sim", "--planning", "sweep", "--seed", "9", "--wind", "0.2,0.1",
            "--gust", "0.1", "--noise", "0.02")
    assert r.exit_code == 0 and "warm start from session sim" in r.stdout, r.output
    lab = load(root, "lab")
    assert np.array_equal(lab.q, src.q) and lab.total_steps == 0 and lab.episodes == []
    distinct = {(rec.s, rec.a) for rec in src.read_steps()}
    assert len(lab.model) == len(distinct) == len(json.loads((root / "lab" / "warm-model.json").read_text())["transitions"])
    d = json.loads(cli("status", "lab", "--json").stdout)
    ws = d["warm_start"]
    assert (ws["session"], ws["total_steps"], ws["episodes"], ws["transitions"]) == ("sim", src.total_steps, 6, len(distinct))
    assert ws["backend"] == "sim" and ws["planning"] == "sweep" and len(ws["q_sha256"]) == 64
    assert "warm start" in cli("status", "lab").stdout and "from session sim" in cli("status", "lab").stdout
    # it already knows the room: the first episode is flown on the learned values and the policy stays optimal
    assert cli("train-episode", "lab", "-n", "2", "--quiet").exit_code == 0
    d = json.loads(cli("status", "lab", "--json").stdout)
    assert d["converged"] and d["converged_at_episode"] == 1
    # and its reload (model = warm-model.json + its own journal) replays to the same table
    ref = state_of(load(root, "lab"))
    cli("init", "lab2", "--from-session", "sim", "--planning", "sweep", "--seed", "9", "--wind", "0.2,0.1",
        "--gust", "0.1", "--noise", "0.02")
    train_here(root, "lab2", episodes=2, checkpoint="never")
    assert_same_state(state_of(load(root, "lab2")), ref)


@pytest.mark.parametrize("args,contains", [
    (["--grid", "6x5"], "grid 5x5 there, 6x5 here"), (["--start", "2,1"], "start 1,1 there, 2,1 here"),
    (["--goal", "4,5"], "goal 5,5 there, 4,5 here"), (["--obstacle", "3,3"], "obstacles none there, 3,3 here"),
    (["--goal-reward", "10"], "rewards goal 100/step -1 there, goal 10/step -1 here"),
    (["--step-reward", "-2"], "rewards"),
])
def test_warm_start_from_another_room_is_refused_naming_what_differs(cli, root, args, contains):
    cli("init", "sim")
    line = assert_one_line_error(cli("init", "lab", "--from-session", "sim", *args), code=2, contains=contains)
    assert "not the same room" in line and not (root / "lab").exists()


def test_warm_start_names_every_difference_and_bad_sources(cli, root):
    cli("init", "sim", "--grid", "4x4", "--obstacle", "2,2")
    line = assert_one_line_error(cli("init", "lab", "--from-session", "sim"), code=2)
    assert "grid 4x4 there, 5x5 here" in line and "goal 4,4 there, 5,5 here" in line and "obstacles 2,2 there" in line
    assert_one_line_error(cli("init", "lab", "--from-session", "ghost"), code=2, contains="no session 'ghost'")
    assert_one_line_error(cli("init", "sim", "--from-session", "sim", "--force"), code=2, contains="being created")


def test_rmax_tries_a_cells_untried_moves_nearest_the_start_first():
    """The order among a cell's untried moves (issue 20): the move whose neighbour lies nearest the start,
    a wall's move counting as the cell itself, then by action; a hair in the values, never more than half
    the way to the next longer route."""
    from uavq_cli.planning import exploration_order, rmax_values

    grid = Grid(5, 5, (1, 1), (5, 5))
    order = exploration_order(grid.shape, 0, 4)
    c = (3 - 1) * 5 + (3 - 1)  # cell 3,3: South and West lead back towards 1,1
    assert sorted(range(4), key=lambda a: order[c, a]) == [W, S, N, E]
    corner = 0  # at the start, the two walls keep it in place: they come before the moves away
    assert sorted(range(4), key=lambda a: order[corner, a]) == [W, S, N, E]
    assert order.min() >= 0 and order.max() < 1
    q = np.zeros((25, 4))
    Planner("rmax", 0, 0.1, 0.9, goal=24, start=0, shape=(5, 5)).plan(q, Model(25), 0, N, 0)
    v = rmax_values(100.0, -1.0, 0.9, 60)
    assert v[3] >= q[c].max() > q[c].min() > (v[3] + v[4]) / 2
    assert int(np.argmax(q[c])) == W


def test_rmax_proves_the_5x5_room_in_fewer_moves_than_with_random_ties():
    """30 seeds at ε 0, `uavq reproduce`'s own code: random ties among untried moves (the first rmax) needed
    a median of 119 flown moves to proof over 300 seeds, the order 103."""
    from uavq_cli.analysis.reproduce import run_seeds, summarize

    d = summarize(run_seeds(Grid(5, 5, (1, 1), (5, 5)), range(30), episodes=20, epsilon=0.0, planning="rmax",
                            planning_steps=0))
    assert d["seeds_proved"] == 30 and d["moves_to_proof"]["median"] <= 108
