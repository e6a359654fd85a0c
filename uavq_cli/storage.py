"""Durable files: atomic snapshots and an append-only, self-checking journal.

Atomic replace (python-atomicwrites / pip ``adjacent_tmp_file``): write a temp file beside the target,
flush, fsync, ``os.replace``, fsync the directory; the temp file is removed on error. A reader sees the
old file or the new one, never half of either.

Journal lines are ``<crc32 as 8 hex digits> <compact JSON>\\n``. Since the chained format the first line
is a header (:func:`header_record`) and each line's CRC continues the one before it, so a line's CRC field
vouches for every line up to it (SQLite's WAL chains its checksums so); an older journal's lines each check
themselves only. A crash mid-append leaves at most one torn last line, which :class:`JournalScan` reports
and, for a writer, :func:`truncate_torn_tail` removes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from .errors import SessionCorrupt, StorageError


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically and durably. A disk error is a StorageError naming
    ``path`` (never the temp file beside it, which is removed)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    step = "writing"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            step = "syncing"
            os.fsync(fh.fileno())
        step = "replacing"
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise StorageError(path, step, exc) from None
        raise
    try:
        fsync_dir(path.parent)
    except OSError as exc:
        raise StorageError(path.parent, f"syncing the folder after replacing {path.name}", exc) from None


def json_bytes(obj) -> bytes:
    """How session files hold a JSON object: sorted keys, indented, one newline at the end."""
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, json_bytes(obj))


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data`` as 64 hex digits: how session files record each other's contents."""
    return hashlib.sha256(data).hexdigest()


def npy_bytes(array) -> bytes:
    """``array`` as the bytes of a .npy file (no pickles)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def atomic_write_npy(path: Path, array) -> str:
    """Write ``array`` as .npy atomically; returns the SHA-256 (hex) of the bytes written."""
    data = npy_bytes(array)
    atomic_write_bytes(path, data)
    return sha256_hex(data)


def read_file(path: Path, missing: str) -> bytes:
    """A session file's bytes, or SessionCorrupt in one line: ``PATH: missing (MISSING)`` or ``PATH: cannot be
    read (why)``."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing ({missing})") from None
    except OSError as exc:
        raise SessionCorrupt(f"{path}: cannot be read ({exc.strerror})") from None


def read_json(path: Path, what: str | None = None) -> dict:
    """Read a JSON object, turning every way it can be wrong into one SessionCorrupt line."""
    name = what or path.name
    raw = read_file(path, f"{name} is part of every session")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionCorrupt(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}): "
                             f"the file was altered or damaged") from None
    if not text.strip():
        raise SessionCorrupt(f"{path}: empty (truncated?)")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SessionCorrupt(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    if not isinstance(obj, dict):
        raise SessionCorrupt(f"{path}: expected a JSON object, found {type(obj).__name__}")
    return obj


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)  # built once: json.dumps rebuilds it

# A journal's first line since the chained format: what it is, how its lines are checked, and the SHA-256 of
# the configuration the journal is recorded under (uavq_cli.config.learning_digest: everything but the
# flight settings, which `uavq set` may change). A journal without it (written by an older uavq) has
# lines that each check only themselves.
HEADER_TYPE = "journal"
CHAIN = "crc32"


def header_record(learning_sha256: str) -> dict:
    return {"t": HEADER_TYPE, "format": "uavq-journal", "chain": CHAIN, "learning_sha256": learning_sha256}


def encode_record(record: dict, prev_crc: int | None = None) -> bytes:
    """One journal line. ``prev_crc``: the CRC field of the line before, in a chained journal: the line's
    CRC then continues the CRC of every line before it (SQLite's WAL chains its frame checksums the same
    way), so an edited line fails even when its own CRC was recomputed. None: the line checks itself only
    (the first line, and every line of a journal from before the chain)."""
    body = _ENCODER.encode(record).encode()
    return b"%08x %s\n" % (zlib.crc32(body) if prev_crc is None else zlib.crc32(body, prev_crc), body)


