"""training: Algorithm 1 over a durable session: budgets, events, failed and interrupted moves leave the
session as it was, determinism by seed, the backend contract, and fly_policy."""

import json

import numpy as np
import pytest
from conftest import assert_same_state, load, make_session, state_of, train_here

from uavq_cli.backend import Owned, make_backend
from uavq_cli.config import SessionConfig
from uavq_cli.errors import InvalidConfig, MoveFailed, PolicyError, UavqError
from uavq_cli.flight import Move
from uavq_cli.grid import EAST, NORTH
from uavq_cli.qlearning import q_update
from uavq_cli.records import VehicleState
from uavq_cli.session import open_for_training
from uavq_cli.sim import SimBackend
from uavq_cli.training import TrainingCallback, TrainingInterrupted, converged_for, fly_policy, train


class FailingBackend(Owned):
    """The simulator, except that move number ``fail_at`` (0-based, this run) raises ``exc``."""

    def __init__(self, inner, fail_at, exc):
        self.inner, self.fail_at, self.exc, self.moves = inner, fail_at, exc, 0
        self.name = inner.name
        self.closed = 0

    def begin(self, cell, resume_state, on_info=None):
        self.inner.begin(cell, resume_state, on_info)

    def fly_move(self, target, tag):
        if self.moves == self.fail_at:
            raise self.exc
        self.moves += 1
        return self.inner.fly_move(target, tag)

    def end(self, land=True):
        self.inner.end(land)

    def close(self):
        self.closed += 1
        self.inner.close()


def _journal(root, name="s"):
    return (root / name / "journal.jsonl").read_bytes()


def _steps(root, name="s"):
    """The journal's step lines (after its header)."""
    return _journal(root, name).splitlines()[1:]


def test_first_steps_follow_the_update_rule(root):
    make_session(root)
    train_here(root, episodes=1)
    recs = [json.loads(line[9:]) for line in _steps(root)]
    q = np.zeros((5, 5, 4))
    for r in recs:  # replay the rule by hand over the recorded (s, a, r, s') tuples
        s, a, s2 = r["s"], r["a"], r["s2"]
        expected = q_update(q[s[0] - 1, s[1] - 1, a], r["r"], q[s2[0] - 1, s2[1] - 1].max(), 0.1, 0.9, r["done"])
        assert r["q"] == expected
        q[s[0] - 1, s[1] - 1, a] = expected
    assert recs[0]["q"] == pytest.approx(-0.1, abs=1e-15)
    assert recs[-1]["done"] and recs[-1]["r"] == 100.0 and recs[-1]["s2"] == [5, 5]
    assert recs[-1]["q"] == pytest.approx(10.0, abs=1e-12)    # first arrival: 0.1 * 100
    assert all(r["r"] == -1.0 for r in recs[:-1]) and not any(r["done"] for r in recs[:-1])
    assert np.array_equal(load(root).q, q)
    e = load(root).episodes[0]
    assert e.steps == len(recs) and e.ret == 100.0 - (len(recs) - 1)
    assert e.flight_time_s == pytest.approx(sum(r["flight_s"] for r in recs))


def test_episode_budget_and_events(root, capsys):
    make_session(root)
    events = []
    class Recorded(TrainingCallback):
        def on_begin(self, session):
            events.append(("begin", None))

        def on_move(self, session, move):
            events.append(("move", move))

        def on_step(self, session, record):
            events.append(("step", record))

        def on_episode(self, session, summary):
            events.append(("episode", summary))

    _, result = train_here(root, episodes=2, callback=Recorded())
    kinds = [k for k, _ in events]
    assert kinds[0] == "begin" and kinds.count("episode") == 2 and kinds.count("step") == result.steps
    assert result.episodes_finished == [1, 2] and result.stopped == "episodes"
    summaries = [d for k, d in events if k == "episode"]
    assert [s.episode for s in summaries] == [1, 2]
    s = load(root)
    assert (s.episode, s.k, s.cell) == (3, 0, (1, 1))
    assert capsys.readouterr() == ("", "")   # the core never prints


def test_max_steps_stops_mid_episode_and_the_next_call_continues(root):
    make_session(root, learning={"seed": 5})
    ref, _ = train_here(root, episodes=1)
    make_session(root, name="b", learning={"seed": 5})
    total = ref["total_steps"]
    assert total > 6
    done = 0
    while done < total:
        before = load(root, "b")
        budget = min(3, total - done)
        mem, result = train_here(root, "b", episodes=1, max_steps=budget)
        assert result.steps == budget
        done += budget
        if done < total:
            assert result.stopped == "max_steps" and mem["episode"] == 1 == before.episode
            assert mem["k"] == before.k + budget
    assert result.stopped == "episodes" and result.episodes_finished == [1]
    assert_same_state(mem, ref)
    assert _journal(root, "b") == _journal(root, "s")


