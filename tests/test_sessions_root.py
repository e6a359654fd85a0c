"""Where the sessions live: a whitespace-only --sessions-dir or UAVQ_SESSIONS_DIR is refused like an empty
one (tests/test_cli.py has the empty ones), naming which; an option given beside a blank variable wins."""

import pytest
from conftest import assert_one_line_error

BLANK = [("option", "--sessions-dir is only whitespace"),
         ("environment", "UAVQ_SESSIONS_DIR is set but only whitespace")]


@pytest.mark.parametrize("how, says, cmd", [(*b, c) for b in BLANK for c in (["init", "x"], ["list"], ["status", "x"])]
                         + [(*BLANK[1], ["tune", "--no-png"])])  # tune takes the variable, no option
def test_a_whitespace_only_sessions_dir_is_refused_naming_which(cli, tmp_path, monkeypatch, how, says, cmd):
    """It used to be a folder called "  " in the working folder: `init` made it, `list` read it."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    if how == "option":
        monkeypatch.delenv("UAVQ_SESSIONS_DIR", raising=False)
        r = cli(*cmd, "--sessions-dir", "  ")
    else:
        monkeypatch.setenv("UAVQ_SESSIONS_DIR", " \t ")
        r = cli(*cmd)
    assert_one_line_error(r, 2, says)
    assert list(work.iterdir()) == []


def test_an_option_beside_a_blank_variable_wins(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("UAVQ_SESSIONS_DIR", "  ")
    r = cli("init", "x", "--sessions-dir", tmp_path / "here")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "here" / "x" / "config.json").exists()
