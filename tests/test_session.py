"""session: create/load, every step journalled, snapshot + replay, torn tails, one-line corruption errors,
the lock (in-process and against a real trainer subprocess killed with SIGKILL), table-size independence."""

import errno
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import (assert_one_line_error, assert_same_state, load, make_session, state_of, subprocess_env,
                      train_here, uavq_argv)

from uavq_cli.config import SessionConfig
from uavq_cli.training import TrainingCallback
from uavq_cli.errors import SessionCorrupt, SessionExists, SessionLocked, SessionNotFound
from uavq_cli.session import (SNAPSHOT_EVERY, SessionLock, create_session, list_sessions, open_for_training,
                              open_session)

from conftest import chained_line, step_lines


def _lines(path):
    return path.read_bytes().splitlines(keepends=True)


def test_create_then_load_round_trip(root):
    cfg = SessionConfig.model_validate({"grid": {"width": 4, "height": 3, "goal": [4, 3], "obstacles": [[2, 2]]},
                                        "learning": {"seed": 7, "epsilon": 0.3}})
    path = create_session(root, "s", cfg)
    assert sorted(os.listdir(path)) == ["config.json", "journal.jsonl", "q-000000.npy", "state.json"]
    assert sorted(os.listdir(root)) == ["s"]  # no temp folder left behind
    s = load(root)
    assert s.config == cfg
    assert s.q.shape == (4, 3, 4) and not s.q.any()
    assert (s.episode, s.k, s.cell, s.total_steps, s.episodes, s.vehicle) == (1, 0, (1, 1), 0, [], None)
    assert s.rng.bit_generator.state == np.random.default_rng(7).bit_generator.state
    assert s.warnings == [] and list_sessions(root) == ["s"]


def test_existing_session_needs_force(root):
    make_session(root)
    train_here(root, episodes=1)
    with pytest.raises(SessionExists, match="--force"):
        make_session(root)
    create_session(root, "s", SessionConfig(), force=True)
    s = load(root)
    assert s.total_steps == 0 and step_lines(root / "s" / "journal.jsonl") == []
    assert sorted(os.listdir(root)) == ["s"]


def test_force_never_replaces_a_session_in_training(root):
    make_session(root)
    with open_for_training(root, "s"):
        with pytest.raises(SessionLocked):
            create_session(root, "s", SessionConfig(), force=True)
    assert load(root).config == SessionConfig()


@pytest.mark.parametrize("name", ["nope", "../x", ".hidden", "a/b", ""])
def test_unknown_or_bad_names(root, name):
    with pytest.raises(SessionNotFound):
        open_session(root, name)
    with pytest.raises(SessionNotFound):
        open_for_training(root, name)


def test_every_step_is_journalled_and_reload_is_exact(root):
    make_session(root, learning={"seed": 3})
    mem, result = train_here(root, episodes=3)
    j = root / "s" / "journal.jsonl"
    recs = [json.loads(line[9:]) for line in step_lines(j)]
    assert len(recs) == mem["total_steps"] == result.steps == sum(e["steps"] for e in mem["episodes"])
    assert [(r["episode"], r["k"]) for r in recs][:3] == [(1, 0), (1, 1), (1, 2)]
    assert sum(r["done"] for r in recs) == 3 and result.episodes_finished == [1, 2, 3]
    s = load(root)
    assert_same_state(state_of(s), mem)
    g = np.random.default_rng()
    g.bit_generator.state = mem["rng"]
    assert s.rng.random(3).tolist() == g.random(3).tolist()  # the reloaded generator continues exactly


def test_snapshot_plus_replay_equals_memory(root):
    make_session(root, learning={"seed": 1})
    # past the 1000-step snapshot, then "die" before the final checkpoint: replay covers the rest
    mem, result = train_here(root, episodes=10_000, max_steps=SNAPSHOT_EVERY + 137, checkpoint="due")
    st = json.loads((root / "s" / "state.json").read_text())
    assert st["generation"] == 1 and st["journal_records"] == 1 + SNAPSHOT_EVERY   # the header, then the steps
    assert len(step_lines(root / "s" / "journal.jsonl")) == SNAPSHOT_EVERY + 137
    assert_same_state(state_of(load(root)), mem)
    assert sorted(p.name for p in (root / "s").glob("q-*.npy")) == ["q-000001.npy"]  # the old table is gone


