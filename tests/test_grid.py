"""grid: moves that stay put, BFS distances around obstacles, cell parsing and the cell ↔ metres map."""

import numpy as np
import pytest

from uavq_cli.grid import (ACTION_NAMES, EAST, MOVES, NORTH, SOUTH, WEST, Grid, cell_center_m, format_cell,
                           nearest_cell, parse_cell)


def g5(obstacles=()):
    return Grid(5, 5, (1, 1), (5, 5), frozenset(obstacles))


def test_action_table_matches_the_paper_order():
    assert (NORTH, WEST, SOUTH, EAST) == (0, 1, 2, 3)
    assert ACTION_NAMES == ("North", "West", "South", "East")
    assert MOVES == {NORTH: (0, 1), WEST: (-1, 0), SOUTH: (0, -1), EAST: (1, 0)}


def test_moves_inside_the_grid():
    g = g5()
    assert g.step((2, 2), NORTH) == (2, 3)
    assert g.step((2, 2), WEST) == (1, 2)
    assert g.step((2, 2), SOUTH) == (2, 1)
    assert g.step((2, 2), EAST) == (3, 2)


@pytest.mark.parametrize("cell,action", [((1, 1), WEST), ((1, 1), SOUTH), ((5, 5), NORTH), ((5, 5), EAST),
                                         ((1, 5), NORTH), ((5, 1), EAST), ((3, 1), SOUTH), ((1, 3), WEST)])
def test_off_grid_move_stays_put(cell, action):
    assert g5().step(cell, action) == cell


def test_obstacle_move_stays_put_and_other_moves_still_work():
    g = g5({(3, 3)})
    assert g.step((3, 2), NORTH) == (3, 2)
    assert g.step((2, 3), EAST) == (2, 3)
    assert g.step((4, 3), WEST) == (4, 3)
    assert g.step((3, 4), SOUTH) == (3, 4)
    assert g.step((3, 2), EAST) == (4, 2)
    assert not g.is_free((3, 3)) and g.is_free((3, 2)) and not g.is_free((0, 1)) and not g.is_free((6, 1))


def test_bfs_distances_open_grid_are_manhattan():
    d = g5().distances_to_goal()
    assert d.shape == (5, 5)
    for x in range(1, 6):
        for y in range(1, 6):
            assert d[x - 1, y - 1] == (5 - x) + (5 - y)
    assert g5().shortest_path_steps() == 8
    assert g5().shortest_path_steps((4, 5)) == 1


def test_bfs_distances_detour_around_a_wall():
    # a wall along x = 3 from y = 1..4 leaves only (3, 5) open: from (1, 1) the path goes up and over
    wall = {(3, y) for y in range(1, 5)}
    g = Grid(5, 5, (1, 1), (5, 1), frozenset(wall))
    d = g.distances_to_goal()
    assert d[2, 4] == 6          # (3,5)→(4,5)→(5,5)→(5,4)→(5,3)→(5,2)→(5,1)
    assert d[0, 0] == 12         # (1,1) up 4 to (1,5), east 2 to (3,5), then the 6 above
    assert all(d[2, y - 1] == -1 for y in range(1, 5))  # obstacles are unreachable by definition
    assert g.shortest_path_steps() == 12


def test_unreachable_goal_and_cells():
    g = Grid(5, 5, (1, 1), (5, 5), frozenset({(4, 5), (5, 4)}))
    d = g.distances_to_goal()
    assert d[0, 0] == -1 and d[4, 4] == 0
    assert g.shortest_path_steps() is None


def test_free_cells_excludes_obstacles():
    g = Grid(3, 2, (1, 1), (3, 2), frozenset({(2, 1)}))
    assert g.free_cells() == [(1, 1), (3, 1), (1, 2), (2, 2), (3, 2)]


@pytest.mark.parametrize("text,cell", [("1,1", (1, 1)), (" 3 , 4 ", (3, 4)), ("10,2", (10, 2)), ("-1,0", (-1, 0))])
def test_parse_cell(text, cell):
    assert parse_cell(text) == cell
    assert parse_cell(format_cell(cell)) == cell


@pytest.mark.parametrize("text,why", [("abc", "expected X,Y"), ("1", "expected X,Y"), ("1,2,3", "expected X,Y"),
                                      ("a,b", "whole numbers"), ("1.5,2", "whole numbers"), ("", "expected X,Y")])
