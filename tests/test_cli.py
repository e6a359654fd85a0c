"""The CLI through typer.testing.CliRunner: every command's happy path, --json contracts, exact floats in
show-q, the battery budget, and every bad input refused with exit code 2 and one line."""

import csv
import io
import json
import re
import sys

import numpy as np
import pytest
from conftest import assert_one_line_error, load, make_session, write_q_table

from uavq_cli.grid import ACTION_NAMES

STATUS_KEYS = {"episodes_completed", "episode_steps", "total_steps", "in_progress", "converged",
               "converged_at_episode", "shortest_path_steps"}


def _json(result):
    assert result.exit_code == 0, (result.exit_code, result.output)
    return json.loads(result.stdout)


def _q_file(root, name="s"):
    st = json.loads((root / name / "state.json").read_text())
    return np.load(root / name / st["q_file"], allow_pickle=False)


def test_init_and_status_of_a_new_session(cli, root):
    r = cli("init", "s")
    assert r.exit_code == 0, r.output
    assert "created session s" in r.stdout and (root / "s" / "config.json").exists()
    d = _json(cli("status", "s", "--json"))
    assert STATUS_KEYS <= set(d)
    assert (d["episodes_completed"], d["episode_steps"], d["total_steps"], d["in_progress"]) == (0, [], 0, None)
    assert (d["converged"], d["converged_at_episode"], d["shortest_path_steps"]) == (False, None, 8)
    assert d["grid"] == {"width": 5, "height": 5, "start": [1, 1], "goal": [5, 5], "obstacles": []}
    assert (d["alpha"], d["gamma"], d["epsilon"], d["seed"]) == (0.1, 0.9, 0.5, 0)
    human = cli("status", "s")
    assert human.exit_code == 0 and "episodes done" in human.stdout and "not optimal yet" in human.stdout


def test_init_options_reach_the_config(cli, root):
    r = cli("init", "o", "--grid", "6x4", "--start", "2,1", "--goal", "6,4", "--obstacle", "3,3", "--obstacle",
            "4,2", "--alpha", "0.2", "--gamma", "0.8", "--epsilon", "0.3", "--seed", "9", "--kp", "1.1",
            "--ki", "0.1", "--kd", "0.5", "--radius", "0.25", "--dwell", "0.1", "--tau", "0.8", "--json")
    d = _json(r)["config"]
    assert d["grid"]["width"] == 6 and d["grid"]["height"] == 4 and d["grid"]["start"] == [2, 1]
    assert d["grid"]["obstacles"] == [[3, 3], [4, 2]]
    assert (d["learning"]["alpha"], d["learning"]["gamma"], d["learning"]["epsilon"], d["learning"]["seed"]) == \
        (0.2, 0.8, 0.3, 9)
    c = d["controller"]
    assert (c["kp"], c["ki"], c["kd"], c["radius_m"], c["dwell_s"]) == (1.1, 0.1, 0.5, 0.25, 0.1)
    assert d["sim"]["tau_s"] == 0.8
    cfg = load(root, "o").config
    assert cfg.grid.obstacles == ((3, 3), (4, 2)) and cfg.learning.seed == 9
    assert _json(cli("status", "o", "--json"))["shortest_path_steps"] == load(root, "o").grid.shortest_path_steps()


def test_train_episode_then_status(cli, root):
    cli("init", "s", "--seed", "2")
    r = cli("train-episode", "s")  # not a terminal: plain lines, one per episode and the summary
    assert r.exit_code == 0, r.output
    assert "episode 1:" in r.stdout and re.search(r"\b1 episodes? done", r.stdout)
    d = _json(cli("status", "s", "--json"))
    assert d["episodes_completed"] == 1 and d["in_progress"] is None
    assert d["total_steps"] == sum(d["episode_steps"]) == len((root / "s" / "journal.jsonl").read_bytes().splitlines()[1:])
    r = cli("train-episode", "s", "--episodes", "3", "--json")
    j = _json(r)
    assert j["episodes_finished_this_run"] == [2, 3, 4] and j["stopped"] == "episodes"
    assert j["episodes_completed"] == 4 and j["steps_this_run"] == sum(j["episode_steps"][1:])


def test_max_steps_stops_mid_episode_and_continues(cli, root):
    cli("init", "s", "--seed", "3")
    r = cli("train-episode", "s", "--max-steps", "4", "--quiet")
    assert r.exit_code == 0 and "stopped after 4 steps (--max-steps)" in r.stdout
    d1 = _json(cli("status", "s", "--json"))
    assert d1["in_progress"]["episode"] == 1 and d1["in_progress"]["steps"] == 4 and d1["total_steps"] == 4
    cell = ",".join(map(str, d1["in_progress"]["cell"]))
    assert f"episode 1: 4 steps so far, UAV at {cell}" in cli("status", "s").stdout
    r = cli("train-episode", "s", "--max-steps", "5", "--quiet")
    assert r.exit_code == 0
    assert "resuming episode 1 at step 4" in r.stderr
    d2 = _json(cli("status", "s", "--json"))
    assert d2["in_progress"]["episode"] == 1 and d2["in_progress"]["steps"] == 9 and d2["total_steps"] == 9
    assert d2["episodes_completed"] == 0
    j = _json(cli("train-episode", "s", "--json"))       # finish it: one episode, counted once
    assert j["episodes_finished_this_run"] == [1] and j["episodes_completed"] == 1
    assert j["episode_steps"] == [9 + j["steps_this_run"]]


