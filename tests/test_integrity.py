"""integrity: ``uavq check`` finds every kind of damage and says nothing of a sound session; ``uavq
rebuild`` rewrites the snapshot from the journal so that show-q and status equal what they were before the
damage, and refuses when it would lose committed steps."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import assert_one_line_error, load, make_session, subprocess_env, train_here, uavq_argv

from uavq_cli.errors import SessionLocked
from uavq_cli.integrity import RebuildRefused, check_session, rebuild_session
from uavq_cli.session import SNAPSHOT_EVERY, open_for_training, state_digest


def _check(cli, name="s"):
    r = cli("check", name, "--json")
    assert r.exit_code in (0, 1), r.output
    d = json.loads(r.stdout)
    assert d["sound"] == (r.exit_code == 0)
    return d


def _statuses(d, file):
    return [f["status"] for f in d["findings"] if f["file"] == file]


def _trained(root, episodes=3, **kw):
    make_session(root, learning={"seed": 4})
    train_here(root, episodes=episodes, **kw)
    return root / "s"


def _views(cli):
    q = cli("show-q", "s", "--format", "json")
    st = cli("status", "s", "--json")
    assert q.exit_code == 0 and st.exit_code == 0, (q.output, st.output)
    status = json.loads(st.stdout)
    status.pop("warnings")
    return q.stdout, status


def test_a_sound_session_checks_clean(root, cli):
    d = _trained(root)
    r = cli("check", "s")
    assert r.exit_code == 0, r.output
    assert "session s is sound" in r.stdout and "damaged" not in r.stdout.lower().replace("is sound", "")
    j = _check(cli)
    assert j["journal_records"] == j["snapshot_records"] == len((d / "journal.jsonl").read_bytes().splitlines())
    assert {f["status"] for f in j["findings"]} == {"ok"}
    assert any("agrees with the journal" in f["detail"] for f in j["findings"])


def test_check_of_a_snapshot_behind_the_journal_after_a_kill(root, cli):
    # past the 1000-step snapshot and no final checkpoint: the snapshot covers 1000 of the records
    make_session(root, learning={"seed": 1})
    train_here(root, episodes=10_000, max_steps=SNAPSHOT_EVERY + 37, checkpoint="due")
    j = _check(cli)
    # (records are lines: the header, then the steps)
    assert j["sound"] and j["snapshot_records"] == 1 + SNAPSHOT_EVERY and j["journal_records"] == 1 + SNAPSHOT_EVERY + 37
    assert j["steps"] == SNAPSHOT_EVERY + 37


def test_a_new_session_checks_clean(root, cli):
    make_session(root)
    assert _check(cli)["sound"]


def test_a_session_from_before_checksums_is_sound_and_says_so(root, cli):
    d = _trained(root)
    p = d / "state.json"
    st = json.loads(p.read_text())
    for key in ("state_sha256", "q_sha256", "journal_last_crc32"):
        st.pop(key)
    p.write_text(json.dumps(st))
    j = _check(cli)
    assert j["sound"]
    notes = [f["detail"] for f in j["findings"] if f["status"] == "note"]
    assert sum("no checksum recorded" in n for n in notes) == 2, notes


def test_a_flipped_q_value_is_found_and_rebuilt_to_what_it_was(root, cli):
    d = _trained(root)
    before = _views(cli)
    q_file = json.loads((d / "state.json").read_text())["q_file"]
    raw = bytearray((d / q_file).read_bytes())
    raw[-5 * 5 * 4 * 8 + 7] ^= 0x80     # Q((1,1), North)'s sign
    (d / q_file).write_bytes(bytes(raw))
    r = cli("check", "s")
    assert r.exit_code == 1 and "DAMAGED" in r.stdout and f"{q_file}: fails its checksum" in r.stdout
    assert_one_line_error(cli("status", "s"), code=1, contains="uavq check s")
    line = assert_one_line_error(cli("show-q", "s"), code=1, contains="uavq rebuild s")
    assert q_file in line
    r = cli("rebuild", "s")
    assert r.exit_code == 0, r.output
    assert "replaced a damaged snapshot" in r.stdout
    assert _views(cli) == before
    assert _check(cli)["sound"]
    assert sorted(p.name for p in d.glob("q-*.npy")) == [json.loads((d / "state.json").read_text())["q_file"]]


def test_a_deleted_snapshot_is_rebuilt_from_the_journal(root, cli):
    d = _trained(root)
    before = _views(cli)
    for p in [d / "state.json", *d.glob("q-*.npy")]:
        p.unlink()
    assert _check(cli)["sound"] is False
    assert cli("rebuild", "s").exit_code == 0
    assert _views(cli) == before
    train_here(root, episodes=1)       # and it trains on from there
    assert _check(cli)["sound"]


def test_a_resealed_edit_still_disagrees_with_the_journal(root, cli):
    """An edit to state.json that recomputes the seal: the replayed journal still tells."""
    d = _trained(root)
    before = _views(cli)
    p = d / "state.json"
    st = json.loads(p.read_text())
    st["episodes"][0]["steps"] += 1
    st["state_sha256"] = state_digest(st)
    p.write_text(json.dumps(st))
    assert load(root).episodes[0].steps == st["episodes"][0]["steps"]   # loading cannot know
    j = _check(cli)
    assert not j["sound"]
    bad = [f for f in j["findings"] if f["status"] == "damaged"]
    assert len(bad) == 1 and bad[0]["file"] == "state.json" and bad[0]["detail"].startswith("episodes differs")
    rebuild_session(root, "s")
    assert _views(cli) == before


def test_a_damaged_journal_line_is_found_and_rebuild_refuses(root, cli):
    d = _trained(root)
    j = d / "journal.jsonl"
    lines = j.read_bytes().splitlines(keepends=True)
    lines[6] = lines[6].replace(b'"r":-1.0', b'"r":-3.0')
    j.write_bytes(b"".join(lines))
    r = cli("check", "s")
    assert r.exit_code == 1 and "journal.jsonl: line 7 fails its checksum" in r.stdout
    line = assert_one_line_error(cli("rebuild", "s"), code=1, contains="line 7")
    assert "needs a sound journal" in line


def test_lost_journal_lines_are_found_and_rebuild_will_not_lose_them_unless_forced(root, cli):
    d = _trained(root)
    j = d / "journal.jsonl"
    lines = j.read_bytes().splitlines(keepends=True)
    j.write_bytes(b"".join(lines[:-5]))
    res = check_session(root, "s")
    assert not res.sound and any("truncated" in f.detail for f in res.findings if f.status == "damaged")
    with pytest.raises(RebuildRefused, match="would lose"):
        rebuild_session(root, "s")
    assert_one_line_error(cli("rebuild", "s"), code=1, contains="--force")
    assert cli("rebuild", "s", "--force").exit_code == 0
    assert load(root).total_steps == len(lines) - 1 - 5 and _check(cli)["sound"]   # (line 1: the header)


def test_a_torn_tail_is_a_note_not_damage(root, cli):
    d = _trained(root)
    with open(d / "journal.jsonl", "ab") as fh:
        fh.write(b"0123abcd {\"t\":\"st")
    j = _check(cli)
    assert j["sound"] and "note" in _statuses(j, "journal.jsonl")
    assert cli("rebuild", "s").exit_code == 0
    assert not (d / "journal.jsonl").read_bytes().endswith(b"st")


def test_a_hand_edited_flight_setting_is_a_note_and_trains(root, cli):
    """backend and mavlink.* are what uavq set changes: edited by hand, the file is validated and trained
    with, check notes it, and the next snapshot seals it."""
    d = _trained(root)
    p = d / "config.json"
    cfg = json.loads(p.read_text())
    cfg["mavlink"]["connect"] = "udpin:0.0.0.0:14551"
    p.write_text(json.dumps(cfg, indent=2))
    j = _check(cli)
    assert j["sound"] and _statuses(j, "config.json") == ["note"]
    assert any("flight settings differ" in f["detail"] for f in j["findings"])
    assert cli("train-episode", "s", "--quiet", "--max-steps", "2").exit_code == 0
    j = _check(cli)
    assert j["sound"] and _statuses(j, "config.json") == ["ok"]        # sealed by the trainer's snapshot


@pytest.mark.parametrize("edit", [("learning", "alpha", 0.2), ("rewards", "goal", 50.0), ("grid", "cell_size_m", 2.0),
                                  ("controller", "kp", 0.5)])
def test_an_edited_learning_setting_is_damage_that_nothing_trains_or_rebuilds_on(root, cli, edit):
    """α 0.1 → 0.2 in config.json (valid, so the model accepts it): the journal was recorded under 0.1,
    and its header seals the settings that shape learning. check says config.json is damaged and does not
    blame state.json; status, train-episode and rebuild refuse in one line; nothing on disk changes."""
    d = _trained(root)
    p = d / "config.json"
    cfg = json.loads(p.read_text())
    section, key, value = edit
    cfg[section][key] = value
    p.write_text(json.dumps(cfg, indent=2))
    files = {f.name: f.read_bytes() for f in d.iterdir()}
    j = _check(cli)
    assert not j["sound"] and _statuses(j, "config.json") == ["damaged"]
    assert "damaged" not in _statuses(j, "state.json")
    assert any("learning settings differ" in f["detail"] for f in j["findings"])
    for argv in (("status", "s"), ("train-episode", "s", "--quiet"), ("show-q", "s")):
        assert_one_line_error(cli(*argv), code=1, contains="config.json: its learning settings differ")
    line = assert_one_line_error(cli("rebuild", "s"), code=1, contains="config.json")
    assert "only from sound files" in line
    assert {f.name: f.read_bytes() for f in d.iterdir()} == files
    cfg[section][key] = json.loads(json.dumps(_default(section, key)))   # put back as it was: sound again
    p.write_text(json.dumps(cfg, indent=2))
    assert _check(cli)["sound"]


def _default(section, key):
    from uavq_cli.config import SessionConfig

    return SessionConfig.model_validate({"learning": {"seed": 4}}).model_dump(mode="json")[section][key]


def test_rebuild_takes_the_lock(root):
    _trained(root, episodes=1)
    with open_for_training(root, "s"):
        with pytest.raises(SessionLocked):
            rebuild_session(root, "s")


def test_rebuild_of_a_sound_session_changes_nothing_but_the_generation(root, cli):
    d = _trained(root)
    before = _views(cli)
    old = json.loads((d / "state.json").read_text())
    res = rebuild_session(root, "s")
    new = json.loads((d / "state.json").read_text())
    assert res.generation == old["generation"] + 1 and res.previous == "the previous snapshot was sound"
    for key in ("generation", "q_file", "state_sha256"):
        old.pop(key), new.pop(key)
    assert new == old and _views(cli) == before
    assert np.array_equal(load(root).q, np.load(d / res.q_file))


def test_rebuild_says_when_the_previous_q_table_could_not_be_removed(root, cli, monkeypatch):
    """The new snapshot is committed; the leftover Q-table is a warning, as a trainer's checkpoint says it
    (before, rebuild dropped the snapshot's own warnings and printed nothing)."""
    from pathlib import Path

    d = _trained(root)
    old = json.loads((d / "state.json").read_text())["q_file"]
    real = Path.unlink

    def unlink(self, *args, **kwargs):
        if self.name == old:
            raise PermissionError(13, "Permission denied")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "unlink", unlink)
    r = cli("rebuild", "s")
    assert r.exit_code == 0, r.output
    assert f"warning: {d / old}: removing the previous Q-table failed (Permission denied)" in r.stderr, r.stderr
    assert (d / old).exists() and check_session(root, "s").sound


