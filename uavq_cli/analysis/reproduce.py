"""The paper's simulation experiment replayed across many seeds at once, vectorised with numpy.

A session trained on the simulator and :func:`run_seeds` make the same decisions from the same seed: the
random stream contract in :mod:`uavq_cli.qlearning` says every learning step draws exactly two doubles
from ``np.random.default_rng(seed)``, and nothing else in learning is random. So the flight itself can be
skipped: each seed's stream is pre-drawn in blocks (``rng.random(2 * K)`` is the same sequence as ``K``
calls of ``rng.random(2)``), all seeds step in lockstep with per-seed state, and the greedy-optimality
check after each finished episode runs for all seeds that just finished, as array operations
(:mod:`.optimality`, which also lays the room out as the flat arrays the lockstep steps through).

Cells are flattened to ``c = (x - 1) * height + (y - 1)``, so a per-seed Q-table of shape ``(W*H, 4)``
reshapes to the session's ``(W, H, 4)`` layout. A room with levels flattens ``(x, y, z)`` the same way (C
order, ``c = ((x - 1) * height + (y - 1)) * levels + (z - 1)``) into a ``(W*H*L, 6)`` table, the session's
``(W, H, L, 6)``; the same lockstep code runs it, with six actions instead of four.

With planning (``planning="dyna"`` or ``"sweep"``, :mod:`uavq_cli.planning`) every step's planning depends on
the whole table, so the seeds run one after the other, step by step, through the very functions training
uses (:func:`_run_seed_planned`); the decisions are again exactly a session's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config import DEFAULT_PATIENCE
from ..errors import UavqError
from ..grid import N_ACTIONS, N_ACTIONS_3D, Grid
from ..learner import Learner
from .flight_time import BATTERY_FLIGHT_S, MOVES_PER_BATTERY, battery_model
from .optimality import _flat, _greedy_optimal, _max_actions, _tables

# The paper's reported numbers, for the side-by-side table.
PAPER = {
    "episodes_to_converge_sim": 39,
    "episodes_to_converge_real": 38,
    "optimal_steps": 8,
    "first_episode_steps_real": 100,
}

DEFAULT_EPISODES = 100
DEFAULT_MAX_EPISODE_STEPS = 100_000
_BLOCK_PAIRS = 512  # uniform pairs drawn per seed at a time
_CHECK_BATCH_CELLS = 2_000_000  # Q-table cells buffered before a batched greedy check


def _tie_tables(n_act: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ε-greedy's tie-breaking by table for ``n_act`` actions: each action's bit, and for each set of tied
    best actions as an ``n_act``-bit mask, how many they are and the k-th of them in action order."""
    masks = range(1 << n_act)
    bits = np.array([1 << a for a in range(n_act)], dtype=np.int64)
    popcount = np.array([bin(m).count("1") for m in masks], dtype=np.int64)
    kth = np.array([[([a for a in range(n_act) if m >> a & 1] + [0] * n_act)[k] for k in range(n_act)]
                    for m in masks], dtype=np.int64)
    return bits, popcount, kth


_TIE_TABLES = {n: _tie_tables(n) for n in (N_ACTIONS, N_ACTIONS_3D)}  # the flat room's 4 actions, with levels 6


class EpisodeTooLong(UavqError):
    """An episode did not reach the goal within the step limit (rewards or ε keep the UAV from it)."""

    exit_code = 2


