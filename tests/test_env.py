"""env: the room as a Gymnasium environment (uavq/Room-v0) — Gymnasium's own checker, vector environments,
the paper's Q-learning trained through it equal to a session bit for bit, and an outside agent's flights
journalled into a session that survives a SIGKILL and warm-starts another. (Flying it on ArduCopter SITL:
tests/test_sitl.py.)"""

from __future__ import annotations

import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uavq_cli.env  # noqa: F401  (registers uavq/Room-v0)
from conftest import run_uavq, subprocess_env
from processes import kill_after_said
from uavq_cli.backend import make_backend
from uavq_cli.config import SessionConfig
from uavq_cli.env import RoomEnv
from uavq_cli.errors import InvalidConfig
from uavq_cli.session import create_session, open_for_training, open_session
from uavq_cli.training import train

NOISY = {"sim": {"noise_std_m": 0.02, "gust_std_mps": 0.05, "yaw_deg": 20.0}}


@pytest.mark.parametrize("kwargs", [
    {"grid": "5x5"},
    {"grid": "4x3", "goal": (4, 2), "obstacles": [(2, 2)], "flight": "sim", "config": NOISY},
    {"grid": "3x3x2", "flight": "sim"},
], ids=["paper-no-flight", "obstacles-noisy-sim", "levels-sim"])
def test_gymnasiums_checker_passes(kwargs):
    env = gym.make("uavq/Room-v0", render_mode="ansi", **kwargs)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_spaces_rewards_and_the_step_limit():
    env = gym.make("uavq/Room-v0", grid="3x2", max_episode_steps=4)
    assert env.observation_space == gym.spaces.Discrete(6) and env.action_space == gym.spaces.Discrete(4)
    obs, info = env.reset(seed=3)
    assert info["cell"] == (1, 1) and env.unwrapped.cell_of(obs) == (1, 1)
    obs, r, term, trunc, info = env.step(1)  # West, off the grid: stays, -1
    assert (info["cell"], r, term, trunc) == ((1, 1), -1.0, False, False)
    for a, cell in ((3, (2, 1)), (3, (3, 1))):  # East, East
        obs, r, term, trunc, info = env.step(a)
        assert info["cell"] == cell and env.unwrapped.obs_of(cell) == obs
    obs, r, term, trunc, info = env.step(2)  # South off the grid: the 4th step, truncated by the limit
    assert (r, term, trunc) == (-1.0, False, True)
    env.reset()
    for a in (3, 3, 0):
        obs, r, term, trunc, info = env.step(a)
    assert (info["cell"], r, term, trunc) == ((3, 2), 100.0, True, False)
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.step(0)
    assert gym.make("uavq/Room-v0", grid="3x3x2").action_space.n == 6


@pytest.mark.parametrize("bad, says", [
    ({"grid": "5"}, "grid '5': expected WIDTHxHEIGHT"),
    ({"grid": "3x3", "goal": (9, 9)}, "goal"),
    ({"flight": "plane"}, "flight 'plane'"),
])
def test_a_bad_setting_is_one_line(bad, says):
    with pytest.raises(InvalidConfig, match=says.replace("(", r"\(")):
        RoomEnv(**bad)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_environments_on_the_simulator(mode):
    envs = gym.make_vec("uavq/Room-v0", num_envs=3, vectorization_mode=mode, grid="4x4", flight="sim")
    try:
        obs, info = envs.reset(seed=0)
        assert list(obs) == [0, 0, 0]
        obs, r, term, trunc, info = envs.step(np.array([0, 3, 1]))  # North, East, West (stays)
        assert list(obs) == [1, 4, 0] and list(r) == [-1.0, -1.0, -1.0]
        assert all(f > 0.0 for f in info["flight_s"])  # every move was flown
    finally:
        envs.close()


def q_learning_through(env, seed: int, episodes: int, alpha=0.1, gamma=0.9, epsilon=0.5) -> np.ndarray:
    """The paper's tabular Q-learning as an outside agent writes it, CleanRL-style, against the Gymnasium API
    only. It follows uavq's documented random stream (uavq_cli.qlearning): two uniforms a step, u0 < ε
    explores with action int(u1·n), else the int(u1·k)-th of the k best actions."""
    rng = np.random.default_rng(seed)
    n_obs, n_act = env.observation_space.n, env.action_space.n
    q = np.zeros((n_obs, n_act))
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            u0, u1 = rng.random(2)
            if u0 < epsilon:
                a = min(int(u1 * n_act), n_act - 1)
            else:
                best = np.flatnonzero(q[obs] == q[obs].max())
                a = int(best[min(int(u1 * len(best)), len(best) - 1)])
            obs2, r, term, trunc, _ = env.step(a)
            future = 0.0 if term else gamma * q[obs2].max()
            q[obs, a] = (1.0 - alpha) * q[obs, a] + alpha * (r + future)
            obs, done = obs2, term or trunc
    return q


