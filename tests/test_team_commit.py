"""A team's round committed as one group (Session.group, docs/session-format.md "A team's round, one fsync"):
its records written and applied one by one as ever, made durable by one fsync at the round's end; no
snapshot inside a group; a failed fsync takes the whole round back and the session reopens sound; any
prefix of a round (a kill mid-group) resumes to the session flown in one go."""

import errno
import json
import os
import shutil

import pytest
from conftest import load, make_session, train_here

from uavq_cli import storage
from uavq_cli.errors import StorageError
from uavq_cli.integrity import check_session
from uavq_cli.session import Session

TEAM = {"team": {"vehicles": 3, "starts": [[5, 1], [1, 5]]}, "learning": {"seed": 2}}
EPISODES = 3


def _journal_fsyncs(monkeypatch, fail_at: int | None = None) -> list[int]:
    """Count (and, at call ``fail_at``, fail with EIO) the fsyncs of the trainer's journal file, told apart
    by its descriptor (as tests/test_session.py fakes a failing disk); the list of calls so far."""
    fds, calls = set(), []
    real_init, real_fsync = storage.Journal.__init__, os.fsync

    def init(self, path, *args):
        real_init(self, path, *args)
        fds.add(self.fd)

    def fsync(fd):
        if fd in fds:
            calls.append(fd)
            if fail_at is not None and len(calls) == fail_at:
                raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_fsync(fd)

    monkeypatch.setattr(storage.Journal, "__init__", init)
    monkeypatch.setattr(storage.os, "fsync", fsync)
    return calls


def _records(journal) -> list[dict]:
    return [json.loads(line[9:]) for line in journal.read_bytes().splitlines()[1:]]


def _rounds(recs) -> list[int]:
    return sorted({r["round"] for r in recs})


def test_a_team_round_is_one_fsync_and_one_vehicle_keeps_one_per_step(root, monkeypatch):
    make_session(root, "team", **TEAM)
    calls = _journal_fsyncs(monkeypatch)
    train_here(root, "team", episodes=EPISODES)
    recs = _records(root / "team" / "journal.jsonl")
    assert any(r["t"] == "return" for r in recs) and any("plan" in r for r in recs)
    assert len(recs) > len(_rounds(recs))            # rounds of several records: the case grouped
    assert len(calls) == len(_rounds(recs)), (len(calls), len(_rounds(recs)), len(recs))

    make_session(root, "one", learning={"seed": 2})
    calls.clear()
    train_here(root, "one", episodes=2)
    assert len(calls) == len(_records(root / "one" / "journal.jsonl"))  # untouched: one fsync a step


def test_no_snapshot_is_written_inside_a_group(root, monkeypatch):
    """A session with planning snapshots every 100 records: due points fall inside rounds, and each is deferred to the round's
    end, once its records are on disk (before, a snapshot could cover a round's first records only, its
    other moves still pending, and lines not yet synced)."""
    make_session(root, "s", planning={"mode": "dyna", "steps": 2}, **TEAM)
    seen = []
    real = Session._checkpoint

    def checkpoint(self):
        seen.append((getattr(self.journal, "in_group", False), list(self.pending),
                     os.path.getsize(self.path / "journal.jsonl"), self.journal_offset, self._dirty))
        real(self)

    monkeypatch.setattr(Session, "_checkpoint", checkpoint)
    train_here(root, "s", episodes=12)
    written = [x for x in seen if not x[4]]
    assert len(written) >= 4, seen
    for in_group, pending, size, offset, _ in written:
        assert not in_group and pending == [] and size == offset, seen
    assert all(f.status == "ok" for f in check_session(root, "s").findings)


