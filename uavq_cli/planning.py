"""Planning on the room's model learned from the flown moves (beyond the paper): Dyna-Q, prioritized sweeping
and R-max exploration, and the proof that the flown moves have found the shortest path.

Moves in the room are deterministic, so every flown ``(s, a, r, s′)`` is the room's answer to that move for
good: :class:`Model` holds one entry per tried ``(cell, action)``. A blocked move (a wall, an obstacle) is
an entry like any other, with ``s′ = s``. Untried moves stay out of the model and keep their Q₀ = 0, which
with negative step rewards is the optimistic value that makes the greedy policy try them.

After each flown step's own Q-learning update (the paper's, journalled as ``q``), one of

- ``dyna`` (Sutton's Dyna-Q): ``N`` Q-learning updates (the session's α) of tried pairs drawn uniformly from
  the model, the draws from a generator seeded by ``(seed, step index)`` (:func:`planning_rng`), so the
  session's own generator keeps its two-doubles-per-step contract and a replay redraws the same pairs;
- ``sweep`` with ``N > 0`` (Moore and Atkeson's prioritized sweeping): up to ``N`` full backups
  ``Q(s, a) ← r + γ·maxₐ′ Q(s′, a′)`` taken from a queue ordered by the size of the change, starting from
  the flown pair and the pairs leading into its cell and spreading to the predecessors of every changed
  cell; the queue starts afresh at every flown step (so it needs no state of its own on disk);
- ``sweep`` with ``N = 0``: value iteration on the whole model, full backups of every tried pair until no
  value changes by more than :data:`THETA` (at most :data:`MAX_SWEEPS` sweeps);
- ``rmax`` (Brafman and Tennenholtz's R-max on the deterministic model, :class:`RmaxValues`): every untried
  pair is valued as if it reached the goal in one move (a hair below a known move to the goal, so a known
  path never waits on an equal-length guess), and every tried pair gets the exact value of the shortest
  optimistic route from where it leads. The greedy policy then flies to the nearest untried pair that could
  still shorten the way to the goal, and to the goal once none can: R-max's "explore the untried pairs
  first". Among a cell's untried moves, the one whose neighbour lies nearest the start is tried first
  (:func:`exploration_order`, a hair in the values): the room is explored outwards, as the proof needs it.
  The table is a function of the model alone, kept up to date incrementally.

:func:`proof` says when the flown moves prove the greedy path optimal: under the paper's assumption (the
learner knows the cells and actions and nothing else of the room) an untried move might lead anywhere, the
goal included, so the shortest known path from the start, of L moves, is certainly optimal once no untried
pair lies within L − 2 known moves of the start (one that did could reach the goal in fewer than L).

Every function here is deterministic given its inputs: replaying the journal re-runs the same planning
and reproduces the Q-table bit for bit. Cells are flattened ``c = (x − 1)·height + (y − 1)``, so the
session's ``(W, H, 4)`` table viewed as ``q.reshape(-1, 4)`` is the ``(C, 4)`` table used here.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import numpy as np

from .grid import N_ACTIONS

PLANNING_MODES = ("none", "dyna", "sweep", "rmax")
THETA = 1e-6        # a value change smaller than this is not propagated further
MAX_SWEEPS = 1000   # value iteration stops after this many sweeps (γ = 1 with a cycle never settles)


class Model:
    """The learned deterministic model over flattened cells: for every tried ``(c, a)`` the cell it led to
    (``nxt``, −1 while untried), its reward (``rew``) and whether it ended the episode (``term``).

    ``pairs`` lists the tried pairs in the order they were first flown, ``order[c, a]`` each pair's index in
    it (−1 while untried) and ``first_moves`` the flown moves the session had made when each was added (0
    for a warm start's); ``preds[c]`` the tried pairs that lead into ``c`` (blocked moves, which lead back
    into their own cell, included), in the same order; ``untried[c]`` how many of ``c``'s actions are
    untried. ``rmax`` is :class:`RmaxValues`' cache (None until that planner runs; dropped by
    :meth:`forget_last`)."""

    def __init__(self, n_cells: int, n_actions: int = N_ACTIONS):
        """``n_actions``: 4, or 6 in a room with levels."""
        self.n_cells = n_cells
        self.n_actions = n_actions
        self.nxt = np.full((n_cells, n_actions), -1, dtype=np.int64)
        self.rew = np.zeros((n_cells, n_actions), dtype=np.float64)
        self.term = np.zeros((n_cells, n_actions), dtype=bool)
        self.order = np.full((n_cells, n_actions), -1, dtype=np.int64)
        self.untried = [n_actions] * n_cells
        self.pairs: list[tuple[int, int]] = []
        self.first_moves: list[int] = []
        self.preds: dict[int, list[tuple[int, int]]] = {}
        self.rmax = None
        self._arrays = None

    def __len__(self) -> int:
        return len(self.pairs)

    def add(self, c: int, a: int, c2: int, r: float, done: bool, moves: int = 0) -> bool:
        """Record a flown transition, the session's ``moves``-th flown move (0: copied by a warm start);
        True if the pair was new (see :meth:`forget_last`)."""
        if self.nxt[c, a] >= 0:
            return False
        self.nxt[c, a], self.rew[c, a], self.term[c, a] = c2, r, done
        self.order[c, a] = len(self.pairs)
        self.untried[c] -= 1
        self.pairs.append((c, a))
        self.first_moves.append(moves)
        # a blocked move (c2 == c) is its own cell's predecessor: its value changes with the cell's (issue 20)
        self.preds.setdefault(c2, []).append((c, a))
        self._arrays = None
        return True

    def forget_last(self) -> None:
        """Undo the last :meth:`add` that returned True (a step that was planned but never committed)."""
        c, a = self.pairs.pop()
        self.first_moves.pop()
        c2 = int(self.nxt[c, a])
        self.preds[c2].pop()
        if not self.preds[c2]:
            del self.preds[c2]
        self.nxt[c, a], self.rew[c, a], self.term[c, a], self.order[c, a] = -1, 0.0, False, -1
        self.untried[c] += 1
        self._arrays = None
        self.rmax = None  # rebuilt from the model at the next plan

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The tried pairs as arrays ``(c, a, c2, r, continues)``, ``continues`` 0.0 for terminal moves."""
        if self._arrays is None:
            pa = np.array(self.pairs, dtype=np.int64).reshape(-1, 2)
            c, a = pa[:, 0], pa[:, 1]
            self._arrays = (c, a, self.nxt[c, a], self.rew[c, a], np.where(self.term[c, a], 0.0, 1.0))
        return self._arrays

    def transitions(self) -> list[tuple[int, int, int, float, bool]]:
        """Every tried pair as ``(c, a, c2, r, done)``, in the order first flown."""
        return [(c, a, int(self.nxt[c, a]), float(self.rew[c, a]), bool(self.term[c, a])) for c, a in self.pairs]

