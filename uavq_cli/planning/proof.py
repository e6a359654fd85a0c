"""The proof that the flown moves have found the shortest path (:func:`proof`), under the paper's assumption
that an untried move might lead anywhere, the goal included."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import numpy as np

if TYPE_CHECKING:
    from .model import Model


# -- the proof --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Proof:
    """Whether the flown moves prove the greedy path optimal (:func:`proof`): ``proved``; ``steps``, the
    length of the path they prove shortest (None if not proved); ``after_moves``, the flown moves after which
    the model first proved it (:func:`first_proof_moves`)."""

    proved: bool
    steps: Optional[int] = None
    after_moves: Optional[int] = None


def proved_length(model: Model, start: int, n_pairs: Optional[int] = None) -> Optional[int]:
    """L, the length of the shortest known path from ``start`` to the goal, if the model proves no path is
    shorter; else None. Only the first ``n_pairs`` pairs count as tried (all by default).

    The argument: on any path shorter than L, the first pair not tried lies at a cell ``s`` that tried moves
    reach from the start, in ``d(s)`` moves at least; that pair might lead to the goal, so the path has at least
    d(s) + 1 moves. No such path exists when no untried pair has d(s) + 1 < L. Breadth first from the start,
    level d at a time: a known move to the goal at level d gives L = d + 1 (proved, if no untried pair was met
    on an earlier level); an untried pair at level d before any known move to the goal is met is one that
    could be shorter."""
    limit = len(model.pairs) if n_pairs is None else n_pairs
    nxt, term, order = model.nxt, model.term, model.order
    frontier, seen = [start], {start}
    d = 0
    while frontier:
        found_goal = found_untried = False
        nxt_frontier = []
        for c in frontier:
            for a, (c2, o) in enumerate(zip(nxt[c].tolist(), order[c].tolist())):
                if c2 < 0 or o >= limit:
                    found_untried = True
                elif term[c, a]:
                    found_goal = True
                elif c2 not in seen:
                    seen.add(c2)
                    nxt_frontier.append(c2)
        if found_goal:
            return d + 1
        if found_untried:
            return None
        frontier = nxt_frontier
        d += 1
    return None


def greedy_follows(q: np.ndarray, model: Model, start: int, length: int) -> bool:
    """Whether every greedy path from ``start`` (every tied best action, as
    :func:`uavq_cli.qlearning.greedy_is_optimal` judges ties) is a known path to the goal of ``length``
    moves, the flat table ``q`` (C, A)."""
    frontier = {start}
    for i in range(length):
        reached = set()
        last = i == length - 1
        for c in frontier:
            row = q[c]
            for a in np.flatnonzero(row == row.max()).tolist():
                c2 = int(model.nxt[c, a])
                if c2 < 0:
                    return False
                if model.term[c, a]:
                    if not last:
                        return False
                elif last:
                    return False
                else:
                    reached.add(c2)
        frontier = reached
    return True


def first_proof_moves(model: Model, start: int) -> Optional[int]:
    """The flown moves after which the model first proved the shortest path (the proof, once it holds,
    holds for every larger model: a later shortcut would have had an untried pair the proof excluded);
    None if it does not now. Binary search over the model's prefixes."""
    if proved_length(model, start) is None:
        return None
    lo, hi = 1, len(model.pairs)  # the smallest prefix that proves it
    while lo < hi:
        mid = (lo + hi) // 2
        if proved_length(model, start, mid) is not None:
            hi = mid
        else:
            lo = mid + 1
    return model.first_moves[lo - 1]


def proof(q: np.ndarray, model: Model, start: int, with_moves: bool = True) -> Proof:
    """Whether the flown moves prove the greedy path from ``start`` optimal on the flat table ``q``: the
    model proves its shortest known path shortest (:func:`proved_length`) and the greedy policy follows only
    such paths (:func:`greedy_follows`). ``with_moves``: also find when the model first proved it."""
    length = proved_length(model, start)
    if length is None or not greedy_follows(q, model, start, length):
        return Proof(False)
    return Proof(True, length, first_proof_moves(model, start) if with_moves else None)
