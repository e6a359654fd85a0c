"""Managing sessions in the core: summaries, copies, removal, flight settings changed after init."""

import json
import os

import pytest
from conftest import assert_same_state, load, state_of, train_here

from uavq_cli.config import SessionConfig
from uavq_cli.errors import InvalidConfig, SessionExists, SessionLocked, SessionNotFound
from uavq_cli.integrity import check_session
from uavq_cli.manage import copy_session, remove_session, update_flight_settings
from uavq_cli.summary import summarize_sessions
from uavq_cli.session import create_session, open_for_training


@pytest.fixture
def trained(root):
    create_session(root, "s", SessionConfig())
    train_here(root, "s", episodes=2)
    return root


def test_summaries_list_episodes_steps_convergence_backend_and_last_trained(trained):
    create_session(trained, "fresh", SessionConfig())
    rows = {r.name: r for r in summarize_sessions(trained)}
    s = load(trained)
    assert (rows["s"].episodes, rows["s"].steps, rows["s"].backend) == (2, s.total_steps, "sim")
    assert rows["s"].greedy_optimal is False and rows["s"].last_trained.endswith("+00:00")
    assert (rows["fresh"].episodes, rows["fresh"].steps, rows["fresh"].last_trained) == (0, 0, None)


def test_a_damaged_session_is_listed_with_its_problem(trained):
    (trained / "s" / "state.json").write_text("{")
    (row,) = summarize_sessions(trained)
    assert row.name == "s" and row.problem and row.episodes is None


def test_a_copy_has_everything_learned_and_trains_on_its_own(trained):
    copy_session(trained, "s", "t")
    assert_same_state(state_of(load(trained, "t")), state_of(load(trained, "s")))
    assert check_session(trained, "t").sound
    train_here(trained, "t", episodes=1)
    assert len(load(trained, "t").episodes) == 3 and len(load(trained, "s").episodes) == 2
    with pytest.raises(SessionExists):
        copy_session(trained, "s", "t")
    with pytest.raises(SessionNotFound):
        copy_session(trained, "nope", "u")


def test_remove_deletes_and_is_refused_while_training(trained):
    s = open_for_training(trained, "s")
    try:
        with pytest.raises(SessionLocked):
            remove_session(trained, "s")
    finally:
        s.close()
    remove_session(trained, "s")
    assert not (trained / "s").exists() and summarize_sessions(trained) == []


DEAD_PID = 2**22 + 1  # above any pid_max: never a live process


@pytest.mark.parametrize("op", ["init", "cp", "rm"])
def test_leftovers_of_killed_inits_copies_and_removals_go_with_the_next_one(trained, tmp_path, op):
    """What a SIGKILL part-way leaves (made by hand: a kill cannot be timed into that instant): a cp's
    half-copied folder, an init's or rm's folder moved aside, and a session link an older uavq's rm moved
    aside. The next init, cp or rm in the root removes those whose process is gone; a link is unlinked,
    never followed; a live process's folder stays."""
    elsewhere = tmp_path / "elsewhere"
    create_session(elsewhere, "real", SessionConfig())
    linked = {p.name: p.read_bytes() for p in (elsewhere / "real").iterdir()}
    (trained / f".s.old-{DEAD_PID}").symlink_to(elsewhere / "real")
    (trained / f".c.new-{DEAD_PID}").mkdir()
    (trained / f".c.new-{DEAD_PID}" / "config.json").write_text("{")
    (trained / f".gone.old-{DEAD_PID}").mkdir()
    (trained / f".live.new-{os.getpid()}").mkdir()   # this process's own: alive
    create_session(trained, "victim", SessionConfig())
    {"init": lambda: create_session(trained, "other", SessionConfig()),
     "cp": lambda: copy_session(trained, "s", "c2"),
     "rm": lambda: remove_session(trained, "victim")}[op]()
    assert sorted(p.name for p in trained.iterdir() if p.name.startswith(".")) == [f".live.new-{os.getpid()}"]
    assert {p.name: p.read_bytes() for p in (elsewhere / "real").iterdir()} == linked


def test_flight_settings_change_and_the_session_stays_sound_with_what_it_learned(trained):
    before = state_of(load(trained))
    q_before = (trained / "s" / json.loads((trained / "s" / "state.json").read_text())["q_file"]).read_bytes()
    change = update_flight_settings(trained, "s", {"origin_n_m": 0.5, "origin_e_m": -1.0, "heading_deg": 0.0,
                                                   "battery_min_pct": 30.0, "heartbeat_timeout_s": 4.0,
                                                   "connect": "udpin:0.0.0.0:14550"},
                                    backend="mavlink")
    assert change.changed["mavlink.heading_deg"] == (90.0, 0.0) and change.changed["backend"] == ("sim", "mavlink")
    cfg = load(trained).config
    assert (cfg.mavlink.origin_n_m, cfg.mavlink.heading_deg, cfg.mavlink.battery_min_pct) == (0.5, 0.0, 30.0)
    assert cfg.backend == "mavlink" and cfg.learning == SessionConfig().learning
    assert_same_state(state_of(load(trained)), before)
    st = json.loads((trained / "s" / "state.json").read_text())
    assert (trained / "s" / st["q_file"]).read_bytes() == q_before
    report = check_session(trained, "s")
    assert report.sound and not [f for f in report.findings if f.status != "ok"], report.findings


def test_only_flight_settings_and_in_bounds(trained):
    with pytest.raises(InvalidConfig, match="not a flight setting"):
        update_flight_settings(trained, "s", {"altitude_kp": 2.0})
    with pytest.raises(InvalidConfig, match="heading_deg"):
        update_flight_settings(trained, "s", {"heading_deg": 999.0})
    assert update_flight_settings(trained, "s", {}).changed == {}


def test_the_mavlink_backend_without_a_url_is_refused_as_init_refuses_it(trained):
    before = {p.name: p.read_bytes() for p in (trained / "s").iterdir()}
    with pytest.raises(InvalidConfig, match=r"^--backend mavlink needs --connect URL \(e.g. udpin:0.0.0.0:14550\)$"):
        update_flight_settings(trained, "s", {"heading_deg": 0.0}, backend="mavlink")
    assert {p.name: p.read_bytes() for p in (trained / "s").iterdir()} == before
    change = update_flight_settings(trained, "s", {"connect": "udpin:0.0.0.0:14550"}, backend="mavlink")
    assert change.config.backend == "mavlink"
    update_flight_settings(trained, "s", {}, backend="mavlink")  # the URL is the session's now