@dataclass
class JournalTail:
    """What :func:`read_journal` found: the good records, where they end, and any torn tail."""

    records: list[dict]
    end_offset: int          # byte offset just past the last good line
    first_line_no: int       # 1-based line number of the first record returned
    torn: bytes | None       # the torn last line's bytes, if any
    last_crc: int | None = None  # the CRC field of the last good line (None if there is none)


class Journal:
    """An append-only journal opened for writing. Each :meth:`append` is one write and one fsync, or, inside
    a group (:meth:`begin_group` ... :meth:`end_group`), one write, the group's lines made durable together
    by one fsync at its end. ``chained``: each line's CRC continues ``last_crc``, the CRC field of the line
    before (see :func:`encode_record`)."""

    def __init__(self, path: Path, chained: bool = False, last_crc: int | None = None):
        self.path = path
        self.chained = chained
        self.last_crc = last_crc
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._group: list | None = None  # in a group: [bytes written since its start, last_crc at its start]

    @property
    def in_group(self) -> bool:
        return self._group is not None

    def begin_group(self) -> None:
        """From here to :meth:`end_group`, :meth:`append` writes each line (its CRC chained, as ever) but does
        not fsync it: the lines are in the page cache, which a killed process leaves to the kernel, but not
        known to be on disk until the group's one fsync."""
        assert self._group is None, "a journal group inside another"
        self._group = [0, self.last_crc]

    def end_group(self, what: str = "a group of lines") -> int:
        """Make the group's lines durable with one fsync; returns how many bytes it held. On a failed fsync
        (StorageError) every line of the group is taken back out (the journal ends where it did at
        :meth:`begin_group`, ``last_crc`` with it): none is known to be on disk, so none is committed."""
        assert self._group is not None, "end_group without begin_group"
        n, crc = self._group
        self._group = None
        if n == 0:
            return 0
        try:
            os.fsync(self.fd)
        except OSError as exc:
            self._take_back(n)
            self.last_crc = crc
            raise StorageError(self.path, f"syncing {what}", exc) from None
        return n

    def append(self, record: dict, what: str = "a line") -> int:
        """Append one record durably (in a group: written, made durable at the group's end); returns the bytes
        written. On a disk error (StorageError) the line is taken back out, so the journal ends as it did
        before: never half a line, and never a line whose fsync failed (it is not known to be on disk, so it
        is not committed). A group's earlier lines stay, for its end to sync."""
        data = encode_record(record, self.last_crc if self.chained else None)
        try:
            n = os.write(self.fd, data)
        except OSError as exc:  # nothing was written
            raise StorageError(self.path, f"appending {what}", exc) from None
        if n != len(data):  # a short write on a full disk
            self._take_back(n)
            raise StorageError(self.path, f"appending {what}",
                               OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)}: only {n} of {len(data)} bytes "
                                                             f"were written"))
        if self._group is not None:  # made durable by the group's one fsync (end_group)
            self._group[0] += n
        else:
            try:
                os.fsync(self.fd)
            except OSError as exc:
                self._take_back(n)
                raise StorageError(self.path, f"syncing {what}", exc) from None
        self.last_crc = int(data[:8], 16)
        return n

    def _take_back(self, n: int) -> None:
        try:
            os.ftruncate(self.fd, os.lseek(self.fd, 0, os.SEEK_END) - n)
        except OSError:
            pass  # the reader's checks still refuse a damaged line; nothing better can be done here

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


_DECODE = json.JSONDecoder().decode  # (json.loads of bytes guesses their encoding first: journals are UTF-8)
_TRAJ = b',"traj":{'


