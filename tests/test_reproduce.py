"""reproduce: the vectorised replay agrees with a scalar loop over qlearning's functions and with real
sessions trained on the simulator, step for step."""

import csv
import json
import re

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from uavq_cli.cli.analysis import register
from uavq_cli.config import SessionConfig
from uavq_cli.grid import Grid
from uavq_cli.qlearning import choose_action, convergence, draw_uniforms, greedy_is_optimal, q_update
from uavq_cli.analysis.reproduce import EpisodeTooLong, percentiles, run_seeds, summarize

runner = CliRunner()


def app() -> typer.Typer:
    a = typer.Typer()
    register(a)
    return a


def scalar_run(grid, seed, episodes, alpha=0.1, gamma=0.9, epsilon=0.5, goal_r=100.0, step_r=-1.0,
               decay=1.0, floor=0.0):
    """The straightforward one-seed loop the contract describes."""
    rng = np.random.default_rng(seed)
    q = np.zeros((grid.width, grid.height, 4))
    dist = grid.distances_to_goal()
    steps, flags = [], []
    for e in range(episodes):
        c, k = grid.start, 0
        eps = max(floor, epsilon * decay ** e)  # the schedule written out, not epsilon_at
        while True:
            u0, u1 = draw_uniforms(rng)
            a = choose_action(q[c[0] - 1, c[1] - 1], eps, u0, u1)
            c2 = grid.step(c, a)
            done = c2 == grid.goal
            q[c[0] - 1, c[1] - 1, a] = q_update(q[c[0] - 1, c[1] - 1, a], goal_r if done else step_r,
                                                q[c2[0] - 1, c2[1] - 1].max(), alpha, gamma, done)
            c, k = c2, k + 1
            if done:
                break
        steps.append(k)
        flags.append(greedy_is_optimal(q, grid, dist))
    return steps, flags, q


CASES = [
    (Grid(5, 5, (1, 1), (5, 5)), {}),
    (Grid(4, 3, (1, 2), (4, 1), frozenset({(2, 2), (3, 1)})), {"epsilon": 0.3, "alpha": 0.5}),
    (Grid(3, 6, (3, 6), (1, 1), frozenset({(2, 3)})), {"gamma": 0.5, "goal_r": 10.0, "step_r": -0.5}),
    (Grid(2, 1, (1, 1), (2, 1)), {"epsilon": 0.0}),
    (Grid(5, 5, (1, 1), (5, 5)), {"epsilon": 0.7, "decay": 0.9, "floor": 0.05}),
]


@pytest.mark.parametrize("grid,kw", CASES)
def test_matches_scalar_loop_exactly(grid, kw):
    runs = run_seeds(grid, range(6), episodes=30, alpha=kw.get("alpha", 0.1), gamma=kw.get("gamma", 0.9),
                     epsilon=kw.get("epsilon", 0.5), goal_reward=kw.get("goal_r", 100.0),
                     step_reward=kw.get("step_r", -1.0), epsilon_decay=kw.get("decay", 1.0),
                     epsilon_min=kw.get("floor", 0.0))
    for i in range(6):
        steps, flags, q = scalar_run(grid, i, 30, **kw)
        assert runs.steps[i].tolist() == steps
        assert runs.optimal[i].tolist() == flags
        assert np.array_equal(runs.q[i], q)  # bit for bit
        first, conv = convergence(flags)
        assert runs.first_optimal[i] == (first or 0) and runs.converged_at[i] == (conv or 0)
        assert runs.real_steps_to_converge[i] == (sum(steps[:conv]) if conv else 0)


def test_block_draws_equal_pairwise_draws():
    a = np.random.default_rng(7)
    pairs = np.concatenate([a.random(2) for _ in range(600)])
    assert np.array_equal(pairs, np.random.default_rng(7).random(1200))


