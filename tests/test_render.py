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
import sys
import termios

import pytest

from conftest import subprocess_env, train_here, uavq_argv

from uavq_cli.config import SessionConfig
from uavq_cli.records import EpisodeSummary
from uavq_cli.training import MoveStart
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
    out = read_pty(master, interrupt_after, lambda: proc.send_signal(signal.SIGINT))
    return proc.wait(timeout=120), out


def read_pty(master: int, when: str | None = None, act=None) -> str:
    """Everything the child writes to the pty ``master`` until it closes it (then ``master`` is closed),
    decoded; ``act()`` once, as soon as ``when`` has been drawn (escape sequences stripped)."""
    chunks, done = [], not when
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the pty
            break
        if not data:
            break
        chunks.append(data)
        if not done and when in ANSI.sub("", b"".join(chunks).decode(errors="replace")):
            act()
            done = True
    os.close(master)
    return b"".join(chunks).decode(errors="replace")


def type_on_terminal(root, *args, keys: bytes, after: str, columns: int, rows: int) -> tuple[int, str]:
    """Run ``uavq ARGS`` as the session leader of a pty of ``columns``×``rows`` (its controlling terminal,
    as in a shell) and type ``keys`` once ``after`` has been drawn: a typed Ctrl-C goes through the
    terminal's line discipline, which echoes it and sends SIGINT. Return (exit code, raw output)."""
    argv, env = uavq_argv(*args), subprocess_env(root)
    env.pop("LINES", None)
    env["TERM"] = "xterm-256color"
    pid, master = pty.fork()
    if pid == 0:  # the child: size its terminal before anything reads it, then become uavq
        try:
            fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
            os.execve(argv[0], argv, env)
        finally:
            os._exit(127)
    out = read_pty(master, after, lambda: os.write(master, keys))
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), out


_TOKEN = re.compile(r"\x1b\[([0-9;?]*)([A-Za-z])|(\r)|(\n)|([^\x1b\r\n]+)")
_SILENT = re.compile(r"[\x00-\x09\x0b\x0c\x0e-\x1a\x1c-\x1f]")  # C0 controls that leave no mark


def screen(raw: str, columns: int, rows: int) -> list[str]:
    """What a terminal shows after ``raw`` (scrollback and screen): text, CR, LF, and the controls rich
    uses (cursor up, erase line); a line written to the last column wraps on the next character; any
    other control character (a raw echoed Ctrl-C, a bell) leaves no mark."""
    lines, top, r, c = [""], 0, 0, 0

    def down():
        nonlocal top, r
        if r == rows - 1:
            top += 1
        else:
            r += 1
        while len(lines) <= top + r:
            lines.append("")

    # a terminal acts on a control character even inside an escape sequence (an echo can land there)
    for m in _TOKEN.finditer(_SILENT.sub("", raw)):
        args, cmd, cr, lf, text = m.groups()
        if cmd == "A":
            r = max(0, r - int(args or 1))
        elif cmd == "K" and args == "2":
            lines[top + r] = ""
        elif cr:
            c = 0
        elif lf:
            down()
        elif text:
            while text:
                if c >= columns:
                    c = 0
                    down()
                part, text = text[:columns - c], text[columns - c:]
                ln = lines[top + r].ljust(c)
                lines[top + r] = ln[:c] + part + ln[c + len(part):]
                c += len(part)
    return lines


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


def marker_cell(frame: list[str], glyph: str = "◉") -> tuple[int, int]:
    """The cell of the map ``glyph`` is drawn on (a team's vehicle: its number), read from the map's cells
    alone: past the panel's border and the row number, one 4-column cell a grid column."""
    header = next(ln for ln in frame if re.match(r"^│\s+1\s+2\s", ln))
    width = len(header.rstrip())
    for ln in frame:
        m = re.match(r"^│ {2,3}(\d+) ", ln)  # a row's number (the header's first column is further in)
        if not m:
            continue
        cells = ln[6:width + 2]
        for i in range(0, len(cells), 4):
            if cells[i:i + 4].strip() == glyph:
                return i // 4 + 1, int(m.group(1))
    raise AssertionError(f"no {glyph} in the frame:\n" + "\n".join(frame))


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
    assert fs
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
    assert checked
    assert any(row(f, "ε").startswith("0.5") for f in fs)
    assert any(re.match(r"greedy policy (not optimal yet|optimal); optimal \d+ episodes? in a row", row(f, "convergence"))
               for f in fs)
    plain = ANSI.sub("", raw)
    # the per-episode verdict --quiet prints stays above the panel, and the panel uses the terminal's width
    assert re.search(r"episode 1: \d+ steps, return -?\d+, flight [\d.]+ s, greedy policy not optimal yet", plain)
    assert max(len(ln) for f in fs for ln in f) > 100