@dataclass(frozen=True)
class SeedRuns:
    """Per-seed results of :func:`run_seeds`; ``S`` seeds, ``E`` episodes.

    ``steps`` (S, E) int: steps of each episode. ``optimal`` (S, E) bool: greedy policy optimal after that
    episode. ``first_optimal`` / ``converged_at`` (S,) int: 1-based episode, 0 where there is none
    (see :func:`uavq_cli.qlearning.convergence`). ``real_steps_to_converge`` (S,) int: steps flown in
    episodes 1..converged_at, 0 where not converged. ``q`` (S, W, H, 4) float64: the final Q-tables.
    ``planning``/``planning_steps``: the mode and N (:mod:`uavq_cli.planning`); ``planning_s``: seconds of
    compute spent in planning, all seeds together (0 without planning). ``proof_moves`` (with planning): the
    flown moves after which the model first proved the greedy path's length optimal
    (:func:`uavq_cli.planning.proved_length`), 0 where it never did. ``stop_moves``: the flown moves after
    which ``train-episode --until-converged --patience P`` stops: the first step at which the flown moves
    prove the greedy path optimal (with planning; :func:`uavq_cli.planning.proof`), or the end of the first
    episode that makes P optimal episodes in a row, whichever comes first; 0 where neither happened.
    """

    seeds: np.ndarray
    steps: np.ndarray
    optimal: np.ndarray
    first_optimal: np.ndarray
    converged_at: np.ndarray
    real_steps_to_converge: np.ndarray
    q: np.ndarray
    optimal_steps: int
    planning: str = "none"
    planning_steps: int = 0
    planning_s: float = 0.0   # compute spent planning, all seeds together, s
    proof_moves: Optional[np.ndarray] = None  # (S,) int: flown moves after which the model proved it, 0: never
    stop_moves: Optional[np.ndarray] = None   # (S,) int: flown moves when --until-converged stops, 0: never
    patience: int = DEFAULT_PATIENCE

    @property
    def total_learning_steps(self) -> int:
        """All Q-updates of all seeds together."""
        return int(self.steps.sum())


