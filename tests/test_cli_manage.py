"""`uavq list`, `cp`, `rm` and `set` through CliRunner, and the warning for an unconfirmed room mapping."""

import json

import pytest
from conftest import assert_one_line_error, load

from uavq_cli.cli import app


def _ok(r):
    assert r.exit_code == 0, r.output
    return r


def test_list_shows_a_table_and_json(cli, root):
    _ok(cli("init", "a"))
    _ok(cli("train-episode", "a", "-n", "2", "--quiet"))
    _ok(cli("init", "b"))
    out = _ok(cli("list")).stdout.splitlines()
    assert out[0].split() == ["name", "episodes", "steps", "greedy", "optimal", "backend", "last", "trained"]
    a = out[1].split()
    assert a[:5] == ["a", "2", str(load(root, "a").total_steps), "no", "sim"] and a[-1] == "UTC"
    assert out[2].split() == ["b", "0", "0", "no", "sim", "never"]
    d = json.loads(_ok(cli("list", "--json")).stdout)
    assert [r["name"] for r in d["sessions"]] == ["a", "b"]
    assert d["sessions"][0]["episodes"] == 2 and d["sessions"][1]["last_trained"] is None


def test_cp_then_rm_asks_or_takes_yes(cli, runner, root):
    _ok(cli("init", "a"))
    _ok(cli("cp", "a", "b"))
    assert (root / "b" / "journal.jsonl").exists()
    r = runner.invoke(app, ["rm", "b"], input="n\n")
    assert r.exit_code == 1 and (root / "b").exists()
    _ok(runner.invoke(app, ["rm", "b"], input="y\n"))
    assert not (root / "b").exists()
    _ok(cli("cp", "a", "c"))
    _ok(cli("rm", "c", "--yes"))
    assert not (root / "c").exists()
    assert_one_line_error(cli("rm", "nope", "--yes"), 2, "no session 'nope'")


@pytest.mark.parametrize("cmd, says", [(["rm", "s", "--yes"], "uavq does not delete through a link"),
                                       (["init", "s", "--force"], "uavq does not replace a session through a link"),
                                       (["init", "s"], "uavq does not replace a session through a link")])
def test_a_session_folder_that_is_a_symbolic_link_is_never_deleted_or_replaced_through_it(cli, root, tmp_path, cmd,
                                                                                          says):
    elsewhere = tmp_path / "elsewhere"
    _ok(cli("init", "real", "--sessions-dir", elsewhere))
    _ok(cli("train-episode", "real", "--max-steps", "3", "--sessions-dir", elsewhere))
    before = {p.name: p.read_bytes() for p in (elsewhere / "real").iterdir()}
    (root / "s").symlink_to(elsewhere / "real")
    r = cli(*cmd)
    line = assert_one_line_error(r, 2, says)
    assert f"{root / 's'} is a symbolic link to {elsewhere / 'real'}" in line
    assert "remove the link yourself" in line and f"--sessions-dir {elsewhere}" in line
    assert r.stdout == ""                                 # never "deleted session s"
    assert sorted(p.name for p in root.iterdir()) == ["s"] and (root / "s").is_symlink()  # no .s.old-PID
    assert {p.name: p.read_bytes() for p in (elsewhere / "real").iterdir()} == before


def test_set_changes_flight_settings_and_check_stays_sound(cli, root):
    _ok(cli("init", "s"))
    _ok(cli("train-episode", "s", "--quiet"))
    r = _ok(cli("set", "s", "--origin", "0.5,-1", "--heading", "0", "--battery-min", "30", "--fence-margin", "1",
                "--heartbeat-timeout", "5"))
    assert "5 flight settings changed" not in r.stdout and "mavlink.heading_deg: 90.0 → 0.0" in r.stdout
    m = load(root).config.mavlink
    assert (m.origin_n_m, m.origin_e_m, m.heading_deg, m.battery_min_pct, m.fence_margin_m, m.heartbeat_timeout_s) \
        == (0.5, -1.0, 0.0, 30.0, 1.0, 5.0)
    chk = _ok(cli("check", "s"))
    assert "is sound" in chk.stdout and "note" not in chk.stdout
    _ok(cli("train-episode", "s", "--quiet"))  # and it still trains