class _Backend:
    name = "sim"

    def __init__(self):
        self.live_position_m = None


def _draw(view, width=120) -> list[str]:
    from rich.console import Console

    con = Console(width=width, record=True, color_system=None, file=open(os.devnull, "w"))
    con.print(view)
    return con.export_text().splitlines()


def test_the_marker_follows_the_vehicle_during_a_move_not_the_cell_it_started_from(root):
    """Drawn directly from a view whose backend reports a position: no timing involved."""
    from uavq_cli.cli.render import TrainingView
    from uavq_cli.session import open_session

    create_session(root, "s", SessionConfig())
    s = open_session(root, "s")
    be = _Backend()
    view = TrainingView(s, be, patience=10)
    view.on_move(MoveStart((1, 1), 3, (2, 1), 0.5))
    be.live_position_m = (0.3, 0.0)  # just left 1,1
    f = _draw(view)
    assert marker_cell(f) == (1, 1) and row(f, "flying").startswith("→ East: 1,1 → 2,1")
    be.live_position_m = (0.8, 0.02)  # past half-way: over 2,1 though the committed cell is still 1,1
    f = _draw(view)
    assert marker_cell(f) == (2, 1) and row(f, "UAV cell").startswith("2,1  (last committed move ended at 1,1)")
    assert row(f, "convergence") == "greedy policy not optimal yet; optimal 0 of 10 episodes in a row"
    be.live_position_m = (4.0, 4.0)  # an episode just ended: the session is back at the start, the UAV is not
    assert marker_cell(_draw(view)) == (5, 5)
    narrow = _draw(view, width=80)  # a narrow terminal: one above the other, within its width
    assert max(len(ln) for ln in narrow) <= 80 and marker_cell(narrow) == (5, 5)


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


def test_the_live_view_of_a_room_with_levels_draws_every_level_and_the_vertical_moves(root):
    grid = {"width": 3, "height": 2, "levels": 2, "start": [1, 1, 1], "goal": [3, 2, 2]}
    create_session(root, "s", SessionConfig.model_validate({"grid": grid}))
    code, raw = run_on_pty(root, "train-episode", "s", "-n", "1", "--sim-speed", "50", columns=140)
    assert code == 0, raw[-2000:]
    fs = frames(raw)
    assert fs and all(any("level 1" in ln and "level 2" in ln for ln in f) for f in fs)
    flying = [row(f, "flying") for f in fs]
    assert any(re.match(r"^. (North|South|East|West|Up|Down): \d+,\d+,\d+ → \d+,\d+,\d+", t) for t in flying), flying
    assert any(re.search(r"x -?\d+\.\d\d m, y -?\d+\.\d\d m, z \d+\.\d\d m", row(f, "position")) for f in fs)
    assert any(re.match(r"\d+,\d+,\d+", row(f, "UAV cell")) for f in fs)


def test_a_typed_ctrl_c_clears_the_whole_panel_in_a_110x40_terminal(root):
    """The tester's case: Ctrl-C typed in a 110×40 terminal left the panel's top border above the error
    line. The typed ^C is echoed where rich left the cursor (the end of the panel's last line)."""
    create_session(root, "s", SessionConfig())
    code, raw = type_on_terminal(root, "train-episode", "s", "--sim-speed", "2", keys=b"\x03", after="(ε=0.5)",
                                 columns=110, rows=40)
    assert code == 130, raw[-2000:]
    shown = [ln.rstrip() for ln in screen(raw, 110, 40) if ln.strip()]
    assert shown and shown[0].startswith("error: interrupted"), "\n".join(shown)
    assert not any(ch in ln for ln in shown for ch in "╭╮│╰╯"), "\n".join(shown)  # nothing of the panel


def test_the_last_frame_of_an_episode_shows_the_move_that_reached_the_goal(root):
    create_session(root, "s", SessionConfig())
    code, raw = run_on_pty(root, "train-episode", "s", "-n", "1", "--sim-speed", "400")
    assert code == 0, raw[-2000:]
    last = frames(raw)[-1]  # the frame drawn once training has returned: no timing involved
    assert marker_cell(last) == (5, 5), "\n".join(last)
    assert row(last, "UAV cell") == "5,5", "\n".join(last)  # the move ended there: no other cell named
    assert re.match(r"1  \(reached the goal in \d+ steps, return -?\d+\)$", row(last, "episode")), "\n".join(last)
    assert re.match(r"^. (North|East): (4,5|5,4) → 5,5  \(the goal\)$", row(last, "last move")), "\n".join(last)
    assert any(re.search(r"Q-values of cell (4,5|5,4), the move to the goal", ln) for ln in last)
    assert not any("episode 2" in ln or "step 0" in ln for ln in last)


