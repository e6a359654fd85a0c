"""qlearning: the update rule against hand-computed numbers, ε-greedy with its two-uniform contract,
the greedy-optimality check and the convergence measure."""

import numpy as np
import pytest

from uavq_cli.grid import EAST, NORTH, SOUTH, WEST, Grid
from uavq_cli.qlearning import (choose_action, convergence, draw_uniforms, epsilon_at, greedy_actions,
                                greedy_is_optimal, greedy_path, new_q_table, q_update)


def test_q0_is_zero():
    q = new_q_table(5, 4)
    assert q.shape == (5, 4, 4) and q.dtype == np.float64 and not q.any()


def test_update_rule_by_hand():
    # Q=0, r=-1, max Q(s')=0: (1-0.1)*0 + 0.1*(-1 + 0.9*0) = -0.1
    q1 = q_update(0.0, -1.0, 0.0, 0.1, 0.9, terminal=False)
    assert q1 == pytest.approx(-0.1, abs=1e-15)
    # again from -0.1 with max Q(s')=2: 0.9*(-0.1) + 0.1*(-1 + 0.9*2) = -0.09 + 0.08 = -0.01
    q2 = q_update(q1, -1.0, 2.0, 0.1, 0.9, terminal=False)
    assert q2 == pytest.approx(-0.01, abs=1e-15)
    # the goal step from 0: 0.1*100 = 10; the terminal state's future value is ignored
    assert q_update(0.0, 100.0, 0.0, 0.1, 0.9, terminal=True) == pytest.approx(10.0, abs=1e-15)
    assert q_update(0.0, 100.0, 55.0, 0.1, 0.9, terminal=True) == q_update(0.0, 100.0, 0.0, 0.1, 0.9, True)
    assert q_update(0.0, 100.0, 55.0, 0.1, 0.9, terminal=False) == pytest.approx(10.0 + 0.1 * 0.9 * 55.0)


def test_update_rule_limits():
    assert q_update(7.0, -1.0, 3.0, 1.0, 0.5, terminal=False) == pytest.approx(-1.0 + 1.5)  # α=1 forgets Q
    assert q_update(7.0, -1.0, 3.0, 0.5, 0.0, terminal=False) == pytest.approx(3.0)        # γ=0: myopic


def test_explore_branch_takes_int_u1_times_4():
    q_row = [5.0, 0.0, 0.0, 0.0]  # greedy would always say North
    for u1, a in [(0.0, NORTH), (0.2499, NORTH), (0.25, WEST), (0.5, SOUTH), (0.74, SOUTH), (0.75, EAST),
                  (0.999999, EAST)]:
        assert choose_action(q_row, 0.5, 0.49, u1) == a
    assert choose_action(q_row, 1.0, 0.999, 0.6) == SOUTH   # ε=1 always explores


def test_greedy_branch_and_uniform_tie_break():
    assert choose_action([0.0, 3.0, 1.0, 3.0 - 1e-12], 0.5, 0.5, 0.9) == WEST   # u0 == ε is greedy
    assert choose_action([1.0, 2.0, 3.0, 4.0], 0.0, 0.0, 0.0) == EAST           # ε=0 never explores
    tie = [2.0, -1.0, 2.0, 2.0]  # best actions North, South, East: u1 picks the int(u1*3)-th
    assert [choose_action(tie, 0.1, 0.5, u) for u in (0.0, 0.33, 0.34, 0.66, 0.67, 0.9999)] == \
        [NORTH, NORTH, SOUTH, SOUTH, EAST, EAST]
    assert [choose_action([0.0] * 4, 0.1, 0.2, u) for u in (0.1, 0.3, 0.6, 0.8)] == [0, 1, 2, 3]
    assert choose_action(np.array(tie), 0.1, 0.5, 0.5) == SOUTH  # a numpy row behaves the same


def test_tie_break_is_uniform_over_many_draws():
    rng = np.random.default_rng(1)
    counts = np.bincount([choose_action([1.0, 0.0, 1.0, 0.0], 0.0, *draw_uniforms(rng)) for _ in range(4000)],
                         minlength=4)
    assert counts[1] == counts[3] == 0
    assert abs(counts[0] - counts[2]) < 250


def test_two_uniform_contract():
    a, b = np.random.default_rng(42), np.random.default_rng(42)
    u0, u1 = draw_uniforms(a)
    assert (u0, u1) == tuple(b.random(2).tolist())
    assert a.bit_generator.state == b.bit_generator.state  # exactly two doubles consumed, nothing cached


def _grid(obstacles=()):
    return Grid(3, 3, (1, 1), (3, 3), frozenset(obstacles))


