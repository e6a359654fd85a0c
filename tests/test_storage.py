"""storage: atomic replace (even under SIGKILL), the CRC journal line format, torn tails and corruption."""

import json
import os
import signal
import subprocess
import sys
import time
import zlib

import pytest
from conftest import failing_to_open_for_reading

from uavq_cli.errors import SessionCorrupt
from uavq_cli.storage import (Journal, atomic_write_bytes, atomic_write_json, encode_record, iter_journal,
                              line_before, read_journal, read_journal_head, read_json, truncate_torn_tail)


def test_atomic_write_replaces_and_leaves_no_temp_file(tmp_path):
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_failure_keeps_old_file_and_removes_temp(tmp_path):
    p = tmp_path / "state.json"
    atomic_write_json(p, {"a": 1})
    with pytest.raises(ValueError):
        atomic_write_json(p, {"a": float("nan")})   # allow_nan=False: refused before anything replaces
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")           # fails inside the write
    assert json.loads(p.read_text()) == {"a": 1}
    assert os.listdir(tmp_path) == ["state.json"]


def test_json_is_stable_and_diffable(tmp_path):
    p = tmp_path / "x.json"
    atomic_write_json(p, {"b": 1, "a": [1, 2]})
    assert p.read_text() == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n'


def test_atomic_write_survives_sigkill(tmp_path):
    """A writer SIGKILLed at random moments never leaves a half-written file behind the name."""
    target = tmp_path / "big.bin"
    code = ("import sys; from pathlib import Path; from uavq_cli.storage import atomic_write_bytes\n"
            "p = Path(sys.argv[1]); i = 0\n"
            "atomic_write_bytes(p, b'a' * 2_000_000); print('ready', flush=True)\n"
            "while True:\n"
            "    i += 1; atomic_write_bytes(p, (b'ab'[i % 2:i % 2 + 1]) * 2_000_000)\n")
    for delay in (0.01, 0.037, 0.08, 0.15):
        proc = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE)
        assert proc.stdout.readline() == b"ready\n"
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        data = target.read_bytes()
        assert len(data) == 2_000_000 and data.count(data[:1]) == len(data), "half-written file"
        for leftover in tmp_path.glob(".big.bin.tmp-*"):  # a temp file may be left: never under the name
            leftover.unlink()


def test_journal_line_format(tmp_path):
    rec = {"t": "step", "q": -0.1, "s": [1, 2]}
    line = encode_record(rec)
    text = json.dumps(rec, separators=(",", ":"))
    assert line == b"%08x %s\n" % (zlib.crc32(text.encode()), text.encode())
    assert line[8:9] == b" " and line.endswith(b"\n") and b"\n" not in line[:-1]
    with pytest.raises(ValueError):
        encode_record({"q": float("inf")})


def _journal(tmp_path, n=5):
    p = tmp_path / "journal.jsonl"
    j = Journal(p)
    for i in range(n):
        j.append({"t": "step", "i": i, "q": i / 3})
    j.close()
    return p


def test_journal_round_trip_and_offsets(tmp_path):
    p = _journal(tmp_path)
    tail = read_journal(p)
    assert [r["i"] for r in tail.records] == [0, 1, 2, 3, 4]
    assert tail.records[1]["q"] == 1 / 3          # exact floats
    assert tail.end_offset == p.stat().st_size and tail.torn is None
    lines = p.read_bytes().splitlines(keepends=True)
    off = len(lines[0]) + len(lines[1])
    part = read_journal(p, off, 3)
    assert [r["i"] for r in part.records] == [2, 3, 4] and part.first_line_no == 3
    assert list(iter_journal(p)) == tail.records


def test_journal_append_reopens_at_the_end(tmp_path):
    p = _journal(tmp_path, 2)
    j = Journal(p)
    j.append({"i": 9})
    j.close()
    j.close()  # safe twice
    assert [r["i"] for r in read_journal(p).records] == [0, 1, 9]


