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
from ..records import LOST_TYPE, RETURN_TYPE, EpisodeSummary, LostRecord, ReturnRecord, StepRecord, TeamTag
from ..storage import HEADER_TYPE, iter_journal, line_before, line_crc
from .layout import JOURNAL_FILE, STATE_FILE
from .snapshot import Snapshot, _rng_from, _rng_to, _track_of


RESET_TYPE = "reset"  # a journal record: the episode in progress starts over from the start cell


def _reset_tag(vehicle, where: str):
    """The vehicle a team's ``reset`` record names, as a TeamTag (its round unused), or SessionCorrupt."""
    if type(vehicle) is not int:
        raise SessionCorrupt(f"{where}: malformed reset record (vehicle {vehicle!r} is not a whole number)")
    return TeamTag(vehicle, 0)


class Track:
    """One vehicle's own part of the state: its start, its episode and step, the cell it holds, its episode's
    return and flight time, where the simulator left it, and its random stream (docs/teams.md). A one-vehicle
    session has one; the session's ``episode``, ``k``, ``cell``, ... are its first vehicle's."""

    __slots__ = ("start", "episode", "k", "cell", "ep_return", "ep_flight_s", "vehicle", "rng", "rng_committed")

    def __init__(self, start, episode: int, k: int, cell, ep_return: float, ep_flight_s: float, vehicle,
                 rng_committed):
        self.start, self.episode, self.k, self.cell = tuple(start), episode, k, tuple(cell)
        self.ep_return, self.ep_flight_s, self.vehicle = ep_return, ep_flight_s, vehicle
        self.rng_committed = tuple(rng_committed)
        self.rng = _rng_from(self.rng_committed)

    @property
    def returning(self) -> bool:
        """A team vehicle between episodes, still flying back to its start (a vehicle alone is put back there
        at once: it flies straight back, with nothing in its way)."""
        return self.k == 0 and self.cell != self.start

    def to_json(self) -> dict:
        return {"episode": self.episode, "k": self.k, "cell": list(self.cell), "ep_return": self.ep_return,
                "ep_flight_s": self.ep_flight_s, "vehicle": None if self.vehicle is None else self.vehicle.to_json(),
                "rng": list(self.rng_committed)}


def _of_first(name: str):
    """A session attribute that is its first vehicle's (:class:`Track`)."""
    def get(self):
        return getattr(self.tracks[0], name)

    def put(self, value):
        setattr(self.tracks[0], name, value)

    return property(get, put)