def test_show_q_formats_and_exact_floats(cli, root):
    cli("init", "s", "--grid", "4x3", "--obstacle", "2,2")
    cli("train-episode", "s", "-n", "3", "--quiet")
    q = _q_file(root)
    assert q.any()
    d = _json(cli("show-q", "s", "--format", "json"))
    assert d["actions"] == list(ACTION_NAMES) == ["North", "West", "South", "East"]
    assert set(d["q"]) == {f"{x},{y}" for x in range(1, 5) for y in range(1, 4)}
    for key, values in d["q"].items():
        x, y = map(int, key.split(","))
        assert values == q[x - 1, y - 1].tolist()       # exact, not approx
    assert _json(cli("show-q", "s", "--json")) == d
    r = cli("show-q", "s", "--format", "csv")
    assert r.exit_code == 0
    rows = list(csv.reader(io.StringIO(r.stdout)))
    assert rows[0] == ["x", "y", *ACTION_NAMES] and len(rows) == 1 + 12
    for row in rows[1:]:
        x, y = int(row[0]), int(row[1])
        assert [float(v) for v in row[2:]] == q[x - 1, y - 1].tolist()
    for fmt in ("table", "policy"):
        r = cli("show-q", "s", "--format", fmt)
        assert r.exit_code == 0 and "greedy policy" in r.stdout
    assert "North" in cli("show-q", "s").stdout           # the default table names the actions


def test_list_and_version(cli, root):
    assert _json(cli("list", "--json")) == {"sessions": []}
    cli("init", "b")
    cli("init", "a")
    assert [r["name"] for r in _json(cli("list", "--json"))["sessions"]] == ["a", "b"]  # rows, no longer bare names
    r = cli("--version")
    assert r.exit_code == 0 and r.stdout.startswith("uavq ")


def test_sessions_dir_option_beats_the_environment(cli, root, tmp_path):
    other = tmp_path / "elsewhere"
    assert cli("init", "x", "--sessions-dir", other).exit_code == 0
    assert (other / "x" / "state.json").exists() and not (root / "x").exists()
    assert _json(cli("status", "x", "--json", "--sessions-dir", other))["total_steps"] == 0
    assert_one_line_error(cli("status", "x"), contains="no session 'x'")


# an empty or whitespace-only root, by option or variable: (how, the value, what the line says)
BLANK_ROOT = [("option", "", "--sessions-dir is empty"), ("environment", "", "UAVQ_SESSIONS_DIR is set but empty"),
              ("option", "  ", "--sessions-dir is only whitespace"),
              ("environment", " \t ", "UAVQ_SESSIONS_DIR is set but only whitespace")]


@pytest.mark.parametrize("how, value, says, cmd",
                         [(*b, c) for b in BLANK_ROOT for c in (["init", "x"], ["list"], ["status", "x"])]
                         + [(*b, ["tune", "--no-png"]) for b in BLANK_ROOT if b[0] == "environment"])  # (no option)