def test_same_seed_same_session_other_seed_differs(root):
    for name, seed in (("a", 11), ("b", 11), ("c", 12)):
        make_session(root, name=name, learning={"seed": seed})
        train_here(root, name, episodes=3)
    assert _journal(root, "a") == _journal(root, "b")
    assert _journal(root, "a") != _journal(root, "c")


@pytest.mark.parametrize("exc,reason,safe", [(MoveFailed("link lost", reason="link_lost", safe=False), "link_lost", False),
                                             (KeyboardInterrupt(), "interrupted", True)])
def test_failed_move_leaves_the_session_as_before(root, exc, reason, safe):
    make_session(root, learning={"seed": 8})
    ref, _ = train_here(root, episodes=2)
    make_session(root, name="b", learning={"seed": 8})
    s = open_for_training(root, "b")
    try:
        be = FailingBackend(make_backend(s.config), fail_at=7, exc=exc)
        with pytest.raises(TrainingInterrupted) as info, be:  # whoever builds a backend closes it
            train(s, be, episodes=2)
        # the move's word on the vehicle reaches the caller: a lost link leaves it to the autopilot's failsafe
        assert info.value.reason == reason and info.value.safe is safe and be.closed == 1
        at_failure = state_of(s)
    finally:
        s.close()
    assert at_failure["total_steps"] == 7 and at_failure["k"] == 7
    assert_same_state(state_of(load(root, "b")), at_failure)    # the failed move was never committed
    assert len(_steps(root, "b")) == 7
    after, _ = train_here(root, "b", episodes=2)                # resuming gives the uninterrupted result
    assert_same_state(after, ref)
    assert _journal(root, "b") == _journal(root, "s")


def test_unexpected_error_in_a_move_propagates_after_saving(root):
    make_session(root)
    s = open_for_training(root, "s")
    try:
        be = FailingBackend(make_backend(s.config), fail_at=3, exc=RuntimeError("boom"))
        with pytest.raises(RuntimeError, match="boom"), be:
            train(s, be, episodes=1)
    finally:
        s.close()
    assert load(root).total_steps == 3
    assert json.loads((root / "s" / "state.json").read_text())["journal_records"] == 1 + 3  # checkpointed (header + steps)


def test_timeout_through_the_real_simulator(root):
    make_session(root, controller={"kp": 0.01, "kd": 0.0, "move_timeout_s": 1.0})
    s = open_for_training(root, "s")
    try:
        with pytest.raises(TrainingInterrupted) as info:
            train(s, make_backend(s.config), episodes=1)
        assert info.value.reason == "timeout" and "not committed" in str(info.value)
        recs = [json.loads(line[9:]) for line in _steps(root)]
        # only moves that stay put (already inside the radius) could arrive; the first real move timed out
        assert all(r["s"] == r["s2"] for r in recs) and s.total_steps == len(recs)
        assert recs, "seed 0 starts with a stay-put move"
        st = s.rng.bit_generator.state["state"]
        assert [st["state"], st["inc"]] == recs[-1]["rng"]   # the failed step's draws were given back
    finally:
        s.close()
    assert_same_state(state_of(load(root)), state_of(s))


def test_sim_backend_contract():
    cfg = SessionConfig()
    be = make_backend(cfg)
    assert isinstance(be, SimBackend) and be.name == "sim"
    be.begin((1, 1), None, lambda text: None)
    m = be.fly_move((2, 1), (1, 0))
    assert isinstance(m, Move) and m.target_m == (1.0, 0.0) and m.flight_time_s > 0 and m.trajectory
    assert abs(m.end_pos_m[0] - 1.0) <= cfg.controller.radius_m
    be.begin((1, 1), VehicleState(m.end_pos_m, m.end_vel_mps))  # back to the start
    be.end(land=True)
    be.close()
    be.close()
    with pytest.raises(InvalidConfig, match="--backend"):
        make_backend(cfg, backend="carrier-pigeon")
    with pytest.raises(InvalidConfig, match="--connect"):
        make_backend(cfg, backend="mavlink")