def test_journal_only_replay_equals_memory(root):
    make_session(root, learning={"seed": 2})
    mem, _ = train_here(root, episodes=2, max_steps=40, checkpoint="never")
    assert json.loads((root / "s" / "state.json").read_text())["journal_records"] == 1  # the header
    assert_same_state(state_of(load(root)), mem)
    again, _ = train_here(root, episodes=1, max_steps=5)  # and training continues from the replayed state
    assert again["total_steps"] == mem["total_steps"] + 5


def test_torn_half_line_is_the_step_in_flight(root):
    """Chop the last journal line in half (a crash mid-append): that step is lost, then flown again the same."""
    make_session(root, learning={"seed": 4})
    full, _ = train_here(root, episodes=1, max_steps=30, checkpoint="never")
    j = root / "s" / "journal.jsonl"
    original = j.read_bytes()
    last = _lines(j)[-1]
    j.write_bytes(original[:-len(last) // 2])
    ro = load(root)
    assert ro.total_steps == 29 and len(ro.warnings) == 1 and "incomplete line" in ro.warnings[0]
    assert "journal.jsonl" in ro.warnings[0]
    assert j.read_bytes() == original[:-len(last) // 2]      # a reader never writes
    with open_for_training(root, "s") as s:
        assert len(s.warnings) == 1 and "recovered from a torn last line" in s.warnings[0]
        assert s.total_steps == 29
    assert j.read_bytes() == original[:-len(last)]            # the writer truncated the torn tail
    after, _ = train_here(root, episodes=1, max_steps=1)
    assert j.read_bytes() == original                          # the lost step, flown again, is the same step
    assert_same_state(after, full)


@pytest.mark.parametrize("garbage", [b"garbage without newline", b"0badc0de {\"t\":\"step\"", b"{\"t\""])
def test_torn_garbage_tail(root, garbage):
    make_session(root)
    mem, _ = train_here(root, episodes=1)
    j = root / "s" / "journal.jsonl"
    good = j.read_bytes()
    with open(j, "ab") as fh:
        fh.write(garbage)
    ro = load(root)
    assert_same_state(state_of(ro), mem)
    assert ro.warnings and "ignored" in ro.warnings[0]
    with open_for_training(root, "s") as s:
        assert s.warnings and "recovered" in s.warnings[0] and f"{len(garbage)} bytes" in s.warnings[0]
    assert j.read_bytes() == good
    assert load(root).warnings == []


def test_status_reports_a_torn_tail(root, cli):
    make_session(root)
    train_here(root, episodes=1)
    with open(root / "s" / "journal.jsonl", "ab") as fh:
        fh.write(b"12345678 {\"half")
    r = cli("status", "s", "--json")
    assert r.exit_code == 0
    assert "incomplete line" in json.loads(r.stdout)["warnings"][0]


def _journal_past_snapshot(root, steps=12):
    make_session(root)
    train_here(root, episodes=5, max_steps=steps, checkpoint="never")
    return root / "s" / "journal.jsonl"


def test_corrupted_middle_line_names_journal_and_line(root, cli):
    j = _journal_past_snapshot(root)
    lines = _lines(j)
    lines[4] = lines[4].replace(b'"r":-1.0', b'"r":-2.0')
    assert lines[4] != _lines(j)[4]
    j.write_bytes(b"".join(lines))
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt) as info:
            opener(root, "s")
        msg = str(info.value)
        assert "journal.jsonl: line 5 " in msg and "\n" not in msg
    assert j.read_bytes() == b"".join(lines)   # nothing "repaired" it away
    assert_one_line_error(cli("status", "s"), code=1, contains="journal.jsonl: line 5")
    assert_one_line_error(cli("train-episode", "s", "--quiet"), code=1, contains="line 5")


def test_corrupt_line_inside_the_snapshot_shows_in_the_history(root):
    make_session(root)
    train_here(root, episodes=1)                      # the final checkpoint covers the whole journal
    j = root / "s" / "journal.jsonl"
    lines = _lines(j)
    lines[1] = lines[1][:20] + b"X" + lines[1][21:]
    j.write_bytes(b"".join(lines))
    s = load(root)                                    # the state comes from the snapshot
    with pytest.raises(SessionCorrupt, match="line 2 "):
        list(s.read_steps())                          # but the history is never served damaged


def test_valid_line_that_does_not_follow_on(root):
    j = _journal_past_snapshot(root)
    lines = _lines(j)
    j.write_bytes(b"".join(lines) + chained_line(json.loads(lines[-1][9:]), lines[-1]))  # a duplicated step, chain-valid
    with pytest.raises(SessionCorrupt, match=rf"line {len(lines) + 1}: .*does not follow on"):
        open_session(root, "s")
    bad = json.loads(lines[-1][9:])
    bad.update({"episode": bad["episode"], "k": bad["k"] + 1, "s": bad["s2"], "a": 0, "s2": [9, 9]})
    from uavq_cli.storage import encode_record

    forged = chained_line(bad, lines[-1])
    j.write_bytes(b"".join(lines) + forged + chained_line(json.loads(lines[1][9:]), forged))
    with pytest.raises(SessionCorrupt, match="cannot lead to|does not follow on"):
        open_session(root, "s")


def _mangle_state(root, fn):
    """Hand-edit state.json as a session from before checksums (no state_sha256) would allow."""
    p = root / "s" / "state.json"
    data = json.loads(p.read_text())
    data.pop("state_sha256")
    out = fn(data)
    p.write_text(out if isinstance(out, str) else json.dumps(data))


MANGLERS = {
    "bad json": (lambda d: '{"generation": 1,', "not valid JSON"),
    "empty": (lambda d: "", "empty"),
    "a list": (lambda d: "[1, 2, 3]", "expected a JSON object"),
    "wrong type": (lambda d: d.update(episode="three"), "episode"),
    "missing key": (lambda d: d.pop("rng"), "rng"),
    "cell off grid": (lambda d: d.update(cell=[9, 9]), "9,9"),
    "q_file escapes": (lambda d: d.update(q_file="../config.json"), "q_file"),
    "offset past the journal": (lambda d: d.update(journal_offset=10**9), "journal.jsonl"),
    "negative count": (lambda d: d.update(total_steps=-1), "total_steps"),
    "not a state file": (lambda d: d.update(format="other"), "state.json"),
}


@pytest.mark.parametrize("case", sorted(MANGLERS))
def test_mangled_state_json_is_one_line(root, cli, case):
    make_session(root)
    train_here(root, episodes=1)
    fn, why = MANGLERS[case]
    _mangle_state(root, fn)
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt) as info:
            opener(root, "s")
        msg = str(info.value)
        assert why in msg and "\n" not in msg
        assert "state.json" in msg or "journal.jsonl" in msg
    line = assert_one_line_error(cli("status", "s"), code=1, contains=why)
    assert "state.json" in line or "journal.jsonl" in line
    SessionLock(root / "s", "s").release()  # a failed open never keeps the lock


@pytest.mark.parametrize("case", ["missing", "bad json", "schema", "bad value"])
def test_bad_config_json(root, cli, case):
    make_session(root)
    p = root / "s" / "config.json"
    if case == "missing":
        p.unlink()
    elif case == "bad json":
        p.write_text("{nope")
    elif case == "schema":
        p.write_text(json.dumps({**json.loads(p.read_text()), "schema_version": 99}))
    else:
        d = json.loads(p.read_text())
        d["learning"]["alpha"] = 5
        p.write_text(json.dumps(d))
    with pytest.raises(SessionCorrupt, match="config.json"):
        open_session(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains="config.json")
    assert_one_line_error(cli("train-episode", "s"), code=1, contains="config.json")


@pytest.mark.parametrize("case", ["missing", "garbled", "truncated", "wrong shape", "nan", "pickled"])
def test_bad_q_table(root, cli, case):
    make_session(root)
    train_here(root, episodes=1)
    q_file = json.loads((root / "s" / "state.json").read_text())["q_file"]
    p = root / "s" / q_file
    if case in ("wrong shape", "nan", "pickled"):  # the checks behind the checksum, as for an older session
        _mangle_state(root, lambda d: d.pop("q_sha256") and None)
    if case == "missing":
        p.unlink()
    elif case == "garbled":
        p.write_bytes(os.urandom(300))
    elif case == "truncated":
        p.write_bytes(p.read_bytes()[:200])
    elif case == "wrong shape":
        np.save(p, np.zeros((3, 3, 4)))
    elif case == "nan":
        q = np.load(p)
        q[1, 1, 1] = np.nan
        np.save(p, q)
    else:
        np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt) as info:
            opener(root, "s")
        assert q_file in str(info.value) and "\n" not in str(info.value)
        why = {"wrong shape": "shape", "nan": "NaN", "pickled": "not a readable", "garbled": "checksum",
               "truncated": "checksum"}.get(case, case)
        assert why in str(info.value)
    assert_one_line_error(cli("show-q", "s"), code=1, contains=q_file)