def test_an_empty_or_blank_sessions_dir_is_refused_naming_which(cli, tmp_path, monkeypatch, how, value, says, cmd):
    """Not ./sessions (click reads an empty variable as unset) nor the working folder (Path("") is "."); a
    whitespace-only one used to be a folder called "  " in the working folder: `init` made it, `list` read it."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    if how == "option":
        monkeypatch.delenv("UAVQ_SESSIONS_DIR", raising=False)
        r = cli(*cmd, "--sessions-dir", value)
    else:
        monkeypatch.setenv("UAVQ_SESSIONS_DIR", value)
        r = cli(*cmd)
    assert_one_line_error(r, 2, says)
    assert list(work.iterdir()) == []


def test_an_option_beside_a_blank_variable_wins(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("UAVQ_SESSIONS_DIR", "  ")
    r = cli("init", "x", "--sessions-dir", tmp_path / "here")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "here" / "x" / "config.json").exists()


BAD_INIT = [
    (["--grid", "0x5"], "--grid"),
    (["--grid", "1x1"], "--grid"),
    (["--grid", "abc"], "--grid"),
    (["--grid", "5x"], "--grid"),
    (["--goal", "6,5"], "outside"),
    (["--goal", "0,1"], "outside"),
    (["--start", "9,9"], "outside"),
    (["--obstacle", "5,5"], "obstacle"),
    (["--obstacle", "1,1"], "obstacle"),
    (["--obstacle", "7,7"], "outside"),
    (["--start", "5,5"], "same cell"),
    (["--start", "2,2", "--goal", "2,2"], "same cell"),
    (["--obstacle", "4,5", "--obstacle", "5,4"], "wall"),
    (["--goal", "x,y"], "--goal"),
    (["--alpha", "0"], "--alpha"),
    (["--alpha", "1.5"], "--alpha"),
    (["--alpha", "-0.1"], "--alpha"),
    (["--gamma", "-0.1"], "--gamma"),
    (["--gamma", "1.1"], "--gamma"),
    (["--epsilon", "2"], "--epsilon"),
    (["--epsilon", "-0.5"], "--epsilon"),
    (["--kp", "-1"], "--kp"),
    (["--ki", "-0.1"], "--ki"),
    (["--kd", "-0.9"], "--kd"),
    (["--radius", "-0.3"], "--radius"),
    (["--radius", "0"], "--radius"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**200)], "--seed"),
    (["--seed", str(2**63)], "less than or equal to 9223372036854775807"),
    (["--radius", "1000"], "--radius"),
    (["--radius", "0.5"], "below half the cell size 1 m"),
    (["--radius", "0.3", "--cell-size", "0.5"], "below half the cell size 0.5 m"),
    (["--epsilon-decay", "0"], "--epsilon-decay"),
    (["--epsilon-decay", "1.01"], "--epsilon-decay"),
    (["--epsilon-min", "-0.1"], "--epsilon-min"),
    (["--epsilon", "0.1", "--epsilon-min", "0.2"], "--epsilon-min"),
    # finite, but the first Q update (or an episode's return) would overflow to inf
    (["--step-reward", "1e308", "--goal-reward", "1e308"], "reward"),
    (["--goal-reward", "1e10"], "--goal-reward"),
    (["--step-reward", "-1e10"], "--step-reward"),
    (["--wind", "1e308,0"], "--wind"),           # a simulated position would overflow on the first tick
    (["--gust", "1e308"], "--gust"),
    (["--noise", "1e308"], "--noise"),
    (["--backend", "mavlink", "--connect", "udpin:0.0.0.0:14550", "--origin", "1e308,0"], "--origin"),
]


@pytest.mark.parametrize("args,mention", BAD_INIT, ids=[" ".join(a) for a, _ in BAD_INIT])
def test_bad_init_options_are_refused(cli, root, args, mention):
    r = cli("init", "bad", *args)
    assert_one_line_error(r, code=2, contains=mention)
    assert not (root / "bad").exists()
    assert [p.name for p in root.iterdir()] == []         # no half-made session or temp folder


def test_existing_session_needs_force(cli, root):
    cli("init", "s", "--seed", "1")
    cli("train-episode", "s", "--quiet")
    assert_one_line_error(cli("init", "s"), code=2, contains="--force")
    assert load(root).total_steps > 0                     # untouched
    r = cli("init", "s", "--force", "--seed", "4")
    assert r.exit_code == 0
    s = load(root)
    assert s.total_steps == 0 and s.config.learning.seed == 4
    assert sorted(p.name for p in root.iterdir()) == ["s"]


@pytest.mark.parametrize("cmd", [["status", "ghost"], ["status", "ghost", "--json"], ["show-q", "ghost"],
                                 ["train-episode", "ghost"], ["fly-policy", "ghost"], ["status", "../etc"]])
def test_unknown_session_is_exit_2(cli, root, cmd):
    assert_one_line_error(cli(*cmd), code=2)
    assert not (root / "ghost").exists()


def test_fly_policy_refuses_a_looping_policy(cli, root):
    cli("init", "s")
    q = np.zeros((5, 5, 4))
    q[0, 0, 3] = 1.0  # (1,1): East
    q[1, 0, 1] = 1.0  # (2,1): West, back again
    write_q_table(root, "s", q)
    line = assert_one_line_error(cli("fly-policy", "s"), code=None, contains="loops (… 1,1 → 2,1 → 1,1)")
    assert "train more episodes" in line
    assert len((root / "s" / "journal.jsonl").read_bytes().splitlines()) == 1  # its header: no step flown


def test_fly_policy_bad_from_text(cli, root):
    cli("init", "s")
    assert_one_line_error(cli("fly-policy", "s", "--from", "abc"), code=2, contains="--from")


@pytest.mark.parametrize("cell", ["9,9", "3,3"])
def test_fly_policy_from_a_cell_not_in_the_grid_is_exit_2(cli, root, cell):
    cli("init", "s", "--obstacle", "3,3")
    assert_one_line_error(cli("fly-policy", "s", "--from", cell), code=2, contains="--from")


def test_fly_policy_from_a_cell_not_in_the_grid_is_refused(cli, root):
    cli("init", "s", "--obstacle", "3,3")
    for cell in ("9,9", "3,3", "0,1"):
        assert_one_line_error(cli("fly-policy", "s", "--from", cell), code=None, contains=f"--from {cell}")


def test_smoke_default_session_converges_and_flies_8_steps(cli, root):
    """The README's demo in small: a default 5x5 session, seed 0, 80 episodes on the simulator."""
    assert cli("init", "demo", "--seed", "0").exit_code == 0
    r = cli("train-episode", "demo", "--episodes", "80", "--quiet")
    assert r.exit_code == 0, r.output
    d = _json(cli("status", "demo", "--json"))
    assert d["episodes_completed"] == 80 and d["converged"] is True
    assert d["converged_at_episode"] is not None and 1 <= d["converged_at_episode"] <= 80
    assert d["shortest_path_steps"] == 8
    assert 10 <= d["episode_steps"][0] <= 300                  # first episodes take tens of steps or more
    f = _json(cli("fly-policy", "demo", "--json"))
    assert f["steps"] == 8 and f["optimal"] is True and f["path"][0] == [1, 1] and f["path"][-1] == [5, 5]
    assert set(f["actions"]) <= {"North", "East"} and len(f["flight_times_s"]) == 8
    human = cli("fly-policy", "demo", "--from", "3,3")
    assert human.exit_code == 0 and "4 steps (shortest 4)" in human.stdout
    assert _json(cli("status", "demo", "--json"))["total_steps"] == d["total_steps"]  # flying learns nothing


