"""Flight time in ``uavq status`` and in train-episode's live view (issue 30): the seconds flown, in batteries
under the stated battery model; the move-time model per ``--move``; and the moves and seconds left until
``train-episode --until-converged`` stops, checked here against the run that then flies them."""

from __future__ import annotations

import json
import re
import subprocess

import pytest

from conftest import run_uavq, subprocess_env, uavq_argv
from mavlink_helpers import bounded_fleet
from uavq_cli.grid import ACTION_NAMES
from test_render import frames, row, run_on_pty

BATTERY_S = 352.0  # docs/guide-analysis.md: 110 moves x 3.20 s


def ok(root, *args) -> str:
    r = run_uavq(root, *args)
    assert r.returncode == 0, (args, r.stdout, r.stderr)
    return r.stdout


def status_process(root, name: str, *extra: str) -> str:
    """``uavq status`` as a real process (run_uavq runs it in-process)."""
    r = subprocess.run(uavq_argv("status", name, *extra), env=subprocess_env(root), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout


def flight_of(root, name: str) -> dict:
    st = json.loads(ok(root, "status", name, "--json"))
    return {**st["flight"], "total_steps": st["total_steps"], "total_flight_time_s": st["total_flight_time_s"]}


def lines_of(text: str, label: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith(label + " ")]


def test_an_rmax_session_is_told_the_moves_left_to_its_proof_and_then_flies_exactly_those(root):
    ok(root, "init", "r", "--planning", "rmax", "--epsilon", "0", "--move", "trajectory")
    ok(root, "train-episode", "r", "--max-steps", "30", "--quiet")
    st = json.loads(status_process(root, "r", "--json"))
    f = st["flight"]
    assert f["moves_flown"] == 30 and f["flown_s"] == st["total_flight_time_s"] > 0
    assert f["battery_model"]["flight_s_per_battery"] == BATTERY_S
    assert f["batteries_flown"] == round(f["flown_s"] / BATTERY_S, 3)
    assert f["flown_mean_move_s"] == round(f["flown_s"] / 30, 3)
    m = f["move_model"]
    assert m["move"] == "trajectory" and m["source"].startswith("simulator") and m["moves_sampled"] == 60
    assert 0 < m["refused_s"] < m["median_s"] <= m["p90_s"]
    left = f["left"]
    assert left["moves"] > 0 and 0 <= left["refused_moves"] <= left["moves"], left
    assert left["batteries"] == round(left["flight_s"] / BATTERY_S, 3)
    text = status_process(root, "r")
    refused = f" ({left['refused_moves']} refused by a wall or an obstacle)" if left["refused_moves"] else ""
    assert lines_of(text, "left to fly") == [
        f"left to fly    {left['moves']} moves{refused}, about {left['flight_s']:.0f} s at the model's times: "
        f"{left['flight_s'] / BATTERY_S:.2f} of a 352 s battery ({left['basis']})"]
    assert lines_of(text, "flown") == [
        f"flown          {f['flown_s'] / BATTERY_S:.2f} of a 352 s battery, {f['flown_mean_move_s']:.2f} s a move "
        f"(a battery: 110 moves x 3.2 s, ArduCopter SITL's median PID move)"]
    assert len(lines_of(text, "move model")) == 1

    out = ok(root, "train-episode", "r", "--until-converged", "--quiet")
    assert out.startswith("proved optimal"), out
    after = flight_of(root, "r")
    assert after["total_steps"] == 30 + left["moves"]  # its own learning, move for move
    flown = after["flown_s"] - f["flown_s"]
    assert abs(flown - left["flight_s"]) <= 0.1 * flown, (flown, left)  # the simulator's moves, modelled
    assert after["left"]["moves"] == 0 and after["left"]["flight_s"] == 0
    assert after["left"]["basis"] == "the flown moves prove the greedy path optimal"


def test_the_paper_s_algorithm_is_told_the_moves_left_to_its_patience_stop(root):
    ok(root, "init", "s", "--seed", "3")
    ok(root, "train-episode", "s", "--episodes", "3", "--quiet")
    before = flight_of(root, "s")
    left = before["left"]
    assert left["moves"] > 0 and "patience 10" in left["basis"] and left["refused_moves"] > 0
    ok(root, "train-episode", "s", "--until-converged", "--quiet")
    after = flight_of(root, "s")
    assert after["total_steps"] == before["total_steps"] + left["moves"]
    flown = after["flown_s"] - before["flown_s"]
    assert abs(flown - left["flight_s"]) <= 0.05 * flown, (flown, left)
    assert after["left"]["moves"] == 0 and "stops at once" in after["left"]["basis"]


def test_trajectory_moves_fly_less_per_move_than_the_pid_for_the_same_moves(root):
    for move in ("pid", "trajectory"):
        ok(root, "init", move, "--seed", "5", "--move", move)
        ok(root, "train-episode", move, "--max-steps", "25", "--quiet")
    moves = {}
    for move in ("pid", "trajectory"):
        rows = ok(root, "history", move).splitlines()
        head = rows[0].split(",")
        keep = [head.index(c) for c in ("episode", "k", "x", "y", "action", "x2", "y2")]
        moves[move] = [[r.split(",")[i] for i in keep] for r in rows[1:]]
    assert moves["pid"] == moves["trajectory"] and len(moves["pid"]) == 25  # nothing learned depends on --move
    pid, traj = flight_of(root, "pid"), flight_of(root, "trajectory")
    assert traj["flown_mean_move_s"] < pid["flown_mean_move_s"]
    assert traj["move_model"]["median_s"] < pid["move_model"]["median_s"]
    assert traj["left"]["moves"] == pid["left"]["moves"] > 0
    assert traj["left"]["flight_s"] < pid["left"]["flight_s"]
    for move, f in (("pid", pid), ("trajectory", traj)):
        [line] = lines_of(ok(root, "status", move), "move model")
        assert line.startswith(f"move model     --move {move}: {f['move_model']['median_s']:.2f} s median"), line


def test_no_estimate_is_made_where_none_can_be_justified(root):
    ok(root, "init", "big", "--grid", "21x20")
    ok(root, "init", "ten", "--grid", "10x10")  # the paper's algorithm needs ~15,000 moves here
    for name, why in (("big", "no estimate: a room of more than 400 cells is not gone through on a read"),
                      ("ten", "no estimate: more than 5000 moves (going on from here without flight, "
                              "train-episode --until-converged (patience 10) had not stopped)")):
        left = flight_of(root, name)["left"]
        assert left["moves"] is None and left["flight_s"] is None and left["batteries"] is None
        assert left["basis"] == why, left
        assert lines_of(ok(root, "status", name), "left to fly") == [f"left to fly    {why}"]


def test_a_warm_started_session_and_an_outside_agent_s_session_are_estimated_from_where_they_are(root):
    """Neither session's moves came from its own learner from the seed (a warm start's table, an agent
    that chose its moves through the environment): the estimate goes on from their state, and the run that
    follows flies exactly the moves it said."""
    from uavq_cli.env import RoomEnv

    ok(root, "init", "s", "--seed", "3")
    ok(root, "train-episode", "s", "--max-steps", "60", "--quiet")
    ok(root, "init", "warm", "--from-session", "s")
    env = RoomEnv(grid="3x3", flight="sim", session=(root, "agent"))
    env.reset()
    east, north = ACTION_NAMES.index("East"), ACTION_NAMES.index("North")
    for a in (east, north, east):  # 3 moves of an episode the agent leaves unfinished
        env.step(a)
    env.close()
    for name in ("warm", "agent"):
        before = flight_of(root, name)
        assert before["left"]["moves"] > 0, before
        ok(root, "train-episode", name, "--until-converged", "--quiet")
        assert flight_of(root, name)["total_steps"] == before["total_steps"] + before["left"]["moves"], name


def test_the_live_view_shows_this_run_s_flight_in_batteries(root):
    ok(root, "init", "s", "--grid", "3x3")
    ok(root, "train-episode", "s", "--max-steps", "3", "--quiet")
    before = flight_of(root, "s")
    code, raw = run_on_pty(root, "train-episode", "s", "-n", "1", "--sim-speed", "400")
    assert code == 0, raw[-2000:]
    after = flight_of(root, "s")
    last = frames(raw)[-1]  # drawn once training has returned: the run's whole flight
    run_s = after["total_flight_time_s"] - before["total_flight_time_s"]
    n = after["total_steps"] - before["total_steps"]
    assert row(last, "this run") == f"{n} steps, flight {run_s:.1f} s: {run_s / BATTERY_S:.2f} of a 352 s battery"
    assert all(re.match(r"\d+ steps?, flight \d+\.\d s: \d\.\d\d of a 352 s battery$", row(fr, "this run"))
               for fr in frames(raw)), [row(fr, "this run") for fr in frames(raw)]


def test_a_session_that_flies_nothing_counts_moves_only(root):
    from uavq_cli.env import RoomEnv

    env = RoomEnv(grid="3x3", session=(root, "tab"))  # flight "none": a move simply arrives
    env.reset()
    env.close()
    st = json.loads(ok(root, "status", "tab", "--json"))
    f = st["flight"]
    assert st["backend"] == "none" and f["move_model"] is None and f["left"]["flight_s"] is None
    text = ok(root, "status", "tab")
    assert lines_of(text, "flown") == [] and lines_of(text, "move model") == []
    assert lines_of(text, "left to fly") == [f"left to fly    {f['left']['moves']} moves ({f['left']['basis']})"]


@pytest.mark.mavlink
def test_a_mavlink_session_counts_its_measured_moves_and_says_whose_move_model_it_uses(root, tmp_path):
    """Four trajectory moves flown on mavsim: status counts the vehicle's own measured seconds, says the
    seconds left come from the simulator's model (a session does not record its firmware), and the moves
    left are the learning's: what the same room and seed on the simulator go on to fly."""
    room = ("--grid", "3x2", "--goal", "3,2", "--seed", "3", "--move", "trajectory")
    with bounded_fleet(tmp_path, 180) as fleet:
        v = fleet.start(firmware="ardupilot")
        ok(root, "init", "m", *room, "--backend", "mavlink", "--connect", v.url)
        r = run_uavq(root, "train-episode", "m", "--max-steps", "4", "--quiet", timeout=150)
        assert r.returncode == 0, (r.stdout, r.stderr)
    st = json.loads(status_process(root, "m", "--json"))
    f = st["flight"]
    rows = ok(root, "history", "m").splitlines()
    flown = sum(float(ln.split(",")[rows[0].split(",").index("flight_s")]) for ln in rows[1:])
    assert st["backend"] == "mavlink" and f["moves_flown"] == 4 and f["flown_s"] == round(flown, 3) > 0
    assert f["move_model"]["source"].endswith("; the session does not record its autopilot's firmware")
    assert f["left"]["moves"] > 0 and f["left"]["flight_s"] > 0
    ok(root, "init", "s", *room)  # the same learning, on the simulator
    ok(root, "train-episode", "s", "--max-steps", "4", "--quiet")
    ok(root, "train-episode", "s", "--until-converged", "--quiet")
    assert flight_of(root, "s")["total_steps"] == 4 + f["left"]["moves"]