def test_journal_truncated_before_the_snapshot(root, cli):
    make_session(root)
    train_here(root, episodes=1)
    j = root / "s" / "journal.jsonl"
    j.write_bytes(b"".join(_lines(j)[:3]))
    with pytest.raises(SessionCorrupt, match=r"journal\.jsonl: shorter .* truncated"):
        open_for_training(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains="journal.jsonl")
    j.unlink()
    assert_one_line_error(cli("status", "s"), code=1, contains="journal.jsonl: missing")


def test_second_trainer_in_the_same_process_is_refused(root):
    make_session(root)
    first = open_for_training(root, "s")
    try:
        with pytest.raises(SessionLocked, match=rf"in use by process {os.getpid()}"):
            open_for_training(root, "s")
        assert load(root).total_steps == 0   # readers are not locked out
    finally:
        first.close()
    with open_for_training(root, "s"):        # released on close
        pass


def _wait_for(pred, timeout=60.0):  # a deadline for the event, generous under load
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_lock_against_a_live_trainer_dies_with_it(root, cli):
    make_session(root)
    j = root / "s" / "journal.jsonl"
    proc = subprocess.Popen(uavq_argv("train-episode", "s", "-n", "100000", "--quiet"), env=subprocess_env(root),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert _wait_for(lambda: step_lines(j)), "trainer never started"
        line = assert_one_line_error(cli("train-episode", "s", "--quiet"), code=None, contains="in use")
        assert f"process {proc.pid}" in line
        assert_one_line_error(cli("fly-policy", "s"), code=None, contains="in use")
        assert_one_line_error(cli("init", "s", "--force"), code=None, contains="in use")
        assert cli("status", "s", "--json").exit_code == 0   # reading while it trains is fine
        with pytest.raises(SessionLocked):
            open_for_training(root, "s")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with open_for_training(root, "s") as s:   # the kernel dropped the flock with its holder
        assert s.total_steps == len(step_lines(j)) > 0
        assert s.warnings == []
    r = cli("train-episode", "s", "--quiet", "--max-steps", "3")
    assert r.exit_code == 0, r.output


def test_step_record_and_snapshot_cadence_do_not_grow_with_the_table(root):
    """What a step writes does not grow with the table: the same journal line, and no snapshot of a big
    table before its replay would cost more than writing it. (The step's *time* against the table size
    is a benchmark, bench/bench_core.py, not a timed test.)"""
    make_session(root, name="small")
    make_session(root, name="big", grid={"width": 200, "height": 200, "goal": [200, 200]})
    seen = {}
    for name in ("small", "big"):
        gens = []

        class Generations(TrainingCallback):
            def on_step(self, session, record, gens=gens):
                gens.append(session.generation)

        train_here(root, name, episodes=10_000, max_steps=SNAPSHOT_EVERY + 1, checkpoint="due", callback=Generations())
        lines = step_lines(root / name / "journal.jsonl")
        assert len(lines) == SNAPSHOT_EVERY + 1
        seen[name] = (np.mean([len(x) for x in lines]), gens)
    small_len, small_gens = seen["small"]
    big_len, big_gens = seen["big"]
    assert 0.7 < big_len / small_len < 1.4, (big_len, small_len)
    # 5x5: snapshot at step 1000; 200x200 (160 000 values): not before 160000 // 64 = 2500 steps
    assert small_gens[SNAPSHOT_EVERY - 2] == 0 and small_gens[SNAPSHOT_EVERY - 1] == 1
    assert set(big_gens) == {0}


def test_readers_never_see_a_broken_session_while_a_trainer_runs(root):
    """status/show-q open read-only with no lock while snapshots are replaced and lines appended under them."""
    make_session(root)
    j = root / "s" / "journal.jsonl"
    proc = subprocess.Popen(uavq_argv("train-episode", "s", "-n", "100000", "--quiet"), env=subprocess_env(root),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen, gens = [], set()
    try:
        assert _wait_for(lambda: step_lines(j)), "trainer never started"
        deadline = time.monotonic() + 20
        # run past at least one periodic snapshot (a new q file replaces the old one under the reader)
        while time.monotonic() < deadline and (len(gens) < 2 or len(seen) < 20):
            s = open_session(root, "s")
            s.close()
            assert s.total_steps >= (seen[-1] if seen else 0)
            assert all("incomplete line" in w for w in s.warnings), s.warnings
            seen.append(s.total_steps)
            gens.add(s.generation)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(gens) >= 2 and seen[-1] > seen[0]


def test_sigkilled_init_never_leaves_a_half_session(root):
    """create_session builds the folder beside the root and renames it in: a kill leaves all or nothing."""
    rnd = __import__("random").Random(5)
    for _ in range(4):
        proc = subprocess.Popen(uavq_argv("init", "big", "--grid", "1000x1000", "--force"), env=subprocess_env(root),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rnd.uniform(0.25, 0.6))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        if (root / "big").exists():
            s = load(root, "big")      # complete, never half
            assert s.q.shape == (1000, 1000, 4) and s.total_steps == 0
            assert list_sessions(root) == ["big"]
        else:
            assert list_sessions(root) == []
    create_session(root, "big", SessionConfig(), force=True)
    assert load(root, "big").q.shape == (5, 5, 4)


def test_temp_files_left_by_a_killed_writer_are_cleaned_by_the_next_trainer(root):
    make_session(root)
    d = root / "s"
    # what a SIGKILL mid-snapshot leaves behind (pid 2**22 + 1 is above any default pid_max: never alive)
    (d / f".q-000001.npy.tmp-{2**22 + 1}").write_bytes(b"\x93NUMPY half")
    (d / f".state.json.tmp-{2**22 + 1}").write_text('{"half": ')
    train_here(root, episodes=1)
    assert sorted(p.name for p in d.iterdir() if p.name.startswith(".")) == []


def test_an_io_error_removing_the_previous_q_table_is_one_warning_and_training_goes_on(root, cli, monkeypatch):
    """EIO cannot be produced without failing hardware, so os.unlink is monkeypatched in-process to raise it
    for the previous Q-table's path only. The new snapshot is committed by then: a warning, not an error."""
    make_session(root)
    old = root / "s" / "q-000000.npy"
    real_unlink = os.unlink

    def unlink(path, *args, **kwargs):
        if os.fspath(path) == str(old):
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        return real_unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", unlink)
    r = cli("train-episode", "s", "--max-steps", "3", "--quiet")
    assert r.exit_code == 0, r.output
    assert "stopped after 3 steps" in r.stdout
    assert [ln for ln in r.stderr.splitlines() if ln.strip()] == [
        f"{old}: removing the previous Q-table failed (Input/output error); the new snapshot (q-000001.npy) is "
        f"committed, and the next trainer removes the leftover"]
    assert json.loads((root / "s" / "state.json").read_text())["q_file"] == "q-000001.npy" and old.exists()
    monkeypatch.undo()
    assert load(root).total_steps == 3
    train_here(root, max_steps=1)                          # the next trainer removes the leftover
    assert not old.exists() and load(root).total_steps == 4


@pytest.mark.parametrize("file", ["config.json", "state.json"])
def test_non_utf8_bytes_in_a_session_file_name_the_file(root, cli, file):
    make_session(root)
    p = root / "s" / file
    p.write_bytes(p.read_bytes().replace(b'"', b'\xff"', 1))
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt, match=rf"{file}: not UTF-8"):
            opener(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains=f"{file}: not UTF-8")


def test_deleting_or_replacing_the_lock_file_does_not_let_a_second_trainer_in(root, cli):
    """The folder's flock decides, so ``rm sessions/s/lock`` under a live trainer changes nothing."""
    make_session(root)
    d, j = root / "s", root / "s" / "journal.jsonl"
    proc = subprocess.Popen(uavq_argv("train-episode", "s", "-n", "100000", "--quiet"), env=subprocess_env(root),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert _wait_for(lambda: step_lines(j)), "trainer never started"
        (d / "lock").unlink()
        assert_one_line_error(cli("train-episode", "s", "--quiet", "--max-steps", "5"), code=None,
                              contains=f"in use by process {proc.pid}")  # the kernel's holder, not the file's
        second = subprocess.run(uavq_argv("train-episode", "s", "--quiet", "--max-steps", "5"),
                                env=subprocess_env(root), capture_output=True, text=True, timeout=60)
        assert second.returncode == 1 and "in use" in second.stderr, second.stderr
        (d / "lock").write_text("")               # a fresh file at the path: still refused
        with pytest.raises(SessionLocked):
            open_for_training(root, "s")
        assert_one_line_error(cli("init", "s", "--force"), code=None, contains="in use")
        size = j.stat().st_size
        assert _wait_for(lambda: j.stat().st_size > size), "the first trainer stopped"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # one writer all along: every line checks and follows on (at most a torn tail from the SIGKILL)
    s = load(root)
    assert all("incomplete line" in w for w in s.warnings), s.warnings
    from uavq_cli.storage import read_journal

    assert s.total_steps == len(read_journal(j).records) - 1 > 0   # (and the header)
    with open_for_training(root, "s") as again:   # and the folder lock died with its holder
        assert again.total_steps == s.total_steps


def test_a_complete_last_line_that_fails_its_crc_is_damage_not_a_torn_write(root, cli):
    """A newline is the last byte a write puts down: a whole line that fails its CRC was committed and
    then damaged (on a drone, that move was flown), so it is never dropped as 'not committed'."""
    j = _journal_past_snapshot(root)
    lines = _lines(j)
    lines[-1] = lines[-1].replace(b'"r":-1.0', b'"r":-7.0')
    j.write_bytes(b"".join(lines))
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt, match=rf"line {len(lines)} fails its checksum"):
            opener(root, "s")
    assert j.read_bytes() == b"".join(lines)          # the trainer did not truncate it away
    assert_one_line_error(cli("train-episode", "s", "--quiet"), code=1, contains=f"line {len(lines)}")


def _trained_with_snapshot(root, episodes=2):
    make_session(root)
    train_here(root, episodes=episodes)           # the final checkpoint covers the whole journal
    st = json.loads((root / "s" / "state.json").read_text())
    return root / "s" / "journal.jsonl", st


def test_journal_cut_at_a_line_end_before_the_snapshot_offset_is_damage(root, cli):
    j, st = _trained_with_snapshot(root)
    lines = _lines(j)
    j.write_bytes(b"".join(lines[:-1]))            # one committed line gone, cleanly at a line boundary
    with pytest.raises(SessionCorrupt, match="shorter .* truncated"):
        open_session(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains="journal.jsonl")


def test_journal_whose_line_at_the_snapshot_offset_is_another_is_damage(root, cli):
    j, st = _trained_with_snapshot(root)
    lines = _lines(j)
    # drop the last committed line and put a valid line of the same length in its place: the journal has
    # the size the snapshot covers and every line checks, so only the line at the snapshot's offset can tell
    from uavq_cli.storage import encode_record

    gone = lines.pop()
    pad = encode_record({"t": "x", "p": ""})
    pad = chained_line({"t": "x", "p": "a" * (len(gone) - len(pad))}, lines[-1])
    assert len(pad) == len(gone)
    j.write_bytes(b"".join(lines) + pad)
    assert j.stat().st_size == st["journal_offset"]
    with pytest.raises(SessionCorrupt, match="is not the one state.json covers"):
        open_session(root, "s")
    j.write_bytes(b"".join(lines) + b"x" * len(pad))               # the offset falls mid-line
    with pytest.raises(SessionCorrupt, match="do not end in a complete journal line"):
        open_session(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains="journal.jsonl")


@pytest.mark.parametrize("edit", ["total_steps", "episode steps", "ep_return", "rng"])
def test_plausible_edits_to_state_json_are_refused(root, cli, edit):
    make_session(root)
    train_here(root, episodes=2, max_steps=40)
    p = root / "s" / "state.json"
    d = json.loads(p.read_text())
    if edit == "total_steps":
        d["total_steps"] += 1
    elif edit == "episode steps":
        d["episodes"][0]["steps"] -= 1
    elif edit == "ep_return":
        d["ep_return"] = -1.0
    else:
        d["rng"][0] += 1
    p.write_text(json.dumps(d, indent=2, sort_keys=True))
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt, match=r"state\.json: fails its checksum"):
            opener(root, "s")
    assert_one_line_error(cli("status", "s"), code=1, contains="state.json: fails its checksum")