def test_check_and_rebuild_of_unknown_or_bad_names(root, cli):
    assert_one_line_error(cli("check", "ghost"), code=2, contains="no session 'ghost'")
    assert_one_line_error(cli("rebuild", "a b"), code=2, contains="not a session name")


def test_check_beside_a_live_trainer_finds_nothing_wrong(root):
    """check takes no lock: while a trainer appends and replaces snapshots under it, it sees a sound
    session every time (at most a line being written, as a note)."""
    make_session(root)
    j = root / "s" / "journal.jsonl"
    proc = subprocess.Popen(uavq_argv("train-episode", "s", "-n", "100000", "--quiet"), env=subprocess_env(root),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (len(seen) < 5 or max(seen) < SNAPSHOT_EVERY):
            report = check_session(root, "s")
            assert report.sound, [f for f in report.findings if f.status == "damaged"]
            seen.append(report.snapshot_records)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(set(seen)) >= 2 or max(seen) >= SNAPSHOT_EVERY, seen   # it did run past a snapshot
    assert j.stat().st_size > 0


@pytest.mark.parametrize("planning", [("none", "0"), ("sweep", "0"), ("dyna", "5"), ("rmax", "0")])
def test_a_warm_started_planning_session_checks_clean_and_rebuilds_to_what_it_was(root, cli, planning):
    """A session started with ``init --from-session`` does not start from Q₀ = 0: check and rebuild
    replay its journal from the table and model it was started from (warm-q.npy, warm-model.json),
    re-running each step's planning, so a sound one checks clean and a rebuilt one equals the original."""
    mode, steps = planning
    assert cli("init", "src", "--seed", "2").exit_code == 0
    assert cli("train-episode", "src", "-n", "3", "--quiet").exit_code == 0
    r = cli("init", "s", "--seed", "5", "--from-session", "src", "--planning", mode, "--planning-steps", steps)
    assert r.exit_code == 0, r.output
    assert cli("train-episode", "s", "-n", "2", "--quiet").exit_code == 0
    before = _views(cli)
    d = _check(cli)
    assert d["sound"], d["findings"]
    for p in [root / "s" / "state.json", *(root / "s").glob("q-*.npy")]:
        p.unlink()
    assert cli("rebuild", "s").exit_code == 0
    assert _views(cli) == before
    assert _check(cli)["sound"]


def _warm(root, cli, planning=("none", "0")):
    """src trained 3 episodes; s warm-started from it and trained 2."""
    assert cli("init", "src", "--seed", "2").exit_code == 0
    assert cli("train-episode", "src", "-n", "3", "--quiet").exit_code == 0
    r = cli("init", "s", "--seed", "5", "--from-session", "src", "--planning", planning[0],
            "--planning-steps", planning[1])
    assert r.exit_code == 0, r.output
    assert cli("train-episode", "s", "-n", "2", "--quiet").exit_code == 0
    return root / "s"


def _flip_a_warm_value(path):
    q = np.load(path)
    i = tuple(np.argwhere(q != 0)[0])
    q[i] = -q[i]
    np.save(path, q)
    return i


@pytest.mark.parametrize("damage", ["delete", "flip"])
def test_damaged_warm_start_q_is_named_and_never_rebuilt_from(root, cli, damage):
    """warm-q.npy is where the replay starts: deleted, or one value's sign flipped, check names it (and
    does not blame the sound state.json), and rebuild refuses instead of writing a snapshot from it."""
    d = _warm(root, cli)
    if damage == "delete":
        (d / "warm-q.npy").unlink()
    else:
        _flip_a_warm_value(d / "warm-q.npy")
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.name != "lock"}
    j = _check(cli)
    assert not j["sound"] and _statuses(j, "warm-q.npy") == ["damaged"]
    assert "damaged" not in _statuses(j, "state.json")
    detail = next(f["detail"] for f in j["findings"] if f["file"] == "warm-q.npy")
    assert ("missing" if damage == "delete" else "fails its checksum (config.json's warm_start.q_sha256)") in detail
    line = assert_one_line_error(cli("rebuild", "s"), code=1, contains="warm-q.npy")
    assert "only from sound files" in line
    assert {p.name: p.read_bytes() for p in d.iterdir() if p.name != "lock"} == before


