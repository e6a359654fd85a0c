"""The grid room: cells, actions, moves, shortest paths.

Cells are 1-based ``(x, y)`` tuples like the paper's ``(1, 1)`` .. ``(5, 5)``. North is +y, East is +x.
Positions in the room's grid frame are metres: cell ``(1, 1)``'s centre is ``(0, 0)``, cell ``(x, y)``'s
centre is ``((x - 1) * cell_size_m, (y - 1) * cell_size_m)``.

A room with altitude levels (:class:`Grid3`, ``uavq init --grid 5x5x3``) has cells ``(x, y, z)``, z the
level from 1 (the lowest), and two more actions, Up (4) and Down (5); the 2-D room keeps its four. Level
z's centre flies at ``lowest_m + (z - 1) * spacing_m`` above the floor (:func:`cell_center_3d_m`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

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


def format_cell(cell: Cell) -> str:
    if len(cell) == 3:
        return f"{cell[0]},{cell[1]},{cell[2]}"
    return f"{cell[0]},{cell[1]}"


@dataclass(frozen=True)
class Grid:
    """A W×H room of cells with optional obstacle cells, a start and a goal."""

    width: int
    height: int
    start: Cell
    goal: Cell
    obstacles: frozenset[Cell] = field(default_factory=frozenset)

    dims = 2  # cell coordinates; Grid3 has 3
    n_actions = N_ACTIONS
    action_names = ACTION_NAMES
    action_arrows = ACTION_ARROWS

    @property
    def shape(self) -> tuple[int, ...]:
        """The cell axes of the Q-table and of :meth:`distances_to`: ``(width, height)``."""
        return self.width, self.height

    @property
    def n_cells(self) -> int:
        return self.width * self.height

    def index(self, cell: Cell) -> tuple[int, ...]:
        """The 0-based array index of ``cell`` (into the Q-table's cell axes, or a distance array)."""
        return cell[0] - 1, cell[1] - 1

    def contains(self, cell: Cell) -> bool:
        return 1 <= cell[0] <= self.width and 1 <= cell[1] <= self.height

    def is_free(self, cell: Cell) -> bool:
        return self.contains(cell) and cell not in self.obstacles

    def step(self, cell: Cell, action: int) -> Cell:
        """The cell that ``action`` leads to; a move off the grid or into an obstacle stays put."""
        dx, dy = MOVES[action]
        nxt = (cell[0] + dx, cell[1] + dy)
        return nxt if self.is_free(nxt) else cell

    def distances_to(self, cell: Cell) -> np.ndarray:
        """BFS step distance from every cell to ``cell`` over free cells, shape (width, height), -1 where
        unreachable (everywhere, if ``cell`` is not on the grid). The one breadth-first search of uavq."""
        import numpy as np

        dist = np.full((self.width, self.height), -1, dtype=np.int64)
        if not self.contains(cell):
            return dist
        dist[cell[0] - 1, cell[1] - 1] = 0
        queue = deque([cell])
        while queue:
            cx, cy = queue.popleft()
            d = dist[cx - 1, cy - 1] + 1
            for dx, dy in MOVES.values():
                nx, ny = cx + dx, cy + dy
                if 1 <= nx <= self.width and 1 <= ny <= self.height and dist[nx - 1, ny - 1] < 0:
                    if (nx, ny) not in self.obstacles:
                        dist[nx - 1, ny - 1] = d
                        queue.append((nx, ny))
        return dist

    def distances_to_goal(self) -> np.ndarray:
        """BFS step distance from every cell to the goal, shape (width, height), -1 where unreachable."""
        return self.distances_to(self.goal)

    def path(self, frm: Cell, to: Cell) -> list[Cell] | None:
        """A shortest 4-connected path of free cells from ``frm`` to ``to``, both included (``[frm]`` when
        they are the same cell); None when either is not a free cell or obstacles part them. It walks down
        :meth:`distances_to` ``to``; where several shortest paths exist, each step takes the first of North,
        West, South, East that gets one step closer."""
        if not (self.is_free(frm) and self.is_free(to)):
            return None
        dist = self.distances_to(to)
        d = int(dist[frm[0] - 1, frm[1] - 1])
        if d < 0:
            return None
        path = [frm]
        while d > 0:
            x, y = path[-1]
            for dx, dy in MOVES.values():
                n = (x + dx, y + dy)
                if self.contains(n) and dist[n[0] - 1, n[1] - 1] == d - 1:
                    path.append(n)
                    d -= 1
                    break
        return path

    def shortest_path_steps(self, frm: Cell | None = None) -> int | None:
        """Fewest steps from ``frm`` (default: start) to the goal, None if the goal is unreachable."""
        frm = frm or self.start
        d = int(self.distances_to_goal()[frm[0] - 1, frm[1] - 1])
        return None if d < 0 else d

    def check_reachable(self, dist: np.ndarray | None = None) -> None:
        """Raise ValueError if obstacles wall the goal off from the start (``dist``: the grid's
        :meth:`distances_to_goal`, if the caller already has them)."""
        d = self.distances_to_goal() if dist is None else dist
        if d[self.start[0] - 1, self.start[1] - 1] < 0:
            raise ValueError(f"the goal {format_cell(self.goal)} cannot be reached from the start "
                             f"{format_cell(self.start)}: obstacles wall it off")

    def free_cells(self) -> list[Cell]:
        return [(x, y) for y in range(1, self.height + 1) for x in range(1, self.width + 1)
                if (x, y) not in self.obstacles]


def cell_center_m(cell: Cell, cell_size_m: float) -> tuple[float, float]:
    """Centre of ``cell`` in the grid frame, metres."""
    return (cell[0] - 1) * cell_size_m, (cell[1] - 1) * cell_size_m


def nearest_cell(x_m: float, y_m: float, cell_size_m: float) -> Cell:
    """The cell whose centre is nearest to a grid-frame position (not clipped to any grid)."""
    return int(round(x_m / cell_size_m)) + 1, int(round(y_m / cell_size_m)) + 1


@dataclass(frozen=True)
class Grid3(Grid):
    """A W×H×L room: ``levels`` altitude levels of W×H cells, cells ``(x, y, z)``, six actions (Up and Down
    change the level). A move out of the room (a wall, the floor, the ceiling) or into an obstacle stays put.
    The 2-D :class:`Grid`'s methods are overridden, not branched, so a 2-D room runs its own code."""

    levels: int = 1

    dims = 3
    n_actions = N_ACTIONS_3D
    action_names = ACTION_NAMES_3D
    action_arrows = ACTION_ARROWS_3D

    @property
    def shape(self) -> tuple[int, ...]:
        return self.width, self.height, self.levels

    @property
    def n_cells(self) -> int:
        return self.width * self.height * self.levels

    def index(self, cell: Cell) -> tuple[int, ...]:
        return cell[0] - 1, cell[1] - 1, cell[2] - 1

    def contains(self, cell: Cell) -> bool:
        return (len(cell) == 3 and 1 <= cell[0] <= self.width and 1 <= cell[1] <= self.height
                and 1 <= cell[2] <= self.levels)

    def step(self, cell: Cell, action: int) -> Cell:
        dx, dy, dz = MOVES_3D[action]
        nxt = (cell[0] + dx, cell[1] + dy, cell[2] + dz)
        return nxt if self.is_free(nxt) else cell

    def distances_to(self, cell: Cell) -> np.ndarray:
        """BFS step distance from every cell to ``cell``, shape (width, height, levels), -1 where unreachable."""
        import numpy as np

        dist = np.full(self.shape, -1, dtype=np.int64)
        if not self.contains(cell):
            return dist
        dist[self.index(cell)] = 0
        queue = deque([cell])
        while queue:
            cx, cy, cz = queue.popleft()
            d = dist[cx - 1, cy - 1, cz - 1] + 1
            for dx, dy, dz in MOVES_3D.values():
                n = (cx + dx, cy + dy, cz + dz)
                if self.contains(n) and dist[n[0] - 1, n[1] - 1, n[2] - 1] < 0 and n not in self.obstacles:
                    dist[n[0] - 1, n[1] - 1, n[2] - 1] = d
                    queue.append(n)
        return dist

    def path(self, frm: Cell, to: Cell) -> list[Cell] | None:
        """As :meth:`Grid.path`; ties take the first of North, West, South, East, Up, Down."""
        if not (self.is_free(frm) and self.is_free(to)):
            return None
        dist = self.distances_to(to)
        d = int(dist[self.index(frm)])
        if d < 0:
            return None
        path = [frm]
        while d > 0:
            x, y, z = path[-1]
            for dx, dy, dz in MOVES_3D.values():
                n = (x + dx, y + dy, z + dz)
                if self.contains(n) and dist[self.index(n)] == d - 1:
                    path.append(n)
                    d -= 1
                    break
        return path

    def shortest_path_steps(self, frm: Cell | None = None) -> int | None:
        frm = frm or self.start
        d = int(self.distances_to_goal()[self.index(frm)])
        return None if d < 0 else d

    def check_reachable(self, dist: np.ndarray | None = None) -> None:
        d = self.distances_to_goal() if dist is None else dist
        if d[self.index(self.start)] < 0:
            raise ValueError(f"the goal {format_cell(self.goal)} cannot be reached from the start "
                             f"{format_cell(self.start)}: obstacles wall it off")

    def free_cells(self) -> list[Cell]:
        """Level by level from the lowest, each row by row from y = 1."""
        return [(x, y, z) for z in range(1, self.levels + 1) for y in range(1, self.height + 1)
                for x in range(1, self.width + 1) if (x, y, z) not in self.obstacles]


def level_altitude_m(z: int, lowest_m: float, spacing_m: float) -> float:
    """Altitude above the floor of level ``z`` (1-based), m."""
    return lowest_m + (z - 1) * spacing_m


def cell_center_3d_m(cell: Cell, cell_size_m: float, lowest_m: float, spacing_m: float) -> tuple[float, float, float]:
    """Centre of a 3-D ``cell`` in the grid frame: x, y as :func:`cell_center_m`, z its level's altitude, m."""
    return (cell[0] - 1) * cell_size_m, (cell[1] - 1) * cell_size_m, level_altitude_m(cell[2], lowest_m, spacing_m)


def nearest_cell_3d(x_m: float, y_m: float, z_m: float, cell_size_m: float, lowest_m: float,
                    spacing_m: float) -> Cell:
    """The 3-D cell whose centre is nearest to a grid-frame position (not clipped to any room)."""
    return (int(round(x_m / cell_size_m)) + 1, int(round(y_m / cell_size_m)) + 1,
            int(round((z_m - lowest_m) / spacing_m)) + 1)
