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

from .cli_common import sparkline
from .grid import ACTION_ARROWS, ACTION_NAMES, Cell, Grid, format_cell, nearest_cell


def _heat(value: float, lo: float, hi: float) -> str:
    """A background colour from blue (low) to red (high)."""
    if not math.isfinite(value) or hi <= lo:
        return "grey23"
    f = (value - lo) / (hi - lo)
    r = int(40 + 200 * f)
    b = int(200 - 170 * f)
    return f"rgb({r},60,{b})"


def grid_view(grid: Grid, uav: Optional[Cell] = None, path: Sequence[Cell] = (), q: Optional[np.ndarray] = None,
              arrows: bool = False, max_cells: int = 40) -> Text:
    """The grid as text, north up: S start, G goal, █ obstacles, ◉ the UAV, · cells on ``path``; with
    ``q`` each cell's background shows its state value and ``arrows`` adds the greedy action."""
    w, h = grid.width, grid.height
    if w > max_cells or h > max_cells:
        return Text(f"({w}x{h} grid: too large to draw; UAV at {format_cell(uav) if uav else '-'})")
    values = q.max(axis=2) if q is not None else None
    lo = hi = 0.0
    if values is not None:
        free = [values[x - 1, y - 1] for (x, y) in grid.free_cells() if (x, y) != grid.goal]
        lo, hi = (min(free), max(free)) if free else (0.0, 0.0)
    on_path = set(path)
    out = Text()
    out.append("    " + "".join(f"{x:^4}" for x in range(1, w + 1)) + "\n", style="dim")
    for y in range(h, 0, -1):
        out.append(f"{y:>3} ", style="dim")
        for x in range(1, w + 1):
            c = (x, y)
            style = ""
            if values is not None and c not in grid.obstacles and c != grid.goal:
                style = "on " + _heat(float(values[x - 1, y - 1]), lo, hi)
            if c in grid.obstacles:
                out.append(" ██ ", style="grey50")
                continue
            if c == uav:
                glyph, gstyle = "◉", "bold yellow"
            elif c == grid.goal:
                glyph, gstyle = "G", "bold green"
            elif arrows and q is not None:
                row = q[x - 1, y - 1]
                glyph = ACTION_ARROWS[int(np.argmax(row))] if np.any(row != 0) else "·"
                gstyle = "bold white"
            elif c == grid.start:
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


def q_table(grid: Grid, q: np.ndarray, max_rows: int = 200) -> Table:
    """Q(s, a) for every free cell; the greedy action's value in bold."""
    t = Table(title="Q-table", show_lines=False, header_style="bold")
    t.add_column("cell", justify="right")
    for name in ACTION_NAMES:
        t.add_column(name, justify="right")
    t.add_column("greedy")
    cells = [c for c in grid.free_cells() if c != grid.goal]
    for c in cells[:max_rows]:
        row = q[c[0] - 1, c[1] - 1]
        best = int(np.argmax(row))
        vals = [Text(f"{v:8.3f}", style="bold" if i == best and np.any(row != 0) else "") for i, v in enumerate(row)]
        t.add_row(format_cell(c), *vals, ACTION_ARROWS[best] if np.any(row != 0) else "·")
    if len(cells) > max_rows:
        t.caption = f"first {max_rows} of {len(cells)} cells; use --format csv or json for all"
    return t


def q_row_table(q_row: np.ndarray) -> Table:
    t = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
    for name, arrow in zip(ACTION_NAMES, ACTION_ARROWS):
        t.add_column(f"{arrow} {name}", justify="right")
    best = int(np.argmax(q_row))
    t.add_row(*[Text(f"{v:.3f}", style="bold green" if i == best and np.any(q_row != 0) else "")
                for i, v in enumerate(q_row)])
    return t


class TrainingView:
    """What the paper's MATLAB GUI showed, redrawn by rich.live at its own rate (not per step)."""

    def __init__(self, session, backend):
        self.session = session
        self.backend = backend  # its name titles the panel; its live_position_m is read at every redraw
        self.path: list[Cell] = [session.cell]
        self.last_info = ""
        self.shortest = session.grid.shortest_path_steps() if session.grid.width * session.grid.height <= 10_000 else None

    def on_step(self, record: dict) -> None:
        if record["done"]:
            self.path = [self.session.cell]
        else:
            self.path.append(tuple(record["s2"]))

    def __rich__(self):
        s = self.session
        left = grid_view(s.grid, s.cell, self.path)
        hist = [e["steps"] for e in s.episodes]
        info = Table.grid(padding=(0, 1))
        info.add_column(style="bold")
        info.add_column()
        info.add_row("episode", f"{s.episode}  (step {s.k} of this episode)")
        info.add_row("UAV cell", format_cell(s.cell))
        pos = self.backend.live_position_m
        if pos is not None:  # the paper's GUI: "the current position of the UAV within the environment"
            over = nearest_cell(pos[0], pos[1], s.view.grid.cell_size_m)
            info.add_row("position", f"x {pos[0]:.2f} m, y {pos[1]:.2f} m (over cell {format_cell(over)})")
        info.add_row("steps, total", f"{s.total_steps}   flight {s.total_flight_s:.1f} s")
        if hist:
            last = s.episodes[-1]
            info.add_row("last episode", f"{last['steps']} steps, return {last['ret']:.0f}"
                         + (f" (shortest {self.shortest})" if self.shortest else ""))
            info.add_row("episodes", sparkline(hist, 50))
        if self.last_info:
            info.add_row("vehicle", self.last_info)
        body = Group(left, Text("Q-values here", style="bold"), q_row_table(s.q[s.cell[0] - 1, s.cell[1] - 1]), info)
        return Panel(body, title=f"uavq · {s.name} · {self.backend.name}", border_style="cyan")
