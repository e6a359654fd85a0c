"""A stream that cannot be written (``>/dev/full``, ``2>/dev/full``): one error line that names the stream and
says what the command did, on the other stream, and a non-zero exit; never a traceback, never a bare
``[Errno 28]``, never exit code 120 from a flush at exit. Real processes, real /dev/full."""

import json
import subprocess

import pytest
from conftest import load, make_session, subprocess_env, train_here, uavq_argv

FULL = "No space left on device"


def _run(root, *args, full="stdout", stdin=subprocess.DEVNULL):
    """Run uavq with ``full`` ("stdout" or "stderr") on /dev/full; (returncode, the other stream's text)."""
    with open("/dev/full", "w") as dev_full:
        streams = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, full: dev_full}
        p = subprocess.run(uavq_argv(*args), env=subprocess_env(root), stdin=stdin, text=True, timeout=120,
                           **streams)
    other = p.stderr if full == "stdout" else p.stdout
    assert "Traceback" not in other and "Exception ignored" not in other, other
    assert p.returncode == 1, (p.returncode, other)
    return other.splitlines()


def test_help_to_a_full_stdout_is_one_line(root):
    assert _run(root, "--help") == [f"error: writing to stdout: {FULL}; nothing was changed"]


def test_set_to_a_full_stdout_says_the_setting_was_changed(root):
    make_session(root)
    lines = _run(root, "set", "s", "--heading", "20")
    assert lines == [f"error: writing to stdout: {FULL}; session s: mavlink.heading_deg 90.0 → 20.0 (changed; "
                     f"nothing learned was touched)"]
    assert json.loads((root / "s" / "config.json").read_text())["mavlink"]["heading_deg"] == 20.0


@pytest.mark.parametrize("argv,done", [
    (("cp", "s", "t"), "session s was copied to t"),
    (("rm", "s", "--yes"), "session s was deleted"),
    (("rebuild", "s"), "session s was rebuilt"),
    (("status", "s"), None),
    (("train-episode", "s", "--max-steps", "2"), "5 steps committed, the session is consistent; send stdout "
                                                  "somewhere it can be written and run train-episode again"),
])
def test_a_full_stdout_names_the_stream_and_what_was_done(root, argv, done):
    make_session(root)
    train_here(root, max_steps=3)
    lines = _run(root, *argv)
    errors = [ln for ln in lines if ln.startswith("error:")]     # (train-episode's progress lines go to stderr too)
    assert errors == lines[-1:] and lines[-1].startswith(f"error: writing to stdout: {FULL}"), lines
    if done is not None:
        assert done in lines[-1], lines
    assert (root / "t").exists() == (argv[0] == "cp") and (root / "s").exists() == (argv[0] != "rm")


def test_rm_with_a_full_stderr_asks_nothing_deletes_nothing_and_says_so_on_stdout(root):
    make_session(root)
    assert _run(root, "rm", "s", full="stderr") == [f"error: writing to stderr: {FULL}; nothing was deleted"]
    assert (root / "s" / "config.json").exists()


def test_list_and_history_with_a_full_stderr_say_what_was_done_on_stdout(root, tmp_path):
    assert _run(root, "list", full="stderr") == [f"error: writing to stderr: {FULL}; nothing was changed"]
    make_session(root)
    train_here(root, max_steps=4)
    out = tmp_path / "h.csv"
    assert _run(root, "history", "s", "--out", str(out), full="stderr") == [
        f"error: writing to stderr: {FULL}; {out} was written (4 steps)"]
    assert len(out.read_text().splitlines()) == 5
    assert load(root).total_steps == 4


def test_reproduce_to_a_full_stdout_says_which_file_it_wrote(root, tmp_path):
    out = tmp_path / "seeds.csv"
    lines = _run(root, "reproduce", "--seeds", "2", "--episodes", "3", "--csv", str(out))
    assert lines == [f"error: writing to stdout: {FULL}; no session was touched; {out} was written"]
    assert len(out.read_text().splitlines()) == 3
