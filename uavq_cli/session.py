"""A training session on disk: everything needed to continue learning after any interruption.

``sessions/NAME/`` holds

- ``config.json``: the SessionConfig (schema-versioned), written once at init;
- ``state.json`` + ``q-<generation>.npy``: the latest snapshot (atomic), naming the journal byte offset
  and record count it covers;
- ``journal.jsonl``: one self-checking line per committed step, appended and fsynced before the step
  counts (the write-ahead log, and the full history);
- ``lock``: flock'd by the one process allowed to train the session;
- ``warm-model.json``: only in a session started with ``uavq init --from-session``: the model copied from
  the other session (its tried transitions), written once at init.

A session with planning (``config.planning.mode`` other than ``none``) derives its model of the room from
``warm-model.json`` and the journal on every load, and re-runs each replayed step's planning: planning is
deterministic (:mod:`uavq_cli.planning`), so the replay rebuilds the Q-table bit for bit.

Loading reads the snapshot and replays the journal past it, so a step's cost never depends on the size
of the Q-table and an interruption loses at most the step in flight. docs/session-format.md documents it.
"""

from __future__ import annotations

import errno
import fcntl
import io
import json
import os
import re
import shutil
import signal
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from .config import SCHEMA_VERSION, SessionConfig, first_error, learning_digest, trusted_config
from .errors import (InvalidName, SessionCorrupt, SessionExists, SessionLocked, SessionMoved, SessionNotFound,
                     StorageError)
from .grid import format_cell
from .qlearning import convergence, greedy_is_optimal, new_q_table
from .records import EpisodeSummary, StepRecord, VehicleState
from .storage import (HEADER_TYPE, Journal, atomic_write_bytes, atomic_write_json, atomic_write_npy, encode_record,
                      fsync_dir, header_record, iter_journal, json_bytes, line_before, line_crc, npy_bytes,
                      read_file, read_journal, read_journal_head, read_json, sha256_hex, truncate_torn_tail)

CONFIG_FILE = "config.json"
STATE_FILE = "state.json"
JOURNAL_FILE = "journal.jsonl"
LOCK_FILE = "lock"
WARM_MODEL_FILE = "warm-model.json"
WARM_Q_FILE = "warm-q.npy"  # a warm start's initial Q-table: where replaying the journal starts
SNAPSHOT_EVERY = 1000  # steps; larger tables snapshot less often (see _snapshot_due)
SNAPSHOT_EVERY_PLANNING = 100  # a replayed step re-runs its planning: keep the replay short