@dataclass(frozen=True)
class Planner:
    """A planning mode and its parameters: ``mode`` one of :data:`PLANNING_MODES`, ``steps`` the N of the
    module docstring, ``alpha``/``gamma`` the session's, ``seed`` the session's (dyna's draws);
    ``goal_reward``/``step_reward`` the room's and ``goal`` its goal's flattened cell (rmax's values; the
    goal's row of the table is never written); ``start``, the start's flattened cell, and ``shape``, the
    room's cell axes (rmax's order among a cell's untried moves, :func:`exploration_order`; without them
    those moves tie)."""

    mode: str
    steps: int
    alpha: float
    gamma: float
    seed: int = 0
    goal_reward: float = 100.0
    step_reward: float = -1.0
    goal: int = -1
    start: int = -1
    shape: tuple[int, ...] = ()

    def plan(self, q: np.ndarray, model: Model, c: int, a: int, step_index: int) -> int:
        """Plan in place on the flat table ``q`` (C, 4) after the flown update of ``(c, a)``, the
        ``step_index``-th (0-based) step of the session. Returns the number of backups done."""
        if self.mode == "dyna":
            return dyna(q, model, self.steps, self.alpha, self.gamma, planning_rng(self.seed, step_index))
        if self.mode == "sweep":
            if self.steps == 0:
                return value_iteration(q, model, self.gamma)
            return prioritized_sweep(q, model, c, a, self.steps, self.gamma)
        if self.mode == "rmax":
            return rmax_plan(q, model, c, a, self)
        return 0


