"""Durable files: atomic snapshots and an append-only, self-checking journal.

Atomic replace (python-atomicwrites / pip ``adjacent_tmp_file``): write a temp file beside the target,
flush, fsync, ``os.replace``, fsync the directory; the temp file is removed on error. A reader sees the
old file or the new one, never half of either.

Journal lines are ``<crc32 as 8 hex digits> <compact JSON>\\n``; the CRC covers the JSON text. A crash
mid-append leaves at most one torn last line, which :func:`read_journal` reports and, for a writer,
:func:`truncate_torn_tail` removes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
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


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode())


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data`` as 64 hex digits: how session files record each other's contents."""
    return hashlib.sha256(data).hexdigest()


def atomic_write_npy(path: Path, array) -> str:
    """Write ``array`` as .npy atomically; returns the SHA-256 (hex) of the bytes written."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    data = buf.getbuffer()
    atomic_write_bytes(path, data)
    return sha256_hex(data)


def read_json(path: Path, what: str | None = None) -> dict:
    """Read a JSON object, turning every way it can be wrong into one SessionCorrupt line."""
    name = what or path.name
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing ({name} is part of every session)") from None
    except OSError as exc:
        raise SessionCorrupt(f"{path}: cannot be read ({exc.strerror})") from None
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


def encode_record(record: dict) -> bytes:
    body = _ENCODER.encode(record).encode()
    return b"%08x %s\n" % (zlib.crc32(body), body)


@dataclass
class JournalTail:
    """What :func:`read_journal` found: the good records, where they end, and any torn tail."""

    records: list[dict]
    end_offset: int          # byte offset just past the last good line
    first_line_no: int       # 1-based line number of the first record returned
    torn: bytes | None       # the torn last line's bytes, if any


class Journal:
    """An append-only journal opened for writing. Each :meth:`append` is one write and one fsync."""

    def __init__(self, path: Path):
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, record: dict, what: str = "a line") -> int:
        """Append one record durably; returns the bytes written. On a disk error (StorageError) the line
        is taken back out, so the journal ends as it did before: never half a line, and never a line
        whose fsync failed (it is not known to be on disk, so it is not committed)."""
        data = encode_record(record)
        try:
            n = os.write(self.fd, data)
        except OSError as exc:  # nothing was written
            raise StorageError(self.path, f"appending {what}", exc) from None
        if n != len(data):  # a short write on a full disk
            self._take_back(n)
            raise StorageError(self.path, f"appending {what}",
                               OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)}: only {n} of {len(data)} bytes "
                                                             f"were written"))
        try:
            os.fsync(self.fd)
        except OSError as exc:
            self._take_back(n)
            raise StorageError(self.path, f"syncing {what}", exc) from None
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


def _parse_line(line: bytes) -> dict | None:
    """The record of one complete journal line (without its newline), or None if it fails its check."""
    if len(line) < 10 or line[8:9] != b" ":
        return None
    try:
        crc = int(line[:8], 16)
    except ValueError:
        return None
    body = line[9:]
    if zlib.crc32(body) != crc:
        return None
    try:
        rec = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def _open_for_reading(path: Path):
    """``open(path, "rb")``; an OSError (ENOSPC, EIO, EACCES, ...) is one StorageError naming the file, the
    operation, and that reading changed nothing."""
    try:
        return open(path, "rb")
    except OSError as exc:
        raise StorageError(path, "opening for reading", exc,
                           f"nothing was written, the session is as the last run left it; "
                           f"{StorageError.remedy_for(exc)} and try again") from None


def read_journal(path: Path, offset: int = 0, first_line_no: int = 1) -> JournalTail:
    """Read records from byte ``offset`` on. A last line without its newline is a torn tail (a crash
    mid-append: the newline is the last byte a write puts down, so a cut write never ends in one):
    returned in ``torn``. Any complete line that fails its check is damage: SessionCorrupt."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing (the journal is part of every session)") from None
    if offset > size:
        raise SessionCorrupt(f"{path}: shorter ({size} bytes) than the snapshot says it was ({offset} bytes): "
                             f"the journal was truncated")
    with _open_for_reading(path) as fh:
        fh.seek(offset)
        data = fh.read()
    records: list[dict] = []
    pos = 0
    line_no = first_line_no
    torn = None
    end = len(data)
    while pos < end:
        nl = data.find(b"\n", pos)
        if nl < 0:  # no newline: the write never finished
            torn = data[pos:]
            break
        rec = _parse_line(data[pos:nl])
        if rec is None:  # complete (newline-terminated), so it was written whole: damage, never a torn write
            raise SessionCorrupt(f"{path}: line {line_no} fails its checksum or is not a record "
                                 f"(the file was altered or damaged)")
        records.append(rec)
        pos = nl + 1
        line_no += 1
    return JournalTail(records, offset + pos, first_line_no, torn)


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
    """The CRC field (8 hex digits) of a complete, self-checking journal line, or None."""
    if not line.endswith(b"\n") or _parse_line(line[:-1]) is None:
        return None
    return line[:8].decode("ascii")


def read_journal_head(path: Path, end_offset: int) -> list[dict]:
    """The records of the first ``end_offset`` bytes (a part a snapshot covers, so every line must be good)."""
    with _open_for_reading(path) as fh:
        data = fh.read(end_offset)
    if len(data) < end_offset:
        raise SessionCorrupt(f"{path}: shorter ({len(data)} bytes) than the snapshot says it was ({end_offset} "
                             f"bytes): the journal was truncated")
    if data and not data.endswith(b"\n"):
        raise SessionCorrupt(f"{path}: the snapshot's offset {end_offset} is not at the end of a line")
    records = []
    for line_no, line in enumerate(data.split(b"\n")[:-1], 1):
        rec = _parse_line(line)
        if rec is None:
            raise SessionCorrupt(f"{path}: line {line_no} fails its checksum or is not a record "
                                 f"(the file was altered or damaged)")
        records.append(rec)
    return records


def iter_journal(path: Path) -> Iterator[dict]:
    """Every good record of the journal from the start (the whole history); ignores a torn tail."""
    yield from read_journal(path).records


def truncate_torn_tail(path: Path, good_end: int) -> None:
    try:
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise StorageError(path, "removing a torn last line", exc) from None