def _without_trajectory(body: bytes) -> bytes:
    """A step's JSON with its ``traj`` object cut out: three columns of numbers, most of the line, that a
    replay does not use. The object holds no braces of its own, so it ends at the first ``}``."""
    i = body.find(_TRAJ)
    if i < 0:
        return body
    j = body.find(b"}", i + len(_TRAJ))
    return body if j < 0 else body[:i] + body[j + 1:]


_UNDECODED: dict = {}  # what a line checked but not decoded gives (JournalScan with decode=False)

# a step's ``traj`` as uavq writes it (uavq_cli.records.trajectory_columns): columns of whole numbers
_INTS = rb"\[(?:-?(?:0|[1-9]\d*+)(?:,-?(?:0|[1-9]\d*+))*+)?+\]"  # JSON's integers: no leading zeros
_TRAJ_WRITTEN = re.compile(rb'"t_ms":(' + _INTS + rb'),"x_mm":(' + _INTS + rb'),"y_mm":(' + _INTS + rb')'
                           rb'(?:,"z_mm":(' + _INTS + rb'))?\}')


def trajectory_problem(body: bytes) -> str | None:
    """What is wrong with a step line's ``traj`` (its JSON ``body``), or None: samples of numbers, columns of
    one length (:func:`uavq_cli.records.check_trajectory`). A traj as uavq writes it is matched by one
    regular expression, without decoding it (``check`` runs this on every line, where decoding the samples
    would double its time); anything else is decoded and checked in full, so a hand-written but valid traj
    passes here as it does for the readers."""
    i = body.find(_TRAJ)
    if i < 0:
        return None
    m = _TRAJ_WRITTEN.match(body, i + len(_TRAJ))
    if m is not None:
        sizes = {0 if g == b"[]" else g.count(b",") + 1 for g in m.groups() if g is not None}
        if len(sizes) == 1:
            return None
    from .records import check_trajectory

    try:
        rec = _DECODE(body.decode())
        check_trajectory(rec.get("traj", []) if isinstance(rec, dict) else [])
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return f"not JSON ({exc})"
    except ValueError as exc:
        return str(exc)
    return None


def _parse_line(line: bytes, prev_crc: int | None = None, trajectory: bool = True, decode: bool = True) -> dict | None:
    """The record of one complete journal line (without its newline), or None if it fails its check
    (``prev_crc``: the chain's CRC before it, see :func:`encode_record`). ``trajectory`` False: the CRC
    covers the whole line, but a step's ``traj`` is not decoded (the record has none). ``decode`` False:
    the CRC only, and an empty record."""
    if len(line) < 10 or line[8:9] != b" ":
        return None
    try:
        crc = int(line[:8], 16)
    except ValueError:
        return None
    body = line[9:]
    if (zlib.crc32(body) if prev_crc is None else zlib.crc32(body, prev_crc)) != crc:
        return None
    if not decode:
        return _UNDECODED
    try:
        rec = _DECODE((body if trajectory else _without_trajectory(body)).decode())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def _damage(path: Path, line_no: int, line: bytes, prev_crc: int | None) -> SessionCorrupt:
    """The one line for a complete journal line that fails its check; says so when it is an edit whose
    own CRC was recomputed (it checks alone, not in the chain)."""
    if prev_crc is not None and _parse_line(line) is not None:
        return SessionCorrupt(f"{path}: line {line_no} was altered: its CRC is that of the line alone, not the "
                              f"chain of the lines before it (an edit whose CRC was recomputed)")
    return SessionCorrupt(f"{path}: line {line_no} fails its checksum or is not a record "
                          f"(the file was altered or damaged)")