def _q_towards(grid, actions_by_cell, default=(0.0, 0.0, 0.0, 0.0)):
    q = np.zeros((grid.width, grid.height, 4))
    q[:] = default
    for (x, y), acts in actions_by_cell.items():
        for a in acts:
            q[x - 1, y - 1, a] = 1.0
    return q


def test_greedy_is_optimal_hand_made():
    g = _grid()
    d = g.distances_to_goal()
    good = {(1, 1): [EAST], (2, 1): [EAST], (3, 1): [NORTH], (3, 2): [NORTH]}
    assert greedy_is_optimal(_q_towards(g, good), g, d)
    # a tie of two right actions is still optimal, whatever the tie-break
    both = {(1, 1): [EAST, NORTH], (2, 1): [EAST, NORTH], (1, 2): [EAST, NORTH], (2, 2): [EAST, NORTH],
            (3, 1): [NORTH], (3, 2): [NORTH], (1, 3): [EAST], (2, 3): [EAST]}
    assert greedy_is_optimal(_q_towards(g, both), g, d)
    # a tie that contains a wrong action is not optimal (no credit for a lucky tie-break)
    assert not greedy_is_optimal(_q_towards(g, {**good, (2, 1): [EAST, WEST]}), g, d)
    # an off-grid "stay put" move is wrong
    assert not greedy_is_optimal(_q_towards(g, {**good, (3, 1): [EAST]}), g, d)
    # Q0 = 0: every action ties, so not optimal
    assert not greedy_is_optimal(np.zeros((3, 3, 4)), g, d)
    # a cell the greedy policy never reaches may be wrong without mattering
    assert greedy_is_optimal(_q_towards(g, {**good, (1, 3): [SOUTH]}), g, d)
    # from another start
    assert not greedy_is_optimal(_q_towards(g, good), g, d, frm=(1, 3))


def test_greedy_is_optimal_with_obstacles():
    g = _grid({(2, 1), (2, 2)})  # the way is up the West side and across the top
    d = g.distances_to_goal()
    up_and_over = {(1, 1): [NORTH], (1, 2): [NORTH], (1, 3): [EAST], (2, 3): [EAST]}
    assert greedy_is_optimal(_q_towards(g, up_and_over), g, d)
    # EAST into the obstacle stays put: wrong
    assert not greedy_is_optimal(_q_towards(g, {**up_and_over, (1, 1): [EAST]}), g, d)
    walled = Grid(3, 3, (1, 1), (3, 3), frozenset({(2, 3), (3, 2)}))
    assert not greedy_is_optimal(np.ones((3, 3, 4)), walled, walled.distances_to_goal())


def test_greedy_actions_and_path():
    assert greedy_actions(np.array([1.0, 3.0, 3.0, 0.0])) == [1, 2]
    g = _grid()
    q = _q_towards(g, {(1, 1): [EAST], (2, 1): [EAST], (3, 1): [NORTH], (3, 2): [NORTH]})
    cells, actions, outcome = greedy_path(q, g, (1, 1))
    assert outcome == "goal" and cells == [(1, 1), (2, 1), (3, 1), (3, 2), (3, 3)] and actions == [3, 3, 0, 0]
    cells, actions, outcome = greedy_path(np.zeros((3, 3, 4)), g, (1, 1))  # all North: up and stuck
    assert outcome == "loop" and cells == [(1, 1), (1, 2), (1, 3), (1, 3)]
    assert greedy_path(q, g, (1, 1), max_steps=2)[2] == "limit"


@pytest.mark.parametrize("flags,expected", [
    ([], (None, None)),
    ([False, False], (None, None)),
    ([True], (1, 1)),
    ([False, True, True], (2, 2)),
    ([True, False, True, True], (1, 3)),
    ([False, True, False], (2, None)),
    ([True, True, True], (1, 1)),
    ([False] * 38 + [True] * 5, (39, 39)),
])
def test_convergence(flags, expected):
    assert convergence(flags) == expected


def test_epsilon_schedule_by_hand():
    assert [epsilon_at(0.5, 1.0, 0.0, e) for e in (1, 2, 50)] == [0.5, 0.5, 0.5]  # the paper: constant
    assert epsilon_at(0.5, 0.9, 0.1, 1) == 0.5
    assert epsilon_at(0.5, 0.9, 0.1, 3) == pytest.approx(0.405)  # 0.5 · 0.9²
    assert epsilon_at(0.5, 0.9, 0.1, 17) == 0.1  # 0.5 · 0.9¹⁶ = 0.0927 is below the floor
    assert epsilon_at(0.5, 0.5, 0.0, 4) == 0.0625