@pytest.mark.parametrize("damage", ["delete", "edit"])
def test_damaged_warm_model_stops_a_dyna_session(root, cli, damage):
    """In a dyna session warm-model.json is part of every load's model: deleted or edited, training
    would plan on another model silently; instead every command refuses in one line naming it."""
    d = _warm(root, cli, ("dyna", "5"))
    m = d / "warm-model.json"
    if damage == "delete":
        m.unlink()
    else:
        data = json.loads(m.read_text())
        data["transitions"][0][3] = 55.0                       # a reward the room never gave
        m.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    for argv in (("train-episode", "s", "--quiet"), ("status", "s"), ("rebuild", "s")):
        assert_one_line_error(cli(*argv), code=1, contains="warm-model.json: " +
                              ("missing" if damage == "delete" else "fails its checksum"))
    j = _check(cli)
    assert _statuses(j, "warm-model.json") == ["damaged"] and "damaged" not in _statuses(j, "state.json")


def _recrc(line: bytes) -> bytes:
    """A journal line with its CRC recomputed over its own text alone (what an editor that knows the
    per-line format, but not the chain, writes)."""
    import zlib

    body = line[9:-1]
    return b"%08x %s\n" % (zlib.crc32(body), body)


@pytest.mark.parametrize("where", ["covered", "tail"])
def test_an_edited_line_with_its_crc_recomputed_is_named(root, cli, where):
    """q of one step changed (same length) and that line's own CRC recomputed: the chain still names it,
    before the snapshot's offset (check, history, rebuild) or after it (every command that loads)."""
    if where == "covered":
        d = _trained(root)
    else:
        make_session(root, learning={"seed": 4})
        train_here(root, episodes=3, checkpoint="never")   # every step after the snapshot's offset
        d = root / "s"
    j = d / "journal.jsonl"
    lines = j.read_bytes().splitlines(keepends=True)
    n = 5                                                   # line 6, a step
    assert b'"q":-0.1,' in lines[n]
    lines[n] = _recrc(lines[n].replace(b'"q":-0.1,', b'"q":-0.2,'))
    j.write_bytes(b"".join(lines))
    want = f"journal.jsonl: line {n + 1} was altered"
    jd = _check(cli)
    assert not jd["sound"] and any(want in f["detail"] for f in jd["findings"] if f["status"] == "damaged")
    assert "damaged" not in _statuses(jd, "state.json")
    assert_one_line_error(cli("history", "s"), code=1, contains=want)
    assert_one_line_error(cli("rebuild", "s"), code=1, contains=want)
    if where == "tail":
        for argv in (("status", "s"), ("train-episode", "s", "--quiet")):
            assert_one_line_error(cli(*argv), code=1, contains=want)