def test_matches_real_sessions_trained_on_the_simulator(tmp_path):
    from uavq_cli.session import create_session, open_for_training, open_session
    from uavq_cli.sim import SimBackend
    from uavq_cli.training import train

    episodes = 45
    decaying = {"epsilon": 0.6, "epsilon_decay": 0.93, "epsilon_min": 0.03}
    for grid_cfg, learning, seeds in (({}, {}, (0, 1, 2)), ({}, decaying, (3, 4)),
                                      ({"width": 4, "height": 4, "goal": (4, 3), "obstacles": [(2, 2)]}, {}, (5,))):
        runs = run_seeds(SessionConfig.model_validate({"grid": grid_cfg}).grid.to_grid(), seeds, episodes=episodes,
                         epsilon=learning.get("epsilon", 0.5), epsilon_decay=learning.get("epsilon_decay", 1.0),
                         epsilon_min=learning.get("epsilon_min", 0.0))
        for i, seed in enumerate(seeds):
            cfg = SessionConfig.model_validate({"grid": grid_cfg, "learning": {**learning, "seed": seed}})
            name = f"s{seed}"
            create_session(tmp_path, name, cfg)
            with open_for_training(tmp_path, name) as s:
                train(s, SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, seed), episodes=episodes)
            s = open_session(tmp_path, name)
            assert [e.steps for e in s.episodes] == runs.steps[i].tolist()
            assert [e.greedy_optimal for e in s.episodes] == runs.optimal[i].tolist()
            first, conv = s.convergence()
            assert (first or 0, conv or 0) == (runs.first_optimal[i], runs.converged_at[i])
            assert np.array_equal(s.q, runs.q[i])


def test_paper_defaults_land_in_the_papers_range():
    s = summarize(run_seeds(Grid(5, 5, (1, 1), (5, 5)), range(200), episodes=100))
    assert s["seeds_converged"] == 200
    assert 36 <= s["episodes_to_converge"]["median"] <= 42  # paper: 39 simulated, 38 real
    assert s["optimal_steps"] == 8
    assert s["total_learning_steps"] > 200 * 100 * 8


def test_runaway_episode_is_an_error():
    # a positive step reward with no exploration never needs to reach the goal
    with pytest.raises(EpisodeTooLong, match="did not reach the goal within 500 steps"):
        run_seeds(Grid(3, 3, (1, 1), (3, 3)), [0], episodes=3, epsilon=0.0, step_reward=5.0, max_episode_steps=500)
    assert EpisodeTooLong.exit_code == 2  # a bad choice of rewards/ε: the CLI reports it like bad input


def test_percentiles():
    assert percentiles(np.arange(11)) == {"median": 5.0, "p10": 1.0, "p90": 9.0}
    assert percentiles(np.array([])) == {"median": None, "p10": None, "p90": None}