def test_a_flipped_byte_in_the_q_table_is_refused(root, cli):
    make_session(root)
    train_here(root, episodes=1)
    st = json.loads((root / "s" / "state.json").read_text())
    p = root / "s" / st["q_file"]
    q = np.load(p)
    assert q[0, 0, 0] != 0
    raw = bytearray(p.read_bytes())
    raw[-5 * 5 * 4 * 8 + 7] ^= 0x80                      # the sign bit of Q((1,1), North): still a valid .npy
    p.write_bytes(bytes(raw))
    assert np.load(p)[0, 0, 0] == -q[0, 0, 0]
    for opener in (open_session, open_for_training):
        with pytest.raises(SessionCorrupt, match=rf"{st['q_file']}: fails its checksum"):
            opener(root, "s")
    for cmd in (["status", "s"], ["show-q", "s"], ["train-episode", "s", "--quiet"]):
        assert_one_line_error(cli(*cmd), code=1, contains=f"{st['q_file']}: fails its checksum")


def test_a_session_from_before_checksums_loads_trains_and_then_records_them(root):
    make_session(root, name="ref", learning={"seed": 5})
    ref, _ = train_here(root, "ref", episodes=3)
    make_session(root, learning={"seed": 5})
    train_here(root, episodes=1)
    p = root / "s" / "state.json"
    d = json.loads(p.read_text())
    for key in ("state_sha256", "q_sha256", "journal_last_crc32"):   # what an older uavq wrote
        d.pop(key)
    p.write_text(json.dumps(d, indent=2, sort_keys=True))
    assert load(root).total_steps == d["total_steps"]
    after, _ = train_here(root, episodes=2)
    assert_same_state(after, ref)
    assert (root / "s" / "journal.jsonl").read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()
    d = json.loads(p.read_text())
    assert {"state_sha256", "q_sha256", "journal_last_crc32"} <= set(d)