def test_a_recomputed_chain_is_caught_by_the_snapshot_seal(root, cli):
    """An edit with every CRC after it recomputed in the chain passes each line's check; the chain value
    state.json sealed at its offset does not match, so check says the covered lines were altered and
    rebuild refuses to adopt them (--force takes the journal as it is)."""
    import zlib

    d = _trained(root)
    j = d / "journal.jsonl"
    lines = j.read_bytes().splitlines(keepends=True)
    lines[5] = lines[5].replace(b'"q":-0.1,', b'"q":-0.2,')
    prev = int(lines[4][:8], 16)
    for i in range(5, len(lines)):
        body = lines[i][9:-1]
        prev = zlib.crc32(body, prev)
        lines[i] = b"%08x %s\n" % (prev, body)
    j.write_bytes(b"".join(lines))
    jd = _check(cli)
    assert not jd["sound"]
    assert any("not the one state.json sealed" in f["detail"] for f in jd["findings"] if f["file"] == "journal.jsonl")
    assert "damaged" not in _statuses(jd, "state.json")
    line = assert_one_line_error(cli("rebuild", "s"), code=1, contains="would adopt the altered lines")
    assert "--force" in line
    assert_one_line_error(cli("status", "s"), code=1, contains="is not the one state.json covers")
    assert cli("rebuild", "s", "--force").exit_code == 0 and _check(cli)["sound"]