def test_cli_json_has_the_documented_fields():
    r = runner.invoke(app(), ["reproduce", "--seeds", "20", "--episodes", "60", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    for key in ("episodes_to_converge", "first_episode_steps", "real_steps_to_converge"):
        assert set(d[key]) == {"median", "p10", "p90"}
    assert d["optimal_steps"] == 8
    runs = run_seeds(Grid(5, 5, (1, 1), (5, 5)), range(20), episodes=60)
    assert d["total_learning_steps"] == runs.total_learning_steps
    assert d["episodes_to_converge"] == percentiles(runs.converged_at[runs.converged_at > 0])


def test_cli_table_shows_the_paper_side_by_side():
    r = runner.invoke(app(), ["reproduce", "--seeds", "10", "--episodes", "50"])
    assert r.exit_code == 0, r.output
    assert "39 sim / 38 real" in r.output and "100 real" in r.output and "Q-updates" in r.output


@pytest.mark.parametrize("args", [
    ["--seeds", "0"], ["--episodes", "0"], ["--first-seed", "-1"], ["--grid", "0x5"], ["--grid", "5by5"],
    ["--first-seed", str(2**200)], ["--first-seed", str(2**63 - 1), "--seeds", "2"],
    ["--goal", "6,5"], ["--start", "1"], ["--start", "a,b"], ["--goal", "1,1"], ["--obstacle", "5,5"],
    ["--obstacle", "1,2", "--obstacle", "2,1"], ["--alpha", "0"], ["--alpha", "1.5"], ["--gamma", "-0.1"],
    ["--epsilon", "2"], ["--grid", "101x100"], ["--grid", "100x100", "--seeds", "1000"],
    ["--epsilon-decay", "0"], ["--epsilon-decay", "2"], ["--epsilon", "0.1", "--epsilon-min", "0.3"],
])
def test_bad_input_is_one_line_exit_2(args):
    r = runner.invoke(app(), ["reproduce", *args])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1 and "error" in r.output


def test_cli_csv_has_one_row_per_seed_matching_the_summary(tmp_path):
    out = tmp_path / "seeds.csv"
    r = runner.invoke(app(), ["reproduce", "--seeds", "12", "--episodes", "60", "--csv", str(out), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    rows = list(csv.DictReader(out.open()))
    assert d["csv"] == str(out) and [int(x["seed"]) for x in rows] == list(range(12))
    conv = sorted(int(x["converged_at_episode"]) for x in rows if int(x["converged_at_episode"]))
    assert len(conv) == d["seeds_converged"]
    runs = run_seeds(Grid(5, 5, (1, 1), (5, 5), frozenset()), range(12), episodes=60)
    assert [int(x["first_episode_steps"]) for x in rows] == runs.steps[:, 0].tolist()


def test_progress_is_reported_while_seeds_train():
    seen = []
    run_seeds(Grid(5, 5, (1, 1), (5, 5), frozenset()), range(5), episodes=20,
              on_progress=lambda done, total: seen.append((done, total)))
    assert seen[-1] == (100, 100) and [d for d, _ in seen] == sorted(d for d, _ in seen)


def test_a_long_run_shows_a_progress_bar_on_a_terminal(root):
    from test_render import ANSI, run_on_pty

    code, raw = run_on_pty(root, "reproduce", "--seeds", "300", "--episodes", "100")
    assert code == 0, raw[-2000:]
    assert re.search(r"training 300 seeds .* \d+/30000 episodes", ANSI.sub("", raw))


def test_the_goal_defaults_to_the_far_corner_of_any_grid_as_for_init():
    r = runner.invoke(app(), ["reproduce", "--grid", "3x3", "--seeds", "3", "--episodes", "20"])
    assert r.exit_code == 0, r.output
    assert "3x3 grid 1,1 → 3,3" in r.output


def test_a_range_shows_both_ends_with_the_same_decimals():
    from uavq_cli.cli.analysis import _stat

    assert _stat({"median": 900, "p10": 875, "p90": 1164.1}) == ("900", "875.0–1164.1")
    assert _stat({"median": 9.5, "p10": 8, "p90": 12}) == ("9.5", "8–12")      # whole numbers stay whole
    assert _stat({"median": None, "p10": None, "p90": None}) == ("—", "—–—")


def test_the_seeds_convergence_in_numpy_is_the_scalar_rule_of_each_seed():
    """_seed_runs reads every seed's convergence and patience stop at once; each is exactly what
    qlearning.convergence and the --until-converged rule give that seed's own row (random rows, every
    length and patience, the all-optimal and never-optimal rows among them)."""
    from uavq_cli.analysis.reproduce import _convergence_of_seeds, patience_stop_moves
    from uavq_cli.qlearning import convergence

    rng = np.random.default_rng(7)
    for episodes in (0, 1, 2, 5, 30):
        for p_ok in (0.0, 0.3, 0.8, 1.0):
            optimal = rng.random((60, episodes)) < p_ok
            steps = rng.integers(1, 200, size=(60, episodes))
            first, conv, real = _convergence_of_seeds(steps, optimal)
            for i in range(60):
                f, c = convergence(optimal[i].tolist())
                assert (first[i], conv[i], real[i]) == (f or 0, c or 0, steps[i, :c].sum() if c else 0), (i, optimal[i])
            for patience in (0, 1, 2, 3, 10, 31):
                stop = patience_stop_moves(steps, optimal, patience)
                for i in range(60):
                    run, want = 0, 0
                    for e, ok in enumerate(optimal[i].tolist()):
                        run = run + 1 if ok else 0
                        if run >= patience:
                            want = steps[i, :e + 1].sum()
                            break
                    assert stop[i] == want, (patience, i, optimal[i])