@dataclass
class Snapshot:
    """The contents of state.json. Checked by hand rather than by a pydantic model: it is read by every
    command, and building models costs more start-up than ``uavq status`` may spend."""

    generation: int
    q_file: str
    journal_offset: int
    journal_records: int
    rng: tuple[int, int]
    episode: int
    k: int
    cell: tuple[int, int]
    ep_return: float
    ep_flight_s: float
    vehicle: Optional[VehicleState]
    episodes: list[EpisodeSummary]
    total_steps: int
    total_flight_s: float
    config_sha256: Optional[str] = None
    q_sha256: Optional[str] = None            # of the q_file's bytes; None in sessions written before checksums
    journal_last_crc32: Optional[str] = None  # CRC field of the journal line ending at journal_offset
    format: str = "uavq-state"
    schema_version: int = SCHEMA_VERSION

    def to_json(self) -> dict:
        """The state.json object, sealed with ``state_sha256`` over all its other fields."""
        d = asdict(self)
        d["rng"], d["cell"] = list(self.rng), list(self.cell)
        d["vehicle"] = None if self.vehicle is None else self.vehicle.to_json()
        d["episodes"] = [e.to_json() for e in self.episodes]
        d["state_sha256"] = state_digest(d)
        return d

    @classmethod
    def from_json(cls, data: dict, path: Path, dims: int = 2) -> "Snapshot":
        """``dims``: the room's cell coordinates (3 with levels: the cell and the vehicle state have three)."""
        def bad(what: str) -> SessionCorrupt:
            return SessionCorrupt(f"{path}: {what}")

        def get(key: str, types, nonneg: bool = False):
            if key not in data:
                raise bad(f"missing field '{key}'")
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, types):
                raise bad(f"field '{key}' should be {_TYPE_NAMES.get(types, 'a value')}, found {v!r:.40}")
            if nonneg and v < 0:
                raise bad(f"field '{key}' is negative ({v})")
            return v

        def pair(key: str, types) -> tuple:
            get(key, list)  # present, and a list
            return _pair_of(data, key, types, bad)

        def cell_of(key: str) -> tuple:
            if dims == 3:
                get(key, list)
                return _triple_of(data, key, int, bad)
            return pair(key, int)

        if data.get("format") != "uavq-state":
            raise bad("not a uavq state file (format is not 'uavq-state')")

        if data.get("schema_version") != SCHEMA_VERSION:
            raise bad(f"schema_version {data.get('schema_version')!r} is not one this uavq reads ({SCHEMA_VERSION})")
        num = (int, float)
        vehicle = data.get("vehicle")
        if vehicle is not None:
            if not isinstance(vehicle, dict):
                raise bad("field 'vehicle' should be an object or null")
            vec_of = _triple_of if dims == 3 else _pair_of
            vehicle = VehicleState(*(tuple(float(x) for x in vec_of(vehicle, key, num, bad, "vehicle."))
                                     for key in ("pos_m", "vel_mps")))
        episodes = get("episodes", list)
        for i, e in enumerate(episodes):
            if not isinstance(e, dict) or set(e) != _EPISODE_KEYS:
                raise bad(f"episodes[{i}] should have exactly the fields {sorted(_EPISODE_KEYS)}")
            if not (isinstance(e["episode"], int) and isinstance(e["steps"], int)
                    and isinstance(e["ret"], num) and isinstance(e["flight_time_s"], num)
                    and isinstance(e["greedy_optimal"], bool)):
                raise bad(f"episodes[{i}] has a value of the wrong type")
        sealed = data.get("state_sha256")  # after the field checks: a wrong type is the more useful message
        if sealed is not None and sealed != state_digest(data):
            raise bad("fails its checksum (state_sha256): the file was altered or damaged")
        return cls(generation=get("generation", int, True), q_file=get("q_file", str),
                   journal_offset=get("journal_offset", int, True), journal_records=get("journal_records", int, True),
                   rng=pair("rng", int), episode=get("episode", int, True), k=get("k", int, True),
                   cell=cell_of("cell"), ep_return=float(get("ep_return", num)),
                   ep_flight_s=float(get("ep_flight_s", num)), vehicle=vehicle,
                   episodes=[EpisodeSummary.from_json(e) for e in episodes],
                   total_steps=get("total_steps", int, True), total_flight_s=float(get("total_flight_s", num)),
                   config_sha256=_str_or_none(data, "config_sha256"), q_sha256=_str_or_none(data, "q_sha256"),
                   journal_last_crc32=_str_or_none(data, "journal_last_crc32"))


def state_digest(data: dict) -> str:
    """SHA-256 of a state.json object's canonical JSON, every field but ``state_sha256`` itself."""
    body = {k: v for k, v in data.items() if k != "state_sha256"}
    return sha256_hex(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())


def _str_or_none(data: dict, key: str) -> Optional[str]:
    v = data.get(key)
    return v if isinstance(v, str) else None


_EPISODE_KEYS = set(EpisodeSummary.FIELDS)
_TYPE_NAMES = {int: "a whole number", str: "a string", list: "a list", (int, float): "a number"}


def _pair_of(obj: dict, key: str, types, bad, prefix: str = "") -> tuple:
    """``obj[key]`` as a 2-tuple of ``types`` (bools refused), or ``bad(...)`` naming the field."""
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != 2 or any(isinstance(x, bool) or not isinstance(x, types) for x in v):
        raise bad(f"field '{prefix}{key}' should be a pair of numbers, found {v!r:.40}")
    return tuple(v)


def _triple_of(obj: dict, key: str, types, bad, prefix: str = "") -> tuple:
    """``obj[key]`` as a 3-tuple of ``types`` (a room with levels), or ``bad(...)`` naming the field."""
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != 3 or any(isinstance(x, bool) or not isinstance(x, types) for x in v):
        raise bad(f"field '{prefix}{key}' should be three numbers (a room with levels), found {v!r:.40}")
    return tuple(v)


