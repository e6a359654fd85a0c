"""Tabular Q-learning as small pure functions (the paper's eq. 1 and 2).

The Q-table is a float64 array of shape ``(width, height, 4)`` indexed ``[x - 1, y - 1, action]``; in a
room with levels ``(width, height, levels, 6)`` indexed ``[x - 1, y - 1, z - 1, action]`` (``Grid.index``).

Random stream contract (relied on by ``reproduce``, which replays it vectorised across seeds): every
learning step draws exactly two doubles ``u = rng.random(2)`` from the session's generator.
``u[0] < epsilon`` explores, taking action ``int(u[1] * 4)`` (``int(u[1] * 6)`` with levels); otherwise the action is the
``int(u[1] * n)``-th of the ``n`` best actions in action order (uniform random tie-breaking).
"""

from __future__ import annotations

import numpy as np

from .grid import N_ACTIONS, N_ACTIONS_3D, Cell, Grid


def new_q_table(width: int, height: int, levels: int | None = None) -> np.ndarray:
    """Q₀ = 0 for every state and action: shape (width, height, 4), or (width, height, levels, 6)."""
    if levels is not None:
        return np.zeros((width, height, levels, N_ACTIONS_3D), dtype=np.float64)
    return np.zeros((width, height, N_ACTIONS), dtype=np.float64)


def q_update(q_sa, reward, max_q_next, alpha: float, gamma: float, terminal):
    """Q ← (1−α)·Q + α·[r + γ·maxₐ′ Q(s′, a′)]; a terminal s′ contributes no future value. Floats, or numpy
    arrays of many seeds' steps (``terminal`` a bool array): the same floats either way."""
    if isinstance(terminal, np.ndarray):
        future = np.where(terminal, 0.0, gamma * max_q_next)
    else:
        future = 0.0 if terminal else gamma * max_q_next
    return (1.0 - alpha) * q_sa + alpha * (reward + future)


def draw_uniforms(rng: np.random.Generator) -> tuple[float, float]:
    """The two doubles every step consumes (see the module docstring)."""
    u = rng.random(2)
    return float(u[0]), float(u[1])


def epsilon_at(epsilon: float, decay: float, minimum: float, episode: int) -> float:
    """ε for a (1-based) episode: ``epsilon · decay^(episode−1)``, never below ``minimum``.

    ``decay = 1`` (the default, and the paper's setting) is a constant ε. The decay is an option beyond
    the paper: fewer exploratory steps once learning is done (docs/epsilon.md has the numbers)."""
    if decay == 1.0:
        return epsilon
    return max(minimum, epsilon * decay ** (episode - 1))


def choose_action(q_row, epsilon: float, u_explore: float, u_pick: float) -> int:
    """ε-greedy with uniform random tie-breaking, driven by two given uniforms in [0, 1).

    ``q_row`` is the state's four (with levels six) action values (a list or a 1-D array)."""
    if u_explore < epsilon:
        n = len(q_row)
        return min(int(u_pick * n), n - 1)
    row = q_row.tolist() if isinstance(q_row, np.ndarray) else q_row
    m = max(row)
    best = [a for a, v in enumerate(row) if v == m]
    return best[min(int(u_pick * len(best)), len(best) - 1)]


def greedy_actions(q_row: np.ndarray) -> list[int]:
    """All actions of maximal value, in action order."""
    return [int(a) for a in np.flatnonzero(q_row == q_row.max())]


def greedy_is_optimal(q: np.ndarray, grid: Grid, dist: np.ndarray, frm: Cell | None = None,
                      override: tuple[Cell, int, float] | None = None) -> bool:
    """True when the greedy policy reaches the goal from ``frm`` in the fewest steps, however ties break.

    Every action of maximal value in every state the greedy policy can reach from ``frm`` must move one
    step closer to the goal (``dist`` from ``Grid.distances_to_goal``). Ties are not given the benefit
    of a lucky tie-break: a tie that includes a wrong action makes the policy not yet optimal.

    ``override = (cell, action, value)`` judges the table as if ``q[cell][action]`` were ``value``
    without writing it (a step about to be committed must not touch the live table before its commit).
    """
    frm = frm or grid.start
    ix = grid.index
    if dist[ix(frm)] < 0:
        return False
    stack, seen = [frm], set()
    while stack:
        cell = stack.pop()
        if cell == grid.goal or cell in seen:
            continue
        seen.add(cell)
        d = dist[ix(cell)]
        row = q[ix(cell)]
        if override is not None and cell == override[0]:
            row = row.copy()
            row[override[1]] = override[2]
        for a in greedy_actions(row):
            nxt = grid.step(cell, a)
            if dist[ix(nxt)] != d - 1:
                return False
            stack.append(nxt)
    return True


def greedy_path(q: np.ndarray, grid: Grid, frm: Cell, max_steps: int | None = None) -> tuple[list[Cell], list[int], str]:
    """Follow the greedy policy (ties to the first action in order) from ``frm``.

    Returns ``(cells, actions, outcome)`` where outcome is ``"goal"``, ``"loop"`` (a cell repeats: the
    policy would never arrive) or ``"limit"``.
    """
    limit = max_steps if max_steps is not None else grid.n_cells
    cells, actions, seen = [frm], [], {frm}
    cell = frm
    while cell != grid.goal:
        if len(actions) >= limit:
            return cells, actions, "limit"
        a = int(np.argmax(q[grid.index(cell)]))
        cell = grid.step(cell, a)
        actions.append(a)
        cells.append(cell)
        if cell in seen:
            return cells, actions, "loop"
        seen.add(cell)
    return cells, actions, "goal"


def convergence(optimal_after_episode: list[bool]) -> tuple[int | None, int | None]:
    """From the greedy-optimality check after each finished episode (episode 1 first), return
    ``(first_optimal_episode, converged_at_episode)``.

    ``converged_at_episode`` is the episode from which the greedy policy has been optimal after every
    episode since, through the latest one (None if it is not optimal now). It is the paper's measure:
    "it took 39 episodes to find the optimal course of actions" reads the steps-per-episode figure for
    the point after which the UAV keeps to the 8-step path. ``first_optimal_episode`` is the first
    episode after which the check passed at all, which with Q₀ = 0 often happens early and briefly.
    """
    first = next((i + 1 for i, ok in enumerate(optimal_after_episode) if ok), None)
    if not optimal_after_episode or not optimal_after_episode[-1]:
        return first, None
    i = len(optimal_after_episode)
    while i > 0 and optimal_after_episode[i - 1]:
        i -= 1
    return first, i + 1
