"""R-max on the learned model (:func:`rmax_plan`): untried pairs valued as if they reached the goal, tried ones
exactly by route length, kept incrementally, and the order among a cell's untried moves."""

from __future__ import annotations

import heapq
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .model import Model, Planner


# -- R-max: explore the untried pairs first ---------------------------------------------------------------

# Lengths are counted in half moves: a tried move is 2, and an untried pair is valued as if it reached the
# goal in 1.5 moves (3). So a route through an untried pair that could be shorter than a known path (in whole
# moves, d + 1 < L) is worth more than the known path, one of equal length (d + 1 = L) is worth less: the
# greedy policy tries exactly the pairs the proof needs tried, and a known path never ties with a guess.
UNTRIED_HALF_MOVES = 3
MOVE_HALF_MOVES = 2
_INF = 1 << 62


@lru_cache(maxsize=8)
def rmax_values(goal_reward: float, step_reward: float, gamma: float, n: int) -> tuple[float, ...]:
    """``V[h]``, the value of a route of ``h`` half moves to the goal, for ``h < n``: V[2] = the goal reward
    (a known move to the goal), V[3] halfway between V[2] and V[4], V[h] = step + γ·V[h − 2]: what value
    iteration on the model converges to, computed once so that equal lengths are equal floats (exact ties).
    Strictly decreasing when γ > 0 and step < (1 − γ)·goal (the config checks this), until the values of
    routes hundreds of moves long coincide in floating point."""
    v = [0.0] * max(n, 5)
    v[2] = float(goal_reward)
    v[4] = step_reward + gamma * v[2]
    v[3] = (v[2] + v[4]) / 2.0
    for h in range(5, len(v)):
        v[h] = step_reward + gamma * v[h - 2]
    return tuple(v)


@lru_cache(maxsize=8)
def exploration_order(shape: tuple[int, ...], start: int, n_actions: int) -> np.ndarray:
    """rmax's order among a cell's untried moves, as ``(C, A)`` fractions in [0, 1), lower first: by how far
    (in moves, Manhattan) the move's nominal target lies from the start, then by action. The nominal target
    is the neighbouring cell, or the cell itself at the room's edge (obstacles are not consulted: which
    moves they block is for the flights to find out). Trying the moves back towards the start first
    explores the room outwards in the order the proof needs it (every untried pair within L − 2 moves of the
    start tried), and the trail winds back and forth instead of leaving pockets it must later fly back to;
    with random ties the median flown moves to proof were 476 on 10x10 and 120 on 5x5, with this order
    413-421 and 101-104 (issue 20's prototype, 15-40 seeds; docs/planning.md has the 300-seed table)."""
    from ..grid import MOVE_VECTORS

    n_cells = int(np.prod(shape))
    coords = np.stack(np.unravel_index(np.arange(n_cells), shape), axis=1)  # (C, dims), 0-based
    origin = coords[start]
    rank = np.zeros((n_cells, n_actions))
    for a, move in enumerate(MOVE_VECTORS[len(shape)][:n_actions]):
        target = coords + np.asarray(move)
        inside = ((target >= 0) & (target < np.asarray(shape))).all(axis=1)
        target = np.where(inside[:, None], target, coords)
        rank[:, a] = np.abs(target - origin).sum(axis=1) * n_actions + a
    out = rank / (rank.max() + 1.0)
    out.setflags(write=False)
    return out


class RmaxValues:
    """R-max's optimistic distances on a model: ``dist[c]``, in half moves, of the shortest route from cell
    ``c`` to the goal that uses tried moves (2 each) and ends in a known move to the goal (2) or in an untried
    pair (3). ``n_pairs``: the model's pairs it reflects."""

    def __init__(self, model: Model, goal: int):
        self.goal = goal
        self.n_pairs = len(model.pairs)
        self.dist = full_rmax_dist(model, goal)


def _option(model: Model, dist: list, c: int, a: int, c2: int) -> int:
    """The half moves to the goal through the pair ``(c, a)`` (``c2`` its ``nxt``)."""
    if c2 < 0:
        return UNTRIED_HALF_MOVES
    if model.term[c, a]:
        return MOVE_HALF_MOVES
    return MOVE_HALF_MOVES + dist[c2]