# -- disk errors: one line naming the file, the operation and what is committed ---------------------------
def test_a_full_disk_mid_training_says_what_is_committed_and_resumes_exactly(small_disk, tmp_path, monkeypatch,
                                                                            runner):
    """A real full file system (a tiny tmpfs): the run stops with one line; freeing space and training
    again ends byte-identical to a run that never hit the full disk."""
    from conftest import fill_disk

    from uavq_cli.cli import app
    from uavq_cli.integrity import check_session

    ref_root, root = tmp_path / "ref", small_disk / "sessions"
    ref_root.mkdir(), root.mkdir()
    monkeypatch.setenv("UAVQ_SESSIONS_DIR", str(root))
    make_session(ref_root, learning={"seed": 3})
    ref, _ = train_here(ref_root, episodes=6)
    make_session(root, learning={"seed": 3})
    train_here(root, episodes=1)
    filler = fill_disk(small_disk)
    r = runner.invoke(app, ["train-episode", "s", "-n", "5", "--quiet"])
    line = assert_one_line_error(r, code=1, contains="No space left on device")
    committed = load(root).total_steps
    assert f"{committed} steps committed, the session is consistent" in line, line
    assert "free space and run train-episode again" in line and ".tmp-" not in line
    assert any(f"{root / 's' / f}:" in line for f in ("journal.jsonl", "state.json", "lock")) or \
        "/q-0" in line, line
    assert check_session(root, "s").sound                     # nothing half-written anywhere
    filler.unlink()
    s = load(root)
    train_here(root, episodes=6 - len(s.episodes))
    assert (root / "s" / "journal.jsonl").read_bytes() == (ref_root / "s" / "journal.jsonl").read_bytes()
    assert_same_state(state_of(load(root)), ref)