def check_journal_covers(jpath: Path, snap: Snapshot, chained: bool = False) -> None:
    """The journal holds the lines ``snap`` covers: at least ``journal_offset`` bytes, ending there in a
    complete line, the one whose CRC the snapshot recorded (when it did). In a chained journal that CRC is
    the chain's over every line before, and the line is checked against the one before it. Reads two
    lines, not the file."""
    try:
        size = jpath.stat().st_size
    except FileNotFoundError:
        raise SessionCorrupt(f"{jpath}: missing (the journal is part of every session)") from None
    off = snap.journal_offset
    if off > size:
        raise SessionCorrupt(f"{jpath}: shorter ({size} bytes) than the snapshot says it was ({off} bytes): "
                             f"the journal was truncated")
    if off == 0:
        return
    line = line_before(jpath, off)
    crc = line_crc(line)
    if crc is not None and chained and not _continues_chain(jpath, off - len(line), line):
        crc = None
    if crc is None:
        raise SessionCorrupt(f"{jpath}: the {off} bytes state.json covers do not end in a complete journal line: "
                             f"the journal was altered or replaced")
    if snap.journal_last_crc32 is not None and crc != snap.journal_last_crc32:
        raise SessionCorrupt(f"{jpath}: the line ending at byte {off} is not the one state.json covers "
                             f"(CRC {crc}, recorded {snap.journal_last_crc32}): the journal was altered or replaced")


def _continues_chain(jpath: Path, start: int, line: bytes) -> bool:
    """Whether ``line`` (starting at byte ``start``) checks against the CRC of the line before it."""
    from .storage import _parse_line

    prev = line_before(jpath, start)
    return _parse_line(line[:-1], int(prev[:8], 16) if prev else None) is not None


def read_header(jpath: Path) -> Optional[dict]:
    """The journal's header record (its first line; see uavq_cli.storage.header_record), or None for a
    journal from before the chained format."""
    from .storage import journal_header

    return journal_header(jpath)


def check_config_seal(directory: Path, raw: bytes, config: SessionConfig, header: Optional[dict],
                      recorded_sha256: Optional[str]) -> None:
    """config.json is the configuration the session was recorded under: its learning settings (every field
    but the flight settings ``uavq set`` changes) digest to the journal header's ``learning_sha256``. A
    journal from before the header has only state.json's ``config_sha256`` of the whole file
    (``recorded_sha256``), so there any difference is refused. SessionCorrupt naming the file otherwise."""
    path = directory / CONFIG_FILE
    if header is not None:
        if header.get("learning_sha256") != learning_digest(config):
            raise SessionCorrupt(f"{path}: its learning settings differ from those the journal was recorded under "
                                 f"(journal.jsonl's header seals them): the file was edited beyond the flight settings "
                                 f"uavq set changes; put it back as it was")
    elif recorded_sha256 is not None and recorded_sha256 != sha256_hex(raw):
        raise SessionCorrupt(f"{path}: differs from the file state.json sealed (config_sha256): the file was edited; "
                             f"put it back as it was (flight settings change with uavq set)")


class _HeldInterrupt:
    """Hold Ctrl-C (SIGINT) off for the few microseconds of a commit: a SIGINT that arrives inside is
    recorded and raised as KeyboardInterrupt on the way out. Masking the signal would not do (numpy's
    worker threads would take it, and Python would still raise in the main thread), and swapping the
    handler per step costs more than the rest of the commit; so one handler checks a flag. It is
    installed, in place of Python's default, only while a session is open for training in the main
    thread (:meth:`acquire` / :meth:`release`), and the default is put back when it closes: importing
    uavq or reading a session changes no signal handler."""

    critical = False
    pending = False

    @classmethod
    def _handler(cls, signum, frame):
        if cls.critical:
            cls.pending = True
        else:
            raise KeyboardInterrupt

    @classmethod
    def acquire(cls) -> bool:
        """Install the handler in place of Python's default (or of itself, left by a close that was
        interrupted); True if it is installed. Someone else's handler, or a thread other than the main
        one, is left alone. One trainer per process (the CLI runs one): the first close puts the default
        back."""
        if threading.current_thread() is not threading.main_thread():
            return False
        current = signal.getsignal(signal.SIGINT)
        if current is not signal.default_int_handler and current != cls._handler:
            return False
        signal.signal(signal.SIGINT, cls._handler)
        return True

    @classmethod
    def release(cls) -> None:
        """Put Python's default handler back, unless someone replaced ours since."""
        if signal.getsignal(signal.SIGINT) == cls._handler:
            signal.signal(signal.SIGINT, signal.default_int_handler)

    def __enter__(self):
        _HeldInterrupt.critical = True
        return self

    def __exit__(self, *exc) -> None:
        cls = _HeldInterrupt
        cls.critical = False
        if cls.pending:
            cls.pending = False
            raise KeyboardInterrupt