def test_a_trainer_whose_folder_is_moved_and_replaced_stops_in_one_line(root, cli):
    """mv s s-moved; cp -a s-moved s while training: the trainer's files now live in s-moved, and a copy
    sits at its path that a second trainer may lock. The trainer notices at its next commit that the
    folder at its path is not the one it opened, and stops, writing nothing into the copy: both folders
    stay sound sessions."""
    import shutil

    from uavq_cli.errors import SessionMoved

    make_session(root, learning={"seed": 4})

    from uavq_cli.training import TrainingCallback

    class MoveTheFolder(TrainingCallback):
        def on_step(self, session, record):
            if session.total_steps == 5:
                os.rename(root / "s", root / "s-moved")
                shutil.copytree(root / "s-moved", root / "s", symlinks=True)

    with pytest.raises(SessionMoved, match=r"no longer the session folder this trainer opened.*5 committed steps "
                                           r"are in the folder it opened \(now .*s-moved\)"):
        train_here(root, episodes=3, callback=MoveTheFolder())
    for name in ("s", "s-moved"):
        report = check_session(root, name)
        assert report.sound and report.steps == 5, (name, report.findings)
    assert cli("train-episode", "s", "--quiet", "--max-steps", "3").exit_code == 0   # the copy trains on


def _as_before_the_chain(d):
    """Rewrite session folder ``d`` as a uavq from before the chained journal wrote it: no header, each
    line's CRC over its own text, state.json's offset, record count and last CRC to match (resealed)."""
    import zlib

    j = d / "journal.jsonl"
    lines = j.read_bytes().splitlines(keepends=True)[1:]
    plain = [b"%08x %s\n" % (zlib.crc32(ln[9:-1]), ln[9:-1]) for ln in lines]
    j.write_bytes(b"".join(plain))
    path = d / "state.json"
    st = json.loads(path.read_text())
    st["journal_records"] -= 1
    st["journal_offset"] = sum(len(ln) for ln in plain[:st["journal_records"]])
    st["journal_last_crc32"] = plain[st["journal_records"] - 1][:8].decode() if st["journal_records"] else None
    st["state_sha256"] = state_digest(st)
    path.write_text(json.dumps(st, indent=2, sort_keys=True) + "\n")