def test_init_on_a_full_disk_names_the_session_not_its_temp_folder(small_disk, cli):
    from conftest import fill_disk

    fill_disk(small_disk)
    r = cli("init", "big", "--grid", "40x40", "--sessions-dir", small_disk)
    line = assert_one_line_error(r, code=1, contains=f"{small_disk / 'big'}: creating the session failed")
    assert "No space left on device" in line and "nothing was created" in line and ".new-" not in line
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_a_read_only_file_system_refuses_training_in_one_line_and_still_reads(root, cli, read_only_view):
    make_session(root)
    train_here(root, episodes=1, max_steps=9)
    ro = read_only_view(root)
    line = assert_one_line_error(cli("train-episode", "s", "--quiet", "--sessions-dir", ro), code=1,
                                 contains=f"{ro / 's' / 'lock'}: opening the lock file failed (Read-only file system)")
    assert "the session is as the last run left it" in line and "make the file system writable" in line
    assert cli("status", "s", "--sessions-dir", ro).exit_code == 0         # reading needs no writes
    assert cli("check", "s", "--sessions-dir", ro).exit_code == 0
    assert_one_line_error(cli("init", "t", "--sessions-dir", ro), code=1, contains="Read-only file system")
    assert load(root).total_steps == 9


@pytest.mark.parametrize("call,err,words", [("fsync", errno.EIO, "syncing step 4 of episode 1 failed (Input/output error)"),
                                            ("write", errno.EDQUOT, "appending step 4 of episode 1 failed (Disk quota exceeded)")])
