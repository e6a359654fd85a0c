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

from .model import (MAX_SWEEPS, PLANNING_MODES, THETA, Model, Planner, dyna, planning_rng, prioritized_sweep,
                    value_iteration)
from .proof import Proof, first_proof_moves, greedy_follows, proof, proved_length
from .rmax import (MOVE_HALF_MOVES, UNTRIED_HALF_MOVES, RmaxValues, exploration_order, full_rmax_dist, planner_order,
                   rmax_plan, rmax_table, rmax_table_as_if_tried, rmax_values, untried_hair)

__all__ = ["MAX_SWEEPS", "MOVE_HALF_MOVES", "PLANNING_MODES", "THETA", "UNTRIED_HALF_MOVES", "Model", "Planner",
           "Proof",
           "RmaxValues", "dyna", "exploration_order", "first_proof_moves", "full_rmax_dist", "greedy_follows",
           "planner_order", "planning_rng", "prioritized_sweep", "proof", "proved_length", "rmax_plan", "rmax_table",
           "rmax_table_as_if_tried",
           "rmax_values", "untried_hair", "value_iteration"]
