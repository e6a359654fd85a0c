"""The learning step, written once: what the agent does in the room and what it learns from it.

A :class:`Learner` owns the paper's Algorithm 1 apart from the flight (the Stable-Baselines3 split of an
algorithm from its environment; the room's transition and reward are the Gymnasium split of an
environment's ``step``):

- :meth:`Learner.act`: ε-greedy with uniform tie-breaking on two given uniforms (:mod:`.qlearning`'s random
  stream contract);
- :meth:`Learner.transition`: the room's move (off the grid or into an obstacle: stay) and the paper's reward,
  +100 at the goal and −1 for every other step;
- :meth:`Learner.target`: the Q update's new value, eq. 1 with α, γ;
- :meth:`Learner.plan_step` / :meth:`Learner.apply`: planning on the learned model (``--planning``), for a
  step about to be committed (on a copy of the table) and for a journalled step replayed (in place).

Training (:func:`uavq_cli.training.train`) calls these for every flown move; a session's load, ``check`` and
``rebuild`` call :meth:`apply` for every journalled step; ``reproduce`` calls them for its seeds that plan,
and :meth:`target` and :meth:`reward` over numpy arrays for its lockstep seeds (both take arrays as they take
floats, computing the same floats).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np

from .grid import Cell, Grid
from .qlearning import choose_action, epsilon_at, q_update

if TYPE_CHECKING:
    from .config import SessionConfig
    from .planning import Model, Planner


@dataclass
class PlannedStep:
    """A step's Q-table after its own update and its planning, computed before the step is committed
    (the live table is untouched until then). ``added``: the step's pair was new to the model."""

    q: np.ndarray
    added: bool
    backups: int
    committed: bool = False


def flat_cell(grid, cell) -> int:
    """The flattened cell index of :mod:`uavq_cli.planning` (the Q-table's cell axes in C order); ``grid``
    a Grid or a GridConfig."""
    if len(cell) == 3:
        return ((cell[0] - 1) * grid.height + (cell[1] - 1)) * grid.levels + (cell[2] - 1)
    return (cell[0] - 1) * grid.height + (cell[1] - 1)


def planner_of(config: "SessionConfig") -> "Planner | None":
    """The session's planner, or None for the paper's algorithm (also for configs from before planning,
    whose missing section reads as its default, ``none``)."""
    if config.planning.mode == "none":
        return None
    from .planning import Planner

    lv, g = config.learning, config.grid
    return Planner(config.planning.mode, config.planning.steps, lv.alpha, lv.gamma, lv.seed,
                   goal_reward=config.rewards.goal, step_reward=config.rewards.step, goal=flat_cell(g, g.goal),
                   start=flat_cell(g, g.start),
                   shape=(g.width, g.height) + ((g.levels,) if g.levels is not None else ()))