@pytest.mark.parametrize("grid, flight", [("5x5", "none"), ("5x5", "sim"), ("3x3x2", "none")])
def test_q_learning_through_the_environment_is_a_session_bit_for_bit(tmp_path, grid, flight):
    seed, episodes = 7, 12
    env = gym.make("uavq/Room-v0", grid=grid, flight=flight, config={"learning": {"seed": seed}},
                   max_episode_steps=100_000)
    q_env = q_learning_through(env, seed, episodes)
    env.close()

    cfg = env.unwrapped.config
    create_session(tmp_path, "s", cfg)
    s = open_for_training(tmp_path, "s")
    with make_backend(cfg) as backend:
        train(s, backend, episodes=episodes)
    q_session = s.q.reshape(-1, s.grid.n_actions)
    s.close()
    assert q_env.tobytes() == q_session.tobytes()
    assert np.count_nonzero(q_env) > 10  # it learned something


AGENT = textwrap.dedent("""
    import sys
    import gymnasium as gym
    import uavq_cli.env
    env = gym.make("uavq/Room-v0", grid="4x4", flight="sim", session=(sys.argv[1], "agent"), max_episode_steps=9)
    rng = __import__("numpy").random.default_rng(1)
    env.reset()
    n = 0
    while True:
        obs, r, term, trunc, info = env.step(int(rng.integers(4)))
        n += 1
        print(n, flush=True)  # step n is committed before it is said
        if term or trunc:
            env.reset()
""")


@pytest.mark.crash
def test_an_outside_agents_flights_are_journalled_and_survive_a_sigkill(root):
    """An agent flies random moves through the environment, its episodes cut by a 9-step limit (so resets
    start episodes over), journalling into a session; after 40 said steps it is SIGKILLed. Every step it
    was told of is committed; the session replays (uavq check), reads like any other (status) and
    warm-starts a new one."""
    said = kill_after_said([sys.executable, "-c", AGENT, str(root)], 40, subprocess_env(root))
    assert said >= 40
    with open_session(root, "agent") as s:
        assert s.total_steps >= said
        assert all(e.steps <= 9 for e in s.episodes)  # episodes ended at the goal within the limit
    assert (root / "agent" / "journal.jsonl").read_bytes().count(b'"t":"reset"') >= 1
    r = run_uavq(root, "check", "agent")
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_uavq(root, "status", "agent")
    assert r.returncode == 0 and "agent" in r.stdout, r.stderr
    r = run_uavq(root, "init", "warm", "--grid", "4x4", "--from-session", "agent")
    assert r.returncode == 0, r.stderr
    with open_session(root, "warm") as w, open_session(root, "agent") as a:
        assert w.q.tobytes() == a.q.tobytes()


def test_a_journal_session_must_be_the_same_room(tmp_path):
    create_session(tmp_path, "other", SessionConfig.model_validate({"grid": {"width": 3, "height": 3,
                                                                               "goal": [3, 3]}}))
    with pytest.raises(InvalidConfig, match="another room .grid 3x3 there, 4x4 here"):
        RoomEnv(grid="4x4", session=(tmp_path, "other"))
    with pytest.raises(InvalidConfig, match="rewards goal 100/step -1 there, goal 10/step -1 here"):
        RoomEnv(grid="3x3", config={"rewards": {"goal": 10}}, session=(tmp_path, "other"))
    with pytest.raises(InvalidConfig, match="mavlink backend needs"):  # and the lock is not left held
        RoomEnv(grid="3x3", flight="mavlink", session=(tmp_path, "other"))
    RoomEnv(grid="3x3", session=(tmp_path, "other")).close()  # the same room: fine, and the lock is released
    RoomEnv(grid="3x3", session=(tmp_path, "other")).close()


def test_a_journal_session_refuses_learning_settings_it_was_not_made_with(tmp_path):
    """config={'learning': {'alpha': 0.5}} on a session made with α=0.1 kept 0.1 without a word: the
    session journals with its own settings, so a difference the caller asked for is refused, naming it, as
    a different room or reward is; settings the caller did not give are the session's."""
    create_session(tmp_path, "s", SessionConfig.model_validate({"learning": {"seed": 3}}))
    with pytest.raises(InvalidConfig, match=r"session 's' in .* is made with other settings \(learning.alpha 0.1 "
                                            r"there, 0.5 here\); journal into a new session"):
        RoomEnv(config={"learning": {"alpha": 0.5, "seed": 3}}, session=(tmp_path, "s"))
    with pytest.raises(InvalidConfig, match=r"planning.mode none there, dyna here"):
        RoomEnv(config={"planning": {"mode": "dyna", "steps": 5}}, session=(tmp_path, "s"))
    RoomEnv(config={"learning": {"alpha": 0.1, "seed": 3}}, session=(tmp_path, "s")).close()  # as made: fine
    RoomEnv(session=(tmp_path, "s")).close()                       # nothing asked: the session's own
