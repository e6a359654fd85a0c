"""The Session: a session on disk, loaded — its folder, lock and journal, its commits and its snapshots. The
learning state it holds and its replay of the journal (load, check and rebuild use the same
:meth:`~.state.SessionState.replay`) are :class:`~.state.SessionState`'s."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

from ..config import config_trusted, trusted_config
from ..errors import SessionCorrupt, SessionMoved, SessionNotFound, StorageError
from ..learner import Learner, PlannedStep
from ..records import StepRecord
from ..storage import (Journal, atomic_write_json, atomic_write_npy, read_journal, read_journal_head,
                       read_json, sha256_hex, truncate_torn_tail)
from .layout import JOURNAL_FILE, STATE_FILE, _plural, read_config_file, session_dir, validate_config
from .lock import _HELD, SessionLock, _HeldInterrupt
from .snapshot import (_rng_from, check_config_seal, check_journal_covers, decode_q_table, initial_snapshot,
                       read_header, read_warm_model, verify_warm_start, warm_transition)
from .state import RESET_TYPE, SessionState

SNAPSHOT_EVERY = 1000  # steps; larger tables snapshot less often (see _snapshot_due)
SNAPSHOT_EVERY_PLANNING = 100  # a replayed step re-runs its planning: keep the replay short


class Session(SessionState):
    """A session on disk, loaded. Open with :func:`open_session` (read-only) or :func:`open_for_training`.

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
        self._group_from: int | None = None  # in a group (:meth:`group`): the steps committed at its start
        self._refused: StorageError | None = None  # a group's fsync failed: memory is past the disk, no more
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
            self.header = read_header(directory / JOURNAL_FILE)
            self.chained = self.header is not None
            # validated when written (state.json's hash says so) and, since the journal's header, the learning
            # settings that header sealed: a reader trusts no seal a trainer would not (config_trusted)
            trusted = not writable and config_trusted(data, file_sha, snap.get("config_sha256"), self.header)
            # (trusted_config is None for a file shaped unlike any this uavq writes: validation says why)
            self.config = (trusted and trusted_config(data)) or validate_config(directory, data)
            self.grid = self.config.grid.to_grid()
            self.learner = Learner.of(self.config, self.grid)  # the learning step: training and replay alike
            if not trusted:  # the file is not the one state.json sealed, or it is about to be trained with
                recorded = snap.get("config_sha256")
                check_config_seal(directory, raw, self.config, self.header,
                                  recorded if isinstance(recorded, str) else None)
            if writable:  # a trainer's snapshots build on the warm start: never on a damaged one
                verify_warm_start(directory, self.config)
            self._load(snap)
            if writable:  # the file as it is now is the one this trainer checked: its snapshots seal it
                self.config_sha256 = file_sha
                self._folder_id = self._identity(os.fstat(self.lock.dir_fd))
                self._remove_leftovers()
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
        if exc is getattr(self, "_refused", None):  # a group taken back: said once, already complete
            return exc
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
            self.make_live_rngs()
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

    @classmethod
    def fresh(cls, directory: Path, name: str, config, config_sha256: Optional[str]) -> "Session":
        """The session as ``init`` created it (Q₀ = 0, or a warm start's table and model; the seeded
        generator), from ``config`` and the warm-start files alone, no lock taken: the start from which
        uavq_cli.integrity replays the whole journal (check compares the snapshot against it; rebuild
        writes it, under the lock, as the new snapshot)."""
        self = cls.__new__(cls)
        self.path, self.name, self.writable = directory, name, False
        self.warnings, self.lock, self._dirty, self.journal, self._dist = [], None, False, None, None
        self._holds_sigint, self._group_from, self._refused = False, None, None
        self.config = config
        self.grid = config.grid.to_grid()
        self.header = read_header(directory / JOURNAL_FILE)
        self.chained = self.header is not None
        self._restore(*initial_snapshot(config, config_sha256, directory))
        self.learner = Learner.of(config, self.grid)
        if self.planner is not None:
            self.model = self._model_until(0)  # the warm start's model, if any
        else:  # the replay starts from warm-q.npy (read above); the model, unused here, must be sound too
            verify_warm_start(directory, config)
        return self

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

    # -- writing ----------------------------------------------------------------------------------
    def commit_step(self, record: StepRecord, planned: PlannedStep | None = None) -> None:
        """Make one step durable (journal append + fsync; in a team's :meth:`group`, the group's one fsync), then
        apply it in memory (:meth:`_commit_step`; with planning, ``planned`` from
        :meth:`uavq_cli.learner.Learner.plan_step` becomes the live Q-table). A disk error is a StorageError
        saying what is committed: the journal takes a refused line back out, and the session, marked dirty,
        writes no snapshot, so it stays exactly as it was."""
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
        def apply() -> None:
            if planned is not None:
                planned.committed = True
            self._advance(record, planned)

        self._append(record.to_json(), apply)

    def commit_return(self, record) -> None:
        """Make a team vehicle's move back toward its start durable (a :class:`~uavq_cli.records.ReturnRecord`),
        as a step is: journalled (inside a round's :meth:`group`, synced at its end), then the vehicle holds the
        cell it reached."""
        try:
            self._append(record.to_json(), lambda: self._advance_return(record))
        except StorageError as exc:
            raise self._storage_failure(exc) from None

    def commit_loss(self, record) -> None:
        """Journal that a team vehicle was lost (a :class:`~uavq_cli.records.LostRecord`): durable as a step
        is; it changes nothing learned or held."""
        try:
            self._append(record.to_json(), lambda: self.note_lost(record))
        except StorageError as exc:
            raise self._storage_failure(exc) from None

    def restart_episode(self, v: int = 0) -> None:
        """Start vehicle ``v``'s (0-based) episode in progress over (an outside agent's reset before the goal,
        :mod:`uavq_cli.env`, :mod:`uavq_cli.env_parallel`): one ``reset`` record, committed as a step is, a
        team's naming its vehicle. A vehicle alone is back at its start cell; a team's still holds its cell and
        flies back through the reservations (journalled ``return`` moves). Nothing at an episode's start, or
        between a round's moves (a reset lands between rounds)."""
        t = self.tracks[v]
        if t.k == 0:
            return
        assert not self.pending, "a reset between the moves of a round"
        rec = {"t": RESET_TYPE, "episode": t.episode}
        if len(self.tracks) > 1:
            rec["vehicle"] = v + 1
        try:
            self._append(rec, lambda: self._restart(t))
        except StorageError as exc:
            raise self._storage_failure(exc) from None

    @contextmanager
    def group(self):
        """Commit a team's round as one group: each record inside is appended and applied in memory as ever
        (its line, its CRC chain, in order), but the journal makes them durable with ONE fsync as the group
        ends, not one each; no snapshot is written inside (it would cover lines not yet on disk): one due
        is written after the fsync. Sound for a round because its records are only committed once all its
        moves have landed (docs/session-format.md, "A team's round, one fsync"): a SIGKILL loses none of
        the lines written (the kernel holds them), so at most the moves in flight, as before; a power cut
        at most the round being committed, a prefix of it, which the next load replays as the round's
        rest in flight. The group ends (its fsync) however the block is left; an fsync that fails takes
        every line of the group back out of the journal and leaves this session refusing to go on (memory
        holds records the disk does not): a StorageError saying what is committed, and the next open
        replays the journal as it is on disk. Nested, the inner group is the outer's."""
        assert self.journal is not None, "session opened read-only"
        if self._group_from is not None:
            yield
            return
        self._group_from = self.total_steps
        self.journal.begin_group()
        try:
            yield
        finally:
            steps_before, self._group_from = self._group_from, None
            with _HELD:  # (a Ctrl-C in the fsync: raised once the round is durable, or taken back)
                try:
                    self.journal.end_group("a round's records")
                except StorageError as exc:
                    self._dirty = True  # never snapshot what memory holds: the disk does not
                    lost = self.total_steps - steps_before
                    back = (f" (the round's {_plural(lost, 'learning step')} and its other records were taken back "
                            f"out: they were flown but are not known to be on disk, and will be flown again)")
                    self._refused = exc.with_committed(
                        f"{_plural(steps_before, 'step')} committed, the session is consistent on disk{back}; "
                        f"{exc.remedy} and run train-episode again")
                    raise self._refused from None
        if self._snapshot_due():
            self.checkpoint()

    def _append(self, obj: dict, apply) -> None:
        assert self.journal is not None, "session opened read-only"
        if self._refused is not None:  # a group's records were taken back: this session is past its disk
            raise self._refused
        self._check_folder()
        with _HELD:
            self._dirty = True
            offset = self.journal_offset + self.journal.append(obj)  # the journal only grows
            apply()
            self.journal_offset = offset
            self.journal_records += 1
            self.last_crc = self.journal.last_crc
            self._dirty = False
        if self._group_from is None and self._snapshot_due():  # (a group snapshots at its end, once synced)
            self.checkpoint()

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

    def write_rebuilt_snapshot(self, journal_offset: int, last_crc: Optional[int], generation_floor: int) -> None:
        """``rebuild``'s write, under the caller's lock: this session, replayed from :meth:`fresh` through the
        journal's ``journal_offset`` bytes (the chain's CRC there ``last_crc``), becomes the snapshot, written
        as a trainer's checkpoint would, one generation past ``generation_floor`` (every Q-table file on
        disk); then the leftovers go."""
        self.writable, self.generation, self.snapshot_records = True, generation_floor, -1
        self.journal_offset, self.last_crc = journal_offset, last_crc
        self.checkpoint()
        self._remove_leftovers()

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
