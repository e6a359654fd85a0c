"""The Session: a loaded session's state, its replay of the journal (load, check and rebuild use the same
:meth:`Session.replay`), its commits and its snapshots."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..config import trusted_config
from ..errors import SessionCorrupt, SessionMoved, SessionNotFound, StorageError
from ..grid import format_cell
from ..qlearning import convergence, greedy_is_optimal
from ..records import EpisodeSummary, StepRecord
from ..storage import (HEADER_TYPE, Journal, atomic_write_json, atomic_write_npy, iter_journal, line_before,
                       line_crc, read_journal, read_journal_head, read_json, sha256_hex, truncate_torn_tail)
from .layout import JOURNAL_FILE, STATE_FILE, _plural, read_config_file, session_dir, validate_config
from .lock import _HELD, SessionLock, _HeldInterrupt
from ..learner import Learner, PlannedStep, flat_cell
from .snapshot import (Snapshot, _rng_from, check_config_seal, check_journal_covers, decode_q_table,
                       initial_snapshot, read_header, read_warm_model, warm_transition)

SNAPSHOT_EVERY = 1000  # steps; larger tables snapshot less often (see _snapshot_due)
SNAPSHOT_EVERY_PLANNING = 100  # a replayed step re-runs its planning: keep the replay short


class Session:
    """A session's state in memory. Open with :func:`open_session` (read-only) or :func:`open_for_training`.

    ``config`` is its SessionConfig: validated, or, for a read-only open of a config.json unchanged since
    it was validated (its SHA-256 is state.json's ``config_sha256``), built without validating again."""

    def __init__(self, directory: Path, name: str, writable: bool):
        self.path = directory
        self.name = name
        self.writable = writable
        self.warnings: list[str] = []
        self.lock: SessionLock | None = None
        self._holds_sigint = False
        self._dirty = False
        self.journal: Journal | None = None
        self._dist = None
        self.learner: Learner | None = None
        if not directory.is_dir():
            raise SessionNotFound(f"no session '{name}' in {directory.parent} (create it with: uavq init {name})")
        try:
            if writable:
                self.lock = SessionLock(directory, name)
                self._holds_sigint = _HeldInterrupt.acquire()
            raw, data = read_config_file(directory)
            snap = self._read_snapshot_file()
            file_sha = sha256_hex(raw)
            trusted = not writable and snap.get("config_sha256") == file_sha  # validated when written
            # (trusted_config is None for a file shaped unlike any this uavq writes: validation says why)
            self.config = (trusted and trusted_config(data)) or validate_config(directory, data)
            self.grid = self.config.grid.to_grid()
            self.learner = Learner.of(self.config, self.grid)  # the learning step: training and replay alike
            self.header = read_header(directory / JOURNAL_FILE)
            self.chained = self.header is not None
            if not trusted:  # the file is not the one state.json sealed, or it is about to be trained with
                recorded = snap.get("config_sha256")
                check_config_seal(directory, raw, self.config, self.header,
                                  recorded if isinstance(recorded, str) else None)
            self._load(snap)
            if writable:  # the file as it is now is the one this trainer checked: its snapshots seal it
                self.config_sha256 = file_sha
                self._folder_id = self._identity(os.fstat(self.lock.dir_fd))
            if writable:
                self._remove_leftovers()
            if writable:
                if self.lock.pid_error is not None:  # before any move is flown: nothing could be journalled
                    raise StorageError(self.lock.path, "writing the trainer's pid", self.lock.pid_error)
                self.journal = self._open_journal()
        except StorageError as exc:
            self.close()
            raise self._storage_failure(exc) if not exc.committed else exc from None
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _identity(st: os.stat_result) -> tuple[int, int]:
        return st.st_dev, st.st_ino

    def _check_folder(self) -> None:
        """The folder at the session's path is still the one this trainer opened and locked: a folder moved
        away (``mv s s-moved``) and another put at its path (``cp -a s-moved s``) while training would
        otherwise get this trainer's snapshots and a second trainer (which locks the copy) beside it."""
        try:
            here = self._identity(os.stat(self.path))
        except OSError:
            here = None
        if here != self._folder_id:
            try:
                now = os.readlink(f"/proc/self/fd/{self.lock.dir_fd}")
            except OSError:
                now = None
            where = f" (now {now})" if now and now != str(self.path) else ""
            raise SessionMoved(f"{self.path}: no longer the session folder this trainer opened, which was moved or "
                               f"replaced while training; stopped, writing nothing more — its "
                               f"{_plural(self.total_steps, 'committed step')} are in the folder it opened{where}")

    def _open_journal(self) -> Journal:
        try:
            return Journal(self.path / JOURNAL_FILE, self.chained, self.last_crc)
        except OSError as exc:
            raise StorageError(self.path / JOURNAL_FILE, "opening for appending", exc) from None

    def _storage_failure(self, exc: StorageError, in_flight: Optional[StepRecord] = None) -> StorageError:
        """``exc`` completed with what is committed and what to do: the one line a disk error gives."""
        if not hasattr(self, "total_steps"):  # failed before the session was loaded
            return exc.with_committed(f"nothing was written, the session is as the last run left it; {exc.remedy} "
                                      f"and run train-episode again")
        lost = ""
        if in_flight is not None:  # the journal refused the step: it was flown, but it is not committed
            step = f"step {in_flight.k} of episode {in_flight.episode}"
            exc = StorageError(exc.path, exc.operation.replace("a line", step), exc.cause)
            lost = f" (the move of {step} was flown but not committed: it will be flown again)"
        return exc.with_committed(f"{_plural(self.total_steps, 'step')} committed, the session is consistent{lost}; "
                                  f"{exc.remedy} and run train-episode again")

    # -- loading ----------------------------------------------------------------------------------
    def _read_snapshot_file(self) -> dict:
        return read_json(self.path / STATE_FILE)

    def _load(self, first: dict) -> None:
        for attempt in range(3):
            snap = self._read_snapshot(first if attempt == 0 else self._read_snapshot_file())
            q_path = self.path / snap.q_file
            try:
                raw = q_path.read_bytes()
            except FileNotFoundError:
                if not self.writable and attempt < 2:
                    continue  # a trainer replaced the snapshot between our two reads: read again
                raise SessionCorrupt(f"{q_path}: missing (state.json names it as the Q-table)") from None
            except OSError as exc:
                raise SessionCorrupt(f"{q_path}: cannot be read ({exc.strerror})") from None
            break
        q = decode_q_table(q_path, raw, snap.q_sha256, self.grid.width, self.grid.height, self.config.grid.levels)
        self._restore(snap, q)
        jpath = self.path / JOURNAL_FILE
        check_journal_covers(jpath, snap, self.chained)
        if self.planner is not None:
            self.model = self._model_until(snap.journal_offset)
        sealed = snap.journal_last_crc32
        tail = read_journal(jpath, snap.journal_offset, snap.journal_records + 1, self.chained,
                            int(sealed, 16) if self.chained and sealed else None, trajectory=False)
        for i, rec in enumerate(tail.records):
            self.replay(rec, tail.first_line_no + i)
        if tail.records:
            self.rng = _rng_from(self.rng_committed)
        self.journal_offset = tail.end_offset
        self.last_crc = tail.last_crc
        if tail.torn is not None:
            if self.writable:
                truncate_torn_tail(jpath, tail.end_offset)
                self.warnings.append(f"{jpath}: recovered from a torn last line ({len(tail.torn)} bytes, a crash "
                                     f"mid-write); the step it held was not committed and will be flown again")
            else:
                self.warnings.append(f"{jpath}: ends in an incomplete line (a trainer is writing, or crashed); "
                                     f"ignored")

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

    @classmethod
    def fresh(cls, directory: Path, name: str, config, config_sha256: Optional[str]) -> "Session":
        """The session as ``init`` created it (Q₀ = 0, or a warm start's table and model; the seeded
        generator), from ``config`` and the warm-start files alone, no lock taken: the start from which
        uavq_cli.integrity replays the whole journal (check compares the snapshot against it; rebuild
        writes it, under the lock, as the new snapshot)."""
        self = cls.__new__(cls)
        self.path, self.name, self.writable = directory, name, False
        self.warnings, self.lock, self._dirty, self.journal, self._dist = [], None, False, None, None
        self._holds_sigint = False
        self.config = config
        self.grid = config.grid.to_grid()
        self.header = read_header(directory / JOURNAL_FILE)
        self.chained = self.header is not None
        self._restore(*initial_snapshot(config, config_sha256, directory))
        self.learner = Learner.of(config, self.grid)
        if self.planner is not None:
            self.model = self._model_until(0)  # the warm start's model, if any
        return self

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

    def _model_until(self, offset: int):
        """The model from ``warm-model.json`` and the journal's first ``offset`` bytes (the steps the
        snapshot covers; their planning is already in its Q-table)."""
        from ..planning import Model

        model = Model(self.grid.n_cells, self.grid.n_actions)
        for t in read_warm_model(self.path, self.config.warm_start):
            c, a, r, c2, done = warm_transition(t)
            model.add(self.cell_index(c), a, self.cell_index(c2), r, done)
        jpath = self.path / JOURNAL_FILE
        moves = 0
        for i, rec in enumerate(read_journal_head(jpath, offset, self.chained) if offset else [], 1):
            if rec.get("t") != "step":
                continue
            step = _step_of(rec, f"{jpath} line {i}")
            moves += 1
            model.add(self.cell_index(step.s), step.a, self.cell_index(step.s2), step.r, step.done, moves)
        return model

    def _remove_leftovers(self) -> None:
        """Under the lock: temp files of a writer killed mid-snapshot, and Q-tables no snapshot names."""
        current = f"q-{self.generation:06d}.npy"
        for p in self.path.iterdir():
            n = p.name
            if (n.startswith(".") and ".tmp-" in n) or (n.startswith("q-") and n.endswith(".npy") and n != current):
                try:
                    p.unlink()
                except OSError:
                    pass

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
            self.k = 0
            self.cell = self.grid.start
            self.ep_return = 0.0
            self.ep_flight_s = 0.0

    # -- writing ----------------------------------------------------------------------------------
    def commit_step(self, record: StepRecord, planned: PlannedStep | None = None) -> None:
        """Make one step durable (journal append + fsync), then apply it in memory (:meth:`_commit_step`;
        with planning, ``planned`` from :meth:`uavq_cli.learner.Learner.plan_step` becomes the live Q-table). A disk error is a
        StorageError saying what is committed: the journal takes a refused line back out, and the
        session, marked dirty, writes no snapshot, so it stays exactly as it was."""
        try:
            self._commit_step(record, planned)
        except StorageError as exc:
            raise self._storage_failure(exc, record if exc.path == self.path / JOURNAL_FILE else None) from None

    def _commit_step(self, record: StepRecord, planned: PlannedStep | None = None) -> None:
        """Make one step durable (journal append + fsync), then apply it in memory.

        SIGINT is held off (:class:`_HeldInterrupt`) for the few microseconds between the two, so Ctrl-C lands before the append
        (the step is not committed) or after the apply (it is), never between. Should anything else fail
        in between, the session is marked dirty and refuses to snapshot: the journal, which already holds
        the step, is the truth, and the next load replays it."""
        assert self.journal is not None, "session opened read-only"
        self._check_folder()
        with _HELD:
            self._dirty = True
            offset = self.journal_offset + self.journal.append(record.to_json())  # the journal only grows
            if planned is not None:
                planned.committed = True
            self._advance(record, planned)
            self.journal_offset = offset
            self.journal_records += 1
            self.last_crc = self.journal.last_crc
            self._dirty = False
        if self._snapshot_due():
            self.checkpoint()

    def rewind_rng(self) -> None:
        """Put the generator back to the state of the last committed step (undo a failed move's draws)."""
        self.rng = _rng_from(self.rng_committed)

    def _snapshot_due(self) -> bool:
        # a snapshot costs O(table); replaying the journal costs O(records since). Snapshot once the
        # replay would cost more than the write, so a step's amortised cost is independent of table size.
        if self.planner is not None:
            return self.journal_records - self.snapshot_records >= SNAPSHOT_EVERY_PLANNING
        return self.journal_records - self.snapshot_records >= max(SNAPSHOT_EVERY, self.q.size // 64)

    def checkpoint(self) -> None:
        """Write a snapshot of the committed state (atomic) and drop the previous Q-table file. A disk
        error is a StorageError saying what is committed: the previous snapshot and the journal still are."""
        try:
            self._checkpoint()
        except StorageError as exc:
            raise self._storage_failure(exc) from None

    def _checkpoint(self) -> None:
        assert self.writable
        if self._dirty or self.journal_records == self.snapshot_records:
            return
        if self.lock is not None:
            self._check_folder()
        gen = self.generation + 1
        q_file = f"q-{gen:06d}.npy"
        q_sha = atomic_write_npy(self.path / q_file, self.q)
        atomic_write_json(self.path / STATE_FILE, self._snapshot(gen, q_file, q_sha).to_json())
        old = self.path / f"q-{self.generation:06d}.npy"
        self.generation = gen
        self.snapshot_records = self.journal_records
        if old.name != q_file:
            try:
                old.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:  # the new snapshot is committed: a leftover to report, not a failure
                self.warnings.append(f"{old}: removing the previous Q-table failed ({exc.strerror or exc}); the new "
                                     f"snapshot ({q_file}) is committed, and the next trainer removes the leftover")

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

    def write_rebuilt_snapshot(self, journal_offset: int, last_crc: Optional[int], generation_floor: int) -> None:
        """``rebuild``'s write, under the caller's lock: this session, replayed from :meth:`fresh` through the
        journal's ``journal_offset`` bytes (the chain's CRC there ``last_crc``), becomes the snapshot, written
        as a trainer's checkpoint would, one generation past ``generation_floor`` (every Q-table file on
        disk); then the leftovers go."""
        self.writable, self.generation, self.snapshot_records = True, generation_floor, -1
        self.journal_offset, self.last_crc = journal_offset, last_crc
        self.checkpoint()
        self._remove_leftovers()

    def verify_committed_journal(self) -> int:
        """Check the CRC chain of every committed journal line, the part the snapshot stands for included
        (a load reads only the tail after it), decoding nothing; the number of lines. Damage anywhere is
        SessionCorrupt naming the line. Costs a read of the journal: 0.2 s for the 81 MB of 100,000 steps."""
        from ..storage import verify_journal_crcs

        return verify_journal_crcs(self.path / JOURNAL_FILE, self.journal_offset, self.chained)

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()
            self.journal = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None
        if self._holds_sigint:
            self._holds_sigint = False
            _HeldInterrupt.release()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading ----------------------------------------------------------------------------------
    def read_steps(self) -> Iterator[StepRecord]:
        """Every committed step, from the first (the session's full history)."""
        jpath = self.path / JOURNAL_FILE
        for i, rec in enumerate(iter_journal(jpath), 1):
            if rec.get("t") == "step":
                try:
                    yield StepRecord.from_json(rec)
                except (KeyError, TypeError, ValueError, IndexError) as exc:
                    raise SessionCorrupt(f"{jpath} line {i}: malformed step record ({exc!s})") from None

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


def _step_of(rec: dict, where: str) -> StepRecord:
    """A journal object → its StepRecord, or SessionCorrupt naming ``where``."""
    try:
        return StepRecord.from_json(rec)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise SessionCorrupt(f"{where}: malformed step record ({exc!s})") from None


def open_session(root: Path, name: str) -> Session:
    """Load a session read-only (no lock): for status, show-q, plot."""
    return Session(session_dir(root, name), name, writable=False)


def open_for_training(root: Path, name: str) -> Session:
    """Load a session and take its lock (SessionLocked if another live process has it)."""
    return Session(session_dir(root, name), name, writable=True)
