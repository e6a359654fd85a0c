"""env_parallel: a team as a PettingZoo ParallelEnv (uavq_cli.env.parallel_env) — PettingZoo's own API and
seed tests, the reservations (no two vehicles ever hold one cell; a refused move does not happen and teaches
nothing), an outside learner's Q-table equal to the team session's bit for bit, and the journal: a valid team
session (`uavq check`), the same bytes for the same seed, a kill mid-round resumed, carried on by
train-episode."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from conftest import run_uavq, subprocess_env
from processes import kill_after_said
from uavq_cli.env import RoomEnv, parallel_env
from uavq_cli.errors import InvalidConfig
from uavq_cli.integrity import check_session
from uavq_cli.session import open_session
from uavq_cli.team import cell_distance


def _records(root, name):
    lines = (root / name / "journal.jsonl").read_text().splitlines()
    return [json.loads(line[9:]) for line in lines[1:]]


def _random_rounds(env, seed, episodes):
    """``episodes`` episodes of uniformly random actions (each agent's own seeded stream); after every step,
    the vehicles' cells (``env.cells``) are checked against the separation. The agents' episodes that ended at
    the goal."""
    rng = np.random.default_rng(seed)
    sep = env.config.team.separation
    env.reset(seed=seed)
    goals = 0
    for _ in range(episodes):
        while env.agents:
            _, _, term, _, _ = env.step({a: int(rng.integers(env.action_space(a).n)) for a in env.agents})
            goals += sum(term.values())
            cells = env.cells
            assert all(cell_distance(c, d) >= sep for i, c in enumerate(cells) for d in cells[i + 1:]), cells
        env.reset()
    return goals


def _never_closer(records, starts, separation):
    """From the journal alone: every committed move (a step or a flight back) of a vehicle starts where its
    last one ended and ends no nearer than ``separation`` to a cell another vehicle holds then; the moves."""
    held, moves = list(starts), 0
    for rec in records:
        if rec["t"] == "reset":
            continue
        v = rec["vehicle"] - 1
        assert tuple(rec["s"]) == held[v], rec
        s2 = tuple(rec["s2"])
        assert all(cell_distance(s2, c) >= separation for w, c in enumerate(held) if w != v), (rec, held)
        held[v] = s2
        moves += 1
    return moves


@pytest.mark.parametrize("kwargs", [
    {"grid": "4x4", "vehicles": 3},
    {"grid": "4x3", "vehicles": 2, "goal": (4, 2), "obstacles": [(2, 2)], "flight": "sim",
     "config": {"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}}},
    {"grid": "3x3x2", "vehicles": 2, "flight": "sim"},
    {"grid": "5x5", "vehicles": 2, "separation": 2},
], ids=["3-no-flight", "obstacles-noisy-sim", "levels-sim", "separation-2"])
def test_pettingzoos_api_and_seed_tests_pass(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo's test only warns on some faults (a live agent not given its reward)
        env = parallel_env(render_mode="ansi", **kwargs)
        parallel_api_test(env, num_cycles=300)
        assert env.render().count("\n") >= 3
        env.close()
        parallel_seed_test(lambda: parallel_env(**kwargs), num_cycles=100)


def test_spaces_observations_and_a_refused_move():
    """A 3x2 room, uav_1 at 1,1, uav_2 at 2,1: uav_1's East (uav_2's cell) does not happen: reward 0, its
    observation unchanged, moved False, blocked by uav_2, not a step; a target the vehicle deciding first
    reserved is refused too (uav_2 wants 2,2, which uav_1 is flying to); a move into a wall never is."""
    env = parallel_env(grid="3x2", starts=[(1, 1), (2, 1)], goal=(3, 2))
    assert env.possible_agents == ["uav_1", "uav_2"]
    assert env.observation_space("uav_1").n == 6 and env.action_space("uav_2").n == 4
    obs, infos = env.reset(seed=0)
    assert obs == {"uav_1": 0, "uav_2": 2} and infos["uav_2"]["cell"] == (2, 1)
    obs, r, term, trunc, infos = env.step({"uav_1": 3, "uav_2": 2})  # East into uav_2; South into the wall
    assert (obs["uav_1"], r["uav_1"], infos["uav_1"]["moved"], infos["uav_1"]["blocked_by"]) == (0, 0.0, False,
                                                                                             ["uav_2"])
    assert infos["uav_1"]["step"] == 0 and (r["uav_2"], infos["uav_2"]["moved"], infos["uav_2"]["step"]) == (-1.0,
                                                                                                    True, 1)
    obs, r, term, trunc, infos = env.step({"uav_1": 0, "uav_2": 1})  # uav_1 North to 1,2; uav_2 West to 1,1:
    assert infos["uav_1"]["cell"] == (1, 2) and infos["uav_2"]["blocked_by"] == ["uav_1"]  # its held cell
    obs, r, term, trunc, infos = env.step({"uav_1": 3, "uav_2": 0})  # both want 2,2: uav_1 decides first
    assert infos["uav_1"]["cell"] == (2, 2) and infos["uav_2"]["blocked_by"] == ["uav_1"]
    assert list(env.state()) == [env.obs_of((2, 2)), env.obs_of((2, 1))]
    obs, r, term, trunc, infos = env.step({"uav_1": 3, "uav_2": 3})  # uav_1 reaches the goal; uav_2 to 3,1
    assert (r["uav_1"], term["uav_1"], term["uav_2"]) == (100.0, True, False) and env.agents == ["uav_2"]
    assert (infos["uav_1"]["episode"], infos["uav_1"]["step"]) == (1, 3)  # the episode it ended, in 3 steps
    obs, r, term, trunc, infos = env.step({"uav_2": 0})  # North to the goal, which uav_1 holds as it leaves:
    assert infos["uav_2"]["blocked_by"] == ["uav_1"]  # uav_1, deciding first, flies back to 2,2
    assert env.cells[0] == (2, 2)
    obs, r, term, trunc, infos = env.step({"uav_2": 0})
    assert term["uav_2"] and env.agents == []
    with pytest.raises(Exception, match="reset"):
        env.step({})
    obs, infos = env.reset()  # both fly back to their starts first
    assert env.cells == [(1, 1), (2, 1)] and infos["uav_1"]["episode"] == 2


def test_the_step_limit_truncates_every_agent_still_flying():
    env = parallel_env(grid="4x4", vehicles=2, max_cycles=3)
    env.reset(seed=1)
    for i in range(3):
        obs, r, term, trunc, infos = env.step({a: 1 for a in env.agents})  # West: both stay (walls or not)
    assert trunc == {"uav_1": True, "uav_2": True} and env.agents == []


@pytest.mark.parametrize("bad, says", [
    ({"vehicles": 2, "starts": [(1, 1), (1, 1)]}, "same cell"),
    ({"vehicles": 3, "starts": [(1, 1), (2, 2)]}, "3 vehicles need 3 starts"),
    ({"vehicles": 2, "starts": [(1, 1), (5, 5)]}, "is the goal"),
    ({"vehicles": 30}, "no free cells for 30 vehicles"),
    ({"vehicles": 2, "separation": 0}, "separation"),
    ({"flight": "mavlink"}, "simulator for now"),
])
def test_a_bad_team_setting_is_one_line(bad, says):
    with pytest.raises(InvalidConfig, match=says) as exc:
        parallel_env(grid="5x5", **bad)
    assert "\n" not in str(exc.value)


def test_uavq_cli_env_imports_without_pettingzoo():
    code = textwrap.dedent("""
        import sys
        sys.modules["pettingzoo"] = None  # as if not installed
        import uavq_cli.env
        uavq_cli.env.RoomEnv(grid="3x3").close()  # the Gymnasium environment is there
        try:
            uavq_cli.env.parallel_env(grid="3x3")
        except uavq_cli.env.InvalidConfig as exc:
            print(exc)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "parallel_env needs PettingZoo: pip install 'uavq[pettingzoo]'\n"


