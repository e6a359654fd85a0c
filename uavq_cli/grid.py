"""The grid room: cells, actions, moves, shortest paths.

Cells are 1-based ``(x, y)`` tuples like the paper's ``(1, 1)`` .. ``(5, 5)``. North is +y, East is +x.
Positions in the room's grid frame are metres: cell ``(1, 1)``'s centre is ``(0, 0)``, cell ``(x, y)``'s
centre is ``((x - 1) * cell_size_m, (y - 1) * cell_size_m)``.

A room with altitude levels (:class:`Grid` with ``levels``, ``uavq init --grid 5x5x3``) has cells ``(x, y, z)``, z the
level from 1 (the lowest), and two more actions, Up (4) and Down (5); the 2-D room keeps its four. Level
z's centre flies at ``lowest_m + (z - 1) * spacing_m`` above the floor (:func:`cell_center_3d_m`).
"""

from __future__ import annotations

import math
from operator import add
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional

if TYPE_CHECKING:  # numpy is imported where a search needs it: `uavq --help` imports this module, not numpy
    import numpy as np

Cell = tuple[int, ...]  # (x, y); (x, y, z) in a room with levels

# The room sizes past which uavq skips whole-room work (one owner of each, issue 21):
SMALL_ROOM_MAX_CELLS = 10_000      # a BFS over the room is cheap enough for every config load (reachability),
#                                   the live view's shortest path, and reproduce's one table per seed
GREEDY_CHECK_MAX_CELLS = 250_000   # the greedy policy is checked against the shortest path on every read

NORTH, WEST, SOUTH, EAST = 0, 1, 2, 3
ACTIONS = (NORTH, WEST, SOUTH, EAST)
ACTION_NAMES = ("North", "West", "South", "East")
ACTION_ARROWS = ("↑", "←", "↓", "→")
MOVES: dict[int, tuple[int, int]] = {NORTH: (0, 1), WEST: (-1, 0), SOUTH: (0, -1), EAST: (1, 0)}
N_ACTIONS = len(ACTIONS)

# a room with altitude levels: the four horizontal actions keep their indices, Up and Down follow
UP, DOWN = 4, 5
ACTIONS_3D = (NORTH, WEST, SOUTH, EAST, UP, DOWN)
ACTION_NAMES_3D = ACTION_NAMES + ("Up", "Down")
ACTION_ARROWS_3D = ACTION_ARROWS + ("⊙", "⊗")  # ⊙ an arrow's tip coming at you (up), ⊗ its tail (down)
MOVES_3D: dict[int, tuple[int, int, int]] = {NORTH: (0, 1, 0), WEST: (-1, 0, 0), SOUTH: (0, -1, 0),
                                             EAST: (1, 0, 0), UP: (0, 0, 1), DOWN: (0, 0, -1)}
N_ACTIONS_3D = len(ACTIONS_3D)
# each action's step in cells, in action order, by the room's dimension (cell coordinates)
MOVE_VECTORS = {2: tuple(MOVES[a] for a in ACTIONS), 3: tuple(MOVES_3D[a] for a in ACTIONS_3D)}


def parse_cell(text: str, dims: int = 2) -> Cell:
    """Parse ``"X,Y"`` (``dims`` 3: ``"X,Y,Z"``) into a cell; raises ValueError with a readable message."""
    parts = text.replace(" ", "").split(",")
    if dims == 3:
        if len(parts) != 3:
            raise ValueError(f"{text!r} is not a cell of a room with levels: expected X,Y,Z such as 1,1,1")
        try:
            return int(parts[0]), int(parts[1]), int(parts[2])
        except ValueError:
            raise ValueError(f"{text!r} is not a cell: X, Y and Z must be whole numbers") from None
    if len(parts) != 2:
        raise ValueError(f"{text!r} is not a cell: expected X,Y such as 1,1")
    try:
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise ValueError(f"{text!r} is not a cell: X and Y must be whole numbers") from None


def parse_room(text: str) -> tuple[int, int, int | None]:
    """Parse a room size ``"WIDTHxHEIGHT"`` or, with altitude levels, ``"WIDTHxHEIGHTxLEVELS"``: ``(w, h, levels)``,
    levels None for the flat room. Raises ValueError with a readable message (the text first)."""
    parts = text.lower().replace(" ", "").split("x")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        sizes = [int(p) for p in parts]
    except ValueError:
        expected = "WIDTHxHEIGHT such as 5x5" + (", or WIDTHxHEIGHTxLEVELS such as 5x5x3" if len(parts) == 3 else "")
        raise ValueError(f"{text!r}: expected {expected}") from None
    if min(sizes) < 1:
        what = "width and height" if len(sizes) == 2 else "width, height and levels"
        raise ValueError(f"{text}: {what} must each be at least 1" + (" cell" if len(sizes) == 2 else ""))
    if math.prod(sizes) < 2:
        raise ValueError(f"{text}: a grid needs at least two cells (a start and a goal)")
    return sizes[0], sizes[1], (sizes[2] if len(sizes) == 3 else None)


