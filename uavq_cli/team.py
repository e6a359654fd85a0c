"""A team of vehicles in one room (docs/teams.md): where each starts, the cells each holds, and the rule that
keeps them apart. Pure functions of the room and the vehicles' cells: the training loop (one round of moves,
:func:`uavq_cli.training.train`), the journal's replay and the tests all ask here.

Distances between cells are Chebyshev (the most any coordinate differs): with a separation of K cells, two
vehicles never hold cells closer than K that way, so K = 1 means never the same cell and K = 2 leaves a free
cell between them in every direction, diagonals included.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache
from typing import Iterable, Optional, Sequence

from .grid import Cell, Grid, format_cell


# A team's rule (``team.rule``, docs/teams.md): (a refused vehicle waits for a cell its holder is leaving this
# round, the pairs flown this round count as tried for the vehicles deciding after) -- see plan_round
TEAM_RULES = {"naive": (False, False), "wait": (True, False), "claims": (True, True)}
DEFAULT_TEAM_RULE = "wait"  # a new team's (a team from before the rules has none in config.json: naive)


def vehicle_starts(config) -> list[Cell]:
    """Every vehicle's start cell, vehicle 1's (``grid.start``) first."""
    return [tuple(config.grid.start)] + [tuple(c) for c in config.team.starts]


def cell_distance(a: Cell, b: Cell) -> int:
    """The Chebyshev distance between two cells, in cells."""
    return max(abs(x - y) for x, y in zip(a, b))


def too_close(cell: Cell, others: Iterable[Cell], separation: int) -> bool:
    """Whether ``cell`` is nearer than ``separation`` to any of ``others`` (cells other vehicles hold)."""
    if separation == 1:
        return cell in others
    return any(cell_distance(cell, c) < separation for c in others)


def check_starts(grid: Grid, starts: Sequence[Cell], separation: int) -> None:
    """ValueError naming the first start cell that is not a free cell, is the goal, or is nearer than
    ``separation`` to an earlier vehicle's."""
    for i, c in enumerate(starts, 1):
        if len(c) != grid.dims or not grid.contains(c):
            raise ValueError(f"vehicle {i}'s start {','.join(map(str, c))} is not a cell of the room")
        if not grid.is_free(c):
            raise ValueError(f"vehicle {i}'s start {format_cell(c)} is on an obstacle")
        if c == grid.goal:
            raise ValueError(f"vehicle {i}'s start {format_cell(c)} is the goal")
        for j, d in enumerate(starts[:i - 1], 1):
            if cell_distance(c, d) < separation:
                what = "the same cell as" if c == d else f"nearer than {separation} cells to"
                raise ValueError(f"vehicle {i}'s start {format_cell(c)} is {what} vehicle {j}'s {format_cell(d)} "
                                 f"(--separation {separation})")


def spread_starts(grid: Grid, first: Cell, n: int, separation: int) -> list[Cell]:
    """``n`` start cells spread over the room: ``first`` (vehicle 1's), then each next vehicle's the free
    cell (not the goal) farthest, in the least of its distances, from those chosen, ties to the lowest cell
    in (x, y[, z]) order. ValueError if the room has no room for ``n`` vehicles that far apart."""
    starts = [tuple(first)]
    cells = [c for c in grid.free_cells() if c != grid.goal]
    while len(starts) < n:
        best, best_d = None, -1
        for c in cells:
            d = min(cell_distance(c, s) for s in starts)
            if d > best_d:
                best, best_d = c, d
        if best is None or best_d < separation:
            raise ValueError(f"the room has no free cells for {n} vehicles {separation} cells apart "
                             f"(--vehicles, --separation)")
        starts.append(best)
    return starts


def room_moves(grid: Grid) -> dict[Cell, tuple[tuple[int, Cell], ...]]:
    """A free cell's moves that leave it, ``(action, cell it leads to)`` in action order: ``grid.step``'s,
    each cell's worked out once per room, when first asked (a team asks every round, the flight back's
    search above all; a large room's cells that no search reaches are never worked out)."""
    return _room_moves(grid)