# ---------------------------------------------------------------------------------------------- the journal

ROOMS_NEVER_MEET = [
    {"grid": "4x4", "vehicles": 2},
    {"grid": "5x5", "vehicles": 4, "obstacles": [(3, 2), (3, 3), (3, 4)]},
    {"grid": "6x6", "vehicles": 2, "separation": 2},
    {"grid": "3x6", "vehicles": 3, "goal": (3, 6), "obstacles": [(2, 3)], "flight": "sim"},
]


@pytest.mark.parametrize("room", ROOMS_NEVER_MEET, ids=["4x4-2", "5x5-4-wall", "6x6-2-K2", "3x6-3-sim"])
def test_no_two_vehicles_ever_hold_one_cell_and_the_journal_is_a_team_session(root, room):
    """Random agents over 3 seeds: after every step the vehicles are apart (checked live), every committed
    move in the journal is (checked from the journal alone), and check replays it; `uavq check` and
    `history` read it as any team session's, a row per vehicle."""
    for seed in range(3):
        name = f"t{seed}"
        env = parallel_env(session=(root, name), config={"learning": {"seed": seed}}, **room)
        starts = env.starts
        goals = _random_rounds(env, seed, episodes=3)
        env.close()
        recs = _records(root, name)
        assert _never_closer(recs, starts, env.config.team.separation) > 0
        steps = [r for r in recs if r["t"] == "step"]
        assert {r["vehicle"] for r in steps} == set(range(1, len(starts) + 1))
        with open_session(root, name) as s:
            assert s.total_steps == len(steps) and len(s.episodes) == goals > 0
            assert [t.cell for t in s.tracks] == starts  # every vehicle flown back to its start by reset
        report = check_session(root, name)
        assert report.sound and report.steps == len(steps), report
    if room != ROOMS_NEVER_MEET[0]:
        return  # (the commands once: what they read is what check_session checked)
    r = run_uavq(root, "check", "t0")
    assert r.returncode == 0 and "is sound" in r.stdout, r.stdout + r.stderr
    r = run_uavq(root, "history", "t0", "--json")
    assert r.returncode == 0, r.stderr
    assert {row["vehicle"] for row in json.loads(r.stdout)["rows"]} == set(range(1, len(starts) + 1))