_HELD = _HeldInterrupt()


NAME_MAX_CHARS = 64  # leaves room under the file system's 255 for init's ``.NAME.new-PID`` folder
_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def validate_name(name: str) -> str:
    """``name`` if it is a session name: 1 to 64 ASCII letters, digits, '-' or '_' (InvalidName otherwise).
    The message shows the name escaped and shortened, so a name holding a terminal escape never reaches
    the terminal as one."""
    if not _NAME_RE.fullmatch(name) or len(name) > NAME_MAX_CHARS:
        shown = repr(name[:40]) + ("…" if len(name) > 40 else "")
        why = (f"longer than {NAME_MAX_CHARS} characters ({len(name)})" if _NAME_RE.fullmatch(name)
               else "use only ASCII letters, digits, '-' or '_'")
        raise InvalidName(f"{shown} is not a session name: {why}")
    return name


def session_dir(root: Path, name: str) -> Path:
    return Path(root) / validate_name(name)


def _rng_from(state: tuple[int, int]) -> np.random.Generator:
    rng = np.random.default_rng(0)
    rng.bit_generator.state = {"bit_generator": "PCG64", "state": {"state": int(state[0]), "inc": int(state[1])},
                               "has_uint32": 0, "uinteger": 0}
    return rng


def rng_state(rng: np.random.Generator) -> tuple[int, int]:
    st = rng.bit_generator.state
    if st.get("has_uint32"):  # uavq only draws doubles, which never leave a cached half
        raise RuntimeError("generator holds a cached 32-bit half; uavq never draws those")
    return int(st["state"]["state"]), int(st["state"]["inc"])


class SessionLock:
    """Exclusive flocks on the session folder itself and on ``lock``: released by the kernel when their
    holder dies, however it dies.

    The folder's lock is the one that decides: a path can be deleted or replaced under a running trainer
    (``rm sessions/s/lock``), letting a second one lock a fresh file, but the folder cannot be swapped
    while it holds the session's files, and a second trainer locks the same folder inode. ``lock`` is
    flock'd too (older uavq versions lock only that) and holds the holder's pid for the refusal message.
    """

    def __init__(self, directory: Path, name: str):
        self.path = directory / LOCK_FILE
        self.fd = self.dir_fd = -1
        self.pid_error: OSError | None = None
        # no try statement nested in this one: CPython 3.11 leaves an inner ``try:`` line outside the outer
        # handler, and tests/test_crash.py delivers a Ctrl-C at every line
        try:
            self.dir_fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
            self._flock(self.dir_fd, name)
            self.fd = self._open_file()
            self._flock(self.fd, name)
            self.pid_error = self._write_pid()
        except BaseException:  # a refusal, or a Ctrl-C landing here: never leave an fd (and lock) open
            self.release()
            raise

    def _open_file(self) -> int:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StorageError(self.path, "opening the lock file", exc,
                               f"nothing was written, the session is as the last run left it; "
                               f"{StorageError.remedy_for(exc)} and try again") from None

    def _write_pid(self) -> OSError | None:
        """Put the holder's pid in ``lock`` for the refusal message; a disk error is returned, for the
        caller to report once it knows what is committed."""
        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:
            return exc
        return None

    def _flock(self, fd: int, name: str) -> None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = ""
            try:
                with open(self.path, "rb") as fh:
                    holder = fh.read(64).decode("ascii", "replace").strip()
            except OSError:
                pass
            who = f"process {holder}" if holder.isdigit() else "another process"
            raise SessionLocked(f"session '{name}' is in use by {who}: one trainer at a time") from None

    def release(self) -> None:
        if self.fd >= 0:
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
            os.close(self.fd)  # closing drops the flock
            self.fd = -1
        if self.dir_fd >= 0:
            os.close(self.dir_fd)
            self.dir_fd = -1


def read_config_file(directory: Path) -> tuple[bytes, dict]:
    """config.json's bytes and its JSON object, checked for the schema version only."""
    path = directory / CONFIG_FILE
    data = read_json(path)
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise SessionCorrupt(f"{path}: schema_version {version!r} is not one this uavq reads ({SCHEMA_VERSION})")
    return path.read_bytes(), data


