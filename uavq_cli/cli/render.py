"""Rich renderables for the terminal: the grid, the Q-table, the policy map, the training live view.

CLI-only (imports rich). Everything here takes plain data or a Session and returns a renderable.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from ..grid import (SMALL_ROOM_MAX_CELLS, ACTION_ARROWS, ACTION_ARROWS_3D, ACTION_NAMES, ACTION_NAMES_3D, Cell, Grid, format_cell,
                    nearest_cell, nearest_cell_3d)
from ..records import StepRecord
from ..summary import optimal_streak
from .text import battery_text, metres_text, plural, sparkline


def _heat(value: float, lo: float, hi: float) -> str:
    """A background colour from blue (low) to red (high)."""
    if not math.isfinite(value) or hi <= lo:
        return "grey23"
    f = (value - lo) / (hi - lo)
    r = int(40 + 200 * f)
    b = int(200 - 170 * f)
    return f"rgb({r},60,{b})"


def grid_view(grid: Grid, uav: Optional[Cell] = None, path: Sequence[Cell] = (), q: Optional[np.ndarray] = None,
              arrows: bool = False, max_cells: int = 40, start: Optional[Cell] = None,
              team: Optional[Sequence[Cell]] = None) -> Text:
    """The grid as text, north up: S the start (``start``, e.g. where ``fly-policy --from`` began; the
    room's start by default), G goal, █ obstacles, ◉ the UAV, · cells on ``path``; with ``q`` each cell's
    background shows its state value and ``arrows`` adds the greedy action. ``team``: a team's vehicles'
    cells (vehicle 1's first), each drawn as its number in place of the one ◉. A room with levels is drawn
    level by level (:func:`grid_levels_view`)."""
    if grid.dims == 3:
        return grid_levels_view(grid, uav, path, q, arrows, max_cells, start=start, team=team)
    w, h = grid.width, grid.height
    if w > max_cells or h > max_cells:
        return Text(f"({w}x{h} grid: too large to draw; {_where_text(uav, team)})")
    return _draw_level(grid, None, _marks(uav, team), set(path), q, arrows, *_value_scale(grid, q), start=start)


def _marks(uav: Optional[Cell], team: Optional[Sequence[Cell]]) -> dict:
    """The vehicles' glyphs by cell: one vehicle's ◉ (a team of one), or each team vehicle's number (the
    lowest where two are over one cell mid-move)."""
    if team is None:
        return {} if uav is None else {tuple(uav): "◉"}
    marks: dict = {}
    for v, c in enumerate(team, 1):
        marks.setdefault(tuple(c), str(v))
    return marks


def _where_text(uav: Optional[Cell], team: Optional[Sequence[Cell]]) -> str:
    if team is None:
        return f"UAV at {format_cell(uav) if uav else '-'}"
    return "vehicles at " + " ".join(format_cell(c) for c in team)


def _value_scale(grid: Grid, q: Optional[np.ndarray]) -> tuple[Optional[np.ndarray], float, float]:
    """The state values ``max_a Q`` and their range over the free cells but the goal: one heat scale for
    the whole room."""
    if q is None:
        return None, 0.0, 0.0
    values = q.max(axis=-1)
    free = [values[grid.index(c)] for c in grid.free_cells() if c != grid.goal]
    return (values, *(min(free), max(free))) if free else (values, 0.0, 0.0)


def _draw_level(grid: Grid, z: Optional[int], marks: dict, on_path: set, q, arrows: bool, values, lo: float,
                hi: float, start: Optional[Cell] = None) -> Text:
    """One level of the room (``z``; None: the flat room) as text, the cell numbers along the top and left;
    ``marks``: the vehicles' glyphs by cell (:func:`_marks`)."""
    w, h = grid.width, grid.height
    start = grid.start if start is None else tuple(start)
    out = Text()
    if z is not None:
        out.append(f"level {z}".center(4 + 4 * w) + "\n", style="bold")
    out.append("    " + "".join(f"{x:^4}" for x in range(1, w + 1)) + "\n", style="dim")
    for y in range(h, 0, -1):
        out.append(f"{y:>3} ", style="dim")
        for x in range(1, w + 1):
            c = (x, y) if z is None else (x, y, z)
            style = ""
            if values is not None and c not in grid.obstacles and c != grid.goal:
                style = "on " + _heat(float(values[grid.index(c)]), lo, hi)
            if c in grid.obstacles:
                out.append(" ██ ", style="grey50")
                continue
            if c in marks:
                glyph, gstyle = marks[c], "bold yellow"
            elif c == grid.goal:
                glyph, gstyle = "G", "bold green"
            elif arrows and q is not None:
                row = q[grid.index(c)]
                glyph = grid.action_arrows[int(np.argmax(row))] if np.any(row != 0) else "·"
                gstyle = "bold white"
            elif c == start:
                glyph, gstyle = "S", "bold cyan"
            elif c in on_path:
                glyph, gstyle = "•", "cyan"
            else:
                glyph, gstyle = "·", "dim"
            out.append(" ", style=style)
            out.append(f"{glyph:^2}", style=f"{gstyle} {style}".strip())
            out.append(" ", style=style)
        out.append("\n")
    return out


def grid_levels_view(grid: Grid, uav: Optional[Cell] = None, path: Sequence[Cell] = (),
                     q: Optional[np.ndarray] = None, arrows: bool = False, max_cells: int = 40,
                     levels: Optional[Sequence[int]] = None, start: Optional[Cell] = None,
                     team: Optional[Sequence[Cell]] = None):
    """A room with levels: every level (or those in ``levels``) drawn as :func:`grid_view` draws the 2-D
    room, side by side from the lowest up; the greedy action's glyph is ⊙ for Up and ⊗ for Down. One heat
    scale for all the room's levels."""
    w, h = grid.width, grid.height
    shown_levels = list(range(1, grid.levels + 1)) if levels is None else list(levels)
    n = len(shown_levels)
    if w > max_cells or h > max_cells or n * w > 4 * max_cells:
        return Text(f"({w}x{h}x{grid.levels} grid: too large to draw; {_where_text(uav, team)})")
    scale = _value_scale(grid, q)
    on_path, marks = set(path), _marks(uav, team)
    return _Levels([_draw_level(grid, z, marks, on_path, q, arrows, *scale, start=start) for z in shown_levels],
                   4 + 4 * w)


class _Levels:
    """Levels drawn side by side, as many to a row as the width allows (all of them when nothing limits
    it, as on a pipe), the next ones in rows below: a level is never cut off at the terminal's edge."""

    GAP = 2  # columns between two levels

    def __init__(self, drawn: Sequence[Text], level_width: int):
        self.drawn, self.level_width = list(drawn), level_width

    def __rich_measure__(self, console, options):
        from rich.measure import Measurement

        n = len(self.drawn)
        return Measurement(self.level_width, n * self.level_width + (n - 1) * self.GAP)

    def __rich_console__(self, console, options):
        per_row = max(1, min(len(self.drawn), (options.max_width + self.GAP) // (self.level_width + self.GAP)))
        for i in range(0, len(self.drawn), per_row):
            t = Table.grid(padding=(0, self.GAP, 0, 0))
            row = self.drawn[i:i + per_row]
            for _ in row:
                t.add_column(no_wrap=True)
            t.add_row(*row)
            yield t


def q_table(grid: Grid, q: np.ndarray, max_rows: int = 200, level: Optional[int] = None) -> Table:
    """Q(s, a) for every free cell (a room with levels: of ``level`` only, if given); the greedy action's
    value in bold."""
    t = Table(title="Q-table", show_lines=False, header_style="bold")
    t.add_column("cell", justify="right")
    for name in grid.action_names:
        t.add_column(name, justify="right")
    t.add_column("greedy")
    cells = [c for c in grid.free_cells() if c != grid.goal and (level is None or c[2] == level)]
    for c in cells[:max_rows]:
        row = q[grid.index(c)]
        best = int(np.argmax(row))
        vals = [Text(f"{v:.3f}", style="bold" if i == best and np.any(row != 0) else "") for i, v in enumerate(row)]
        t.add_row(format_cell(c), *vals, grid.action_arrows[best] if np.any(row != 0) else "·")
    if len(cells) > max_rows:
        t.caption = f"first {max_rows} of {len(cells)} cells; use --format csv or json for all"
    return t


def q_row_table(q_row: np.ndarray) -> Table:
    t = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
    names, arrows = (ACTION_NAMES, ACTION_ARROWS) if len(q_row) == 4 else (ACTION_NAMES_3D, ACTION_ARROWS_3D)
    for name, arrow in zip(names, arrows):
        t.add_column(f"{arrow} {name}", justify="right")
    best = int(np.argmax(q_row))
    t.add_row(*[Text(f"{v:.3f}", style="bold green" if i == best and np.any(q_row != 0) else "")
                for i, v in enumerate(q_row)])
    return t


def cell_at(pos, grid: Grid, cell_size_m: float, fallback: Cell,
            levels_m: Optional[tuple[float, float]] = None) -> Cell:
    """The cell over grid-frame position ``pos`` (clipped to the grid), else ``fallback`` (``pos`` None)."""
    if pos is None:
        return fallback
    if grid.dims == 3:
        if len(pos) != 3 or levels_m is None:
            return fallback
        x, y, z = nearest_cell_3d(pos[0], pos[1], pos[2], cell_size_m, *levels_m)
        return min(max(x, 1), grid.width), min(max(y, 1), grid.height), min(max(z, 1), grid.levels)
    x, y = nearest_cell(pos[0], pos[1], cell_size_m)
    return min(max(x, 1), grid.width), min(max(y, 1), grid.height)


def _levels_m(session) -> Optional[tuple[float, float]]:
    g = session.config.grid
    return None if g.levels is None else (g.altitude_m, g.level_spacing_m)


def _side_by_side(left, right, width: int):
    """Two renderables next to each other when the terminal is wide enough, else one above the other."""
    if width < 100:
        return Group(left, right)
    t = Table.grid(padding=(0, 3))
    t.add_column(no_wrap=True)
    t.add_column(ratio=1)
    t.add_row(left, right)
    return t


def _flying_text(move: Optional[tuple], epsilon: Optional[float] = None) -> str:
    if move is None:
        return "between moves"
    frm, a, to = move
    eps = f"  (ε={epsilon:.3g})" if epsilon is not None else ""
    return f"{ACTION_ARROWS_3D[a]} {ACTION_NAMES_3D[a]}: {format_cell(frm)} → {format_cell(to)}{eps}"


class TrainingView:
    """What the paper's MATLAB GUI showed, redrawn by rich.live at its own rate (not per step): the grid
    with the vehicle where it is flying, the move in flight (action, target cell, ε), the last reward and
    the progress towards convergence. A team (``backend`` its fleet) is drawn with every vehicle on the map
    by its number and a row per vehicle (its episode, step, cell and move); the rows of the whole run
    (steps, this run, episodes, convergence) are one vehicle's rows."""

    def __init__(self, session, backend, patience: Optional[int] = None):
        self.session = session
        self.backend = backend  # its name titles the panel; its live_position_m is read at every redraw
        # a team's: each vehicle's move in flight (from, action, to, ε) and its last reward, by vehicle index
        self.team_moves: dict[int, tuple] = {}
        self.team_rewards: dict[int, float] = {}
        self.path: list[Cell] = [session.cell]
        self.last_info = ""
        self.patience = patience  # --until-converged's patience, else None
        self.move: Optional[tuple] = None      # (from, action, to) of the move being flown
        self.epsilon: Optional[float] = None
        self.last_reward: Optional[float] = None
        self.shortest = (session.grid.shortest_path_steps(dist=session.distances)
                         if session.grid.n_cells <= SMALL_ROOM_MAX_CELLS else None)
        self.last_step: Optional[StepRecord] = None  # the last step committed while this view was shown
        self.proof_line = self._proof_line()  # with planning: the proof verdict, renewed after every step
        # this run's flight is the session's total less its total when the run began: a subtraction a frame
        self.run_from = (session.total_steps, session.total_flight_s)

    def on_move(self, move) -> None:
        """``move``: the :class:`~uavq_cli.training.MoveStart` about to be flown (a team's: by the vehicle
        holding its cell; no two hold one)."""
        if self.session.n_vehicles > 1:
            v = next((v for v, t in enumerate(self.session.tracks) if t.cell == tuple(move.cell)), None)
            if v is not None:
                self.team_moves[v] = (tuple(move.cell), move.action, tuple(move.target), move.epsilon)
            return
        if self.last_step is not None and self.last_step.done:  # the next episode's first move: a new path
            self.path = [self.session.cell]
        self.move = (tuple(move.cell), move.action, tuple(move.target))
        self.epsilon = move.epsilon

    def on_step(self, record: StepRecord) -> None:
        self.last_step = record
        self.proof_line = self._proof_line()
        if record.team is not None:
            self.team_moves.pop(record.team.vehicle - 1, None)
            self.team_rewards[record.team.vehicle - 1] = record.r
            return
        self.move = None
        self.last_reward = record.r
        self.path.append(record.s2)

    def _proof_line(self) -> Optional[str]:
        from .text import proof_text

        p = self.session.proof()  # computed once per step, not per frame
        return None if p is None else proof_text(p)

    def _goal_reached(self) -> Optional[StepRecord]:
        """The step that reached the goal while the session already waits at the next episode's step 0 (it
        resets on committing that step) and no move has begun: the frame shows the episode just finished
        (where the UAV is, that move, its steps and return), not a start the UAV is not at. Read from the
        session too, so a redraw between the commit and the step's event cannot show the start either."""
        s, last = self.session, self.last_step
        if s.k != 0 or not s.episodes or s.episodes[-1].episode != s.episode - 1:
            return None
        if last is not None and last.done and last.episode == s.episode - 1 and self.move is None:
            return last
        return None

    def _convergence(self) -> str:
        s = self.session
        run = optimal_streak(s.episodes)
        now = "optimal" if s.episodes and s.episodes[-1].greedy_optimal else "not optimal yet"
        proof = "" if self.proof_line is None else f"; {self.proof_line}"
        if self.patience:
            return f"greedy policy {now}; optimal {run} of {plural(self.patience, 'episode')} in a row{proof}"
        return f"greedy policy {now}; optimal {plural(run, 'episode')} in a row{proof}"

    def __rich_console__(self, console, options):
        s = self.session
        if s.n_vehicles > 1:
            yield from self._team_frame(options)
            return
        # the position is read once per frame: a move in flight changes it between two reads, and the ◉ and
        # the position row must show the same instant
        pos = getattr(self.backend, "live_position_m", None)
        goal = self._goal_reached()
        committed = s.cell if goal is None else goal.s2  # where the last committed move ended
        here = cell_at(pos, s.grid, s.config.grid.cell_size_m, committed, _levels_m(s))
        if goal is None:
            q_title, q_cell = f"Q-values here (cell {format_cell(s.cell)})", s.cell
        else:  # the goal's own values are never learned (the episode ends there): show the move that got there
            q_title, q_cell = f"Q-values of cell {format_cell(goal.s)}, the move to the goal", goal.s
        left = Group(grid_view(s.grid, here, self.path), Text(q_title, style="bold"),
                     q_row_table(s.q[s.grid.index(q_cell)]))
        info = Table.grid(padding=(0, 1))
        info.add_column(style="bold", no_wrap=True)
        info.add_column()
        if goal is None:
            info.add_row("episode", f"{s.episode}  (step {s.k} of this episode, return {s.ep_return:.0f} so far)")
            info.add_row("flying", _flying_text(self.move, self.epsilon))
        else:
            done = s.episodes[-1]
            info.add_row("episode", f"{done.episode}  (reached the goal in {plural(done.steps, 'step')}, "
                                    f"return {done.ret:.0f})")
            info.add_row("last move", _flying_text((goal.s, goal.a, goal.s2)) + "  (the goal)")
        if pos is not None and len(pos) == 3:  # a room with levels: z is the altitude
            info.add_row("position", f"x {metres_text(pos[0])} m, y {metres_text(pos[1])} m, z {metres_text(pos[2])} m")
        elif pos is not None:  # the paper's GUI: "the current position of the UAV within the environment"
            over = nearest_cell(pos[0], pos[1], s.config.grid.cell_size_m)
            info.add_row("position", f"x {metres_text(pos[0])} m, y {metres_text(pos[1])} m (over cell {format_cell(over)})")
        info.add_row("UAV cell", format_cell(here) + ("" if here == committed else
                                                      f"  (last committed move ended at {format_cell(committed)})"))
        if self.epsilon is not None:
            info.add_row("ε", f"{self.epsilon:.3g}")
        if self.last_reward is not None:
            info.add_row("last reward", f"{self.last_reward:g}")
        self._run_rows(info, options.max_width)
        yield Panel(_side_by_side(left, info, options.max_width), title=f"uavq · {s.name} · {self.backend.name}",
                    border_style="cyan")

    def _run_rows(self, info: Table, width: int) -> None:
        """The rows of the whole run, one vehicle's and a team's alike: the steps, this run's flight, the last
        episode, the episodes' sparkline, the convergence, the backend's last word."""
        s = self.session
        info.add_row("steps, total", f"{s.total_steps}   flight {s.total_flight_s:.1f} s")
        run_steps, run_s = s.total_steps - self.run_from[0], s.total_flight_s - self.run_from[1]
        info.add_row("this run", f"{plural(run_steps, 'step')}, flight {run_s:.1f} s: {battery_text(run_s)}")
        if s.episodes:
            last = s.episodes[-1]
            if last.vehicle is None:
                of = f" (shortest {self.shortest})" if self.shortest else ""
            else:  # a team's vehicle flew it from its own start
                shortest = self.shortest and s.grid.shortest_path_steps(s.tracks[last.vehicle - 1].start, s.distances)
                of = f" (vehicle {last.vehicle}" + (f", shortest {shortest})" if shortest else ")")
            info.add_row("last episode", f"{plural(last.steps, 'step')}, return {last.ret:.0f}{of}")
            info.add_row("episodes", sparkline([e.steps for e in s.episodes], max(10, min(60, width - 40))))
        info.add_row("convergence", self._convergence())
        if self.last_info:
            info.add_row("vehicle", self.last_info)

    def _team_frame(self, options):
        """A team's frame: every vehicle on the map by its number, where its backend says it is (else its
        committed cell), a row per vehicle, then the run's rows."""
        s = self.session
        fleet = self.backend if isinstance(self.backend, list) else [None] * s.n_vehicles
        here = [cell_at(getattr(be, "live_position_m", None), s.grid, s.config.grid.cell_size_m, t.cell, _levels_m(s))
                for be, t in zip(fleet, s.tracks)]  # each position read once a frame
        rows = Table(box=None, header_style="bold", pad_edge=False, padding=(0, 1))
        for col in ("vehicle", "episode", "step", "cell", "flying", "last reward"):
            rows.add_column(col, justify="right" if col in ("vehicle", "episode", "step", "last reward") else "left",
                            no_wrap=col != "flying")
        for v, (t, c) in enumerate(zip(s.tracks, here)):
            if v in self.team_moves:
                frm, a, to, eps = self.team_moves[v]
                flying = _flying_text((frm, a, to), eps)
            elif t.returning:
                flying = f"back to its start {format_cell(t.start)}"
            else:
                flying = "between moves"
            cell = format_cell(c) + ("" if c == t.cell else f" (from {format_cell(t.cell)})")
            r = self.team_rewards.get(v)
            rows.add_row(str(v + 1), str(t.episode), str(t.k), cell, flying, "" if r is None else f"{r:g}")
        info = Table.grid(padding=(0, 1))
        info.add_column(style="bold", no_wrap=True)
        info.add_column()
        info.add_row("team", f"{s.n_vehicles} vehicles, separation {s.config.team.separation}, rule {s.config.team.rule}; "
                             f"round {s.round} (moves flown side by side count once)")
        self._run_rows(info, options.max_width)
        name = self.backend[0].name if isinstance(self.backend, list) and self.backend else self.backend.name
        yield Panel(Group(_side_by_side(grid_view(s.grid, team=here), info, options.max_width), rows),
                    title=f"uavq · {s.name} · {name} · {s.n_vehicles} vehicles", border_style="cyan")


class FlightView:
    """``fly-policy``'s live view: the greedy path, the vehicle where it is flying, the move in flight."""

    def __init__(self, session, backend, cells: Sequence[Cell], actions: Sequence[int]):
        self.session, self.backend = session, backend
        self.cells, self.actions = list(cells), list(actions)
        self.done = 0  # moves flown
        self.last_info = ""

    def on_policy_step(self, cell, action: int, flight_s: float) -> None:
        self.done += 1

    def __rich_console__(self, console, options):
        s = self.session
        pos = getattr(self.backend, "live_position_m", None)  # once per frame, as TrainingView
        here = cell_at(pos, s.grid, s.config.grid.cell_size_m, self.cells[min(self.done, len(self.cells) - 1)],
                       _levels_m(s))
        info = Table.grid(padding=(0, 1))
        info.add_column(style="bold", no_wrap=True)
        info.add_column()
        n = len(self.actions)
        info.add_row("greedy policy",
                     f"move {min(self.done + 1, n)} of {n}" if self.done < n else f"{plural(n, 'move')} flown")
        if self.done < n:
            info.add_row("flying", _flying_text((self.cells[self.done], self.actions[self.done],
                                                 self.cells[self.done + 1])))
        if pos is not None:
            info.add_row("position", f"x {metres_text(pos[0])} m, y {metres_text(pos[1])} m"
                         + (f", z {metres_text(pos[2])} m" if len(pos) == 3 else ""))
        info.add_row("UAV cell", format_cell(here))
        if self.last_info:
            info.add_row("vehicle", self.last_info)
        drawn = grid_view(s.grid, here, self.cells, start=self.cells[0])  # S: where this flight began
        yield Panel(_side_by_side(drawn, info, options.max_width),
                    title=f"uavq · {s.name} · fly-policy · {self.backend.name}", border_style="cyan")