@pytest.mark.parametrize("args", [["train-episode", "s", "-n", "0"], ["train-episode", "s", "--max-steps", "0"],
                                  # absurd counts (--max-steps 1: the unbounded command trained and exited 0)
                                  ["train-episode", "s", "-n", str(2**70), "--max-steps", "1"],
                                  ["train-episode", "s", "--max-steps", str(2**70)],
                                  ["train-episode", "s", "--until-converged", "--patience", str(2**70),
                                   "--max-steps", "1"],
                                  ["show-q", "s", "--format", "xml"], ["init"], ["status", "s", "--bogus"]])
def test_usage_errors_exit_2_without_traceback(cli, root, args):
    cli("init", "s")
    r = cli(*args)
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit)
    assert "Traceback" not in r.output and r.stdout == ""
    assert load(root).total_steps == 0


def test_an_absurd_episode_count_is_one_line_from_the_console_script(root, monkeypatch, capsys):
    """The console script (main, not CliRunner) turns the option's bound into one error line, exit 2."""
    import sys

    from uavq_cli.cli.program import main

    cli_args = ["train-episode", "s", "--episodes", str(2**70), "--max-steps", "1"]
    make_session(root)
    monkeypatch.setenv("PYDANTIC_DISABLE_PLUGINS", "1")  # main() sets it; the test process gets it back
    monkeypatch.setattr(sys, "argv", ["uavq", *cli_args])
    with pytest.raises(SystemExit) as exit_:
        main()
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert exit_.value.code == 2 and out.out == "" and len(lines) == 1, out
    assert lines[0].startswith("error: ") and "--episodes" in lines[0] and "1<=x<=1000000" in lines[0]
    assert load(root).total_steps == 0


@pytest.mark.parametrize("args,option", [(["--kp", "inf"], "--kp"), (["--radius", "inf"], "--radius"),
                                         (["--wind", "nan,0"], "--wind"), (["--goal-reward", "inf"], "--goal-reward")])
def test_non_finite_values_are_refused_naming_the_option(cli, root, args, option):
    assert_one_line_error(cli("init", "bad", *args), code=2, contains=option)


def test_non_finite_values_are_refused_in_one_line(cli, root):
    for args in (["--kp", "inf"], ["--radius", "inf"], ["--wind", "nan,0"], ["--kd", "nan"]):
        assert_one_line_error(cli("init", "bad", *args), code=None)
        assert [p.name for p in root.iterdir()] == []


def test_until_converged_stops_after_patience_optimal_episodes(cli, root):
    """`make demo`'s training command: stops once the greedy policy was optimal after --patience episodes."""
    cli("init", "demo", "--seed", "0")
    j = _json(cli("train-episode", "demo", "--until-converged", "--patience", "5", "--json"))
    assert j["stopped"] == "converged" and j["converged"] is True
    flags = [e.greedy_optimal for e in load(root, "demo").episodes]
    assert all(flags[-5:]) and not all(flags[-6:])     # stopped at the first run of 5, not later
    assert j["converged_at_episode"] == len(flags) - 4
    again = _json(cli("train-episode", "demo", "--until-converged", "--patience", "5", "--json"))
    assert again["steps_this_run"] == 0 and again["stopped"] == "converged"   # already there: flies nothing
    r = cli("train-episode", "demo", "--until-converged", "-n", "2", "--patience", "50", "--json")
    assert _json(r)["episodes_finished_this_run"] == [len(flags) + 1, len(flags) + 2]  # -n still caps it