def test_a_journal_from_before_the_chain_loads_trains_and_checks_as_it_always_did(root, cli):
    d = _trained(root)
    before = _views(cli)
    _as_before_the_chain(d)
    assert _views(cli) == before                                         # read as it always was
    j = _check(cli)
    assert j["sound"], j["findings"]
    assert any("from before the chain" in f["detail"] for f in j["findings"] if f["file"] == "journal.jsonl")
    assert cli("train-episode", "s", "--quiet").exit_code == 0           # appends lines of the same format
    j = _check(cli)
    assert j["sound"] and j["journal_records"] == j["steps"] == load(root).total_steps
    first = (d / "journal.jsonl").read_bytes().splitlines()[0]
    assert b'"t":"step"' in first                                        # still no header
    p = d / "config.json"                                                # its seal is the whole file's hash
    cfg = json.loads(p.read_text())
    cfg["learning"]["alpha"] = 0.2
    p.write_text(json.dumps(cfg, indent=2))
    assert_one_line_error(cli("train-episode", "s", "--quiet"), code=1, contains="differs from the file state.json sealed")


def test_train_episode_refuses_a_session_damaged_before_its_snapshot_which_loading_does_not_read(root, cli):
    """Line 11 of a journal the snapshot covers past it: a load replays only the tail after the snapshot,
    so status still reads the session; train-episode checks the whole chain first and refuses, in one line."""
    make_session(root)
    train_here(root, "s", episodes=3)
    d = root / "s"
    j = d / "journal.jsonl"
    assert json.loads((d / "state.json").read_text())["journal_records"] > 11  # the snapshot covers line 11
    lines = j.read_bytes().splitlines(keepends=True)
    assert b'"r":-1.0' in lines[10]
    lines[10] = lines[10].replace(b'"r":-1.0', b'"r":-3.0', 1)
    j.write_bytes(b"".join(lines))
    before = j.read_bytes()
    assert cli("status", "s").exit_code == 0                   # loading does not see it
    line = assert_one_line_error(cli("train-episode", "s", "--quiet"), code=1, contains="line 11")
    assert "not training on it" in line and "uavq check s" in line
    assert j.read_bytes() == before                            # nothing flown, nothing appended
    assert "line 11 fails its checksum" in cli("check", "s").stdout