def test_the_next_episodes_first_move_shows_the_new_episode_again(root):
    """Drawn directly: after the goal, the view keeps the finished episode until the next move begins."""
    from uavq_cli.cli.render import TrainingView
    from uavq_cli.session import open_session

    create_session(root, "s", SessionConfig())
    s = open_session(root, "s")
    view = TrainingView(s, _Backend())
    assert row(_draw(view), "episode").startswith("1  (step 0 of this episode")  # the run's start: no goal yet
    s.episodes.append(EpisodeSummary(1, 8, 93.0, 20.0, True))
    s.episode = 2  # as committing the goal's step leaves the session
    from uavq_cli.records import StepRecord

    view.last_step = StepRecord(1, 8, (4, 5), 3, 100.0, (5, 5), 10.0, True, 2.0, (), None, (0, 0), True)
    f = _draw(view)
    assert row(f, "episode").startswith("1  (reached the goal in 8 steps, return 93)") and row(f, "UAV cell") == "5,5"
    view.on_move(MoveStart((1, 1), 0, (1, 2), 0.5))
    f = _draw(view)
    assert row(f, "episode").startswith("2  (step 0 of this episode") and row(f, "flying").startswith("↑ North: 1,1")


def _team_rows(frame: list[str]) -> dict[int, list[str]]:
    """A team's frame: each vehicle's row (vehicle, episode, step, cell, flying..., last reward) split on runs
    of two spaces or more."""
    start = next(i for i, ln in enumerate(frame) if re.match(r"^│ vehicle\s+episode\s+step\s+cell\s+flying", ln))
    out = {}
    for ln in frame[start + 1:]:
        m = re.match(r"^│\s+(\d+)\s{2}", ln)
        if not m:
            break
        out[int(m.group(1))] = [p for p in re.split(r"\s{2,}", ln.strip(" │")) if p]
    return out


def test_a_teams_view_draws_every_vehicle_where_it_is_and_a_row_each(root):
    """Drawn directly from a team trained a few episodes: every vehicle's number on the map over its cell,
    its row with its episode, step and cell; a move about to be flown shows on its vehicle's row (found by the
    cell it holds), its commit clears it and shows the reward; a vehicle past half-way is drawn over the cell
    it is over, its row naming the committed one."""
    from uavq_cli.backend import make_backend
    from uavq_cli.cli.render import TrainingView
    from uavq_cli.records import StepRecord, TeamTag
    from uavq_cli.session import open_for_training
    from uavq_cli.training import train

    cfg = SessionConfig.model_validate({"team": {"vehicles": 3, "starts": [[1, 5], [5, 1]]}})
    create_session(root, "t", cfg)
    s = open_for_training(root, "t")
    with make_backend(s.config) as fleet:
        train(s, fleet, episodes=2)
    backends = [_Backend() for _ in range(3)]
    view = TrainingView(s, backends, patience=10)
    f = _draw(view)
    rows = _team_rows(f)
    assert sorted(rows) == [1, 2, 3], "\n".join(f)
    for v, t in enumerate(s.tracks, 1):
        assert marker_cell(f, str(v)) == t.cell, "\n".join(f)
        assert rows[v][1:4] == [str(t.episode), str(t.k), f"{t.cell[0]},{t.cell[1]}"], rows[v]
    assert re.match(rf"3 vehicles, separation 1, rule {s.config.team.rule}; round \d+", row(f, "team")) and s.round > 0
    assert row(f, "last episode").endswith(f"(vehicle {s.episodes[-1].vehicle}, shortest "
                                           f"{s.grid.shortest_path_steps(s.tracks[s.episodes[-1].vehicle - 1].start, s.distances)})")
    t2 = s.tracks[1]
    target = s.grid.step(t2.cell, 0) if s.grid.step(t2.cell, 0) != t2.cell else s.grid.step(t2.cell, 2)
    view.on_move(MoveStart(t2.cell, 0 if target == s.grid.step(t2.cell, 0) else 2, target, 0.5))
    f = _draw(view)
    assert re.match(r". (North|South): \d,\d → \d,\d  \(ε=0.5\)$", "  ".join(_team_rows(f)[2][4:])), _team_rows(f)
    view.on_step(StepRecord(t2.episode, t2.k, t2.cell, 0, -1.0, target, 0.0, False, 1.0, (), None, (0, 0), None,
                            team=TeamTag(2, s.round + 1)))
    f = _draw(view)
    assert _team_rows(f)[2][4:] == ["between moves", "-1"], _team_rows(f)
    t3 = s.tracks[2]
    over = (t3.cell[0] + (-1 if t3.cell[0] > 1 else 1), t3.cell[1])
    backends[2].live_position_m = (over[0] - 1 + 0.1 * (t3.cell[0] - over[0]), over[1] - 1.0)  # near that cell
    f = _draw(view)
    assert marker_cell(f, "3") == over
    assert _team_rows(f)[3][3] == f"{over[0]},{over[1]} (from {t3.cell[0]},{t3.cell[1]})", _team_rows(f)
    s.close()