def test_walled_off_goal_is_refused_on_a_larger_grid(cli, root):
    r = cli("init", "wall", "--grid", "101x100", "--goal", "101,100", "--obstacle", "100,100", "--obstacle", "101,99")
    assert_one_line_error(r, code=2, contains="wall")


def test_live_view_on_a_terminal_trains_the_same(root):
    """With a terminal (forced through rich's TTY_COMPATIBLE) train-episode draws the paper's GUI panel."""
    import subprocess

    from conftest import subprocess_env, uavq_argv

    from uavq_cli.config import SessionConfig
    from uavq_cli.session import create_session

    for name in ("live", "plain"):
        create_session(root, name, SessionConfig())
    env = dict(subprocess_env(root), TTY_COMPATIBLE="1", TTY_INTERACTIVE="1", COLUMNS="100")
    live = subprocess.run(uavq_argv("train-episode", "live", "-n", "2", "--max-steps", "60"), env=env,
                          capture_output=True, text=True, timeout=60)
    assert live.returncode == 0, live.stderr
    assert "Q-values here" in live.stdout and "\x1b[" in live.stdout
    assert "position" in live.stdout and " m (over cell " in live.stdout  # the paper GUI's UAV position
    plain = subprocess.run(uavq_argv("train-episode", "plain", "-n", "2", "--max-steps", "60", "--quiet"),
                           env=subprocess_env(root), capture_output=True, text=True, timeout=60)
    assert plain.returncode == 0 and "\x1b[" not in plain.stdout and "Q-values here" not in plain.stdout
    assert (root / "live" / "journal.jsonl").read_bytes() == (root / "plain" / "journal.jsonl").read_bytes()


def test_a_full_disk_behind_stderr_is_one_error_line_on_stdout_saying_what_is_committed(cli, root):
    """A real process with stderr on /dev/full: the "resuming episode" line cannot be written, so the one
    error line goes to stdout, names the operation and says what is committed."""
    import subprocess

    from conftest import subprocess_env, train_here, uavq_argv

    make_session(root)
    train_here(root, max_steps=3)
    with open("/dev/full", "w") as full:
        p = subprocess.run(uavq_argv("train-episode", "s", "--episodes", "1"), env=subprocess_env(root),
                           stdout=subprocess.PIPE, stderr=full, text=True, timeout=60)
    assert p.returncode == 1, p.stdout
    assert p.stdout.splitlines() == ["error: writing to stderr: No space left on device; 3 steps committed, the "
                                     "session is consistent; send stderr somewhere it can be written and run "
                                     "train-episode again"]
    assert load(root).total_steps == 3
    assert "is sound" in cli("check", "s").stdout


def test_debug_shows_the_traceback_and_plain_runs_do_not(cli, root):
    r = cli("--debug", "status", "ghost")
    assert r.exit_code == 2 and "Traceback" in r.stderr and "SessionNotFound" in r.stderr
    assert_one_line_error(cli("status", "ghost"), code=2)


