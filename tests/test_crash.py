"""The kill-and-resume property, with real processes and real signals.

A session trained with seed S by one uninterrupted ``uavq train-episode -n E`` ends exactly like one whose
trainer is SIGKILLed again and again (during start-up, mid-training, at the very end) and resumed each time
with ``train-episode -n <remaining>``: same Q-table bit for bit, byte-identical journal, same status.
"""

import json
import os
import random
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import assert_same_state, load, make_session, state_of, subprocess_env, train_here, uavq_argv

from uavq_cli.summary import status_data
from uavq_cli.training import TrainingInterrupted
from uavq_cli.session import Session, open_for_training, open_session

pytestmark = pytest.mark.crash



def _run(root, *args, check=True):
    p = subprocess.run(uavq_argv(*args), env=subprocess_env(root), capture_output=True, text=True, timeout=120)
    if check:
        assert p.returncode == 0, (args, p.returncode, p.stderr)
    return p


def _status(root, name):
    s = open_session(root, name)
    s.close()
    d = status_data(s)
    for k in ("session", "path", "warnings"):
        d.pop(k)
    return d


def _line_ends(journal: bytes) -> list[int]:
    ends, pos = [], 0
    for line in journal.splitlines(keepends=True):
        pos += len(line)
        ends.append(pos)
    return ends