def test_the_crc_only_pass_counts_every_line_across_any_block_size_and_names_a_damaged_one(root):
    from uavq_cli.errors import SessionCorrupt
    from uavq_cli.storage import verify_journal_crcs

    make_session(root)
    train_here(root, "s", episodes=1)
    j = root / "s" / "journal.jsonl"
    raw = j.read_bytes()
    for block in (7, 100, 1 << 20):
        assert verify_journal_crcs(j, len(raw), True, block) == raw.count(b"\n")
    lines = raw.splitlines(keepends=True)
    lines[2] = lines[2][:20] + (b"0" if lines[2][20:21] != b"0" else b"1") + lines[2][21:]
    j.write_bytes(b"".join(lines))
    with pytest.raises(SessionCorrupt, match="line 3 "):
        verify_journal_crcs(j, len(raw), True, 100)


def test_a_damaged_warm_model_of_a_session_without_planning_is_never_used_or_carried(root, cli):
    """Without planning no load reads warm-model.json, but check calls an edited one damaged: so nothing that
    writes from the session (train-episode's snapshots, rebuild) or carries it into another (init
    --from-session, cp) goes on with it; each refuses in one line naming the file, and writes nothing."""
    d = _warm(root, cli)
    m = d / "warm-model.json"
    data = json.loads(m.read_text())
    data["transitions"][0][3] = 55.0                           # a reward the room never gave
    m.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    assert _statuses(_check(cli), "warm-model.json") == ["damaged"]
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.name != "lock"}
    for argv in (("init", "x", "--from-session", "s", "--planning", "dyna"), ("rebuild", "s"),
                 ("train-episode", "s", "--quiet"), ("cp", "s", "y")):
        assert_one_line_error(cli(*argv), code=1, contains="warm-model.json: fails its checksum")
    assert {p.name: p.read_bytes() for p in d.iterdir() if p.name != "lock"} == before
    assert not (root / "x").exists() and not (root / "y").exists()
    assert cli("status", "s").exit_code == 0                   # a reader that does not use the model still reads


def _rechained_from(jpath, i, edit):
    """Line ``i`` (0-based) of the journal edited by ``edit(record)``, and every CRC from it on recomputed in
    the chain: each line checks, so only a field's own validation can find it."""
    import zlib

    lines = jpath.read_bytes().splitlines(keepends=True)
    rec = json.loads(lines[i][9:-1])
    edit(rec)
    lines[i] = b"00000000 " + json.dumps(rec, separators=(",", ":")).encode() + b"\n"
    prev = int(lines[i - 1][:8], 16)
    for k in range(i, len(lines)):
        body = lines[k][9:-1]
        prev = zlib.crc32(body, prev)
        lines[k] = b"%08x %s\n" % (prev, body)
    jpath.write_bytes(b"".join(lines))


@pytest.mark.parametrize("field,value", [("rng", 2**128), ("rng", -1), ("q", float("nan")), ("r", float("inf"))])
def test_a_step_field_out_of_its_range_with_the_chain_recomputed_is_damage_everywhere(root, cli, field, value):
    """A journal line past the snapshot whose generator state is raised past 2^128 (or a value NaN or
    infinite) with the chain recomputed: check names the line, and every command that loads refuses it in the
    same one line (it raised OverflowError, or trained on NaN)."""
    make_session(root, learning={"seed": 4})
    train_here(root, episodes=1, max_steps=6, checkpoint="never")
    j = root / "s" / "journal.jsonl"

    def edit(rec):
        if field == "rng":
            rec["rng"][0] = rec["rng"][0] + value if value > 0 else value
        else:
            rec[field] = value
    _rechained_from(j, 3, edit)
    jd = _check(cli)
    want = "journal.jsonl line 4: malformed step record"
    assert not jd["sound"] and any(want in f["detail"] for f in jd["findings"] if f["status"] == "damaged"), jd
    before = j.read_bytes()
    for argv in (("status", "s"), ("show-q", "s"), ("history", "s"), ("train-episode", "s", "--quiet"),
                 ("rebuild", "s")):
        assert_one_line_error(cli(*argv), code=1, contains=want)
    assert j.read_bytes() == before