def run_seeds(grid: Grid, seeds, episodes: int = DEFAULT_EPISODES, alpha: float = 0.1, gamma: float = 0.9,
              epsilon: float = 0.5, goal_reward: float = 100.0, step_reward: float = -1.0,
              max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS, epsilon_decay: float = 1.0,
              epsilon_min: float = 0.0, planning: str = "none", planning_steps: int = 0,
              on_seed=None, on_progress=None, patience: int = DEFAULT_PATIENCE) -> SeedRuns:
    """Train one Q-table per seed for ``episodes`` episodes from ``grid.start``, all seeds in lockstep.
    ``on_progress(done, total)``, if given, hears the episodes finished over all seeds as they finish
    (without planning; with it, ``on_seed`` below).

    Exactly what :func:`uavq_cli.training.train` decides for a session with ``learning.seed = seed``:
    same actions, same Q-values bit for bit, same per-episode greedy-optimality flags.
    Raises EpisodeTooLong if an episode takes more than ``max_episode_steps`` steps. With planning,
    ``on_seed(done, total)`` is called after each seed (the seeds run one at a time).
    """
    seeds = np.asarray(list(seeds), dtype=np.int64)
    if seeds.ndim != 1 or len(seeds) == 0:
        raise ValueError("run_seeds needs at least one seed")
    if episodes < 1:
        raise ValueError("run_seeds needs at least one episode")
    n_seeds = len(seeds)
    c_count = grid.n_cells
    n_act = grid.n_actions  # 4, or 6 in a room with levels (the same code, wider rows)
    nxt, dist, src = _tables(grid)
    start = _flat(grid, grid.start)
    goal = _flat(grid, grid.goal)
    d0 = int(dist[start])
    if d0 < 0:
        raise ValueError("the goal cannot be reached from the start")

    # ε per episode, computed by the very function training uses (bit-identical thresholds)
    learner = Learner(grid, alpha, gamma, epsilon, goal_reward, step_reward, epsilon_decay, epsilon_min)
    eps_of_episode = np.array([learner.epsilon_at(e + 1) for e in range(episodes)])
    if planning != "none":
        return _run_planned(learner, seeds, episodes, eps_of_episode, max_episode_steps, planning, planning_steps,
                            on_seed, (nxt, dist, src), d0, patience)
    rngs = [np.random.default_rng(int(s)) for s in seeds]
    q = np.zeros((n_seeds, c_count, n_act), dtype=np.float64)
    maxa = _max_actions
    bits, popcount, kth = _TIE_TABLES[n_act]  # ε-greedy's tie-break, by table
    steps = np.zeros((n_seeds, episodes), dtype=np.int64)
    optimal = np.zeros((n_seeds, episodes), dtype=bool)
    cell = np.full(n_seeds, start, dtype=np.int64)
    ep = np.zeros(n_seeds, dtype=np.int64)
    k = np.zeros(n_seeds, dtype=np.int64)                      # steps so far in the current episode
    active = np.arange(n_seeds)
    # Every active seed consumes one pair per lockstep iteration, so one block pointer serves them all.
    u = np.empty((_BLOCK_PAIRS, n_seeds, 2))
    ptr = _BLOCK_PAIRS
    check_batch = max(1, _CHECK_BATCH_CELLS // (c_count * n_act))
    pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    n_pending = 0
    finished = 0

    def flush() -> None:
        nonlocal n_pending
        if pending:
            idx = np.concatenate([p[0] for p in pending])
            eps = np.concatenate([p[1] for p in pending])
            optimal[idx, eps] = _greedy_optimal(np.concatenate([p[2] for p in pending]), start, d0, nxt,
                                                dist, src)
            pending.clear()
            n_pending = 0

    while len(active):
        if ptr == _BLOCK_PAIRS:
            for i in active:
                u[:, i] = rngs[i].random(2 * _BLOCK_PAIRS).reshape(_BLOCK_PAIRS, 2)
            ptr = 0
        ua = u[ptr][active]
        ptr += 1
        s = cell[active]
        row = q[active, s]                                          # (m, 4)
        # ε-greedy exactly as qlearning.choose_action: the int(u1*n)-th of the n tied best actions
        best = (row == maxa(row)[:, None]) @ bits                       # tied best actions as a bit mask
        n_best = popcount[best]
        pick = np.minimum((ua[:, 1] * n_best).astype(np.int64), n_best - 1)
        greedy_a = kth[best, pick]
        explore_a = np.minimum((ua[:, 1] * n_act).astype(np.int64), n_act - 1)
        eps = epsilon if epsilon_decay == 1.0 else eps_of_episode[ep[active]]
        a = np.where(ua[:, 0] < eps, explore_a, greedy_a)
        s2 = nxt[s, a]
        done = s2 == goal
        # the learner's reward and Q update, over the seeds' arrays (the same floats as a session's)
        r = learner.reward(done)
        q[active, s, a] = learner.target(row[np.arange(len(active)), a], r, maxa(q[active, s2]), done)
        cell[active] = s2
        k[active] += 1

        if done.any():
            fin = active[done]
            finished += len(fin)
            if on_progress is not None:
                on_progress(finished, n_seeds * episodes)
            steps[fin, ep[fin]] = k[fin]
            # the check is batched: its per-call overhead dominates when only a few seeds finish at once
            pending.append((fin, ep[fin], q[fin]))
            n_pending += len(fin)
            if n_pending >= check_batch:
                flush()
            ep[fin] += 1
            k[fin] = 0
            cell[fin] = start
            active = active[ep[active] < episodes]
        if len(active) and k[active].max() > max_episode_steps:
            i = active[np.argmax(k[active])]
            raise EpisodeTooLong(f"seed {int(seeds[i])}: episode {int(ep[i]) + 1} did not reach the goal within "
                                 f"{max_episode_steps} steps")

    flush()
    return _seed_runs(seeds, steps, optimal, q.reshape(n_seeds, *grid.shape, n_act), d0, patience=patience)


def patience_stop_moves(steps: np.ndarray, optimal: np.ndarray, patience: int) -> np.ndarray:
    """Per seed, the flown moves through the first episode after which the greedy policy had been optimal
    after each of the last ``patience`` episodes (``--until-converged``'s rule), 0 where none was."""
    n, episodes = optimal.shape
    moves = steps.cumsum(axis=1)                                  # moves flown through each episode
    if patience < 1:                                              # the rule holds after the first episode
        return moves[:, 0].copy() if episodes else np.zeros(n, dtype=np.int64)
    if patience > episodes:
        return np.zeros(n, dtype=np.int64)
    # episodes e-patience+1..e all optimal: the optimal count over that window is patience
    count = np.concatenate([np.zeros((n, 1), dtype=np.int64), optimal.cumsum(axis=1)], axis=1)
    full = (count[:, patience:] - count[:, :-patience]) == patience   # (n, episodes - patience + 1), window ends
    found = full.any(axis=1)
    end = full.argmax(axis=1) + patience - 1                      # the first window's last episode (0-based)
    return np.where(found, moves[np.arange(n), end], 0)


def _convergence_of_seeds(steps: np.ndarray, optimal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`uavq_cli.qlearning.convergence` of every seed's row at once, 0 for its None: the first optimal
    episode, the converged-at episode (the start of the final run of optimal episodes, if the last one
    is), and the moves flown through that episode."""
    n, episodes = optimal.shape
    if episodes == 0:
        zero = np.zeros(n, dtype=np.int64)
        return zero, zero.copy(), zero.copy()
    rows = np.arange(n)
    first = np.where(optimal.any(axis=1), optimal.argmax(axis=1) + 1, 0)
    failed = ~optimal[:, ::-1]                                    # episodes from the last one back
    last_failed = np.where(failed.any(axis=1), episodes - 1 - failed.argmax(axis=1), -1)   # 0-based, -1: none
    conv = np.where(optimal[:, -1], last_failed + 2, 0)
    moves = steps.cumsum(axis=1)
    real = np.where(conv > 0, moves[rows, np.maximum(conv - 1, 0)], 0)
    return first.astype(np.int64), conv.astype(np.int64), real.astype(np.int64)


def _seed_runs(seeds, steps, optimal, q, d0, patience=DEFAULT_PATIENCE, proof_moves=None, proof_stop=None,
               **planning) -> SeedRuns:
    first, conv, real = _convergence_of_seeds(steps, optimal)
    stop = patience_stop_moves(steps, optimal, patience)
    if proof_stop is not None:  # whichever came first
        stop = np.where((proof_stop > 0) & ((stop == 0) | (proof_stop < stop)), proof_stop, stop)
    return SeedRuns(seeds=seeds, steps=steps, optimal=optimal, first_optimal=first, converged_at=conv,
                    real_steps_to_converge=real, q=q, optimal_steps=d0, proof_moves=proof_moves, stop_moves=stop,
                    patience=patience, **planning)


def _run_planned(learner: Learner, seeds, episodes, eps_of_episode, max_episode_steps, mode, n, on_seed, tables,
                 d0, patience) -> SeedRuns:
    from ..planning import Model, Planner

    grid = learner.grid

    n_seeds = len(seeds)
    steps = np.zeros((n_seeds, episodes), dtype=np.int64)
    optimal = np.zeros((n_seeds, episodes), dtype=bool)
    q = np.zeros((n_seeds, *grid.shape, grid.n_actions))
    proof_moves = np.zeros(n_seeds, dtype=np.int64)
    proof_stop = np.zeros(n_seeds, dtype=np.int64)
    total_s = 0.0
    for i, seed in enumerate(seeds.tolist()):
        learner.planner = Planner(mode, n, learner.alpha, learner.gamma, seed, goal_reward=learner.goal_reward,
                                  step_reward=learner.step_reward, goal=_flat(grid, grid.goal),
                                  start=_flat(grid, grid.start), shape=tuple(grid.shape))
        learner.model = Model(grid.n_cells, grid.n_actions)
        steps[i], optimal[i], q[i], spent, proof_moves[i], proof_stop[i] = _run_seed_planned(
            learner, seed, episodes, eps_of_episode, max_episode_steps, tables)
        total_s += spent
        if on_seed is not None:
            on_seed(i + 1, n_seeds)
    return _seed_runs(seeds, steps, optimal, q, d0, patience=patience, proof_moves=proof_moves,
                      proof_stop=proof_stop, planning=mode, planning_steps=n, planning_s=total_s)


def percentiles(values: np.ndarray) -> dict:
    """``{median, p10, p90}`` of ``values`` (numpy's default linear interpolation, rounded to 3 decimals);
    None for no values."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"median": None, "p10": None, "p90": None}
    p10, med, p90 = np.percentile(v, [10, 50, 90])
    return {"median": round(float(med), 3), "p10": round(float(p10), 3), "p90": round(float(p90), 3)}


def steps_after_convergence(runs: SeedRuns) -> np.ndarray:
    """Per converged seed with episodes left after it, the mean flown steps of the episodes after the
    one from which the greedy policy stays optimal: what exploration still costs once learning is done."""
    out = [runs.steps[i, c:].mean() for i, c in enumerate(runs.converged_at) if 0 < c < runs.steps.shape[1]]
    return np.asarray(out, dtype=np.float64)


def flight_estimate(runs: SeedRuns, move_times_s: dict) -> dict:
    """Per way of flying (``move_times_s``: ``{"pid": seconds of sampled moves, ...}``, from
    :func:`uavq_cli.sim.sample_move_times`) the flight seconds and batteries (:data:`BATTERY_FLIGHT_S` each)
    to converge and to stop as ``train-episode --until-converged`` would: each seed's moves times the mean
    sampled move (the repositioning flights between episodes not counted, as in the moves)."""
    conv, stopped = runs.converged_at > 0, runs.stop_moves > 0
    out = {"battery_model": battery_model()}
    for move, times in move_times_s.items():
        mean_s = float(np.mean(times))
        to_converge = runs.real_steps_to_converge[conv] * mean_s
        to_stop = runs.stop_moves[stopped] * mean_s
        out[move] = {"move_s": {**percentiles(times), "mean": round(mean_s, 3), "moves_sampled": int(len(times))},
                     "flight_s_to_converge": percentiles(to_converge),
                     "batteries_to_converge": percentiles(np.ceil(to_converge / BATTERY_FLIGHT_S)),
                     "battery_fraction_to_converge": percentiles(to_converge / BATTERY_FLIGHT_S),
                     "until_converged_flight_s": percentiles(to_stop),
                     "until_converged_batteries": percentiles(np.ceil(to_stop / BATTERY_FLIGHT_S))}
        if runs.proof_moves is not None:
            to_proof = runs.proof_moves[runs.proof_moves > 0] * mean_s
            out[move]["flight_s_to_proof"] = percentiles(to_proof)
            out[move]["batteries_to_proof"] = percentiles(np.ceil(to_proof / BATTERY_FLIGHT_S))
    return out


def summarize(runs: SeedRuns, move_times_s: Optional[dict] = None) -> dict:
    """The numbers ``uavq reproduce --json`` prints. Convergence statistics are over the seeds whose
    greedy policy is optimal at the end (``seeds_converged`` of ``seeds``). With ``move_times_s``, also the
    flight time and batteries per way of flying (:func:`flight_estimate`), under ``"flight"``."""
    conv = runs.converged_at > 0
    out = {
        "seeds": int(len(runs.seeds)),
        "episodes": int(runs.steps.shape[1]),
        "seeds_converged": int(conv.sum()),
        "episodes_to_converge": percentiles(runs.converged_at[conv]),
        "first_optimal_episode": percentiles(runs.first_optimal[runs.first_optimal > 0]),
        "first_episode_steps": percentiles(runs.steps[:, 0]),
        "real_steps_to_converge": percentiles(runs.real_steps_to_converge[conv]),
        "steps_per_episode_after_convergence": percentiles(steps_after_convergence(runs)),
        "optimal_steps": int(runs.optimal_steps),
        "total_learning_steps": runs.total_learning_steps,
        "planning": {"mode": runs.planning, "steps": runs.planning_steps,
                     "compute_ms_per_flown_step": round(runs.planning_s / max(1, runs.total_learning_steps) * 1000, 4)},
        "batteries_to_converge": percentiles(np.ceil(runs.real_steps_to_converge[conv] / MOVES_PER_BATTERY)),
        "paper": dict(PAPER),
    }
    stopped = runs.stop_moves > 0
    out["until_converged"] = {  # what train-episode --until-converged --patience P would fly
        "patience": runs.patience, "seeds_stopped": int(stopped.sum()),
        "moves": percentiles(runs.stop_moves[stopped]),
        "batteries": percentiles(np.ceil(runs.stop_moves[stopped] / MOVES_PER_BATTERY))}
    if runs.proof_moves is not None:
        proved = runs.proof_moves > 0
        out["seeds_proved"] = int(proved.sum())
        out["moves_to_proof"] = percentiles(runs.proof_moves[proved])
    if move_times_s:
        out["flight"] = flight_estimate(runs, move_times_s)
    return out


def _run_seed_planned(learner: Learner, seed: int, episodes: int, eps_of_episode: np.ndarray, max_episode_steps: int,
                      tables) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One seed with planning, step by step: :func:`uavq_cli.training.train`'s learning step, the learner's
    (a fresh model and planner for the seed), without the flight. Returns ``(steps, optimal, q, planning_s, proof_moves,
    proof_stop)``: the flown moves after which the model first proved the shortest path, and after which the
    proof held for the greedy policy too (``train-episode --until-converged`` stops there), 0 for never."""
    import time

    from ..planning import greedy_follows, proved_length
    from ..qlearning import greedy_is_optimal

    grid, model = learner.grid, learner.model
    _, dist_flat, _ = tables
    c_count, n_act = grid.n_cells, grid.n_actions
    start = _flat(grid, grid.start)
    dist = dist_flat.reshape(grid.shape)
    rng = np.random.default_rng(int(seed))
    q3 = np.zeros((*grid.shape, n_act), dtype=np.float64)  # the session's table layout
    q = q3.reshape(c_count, n_act)
    steps = np.zeros(episodes, dtype=np.int64)
    optimal = np.zeros(episodes, dtype=bool)
    u = rng.random(2 * _BLOCK_PAIRS).tolist()
    ptr = 0
    step_index = 0
    planning_s = 0.0
    proof_moves = proof_stop = 0
    proved_steps = None
    clock = time.perf_counter
    for e in range(episodes):
        eps = float(eps_of_episode[e])
        cell, k = grid.start, 0
        while True:
            if ptr == 2 * _BLOCK_PAIRS:
                u = rng.random(2 * _BLOCK_PAIRS).tolist()
                ptr = 0
            a = learner.act(q3, cell, eps, u[ptr], u[ptr + 1])
            ptr += 2
            nxt, r, done = learner.transition(cell, a)
            q_new = learner.update_value(q3, cell, a, r, nxt, done)
            t0 = clock()
            added = learner.apply(q3, cell, a, nxt, r, done, q_new, step_index)  # the update, then the planning
            planning_s += clock() - t0
            step_index += 1
            if not proof_stop:  # the model's proof changes only with a new pair; the greedy policy's at any step
                if proved_steps is None and added:
                    proved_steps = proved_length(model, start)
                    if proved_steps is not None:
                        proof_moves = step_index
                if proved_steps is not None and greedy_follows(q, model, start, proved_steps):
                    proof_stop = step_index
            cell, k = nxt, k + 1
            if done:
                break
            if k > max_episode_steps:
                raise EpisodeTooLong(f"seed {int(seed)}: episode {e + 1} did not reach the goal within "
                                     f"{max_episode_steps} steps")
        steps[e] = k
        optimal[e] = greedy_is_optimal(q3, grid, dist)
    return steps, optimal, q3, planning_s, proof_moves, proof_stop


PER_SEED_COLUMNS = ("seed", "first_optimal_episode", "converged_at_episode", "first_episode_steps",
                    "steps_to_converge", "steps_last_episode")


PLANNED_COLUMNS = ("proof_moves", "until_converged_moves")  # added with planning


def per_seed_columns(runs: SeedRuns) -> tuple[str, ...]:
    """The CSV's columns: PER_SEED_COLUMNS, and with planning PLANNED_COLUMNS after them."""
    return PER_SEED_COLUMNS + (PLANNED_COLUMNS if runs.proof_moves is not None else ())


def per_seed_rows(runs: SeedRuns) -> list[tuple[int, ...]]:
    """One row per seed (:func:`per_seed_columns`); 0 where a seed has no first-optimal or converged episode,
    no proof or no stop."""
    rows = [(int(runs.seeds[i]), int(runs.first_optimal[i]), int(runs.converged_at[i]), int(runs.steps[i, 0]),
             int(runs.real_steps_to_converge[i]), int(runs.steps[i, -1])) for i in range(len(runs.seeds))]
    if runs.proof_moves is None:
        return rows
    return [r + (int(runs.proof_moves[i]), int(runs.stop_moves[i])) for i, r in enumerate(rows)]


TEAM_STEPS_PER_CELL = 10  # reproduce --vehicles: a team not stopped after 10 learning steps per cell and vehicle fails


def run_team_seeds(config, seeds, vehicles: int, episodes: int = DEFAULT_EPISODES, patience: int = DEFAULT_PATIENCE,
                   separation: int = 1, on_seed=None, rule: Optional[str] = None) -> list[dict]:
    """A team of ``vehicles`` (docs/teams.md) per seed, and one vehicle beside it: each trains a throwaway
    session (a private temporary folder, removed after) on the simulator as ``train-episode
    --until-converged --patience P -n episodes`` would, the team from starts spread over the room from
    ``config``'s start, under the team's ``rule`` (``team.rule``, docs/teams.md; None: a new team's default). So
    the decisions are exactly a simulator session's, rounds and reservations included.
    Per seed: ``{"seed", "team": {...}, "one": {...}}``, each with ``moves`` (elapsed: a team's rounds,
    moves flown side by side counting once), ``steps`` (every vehicle's moves), ``stopped``, ``converged``
    (the greedy policy optimal at the stop), ``proof_moves`` (elapsed moves when the flown moves proved it,
    0: never) and, for the team, ``per_vehicle`` (each vehicle's own moves)."""
    import shutil
    import tempfile
    from pathlib import Path

    from ..backend import make_backend
    from ..config import TeamConfig
    from ..session import create_session, open_for_training
    from ..team import DEFAULT_TEAM_RULE, spread_starts
    from ..training import ConvergedFor, train

    grid = config.grid.to_grid()
    starts = spread_starts(grid, tuple(config.grid.start), vehicles, separation)
    team = TeamConfig(vehicles=vehicles, starts=tuple(starts[1:]), separation=separation,
                      rule=DEFAULT_TEAM_RULE if rule is None else rule)

    def fly(root: Path, name: str, cfg) -> dict:
        create_session(root, name, cfg)
        with open_for_training(root, name) as s, make_backend(s.config) as be:
            # a team whose vehicles hold each other's ways for good (the naive rule can: docs/teams.md) would
            # never stop: it is given TEAM_STEPS_PER_CELL learning steps per cell and vehicle, and fails there
            cap = TEAM_STEPS_PER_CELL * grid.n_cells * vehicles if s.n_vehicles > 1 else None
            result = train(s, be, episodes=episodes, max_steps=cap, callback=ConvergedFor(patience),
                           stop_on_proof=True)
            moves = s.round if s.n_vehicles > 1 else s.total_steps
            out = {"moves": moves, "steps": s.total_steps, "stopped": str(result.stopped),
                   "converged": result.stopped != "max_steps" and bool(s.greedy_optimal_now()),
                   # (stopping on the proof: the round, or the step, after which the flown moves proved it)
                   "proof_moves": moves if result.stopped == "proved" else 0, "episodes": len(s.episodes)}
            if s.n_vehicles > 1:
                own = [0] * s.n_vehicles
                for e in s.read_steps():
                    own[e.team.vehicle - 1] += 1
                out["per_vehicle"] = own
        return out

    out = []
    root = Path(tempfile.mkdtemp(prefix="uavq-reproduce-"))
    try:
        for i, seed in enumerate(seeds):
            learning = config.learning.model_copy(update={"seed": int(seed)})
            one = config.model_copy(update={"learning": learning})
            row = {"seed": int(seed), "team": fly(root, f"t{seed}", one.model_copy(update={"team": team})),
                   "one": fly(root, f"o{seed}", one)}
            out.append(row)
            if on_seed is not None:
                on_seed(i + 1, len(seeds))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return out


def summarize_team(rows: list[dict], vehicles: int, rule: str = "naive") -> dict:
    """``reproduce --vehicles``'s summary: the team's elapsed moves to stop (``until_converged.moves``) and to
    the proof, every vehicle's own, one vehicle's beside them, and the ratio of the medians."""
    def med(values):
        return percentiles(np.array(values)) if values else None

    team = [r["team"] for r in rows]
    one = [r["one"] for r in rows]
    stopped = [t["moves"] for t in team if t["converged"]]
    one_stopped = [o["moves"] for o in one if o["converged"]]
    out = {"vehicles": vehicles, "rule": rule, "seeds": len(rows),
           "seeds_converged": sum(t["converged"] for t in team),
           "until_converged": {"moves": med(stopped), "all_vehicles_moves": med([t["steps"] for t in team])},
           "moves_to_proof": med([t["proof_moves"] for t in team if t["proof_moves"]]),
           "per_vehicle_moves": med([m for t in team for m in t["per_vehicle"]]),
           "one_vehicle": {"seeds_converged": sum(o["converged"] for o in one),
                           "until_converged": {"moves": med(one_stopped)},
                           "moves_to_proof": med([o["proof_moves"] for o in one if o["proof_moves"]])},
           "per_seed": rows}
    if stopped and one_stopped:
        out["elapsed_ratio_median"] = round(float(np.median(stopped)) / float(np.median(one_stopped)), 4)
    return out