def format_cell(cell: Cell) -> str:
    if len(cell) == 3:
        return f"{cell[0]},{cell[1]},{cell[2]}"
    return f"{cell[0]},{cell[1]}"


@dataclass(frozen=True)
class Grid:
    """A room of cells with optional obstacle cells, a start and a goal: W×H cells ``(x, y)`` and the four
    horizontal actions (the paper's flat room, ``levels`` None), or with ``levels`` altitude levels, W×H×L
    cells ``(x, y, z)`` and six actions (Up and Down change the level). One implementation at any dimension
    (issue 21): a move out of the room (a wall; the floor, the ceiling) or into an obstacle stays put."""

    width: int
    height: int
    start: Cell
    goal: Cell
    obstacles: frozenset[Cell] = field(default_factory=frozenset)
    levels: Optional[int] = None

    def __post_init__(self) -> None:
        # derived once (the room is frozen): step and contains run on every flown step and in every search
        shape = (self.width, self.height) if self.levels is None else (self.width, self.height, self.levels)
        object.__setattr__(self, "_shape", shape)
        object.__setattr__(self, "_moves", MOVE_VECTORS[len(shape)])

    @property
    def dims(self) -> int:
        """Cell coordinates: 2, or 3 in a room with levels."""
        return 2 if self.levels is None else 3

    @property
    def n_actions(self) -> int:
        return N_ACTIONS if self.levels is None else N_ACTIONS_3D

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES if self.levels is None else ACTION_NAMES_3D

    @property
    def action_arrows(self) -> tuple[str, ...]:
        return ACTION_ARROWS if self.levels is None else ACTION_ARROWS_3D

    @property
    def moves(self) -> tuple[tuple[int, ...], ...]:
        """Each action's step in cells, in action order."""
        return self._moves

    @property
    def shape(self) -> tuple[int, ...]:
        """The cell axes of the Q-table and of :meth:`distances_to`: ``(width, height)`` or
        ``(width, height, levels)``."""
        return self._shape

    @property
    def n_cells(self) -> int:
        n = self.width * self.height
        return n if self.levels is None else n * self.levels

    def index(self, cell: Cell) -> tuple[int, ...]:
        """The 0-based array index of ``cell`` (into the Q-table's cell axes, or a distance array)."""
        return tuple(v - 1 for v in cell)

    def contains(self, cell: Cell) -> bool:
        shape = self._shape
        if len(cell) != len(shape):
            return False
        for v, n in zip(cell, shape):
            if not 1 <= v <= n:
                return False
        return True

    def is_free(self, cell: Cell) -> bool:
        return self.contains(cell) and cell not in self.obstacles

    def step(self, cell: Cell, action: int) -> Cell:
        """The cell that ``action`` leads to; a move out of the room or into an obstacle stays put."""
        nxt = tuple(map(add, cell, self._moves[action]))
        return nxt if self.is_free(nxt) else cell

    def distances_to(self, cell: Cell) -> np.ndarray:
        """BFS step distance from every cell to ``cell`` over free cells, shape :attr:`shape`, -1 where
        unreachable (everywhere, if ``cell`` is not on the grid). The one breadth-first search of uavq, a
        whole frontier at a time in numpy (a room of a million cells takes a fraction of a second)."""
        import numpy as np

        shape = self._shape
        dist = np.full(shape, -1, dtype=np.int64)
        if not self.contains(cell):
            return dist
        blocked = np.zeros(shape, dtype=bool)
        for o in self.obstacles:
            if self.contains(o):
                blocked[self.index(o)] = True
        flat, free = dist.reshape(-1), ~blocked.reshape(-1)
        # a move along axis i steps the flat (C-order) index by that axis's stride, unless the cell is on the
        # room's face there; each move is (stride, axis stride, axis size, towards the far face)
        strides = [int(np.prod(shape[i + 1:])) for i in range(len(shape))]
        steps = []
        for move in self._moves:
            i = next(k for k, m in enumerate(move) if m)
            steps.append((move[i] * strides[i], strides[i], shape[i], move[i] > 0))
        frontier = np.array([np.ravel_multi_index(self.index(cell), shape)], dtype=np.int64)
        flat[frontier] = 0
        d = 0
        while frontier.size:
            d += 1
            reached = []
            for step, stride, size, up in steps:
                along = (frontier // stride) % size
                src = frontier[along < size - 1] if up else frontier[along > 0]
                reached.append(src + step)
            nxt = np.concatenate(reached)
            nxt = nxt[(flat[nxt] < 0) & free[nxt]]
            # sorted and without repeats, as np.unique gives it, whose masked-array check imports numpy.ma:
            # 12 ms of every `uavq status`
            if nxt.size > 1:
                nxt.sort()
                nxt = nxt[np.concatenate(([True], nxt[1:] != nxt[:-1]))]
            flat[nxt] = d
            frontier = nxt
        return dist

    def distances_to_goal(self) -> np.ndarray:
        """BFS step distance from every cell to the goal, shape :attr:`shape`, -1 where unreachable."""
        return self.distances_to(self.goal)

    def path(self, frm: Cell, to: Cell) -> list[Cell] | None:
        """A shortest path of free cells from ``frm`` to ``to``, both included (``[frm]`` when they are the
        same cell); None when either is not a free cell or obstacles part them. It walks down
        :meth:`distances_to` ``to``; where several shortest paths exist, each step takes the first action in
        order (North, West, South, East, then Up, Down) that gets one step closer."""
        if not (self.is_free(frm) and self.is_free(to)):
            return None
        dist = self.distances_to(to)
        d = int(dist[self.index(frm)])
        if d < 0:
            return None
        path = [frm]
        while d > 0:
            here = path[-1]
            for m in self.moves:
                n = tuple(v + dv for v, dv in zip(here, m))
                if self.contains(n) and dist[self.index(n)] == d - 1:
                    path.append(n)
                    d -= 1
                    break
        return path

    def shortest_path_steps(self, frm: Cell | None = None, dist: np.ndarray | None = None) -> int | None:
        """Fewest steps from ``frm`` (default: start) to the goal, None if the goal is unreachable (``dist``:
        the grid's :meth:`distances_to_goal`, if the caller already has them)."""
        frm = frm or self.start
        d = int((self.distances_to_goal() if dist is None else dist)[self.index(frm)])
        return None if d < 0 else d

    def check_reachable(self, dist: np.ndarray | None = None) -> None:
        """Raise ValueError if obstacles wall the goal off from the start (``dist``: the grid's
        :meth:`distances_to_goal`, if the caller already has them)."""
        d = self.distances_to_goal() if dist is None else dist
        if d[self.index(self.start)] < 0:
            raise ValueError(f"the goal {format_cell(self.goal)} cannot be reached from the start "
                             f"{format_cell(self.start)}: obstacles wall it off")

    def free_cells(self) -> list[Cell]:
        """Row by row from y = 1 (with levels: level by level from the lowest)."""
        rows = [(x, y) for y in range(1, self.height + 1) for x in range(1, self.width + 1)]
        cells = rows if self.levels is None else [(x, y, z) for z in range(1, self.levels + 1) for x, y in rows]
        return [c for c in cells if c not in self.obstacles]


def cell_center_m(cell: Cell, cell_size_m: float) -> tuple[float, float]:
    """Centre of ``cell`` in the grid frame, metres."""
    return (cell[0] - 1) * cell_size_m, (cell[1] - 1) * cell_size_m


def nearest_cell(x_m: float, y_m: float, cell_size_m: float) -> Cell:
    """The cell whose centre is nearest to a grid-frame position (not clipped to any grid)."""
    return int(round(x_m / cell_size_m)) + 1, int(round(y_m / cell_size_m)) + 1


def level_altitude_m(z: int, lowest_m: float, spacing_m: float) -> float:
    """Altitude above the floor of level ``z`` (1-based), m."""
    return lowest_m + (z - 1) * spacing_m


def cell_center_3d_m(cell: Cell, cell_size_m: float, lowest_m: float, spacing_m: float) -> tuple[float, float, float]:
    """Centre of a 3-D ``cell`` in the grid frame: x, y as :func:`cell_center_m`, z its level's altitude, m."""
    return (cell[0] - 1) * cell_size_m, (cell[1] - 1) * cell_size_m, level_altitude_m(cell[2], lowest_m, spacing_m)


def room_center_m(cell: Cell, cell_size_m: float, levels_m: tuple[float, float] | None) -> tuple[float, ...]:
    """Centre of ``cell`` in the room's axes: ``(x, y)`` in a flat room (``levels_m`` None), ``(x, y, altitude)``
    with ``levels_m = (lowest level's altitude, spacing)``, m."""
    if levels_m is None:
        return cell_center_m(cell, cell_size_m)
    return cell_center_3d_m(cell, cell_size_m, *levels_m)


def nearest_cell_3d(x_m: float, y_m: float, z_m: float, cell_size_m: float, lowest_m: float,
                    spacing_m: float) -> Cell:
    """The 3-D cell whose centre is nearest to a grid-frame position (not clipped to any room)."""
    return (int(round(x_m / cell_size_m)) + 1, int(round(y_m / cell_size_m)) + 1,
            int(round((z_m - lowest_m) / spacing_m)) + 1)
