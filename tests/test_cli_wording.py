"""What the commands say, read as a user reads it: a count of one is singular, and a session an outside
agent journalled without flying says so instead of claiming the simulator flew it."""

import re

from conftest import assert_one_line_error

from uavq_cli.env import RoomEnv


def _no_plural_after_one(text: str) -> None:
    bad = re.findall(r"(?<![\d.,])1 (?:steps|episodes|seeds|moves|obstacles|committed steps|scalars|transitions)\b",
                     text)
    assert not bad, (bad, text)


def test_counts_of_one_are_singular(cli, root):
    """status printed "1 steps so far", "total 1 steps", check "1 committed steps", reproduce "1 seeds"."""
    assert cli("init", "w", "--grid", "2x2", "--goal", "2,2", "--obstacle", "2,1").exit_code == 0
    r = cli("train-episode", "w", "--max-steps", "1")
    assert r.exit_code == 0 and "stopped after 1 step (--max-steps)" in r.stdout, r.output
    status = cli("status", "w").stdout
    assert "1 obstacle\n" in status and "episode 1: 1 step so far" in status and "1 step, 0.2 s of flight" in status
    check = cli("check", "w").stdout
    assert "is sound: 1 committed step\n" in check, check
    rep = cli("reproduce", "--grid", "2x1", "--goal", "2,1", "--seeds", "1", "--episodes", "1")
    assert rep.exit_code == 0 and "1 seed × 1 episode" in rep.stdout, rep.output
    assert "of 1 seed converged within 1 episode;" in rep.stdout
    for out in (r.stdout, status, check, rep.stdout):
        _no_plural_after_one(out)


def test_a_session_journalled_without_flight_says_so(cli, root):
    """An environment with flight="none" journalled a session that `status` and `list` called "backend sim",
    "0.0 s of flight"; `train-episode` would then have flown the simulator under that name."""
    env = RoomEnv(grid="3x3", session=(root, "agent"))
    env.reset(seed=0)
    env.step(3)  # East
    env.close()
    status = cli("status", "agent").stdout
    assert "backend none" in status and "1 step, not flown" in status and "s of flight" not in status, status
    assert cli("status", "agent", "--json").stdout.count('"backend": "none"') == 1
    listed = cli("list").stdout.splitlines()
    assert listed[1].split()[:5] == ["agent", "0", "1", "no", "none"], listed
    assert_one_line_error(cli("train-episode", "agent"), 2, "journalled without flight")
    assert_one_line_error(cli("fly-policy", "agent"), 2, "--backend sim")
    r = cli("train-episode", "agent", "--backend", "sim", "--max-steps", "1")  # flying it is one choice away
    assert r.exit_code == 0, r.output
    assert "s of flight" in cli("status", "agent").stdout

    sim = RoomEnv(grid="3x3", flight="sim", session=(root, "flown"))
    sim.reset(seed=0)
    sim.step(3)
    sim.close()
    assert "backend sim" in cli("status", "flown").stdout


def test_fly_policy_from_another_cell_marks_it_and_gives_a_verdict(cli, root):
    """`fly-policy --from 4,1` drew S at the room's start 1,1, not where it flew from, and printed
    "7 steps (shortest 5)" with no verdict where the optimal case says "— optimal"."""
    import numpy as np
    from conftest import write_q_table

    assert cli("init", "s").exit_code == 0
    q = np.zeros((5, 5, 4))  # actions N, W, S, E; q[x-1, y-1]
    q[3, 0, 1] = 1.0  # 4,1: West
    for y in range(4):
        q[2, y, 0] = 1.0  # 3,1 … 3,4: North
    q[2, 4, 3] = q[3, 4, 3] = 1.0  # 3,5 and 4,5: East, to the goal
    write_q_table(root, "s", q)
    r = cli("fly-policy", "s", "--from", "4,1")
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    bottom = next(ln for ln in lines if ln.startswith("  1 ")).split()
    assert bottom == ["1", "·", "·", "•", "S", "·"], bottom  # S where it began; 1,1 was never flown over
    assert "7 steps (shortest 5) — not optimal, " in r.stdout, r.stdout
    r = cli("fly-policy", "s", "--from", "3,2")
    assert "7 steps" not in r.stdout and "5 steps (shortest 5) — optimal, " in r.stdout, r.stdout


def test_quiet_training_prints_only_its_closing_line(cli, root):
    """--quiet printed a line per episode, exactly what a pipe gets without it: it now means the summary."""
    for name in ("loud", "hush"):
        assert cli("init", name).exit_code == 0
    loud = cli("train-episode", "loud", "-n", "3")
    hush = cli("train-episode", "hush", "-n", "3", "--quiet")
    assert loud.exit_code == hush.exit_code == 0
    lines = loud.stdout.splitlines()
    assert [ln.split(":")[0] for ln in lines[:3]] == ["episode 1", "episode 2", "episode 3"], lines
    summary = "181 steps flown; 3 episodes done; greedy policy not optimal yet"  # seed 0: 30 + 92 + 59
    assert hush.stdout.splitlines() == lines[3:] == [summary]
