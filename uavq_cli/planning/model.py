"""The learned model of the room and the planners on it: :class:`Model`, :class:`Planner` (which mode runs after
each flown step), Dyna-Q, prioritized sweeping and value iteration (the package docstring says what each does)."""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from ..grid import N_ACTIONS
from .rmax import rmax_plan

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

    def copy(self) -> "Model":
        """An independent copy (no rmax cache: a planner that runs on it builds its own)."""
        m = Model.__new__(Model)
        m.n_cells, m.n_actions = self.n_cells, self.n_actions
        m.nxt, m.rew, m.term, m.order = self.nxt.copy(), self.rew.copy(), self.term.copy(), self.order.copy()
        m.untried, m.pairs, m.first_moves = list(self.untried), list(self.pairs), list(self.first_moves)
        m.preds = {c: list(ps) for c, ps in self.preds.items()}
        m.rmax, m._arrays = None, None
        return m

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
