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
from .session import (CONFIG_FILE, JOURNAL_FILE, STATE_FILE, WARM_MODEL_FILE, WARM_Q_FILE, Session, SessionLock,
                      Snapshot, read_warm_q, check_config_seal, check_journal_covers, decode_q_table, read_config_file,
                      read_header, read_warm_model, session_dir, validate_config)
from .storage import JournalScan, read_json, sha256_hex, truncate_torn_tail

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
    steps: Optional[int] = None             # committed steps, once the whole journal replayed

    @property
    def sound(self) -> bool:
        return not any(f.status == DAMAGED for f in self.findings)

    def add(self, file: str, status: str, detail: str) -> None:
        finding = Finding(file, status, detail)
        if finding not in self.findings:  # (a missing journal is found by two readers: said once)
            self.findings.append(finding)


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
    steps: int = 0               # committed steps in the new snapshot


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


def _disagreement(replayed: Session, snap: Snapshot, q: Optional[np.ndarray] = None) -> Optional[str]:
    """The first field where the snapshot differs from the journal replayed to its offset, or None (the
    Q-table too when ``q`` is given)."""
    if tuple(replayed.rng_committed) != tuple(snap.rng):
        return "rng"
    for name in _COMPARED:
        mine, theirs = getattr(replayed, name), getattr(snap, name)
        if name == "cell":
            mine, theirs = tuple(mine), tuple(theirs)
        if mine != theirs:
            return name
    if snap.team is not None or replayed.n_vehicles > 1:  # a team: every other vehicle's track, the round
        team = snap.team or {}
        if [t.to_json() for t in replayed.tracks[1:]] != team.get("tracks"):
            return "team.tracks"
        if (replayed.round, [list(m) for m in replayed.pending]) != (team.get("round"), team.get("plan")):
            return "team.round"
    if q is not None and not np.array_equal(replayed.q, q):
        *cell, a = (int(v) for v in np.argwhere(replayed.q != q)[0])  # (x, y) or (x, y, z), then the action
        return f"the Q-table (first at Q({','.join(str(v + 1) for v in cell)}, action {a}))"
    return None


def check_session(root: Path, name: str) -> CheckReport:
    """Verify every file of the session; changes nothing and takes no lock (a trainer may be running).
    Reads the journal once, a block at a time, replaying it as it goes: memory stays that of one block and
    the session's state, whatever the journal's length."""
    directory = _directory(root, name)
    report = CheckReport(name, directory)

    # config.json: its model
    config = raw = None
    try:
        raw, data = read_config_file(directory)
        config = validate_config(directory, data)
    except SessionCorrupt as exc:
        report.add(CONFIG_FILE, DAMAGED, str(exc))
    if config is None:
        report.add(STATE_FILE, NOTE, "not checked: it can only be read against a valid config.json")
        return report
    grid = config.grid.to_grid()
    jpath = directory / JOURNAL_FILE
    try:
        header = read_header(jpath)
    except SessionCorrupt as exc:
        report.add(JOURNAL_FILE, DAMAGED, str(exc))
        header = None
    chained = header is not None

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

    # what the replay starts from: the config it was recorded under, and a warm start's files
    inputs_ok = _check_inputs(report, directory, raw, config, header, snap)

    # the journal: every line's CRC (chained: each continues the one before), every record following on,
    # and the snapshot agreeing with the replay
    compare_at = snap.journal_records if snap is not None and q is not None and inputs_ok else None
    if snap is not None and (directory / JOURNAL_FILE).exists():
        try:
            check_journal_covers(jpath, snap, chained)
        except SessionCorrupt as exc:
            report.add(JOURNAL_FILE, DAMAGED, _covers_detail(exc, snap, chained))
            compare_at = None
    replayed = Session.fresh(directory, name, config, snap.config_sha256 if snap else None) if inputs_ok else None
    # (each step's samples checked too, not decoded: history and plot read them, so a line check calls sound
    # is one they read)
    scan = JournalScan(jpath, 0, 1, chained, 0 if chained else None, trajectory=False, check_samples=True)
    n = 0
    try:
        for rec in scan:
            if n == compare_at:
                _compare(report, replayed, snap, q)
            if replayed is not None:
                replayed.replay(rec, n + 1)
            n += 1
        if compare_at is not None and compare_at == n:
            _compare(report, replayed, snap, q)
    except SessionCorrupt as exc:
        report.journal_records = n
        report.add(JOURNAL_FILE, DAMAGED, str(exc))
        return report
    report.journal_records = n
    if compare_at is not None and compare_at > n:
        report.add(JOURNAL_FILE, DAMAGED, f"holds {n} records but state.json covers {compare_at}: committed lines "
                                          f"were lost")
    if replayed is not None:
        report.steps = replayed.total_steps
    chain = "each line's CRC verified in the chain of every line before it" if chained else \
        "every line's CRC verified (a journal from before the chain: each line checks only itself)"
    detail = f"{n} records, {chain}" + (", and every record follows on" if replayed is not None else "")
    report.add(JOURNAL_FILE, OK, detail)
    if scan.torn is not None:
        report.add(JOURNAL_FILE, NOTE, f"ends in an incomplete line ({len(scan.torn)} bytes): the step in flight "
                                       f"when a trainer stopped, never committed; the next train-episode removes it")
    leftovers = sorted(p.name for p in directory.iterdir()  # (Q-table files only judged against a snapshot)
                       if (p.name.startswith(".") and ".tmp-" in p.name)
                       or (snap is not None and p.name.startswith("q-") and p.name.endswith(".npy")
                           and p.name != snap.q_file))
    if leftovers:
        report.add(", ".join(leftovers), NOTE, "left by an interrupted snapshot; the next trainer removes them")
    return report