def _open_for_reading(path: Path):
    """``open(path, "rb")``; missing is damage (SessionCorrupt), any other OSError (ENOSPC, EIO, EACCES,
    ...) one StorageError naming the file, the operation, and that reading changed nothing."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing (the journal is part of every session)") from None
    except OSError as exc:
        raise StorageError(path, "opening for reading", exc,
                           f"nothing was written, the session is as the last run left it; "
                           f"{StorageError.remedy_for(exc)} and try again") from None


def journal_header(path: Path) -> dict | None:
    """The journal's header record (its first line, :func:`header_record`), or None for a journal from
    before the chained format. Reads the first line only."""
    with _open_for_reading(path) as fh:
        first = fh.readline(65536)
    if not first.endswith(b"\n"):
        return None
    rec = _parse_line(first[:-1])
    return rec if rec is not None and rec.get("t") == HEADER_TYPE else None


def is_chained(path: Path) -> bool:
    """Whether the journal's lines are chained: its first line is the header."""
    return journal_header(path) is not None


class JournalScan:
    """The records of a journal from byte ``offset``, checked line by line as they are read, in blocks:
    memory stays a block and a record whatever the journal's size. Iterate it once; afterwards
    ``end_offset`` (just past the last good line), ``torn`` (a torn last line's bytes, if any),
    ``last_crc`` and ``lines`` (complete lines read) say where it ended.

    ``chained``: each line's CRC continues ``prev_crc``, the CRC field of the line ending at ``offset``
    (None: read it from the file; 0 at offset 0). ``end``: stop at this byte, which must end a line (the
    part a snapshot covers). A last line without its newline is a torn write (a crash mid-append: the
    newline is the last byte an append puts down, so a cut write never ends in one). Any complete line
    that fails its check is damage: SessionCorrupt naming the file and the line."""

    BLOCK = 1 << 20

    def __init__(self, path: Path, offset: int = 0, first_line_no: int = 1, chained: bool = False,
                 prev_crc: int | None = None, end: int | None = None, trajectory: bool = True, decode: bool = True,
                 block: int = BLOCK, check_samples: bool = False):
        self.path, self.offset, self.first_line_no, self.chained, self.end = path, offset, first_line_no, chained, end
        self.trajectory = trajectory  # False: steps without their samples (a replay: 3x faster to decode)
        self.decode, self.block = decode, block  # decode False: CRCs only, each record empty
        self.check_samples = check_samples  # each step's samples checked (trajectory_problem) though not decoded
        if chained and prev_crc is None:
            prev_crc = 0 if offset == 0 else int(line_before(path, offset)[:8] or b"0", 16)
        self.last_crc = prev_crc if offset else None
        self._prev = prev_crc
        self.end_offset, self.torn, self.lines = offset, None, 0

    def __iter__(self) -> Iterator[dict]:
        path, chained, trajectory, decode, samples = self.path, self.chained, self.trajectory, self.decode, \
            self.check_samples
        fh = _open_for_reading(path)
        with fh:
            size = os.fstat(fh.fileno()).st_size
            if self.offset > size:
                raise SessionCorrupt(f"{path}: shorter ({size} bytes) than the snapshot says it was ({self.offset} "
                                     f"bytes): the journal was truncated")
            stop = size if self.end is None else self.end
            if stop > size:
                raise SessionCorrupt(f"{path}: shorter ({size} bytes) than the snapshot says it was ({stop} "
                                     f"bytes): the journal was truncated")
            fh.seek(self.offset)
            pos, prev, line_no, carry = self.offset, self._prev, self.first_line_no, b""
            left = stop - self.offset
            while left > 0 or carry:
                block = fh.read(min(self.block, left)) if left > 0 else b""
                left -= len(block)
                data = carry + block if carry else block
                if not block:  # the end: what is left has no newline
                    if self.end is not None:
                        raise SessionCorrupt(f"{path}: the snapshot's offset {self.end} is not at the end of a line")
                    self.torn = data
                    break
                start = 0
                while True:
                    nl = data.find(b"\n", start)
                    if nl < 0:
                        break
                    line = data[start:nl]
                    rec = _parse_line(line, prev if chained else None, trajectory, decode)
                    if rec is None:  # complete (newline-terminated): written whole, so damage, never a torn write
                        raise _damage(path, line_no, line, prev if chained else None)
                    if samples:
                        problem = trajectory_problem(line[9:])
                        if problem is not None:  # (worded as the readers that decode the samples word it)
                            raise SessionCorrupt(f"{path} line {line_no}: malformed step record ({problem})")
                    prev = int(line[:8], 16)
                    pos += nl + 1 - start
                    self.end_offset, self.last_crc, self.lines = pos, prev, self.lines + 1
                    line_no += 1
                    yield rec
                    start = nl + 1
                carry = data[start:]