def _kill_when(proc, journal, size, extra_s, timeout=60.0):
    """SIGKILL ``proc`` once ``journal`` has reached ``size`` bytes (then ``extra_s`` later); False if it
    exited first."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if journal.stat().st_size >= size:
                break
        except FileNotFoundError:
            pass
        time.sleep(0.0005)
    if extra_s:
        time.sleep(extra_s)
    if proc.poll() is not None:
        return False
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return True


# seed 0 over 45 episodes is 1148 steps: the kills straddle the periodic snapshot at step 1000
# with planning, the model is rebuilt from the journal and every replayed step re-plans (snapshots every 100)
# (one seed per kind of session: a second paper seed, 7 over 20 episodes, added a kill schedule but no code
# path, for 20-80 s of a 2-core suite)
@pytest.mark.parametrize("seed,episodes,planning", [(0, 45, None), (3, 40, {"mode": "sweep", "steps": 0}),
                                                    (4, 40, {"mode": "dyna", "steps": 20})])
def test_sigkill_and_resume_equals_an_uninterrupted_run(root, cli, seed, episodes, planning):
    extra = {} if planning is None else {"planning": planning}
    _sigkill_and_resume(root, cli, seed, episodes, extra, (4, 5))


# a room with altitude levels: 3-element cells and positions in the journal, a (4, 4, 3, 6) Q-table, with
# planning (the paper's algorithm in 3-D adds no path the dyna session does not take: the same journal
# records, replay and snapshots, without the model)
@pytest.mark.parametrize("seed,episodes,planning", [(2, 25, {"mode": "dyna", "steps": 10})])
def test_sigkill_and_resume_equals_an_uninterrupted_run_in_3d(root, cli, seed, episodes, planning):
    extra = {"grid": {"width": 4, "height": 4, "levels": 3, "start": [1, 1, 1], "goal": [4, 4, 3]}}
    if planning is not None:
        extra["planning"] = planning
    _sigkill_and_resume(root, cli, seed, episodes, extra, (4, 3, 3))
    assert b'"s":[1,1,1]' in (root / "ref" / "journal.jsonl").read_bytes()
    assert load(root, "ref").q.shape == (4, 4, 3, 6)


# a team of three (docs/teams.md): one journal of tagged records, rounds whose first record names the moves
# still in flight, return records; a kill between a round's commits leaves moves a resume flies again exactly
@pytest.mark.parametrize("seed,episodes,planning", [(2, 30, {"mode": "rmax"})])
def test_sigkill_and_resume_equals_an_uninterrupted_run_for_a_team(root, cli, seed, episodes, planning):
    extra = {"team": {"vehicles": 3, "starts": [[5, 1], [1, 5]]}}
    if planning is not None:
        extra.update(planning=planning, learning={"seed": seed, "epsilon": 0.0})
    _sigkill_and_resume(root, cli, seed, episodes, extra, (4, 5))
    recs = (root / "ref" / "journal.jsonl").read_bytes()
    assert b'"vehicle":3' in recs and b'"t":"return"' in recs and b'"plan":' in recs
    from uavq_cli.integrity import check_session

    assert all(f.status == "ok" for f in check_session(root, "crash").findings)

    # A kill between a round's commits, made certain: whether a random SIGKILL lands inside a round or
    # between two is a race with the trainer's fsyncs (in one loaded full run all six landed between rounds).
    # What such a kill leaves is a journal ending on a round's first commit (which names the moves still in
    # flight) past the last snapshot: train to the round before, stopped at its end (--max-steps), append the
    # reference's next record as the killed trainer's fsync left it, and the next train-episode must fly
    # exactly the moves in flight and end byte for byte as the uninterrupted run.
    lines = recs.splitlines(keepends=True)
    cut = next(i for i in range(2, len(lines)) if b'"plan":[[' in lines[i] and b'"t":"step"' in lines[i - 1])
    steps_before = sum(b'"t":"step"' in ln for ln in lines[:cut])
    make_session(root, name="mid", **{"learning": {"seed": seed}, **extra})
    _run(root, "train-episode", "mid", "-n", episodes, "--max-steps", steps_before, "--quiet")
    journal = root / "mid" / "journal.jsonl"
    assert journal.read_bytes() == b"".join(lines[:cut])  # stopped at the end of the round before
    with open(journal, "ab") as f:
        f.write(lines[cut])
    with open_for_training(root, "mid") as s:
        assert s.pending  # the round's other moves, in flight when it was "killed"
    while (left := episodes - _status(root, "mid")["episodes_completed"]) > 0:
        _run(root, "train-episode", "mid", "-n", left, "--quiet")
    assert journal.read_bytes() == recs
    assert all(f.status == "ok" for f in check_session(root, "mid").findings)


def _sigkill_and_resume(root, cli, seed, episodes, extra, probe_cell):
    extra = {"learning": {"seed": seed}, **extra}
    make_session(root, name="ref", **extra)
    make_session(root, name="crash", **extra)
    _run(root, "train-episode", "ref", "-n", episodes, "--quiet")
    ref_journal = (root / "ref" / "journal.jsonl").read_bytes()
    ends = _line_ends(ref_journal)
    total = len(ends)
    assert total > 300

    rnd = random.Random(1000 + seed)
    # the kill plan: one during start-up (a pure delay), several at random steps mid-training, one as the
    # last step lands (the final checkpoint and exit), each with a small random extra delay
    plan = [("delay", rnd.uniform(0.0, 0.1))]
    seg = total // 5
    plan += [("step", rnd.randint(i * seg + 1, (i + 1) * seg - 20)) for i in range(5)]
    plan.append(("step", total))
    journal = root / "crash" / "journal.jsonl"
    outcomes = []
    for kind, value in plan:
        before = _status(root, "crash")
        remaining = episodes - before["episodes_completed"]
        if remaining == 0:
            break
        proc = subprocess.Popen(uavq_argv("train-episode", "crash", "-n", remaining, "--quiet"),
                                env=subprocess_env(root), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if kind == "delay":
            time.sleep(value)
            killed = proc.poll() is None
            if killed:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        else:
            killed = _kill_when(proc, journal, ends[value - 1], rnd.uniform(0.0, 0.004))
        err = proc.stderr.read().decode()
        proc.stderr.close()
        if not killed:
            assert proc.returncode == 0, err
        after = _status(root, "crash")
        # after every kill: the session loads, its journal is a prefix of the reference (a SIGKILL can cut
        # a write short: then the torn tail is ignored by readers and recovered by the next trainer)
        data = journal.read_bytes()
        assert ref_journal.startswith(data)
        # (the header, then steps; a team's journal holds its vehicles' flights back too). The counts are of
        # whole lines: Linux ends a write that a SIGKILL interrupts at a page boundary, so a long line can be
        # torn (seen: a 307200-byte journal, 75 pages of tmpfs, ending mid-trajectory)
        whole = data[:data.rfind(b"\n") + 1]
        assert after["total_steps"] == whole.count(b'{"t":"step"'), (after["total_steps"], len(data), data[-80:])
        assert whole.count(b"\n") - 1 == whole.count(b'{"t":"step"') + whole.count(b'{"t":"return"')
        with open_for_training(root, "crash") as s:
            now = journal.read_bytes()
            assert s.total_steps == after["total_steps"] and now.endswith(b"\n")
            in_flight = list(s.pending)
        outcomes.append((kind, killed, before, after, in_flight))

    while True:  # resume until all E episodes are done
        d = _status(root, "crash")
        remaining = episodes - d["episodes_completed"]
        if remaining == 0:
            break
        _run(root, "train-episode", "crash", "-n", remaining, "--quiet")

    # the property: bit-identical Q-table, byte-identical history, same status
    assert journal.read_bytes() == ref_journal
    ref, crash = load(root, "ref"), load(root, "crash")
    assert_same_state(state_of(crash), state_of(ref))
    assert _status(root, "crash") == _status(root, "ref")
    q_ref = json.loads(cli("show-q", "ref", "--format", "json").stdout)
    q_crash = json.loads(cli("show-q", "crash", "--format", "json").stdout)
    key = ",".join(map(str, probe_cell))
    assert q_crash == q_ref and q_ref["q"][key] == ref.q[tuple(c - 1 for c in probe_cell)].tolist()
    st = json.loads((root / "ref" / "state.json").read_text())
    assert np.array_equal(np.load(root / "ref" / st["q_file"]), ref.q)
    st = json.loads((root / "crash" / "state.json").read_text())
    if st["journal_records"] == total:  # the last run checkpointed: its table file is the whole truth
        assert np.array_equal(np.load(root / "crash" / st["q_file"]), ref.q)

    # the kills really landed where they were meant to
    startup = [o for o in outcomes if o[0] == "delay" and o[1] and o[3]["total_steps"] == o[2]["total_steps"]]
    mid = [o for o in outcomes if o[1] and 0 < o[3]["total_steps"] - o[2]["total_steps"]
           and (o[3]["in_progress"] is not None or 0 < o[3]["episodes_completed"] < episodes)]
    assert startup, outcomes
    assert len(mid) >= 3, [(o[0], o[1], o[3]["total_steps"]) for o in outcomes]
    assert any(o[3]["in_progress"] is not None for o in mid)   # some kills stopped an episode half-way
    return outcomes


def test_ctrl_c_exits_130_with_one_line_and_resumes_exactly(root):
    make_session(root, name="ref", learning={"seed": 3})
    ref, _ = train_here(root, "ref", episodes=10)
    make_session(root, learning={"seed": 3})
    journal = root / "s" / "journal.jsonl"
    proc = subprocess.Popen(uavq_argv("train-episode", "s", "-n", "10", "--quiet"), env=subprocess_env(root),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while journal.stat().st_size < 30_000 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.002)
        assert proc.poll() is None, "finished before the Ctrl-C"
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "interrupt" in lines[0], err
    assert "Traceback" not in err
    s = load(root)
    assert s.warnings == [] and 0 < s.total_steps == len(journal.read_bytes().splitlines()) - 1 < ref["total_steps"]
    st = json.loads((root / "s" / "state.json").read_text())
    # Ctrl-C checkpoints on the way out (a step whose fsync had just returned is replayed from the journal)
    assert s.total_steps <= st["journal_records"] <= s.total_steps + 1   # (records: the header and the steps)
    _run(root, "train-episode", "s", "-n", 10 - len(s.episodes), "--quiet")
    assert journal.read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()
    assert_same_state(state_of(load(root)), ref)


def _interrupt_commit(monkeypatch, where: str, at_k: int = 5):
    """Deliver a KeyboardInterrupt (what SIGINT raises) at one point inside Session.commit_step."""
    real_append, real_advance = Session.__dict__["commit_step"].__globals__["Journal"].append, Session._advance
    from uavq_cli import storage

    def append(self, record):
        n = real_append(self, record)
        if where == "after_fsync" and record["k"] == at_k:
            raise KeyboardInterrupt
        return n

    def advance(self, step, *rest, **kw):
        if where == "before_apply" and self.k == at_k:
            raise KeyboardInterrupt
        return real_advance(self, step, *rest, **kw)

    monkeypatch.setattr(storage.Journal, "append", append)
    monkeypatch.setattr(Session, "_advance", advance)


def _ctrl_c_inside_commit(root, monkeypatch, where):
    make_session(root, name="ref", learning={"seed": 6})
    ref, _ = train_here(root, "ref", episodes=2)
    make_session(root, learning={"seed": 6})
    train_here(root, episodes=1, max_steps=3)  # a snapshot exists before the interrupted run
    with monkeypatch.context() as m:
        _interrupt_commit(m, where)
        with pytest.raises(TrainingInterrupted) as ei:
            train_here(root, episodes=2)
    assert ei.value.reason == "interrupted" and "between moves" in str(ei.value)
    s = load(root)
    assert s.total_steps == len((root / "s" / "journal.jsonl").read_bytes().splitlines()) - 1   # (the header)
    after, _ = train_here(root, episodes=2 - len(s.episodes))
    assert_same_state(after, ref)
    assert (root / "s" / "journal.jsonl").read_bytes() == (root / "ref" / "journal.jsonl").read_bytes()


def test_ctrl_c_right_after_the_journal_fsync_loses_nothing(root, monkeypatch):
    _ctrl_c_inside_commit(root, monkeypatch, "after_fsync")


def test_ctrl_c_between_journal_and_memory_loses_nothing(root, monkeypatch):
    _ctrl_c_inside_commit(root, monkeypatch, "before_apply")


# -- a Ctrl-C at every line ----------------------------------------------------------------------------
# A real SIGINT lands between two bytecodes of whatever runs. These tests deliver one, through the very
# handler the session installs, at each distinct line executed by the learning loop and the session code
# (its first and its last execution in the run), and check that the session on disk is then exactly a
# prefix of the uninterrupted run: resuming it ends byte-identical. (The simulator's inner loop is one
# "during the move" case, covered by the real-signal test above.)
_TRACED = ("training.py", "storage.py", "qlearning.py") + tuple(f"session/{m}.py" for m in (
    "core", "lock", "snapshot", "layout", "create"))  # the session package, as session.py was


def _tracer(on_line):
    def local(frame, event, arg):
        if event == "line":
            on_line(frame)
        return local

    def global_(frame, event, arg):
        return local if frame.f_code.co_filename.endswith(_TRACED) else None

    return global_


def _traced(fn, on_line):
    import sys

    sys.settrace(_tracer(on_line))
    try:
        return fn()
    finally:
        sys.settrace(None)


def _sigint_at(n: int):
    """An ``on_line`` that delivers SIGINT, through the installed handler, at the n-th traced line."""
    import sys

    from uavq_cli.session import _HeldInterrupt

    count = [0]

    def on_line(frame):
        count[0] += 1
        if count[0] == n:
            sys.settrace(None)
            frame.f_trace = None
            _HeldInterrupt._handler(signal.SIGINT, frame)  # raises, or holds it off inside a commit

    return on_line


def _prepared(root, name, seed, planning=None):
    make_session(root, name=name, learning={"seed": seed}, **({} if planning is None else {"planning": planning}))
    train_here(root, name, episodes=1, max_steps=3)  # a snapshot and a journal tail exist


# the injections are dealt out to SHARDS test items (every SHARDS-th point each), so that pytest-xdist spreads
# them over its workers instead of one worker running 700 of them while the others finish
SHARDS = 4


@pytest.mark.parametrize("shard", range(SHARDS), ids=lambda k: f"shard{k}")
@pytest.mark.parametrize("planning", [None, {"mode": "sweep", "steps": 3}], ids=["paper", "sweep3"])
def test_ctrl_c_at_any_line_of_the_learning_loop_resumes_exactly(root, planning, shard):
    seed, episodes = 151, 2  # short episodes (16 and 9 steps): mid-episode steps, an episode end, a reposition
    _prepared(root, "ref", seed, planning)
    train_here(root, "ref", episodes=episodes)
    ref_journal = (root / "ref" / "journal.jsonl").read_bytes()
    ref = state_of(load(root, "ref"))

    first, last, seen = {}, {}, [0]

    def record(frame):
        seen[0] += 1
        where = (frame.f_code.co_filename, frame.f_lineno)
        first.setdefault(where, seen[0])
        last[where] = seen[0]

    _prepared(root, "count", seed, planning)
    # Every injection starts from this prepared session. A session's files do not depend on its name, so
    # a byte-for-byte copy of it is the very session _prepared would make again (checked here, file by
    # file), at a tenth of the cost: the 600-odd injections spend their time where the test looks.
    shutil.copytree(root / "count", root / "prepared")
    _prepared(root, "again", seed, planning)
    assert {f.name: f.read_bytes() for f in (root / "again").iterdir()} == \
        {f.name: f.read_bytes() for f in (root / "prepared").iterdir()}
    _traced(lambda: train_here(root, "count", episodes=episodes), record)
    points = sorted(set(first.values()) | set(last.values()))
    assert len(first) > 200 and any(f.endswith("qlearning.py") for f, _ in first)
    points = points[shard::SHARDS]

    interrupted = 0
    for n in points:
        name = f"i{n}"
        shutil.copytree(root / "prepared", root / name)
        try:
            _traced(lambda: train_here(root, name, episodes=episodes), _sigint_at(n))
        except KeyboardInterrupt:
            interrupted += 1
        except TrainingInterrupted as exc:  # it landed during a move
            assert exc.reason == "interrupted", exc
            interrupted += 1
        s = load(root, name)
        journal = (root / name / "journal.jsonl").read_bytes()
        assert ref_journal.startswith(journal) and s.warnings == [] and s.total_steps == journal.count(b"\n") - 1, n
        if len(s.episodes) < episodes:
            train_here(root, name, episodes=episodes - len(s.episodes))
        assert (root / name / "journal.jsonl").read_bytes() == ref_journal, n
        assert_same_state(state_of(load(root, name)), ref)
        shutil.rmtree(root / name)
    assert interrupted == len(points)  # every injection really interrupted the run
