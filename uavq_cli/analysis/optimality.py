"""The room as flat arrays for :mod:`.reproduce`'s lockstep, and the greedy-optimality check over many
Q-tables at once.

Cells are flattened in C order over the Q-table's cell axes (:func:`_flat`): ``c = (x - 1) * height + (y -
1)``, with levels ``c = ((x - 1) * height + (y - 1)) * levels + (z - 1)``. :func:`_tables` gives the
room's moves, BFS distances and predecessors in that order; :func:`_greedy_optimal` is
:func:`uavq_cli.qlearning.greedy_is_optimal` for a stack of tables (n, C, A), as array operations, with a
bitwise variant for rooms of at most 64 cells. Same flags as the one-table check, table for table.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..grid import Grid


def _max_actions(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=-1)`` over a last axis of actions (4, or 6 in a room with levels) as elementwise maxima
    of pairs, ``max(max(a0, a1), max(a2, a3))`` then ``max(·, max(a4, a5))``: numpy's reduction over a
    short axis is several times slower."""
    m = np.maximum(a[..., 0], a[..., 1])
    for i in range(2, a.shape[-1], 2):
        m = np.maximum(m, np.maximum(a[..., i], a[..., i + 1]))
    return m


def _flat(grid: Grid, cell) -> int:
    """The flattened index of ``cell`` (C order over the Q-table's cell axes)."""
    if grid.dims == 3:
        return ((cell[0] - 1) * grid.height + (cell[1] - 1)) * grid.levels + (cell[2] - 1)
    return (cell[0] - 1) * grid.height + (cell[1] - 1)


def _tables(grid: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flattened transition table ``nxt`` (C, A), BFS distance ``dist`` (C,) and per-action predecessor
    ``src`` (A, C): the free cell that moves *into* c by action a, or C where none does. A is the room's
    actions: 4, or 6 in a room with levels (:meth:`uavq_cli.grid.Grid.step` over its move vectors)."""
    c_count, n_act = grid.n_cells, grid.n_actions
    nxt = np.empty((c_count, n_act), dtype=np.int64)
    src = np.full((n_act, c_count), c_count, dtype=np.int64)
    cells = itertools.product(*(range(1, n + 1) for n in grid.shape))  # C order: the c-th cell flattens to c
    for c, cell in enumerate(cells):
        free = grid.is_free(cell)
        for a in range(n_act):
            n = _flat(grid, grid.step(cell, a))
            nxt[c, a] = n
            if n != c and free:
                src[a, n] = c
    dist = grid.distances_to_goal().reshape(-1)
    return nxt, dist, src


def _greedy_optimal(q: np.ndarray, start: int, d0: int, nxt: np.ndarray, dist: np.ndarray,
                    src: np.ndarray) -> np.ndarray:
    """Vectorised :func:`uavq_cli.qlearning.greedy_is_optimal` for Q-tables ``q`` (n, C, 4) → (n,) bool.

    From the start, follow every tied best action level by level. In an optimal policy each level is one
    step nearer the goal, so after ``d0`` levels only the goal remains; any reached cell with a tied best
    action that does not decrease the BFS distance fails the check."""
    n, c_count, n_act = q.shape
    if c_count <= 64:
        ok = _greedy_optimal_bits(q, start, d0, nxt, dist)
        if ok is not None:
            return ok
    m = _max_actions(q)                                           # (n, C)
    best = [q[..., a] == m for a in range(n_act)]                 # per action (n, C): a is a tied best
    decreases = dist[nxt] == (dist[:, None] - 1)                  # (C, 4)
    bad = np.zeros((n, c_count), dtype=bool)                      # some tied best action fails to decrease
    for a in range(n_act):
        bad |= best[a] & ~decreases[:, a]
    has_src = src < c_count                                       # (4, C)
    src_idx = np.where(has_src, src, 0)
    frontier = np.zeros((n, c_count), dtype=bool)
    frontier[:, start] = True
    ok = np.ones(n, dtype=bool)
    live = np.arange(n)  # the tables still optimal so far: only they are followed further
    for level in range(d0):
        failed = (frontier & bad).any(axis=1)
        if failed.any():  # a failed table stays failed: drop its rows (most tables fail early in training)
            ok[live[failed]] = False
            keep = ~failed
            live, frontier, bad = live[keep], frontier[keep], bad[keep]
            best = [b[keep] for b in best]
            if not len(live):
                break
        if level == d0 - 1:
            break  # the last level's successors are the goal's: nothing left to check
        nxt_frontier = np.zeros_like(frontier)
        for a in range(n_act):
            # the cells entered by action a: its predecessor was on the frontier with a among its best
            nxt_frontier |= (frontier & best[a])[:, src_idx[a]] & has_src[a]
        frontier = nxt_frontier
    return ok


def _pack64(b: np.ndarray) -> np.ndarray:
    """Boolean rows (n, C ≤ 64) → one uint64 per row, bit c set where ``b[:, c]``."""
    n = b.shape[0]
    p = np.packbits(b, axis=1, bitorder="little")
    if p.shape[1] < 8:
        p = np.concatenate([p, np.zeros((n, 8 - p.shape[1]), dtype=np.uint8)], axis=1)
    return p.view("<u8")[:, 0]


def _greedy_optimal_bits(q: np.ndarray, start: int, d0: int, nxt: np.ndarray, dist: np.ndarray):
    """:func:`_greedy_optimal` for rooms of at most 64 cells, each table's cell sets held as the bits of one
    uint64 (the paper's 5x5, and 4x4x3 or 8x6 at 48 cells): the same flags, a few times faster. Only moves
    that decrease the distance carry the frontier on (a tied best action that does not makes the cell bad,
    and the table fails on reaching it), and such a move is a real move, so for each action it is one
    shift of the flattened index. None if some action's moves are not (then the general check runs)."""
    n, c_count, n_act = q.shape
    m = _max_actions(q)                                           # (n, C)
    decreases = dist[nxt] == (dist[:, None] - 1)                  # (C, A)
    cells = np.arange(c_count)
    bad = np.zeros((n, c_count), dtype=bool)
    moves = []
    for a in range(n_act):
        tied = q[..., a] == m
        bad |= tied & ~decreases[:, a]
        shift = nxt[decreases[:, a], a] - cells[decreases[:, a]]
        if len(shift):
            if (shift != shift[0]).any():
                return None
            moves.append((_pack64(tied & decreases[:, a]), int(shift[0])))
    bad_bits = _pack64(bad)
    frontier = np.full(n, np.uint64(1) << np.uint64(start), dtype=np.uint64)
    ok = np.ones(n, dtype=bool)
    for level in range(d0):
        ok &= (frontier & bad_bits) == 0
        if level == d0 - 1:
            break  # the last level's successors are the goal's: nothing left to check
        reached = np.zeros(n, dtype=np.uint64)
        for best_bits, shift in moves:
            f = frontier & best_bits
            reached |= (f << np.uint64(shift)) if shift > 0 else (f >> np.uint64(-shift))
        frontier = reached
    return ok