def _best_option(model: Model, dist: list, c: int, skip=None) -> int:
    """The cell's distance from its own pairs (``skip``: cells whose distances are not to be trusted)."""
    best = _INF
    for a, c2 in enumerate(model.nxt[c].tolist()):
        if skip is not None and c2 >= 0 and c2 in skip and not model.term[c, a]:
            continue
        o = _option(model, dist, c, a, c2)
        if o < best:
            best = o
    return best


def full_rmax_dist(model: Model, goal: int) -> list:
    """:class:`RmaxValues`' distances from scratch: Dijkstra from every cell's own best exit (2 or 3)
    backwards along the tried moves."""
    n = model.n_cells
    dist = [_INF] * n
    heap = []
    for c in range(n):
        if c == goal:
            continue
        d = _INF
        if model.untried[c]:
            d = UNTRIED_HALF_MOVES
        if model.untried[c] < model.n_actions and model.term[c].any():
            d = MOVE_HALF_MOVES
        if d < _INF:
            dist[c] = d
            heap.append((d, c))
    heapq.heapify(heap)
    _relax(model, dist, heap, goal)
    return dist


def _relax(model: Model, dist: list, heap: list, goal: int, within=None, changed=None) -> None:
    """Dijkstra along the tried moves backwards from the cells in ``heap`` (``(dist, cell)``), lowering
    predecessors' distances (only those in ``within`` if given); lowered cells are added to ``changed``."""
    preds, term = model.preds, model.term
    while heap:
        d, x = heapq.heappop(heap)
        if d != dist[x]:
            continue
        cand = d + MOVE_HALF_MOVES
        for p, pa in preds.get(x, ()):
            if p == x or p == goal or term[p, pa] or (within is not None and p not in within):
                continue
            if cand < dist[p]:
                dist[p] = cand
                heapq.heappush(heap, (cand, p))
                if changed is not None:
                    changed.add(p)


def _update_rmax_dist(model: Model, dist: list, c: int, goal: int) -> set:
    """Bring ``dist`` up to date after the last pair added to the model, at cell ``c`` (it was untried, 3,
    and is now a known move): the cells whose distance changed. A lower distance spreads backwards as in
    Dijkstra; a higher one is repaired by finding every cell whose shortest routes all ran through ``c``,
    in order of distance, and recomputing those from the cells around them."""
    old = dist[c]
    new = _best_option(model, dist, c)
    changed: set = set()
    if new == old:
        return changed
    if new < old:  # the goal was found from c: shorter routes for everything leading to it
        dist[c] = new
        changed.add(c)
        _relax(model, dist, [(new, c)], goal, changed=changed)
        return changed
    preds, term, nxt = model.preds, model.term, model.nxt
    affected = {c}
    heap = []

    def candidates(x: int) -> None:
        for p, pa in preds.get(x, ()):
            if p != x and p != goal and not term[p, pa] and p not in affected and dist[p] == dist[x] + MOVE_HALF_MOVES:
                heapq.heappush(heap, (dist[p], p))

    candidates(c)
    while heap:  # cells in order of (old) distance: a cell's possible supports are all decided before it
        d, p = heapq.heappop(heap)
        if p in affected:
            continue
        supported = False
        for a, c2 in enumerate(nxt[p].tolist()):
            if c2 >= 0 and not term[p, a] and c2 in affected:
                continue
            if _option(model, dist, p, a, c2) == d:
                supported = True
                break
        if not supported:
            affected.add(p)
            candidates(p)
    heap = []
    for x in affected:
        dist[x] = _best_option(model, dist, x, skip=affected)
        if dist[x] < _INF:
            heap.append((dist[x], x))
    heapq.heapify(heap)
    _relax(model, dist, heap, goal, within=affected)
    return affected