def test_set_run_again_after_a_kill_between_its_two_replaces_seals_the_config(cli, root):
    """The kill is simulated by what it leaves: set's new config.json beside the state.json from before it
    (the second replace never happened), so state.json records the old config's SHA-256."""
    _ok(cli("init", "s"))
    _ok(cli("train-episode", "s", "--quiet"))
    state_before = (root / "s" / "state.json").read_bytes()
    _ok(cli("set", "s", "--heading", "0"))
    (root / "s" / "state.json").write_bytes(state_before)
    assert "flight settings differ" in _ok(cli("check", "s")).stdout
    r = _ok(cli("set", "s", "--heading", "0"))             # the same set again: no value changes
    assert "state.json now records config.json as it is" in r.stdout
    chk = _ok(cli("check", "s"))
    assert "is sound" in chk.stdout and "note" not in chk.stdout and "edited" not in chk.stdout
    assert load(root).config.mavlink.heading_deg == 0.0
    assert "nothing changed" in _ok(cli("set", "s", "--heading", "0")).stdout  # sealed: nothing more to do


def test_set_never_seals_a_state_json_that_fails_its_checksum(cli, root):
    _ok(cli("init", "s"))
    path = root / "s" / "state.json"
    st = json.loads(path.read_text())
    st["total_steps"] = 7
    path.write_text(json.dumps(st))
    assert_one_line_error(cli("set", "s", "--heading", "0"), 1, "state.json: fails its checksum")
    assert json.loads(path.read_text()) == st


def test_set_refuses_what_was_learned_and_bad_values_in_one_line(cli, root):
    _ok(cli("init", "s"))
    assert_one_line_error(cli("set", "s", "--alpha", "0.2"), 2, "--alpha is not a flight setting")
    assert_one_line_error(cli("set", "s", "--grid", "6x6"), 2, "--grid is not a flight setting")
    assert_one_line_error(cli("set", "s", "--heading", "999"), 2, "--heading")
    assert_one_line_error(cli("set", "s", "--connect", "bogus"), 2, "not a MAVLink URL")
    init_says = assert_one_line_error(cli("init", "d", "--backend", "mavlink"), 2)
    assert assert_one_line_error(cli("set", "s", "--backend", "mavlink"), 2) == init_says  # the same line
    assert load(root).config.backend == "sim"


def test_a_simulator_session_on_a_drone_with_the_default_mapping_says_so(cli, root):
    _ok(cli("init", "s"))
    r = cli("train-episode", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:9", "--quiet",
            "--heartbeat-timeout", "0.5")
    assert r.exit_code != 0
    assert "grid → room mapping was never given" in r.stderr and "uavq set s --origin" in r.stderr
    _ok(cli("set", "s", "--origin", "1,1", "--heading", "0"))
    r = cli("fly-policy", "s", "--backend", "mavlink", "--connect", "tcp:127.0.0.1:9")
    assert "never given" not in r.stderr


def test_set_never_seals_a_config_edited_beyond_its_flight_settings(cli, root):
    """α edited by hand: the journal's header sealed 0.1, so set (which seals any config.json that differs
    from the recorded hash) refuses rather than make the edit look like its own."""
    _ok(cli("init", "s"))
    _ok(cli("train-episode", "s", "--quiet"))
    path = root / "s" / "config.json"
    cfg = json.loads(path.read_text())
    cfg["learning"]["alpha"] = 0.2
    path.write_text(json.dumps(cfg, indent=2))
    files = {p.name: p.read_bytes() for p in (root / "s").iterdir() if p.name != "lock"}
    assert_one_line_error(cli("set", "s", "--heading", "0"), 1, "config.json: its learning settings differ")
    assert {p.name: p.read_bytes() for p in (root / "s").iterdir() if p.name != "lock"} == files