@pytest.mark.parametrize("tail", [b"0123abcd {\"t\":\"st", b"garbage", b"7", b"deadbeef {\"i\":1}",
                                  b"\x00\x00\x00\x00"])
def test_torn_last_line_is_reported_not_fatal(tmp_path, tail):
    p = _journal(tmp_path, 3)
    good = p.stat().st_size
    with open(p, "ab") as fh:
        fh.write(tail)
    t = read_journal(p)
    assert len(t.records) == 3 and t.torn == tail and t.end_offset == good
    truncate_torn_tail(p, t.end_offset)
    assert p.stat().st_size == good and read_journal(p).torn is None


def test_corrupt_middle_line_names_file_and_line(tmp_path):
    p = _journal(tmp_path, 5)
    lines = p.read_bytes().splitlines(keepends=True)
    lines[2] = lines[2].replace(b'"i":2', b'"i":7')   # same length, wrong checksum
    p.write_bytes(b"".join(lines))
    with pytest.raises(SessionCorrupt, match=r"journal\.jsonl: line 3 fails its checksum"):
        read_journal(p)
    off = len(lines[0]) + len(lines[1])
    with pytest.raises(SessionCorrupt, match="line 3 "):
        read_journal(p, off, 3)    # numbering continues from the snapshot's record count
    # past the snapshot's offset, lines before it are not re-read
    assert [r["i"] for r in read_journal(p, off + len(lines[2]), 4).records] == [3, 4]


def test_journal_missing_or_shorter_than_the_snapshot(tmp_path):
    with pytest.raises(SessionCorrupt, match="missing"):
        read_journal(tmp_path / "journal.jsonl")
    p = _journal(tmp_path, 2)
    with pytest.raises(SessionCorrupt, match="was truncated"):
        read_journal(p, p.stat().st_size + 1)


@pytest.mark.parametrize("content,why", [(None, "missing"), ("", "empty"), ("  \n", "empty"),
                                         ("{\"a\": ", "not valid JSON"), ("[1, 2]", "expected a JSON object, found list"),
                                         ("3", "found int")])
def test_read_json_errors_are_one_line(tmp_path, content, why):
    p = tmp_path / "state.json"
    if content is not None:
        p.write_text(content)
    with pytest.raises(SessionCorrupt) as info:
        read_json(p)
    msg = str(info.value)
    assert why in msg and str(p) in msg and "\n" not in msg


def test_read_json_names_the_file_for_bytes_that_are_not_utf8(tmp_path):
    p = tmp_path / "config.json"
    p.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(SessionCorrupt, match=r"config\.json: not UTF-8 text \(byte 0xff at offset 7\)"):
        read_json(p)


@pytest.mark.parametrize("tail", [b"deadbeef {\"i\":1}\n", b"garbage\n", b"\n"])
def test_a_complete_last_line_that_fails_is_damage_not_torn(tmp_path, tail):
    p = _journal(tmp_path, 3)
    with open(p, "ab") as fh:
        fh.write(tail)
    with pytest.raises(SessionCorrupt, match="line 4 fails its checksum"):
        read_journal(p)


def test_line_before_an_offset(tmp_path):
    from uavq_cli.storage import line_before, line_crc

    p = _journal(tmp_path, 3)
    lines = p.read_bytes().splitlines(keepends=True)
    assert line_before(p, 0) == b""
    assert line_before(p, len(lines[0])) == lines[0]
    assert line_before(p, p.stat().st_size) == lines[2]
    assert line_before(p, p.stat().st_size, chunk=7) == lines[2]          # a line longer than a chunk
    assert line_crc(lines[2]) == lines[2][:8].decode()
    assert line_crc(line_before(p, p.stat().st_size - 3)) is None         # not a line end


def test_a_failed_atomic_write_names_the_target_never_the_temp_file(tmp_path):
    from uavq_cli.errors import StorageError

    with pytest.raises(StorageError) as info:
        atomic_write_bytes(tmp_path / "nope" / "h.csv", b"x")
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / 'nope' / 'h.csv'}: writing failed (No such file or directory)"), msg
    assert ".tmp-" not in msg