def untried_hair(values: tuple) -> float:
    """How far below ``V[3]`` the last of a cell's untried moves in :func:`exploration_order` is valued: half
    the way to ``V[4]``, so an untried move still beats every longer known route and every untried move
    still loses to a known move to the goal."""
    return (values[3] - values[4]) / 2.0


def rmax_table(q: np.ndarray, model: Model, dist: list, values: tuple, goal: int, order=None) -> None:
    """Write R-max's whole table: every row but the goal's, from the model and the distances; ``order``
    (:func:`exploration_order`) lowers untried moves by a hair each."""
    d = np.asarray(dist, dtype=np.int64)
    v = np.asarray(values)
    nxt = model.nxt
    safe = np.where(nxt >= 0, nxt, 0)
    h = np.where(nxt < 0, UNTRIED_HALF_MOVES, np.where(model.term, MOVE_HALF_MOVES, MOVE_HALF_MOVES + d[safe]))
    rows = np.ones(model.n_cells, dtype=bool)
    if 0 <= goal < model.n_cells:
        rows[goal] = False
    table = v[np.minimum(h, len(v) - 1)]
    if order is not None:
        table = np.where(nxt < 0, table - untried_hair(values) * order, table)
    q[rows] = table[rows]


def _pair_value(model: Model, dist: list, values: tuple, c: int, a: int, order=None) -> float:
    c2 = int(model.nxt[c, a])
    h = _option(model, dist, c, a, c2)
    value = values[min(h, len(values) - 1)]
    if c2 < 0 and order is not None:
        value = value - untried_hair(values) * order[c, a]
    return value


def rmax_plan(q: np.ndarray, model: Model, c: int, a: int, planner: Planner) -> int:
    """R-max's planning after the flown step ``(c, a)``: the table becomes the function of the model
    described in :class:`RmaxValues` (the flown update of ``q[c, a]`` overwritten), written whole when the
    cache is missing (a load, a replay, an undone step) and otherwise only where a distance changed.
    Returns the number of table entries written."""
    goal = planner.goal
    values = rmax_values(planner.goal_reward, planner.step_reward, planner.gamma, 2 * model.n_cells + 8)
    order = planner_order(planner, model)
    cache = model.rmax
    n = len(model.pairs)
    if cache is None or cache.goal != goal or not (n - 1 <= cache.n_pairs <= n):
        model.rmax = cache = RmaxValues(model, goal)
        rmax_table(q, model, cache.dist, values, goal, order)
        return q.size
    written = 1
    if cache.n_pairs == n - 1:  # the flown pair is new to the model
        changed = _update_rmax_dist(model, cache.dist, model.pairs[-1][0], goal)
        cache.n_pairs = n
        for x in changed:
            for p, pa in model.preds.get(x, ()):
                if p != goal:
                    q[p, pa] = _pair_value(model, cache.dist, values, p, pa, order)
                    written += 1
    if c != goal:
        q[c, a] = _pair_value(model, cache.dist, values, c, a, order)
    return written


def rmax_table_as_if_tried(q: np.ndarray, model: Model, pairs, planner: Planner) -> np.ndarray:
    """R-max's table, as a copy of ``q`` (the session's shape), as if each untried ``(c, a)`` of ``pairs`` had
    been flown and found a wall: what a team's vehicle decides on when other vehicles are flying to try those
    pairs this round (docs/teams.md, ``team.rule claims``), so it goes for another untried pair. The model and
    ``q`` are not touched."""
    m = model.copy()
    for c, a in pairs:
        m.add(c, a, c, planner.step_reward, False)
    out = q.copy()
    values = rmax_values(planner.goal_reward, planner.step_reward, planner.gamma, 2 * m.n_cells + 8)
    rmax_table(out.reshape(-1, m.n_actions), m, full_rmax_dist(m, planner.goal), values, planner.goal,
               planner_order(planner, m))
    return out


def planner_order(planner: Planner, model: Model):
    """The planner's :func:`exploration_order`, None when it was not given the room."""
    if not planner.shape or planner.start < 0:
        return None
    return exploration_order(tuple(planner.shape), planner.start, model.n_actions)
