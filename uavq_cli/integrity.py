"""Checking a session's files against each other (``uavq check``) and rewriting its snapshot from the
journal alone (``uavq rebuild``), like ``git fsck`` and a reindex.

The journal is the session's whole history: replaying every line from the state ``init`` creates gives
the state the snapshot must hold at its offset, bit for bit. :func:`check_session` verifies every file
(config.json against its model and the hash recorded at init; state.json's seal; the Q-table's SHA-256;
every journal line's CRC and that each record follows on; the snapshot against the replay) and reports
what it found without changing anything. :func:`rebuild_session` writes the replayed state, under the
session's lock, as a new snapshot. Neither prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import SessionCorrupt, SessionNotFound, UavqError
from .session import (CONFIG_FILE, JOURNAL_FILE, STATE_FILE, Session, SessionLock, Snapshot, check_journal_covers,
                      decode_q_table, read_config_file, session_dir, validate_config)
from .storage import read_journal, read_json, sha256_hex, truncate_torn_tail

OK, NOTE, DAMAGED = "ok", "note", "damaged"

# what the replayed state and the snapshot must agree on (Session attribute = Snapshot field)
_COMPARED = ("episode", "k", "cell", "ep_return", "ep_flight_s", "vehicle", "episodes", "total_steps",
             "total_flight_s")


@dataclass
class Finding:
    """One thing ``check`` looked at: the file, ``ok`` / ``note`` (worth knowing, not damage) /
    ``damaged``, and a one-line detail."""

    file: str
    status: str
    detail: str


@dataclass
class CheckReport:
    session: str
    path: Path
    findings: list[Finding] = field(default_factory=list)
    journal_records: Optional[int] = None   # complete, checked lines
    snapshot_records: Optional[int] = None  # lines the snapshot covers, if it could be read

    @property
    def sound(self) -> bool:
        return not any(f.status == DAMAGED for f in self.findings)

    def add(self, file: str, status: str, detail: str) -> None:
        self.findings.append(Finding(file, status, detail))


class RebuildRefused(UavqError):
    """``rebuild`` would lose committed steps, or the journal it needs is damaged."""


@dataclass
class RebuildResult:
    session: str
    records: int                 # journal records replayed into the new snapshot
    generation: int
    q_file: str
    previous: str                # what was wrong with (or right about) the snapshot it replaced
    warnings: list[str]


def _directory(root: Path, name: str) -> Path:
    d = session_dir(root, name)
    if not d.is_dir():
        raise SessionNotFound(f"no session '{name}' in {d.parent} (create it with: uavq init {name})")
    return d


def _read_snapshot(directory: Path, grid) -> Snapshot:
    """state.json, structure and seal checked (SessionCorrupt otherwise)."""
    path = directory / STATE_FILE
    snap = Snapshot.from_json(read_json(path), path, grid.dims)
    if not grid.is_free(snap.cell):
        raise SessionCorrupt(f"{path}: current cell {tuple(snap.cell)} is not a free cell of the grid")
    if "/" in snap.q_file or snap.q_file.startswith("."):
        raise SessionCorrupt(f"{path}: q_file {snap.q_file!r} is not a file in the session")
    return snap


def _read_q(directory: Path, snap: Snapshot, grid) -> tuple[np.ndarray, bool]:
    """The Q-table the snapshot names and whether its checksum was recorded (SessionCorrupt if bad)."""
    path = directory / snap.q_file
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing (state.json names it as the Q-table)") from None
    levels = grid.levels if grid.dims == 3 else None
    return decode_q_table(path, raw, snap.q_sha256, grid.width, grid.height, levels), snap.q_sha256 is not None


def _disagreement(replayed: Session, snap: Snapshot, q: np.ndarray) -> Optional[str]:
    """The first field where the snapshot differs from the journal replayed to its offset, or None."""
    if tuple(replayed.rng_committed) != tuple(snap.rng):
        return "rng"
    for name in _COMPARED:
        mine, theirs = getattr(replayed, name), getattr(snap, name)
        if name == "cell":
            mine, theirs = tuple(mine), tuple(theirs)
        if mine != theirs:
            return name
    if not np.array_equal(replayed.q, q):
        x, y, a = (int(v) for v in np.argwhere(replayed.q != q)[0])
        return f"the Q-table (first at Q({x + 1},{y + 1}, action {a}))"
    return None


def check_session(root: Path, name: str) -> CheckReport:
    """Verify every file of the session; changes nothing and takes no lock (a trainer may be running)."""
    directory = _directory(root, name)
    report = CheckReport(name, directory)

    # config.json: its model, and the hash recorded at init
    config = raw = None
    try:
        raw, data = read_config_file(directory)
        config = validate_config(directory, data)
        report.add(CONFIG_FILE, OK, "valid")
    except SessionCorrupt as exc:
        report.add(CONFIG_FILE, DAMAGED, str(exc))
    if config is None:
        report.add(STATE_FILE, NOTE, "not checked: it can only be read against a valid config.json")
        return report
    grid = config.grid.to_grid()

    # the snapshot: state.json's seal, the Q-table's checksum
    snap = q = None
    try:
        snap = _read_snapshot(directory, grid)
        sealed = read_json(directory / STATE_FILE).get("state_sha256") is not None
        report.add(STATE_FILE, OK if sealed else NOTE,
                   "checksum verified" if sealed else "no checksum recorded (written by an older uavq; the next "
                                                      "snapshot records one)")
        report.snapshot_records = snap.journal_records
    except SessionCorrupt as exc:
        report.add(STATE_FILE, DAMAGED, f"{exc} (uavq rebuild {name} rewrites it from the journal)")
    for _ in range(2):  # a trainer replaced the snapshot between the two reads: read both again
        if snap is None or (directory / snap.q_file).exists():
            break
        try:
            snap = _read_snapshot(directory, grid)
        except SessionCorrupt:
            break
    if snap is not None:
        report.snapshot_records = snap.journal_records
        try:
            q, recorded = _read_q(directory, snap, grid)
            report.add(snap.q_file, OK if recorded else NOTE,
                       "checksum verified" if recorded else "no checksum recorded (written by an older uavq)")
        except SessionCorrupt as exc:
            report.add(snap.q_file, DAMAGED, f"{exc} (uavq rebuild {name} rewrites it from the journal)")
        if snap.config_sha256 is None:
            report.add(CONFIG_FILE, NOTE, "no hash recorded at init to compare with")
        elif snap.config_sha256 != sha256_hex(raw):
            report.add(CONFIG_FILE, NOTE, "differs from the file written at init (edited since): the journal "
                                          "was recorded under the original")

    # the journal: every line's CRC, every record following on, and the snapshot agreeing with the replay
    jpath = directory / JOURNAL_FILE
    try:
        tail = read_journal(jpath)
    except SessionCorrupt as exc:
        report.add(JOURNAL_FILE, DAMAGED, str(exc))
        return report
    report.journal_records = len(tail.records)
    replayed = Session.fresh(directory, name, config, snap.config_sha256 if snap else None)
    compare_at = snap.journal_records if snap is not None and q is not None else None
    if compare_at is not None:
        try:
            check_journal_covers(jpath, snap)
        except SessionCorrupt as exc:
            report.add(JOURNAL_FILE, DAMAGED, str(exc))
            compare_at = None
        else:
            if compare_at > len(tail.records):
                report.add(JOURNAL_FILE, DAMAGED, f"holds {len(tail.records)} records but state.json covers "
                                                  f"{compare_at}: committed lines were lost")
                compare_at = None
    try:
        for i, rec in enumerate(tail.records):
            if i == compare_at:
                _compare(report, replayed, snap, q)
            replayed._apply(rec, i + 1)
        if compare_at == len(tail.records):
            _compare(report, replayed, snap, q)
    except SessionCorrupt as exc:
        report.add(JOURNAL_FILE, DAMAGED, str(exc))
        return report
    detail = f"{len(tail.records)} records, every line's CRC verified and every record follows on"
    report.add(JOURNAL_FILE, OK, detail)
    if tail.torn is not None:
        report.add(JOURNAL_FILE, NOTE, f"ends in an incomplete line ({len(tail.torn)} bytes): the step in flight "
                                       f"when a trainer stopped, never committed; the next train-episode removes it")
    leftovers = sorted(p.name for p in directory.iterdir()  # (Q-table files only judged against a snapshot)
                       if (p.name.startswith(".") and ".tmp-" in p.name)
                       or (snap is not None and p.name.startswith("q-") and p.name.endswith(".npy")
                           and p.name != snap.q_file))
    if leftovers:
        report.add(", ".join(leftovers), NOTE, "left by an interrupted snapshot; the next trainer removes them")
    return report


def _compare(report: CheckReport, replayed: Session, snap: Snapshot, q: np.ndarray) -> None:
    where = _disagreement(replayed, snap, q)
    if where is None:
        report.add(STATE_FILE, OK, f"agrees with the journal replayed to its {snap.journal_records} records")
    else:
        report.add(STATE_FILE, DAMAGED, f"{where} differs from the journal replayed to its {snap.journal_records} "
                                        f"records (uavq rebuild {report.session} rewrites it from the journal)")


def rebuild_session(root: Path, name: str, force: bool = False) -> RebuildResult:
    """Replay the whole journal from the state ``init`` creates and write it as a new snapshot, under the
    lock. Refused (RebuildRefused) if the journal is damaged, or if a readable snapshot covers more
    records than the journal holds (those steps would be lost) unless ``force``."""
    directory = _directory(root, name)
    lock = SessionLock(directory, name)
    try:
        raw, data = read_config_file(directory)
        config = validate_config(directory, data)
        grid = config.grid.to_grid()
        old = None
        try:
            old = _read_snapshot(directory, grid)
            _read_q(directory, old, grid)
            previous = "the previous snapshot was sound"
        except SessionCorrupt as exc:
            previous = f"replaced a damaged snapshot ({exc})"
        jpath = directory / JOURNAL_FILE
        try:
            tail = read_journal(jpath)
        except SessionCorrupt as exc:
            raise RebuildRefused(f"{exc}; rebuild needs a sound journal, the whole history") from None
        if old is not None and old.journal_records > len(tail.records) and not force:
            raise RebuildRefused(f"{jpath}: holds {len(tail.records)} records but the snapshot covers "
                                 f"{old.journal_records}: rebuilding would lose the steps only the snapshot "
                                 f"still holds (--force rebuilds anyway)")
        config_sha = old.config_sha256 if old is not None else _recorded_config_sha(directory) or sha256_hex(raw)
        s = Session.fresh(directory, name, config, config_sha)
        try:
            for i, rec in enumerate(tail.records):
                s._apply(rec, i + 1)
        except SessionCorrupt as exc:
            raise RebuildRefused(f"{exc}; rebuild needs a sound journal, the whole history") from None
        warnings = []
        if tail.torn is not None:
            truncate_torn_tail(jpath, tail.end_offset)
            warnings.append(f"{jpath}: removed a torn last line ({len(tail.torn)} bytes, never committed)")
        # write it as a trainer's checkpoint would, one generation past any Q-table file on disk
        gens = [old.generation if old else 0] + [int(p.name[2:-4]) for p in directory.glob("q-*.npy")
                                                 if p.name[2:-4].isdigit()]
        s.writable, s.generation, s.snapshot_records = True, max(gens), -1
        s.journal_offset = tail.end_offset
        s.checkpoint()
        s._remove_leftovers()
        return RebuildResult(name, len(tail.records), s.generation, f"q-{s.generation:06d}.npy", previous, warnings)
    finally:
        lock.release()


def _recorded_config_sha(directory: Path) -> Optional[str]:
    """config_sha256 from a state.json too damaged to load, if that one field can still be read."""
    try:
        v = read_json(directory / STATE_FILE).get("config_sha256")
    except SessionCorrupt:
        return None
    return v if isinstance(v, str) else None