def test_a_failed_fsync_at_a_groups_end_takes_the_round_back_and_the_session_reopens_sound(root, monkeypatch, cli):
    make_session(root, "ref", **TEAM)
    train_here(root, "ref", episodes=EPISODES)
    ref = (root / "ref" / "journal.jsonl").read_bytes()
    ref_recs = _records(root / "ref" / "journal.jsonl")
    failing_round = 12
    assert sum(r["round"] == failing_round for r in ref_recs) >= 2  # a round of several records is taken back

    make_session(root, "s", **TEAM)
    journal = root / "s" / "journal.jsonl"
    with monkeypatch.context() as mp:  # (the root fixture's own patches stay)
        _journal_fsyncs(mp, fail_at=failing_round)
        from uavq_cli.backend import make_backend
        from uavq_cli.session import open_for_training
        from uavq_cli.training import train

        s = open_for_training(root, "s")
        try:
            with make_backend(s.config) as backend:
                with pytest.raises(StorageError) as info:
                    train(s, backend, episodes=EPISODES)
                on_disk = journal.read_bytes()
                state = (root / "s" / "state.json").read_bytes()
                # the session refuses to go on (memory holds the round the disk does not): the same one line
                with pytest.raises(StorageError) as again:
                    train(s, backend, episodes=1)
                assert str(again.value) == str(info.value)
                assert journal.read_bytes() == on_disk and (root / "s" / "state.json").read_bytes() == state
        finally:
            s.close()
    msg = str(info.value)
    committed = sum(r["t"] == "step" and r["round"] < failing_round for r in ref_recs)
    assert msg.startswith(f"{journal}: syncing a round's records failed (Input/output error); "
                          f"{committed} steps committed, the session is consistent on disk"), msg
    assert "taken back out" in msg and "check the disk and run train-episode again" in msg
    # the journal ends where the round began: every earlier round whole, nothing of the failed one
    before = [r for r in ref_recs if r["round"] < failing_round]
    assert ref.startswith(on_disk) and _records(journal) == before

    res = cli("check", "s")
    assert res.exit_code == 0, res.output
    assert all(f.status == "ok" for f in check_session(root, "s").findings)
    assert load(root, "s").total_steps == committed
    while (left := EPISODES - len(load(root, "s").episodes)) > 0:
        train_here(root, "s", episodes=left)
    assert journal.read_bytes() == ref                  # the round taken back was flown again, identically


def test_every_prefix_of_a_team_journal_resumes_as_the_uninterrupted_session(root):
    """A kill mid-group leaves a prefix of the round (whole lines, perhaps a torn last one): recovery treats
    it as a round cut after its first commit (``pending``), or, cut before it, as the round not begun. At
    every line end of the first rounds past the first flights back (and a torn line at some), a resume
    flies the round's rest and a few rounds more exactly as the run flown in one go: its journal is that
    run's, line for line (each line holds the step's Q value and random state)."""
    make_session(root, "init", **TEAM)
    shutil.copytree(root / "init", root / "ref")
    train_here(root, "ref", episodes=EPISODES)
    ref_bytes = (root / "ref" / "journal.jsonl").read_bytes()
    lines = ref_bytes.splitlines(keepends=True)
    first_return = next(i for i, ln in enumerate(lines) if b'"t":"return"' in ln)
    upto = min(len(lines) - 1, first_return + 8)        # past the first flights back
    cuts = 0
    for n in range(1, upto + 1):
        for torn in ((False, True) if n % 5 == 0 else (False,)):
            name = f"p{n}{'t' if torn else ''}"
            shutil.copytree(root / "init", root / name)
            journal = root / name / "journal.jsonl"
            journal.write_bytes(b"".join(lines[:n]) + (lines[n][:len(lines[n]) // 2] if torn else b""))
            train_here(root, name, episodes=EPISODES, max_steps=4)
            got = journal.read_bytes()
            assert ref_bytes.startswith(got) and got.count(b"\n") >= n + 4, (n, torn)
            if n % 7 == 0:
                assert all(f.status == "ok" for f in check_session(root, name).findings)
            shutil.rmtree(root / name)
            cuts += 1
    assert cuts > 25 and any(b'"plan":[[' in ln for ln in lines[:upto])


def test_a_failed_group_fsync_is_one_line_at_the_cli_and_the_next_run_flies_the_round_again(root, monkeypatch, cli):
    from conftest import assert_one_line_error

    make_session(root, "ref", **TEAM)
    train_here(root, "ref", episodes=EPISODES)
    ref = (root / "ref" / "journal.jsonl").read_bytes()
    make_session(root, "s", **TEAM)
    with monkeypatch.context() as mp:
        calls = _journal_fsyncs(mp, fail_at=7)
        line = assert_one_line_error(cli("train-episode", "s", "-n", EPISODES, "--quiet"), code=1,
                                     contains="journal.jsonl: syncing a round's records failed (Input/output error)")
        assert len(calls) == 7                             # stopped at the failed round: nothing more written
    assert "the session is consistent on disk" in line and "check the disk and run train-episode again" in line
    assert cli("check", "s").exit_code == 0
    assert cli("train-episode", "s", "-n", EPISODES, "--quiet").exit_code == 0
    assert (root / "s" / "journal.jsonl").read_bytes() == ref
