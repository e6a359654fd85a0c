"""A session's planning glue: the planner its config asks for, the flattened cell index planning uses, and
a step planned before its commit."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..config import SessionConfig

if TYPE_CHECKING:
    from ..planning import Planner


def planner_of(config: SessionConfig) -> "Planner | None":
    """The session's planner, or None for the paper's algorithm (also for configs from before planning,
    whose missing section reads as its default, ``none``)."""
    if config.planning.mode == "none":
        return None
    from ..planning import Planner

    lv, g = config.learning, config.grid
    return Planner(config.planning.mode, config.planning.steps, lv.alpha, lv.gamma, lv.seed,
                   goal_reward=config.rewards.goal, step_reward=config.rewards.step, goal=flat_cell(g, g.goal),
                   start=flat_cell(g, g.start),
                   shape=(g.width, g.height) + ((g.levels,) if g.levels is not None else ()))


def flat_cell(grid, cell) -> int:
    """The flattened cell index of :mod:`uavq_cli.planning` (the Q-table's cell axes in C order); ``grid``
    a Grid or a GridConfig."""
    if len(cell) == 3:
        return ((cell[0] - 1) * grid.height + (cell[1] - 1)) * grid.levels + (cell[2] - 1)
    return (cell[0] - 1) * grid.height + (cell[1] - 1)


@dataclass
class PlannedStep:
    """A step's Q-table after its own update and its planning, computed before the step is committed
    (the live table is untouched until then). ``added``: the step's pair was new to the model."""

    q: np.ndarray
    added: bool
    backups: int
    committed: bool = False