def test_fly_policy_flies_without_writing(root):
    make_session(root)
    train_here(root, episodes=60)
    before = _journal(root), (root / "s" / "state.json").read_bytes()
    s = open_for_training(root, "s")
    try:
        flight = fly_policy(s, make_backend(s.config), (1, 1))
        assert flight.cells[0] == (1, 1) and flight.cells[-1] == (5, 5) and len(flight.actions) == 8
        assert all(a in (NORTH, EAST) for a in flight.actions)
        assert len(flight.flight_times_s) == 8 and all(t > 0 for t in flight.flight_times_s)
        from_mid = fly_policy(s, make_backend(s.config), (5, 4))
        assert from_mid.cells == [(5, 4), (5, 5)]
    finally:
        s.close()
    assert (_journal(root), (root / "s" / "state.json").read_bytes()) == before


def test_fly_policy_refuses_loops_and_bad_cells(root):
    make_session(root, grid={"obstacles": [[3, 3]]})
    s = open_for_training(root, "s")
    try:
        with pytest.raises(PolicyError, match="session 's' has no steps yet"):
            fly_policy(s, make_backend(s.config), (1, 1))   # Q0 = 0 and no step flown: nothing to fly yet
        s.q[4, 4, 0] = 1.0                                   # learned far away: from 1,1 still always North
        with pytest.raises(PolicyError, match="stays put at 1,5"):
            fly_policy(s, make_backend(s.config), (1, 1))   # stuck at the wall
        for bad in ((3, 3), (0, 1), (6, 5)):   # a bad --from is bad input (the CLI test pins exit code 2)
            with pytest.raises(UavqError, match=r"--from .* is not a free cell"):
                fly_policy(s, make_backend(s.config), bad)
    finally:
        s.close()


@pytest.mark.parametrize("sim", [{"gust_std_mps": 0.05, "noise_std_m": 0.02}, {"wind_x_mps": 0.1, "yaw_deg": 30.0},
                                 {"tau_s": 0.4}])
def test_resuming_in_pieces_is_exact_for_every_sim_setting(root, sim):
    make_session(root, name="whole", learning={"seed": 9}, sim=sim)
    make_session(root, name="pieces", learning={"seed": 9}, sim=sim)
    ref, _ = train_here(root, "whole", episodes=2)
    done = 0
    while done < 2:
        mem, result = train_here(root, "pieces", episodes=2 - done, max_steps=7)
        done = len(mem["episodes"])
    assert_same_state(mem, ref)
    assert _journal(root, "pieces") == _journal(root, "whole")


def test_training_never_touches_global_random_state(root):
    import random

    make_session(root, sim={"gust_std_mps": 0.05, "noise_std_m": 0.01})
    np.random.seed(123)
    random.seed(123)
    before_np, before_py = np.random.get_state(), random.getstate()
    train_here(root, episodes=2)
    after_np = np.random.get_state()
    assert all(np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b for a, b in zip(before_np, after_np))
    assert random.getstate() == before_py


@pytest.mark.parametrize("fail_at", [None, 2])
def test_a_snapshot_that_cannot_be_written_still_lands_the_vehicle(root, fail_at):
    """The final (or the after-a-failure) snapshot hits a full disk: the backend is still closed by its owner's
    ``with``, which lands a vehicle still flying, before the disk error reaches the user."""
    import errno

    from uavq_cli.errors import StorageError

    make_session(root)
    s = open_for_training(root, "s")
    be = FailingBackend(make_backend(s.config), fail_at if fail_at is not None else -1,
                        MoveFailed("battery low", reason="low_battery"))

    def full_disk():
        raise StorageError(root / "s" / "state.json", "writing the snapshot", OSError(errno.ENOSPC, "No space left"))

    s.checkpoint = full_disk
    try:
        with pytest.raises(StorageError), be:
            train(s, be, episodes=1)
    finally:
        s.close()
    assert be.closed == 1


def test_train_and_fly_policy_never_close_the_backend_they_are_handed(root):
    """Whoever builds a backend owns it (issue 21): train and fly_policy fly it and leave it open, so one
    backend serves several calls, and the owner's ``with`` closes it once."""
    make_session(root)
    with open_for_training(root, "s") as s:
        be = FailingBackend(make_backend(s.config), fail_at=-1, exc=None)
        with be:
            train(s, be, episodes=1)
            assert be.closed == 0
            train(s, be, episodes=400, callback=converged_for(3))
            flight = fly_policy(s, be, (1, 1))
            assert be.closed == 0 and len(flight.actions) == 8
        assert be.closed == 1