def planning_rng(seed: int, step_index: int) -> np.random.Generator:
    """Dyna's generator for one step: a function of the session's seed and the step's index alone, so
    it needs no state of its own on disk and a replay draws the same pairs."""
    return np.random.default_rng([seed, step_index, 0x9E3779B9])


def _best(row) -> float:
    if len(row) == 6:  # a room with levels
        return max(row)
    return max(row[0], row[1], row[2], row[3])


def dyna(q: np.ndarray, model: Model, n: int, alpha: float, gamma: float, rng: np.random.Generator) -> int:
    """``n`` Q-learning updates of tried pairs drawn uniformly (with replacement) from the model."""
    if n <= 0 or not model.pairs:
        return 0
    pairs, nxt, rew, term = model.pairs, model.nxt, model.rew, model.term
    for i in rng.integers(0, len(pairs), size=n).tolist():
        c, a = pairs[i]
        c2 = int(nxt[c, a])
        future = 0.0 if term[c, a] else gamma * _best(q[c2].tolist())
        q[c, a] = (1.0 - alpha) * float(q[c, a]) + alpha * (float(rew[c, a]) + future)
    return n


def _target(q: np.ndarray, model: Model, c: int, a: int, gamma: float) -> float:
    """The full backup of a tried pair on the deterministic model: r + γ·maxₐ′ Q(s′, a′)."""
    if model.term[c, a]:
        return float(model.rew[c, a])
    return float(model.rew[c, a]) + gamma * _best(q[int(model.nxt[c, a])].tolist())


def prioritized_sweep(q: np.ndarray, model: Model, c: int, a: int, n: int, gamma: float,
                      theta: float = THETA) -> int:
    """Up to ``n`` full backups in order of priority |target − Q|, from the pair ``(c, a)`` and the pairs
    leading into ``c``, through the predecessors of every cell whose value changed. Ties pop in the order
    they were queued."""
    heap: list[tuple[float, int, int, int]] = []
    queued: dict[tuple[int, int], float] = {}
    order = 0

    def push(pc: int, pa: int) -> None:
        nonlocal order
        p = abs(_target(q, model, pc, pa, gamma) - float(q[pc, pa]))
        if p > theta and p > queued.get((pc, pa), 0.0):
            queued[(pc, pa)] = p
            heapq.heappush(heap, (-p, order, pc, pa))
            order += 1

    preds = model.preds
    push(c, a)
    for qc, qa in preds.get(c, ()):  # the flown update itself may have changed the value of c
        push(qc, qa)
    done = 0
    while heap and done < n:
        negp, _, pc, pa = heapq.heappop(heap)
        if queued.get((pc, pa)) != -negp:
            continue  # superseded by a higher priority pushed later
        del queued[(pc, pa)]
        q[pc, pa] = _target(q, model, pc, pa, gamma)
        done += 1
        for qc, qa in preds.get(pc, ()):
            push(qc, qa)
    return done


def _max4(a: np.ndarray) -> np.ndarray:
    """maxₐ over the last axis: four actions as before (bit-identical), six in a room with levels."""
    m = np.maximum(np.maximum(a[..., 0], a[..., 1]), np.maximum(a[..., 2], a[..., 3]))
    if a.shape[-1] == 6:
        m = np.maximum(m, np.maximum(a[..., 4], a[..., 5]))
    return m


def value_iteration(q: np.ndarray, model: Model, gamma: float, theta: float = THETA,
                    max_sweeps: int = MAX_SWEEPS) -> int:
    """Synchronous full backups of every tried pair until no value moves by more than ``theta``.
    Returns the number of backups (sweeps × tried pairs)."""
    if not model.pairs:
        return 0
    c, a, c2, r, cont = model.arrays()
    g = gamma * cont
    sweeps = 0
    while sweeps < max_sweeps:
        new = r + g * _max4(q[c2])
        change = np.abs(new - q[c, a])
        q[c, a] = new
        sweeps += 1
        if not change.max() > theta:
            break
    return sweeps * len(c)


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
    from .grid import MOVES, MOVES_3D

    n_cells = int(np.prod(shape))
    coords = np.stack(np.unravel_index(np.arange(n_cells), shape), axis=1)  # (C, dims), 0-based
    origin = coords[start]
    moves = MOVES_3D if len(shape) == 3 else MOVES
    rank = np.zeros((n_cells, n_actions))
    for a in range(n_actions):
        target = coords + np.asarray(moves[a])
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