def test_os_errors_are_one_line(cli, root, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert_one_line_error(cli("init", "x", "--sessions-dir", blocker), code=None)
    assert_one_line_error(cli("status", "x", "--sessions-dir", blocker), code=2)


def test_sim_speed_paces_the_flight_and_changes_nothing_learned(cli, root):
    import time

    cli("init", "fast", "--seed", "5")
    cli("init", "paced", "--seed", "5")
    cli("train-episode", "fast", "--max-steps", "6", "--quiet")
    t = time.monotonic()
    r = cli("train-episode", "paced", "--max-steps", "6", "--quiet", "--sim-speed", "50")
    elapsed = time.monotonic() - t
    assert r.exit_code == 0, r.output
    flown = load(root, "paced").total_flight_s
    assert elapsed >= flown / 50 * 0.9  # it slept out the simulated flight time at 50x
    assert (root / "paced" / "journal.jsonl").read_bytes() == (root / "fast" / "journal.jsonl").read_bytes()


@pytest.mark.parametrize("value", ["0", "-2"])
def test_sim_speed_must_be_positive(cli, root, value):
    cli("init", "s")
    assert_one_line_error(cli("train-episode", "s", "--sim-speed", value), code=2, contains="--sim-speed")


BAD_RUN_OPTIONS = [["--sim-speed", "0"], ["--sim-speed", "-1"], ["--sim-speed", "nan"], ["--backend", "foo"],
                   ["--connect", "bogus"], ["--heartbeat-timeout", "0"],
                   ["--backend", "mavlink", "--connect", "tcp:127.0.0.1:9", "--sim-speed", "2"]]


@pytest.mark.parametrize("cmd", ["train-episode", "fly-policy"])
@pytest.mark.parametrize("bad", BAD_RUN_OPTIONS, ids=[" ".join(b) for b in BAD_RUN_OPTIONS])
def test_a_refused_flight_option_changes_nothing_on_disk(cli, root, cmd, bad):
    """Refused before the session is opened for training, which would create its missing lock file."""
    make_session(root)
    (root / "s" / "lock").unlink(missing_ok=True)
    before = {p.name: p.read_bytes() for p in (root / "s").iterdir()}
    assert_one_line_error(cli(cmd, "s", *bad), 2, bad[-2])
    assert {p.name: p.read_bytes() for p in (root / "s").iterdir()} == before


def test_fly_policy_on_an_untrained_session_says_it_has_no_steps_yet(cli, root):
    cli("init", "fresh")
    r = cli("fly-policy", "fresh")
    line = assert_one_line_error(r, code=1, contains="session 'fresh' has no steps yet: train it first "
                                                     "(uavq train-episode fresh)")
    assert "stays put" not in line


def test_fly_policy_that_runs_into_a_wall_says_so(cli, root):
    cli("init", "s")
    q = np.zeros((5, 5, 4))
    q[4, 4, 0] = 1.0  # something learned far from the path: from 1,1 the greedy choice is still North
    write_q_table(root, "s", q)
    r = cli("fly-policy", "s")
    line = assert_one_line_error(r, code=None, contains="stays put at 1,5")  # all-zero Q: North, North, ... into the wall
    assert r.exit_code != 0 and "train more episodes" in line


def test_a_decaying_epsilon_is_stored_shown_and_used(cli, root):
    r = cli("init", "d", "--epsilon", "0.6", "--epsilon-decay", "0.9", "--epsilon-min", "0.05", "--seed", "2")
    assert r.exit_code == 0 and "ε=0.6×0.9^(e−1) ≥ 0.05" in r.stdout, r.stdout
    assert cli("train-episode", "d", "-n", "3", "--quiet").exit_code == 0
    d = json.loads(cli("status", "d", "--json").stdout)
    assert (d["epsilon"], d["epsilon_decay"], d["epsilon_min"]) == (0.6, 0.9, 0.05)
    assert d["epsilon_now"] == pytest.approx(0.6 * 0.9 ** 3)  # episode 4 is next
    assert "(now 0.437)" in cli("status", "d").stdout
    cli("init", "c", "--epsilon", "0.6", "--seed", "2")  # the same seed with a constant ε learns otherwise
    cli("train-episode", "c", "-n", "3", "--quiet")
    assert (root / "c" / "journal.jsonl").read_bytes() != (root / "d" / "journal.jsonl").read_bytes()


def test_a_session_from_before_the_epsilon_schedule_still_reads_and_trains(cli, root):
    """config.json written before epsilon_decay/epsilon_min existed: constant ε, on both read paths."""
    import hashlib

    cli("init", "old", "--seed", "4")
    cfg_path, state_path = root / "old" / "config.json", root / "old" / "state.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["learning"]["epsilon_decay"], cfg["learning"]["epsilon_min"]
    cfg_path.write_text(json.dumps(cfg))
    state = json.loads(state_path.read_text())
    state["config_sha256"] = hashlib.sha256(cfg_path.read_bytes()).hexdigest()  # as init would have written it
    state.pop("state_sha256")  # nor did that uavq seal state.json
    state_path.write_text(json.dumps(state))
    d = json.loads(cli("status", "old", "--json").stdout)  # the fast read path (matching SHA-256)
    assert (d["epsilon_decay"], d["epsilon_min"], d["epsilon_now"]) == (1.0, 0.0, 0.5)
    assert cli("train-episode", "old", "-n", "2", "--quiet").exit_code == 0
    cli("init", "new", "--seed", "4")
    cli("train-episode", "new", "-n", "2", "--quiet")
    assert (root / "old" / "journal.jsonl").read_bytes() == (root / "new" / "journal.jsonl").read_bytes()


def test_history_exports_every_committed_step_and_episode(cli, root, tmp_path):
    import csv as csv_mod
    import io as io_mod

    cli("init", "h", "--seed", "3")
    cli("train-episode", "h", "-n", "2", "--quiet")
    cli("train-episode", "h", "--max-steps", "5", "--quiet")  # an episode in progress: its steps count too
    d = json.loads(cli("status", "h", "--json").stdout)
    r = cli("history", "h")
    assert r.exit_code == 0, r.output
    rows = list(csv_mod.DictReader(io_mod.StringIO(r.stdout)))
    assert len(rows) == d["total_steps"] == sum(d["episode_steps"]) + 5
    journal = [json.loads(ln.split(b" ", 1)[1]) for ln in (root / "h" / "journal.jsonl").read_bytes().splitlines()[1:]]
    for row, rec in zip(rows, journal):
        assert (int(row["episode"]), int(row["k"]), int(row["x"]), int(row["y"])) == (rec["episode"], rec["k"], *rec["s"])
        assert row["action"] == ["North", "West", "South", "East"][rec["a"]]
        assert float(row["q"]) == rec["q"] and (int(row["x2"]), int(row["y2"])) == tuple(rec["s2"])  # exact floats
        assert float(row["end_x_m"]) == rec["pos_m"][0] and row["done"] == str(rec["done"])
    eps = [json.loads(ln) for ln in cli("history", "h", "--episodes", "-f", "jsonl").stdout.splitlines()]
    assert [e["steps"] for e in eps] == d["episode_steps"] and [e["episode"] for e in eps] == [1, 2]
    assert [e["return"] for e in eps] == d["episode_returns"]
    out = tmp_path / "h.csv"
    r = cli("history", "h", "--out", out)
    assert r.exit_code == 0 and f"wrote {d['total_steps']} steps to {out}" in r.stderr
    assert out.read_text() == cli("history", "h").stdout
    assert_one_line_error(cli("history", "h", "--out", tmp_path), code=2, contains="folder")
    assert_one_line_error(cli("history", "ghost"), code=2)


def test_history_of_a_journal_with_a_torn_tail_warns_and_leaves_the_torn_record_out(cli, root):
    import csv as csv_mod
    import io as io_mod

    cli("init", "t", "--seed", "4")
    cli("train-episode", "t", "--max-steps", "12", "--quiet")
    j = root / "t" / "journal.jsonl"
    data = j.read_bytes() + b'0123abcd {"t":"step","episode":1,"k":1'  # a crash in the middle of the next append
    j.write_bytes(data)
    r = cli("history", "t")
    assert r.exit_code == 0 and "warning: " in r.stderr and "journal.jsonl" in r.stderr, r.stderr
    assert len(list(csv_mod.DictReader(io_mod.StringIO(r.stdout)))) == 12
    assert j.read_bytes() == data  # a reader never writes


BAD_NAMES = ["a b", "tab\there", "new\nline", "caf\u00e9", "a\x1b[31mred", "   ", "x" * 65, "c" * 300,
             "a.b", ".hidden", "../x", "a/b", ""]


@pytest.mark.parametrize("name", BAD_NAMES, ids=range(len(BAD_NAMES)))
def test_names_outside_the_documented_alphabet_are_exit_2(cli, root, name):
    line = assert_one_line_error(cli("init", name), code=2, contains="is not a session name")
    assert "\x1b" not in line and ".new-" not in line and len(line) < 200
    assert [p.name for p in root.iterdir()] == []         # nothing created, not even a temp folder
    assert_one_line_error(cli("status", name), code=2, contains="is not a session name")


def test_the_longest_allowed_name_works(cli, root):
    name = "a-Z_9" + "x" * 59
    assert len(name) == 64
    assert cli("init", name).exit_code == 0
    assert _json(cli("status", name, "--json"))["session"] == name


def test_markup_in_a_message_is_printed_as_typed(cli, root, tmp_path):
    odd = tmp_path / "[bold]x"
    r = cli("status", "ghost", "--sessions-dir", odd)
    assert "[bold]x" in assert_one_line_error(r, code=2)


def test_history_out_into_a_missing_folder_names_that_file(cli, root):
    cli("init", "h")
    line = assert_one_line_error(cli("history", "h", "--out", "nope/h.csv"), code=1, contains="nope/h.csv")
    assert "No such file or directory" in line and ".tmp-" not in line


def test_output_that_is_not_a_terminal_is_not_wrapped(cli, root):
    """Piped to a log or grep, a long line stays one line (it used to be hard-wrapped at 80 columns)."""
    r = cli("init", "wrapped", "--epsilon", "0.123456789", "--seed", "123456789012")
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.stdout.splitlines() if "α=" in ln)
    assert len(line) > 80 and "backend sim" in line and "seed=123456789012" in line