def test_a_failed_fsync_takes_the_line_back_out(tmp_path, monkeypatch):
    import errno

    from uavq_cli import storage
    from uavq_cli.errors import StorageError

    p = _journal(tmp_path, 3)
    good = p.read_bytes()
    j = Journal(p)

    def fsync(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(storage.os, "fsync", fsync)
    with pytest.raises(StorageError, match=r"journal\.jsonl: syncing a line failed \(Input/output error\)"):
        j.append({"t": "step", "i": 3})
    monkeypatch.undo()
    j.close()
    assert p.read_bytes() == good          # not known to be on disk, so not left in the journal


def test_a_short_write_is_taken_back_and_reported_as_a_full_disk(tmp_path, monkeypatch):
    from uavq_cli import storage
    from uavq_cli.errors import StorageError

    p = _journal(tmp_path, 2)
    good = p.read_bytes()
    j = Journal(p)
    real = os.write
    monkeypatch.setattr(storage.os, "write", lambda fd, data: real(fd, data[:10]))
    with pytest.raises(StorageError, match="No space left on device: only 10 of"):
        j.append({"t": "step", "i": 2})
    monkeypatch.undo()
    j.close()
    assert p.read_bytes() == good


@pytest.mark.parametrize("read", [lambda p: read_journal(p), lambda p: line_before(p, 10),
                                  lambda p: list(read_journal_head(p, 10))],
                         ids=["read_journal", "line_before", "read_journal_head"])
def test_an_error_opening_the_journal_for_reading_is_one_storage_error(tmp_path, monkeypatch, read):
    """Monkeypatched (see conftest.failing_to_open_for_reading)."""
    import errno

    from uavq_cli.errors import StorageError

    p = _journal(tmp_path)
    failing_to_open_for_reading(monkeypatch, p, errno.ENOSPC)
    with pytest.raises(StorageError) as info:
        read(p)
    assert str(info.value) == (f"{p}: opening for reading failed (No space left on device); nothing was written, "
                               f"the session is as the last run left it; free space and try again")
    assert (info.value.operation, info.value.cause.errno) == ("opening for reading", errno.ENOSPC)



def test_a_journal_group_is_one_fsync_and_a_failed_one_takes_the_whole_group_back(tmp_path, monkeypatch):
    """Journal.begin_group/end_group (a team's round, Session.group): each line written as it comes, chained,
    one fsync at the end; a failed fsync takes every line of the group back out and the chain with it, so
    the next append continues the chain from the group's start (the journal reads back whole)."""
    import errno

    from uavq_cli import storage
    from uavq_cli.errors import StorageError

    p = tmp_path / "journal.jsonl"
    j = Journal(p, chained=True, last_crc=None)
    j.append({"t": "journal"})
    synced = []
    real = os.fsync
    monkeypatch.setattr(storage.os, "fsync", lambda fd: (synced.append(fd), real(fd))[1])
    j.begin_group()
    for i in range(3):
        j.append({"t": "step", "i": i})
    assert synced == [] and p.read_bytes().count(b"\n") == 4   # written, not yet synced
    assert j.end_group() > 0 and synced == [j.fd]              # one fsync for the three
    good, crc = p.read_bytes(), j.last_crc

    def failing(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    j.begin_group()
    j.append({"t": "step", "i": 3})
    j.append({"t": "step", "i": 4})
    monkeypatch.setattr(storage.os, "fsync", failing)
    with pytest.raises(StorageError, match=r"journal\.jsonl: syncing a round failed \(Input/output error\)"):
        j.end_group("a round")
    assert p.read_bytes() == good and j.last_crc == crc        # not known to be on disk: none of it stays
    monkeypatch.setattr(storage.os, "fsync", real)
    j.append({"t": "step", "i": 5})
    j.close()
    assert [r.get("i") for r in read_journal(p).records] == [None, 0, 1, 2, 5]