def test_a_seed_gives_the_same_journal_twice(root):
    """Two new sessions, the same seed and the same agents (random, seeded): the same journal, byte for byte,
    on the simulator with gusts and noise (so every flight time and landing order comes from the seed)."""
    journals = []
    for name in ("a", "b"):
        env = parallel_env(grid="4x4", vehicles=3, flight="sim", session=(root, name),
                           config={"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}})
        _random_rounds(env, 5, episodes=2)
        env.close()
        journals.append((root / name / "journal.jsonl").read_bytes())
    assert journals[0] == journals[1] and journals[0].count(b'"round"') > 20
    env = parallel_env(grid="4x4", vehicles=3, flight="sim", session=(root, "c"),
                       config={"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}})
    _random_rounds(env, 6, episodes=2)
    env.close()
    assert (root / "c" / "journal.jsonl").read_bytes() != journals[0]  # (the seed matters)


def _q_learning_through(env, seed, episodes, alpha=0.1, gamma=0.9, epsilon=0.5):
    """The paper's tabular Q-learning, one table shared by every agent, as an outside learner writes it against
    the PettingZoo API: it learns from the moves that happened (info["moved"]), in the order they landed
    (their flight times, ties by agent), and nothing from a refused one."""
    rng = np.random.default_rng(seed)
    agents = env.possible_agents
    q = np.zeros((env.observation_space(agents[0]).n, env.action_space(agents[0]).n))
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        while env.agents:
            acts = {}
            for a in env.agents:
                u0, u1 = rng.random(2)
                best = np.flatnonzero(q[obs[a]] == q[obs[a]].max())
                acts[a] = (min(int(u1 * q.shape[1]), q.shape[1] - 1) if u0 < epsilon
                           else int(best[min(int(u1 * len(best)), len(best) - 1)]))
            obs2, r, term, trunc, info = env.step(acts)
            landed = sorted((info[a]["flight_s"], agents.index(a), a) for a in acts if info[a]["moved"])
            for _, _, a in landed:
                future = 0.0 if term[a] else gamma * q[obs2[a]].max()
                q[obs[a], acts[a]] = (1.0 - alpha) * q[obs[a], acts[a]] + alpha * (r[a] + future)
            obs = obs2
        obs, _ = env.reset()
    return q


@pytest.mark.parametrize("flight", ["none", "sim"])
def test_an_outside_learners_table_is_the_team_sessions_bit_for_bit(root, flight):
    """What the session learns from the journal (the room's own transitions, in landing order) is what an
    outside learner that skips refused moves learns: the same table, bit for bit. A refused move taught
    neither anything."""
    env = parallel_env(grid="4x4", vehicles=3, flight=flight, session=(root, "t"),
                       config={"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}})
    q_env = _q_learning_through(env, 3, episodes=4)
    env.close()
    with open_session(root, "t") as s:
        q_session = s.q.reshape(-1, s.grid.n_actions)
    assert np.count_nonzero(q_env) > 10 and q_env.tobytes() == q_session.tobytes()


def test_a_round_cut_by_a_kill_is_flown_by_the_next_reset_and_train_episode_carries_on(root):
    """The journal as a SIGKILL between a round's commits leaves it (it ends on the round's first record,
    whose plan names the moves still in flight; the snapshot before it): the next environment's reset flies
    those moves first, exactly as they were flown (the same records, byte for byte: nothing committed is
    lost, nothing flown differs), and `uavq check` passes; then `train-episode` carries the session on."""
    journal = root / "t" / "journal.jsonl"
    env = parallel_env(grid="5x5", vehicles=3, flight="sim", session=(root, "t"),
                       config={"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):
        env.session.checkpoint()  # (the snapshot before the round to be cut)
        env.step({a: int(rng.integers(4)) for a in env.agents})
        recs = _records(root, "t")
        last = [r for r in recs if r.get("round") == recs[-1]["round"]]
        if len(last) >= 2:
            break
    assert len(last) >= 2, "no round of two moves or more in 40"
    env.session.close()  # as a kill leaves it: no checkpoint, the lock gone with the process
    env.session = None
    env.close()
    lines = journal.read_bytes().splitlines(keepends=True)
    keep = len(lines) - len(last) + 1
    planned = last[0]["plan"]
    assert len(planned) == len(last) - 1
    journal.write_bytes(b"".join(lines[:keep]))  # the round's first commit; the others in flight
    env2 = parallel_env(grid="5x5", vehicles=3, flight="sim", session=(root, "t"),
                        config={"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05}})
    assert env2.session.pending == [tuple(m) for m in planned]
    env2.reset()
    assert not env2.session.pending and env2.cells == env2.starts
    env2.close()
    assert journal.read_bytes().splitlines(keepends=True)[:len(lines)] == lines  # the round as it was flown
    r = run_uavq(root, "check", "t")
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_uavq(root, "train-episode", "t", "-n", "2", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_uavq(root, "check", "t")
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_session_of_another_team_or_one_vehicle_is_refused(root):
    parallel_env(grid="4x4", vehicles=2, session=(root, "two")).close()
    with pytest.raises(InvalidConfig, match="is a team of 2 vehicles, not 3"):
        parallel_env(grid="4x4", vehicles=3, session=(root, "two"))
    with pytest.raises(InvalidConfig, match=r"starts 1,1 4,1 there, 1,1 1,4 here"):
        parallel_env(grid="4x4", starts=[(1, 1), (1, 4)], session=(root, "two"))
    with pytest.raises(InvalidConfig, match="a team's is uavq_cli.env.parallel_env's"):
        RoomEnv(grid="4x4", session=(root, "two"))
    RoomEnv(grid="4x4", session=(root, "one")).close()
    with pytest.raises(InvalidConfig, match="is one vehicle, not 2"):
        parallel_env(grid="4x4", vehicles=2, session=(root, "one"))
    parallel_env(grid="4x4", vehicles=2, session=(root, "two")).close()  # the same team: fine, the lock released


AGENT = textwrap.dedent("""
    import sys
    import numpy as np
    from uavq_cli.env import parallel_env
    env = parallel_env(grid="4x4", vehicles=3, flight="sim", session=(sys.argv[1], "agent"), max_cycles=12)
    rng = np.random.default_rng(1)
    env.reset(seed=1)
    n = 0
    while True:
        obs, r, term, trunc, info = env.step({a: int(rng.integers(4)) for a in env.agents})
        n += sum(i["moved"] for i in info.values())
        print(n, flush=True)  # every move of the round is committed before it is said
        if not env.agents:
            env.reset()
""")


@pytest.mark.crash
def test_an_outside_teams_flights_survive_a_sigkill(root):
    """A random team flies through the environment into a session, its episodes cut at 12 rounds (so resets
    start episodes over); SIGKILLed after 60 said moves: every move it was told of is committed, `uavq check`
    passes, and a new environment carries the session on."""
    said = kill_after_said([sys.executable, "-c", AGENT, str(root)], 60, subprocess_env(root))
    assert said >= 60
    with open_session(root, "agent") as s:
        assert s.total_steps >= said
    assert (root / "agent" / "journal.jsonl").read_bytes().count(b'"t":"reset"') >= 1
    r = run_uavq(root, "check", "agent")
    assert r.returncode == 0, r.stdout + r.stderr
    env = parallel_env(grid="4x4", vehicles=3, flight="sim", session=(root, "agent"))
    _random_rounds(env, 2, episodes=1)
    env.close()
    r = run_uavq(root, "check", "agent")
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_new_team_session_is_sound_before_its_first_snapshot(root):
    """A team session killed before its first snapshot (the SIGKILL above hit it) was reported damaged:
    init's state.json held no team tracks, the journal replayed to its header every vehicle's initial one."""
    r = run_uavq(root, "init", "t", "--vehicles", "3", "--grid", "4x4")
    assert r.returncode == 0, r.stderr
    r = run_uavq(root, "check", "t")
    assert r.returncode == 0 and "is sound" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("reset, says", [
    ({"t": "reset", "episode": 1, "vehicle": 3}, "a record of vehicle 3 in a session of 2 vehicles"),
    ({"t": "reset", "episode": 1, "vehicle": 2}, "a reset of episode 1 where the vehicle 2 is at step 0"),
    ({"t": "reset", "episode": 1}, "a record of no vehicle in a session of 2 vehicles"),
    ({"t": "reset", "episode": 1, "vehicle": "1"}, "vehicle '1' is not a whole number"),
])
def test_a_team_reset_record_that_does_not_follow_on_is_damage(root, reset, says):
    """A team's reset names a vehicle of the team that is mid-episode: a journal line saying otherwise (CRC
    chain intact) is damage, named with its line, by check and by every load."""
    from conftest import chained_line

    env = parallel_env(grid="3x3", starts=[(1, 1), (3, 1)], session=(root, "t"))
    env.reset()
    env.step({"uav_1": 0, "uav_2": 1})  # North: 1,2; West: 2,1 - both at step 1
    env.close()
    journal = root / "t" / "journal.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines) + chained_line({"t": "reset", "episode": 1, "vehicle": 2}, lines[-1]))
    assert check_session(root, "t").sound  # a reset of vehicle 2 mid-episode follows on
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines) + chained_line(reset, lines[-1]))
    report = check_session(root, "t")
    assert not report.sound and any(says in f.detail and f"line {len(lines) + 1}" in f.detail
                                    for f in report.findings), report.findings