def test_a_snapshot_rng_past_2_128_with_its_seal_recomputed_is_one_line(root, cli):
    d = _trained(root)
    p = d / "state.json"
    st = json.loads(p.read_text())
    st["rng"][1] += 2**128
    st["state_sha256"] = state_digest(st)
    p.write_text(json.dumps(st, indent=2, sort_keys=True) + "\n")
    assert_one_line_error(cli("status", "s"), code=1, contains="state.json: field 'rng': rng inc")
    assert _statuses(_check(cli), "state.json")[0] == "damaged"


def test_an_alpha_edit_with_state_json_resealed_is_refused_by_every_reader(root, cli):
    """α 0.1 edited to 0.2 in config.json, state.json's config_sha256 and state_sha256 recomputed to match: the
    readers that trusted state.json's hash (status, show-q, history, config) showed α=0.2 without a word while
    the trainers refused. Every reader now trusts only the seal a trainer checks, the journal header's."""
    import hashlib

    d = _trained(root)
    c = json.loads((d / "config.json").read_text())
    c["learning"]["alpha"] = 0.2
    raw = (json.dumps(c, indent=2, sort_keys=True) + "\n").encode()
    (d / "config.json").write_bytes(raw)
    st = json.loads((d / "state.json").read_text())
    st["config_sha256"] = hashlib.sha256(raw).hexdigest()
    st["state_sha256"] = state_digest(st)
    (d / "state.json").write_text(json.dumps(st, indent=2, sort_keys=True) + "\n")
    want = "config.json: its learning settings differ from those the journal was recorded under"
    assert _statuses(_check(cli), "config.json") == ["damaged"]
    for argv in (("status", "s"), ("show-q", "s"), ("history", "s"), ("config", "s"), ("train-episode", "s"),
                 ("cp", "s", "t")):
        assert_one_line_error(cli(*argv), code=1, contains=want)
    assert not (root / "t").exists()


def test_a_sound_session_is_still_read_without_validating_its_config(root):
    """The readers' fast path stays: a config.json whose hash state.json sealed and whose learning settings
    digest to the journal header's is built without pydantic (validation costs about as much as the rest of
    uavq status)."""
    from uavq_cli.config import config_trusted
    from uavq_cli.storage import journal_header, sha256_hex

    d = _trained(root)
    raw = (d / "config.json").read_bytes()
    st = json.loads((d / "state.json").read_text())
    assert config_trusted(json.loads(raw), sha256_hex(raw), st["config_sha256"], journal_header(d / "journal.jsonl"))


def test_a_trajectory_sample_that_is_not_numbers_is_named_by_check_and_by_plot(root, cli, tmp_path):
    """check replayed steps without their samples, so a sample edited to a string (chain recomputed) checked
    sound, and plot then failed with "could not convert string to float: 'abc'": check decodes and validates
    the samples too, and plot's one line names the journal line."""
    make_session(root, learning={"seed": 4})
    train_here(root, episodes=1, max_steps=4, checkpoint="never")

    def edit(rec):
        rec["traj"]["x_mm"][0] = "abc"
    _rechained_from(root / "s" / "journal.jsonl", 2, edit)
    want = "journal.jsonl line 3: malformed step record (traj x_mm holds 'abc', not a number)"
    jd = _check(cli)
    assert not jd["sound"] and any(want in f["detail"] for f in jd["findings"] if f["status"] == "damaged"), jd
    assert_one_line_error(cli("plot", "s", "--out", str(tmp_path / "figs")), code=1, contains=want)