def validate_config(directory: Path, data: dict) -> SessionConfig:
    """The stored config through the SessionConfig model: one SessionCorrupt line if it is wrong."""
    from pydantic import ValidationError

    try:
        return SessionConfig.model_validate(data)
    except ValidationError as exc:
        raise SessionCorrupt(f"{directory / CONFIG_FILE}: {first_error(exc)}") from None


def planner_of(config: SessionConfig) -> "Planner | None":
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
        self.planner = None
        self.model = None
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
            self.planner = planner_of(self.config)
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
        self.planner = planner_of(config)
        self.model = self._model_until(0) if self.planner is not None else None  # the warm start's model, if any
        return self

    def cell_index(self, cell) -> int:
        """The flattened cell index of :mod:`uavq_cli.planning` (the Q-table's cell axes in C order)."""
        return flat_cell(self.grid, cell)

    def _model_until(self, offset: int):
        """The model from ``warm-model.json`` and the journal's first ``offset`` bytes (the steps the
        snapshot covers; their planning is already in its Q-table)."""
        from .planning import Model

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

    def _plan(self, q: np.ndarray, s, a: int, s2, r: float, done: bool) -> tuple[bool, int]:
        """Add the step to the model and plan on ``q`` in place; ``(pair was new, backups)``."""
        c = self.cell_index(s)
        added = self.model.add(c, a, self.cell_index(s2), r, done, self.total_steps + 1)
        try:
            backups = self.planner.plan(q.reshape(-1, self.grid.n_actions), self.model, c, a, self.total_steps)
        except BaseException:
            if added:
                self.model.forget_last()
            raise
        return added, backups

    def plan_step(self, s, a: int, s2, r: float, done: bool, q_new: float) -> PlannedStep:
        """The Q-table this step will leave once committed: ``q[s, a] = q_new``, then the planning.
        Pass it to :meth:`commit_step`, or to :meth:`discard_plan` if the step is not committed."""
        q = self.q.copy()
        q[self.grid.index(s) + (a,)] = q_new
        added, backups = self._plan(q, s, a, s2, r, done)
        return PlannedStep(q, added, backups)

    def discard_plan(self, planned: PlannedStep) -> None:
        """Forget a planned step that was not committed (its pair leaves the model again)."""
        if not planned.committed and planned.added:
            self.model.forget_last()
            planned.added = False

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
            if len(s) == 2:
                self.q[s[0] - 1, s[1] - 1, a] = step.q
            else:  # a room with levels
                self.q[s[0] - 1, s[1] - 1, s[2] - 1, a] = step.q
            if self.planner is not None:  # replaying: the step's planning again, exactly as it ran
                self._plan(self.q, s, a, step.s2, step.r, step.done)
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
        with planning, ``planned`` from :meth:`plan_step` becomes the live Q-table). A disk error is a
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
        from .storage import verify_journal_crcs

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
        from .planning import proof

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


def initial_snapshot(config, config_sha256: Optional[str],
                     directory: Optional[Path] = None) -> tuple[Snapshot, np.ndarray]:
    """Generation 0 of a session and its Q-table: Q₀ = 0, or for a warm start (``init --from-session``)
    the table it was started from, kept in ``directory``'s ``warm-q.npy`` (q_sha256 not yet known)."""
    g = config.grid
    rng = np.random.default_rng(config.learning.seed)
    snap = Snapshot(generation=0, q_file="q-000000.npy", journal_offset=0, journal_records=0, rng=rng_state(rng),
                    episode=1, k=0, cell=tuple(g.start), ep_return=0.0, ep_flight_s=0.0, vehicle=None,
                    episodes=[], total_steps=0, total_flight_s=0.0, config_sha256=config_sha256)
    if directory is not None and config.warm_start is not None:
        return snap, read_warm_q(directory / WARM_Q_FILE, config.warm_start.q_sha256, g.width, g.height, g.levels)
    return snap, new_q_table(g.width, g.height, g.levels)


def _read_warm_file(path: Path, sha256: str, field: str, name: str, what: str) -> bytes:
    """A warm start's file, whose SHA-256 config.json's ``warm_start.<field>`` records; SessionCorrupt if
    it is missing, unreadable or not those bytes. ``name`` and ``what``: the file, short and whole, as the
    messages say it."""
    raw = read_file(path, f"config.json's warm_start names it: {what}")
    if sha256_hex(raw) != sha256:
        raise SessionCorrupt(f"{path}: fails its checksum (config.json's warm_start.{field}): the warm start's "
                             f"{name} was altered or damaged")
    return raw