def _covers_detail(exc: SessionCorrupt, snap: Snapshot, chained: bool) -> str:
    """check_journal_covers' finding; in a chained journal a different CRC at the offset means some line the
    snapshot sealed was altered (its own check passing: the chain was recomputed), or the file replaced."""
    if chained and "is not the one state.json covers" in str(exc):
        return (f"{exc}: the chain over the first {snap.journal_records} lines is not the one state.json sealed, so "
                f"a line at or before line {snap.journal_records} was altered (its CRCs recomputed), or the journal "
                f"was replaced")
    return str(exc)


def _check_inputs(report: CheckReport, directory: Path, raw: bytes, config, header: Optional[dict],
                  snap: Optional[Snapshot]) -> bool:
    """config.json against the journal's header (or, before the header, state.json's hash of it), and a
    warm start's warm-q.npy and warm-model.json against config.json's hashes; findings added, True if
    the replay may start from them."""
    ok = True
    at = len(report.findings)
    if header is not None:
        try:
            check_config_seal(directory, raw, config, header, None)
        except SessionCorrupt as exc:
            report.add(CONFIG_FILE, DAMAGED, str(exc))
            ok = False
        else:
            if snap is not None and snap.config_sha256 != sha256_hex(raw):
                report.add(CONFIG_FILE, NOTE, "valid; its learning settings are those the journal was recorded "
                                              "under, its flight settings differ from those state.json sealed "
                                              "(edited by hand, or a uavq set a kill interrupted: the next "
                                              "train-episode, or the same uavq set again, seals them)")
            else:
                report.add(CONFIG_FILE, OK, "valid, and the configuration the journal was recorded under")
    elif snap is None or snap.config_sha256 is None:
        report.add(CONFIG_FILE, NOTE, "valid; no hash recorded to compare with (written by an older uavq)")
    else:
        try:
            check_config_seal(directory, raw, config, None, snap.config_sha256)
            report.add(CONFIG_FILE, OK, "valid, and the file state.json sealed")
        except SessionCorrupt as exc:
            report.add(CONFIG_FILE, DAMAGED, str(exc))
            ok = False
    report.findings.insert(0, report.findings.pop(at))  # config.json's finding first, where a reader looks
    ws = config.warm_start
    if ws is not None:
        g = config.grid
        try:
            read_warm_q(directory / WARM_Q_FILE, ws.q_sha256, g.width, g.height, g.levels)
            report.add(WARM_Q_FILE, OK, "checksum verified (config.json's warm_start)")
        except SessionCorrupt as exc:
            report.add(WARM_Q_FILE, DAMAGED, str(exc))
            ok = False
        try:
            read_warm_model(directory, ws)
            report.add(WARM_MODEL_FILE, OK if ws.model_sha256 else NOTE,
                       "checksum verified (config.json's warm_start)" if ws.model_sha256
                       else "no checksum recorded (written by an older uavq)")
        except SessionCorrupt as exc:
            report.add(WARM_MODEL_FILE, DAMAGED, str(exc))
            ok = False
    if not ok:
        report.add(STATE_FILE, NOTE, "not compared with the journal replayed: what the replay starts from is damaged")
    return ok