def read_journal(path: Path, offset: int = 0, first_line_no: int = 1, chained: bool | None = None,
                 prev_crc: int | None = None, trajectory: bool = True) -> JournalTail:
    """Every record from byte ``offset`` on, in a list (a snapshot's tail: a few thousand lines at most;
    the whole journal is read with :class:`JournalScan`). ``chained`` None: as the file says
    (:func:`is_chained`). Damage and a torn tail as :class:`JournalScan` says."""
    if chained is None:
        chained = is_chained(path)
    scan = JournalScan(path, offset, first_line_no, chained, prev_crc, trajectory=trajectory)
    records = list(scan)
    return JournalTail(records, scan.end_offset, first_line_no, scan.torn, scan.last_crc)


def line_before(path: Path, offset: int, chunk: int = 8192) -> bytes:
    """The journal line that ends at byte ``offset`` (with its newline), or b"" at offset 0. Reads
    backwards from ``offset``, so it costs one line, not the file. A byte before ``offset`` that is not a
    newline (``offset`` is not a line end) gives the partial bytes, which then fail any check."""
    if offset <= 0:
        return b""
    with _open_for_reading(path) as fh:
        tail = b""
        pos = offset
        while pos > 0:
            start = max(0, pos - chunk)
            fh.seek(start)
            tail = fh.read(pos - start) + tail
            pos = start
            nl = tail.rfind(b"\n", 0, len(tail) - 1)
            if nl >= 0:
                return tail[nl + 1:]
        return tail


def line_crc(line: bytes) -> str | None:
    """The CRC field (8 hex digits) of a complete journal line, or None. The line is checked alone: in a
    chained journal its CRC continues the line before's, which the caller checks by comparing the field
    with the one it sealed."""
    if not line.endswith(b"\n") or len(line) < 10 or line[8:9] != b" ":
        return None
    try:
        int(line[:8], 16)
        rec = json.loads(line[9:-1])
    except (ValueError, UnicodeDecodeError):
        return None
    return line[:8].decode("ascii") if isinstance(rec, dict) else None


def verify_journal_crcs(path: Path, end_offset: int, chained: bool, block: int = JournalScan.BLOCK) -> int:
    """Check the CRC of every line in the journal's first ``end_offset`` bytes (which must end a line), in
    the chain if ``chained``, without decoding any record: the cheap half of ``uavq check``, for the part of
    the journal a load does not read (the snapshot stands for it). The number of lines; the first line that
    fails is SessionCorrupt naming it, as :class:`JournalScan` would."""
    scan = JournalScan(path, 0, 1, chained, 0 if chained else None, end=end_offset, decode=False, block=block)
    for _ in scan:
        pass
    return scan.lines


def read_journal_head(path: Path, end_offset: int, chained: bool = False) -> Iterator[dict]:
    """The records of the first ``end_offset`` bytes (a part a snapshot covers, so every line must be
    good and the last must end at ``end_offset``), read as they are checked."""
    yield from JournalScan(path, 0, 1, chained, 0 if chained else None, end=end_offset, trajectory=False)


def iter_journal(path: Path) -> Iterator[dict]:
    """Every good record of the journal from the start (the whole history); ignores a torn tail."""
    yield from JournalScan(path, 0, 1, is_chained(path))


def truncate_torn_tail(path: Path, good_end: int) -> None:
    try:
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise StorageError(path, "removing a torn last line", exc) from None