# ---- `uavq rm` asking: real stdin (a pipe, /dev/null) and a real terminal (a pty) ----

def _rm(root, stdin, *args, input=None):
    import subprocess

    from conftest import subprocess_env, uavq_argv

    return subprocess.run(uavq_argv("rm", *args), stdin=stdin, input=input, capture_output=True, text=True,
                          env=subprocess_env(root), timeout=60)


@pytest.mark.parametrize("answer, code", [(None, 1), ("maybe\nn\n", 1)])
def test_rm_reading_its_answer_from_a_pipe_or_dev_null_ends_the_prompts_line_and_deletes_nothing(root, answer, code):
    import subprocess

    from conftest import make_session

    make_session(root, "s")
    r = _rm(root, subprocess.DEVNULL if answer is None else None, "s", input=answer)
    assert r.returncode == code, r.stderr
    assert "Traceback" not in r.stderr and "Abort" not in r.stderr
    lines = r.stderr.splitlines()
    assert lines[-1] == "nothing deleted", r.stderr            # on its own line, not after the prompt
    assert all(ln == "delete session s (0 episodes, 0 steps)? [y/N]: " for ln in lines[:-1]), r.stderr
    assert (root / "s" / "config.json").exists() and r.stdout == ""


def test_rm_of_a_missing_session_says_so_before_asking(runner, root):
    r = runner.invoke(app, ["rm", "ghost"], input="y\n")
    assert r.exit_code == 2
    assert r.stderr.splitlines() == [f"error: no session 'ghost' in {root}"]  # no prompt first


def _rm_on_pty(root, keys: bytes):
    """``uavq rm s`` on a pty that is its controlling terminal; ``keys`` typed once the prompt is drawn."""
    import fcntl
    import os
    import pty
    import subprocess
    import termios

    from conftest import subprocess_env, uavq_argv

    master, slave = pty.openpty()

    def controlling_tty():
        os.setsid()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    proc = subprocess.Popen(uavq_argv("rm", "s"), stdin=slave, stdout=slave, stderr=slave, env=subprocess_env(root),
                            preexec_fn=controlling_tty, close_fds=True)
    os.close(slave)
    from test_render import read_pty

    out = read_pty(master, "[y/N]: ", lambda: os.write(master, keys))
    return proc.wait(timeout=60), out.replace("\r", "")


@pytest.mark.parametrize("keys, code", [(b"\x04", 1), (b"\x03", 130)], ids=["ctrl-d", "ctrl-c"])
def test_rm_at_a_terminal_ctrl_d_or_ctrl_c_at_the_prompt_deletes_nothing_without_a_traceback(root, keys, code):
    from conftest import make_session

    make_session(root, "s")
    rc, out = _rm_on_pty(root, keys)
    assert rc == code, out
    assert "Traceback" not in out and "Abort" not in out
    lines = [ln for ln in out.split("\n") if ln.strip()]
    assert lines[-1] == "nothing deleted", out
    assert lines[0].startswith("delete session s (0 episodes, 0 steps)? [y/N]: "), out
    assert (root / "s" / "config.json").exists()


# ---- `uavq config`: every setting in one place ----