def test_a_journal_error_says_the_step_in_flight_was_not_committed(root, monkeypatch, call, err, words):
    make_session(root, learning={"seed": 2})
    ref, _ = train_here(root, "s", episodes=1, max_steps=4)
    from uavq_cli import storage

    real = getattr(os, call)

    def failing(fd, *args):
        if fd == journal_fd[0]:
            raise OSError(err, os.strerror(err))
        return real(fd, *args)

    journal_fd = [-1]
    real_init = storage.Journal.__init__

    def init(self, path, *args):
        real_init(self, path, *args)
        journal_fd[0] = self.fd

    monkeypatch.setattr(storage.Journal, "__init__", init)
    monkeypatch.setattr(storage.os, call, failing)
    from uavq_cli.errors import StorageError

    with pytest.raises(StorageError) as info:
        train_here(root, episodes=1)
    msg = str(info.value)
    assert msg.startswith(f"{root / 's' / 'journal.jsonl'}: {words}"), msg
    assert "4 steps committed, the session is consistent" in msg and "flown but not committed" in msg
    remedy = {errno.EIO: "check the disk", errno.EDQUOT: "free space or raise the quota"}[err]
    assert f"{remedy} and run train-episode again" in msg
    monkeypatch.undo()
    s = load(root)
    assert s.total_steps == 4 and s.warnings == []             # the refused line was taken back out