@pytest.mark.parametrize("args", [("init", "d", "--backend", "mavlink", "--connect", "bogus"),
                                  ("train-episode", "s", "--backend", "mavlink", "--connect", "bogus"),
                                  ("fly-policy", "s", "--backend", "mavlink", "--connect", "bogus"),
                                  ("preflight", "s", "--connect", "bogus")])
def test_a_connect_value_that_is_not_a_mavlink_url_says_so(cli, root, args):
    """It used to reach pyserial and come back as a serial port error."""
    assert cli("init", "s").exit_code == 0
    assert_one_line_error(cli(*args), 2, "--connect 'bogus': not a MAVLink URL")


def test_init_stores_the_heartbeat_timeout(cli, root):
    d = _json(cli("init", "hb", "--backend", "mavlink", "--connect", "udpin:0.0.0.0:14550",
                  "--heartbeat-timeout", "3", "--json"))
    assert d["config"]["mavlink"]["heartbeat_timeout_s"] == 3.0
    assert_one_line_error(cli("init", "hb2", "--heartbeat-timeout", "0"), 2, "--heartbeat-timeout")


def test_history_json_is_one_document_of_rows(cli, root):
    cli("init", "s")
    cli("train-episode", "s", "-n", "2", "--quiet")
    d = _json(cli("history", "s", "--json"))
    assert d["session"] == "s" and d["kind"] == "steps" and d["columns"] == STEP_COLUMNS_DOC
    assert len(d["rows"]) == load(root, "s").total_steps and d["rows"][0]["k"] == 0
    e = _json(cli("history", "s", "--episodes", "--json"))
    assert [r["episode"] for r in e["rows"]] == [1, 2]


