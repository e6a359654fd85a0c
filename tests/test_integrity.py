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
    assert j["sound"] and j["snapshot_records"] == SNAPSHOT_EVERY and j["journal_records"] == SNAPSHOT_EVERY + 37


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
    assert load(root).episodes[0]["steps"] == st["episodes"][0]["steps"]   # loading cannot know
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
    assert load(root).total_steps == len(lines) - 5 and _check(cli)["sound"]


def test_a_torn_tail_is_a_note_not_damage(root, cli):
    d = _trained(root)
    with open(d / "journal.jsonl", "ab") as fh:
        fh.write(b"0123abcd {\"t\":\"st")
    j = _check(cli)
    assert j["sound"] and "note" in _statuses(j, "journal.jsonl")
    assert cli("rebuild", "s").exit_code == 0
    assert not (d / "journal.jsonl").read_bytes().endswith(b"st")


def test_config_edited_since_init_is_noted(root, cli):
    d = _trained(root)
    p = d / "config.json"
    cfg = json.loads(p.read_text())
    cfg["mavlink"]["connect"] = "udpin:0.0.0.0:14551"
    p.write_text(json.dumps(cfg, indent=2))
    j = _check(cli)
    assert j["sound"] and any("edited since" in f["detail"] for f in j["findings"])
    cfg["learning"]["alpha"] = 7
    p.write_text(json.dumps(cfg))
    j = _check(cli)
    assert not j["sound"] and _statuses(j, "config.json") == ["damaged"]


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


@pytest.mark.parametrize("planning", [("none", "0"), ("sweep", "0"), ("dyna", "5")])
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