def read_warm_q(path: Path, q_sha256: str, width: int, height: int, levels: Optional[int] = None) -> np.ndarray:
    """warm-q.npy, the table a warm start began from, checked against config.json's ``warm_start.q_sha256``."""
    raw = _read_warm_file(path, q_sha256, "q_sha256", "Q-table",
                          "the Q-table the session started from, where replaying the journal begins")
    return decode_q_table(path, raw, None, width, height, levels)


def decode_q_table(path: Path, raw: bytes, q_sha256: Optional[str], width: int, height: int,
                   levels: Optional[int] = None) -> np.ndarray:
    """A Q-table file's bytes → the (width, height, 4) float64 table (with ``levels``: (width, height,
    levels, 6)), or SessionCorrupt naming ``path``:
    its checksum when one was recorded (a Q-table file is written once under a new name and never
    changed, so a mismatch is damage), then a readable .npy, the shape and finite values."""
    if q_sha256 is not None and sha256_hex(raw) != q_sha256:
        raise SessionCorrupt(f"{path}: fails its checksum (state.json's q_sha256): the Q-table was altered or "
                             f"damaged")
    try:
        q = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise SessionCorrupt(f"{path}: not a readable .npy Q-table ({exc})") from None
    if levels is not None:
        if q.shape != (width, height, levels, 6) or q.dtype != np.float64:
            raise SessionCorrupt(f"{path}: Q-table has shape {q.shape} {q.dtype}, expected "
                                 f"({width}, {height}, {levels}, 6) float64")
    elif q.shape != (width, height, 4) or q.dtype != np.float64:
        raise SessionCorrupt(f"{path}: Q-table has shape {q.shape} {q.dtype}, expected "
                             f"({width}, {height}, 4) float64")
    if not np.all(np.isfinite(q)):
        raise SessionCorrupt(f"{path}: Q-table holds NaN or infinite values")
    return q


def warm_transition(t: tuple) -> tuple:
    """A warm-model transition as ``(cell, a, r, cell2, done)``: from ``(x, y, a, r, x2, y2, done)``, or in
    a room with levels ``(x, y, z, a, r, x2, y2, z2, done)``."""
    if len(t) == 9:
        return (t[0], t[1], t[2]), t[3], t[4], (t[5], t[6], t[7]), t[8]
    return (t[0], t[1]), t[2], t[3], (t[4], t[5]), t[6]


def read_warm_model(directory: Path, warm_start=None) -> list[tuple]:
    """``warm-model.json``'s transitions ``(x, y, a, r, x2, y2, done)`` (a room with levels: ``(x, y, z,
    a, r, x2, y2, z2, done)``); none if the file is absent and nothing says it should be there.
    ``warm_start``: the config's record of the warm start; its ``model_sha256`` (recorded since uavq
    sealed the file) must be the file's, and with one recorded a missing file is damage."""
    path = directory / WARM_MODEL_FILE
    sealed = getattr(warm_start, "model_sha256", None)
    if sealed is not None:
        _read_warm_file(path, sealed, "model_sha256", "model", "the model of the room the session started from")
    elif not path.exists():
        return []
    data = read_json(path)
    try:
        if data.get("format") != "uavq-warm-model":
            raise ValueError("not a uavq warm-model file")
        out = []
        for t in data["transitions"]:
            if len(t) == 9:
                x, y, z, a, r, x2, y2, z2, d = t
                out.append((int(x), int(y), int(z), int(a), float(r), int(x2), int(y2), int(z2), bool(d)))
            else:
                x, y, a, r, x2, y2, d = t
                out.append((int(x), int(y), int(a), float(r), int(x2), int(y2), bool(d)))
        return out
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionCorrupt(f"{path}: {exc}") from None