def test_config_shows_every_setting_grouped_with_default_or_chosen_in_80_columns(cli, root):
    _ok(cli("init", "c", "--grid", "3x3x2", "--alpha", "0.2", "--obstacle", "2,2,1"))
    _ok(cli("set", "c", "--battery-min", "30", "--connect", "udpin:0.0.0.0:14550", "--move", "trajectory"))
    out = _ok(cli("config", "c")).stdout.splitlines()
    assert all(len(ln) <= 80 for ln in out), max(out, key=len)
    sections = [ln for ln in out[1:] if not ln.startswith(" ")]
    assert sections == ["grid", "rewards", "learning", "controller", "sim", "planning", "mavlink", "flight",
                        "session"]
    rows = {tuple(ln.split()[:1]) + (ln.split()[-1],): ln.split()[1:-1] for ln in out if ln.startswith("  ")}
    assert rows[("alpha", "chosen")] == ["0.2"] and rows[("gamma", "default")] == ["0.9"]
    assert rows[("goal", "default")] in (["3,3,2"], ["100"])       # the far corner is init's default goal
    assert rows[("obstacles", "chosen")] == ["2,2,1"]
    assert rows[("battery_min_pct", "chosen")] == ["30"] and rows[("connect", "chosen")] == ["udpin:0.0.0.0:14550"]
    assert rows[("level_spacing_m", "default")] == ["1"] and rows[("backend", "default")] == ["sim"]
    assert rows[("move", "chosen")] == ["trajectory"] and rows[("max_accel_mps2", "default")] == ["2"]
    d = json.loads(_ok(cli("config", "c", "--json")).stdout)
    assert d["session"] == "c"
    assert d["settings"]["learning"]["alpha"] == {"value": 0.2, "source": "chosen"}
    assert d["settings"]["mavlink"]["battery_min_pct"] == {"value": 30.0, "source": "chosen"}
    assert d["settings"]["grid"]["goal"] == {"value": [3, 3, 2], "source": "default"}
    assert d["settings"]["session"]["warm_start"] == {"value": None, "source": "default"}
    assert set(d["settings"]) == {"grid", "rewards", "learning", "controller", "sim", "planning", "mavlink",
                                  "flight", "session"}
    assert_one_line_error(cli("config", "ghost"), 2, "no session 'ghost'")


def test_optimal_now_is_called_greedy_optimal_and_converged_is_left_to_until_converged(cli, root):
    """list and status said "converged yes" after 3 episodes: they mean the greedy policy is optimal now.
    "converged" is --until-converged's word (optimal --patience episodes in a row)."""
    _ok(cli("init", "s", "--seed", "0"))
    _ok(cli("train-episode", "s", "-n", "25", "--quiet"))
    d = json.loads(_ok(cli("status", "s", "--json")).stdout)
    assert isinstance(d["greedy_optimal"], bool) and "greedy_optimal_since_episode" in d
    assert (d["converged"], d["converged_at_episode"]) == (d["greedy_optimal"], d["greedy_optimal_since_episode"])
    head = _ok(cli("list")).stdout.splitlines()[0]
    assert "greedy optimal" in head and "converged" not in head
    row = json.loads(_ok(cli("list", "--json")).stdout)["sessions"][0]
    assert row["greedy_optimal"] == d["greedy_optimal"] == row["converged"]


@pytest.mark.parametrize("dangling", [True, False], ids=["dangling", "live"])
def test_cp_onto_a_symbolic_link_is_refused_naming_the_link(cli, root, tmp_path, dangling):
    """A dangling link "does not exist", so cp copied and then failed to rename onto it, with
    "error: ROOT/.b.new-PID: Not a directory"; a link is now refused by name, live or not, and nothing is
    written through it or left behind."""
    _ok(cli("init", "a"))
    target = tmp_path / ("missing" if dangling else "real")
    if not dangling:
        _ok(cli("init", "real", "--sessions-dir", tmp_path))
    before = {} if dangling else {p.name: p.read_bytes() for p in target.iterdir()}
    (root / "b").symlink_to(target)
    line = assert_one_line_error(cli("cp", "a", "b"), 2, f"{root / 'b'} is a symbolic link to {target}")
    assert "remove the link yourself" in line and ("(missing)" in line) == dangling, line
    assert sorted(p.name for p in root.iterdir()) == ["a", "b"] and (root / "b").is_symlink()  # no .b.new-PID
    assert not target.exists() if dangling else {p.name: p.read_bytes() for p in target.iterdir()} == before