def test_train_episode_on_a_terminal_shows_a_teams_live_view(root):
    """A team's train-episode on a pty draws the team's panel (it printed lines only); its last frame, drawn
    once training returned, has every vehicle where the session says it is; the episodes' lines stay above."""
    from uavq_cli.session import open_session

    cfg = SessionConfig.model_validate({"team": {"vehicles": 3, "starts": [[1, 5], [5, 1]]}})
    create_session(root, "t", cfg)
    code, raw = run_on_pty(root, "train-episode", "t", "-n", "3")
    assert code == 0, raw[-2000:]
    fs = frames(raw)
    assert fs and all("3 vehicles" in f[0] for f in fs), raw[-2000:]
    last = fs[-1]
    rows = _team_rows(last)
    with open_session(root, "t") as s:
        for v, t in enumerate(s.tracks, 1):
            assert marker_cell(last, str(v)) == t.cell, "\n".join(last)
            assert rows[v][1:4] == [str(t.episode), str(t.k), f"{t.cell[0]},{t.cell[1]}"], rows
        assert row(last, "steps, total").startswith(str(s.total_steps))
    assert re.search(r"vehicle \d episode \d+: \d+ steps, return -?\d+", ANSI.sub("", raw))


def test_a_teams_paced_round_plays_its_moves_back_side_by_side():
    """--sim-speed on a team: a round's moves are played back from one instant, each vehicle's position
    following its own trajectory, so the round lasts its longest flight (scaled), not the sum of its flights.
    On a clock the test keeps: no wall-clock timing involved."""
    from uavq_cli.flight import Move
    from uavq_cli.sim import play_back

    now, seen = [0.0], []

    def sleep(s):
        assert s > 0
        now[0] += s

    class Probe:
        def __init__(self, v):
            self.v = v

        @property
        def live_position_m(self):
            return None

        @live_position_m.setter
        def live_position_m(self, pos):
            seen.append((round(now[0], 9), self.v, pos))

    a = Move((1.0, 0.0), 2.0, [(0, 0, 0), (1000, 500, 0), (2000, 1000, 0)], (1.0, 0.0), (0.0, 0.0))
    b = Move((0.0, 1.0), 3.0, [(0, 0, 0), (1500, 0, 500), (3000, 0, 1000)], (0.0, 1.0), (0.0, 0.0))
    play_back([(Probe(1), a), (Probe(2), b)], 10.0, sleep=sleep, clock=lambda: now[0])
    assert now[0] == pytest.approx(0.3)  # the longest flight, 3 s at 10x; one after the other would be 0.5
    assert [(t, v) for t, v, _ in seen] == [(0.0, 1), (0.0, 2), (0.1, 1), (0.15, 2), (0.2, 1), (0.3, 2),
                                            (0.3, 1), (0.3, 2)]
    assert seen[3][2] == (0.0, 0.5) and seen[-2][2] == (1.0, 0.0) and seen[-1][2] == (0.0, 1.0)


def test_sim_speed_paces_a_team_and_changes_nothing_learned(cli, root):
    """A team's --sim-speed (refused before): the journal is the unpaced run's byte for byte, and the run
    slept out at least every round's longest flight at that speed."""
    import json
    import time

    for name in ("fast", "paced"):
        assert cli("init", name, "--vehicles", "2", "--seed", "5").exit_code == 0
    assert cli("train-episode", "fast", "--max-steps", "8", "--quiet").exit_code == 0
    t = time.monotonic()
    r = cli("train-episode", "paced", "--max-steps", "8", "--quiet", "--sim-speed", "50")
    elapsed = time.monotonic() - t
    assert r.exit_code == 0, r.output
    journal = (root / "paced" / "journal.jsonl").read_bytes()
    assert journal == (root / "fast" / "journal.jsonl").read_bytes()
    longest: dict[int, float] = {}
    for line in journal.splitlines()[1:]:
        rec = json.loads(line[9:])
        longest[rec["round"]] = max(longest.get(rec["round"], 0.0), rec["flight_s"])
    assert len(longest) >= 4 and elapsed >= sum(longest.values()) / 50 * 0.9