class _Moves(dict):
    def __init__(self, grid: Grid):
        super().__init__()
        self.grid = grid

    def __missing__(self, c: Cell) -> tuple[tuple[int, Cell], ...]:
        step = self.grid.step
        out = self[c] = tuple((a, n) for a in range(self.grid.n_actions) if (n := step(c, a)) != c)
        return out


@lru_cache(maxsize=8)
def _room_moves(grid: Grid) -> _Moves:
    return _Moves(grid)


def refused_cells(others: Sequence[Cell], separation: int, own: Cell):
    """The cells a vehicle holding ``own`` may not fly into, as a container (``cell in refused``): those nearer
    than ``separation`` to any of ``others`` (the cells the other vehicles hold or reserved), as
    :func:`too_close` says, and never its own cell (a move into a wall stays there). A set, listed once, where
    the cells near the others are few; else the rule itself, asked cell by cell."""
    if separation == 1:
        out = set(others)
    elif (2 * separation - 1) ** len(own) * len(others) > _MAX_LISTED:
        return _TooClose(others, separation, own)
    else:
        offsets = [()]
        for _ in own:
            offsets = [o + (d,) for o in offsets for d in range(1 - separation, separation)]
        out = {tuple(x + d for x, d in zip(c, o)) for c in others for o in offsets}
    out.discard(own)
    return out


_MAX_LISTED = 4096


class _TooClose:
    def __init__(self, others: Sequence[Cell], separation: int, own: Cell):
        self.others, self.separation, self.own = list(others), separation, own

    def __contains__(self, c: Cell) -> bool:
        return c != self.own and too_close(c, self.others, self.separation)


def step_toward(grid: Grid, frm: Cell, to: Cell, refused) -> Optional[int]:
    """The action of a vehicle's next move back to its start: the first move of a shortest path from ``frm``
    to ``to`` through free cells not in ``refused`` (around the vehicles in the way), the lowest action on
    ties; with no such path, the first move of a shortest path through the room whose first cell is not
    refused (the vehicles further on will have moved); None when that is refused too (it waits).
    (Descending the room's distances alone, ignoring the vehicles further on, livelocks: a vehicle back at the
    goal waits on learners that keep its only way out.)"""
    moves = room_moves(grid)
    a = _first_move(moves, frm, to, refused)
    if a is None:
        a = _first_move(moves, frm, to, ())
        if a is not None and grid.step(frm, a) in refused:
            return None
    return a


def _first_move(moves, frm: Cell, to: Cell, refused) -> Optional[int]:
    """Breadth-first from ``frm``: the first action of the first path found to ``to`` (cells queued in action
    order, so the lowest first action of the shortest paths), None without one."""
    if frm == to:
        return None
    first = {frm: -1}
    queue = deque([frm])
    while queue:
        c = queue.popleft()
        fc = first[c]
        for a, nxt in moves[c]:
            if nxt in first or nxt in refused:
                continue
            f = a if fc < 0 else fc
            first[nxt] = f
            if nxt == to:
                return f
            queue.append(nxt)
    return None


def vacated_next_round(target: Cell, held: Sequence[Sequence[Cell]], moving: Sequence[bool], v: int,
                       separation: int) -> bool:
    """Whether ``target``, refused to vehicle ``v``, is refused only by cells their vehicles are leaving this
    round: each a vehicle's own cell (``held[w][0]``, not a target it reserved) that has decided to move
    (``moving[w]``). Next round it is free of them, so waiting for it beats yielding away and coming back
    (two vehicles that each want the other's cell otherwise swap yields forever)."""
    found = False
    for w, cells in enumerate(held):
        if w == v:
            continue
        for i, c in enumerate(cells):
            if cell_distance(target, c) < separation:
                if i != 0 or not moving[w]:
                    return False
                found = True
    return found