class Learner:
    """Tabular Q-learning in one room (see the module docstring). ``planner``: None for the paper's algorithm;
    then ``model`` stays None. The Q-table is the caller's (a session's, a seed's): every method takes it."""

    def __init__(self, grid: Grid, alpha: float, gamma: float, epsilon: float, goal_reward: float,
                 step_reward: float, epsilon_decay: float = 1.0, epsilon_min: float = 0.0,
                 planner: "Planner | None" = None):
        self.grid = grid
        self.alpha, self.gamma = alpha, gamma
        self.epsilon, self.epsilon_decay, self.epsilon_min = epsilon, epsilon_decay, epsilon_min
        self.goal_reward, self.step_reward = goal_reward, step_reward
        self.planner = planner
        self.model: "Model | None" = None

    @classmethod
    def of(cls, config: "SessionConfig", grid: Optional[Grid] = None) -> "Learner":
        """A session's learner: its room, learning and reward settings, and its planner."""
        lv, rw = config.learning, config.rewards
        return cls(grid or config.grid.to_grid(), lv.alpha, lv.gamma, lv.epsilon, rw.goal, rw.step,
                   lv.epsilon_decay, lv.epsilon_min, planner_of(config))

    # ------------------------------------------------------------------ acting
    def epsilon_at(self, episode: int) -> float:
        """ε for a (1-based) episode (the paper's constant ε unless a decay is set)."""
        return epsilon_at(self.epsilon, self.epsilon_decay, self.epsilon_min, episode)

    def act(self, q: np.ndarray, cell: Cell, epsilon: float, u_explore: float, u_pick: float) -> int:
        """The action in ``cell``: ε-greedy on ``q``'s row, ties broken uniformly, on the two given uniforms."""
        return choose_action(q[self.grid.index(cell)].tolist(), epsilon, u_explore, u_pick)

    # ------------------------------------------------------------------ the room
    def reward(self, done):
        """The paper's reward of a step that does (or does not) reach the goal; ``done`` a bool or an array."""
        if isinstance(done, np.ndarray):
            return np.where(done, self.goal_reward, self.step_reward)
        return self.goal_reward if done else self.step_reward

    def transition(self, cell: Cell, action: int) -> tuple[Cell, float, bool]:
        """Where ``action`` from ``cell`` leads (off the grid or into an obstacle: stays), its reward and
        whether it reached the goal."""
        nxt = self.grid.step(cell, action)
        done = nxt == self.grid.goal
        return nxt, self.reward(done), done

    # ------------------------------------------------------------------ learning
    def target(self, q_sa, r, max_q_next, done):
        """Eq. 1: Q ← (1−α)·Q + α·[r + γ·maxₐ′ Q(s′, a′)], a terminal s′ contributing no future value. Floats
        or numpy arrays alike (the same floats: one multiply, one add each)."""
        return q_update(q_sa, r, max_q_next, self.alpha, self.gamma, terminal=done)

    def update_value(self, q: np.ndarray, cell: Cell, action: int, r: float, nxt: Cell, done: bool) -> float:
        """The new Q(cell, action) after the step to ``nxt`` (``q`` itself is not written)."""
        ix = self.grid.index
        return self.target(float(q[ix(cell) + (action,)]), r, max(q[ix(nxt)].tolist()), done)

    # ------------------------------------------------------------------ planning
    def _plan(self, q: np.ndarray, cell: Cell, action: int, nxt: Cell, r: float, done: bool,
              step_index: int) -> tuple[bool, int]:
        """Add the step to the model and plan on ``q`` in place; ``(pair was new, backups)``. ``step_index``:
        the steps before this one (0-based)."""
        c = flat_cell(self.grid, cell)
        added = self.model.add(c, action, flat_cell(self.grid, nxt), r, done, step_index + 1)
        try:
            backups = self.planner.plan(q.reshape(-1, self.grid.n_actions), self.model, c, action, step_index)
        except BaseException:
            if added:
                self.model.forget_last()
            raise
        return added, backups

    def plan_step(self, q: np.ndarray, cell: Cell, action: int, nxt: Cell, r: float, done: bool, q_new: float,
                  step_index: int) -> PlannedStep:
        """The Q-table this step will leave once committed: ``q[cell, action] = q_new``, then the planning, on a
        copy. Commit it, or :meth:`discard` it if the step is not committed."""
        q = q.copy()
        q[self.grid.index(cell) + (action,)] = q_new
        added, backups = self._plan(q, cell, action, nxt, r, done, step_index)
        return PlannedStep(q, added, backups)

    def untried(self, cell: Cell, action: int) -> bool:
        """Whether ``action`` from ``cell`` is a pair rmax has not seen flown (False for every other mode)."""
        return (self.planner is not None and self.planner.mode == "rmax"
                and self.model.nxt[flat_cell(self.grid, cell), action] < 0)

    def as_if_tried(self, q: np.ndarray, pairs) -> np.ndarray:
        """rmax: a copy of ``q`` as the planner would leave it had each ``(cell, action)`` of ``pairs`` (untried)
        been flown into a wall (:func:`uavq_cli.planning.rmax.rmax_table_as_if_tried`)."""
        from .planning.rmax import rmax_table_as_if_tried

        return rmax_table_as_if_tried(q, self.model, [(flat_cell(self.grid, c), a) for c, a in pairs], self.planner)

    def discard(self, planned: PlannedStep) -> None:
        """Forget a planned step that was not committed (its pair leaves the model again)."""
        if not planned.committed and planned.added:
            self.model.forget_last()
            planned.added = False

    def apply(self, q: np.ndarray, cell: Cell, action: int, nxt: Cell, r: float, done: bool, q_new: float,
              step_index: int) -> bool:
        """A step onto ``q`` in place: its Q value ``q_new``, then its planning (a journalled step replayed:
        exactly as it ran). Whether its pair was new to the model (False without planning)."""
        q[self.grid.index(cell) + (action,)] = q_new
        if self.planner is None:
            return False
        return self._plan(q, cell, action, nxt, r, done, step_index)[0]
