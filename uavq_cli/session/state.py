"""A session's learning state in memory, and how one step advances it: the Q-table, the generator, the
episode and step counters, the vehicle's state, the episode summaries, and the learner. :class:`SessionState`
is what a snapshot holds and what a journal replays to (:meth:`SessionState.replay`: a load, ``check`` and
``rebuild`` all replay through it); :class:`~.core.Session` adds the folder, the lock, the journal it
appends to and the snapshots it writes.
"""

from __future__ import annotations

from typing import Iterator, Optional

import numpy as np

from ..errors import SessionCorrupt
from ..grid import format_cell
from ..learner import Learner, PlannedStep, flat_cell
from ..qlearning import convergence, greedy_is_optimal
from ..records import EpisodeSummary, StepRecord
from ..storage import HEADER_TYPE, iter_journal, line_before, line_crc
from .layout import JOURNAL_FILE, STATE_FILE
from .snapshot import Snapshot, _rng_from


RESET_TYPE = "reset"  # a journal record: the episode in progress starts over from the start cell


class SessionState:
    """The in-memory state (see the module docstring). A subclass sets ``path``, ``grid``, ``learner``,
    ``chained`` and ``_dist`` before restoring a snapshot into it."""

    learner: Learner | None = None

    def _restore(self, snap: Snapshot, q: np.ndarray) -> None:
        """Set the in-memory state to what ``snap`` and its Q-table hold (the journal not yet replayed)."""
        self.q = np.array(q)  # writable copy
        self.generation = snap.generation
        self.config_sha256 = snap.config_sha256
        self.rng = _rng_from(snap.rng)
        self.rng_committed = tuple(snap.rng)
        self.episode, self.k, self.cell = snap.episode, snap.k, tuple(snap.cell)
        self.ep_return, self.ep_flight_s = snap.ep_return, snap.ep_flight_s
        self.vehicle = snap.vehicle
        self.episodes = snap.episodes
        self.total_steps, self.total_flight_s = snap.total_steps, snap.total_flight_s
        self.snapshot_records = snap.journal_records
        self.journal_records = snap.journal_records
        self.journal_offset = snap.journal_offset
        self.last_crc = int(snap.journal_last_crc32, 16) if snap.journal_last_crc32 else None

    @property
    def planner(self):
        """The learner's planner; None for the paper's algorithm."""
        return None if self.learner is None else self.learner.planner

    @property
    def model(self):
        """The model of the flown moves a session that plans keeps; None for the paper's algorithm."""
        return None if self.learner is None else self.learner.model

    @model.setter
    def model(self, model) -> None:
        self.learner.model = model

    def cell_index(self, cell) -> int:
        """The flattened cell index of :mod:`uavq_cli.planning` (the Q-table's cell axes in C order)."""
        return flat_cell(self.grid, cell)

    def _read_snapshot(self, data: dict) -> Snapshot:
        path = self.path / STATE_FILE
        snap = Snapshot.from_json(data, path, self.grid.dims)
        if not self.grid.is_free(snap.cell):
            raise SessionCorrupt(f"{path}: current cell {format_cell(snap.cell)} is not a free cell of the grid")
        if "/" in snap.q_file or snap.q_file.startswith("."):
            raise SessionCorrupt(f"{path}: q_file {snap.q_file!r} is not a file in the session")
        return snap

    def replay(self, rec: dict, line_no: int) -> None:
        """Replay one journal record (the ``line_no``-th) onto the in-memory state, checking it follows on:
        the load, ``check`` and ``rebuild`` all replay through here. The live generator is not replayed (the
        caller makes it from ``rng_committed`` after the last record)."""
        if rec.get("t") == RESET_TYPE:  # an outside agent's reset: the episode starts over from the start cell
            if rec.get("episode") != self.episode or self.k == 0:
                raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: a reset of episode "
                                     f"{rec.get('episode')} where the session is at step {self.k} of episode "
                                     f"{self.episode}: the journal does not follow on")
            self._restart()
            self.journal_records += 1
            return
        if rec.get("t") != "step":
            if rec.get("t") == HEADER_TYPE and line_no != 1:
                raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: a journal header where only the "
                                     f"first line may hold one")
            self.journal_records += 1
            return
        try:
            step = StepRecord.from_json(rec, trajectory=False)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: malformed step record ({exc!s})") from None
        if (step.episode, step.k, step.s) != (self.episode, self.k, self.cell):
            where = f"{self.path / JOURNAL_FILE} line {line_no}"
            raise SessionCorrupt(f"{where}: records episode {step.episode} step {step.k} at {step.s}, but the session "
                                 f"is at episode {self.episode} step {self.k} at {self.cell}: the journal does not "
                                 f"follow on")
        if (not (0 <= step.a < self.grid.n_actions) or not self.grid.is_free(step.s2)
                or self.grid.step(step.s, step.a) != step.s2):
            raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: action {step.a} from {step.s} cannot "
                                 f"lead to {step.s2}")
        self._advance(step, replaying=True)
        self.journal_records += 1

    def _advance(self, step: StepRecord, planned: PlannedStep | None = None, replaying: bool = False) -> None:
        """Apply a step to the in-memory state: its Q update (or the table ``planned`` computed before the
        commit), its planning again when ``replaying``, the generator (replaying: as the step left it),
        the episode's counters, and the episode's end at the goal."""
        s, a = step.s, step.a
        if planned is not None:  # committing a step planned before its commit
            self.q = planned.q
        else:
            # replaying: the recorded value, then the step's planning again, exactly as it ran
            self.learner.apply(self.q, s, a, step.s2, step.r, step.done, step.q, self.total_steps)
        # replaying: the generator as the step left it is rng_committed; :meth:`_load` makes it the live
        # generator once, after the last replayed step (building one per step would cost more than the step)
        self.rng_committed = step.rng
        self.k += 1
        self.ep_return += step.r
        self.ep_flight_s += step.flight_s
        self.total_steps += 1
        self.total_flight_s += step.flight_s
        self.vehicle = step.vehicle
        self.cell = step.s2
        if step.done:
            self.episodes.append(EpisodeSummary(self.episode, self.k, self.ep_return, self.ep_flight_s,
                                                bool(step.greedy_optimal)))
            self.episode += 1
            self._restart()

    def _restart(self) -> None:
        """The episode's counters back to its start, at the start cell."""
        self.k = 0
        self.cell = self.grid.start
        self.ep_return = 0.0
        self.ep_flight_s = 0.0

    def rewind_rng(self) -> None:
        """Put the generator back to the state of the last committed step (undo a failed move's draws)."""
        self.rng = _rng_from(self.rng_committed)

    def _snapshot(self, gen: int, q_file: str, q_sha256: Optional[str] = None) -> Snapshot:
        # one line read back from the journal (not the file): the next load checks it is still there
        if self.chained:  # the chain's CRC over every line the snapshot covers, as the trainer computed it
            last = None if self.last_crc is None else f"{self.last_crc:08x}"
        else:
            last = line_crc(line_before(self.path / JOURNAL_FILE, self.journal_offset)) if self.journal_offset else None
        return Snapshot(q_sha256=q_sha256, journal_last_crc32=last, generation=gen, q_file=q_file,
                        journal_offset=self.journal_offset, journal_records=self.journal_records, rng=self.rng_committed, episode=self.episode,
                        k=self.k, cell=self.cell, ep_return=self.ep_return, ep_flight_s=self.ep_flight_s,
                        vehicle=self.vehicle, episodes=self.episodes, total_steps=self.total_steps,
                        total_flight_s=self.total_flight_s, config_sha256=self.config_sha256)

    @property
    def distances(self) -> np.ndarray:
        if self._dist is None:
            self._dist = self.grid.distances_to_goal()
        return self._dist

    def proof(self, with_moves: bool = True):
        """For a session that plans, whether its flown moves prove the greedy path optimal
        (:func:`uavq_cli.planning.proof`, a Proof); None for the paper's algorithm, which keeps no model."""
        if self.model is None:
            return None
        from ..planning import proof

        return proof(self.q.reshape(-1, self.grid.n_actions), self.model, self.cell_index(self.grid.start),
                     with_moves)

    def greedy_optimal_now(self) -> bool:
        return greedy_is_optimal(self.q, self.grid, self.distances)

    def convergence(self) -> tuple[int | None, int | None]:
        return convergence([e.greedy_optimal for e in self.episodes])

    # -- the journal's history ----------------------------------------------------------------
    def verify_committed_journal(self) -> int:
        """Check the CRC chain of every committed journal line, the part the snapshot stands for included
        (a load reads only the tail after it), decoding nothing; the number of lines. Damage anywhere is
        SessionCorrupt naming the line. Costs a read of the journal: 0.2 s for the 81 MB of 100,000 steps."""
        from ..storage import verify_journal_crcs

        return verify_journal_crcs(self.path / JOURNAL_FILE, self.journal_offset, self.chained)

    def read_steps(self) -> Iterator[StepRecord]:
        """Every committed step, from the first (the session's full history)."""
        jpath = self.path / JOURNAL_FILE
        for i, rec in enumerate(iter_journal(jpath), 1):
            if rec.get("t") == "step":
                try:
                    yield StepRecord.from_json(rec)
                except (KeyError, TypeError, ValueError, IndexError) as exc:
                    raise SessionCorrupt(f"{jpath} line {i}: malformed step record ({exc!s})") from None