class SessionState:
    """The in-memory state (see the module docstring). A subclass sets ``path``, ``grid``, ``learner``,
    ``chained`` and ``_dist`` before restoring a snapshot into it."""

    learner: Learner | None = None
    episode = _of_first("episode")
    k = _of_first("k")
    cell = _of_first("cell")
    ep_return = _of_first("ep_return")
    ep_flight_s = _of_first("ep_flight_s")
    vehicle = _of_first("vehicle")
    rng = _of_first("rng")
    rng_committed = _of_first("rng_committed")

    @property
    def n_vehicles(self) -> int:
        return len(self.tracks)

    def team_tag(self, v: int, plan=()):
        """The tag a record of vehicle ``v`` (0-based) carries in this round: None in a one-vehicle session,
        whose records are as they always were."""
        return None if len(self.tracks) == 1 else TeamTag(v + 1, self.round + (0 if self.pending else 1), tuple(plan))

    def _restore(self, snap: Snapshot, q: np.ndarray) -> None:
        """Set the in-memory state to what ``snap`` and its Q-table hold (the journal not yet replayed)."""
        from ..team import vehicle_starts

        self.q = np.array(q)  # writable copy
        self.generation = snap.generation
        self.config_sha256 = snap.config_sha256
        starts = vehicle_starts(self.config)
        self.tracks = [Track(starts[0], snap.episode, snap.k, snap.cell, snap.ep_return, snap.ep_flight_s,
                             snap.vehicle, snap.rng)]
        team = snap.team or {}
        if len(starts) > 1:
            rows = team.get("tracks") or [None] * (len(starts) - 1)
            if len(rows) != len(starts) - 1:
                raise SessionCorrupt(f"{self.path / STATE_FILE}: holds {len(rows) + 1} vehicles, the config "
                                     f"{len(starts)}")
            for v, (start, row) in enumerate(zip(starts[1:], rows), 1):
                self.tracks.append(_track_of(start, row, self.config.learning.seed, v,
                                             lambda what: SessionCorrupt(f"{self.path / STATE_FILE}: team.tracks"
                                                                         f"[{v - 1}]: {what}")))
        self.round = int(team.get("round", 0))
        self.pending = [tuple(m) for m in team.get("plan", ())]
        #: vehicle number → its latest ``lost`` record (as journalled), until it commits a move again
        self.lost = {int(v): rec for v, rec in (team.get("lost") or {}).items()}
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
        if rec.get("t") == RESET_TYPE:  # an outside agent's reset: the episode starts over
            where = f"{self.path / JOURNAL_FILE} line {line_no}"
            vehicle = rec.get("vehicle")
            tag = None if vehicle is None else _reset_tag(vehicle, where)
            track = self._track_of(tag, where)
            if rec.get("episode") != track.episode or track.k == 0 or self.pending:
                who = "session" if tag is None else f"vehicle {tag.vehicle}"
                raise SessionCorrupt(f"{where}: a reset of episode {rec.get('episode')} where the {who} is at step "
                                     f"{track.k} of episode {track.episode}"
                                     f"{' mid-round' if self.pending else ''}: the journal does not follow on")
            self._restart(track)
            self.journal_records += 1
            return
        if rec.get("t") == RETURN_TYPE:  # a team vehicle's move back to its start
            self._replay_return(rec, f"{self.path / JOURNAL_FILE} line {line_no}")
            return
        if rec.get("t") == LOST_TYPE:  # a team vehicle lost in flight: nothing learned or held changes
            try:
                lost = LostRecord.from_json(rec)
            except (KeyError, TypeError, ValueError) as exc:
                raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: malformed lost record ({exc!s})") from None
            where = f"{self.path / JOURNAL_FILE} line {line_no}"
            track = self._track_of(TeamTag(lost.vehicle, lost.round), where)
            if lost.s != track.cell:
                raise SessionCorrupt(f"{where}: vehicle {lost.vehicle} lost on its way from {lost.s}, but it holds "
                                     f"{track.cell}: the journal does not follow on")
            self.note_lost(lost)
            self.journal_records += 1
            return
        if rec.get("t") != "step":
            if rec.get("t") == HEADER_TYPE and line_no != 1:
                raise SessionCorrupt(f"{self.path / JOURNAL_FILE} line {line_no}: a journal header where only the "
                                     f"first line may hold one")
            self.journal_records += 1
            return
        where = f"{self.path / JOURNAL_FILE} line {line_no}"
        try:
            step = StepRecord.from_json(rec, trajectory=False)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SessionCorrupt(f"{where}: malformed step record ({exc!s})") from None
        track = self._track_of(step.team, where)
        if (step.episode, step.k, step.s) != (track.episode, track.k, track.cell) or track.returning:
            who = "" if step.team is None else f"vehicle {step.team.vehicle} "
            raise SessionCorrupt(f"{where}: records {who}episode {step.episode} step {step.k} at {step.s}, but the "
                                 f"{'vehicle' if who else 'session'} is at episode {track.episode} step {track.k} at "
                                 f"{track.cell}{' flying back to its start' if track.returning else ''}: the journal "
                                 f"does not follow on")
        if (not (0 <= step.a < self.grid.n_actions) or not self.grid.is_free(step.s2)
                or self.grid.step(step.s, step.a) != step.s2):
            raise SessionCorrupt(f"{where}: action {step.a} from {step.s} cannot lead to {step.s2}")
        self._check_round(step.team, step.a, where)
        self._advance(step, replaying=True)
        self.journal_records += 1

    def _track_of(self, tag, where: str) -> Track:
        """The vehicle a record is of: a team's names its vehicle, a one-vehicle session's names none."""
        if (tag is None) != (len(self.tracks) == 1) or (tag is not None and not 1 <= tag.vehicle <= len(self.tracks)):
            said = "no vehicle" if tag is None else f"vehicle {tag.vehicle}"
            raise SessionCorrupt(f"{where}: a record of {said} in a session of {len(self.tracks)} vehicle"
                                 f"{'s' if len(self.tracks) > 1 else ''}: the journal is not this session's")
        return self.tracks[0 if tag is None else tag.vehicle - 1]

    def _check_round(self, tag, a: int, where: str) -> None:
        """A team record follows on the rounds: the next of its round's planned moves, or the first of the next
        round once the last round's have all landed."""
        if tag is None:
            return
        if (tag.vehicle, a) in self.pending and tag.round == self.round and not tag.plan:
            return
        if not self.pending and tag.round == self.round + 1:
            return
        raise SessionCorrupt(f"{where}: vehicle {tag.vehicle}'s move in round {tag.round} where the session is in "
                             f"round {self.round} with {len(self.pending)} moves still to land: the journal does not "
                             f"follow on")

    def _follow_round(self, tag, a: int) -> None:
        """Advance the rounds past a team record (checked by :meth:`_check_round` when replayed)."""
        if tag is None:
            return
        if tag.round == self.round and (tag.vehicle, a) in self.pending:
            self.pending.remove((tag.vehicle, a))
        else:
            self.round, self.pending = tag.round, list(tag.plan)

    def _replay_return(self, rec: dict, where: str) -> None:
        try:
            ret = ReturnRecord.from_json(rec)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SessionCorrupt(f"{where}: malformed return record ({exc!s})") from None
        track = self._track_of(ret.team, where)
        if (not track.returning or ret.s != track.cell or not (0 <= ret.a < self.grid.n_actions)
                or not self.grid.is_free(ret.s2) or self.grid.step(ret.s, ret.a) != ret.s2):
            raise SessionCorrupt(f"{where}: vehicle {ret.team.vehicle}'s flight back from {ret.s} to {ret.s2} does "
                                 f"not follow on (it is at {track.cell}, episode {track.episode} step {track.k})")
        self._check_round(ret.team, ret.a, where)
        self._advance_return(ret)
        self.journal_records += 1

    def note_lost(self, lost: LostRecord) -> None:
        """A team vehicle's ``lost`` record, kept for ``status`` until the vehicle commits a move again."""
        rec = lost.to_json()
        del rec["t"]
        self.lost[lost.vehicle] = rec

    def _advance_return(self, ret) -> None:
        """Apply a team vehicle's move back toward its start: it holds the cell it reached."""
        self.lost.pop(ret.team.vehicle, None)
        self._follow_round(ret.team, ret.a)
        track = self.tracks[ret.team.vehicle - 1]
        track.cell, track.vehicle = ret.s2, ret.vehicle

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
        self._follow_round(step.team, a)
        if step.team is not None and self.lost:
            self.lost.pop(step.team.vehicle, None)
        t = self.tracks[0 if step.team is None else step.team.vehicle - 1]
        # replaying: the generator as the step left it is rng_committed; :meth:`_load` makes it the live
        # generator once, after the last replayed step (building one per step would cost more than the step)
        t.rng_committed = step.rng
        t.k += 1
        t.ep_return += step.r
        t.ep_flight_s += step.flight_s
        self.total_steps += 1
        self.total_flight_s += step.flight_s
        t.vehicle = step.vehicle
        t.cell = step.s2
        if step.done:
            self.episodes.append(EpisodeSummary(t.episode, t.k, t.ep_return, t.ep_flight_s,
                                                bool(step.greedy_optimal),
                                                None if step.team is None else step.team.vehicle))
            t.episode += 1
            self._restart(t)

    def _restart(self, track: Track | None = None) -> None:
        """The episode's counters back to its start. A vehicle alone is back at its start cell (it flies straight
        back, as a reposition); a team's vehicle still holds the goal, and flies back through the team's
        reservations, each move a journalled ``return`` (docs/teams.md)."""
        t = self.tracks[0] if track is None else track
        t.k = 0
        if len(self.tracks) == 1:
            t.cell = t.start
        t.ep_return = 0.0
        t.ep_flight_s = 0.0

    def make_live_rngs(self) -> None:
        """Every vehicle's live generator from the state its last committed step left (after a replay)."""
        for t in self.tracks:
            t.rng = _rng_from(t.rng_committed)

    def rewind_rng(self, v: int = 0) -> None:
        """Put vehicle ``v``'s generator back to the state of its last committed step (undo a failed move's
        draws, or a team vehicle's that waits)."""
        t = self.tracks[v]
        _rng_to(t.rng, t.rng_committed)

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
                        total_flight_s=self.total_flight_s, config_sha256=self.config_sha256,
                        team=None if len(self.tracks) == 1 else {
                            "round": self.round, "plan": [list(m) for m in self.pending],
                            "tracks": [t.to_json() for t in self.tracks[1:]],
                            **({"lost": {str(v): rec for v, rec in sorted(self.lost.items())}} if self.lost else {})})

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
