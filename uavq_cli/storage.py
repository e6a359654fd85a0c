"""Durable files: atomic snapshots and an append-only, self-checking journal.

Atomic replace (python-atomicwrites / pip ``adjacent_tmp_file``): write a temp file beside the target,
flush, fsync, ``os.replace``, fsync the directory; the temp file is removed on error. A reader sees the
old file or the new one, never half of either.

Journal lines are ``<crc32 as 8 hex digits> <compact JSON>\\n``; the CRC covers the JSON text. A crash
mid-append leaves at most one torn last line, which :func:`read_journal` reports and, for a writer,
:func:`truncate_torn_tail` removes.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from .errors import SessionCorrupt


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically and durably."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode())


def atomic_write_npy(path: Path, array) -> None:
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def read_json(path: Path, what: str | None = None) -> dict:
    """Read a JSON object, turning every way it can be wrong into one SessionCorrupt line."""
    name = what or path.name
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing ({name} is part of every session)") from None
    except OSError as exc:
        raise SessionCorrupt(f"{path}: cannot be read ({exc.strerror})") from None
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

    def append(self, record: dict) -> int:
        """Append one record durably; returns the bytes written."""
        data = encode_record(record)
        n = os.write(self.fd, data)
        if n != len(data):  # a short write on a full disk: undo it, never leave half a line
            os.ftruncate(self.fd, os.lseek(self.fd, 0, os.SEEK_END) - n)
            raise OSError(f"{self.path}: short write ({n} of {len(data)} bytes): disk full?")
        os.fsync(self.fd)
        return n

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


def read_journal(path: Path, offset: int = 0, first_line_no: int = 1) -> JournalTail:
    """Read records from byte ``offset`` on. A bad line that is the last one is a torn tail (a crash
    mid-append): returned in ``torn``. A bad line with good lines after it is corruption: SessionCorrupt."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise SessionCorrupt(f"{path}: missing (the journal is part of every session)") from None
    if offset > size:
        raise SessionCorrupt(f"{path}: shorter ({size} bytes) than the snapshot says it was ({offset} bytes): "
                             f"the journal was truncated")
    with open(path, "rb") as fh:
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
        if rec is None:
            if nl + 1 >= end:
                torn = data[pos:nl + 1]
                break
            raise SessionCorrupt(f"{path}: line {line_no} fails its checksum or is not a record "
                                 f"(the file was altered or damaged)")
        records.append(rec)
        pos = nl + 1
        line_no += 1
    return JournalTail(records, offset + pos, first_line_no, torn)


def read_journal_head(path: Path, end_offset: int) -> list[dict]:
    """The records of the first ``end_offset`` bytes (a part a snapshot covers, so every line must be good)."""
    with open(path, "rb") as fh:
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
    with open(path, "r+b") as fh:
        fh.truncate(good_end)
        fh.flush()
        os.fsync(fh.fileno())
