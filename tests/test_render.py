"""The live views under a real pseudo-terminal: what train-episode and fly-policy draw while they fly.

Each test runs the real console script on a pty of a set size and reads every frame rich drew; the
assertions are on what the frames show, never on how fast they came."""

import fcntl
import os
import pty
import re
import signal
import struct
import subprocess
import termios

from conftest import subprocess_env, train_here, uavq_argv

from uavq_cli.config import SessionConfig
from uavq_cli.session import create_session

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def run_on_pty(root, *args, columns=120, rows=50, interrupt_after=None):
    """Run ``uavq ARGS`` on a pty of ``columns``×``rows``; return (exit code, raw output). With
    ``interrupt_after`` (a text), send SIGINT once that text has been drawn."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
    env = subprocess_env(root)
    env.pop("LINES", None)
    env["TERM"] = "xterm-256color"
    proc = subprocess.Popen(uavq_argv(*args), stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    chunks, sent = [], False
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the pty
            break
        if not data:
            break
        chunks.append(data)
        if interrupt_after and not sent and interrupt_after in ANSI.sub("", b"".join(chunks).decode(errors="replace")):
            proc.send_signal(signal.SIGINT)
            sent = True
    os.close(master)
    return proc.wait(timeout=120), b"".join(chunks).decode(errors="replace")


def frames(raw: str) -> list[list[str]]:
    """Every complete panel drawn, as lines of plain text."""
    text = ANSI.sub("", raw)
    out = []
    for part in text.split("╭─")[1:]:
        if "╰" not in part:
            continue
        body = part[:part.index("╰")]
        out.append(body.replace("\r", "").split("\n"))
    return out


def marker_cell(frame: list[str]) -> tuple[int, int]:
    header = next(ln for ln in frame if re.match(r"^│\s+1\s+2\s", ln))
    for ln in frame:
        m = re.match(r"^│\s+(\d+) ", ln)
        if m and "◉" in ln:
            return int(header[ln.index("◉")]), int(m.group(1))
    raise AssertionError("no ◉ in the frame:\n" + "\n".join(frame))


def row(frame: list[str], label: str) -> str:
    """The value of the info row ``label`` in a frame ("" if the frame has none)."""
    for ln in frame:
        if f" {label} " in ln:
            return ln.split(f" {label} ", 1)[1].strip(" │")
    return ""


def test_train_episode_live_view_shows_the_flown_cell_the_move_epsilon_and_convergence(root):
    create_session(root, "s", SessionConfig())
    code, raw = run_on_pty(root, "train-episode", "s", "-n", "2", "--sim-speed", "50")
    assert code == 0, raw[-2000:]
    fs = frames(raw)
    assert len(fs) > 5
    flying = [row(f, "flying") for f in fs]
    moves = [t for t in flying if re.match(r"^. (North|South|East|West): \d+,\d+ → \d+,\d+\s+\(ε=0\.5\)", t)]
    assert moves, flying[:5]  # the action and the target cell being flown
    checked = 0
    for f in fs:
        over = re.search(r"over cell (\d+),(\d+)", row(f, "position"))
        if over:
            x, y = int(over.group(1)), int(over.group(2))
            if 1 <= x <= 5 and 1 <= y <= 5:
                assert marker_cell(f) == (x, y), "\n".join(f)  # ◉ where the vehicle is, not where the move began
                assert row(f, "UAV cell").startswith(f"{x},{y}")
                checked += 1
    assert checked > 5
    assert any(row(f, "ε").startswith("0.5") for f in fs)
    assert any("optimal episodes in a row" in row(f, "convergence") or "optimal episode in a row" in row(f, "convergence")
               for f in fs)
    plain = ANSI.sub("", raw)
    # the per-episode verdict --quiet prints stays above the panel, and the panel uses the terminal's width
    assert re.search(r"episode 1: \d+ steps, return -?\d+, flight [\d.]+ s, greedy policy not optimal yet", plain)
    assert max(len(ln) for f in fs for ln in f) > 100


def test_the_marker_follows_the_vehicle_during_a_move_not_the_cell_it_started_from(root):
    create_session(root, "s", SessionConfig())
    code, raw = run_on_pty(root, "train-episode", "s", "--max-steps", "6", "--sim-speed", "20")
    assert code == 0, raw[-2000:]
    seen = []
    for f in frames(raw):
        m = re.match(r"^. \w+: (\d+),(\d+) → (\d+),(\d+)", row(f, "flying"))
        over = re.search(r"over cell (\d+),(\d+)", row(f, "position"))
        if m and over:
            frm, to = (int(m.group(1)), int(m.group(2))), (int(m.group(3)), int(m.group(4)))
            here = marker_cell(f)
            seen.append(here == to and frm != to)
            assert here == (int(over.group(1)), int(over.group(2)))
    assert any(seen), "no frame showed the vehicle past half-way to its target"


def test_ctrl_c_leaves_a_clean_screen_and_one_line(root):
    create_session(root, "s", SessionConfig())
    code, raw = run_on_pty(root, "train-episode", "s", "--sim-speed", "2", interrupt_after="(ε=0.5)")
    assert code == 130
    tail = raw[raw.rindex("╯"):]  # after the last panel drawn: erased, then the cursor back and one error line
    assert "\x1b[2K" in tail and "\x1b[?25h" in tail
    after = ANSI.sub("", tail[tail.rindex("\x1b[2K"):]).strip().splitlines()
    assert after and after[-1].startswith("error: interrupted"), after
    assert "Traceback" not in raw


def test_fly_policy_with_sim_speed_shows_the_live_view(root):
    create_session(root, "s", SessionConfig())
    train_here(root, "s", episodes=60)
    code, raw = run_on_pty(root, "fly-policy", "s", "--sim-speed", "20")
    assert code == 0, raw[-2000:]
    fs = frames(raw)
    assert any(re.match(r"move 1 of 8", row(f, "greedy policy")) for f in fs)
    assert any(re.match(r"^. (North|East): \d+,\d+ → \d+,\d+", row(f, "flying")) for f in fs)
    assert "8 steps (shortest 8) — optimal" in ANSI.sub("", raw)