def _compare(report: CheckReport, replayed: Session, snap: Snapshot, q: np.ndarray) -> None:
    where = _disagreement(replayed, snap, q)
    if where is None:
        report.add(STATE_FILE, OK, f"agrees with the journal replayed to its {snap.journal_records} records")
    else:
        report.add(STATE_FILE, DAMAGED, f"{where} differs from the journal replayed to its {snap.journal_records} "
                                        f"records (uavq rebuild {report.session} rewrites it from the journal)")


def rebuild_session(root: Path, name: str, force: bool = False) -> RebuildResult:
    """Replay the whole journal from the state ``init`` creates and write it as a new snapshot, under the
    lock. Refused (RebuildRefused) if what the replay needs is damaged (the journal, config.json beyond its
    flight settings, a warm start's files), if a sound snapshot sealed journal lines that were altered
    since, or if a readable snapshot covers more records than the journal holds (those steps would be
    lost) unless ``force``."""
    directory = _directory(root, name)
    lock = SessionLock(directory, name)
    try:
        raw, data = read_config_file(directory)
        config = validate_config(directory, data)
        grid = config.grid.to_grid()
        jpath = directory / JOURNAL_FILE
        old = None
        try:
            old = _read_snapshot(directory, grid)
            _read_q(directory, old, grid)
            previous = "the previous snapshot was sound"
        except SessionCorrupt as exc:
            previous = f"replaced a damaged snapshot ({exc})"
        try:
            header = read_header(jpath)
            check_config_seal(directory, raw, config, header,
                              old.config_sha256 if old is not None else _recorded_config_sha(directory))
        except SessionCorrupt as exc:
            raise RebuildRefused(f"{exc}; rebuild writes a snapshot only from sound files") from None
        chained = header is not None
        if old is not None and not force:
            try:
                check_journal_covers(jpath, old, chained)
            except SessionCorrupt as exc:
                if "shorter" not in str(exc):  # (a journal that lost lines is refused below, with --force's way out)
                    raise RebuildRefused(f"{_covers_detail(exc, old, chained)}; rebuilding would adopt the altered "
                                         f"lines (--force rebuilds from the journal as it is)") from None
        config_sha = old.config_sha256 if old is not None else _recorded_config_sha(directory) or sha256_hex(raw)
        try:
            s = Session.fresh(directory, name, config, config_sha)
        except SessionCorrupt as exc:
            raise RebuildRefused(f"{exc}; rebuild writes a snapshot only from sound files") from None
        scan = JournalScan(jpath, 0, 1, chained, 0 if chained else None, trajectory=False)
        n, disagreed = 0, None
        try:
            for rec in scan:
                if old is not None and n == old.journal_records:
                    disagreed = _disagreement(s, old)
                s.replay(rec, n + 1)
                n += 1
        except SessionCorrupt as exc:
            raise RebuildRefused(f"{exc}; rebuild needs a sound journal, the whole history") from None
        if old is not None and old.journal_records > n and not force:
            raise RebuildRefused(f"{jpath}: holds {n} records but the snapshot covers {old.journal_records}: "
                                 f"rebuilding would lose the steps only the snapshot still holds (--force rebuilds "
                                 f"anyway)")
        if old is not None and n == old.journal_records:
            disagreed = _disagreement(s, old)
        if disagreed and previous == "the previous snapshot was sound":
            previous = f"replaced a snapshot whose {disagreed} disagreed with the journal"
        warnings = []
        if scan.torn is not None:
            truncate_torn_tail(jpath, scan.end_offset)
            warnings.append(f"{jpath}: removed a torn last line ({len(scan.torn)} bytes, never committed)")
        # write it as a trainer's checkpoint would, one generation past any Q-table file on disk
        gens = [old.generation if old else 0] + [int(p.name[2:-4]) for p in directory.glob("q-*.npy")
                                                 if p.name[2:-4].isdigit()]
        s.write_rebuilt_snapshot(scan.end_offset, scan.last_crc, max(gens))
        warnings += s.warnings  # the snapshot's own: a previous Q-table that could not be removed
        return RebuildResult(name, n, s.generation, f"q-{s.generation:06d}.npy", previous, warnings, s.total_steps)
    finally:
        lock.release()


def _recorded_config_sha(directory: Path) -> Optional[str]:
    """config_sha256 from a state.json too damaged to load, if that one field can still be read."""
    try:
        v = read_json(directory / STATE_FILE).get("config_sha256")
    except SessionCorrupt:
        return None
    return v if isinstance(v, str) else None