def test_an_error_opening_the_journal_for_reading_is_one_line_saying_what_is_committed(root, monkeypatch, cli):
    """ENOSPC on open() for reading, monkeypatched for the journal only (a real one cannot be staged, and
    root ignores chmod 000): loading refuses in one line saying nothing was written. A trainer already
    running never reads its journal (a chained journal's snapshot seals the CRC it holds in memory), so
    it trains on."""
    from conftest import failing_to_open_for_reading

    from uavq_cli.backend import make_backend
    from uavq_cli.training import train

    make_session(root)
    train_here(root, max_steps=3)
    journal = root / "s" / "journal.jsonl"
    s = open_for_training(root, "s")                      # loaded before the disk fails
    failing_to_open_for_reading(monkeypatch, journal, errno.ENOSPC)
    try:
        assert train(s, make_backend(s.config), max_steps=2).steps == 2
    finally:
        s.close()
    for cmd in (["status", "s"], ["train-episode", "s", "--quiet"], ["history", "s"]):
        assert_one_line_error(cli(*cmd), code=1, contains=(
            f"{journal}: opening for reading failed (No space left on device); nothing was written, the session is "
            f"as the last run left it; free space and try again"))
    monkeypatch.undo()
    assert load(root).total_steps == 5


def test_writing_the_pid_into_the_lock_on_a_full_disk_says_what_is_committed(root, monkeypatch, cli):
    make_session(root)
    train_here(root, episodes=1, max_steps=6)
    from uavq_cli.session import lock

    def pwrite(fd, data, offset):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(lock.os, "pwrite", pwrite)
    line = assert_one_line_error(cli("train-episode", "s", "--quiet"), code=1,
                                 contains=f"{root / 's' / 'lock'}: writing the trainer's pid failed (No space left")
    assert "6 steps committed, the session is consistent; free space and run train-episode again" in line
    monkeypatch.undo()
    with open_for_training(root, "s"):        # and the failed open kept no lock
        pass


def test_a_replaced_lock_file_does_not_name_a_process_that_is_not_the_holder(root):
    """The refusal named whoever's pid the ``lock`` file held: replaced (``rm lock``, another pid written in
    a new one) under a live trainer, it named a process that holds nothing. It names the kernel's holder of
    the folder's lock."""
    from uavq_cli.errors import SessionLocked
    from uavq_cli.session import SessionLock

    make_session(root)
    d = root / "s"
    holder = SessionLock(d, "s")
    try:
        (d / "lock").unlink()
        (d / "lock").write_text("1\n")                 # pid 1 holds no lock of this session
        with pytest.raises(SessionLocked, match=rf"in use by process {os.getpid()}: one trainer at a time"):
            SessionLock(d, "s")
    finally:
        holder.release()