def test_parse_cell_errors(text, why):
    with pytest.raises(ValueError, match=why):
        parse_cell(text)


def test_cell_centres_and_nearest_cell():
    assert cell_center_m((1, 1), 1.0) == (0.0, 0.0)
    assert cell_center_m((5, 3), 0.5) == (2.0, 1.0)
    assert nearest_cell(2.0, 1.0, 0.5) == (5, 3)
    assert nearest_cell(0.24, -0.2, 1.0) == (1, 1)
    assert nearest_cell(0.6, 1.4, 1.0) == (2, 2)
    assert np.all(g5().distances_to_goal() >= 0)


def test_distances_to_any_cell_share_the_goal_s_search():
    g = g5(obstacles=[(2, 1), (2, 2), (2, 3), (2, 4)])
    assert np.array_equal(g.distances_to(g.goal), g.distances_to_goal())
    d = g.distances_to((1, 1))
    assert d[0, 0] == 0 and d[0, 4] == 4 and d[2, 0] == 10  # up column 1, over the wall's top, down column 3
    assert (g.distances_to((0, 9)) == -1).all()  # off the grid: nothing reaches it


def test_path_goes_around_obstacles_and_each_step_is_one_closer():
    g = Grid(3, 2, (1, 1), (3, 2), frozenset({(2, 1)}))
    assert g.path((1, 1), (3, 1)) == [(1, 1), (1, 2), (2, 2), (3, 2), (3, 1)]
    assert g.path((2, 2), (2, 2)) == [(2, 2)]
    g = g5(obstacles=[(3, 2), (3, 3), (3, 4)])
    p = g.path((1, 3), (5, 3))
    assert p[0] == (1, 3) and p[-1] == (5, 3) and len(p) - 1 == g.distances_to((5, 3))[0, 2] == 8
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and g.is_free(b) for a, b in zip(p, p[1:]))
    # ties: the first of North, West, South, East that gets closer (on an open grid: North first, then East)
    assert g5().path((1, 1), (2, 2)) == [(1, 1), (1, 2), (2, 2)]


def test_no_path_from_or_to_a_cell_that_is_not_free_or_walled_off():
    walled = g5(obstacles=[(4, 5), (5, 4)])
    assert walled.path((1, 1), (5, 5)) is None
    assert g5().path((0, 5), (3, 1)) is None  # off the grid
    assert g5(obstacles=[(3, 1)]).path((3, 1), (1, 1)) is None and g5(obstacles=[(3, 1)]).path((1, 1), (3, 1)) is None


def _reference_distances(grid, goal):
    """The plainest breadth-first search, cell by cell, to check Grid's frontier-at-a-time one against."""
    from collections import deque

    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        c = queue.popleft()
        for m in grid.moves:
            n = tuple(v + d for v, d in zip(c, m))
            if grid.is_free(n) and n not in dist:
                dist[n] = dist[c] + 1
                queue.append(n)
    return dist


def test_the_search_agrees_with_a_plain_bfs_in_random_rooms_flat_and_with_levels():
    import random

    import numpy as np

    rng = random.Random(5)
    for trial in range(150):
        levels = rng.choice([None, rng.randint(1, 3)])
        w, h = rng.randint(1, 9), rng.randint(1, 9)
        cells = [(x, y) for x in range(1, w + 1) for y in range(1, h + 1)]
        if levels is not None:
            cells = [(x, y, z) for x, y in cells for z in range(1, levels + 1)]
        obstacles = frozenset(rng.sample(cells, rng.randint(0, len(cells) // 3)))
        free = [c for c in cells if c not in obstacles]
        if len(free) < 2:
            continue
        start, goal = rng.sample(free, 2)
        grid = Grid(w, h, start, goal, obstacles, levels)
        got = grid.distances_to_goal()
        want = _reference_distances(grid, goal)
        for c in cells:
            assert got[grid.index(c)] == want.get(c, -1), (trial, c)
        path = grid.path(start, goal)
        assert (path is None) == (start not in want)
        if path is not None:
            assert len(path) - 1 == want[start]
            assert all(any(grid.step(a, k) == b for k in range(grid.n_actions)) for a, b in zip(path, path[1:]))
    assert np.all(Grid(3, 3, (1, 1), (3, 3), frozenset({(2, 1), (2, 2), (2, 3)})).distances_to_goal()[0] == -1)