def create_session(root: Path, name: str, config, force: bool = False, initial_q: np.ndarray | None = None,
                   warm_transitions: list[tuple] | None = None) -> Path:
    """Create ``root/name`` with Q₀ = 0 (or ``initial_q``, a warm start, with its model
    ``warm_transitions`` of ``(x, y, a, r, x2, y2, done)``) and a fresh generator seeded from the config;
    atomic as a whole."""
    config.check_levels_distinct()  # a new room only: sessions an older uavq made still load (config.py)
    root = Path(root)
    final = session_dir(root, name)
    if final.is_symlink():  # replacing it would rename the link aside, and never remove the session it names
        target = Path(os.path.realpath(final))
        raise SessionExists(f"{final} is a symbolic link to {target}: uavq does not replace a session through a link; "
                            f"remove the link yourself (rm {final}) and run init again, or replace the session it "
                            f"points to with: uavq init {target.name} --force --sessions-dir {target.parent}")
    root.mkdir(parents=True, exist_ok=True)
    old_lock = None
    if final.exists():
        if not force:
            raise SessionExists(f"session '{name}' already exists in {root} (use --force to replace it)")
        if not final.is_dir():
            raise SessionExists(f"{final} exists and is not a session folder")
        old_lock = SessionLock(final, name)  # never replace a session someone is training
    remove_dead_leftovers(root)
    tmp = root / f".{name}.new-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        warm_q = warm_model = None
        if initial_q is not None:  # a warm start: the table replay starts from, kept for check and rebuild
            warm_q = npy_bytes(initial_q)
            warm_model = json_bytes({"format": "uavq-warm-model",
                                     "transitions": [list(t) for t in (warm_transitions or [])]})
            if config.warm_start is not None:  # sealed by config.json, which the journal's header seals
                from dataclasses import replace

                config = replace(config, warm_start=replace(config.warm_start, q_sha256=sha256_hex(warm_q),
                                                            model_sha256=sha256_hex(warm_model)))
        atomic_write_json(tmp / CONFIG_FILE, config.model_dump(mode="json"))
        config_sha = sha256_hex((tmp / CONFIG_FILE).read_bytes())
        g = config.grid
        q_file = "q-000000.npy"
        q_sha = atomic_write_npy(tmp / q_file, new_q_table(g.width, g.height, g.levels) if initial_q is None else initial_q)
        if warm_q is not None:
            atomic_write_bytes(tmp / WARM_Q_FILE, warm_q)
            atomic_write_bytes(tmp / WARM_MODEL_FILE, warm_model)
        header = encode_record(header_record(learning_digest(config)))
        with open(tmp / JOURNAL_FILE, "wb") as fh:
            fh.write(header)
            fh.flush()
            os.fsync(fh.fileno())
        snap, _ = initial_snapshot(config, config_sha)
        snap.q_sha256 = q_sha
        snap.journal_offset, snap.journal_records, snap.journal_last_crc32 = len(header), 1, header[:8].decode()
        atomic_write_json(tmp / STATE_FILE, snap.to_json())
        fsync_dir(tmp)
        if final.exists():
            trash = root / f".{name}.old-{os.getpid()}"
            os.replace(final, trash)
            os.replace(tmp, final)
            if old_lock:
                old_lock.release()
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, (OSError, StorageError)):  # named as the session, never as init's temp folder
            cause = exc.cause if isinstance(exc, StorageError) else exc
            kept = "the existing session is unchanged" if old_lock else "nothing was created"
            raise StorageError(final, "creating the session", cause,
                               f"{kept}; {StorageError.remedy_for(cause)} and run init again") from None
        raise
    finally:
        if old_lock:
            old_lock.release()
    try:
        fsync_dir(root)
    except OSError as exc:
        raise StorageError(root, f"syncing the folder after creating {name}", exc,
                           f"the session was created but may not survive a power cut; "
                           f"{StorageError.remedy_for(exc)}") from None
    return final


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):  # no process can have it
        return False
    return True


# ``.NAME.new-PID``: the folder an init or a cp builds before renaming it in; ``.NAME.old-PID``: a session an
# init --force or an rm moved aside before removing it
_LEFTOVER = re.compile(r"\.[A-Za-z0-9_-]{1,64}\.(new|old)-(\d{1,12})")


def remove_dead_leftovers(root: Path) -> None:
    """Remove ``root``'s ``.NAME.new-PID`` / ``.NAME.old-PID`` entries whose PID is gone: left by an init, a
    cp or an rm killed part-way. A symbolic link (an older uavq moved a linked session aside as one) is
    unlinked, never followed; a leftover of a live process, or one that cannot be removed, is left."""
    try:
        entries = list(os.scandir(root))
    except OSError:
        return
    for entry in entries:
        m = _LEFTOVER.fullmatch(entry.name)
        if m is None or _pid_alive(int(m.group(2))):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                os.unlink(entry.path)
        except OSError:
            pass


def list_sessions(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and (p / CONFIG_FILE).exists())