STEP_COLUMNS_DOC = ["episode", "k", "x", "y", "action", "reward", "x2", "y2", "q", "done", "flight_s", "end_x_m",
                    "end_y_m"]


def test_training_a_converged_session_says_it_still_explores(cli, root):
    cli("init", "s")
    _json(cli("train-episode", "s", "--until-converged", "--json"))
    r = cli("train-episode", "s", "--quiet")
    assert r.exit_code == 0
    assert "note: the greedy policy is already optimal; this episode still explores (ε=0.5)" in r.stderr


def test_until_converged_that_runs_out_of_episodes_says_so(cli, root):
    cli("init", "s")
    r = cli("train-episode", "s", "--until-converged", "-n", "3", "--quiet")
    assert r.exit_code == 0
    assert "note: not converged within 3 episodes" in r.stderr and "--until-converged needs 10" in r.stderr


def test_tune_writes_its_png_beside_the_sessions_not_in_the_working_folder(cli, root, tmp_path):
    r = cli("tune")
    assert r.exit_code == 0, r.output
    assert (root / "tune.png").exists() and not (tmp_path / "tune.png").exists()


# ---- issue 19 item 12: small things a new user reads ----

def test_a_position_that_rounds_to_zero_is_printed_0_00_never_minus_0_00():
    from uavq_cli.cli.text import metres_text

    assert [metres_text(v) for v in (-0.001, -0.0, 0.004, -0.005, -1.234)] == ["0.00", "0.00", "0.00", "-0.01",
                                                                                 "-1.23"]


@pytest.mark.parametrize("args, says", [(["train-episode", "s", "--max-steps", "abc"], "'abc' is not a whole number"),
                                        (["init", "s", "--alpha", "zz"], "'zz' is not a number")])
def test_a_value_of_the_wrong_kind_is_named_in_plain_words(root, monkeypatch, capsys, args, says):
    from uavq_cli.cli.program import main

    monkeypatch.setattr(sys, "argv", ["uavq", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert says in err and "valid int range" not in err and "valid float" not in err


def test_a_mavlink_url_with_a_port_out_of_range_says_so(cli):
    line = assert_one_line_error(cli("init", "s", "--backend", "mavlink", "--connect", "udp:1.2.3.4:99999"), 2)
    assert "port 99999 is out of range 1–65535" in line


@pytest.mark.parametrize("cmd", ["train-episode", "fly-policy"])
def test_a_url_given_to_the_simulator_is_refused_not_ignored(cli, root, cmd):
    make_session(root)
    line = assert_one_line_error(cli(cmd, "s", "--backend", "sim", "--connect", "tcp:127.0.0.1:5760"), 2)
    assert "the simulator connects to nothing" in line and "--backend mavlink" in line


def test_the_console_script_registers_only_its_commands_group():
    """COMMANDS names every command's module, and the console script builds only that group (typer converts
    every registered command's signature before it runs one: a tenth of `uavq status`). A command line that
    names no command, or one uavq does not have, gets every group, so --help and click's "did you mean"
    still see them all."""
    import typer.main

    from uavq_cli.cli.program import COMMANDS, GROUPS, build_app, groups_for

    assert sorted(typer.main.get_command(build_app()).commands) == sorted(COMMANDS)
    for group in GROUPS:
        names = set(typer.main.get_command(build_app((group,))).commands)
        assert names == {c for c, g in COMMANDS.items() if g == group}, group
    assert groups_for(["status", "s", "--json"]) == ("inspect",)
    assert groups_for(["--debug", "train-episode", "s"]) == ("train",)
    assert groups_for(["status", "--help"]) == ("inspect",)
    for argv in ([], ["--help"], ["--version"], ["statuz", "s"]):
        assert groups_for(argv) == GROUPS, argv


def test_uavq_status_from_the_console_script_imports_no_other_commands_module(root):
    """The real process: `uavq status` loads the inspect group and none of the others."""
    import subprocess

    make_session(root)
    code = ("import sys\nsys.argv = ['uavq', 'status', 's', '--sessions-dir', sys.argv[1]]\n"
            "from uavq_cli.cli import main\ntry:\n    main()\nexcept SystemExit as e:\n    assert e.code == 0, e.code\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('uavq_cli.cli.'))), file=sys.stderr)")
    r = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    loaded = set(r.stderr.split())
    assert "uavq_cli.cli.inspect" in loaded and "greedy policy" in r.stdout, (loaded, r.stdout)
    others = {f"uavq_cli.cli.{g}" for g in ("create", "train", "manage", "integrity", "drone", "analysis", "export")}
    assert not loaded & others, loaded & others