def planner_order(planner: Planner, model: Model):
    """The planner's :func:`exploration_order`, None when it was not given the room."""
    if not planner.shape or planner.start < 0:
        return None
    return exploration_order(tuple(planner.shape), planner.start, model.n_actions)


# -- the proof --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Proof:
    """Whether the flown moves prove the greedy path optimal (:func:`proof`): ``proved``; ``steps``, the
    length of the path they prove shortest (None if not proved); ``after_moves``, the flown moves after which
    the model first proved it (:func:`first_proof_moves`)."""

    proved: bool
    steps: Optional[int] = None
    after_moves: Optional[int] = None


def proved_length(model: Model, start: int, n_pairs: Optional[int] = None) -> Optional[int]:
    """L, the length of the shortest known path from ``start`` to the goal, if the model proves no path is
    shorter; else None. Only the first ``n_pairs`` pairs count as tried (all by default).

    The argument: on any path shorter than L, the first pair not tried lies at a cell ``s`` that tried moves
    reach from the start, in ``d(s)`` moves at least; that pair might lead to the goal, so the path has at least
    d(s) + 1 moves. No such path exists when no untried pair has d(s) + 1 < L. Breadth first from the start,
    level d at a time: a known move to the goal at level d gives L = d + 1 (proved, if no untried pair was met
    on an earlier level); an untried pair at level d before any known move to the goal is met is one that
    could be shorter."""
    limit = len(model.pairs) if n_pairs is None else n_pairs
    nxt, term, order = model.nxt, model.term, model.order
    frontier, seen = [start], {start}
    d = 0
    while frontier:
        found_goal = found_untried = False
        nxt_frontier = []
        for c in frontier:
            for a, (c2, o) in enumerate(zip(nxt[c].tolist(), order[c].tolist())):
                if c2 < 0 or o >= limit:
                    found_untried = True
                elif term[c, a]:
                    found_goal = True
                elif c2 not in seen:
                    seen.add(c2)
                    nxt_frontier.append(c2)
        if found_goal:
            return d + 1
        if found_untried:
            return None
        frontier = nxt_frontier
        d += 1
    return None


def greedy_follows(q: np.ndarray, model: Model, start: int, length: int) -> bool:
    """Whether every greedy path from ``start`` (every tied best action, as
    :func:`uavq_cli.qlearning.greedy_is_optimal` judges ties) is a known path to the goal of ``length``
    moves, the flat table ``q`` (C, A)."""
    frontier = {start}
    for i in range(length):
        reached = set()
        last = i == length - 1
        for c in frontier:
            row = q[c]
            for a in np.flatnonzero(row == row.max()).tolist():
                c2 = int(model.nxt[c, a])
                if c2 < 0:
                    return False
                if model.term[c, a]:
                    if not last:
                        return False
                elif last:
                    return False
                else:
                    reached.add(c2)
        frontier = reached
    return True


def first_proof_moves(model: Model, start: int) -> Optional[int]:
    """The flown moves after which the model first proved the shortest path (the proof, once it holds,
    holds for every larger model: a later shortcut would have had an untried pair the proof excluded);
    None if it does not now. Binary search over the model's prefixes."""
    if proved_length(model, start) is None:
        return None
    lo, hi = 1, len(model.pairs)  # the smallest prefix that proves it
    while lo < hi:
        mid = (lo + hi) // 2
        if proved_length(model, start, mid) is not None:
            hi = mid
        else:
            lo = mid + 1
    return model.first_moves[lo - 1]


def proof(q: np.ndarray, model: Model, start: int, with_moves: bool = True) -> Proof:
    """Whether the flown moves prove the greedy path from ``start`` optimal on the flat table ``q``: the
    model proves its shortest known path shortest (:func:`proved_length`) and the greedy policy follows only
    such paths (:func:`greedy_follows`). ``with_moves``: also find when the model first proved it."""
    length = proved_length(model, start)
    if length is None or not greedy_follows(q, model, start, length):
        return Proof(False)
    return Proof(True, length, first_proof_moves(model, start) if with_moves else None)
