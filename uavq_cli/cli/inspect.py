"""Reading a session without changing it: ``uavq status``, ``uavq show-q``, ``uavq history``.

The numbers come from the core (:mod:`uavq_cli.summary`, the session itself); this module lays them out.
``status`` starts fast: plain aligned text, no rich import.
"""

from __future__ import annotations

import csv
import io
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from ..errors import InvalidConfig
from ..grid import ACTION_NAMES, format_cell
from .common import JsonOption, SessionsDirOption, console, err_console, handle_errors, open_read, print_json
from .text import epsilon_text, flight_rows, levels_text, planning_text, plural, proof_text, sparkline, warm_start_text


@handle_errors
def status(name: str = typer.Argument(..., help="Session name."), json_out: bool = JsonOption,
           sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Episodes done and their steps, the episode in progress, whether the greedy policy is optimal yet."""
    from ..summary import session_status

    s = open_read(name, sessions_dir)
    st = session_status(s)
    if json_out:
        print_json(st.to_json())
        return
    for w in st.warnings:
        sys.stderr.write(f"warning: {w}\n")
    rows = []  # plain aligned text: status must start fast, and it reads fine without a table widget
    g = st.room
    rows.append(("session", f"{name}  ({st.path})"))
    size = f"{g.width}x{g.height}" + (f"x{g.levels}" if g.levels is not None else "")
    rows.append(("grid", f"{size}, start {format_cell(g.start)}, goal {format_cell(g.goal)}"
                 + (f", {plural(len(g.obstacles), 'obstacle')}" if g.obstacles else "")))
    if g.levels is not None:
        rows.append(("levels", levels_text(s.config.grid, label=False)))
    eps = epsilon_text(st.epsilon, st.epsilon_decay, st.epsilon_min, st.epsilon_now)
    rows.append(("learning", f"α={st.alpha:g} γ={st.gamma:g} ε={eps} seed={st.seed}, backend {st.backend}"))
    steps = st.episode_steps
    rows.append(("planning", planning_text(st.planning_mode, st.planning_steps)))
    if st.warm_start is not None:
        rows.append(("warm start", warm_start_text(st.warm_start)))
    rows.append(("episodes done", str(len(st.episodes))))
    if steps:
        rows.append(("steps/episode", sparkline(steps, 60)))
        rows.append(("", f"first {steps[0]}, last {steps[-1]}, fewest {min(steps)}, most {max(steps)}"
                         + (f" (last {min(60, len(steps))} episodes drawn)" if len(steps) > 60 else "")))
    ip = st.in_progress
    rows.append(("in progress", "none (the next episode starts at the start cell)" if ip is None else
                 f"episode {ip.episode}: {plural(ip.steps, 'step')} so far, UAV at {format_cell(ip.cell)}"))
    for row in st.vehicles or ():  # a team: a row per vehicle
        rows.append((f"vehicle {row['vehicle']}", f"episode {row['episode']}, step {row['steps']}, at "
                     f"{format_cell(row['cell'])}" + (" flying back to its start" if row["returning"] else "")
                     + f"; start {format_cell(row['start'])}, {plural(row['episodes_completed'], 'episode')} done"
                     + ("" if "lost" not in row else
                        f"; LOST in round {row['lost']['round']} ({row['lost']['reason']}), on its move "
                        f"{format_cell(row['lost']['s'])} → {format_cell(row['lost']['s2'])}: put it back on "
                        f"{format_cell(row['cell'])}")))
    if st.vehicles:
        rows.append(("team", f"{len(st.vehicles)} vehicles, separation {st.team['separation']}, rule {st.team['rule']} "
                             f"(docs/teams.md)"))
        rows.append(("rounds", f"{st.vehicles[0]['rounds']} (moves flown side by side count once)"))
    flown = (f"{round(st.total_flight_time_s, 3):.1f} s of flight" if st.backend != "none" or st.total_flight_time_s
             else "not flown (journalled by an environment with flight=\"none\")")
    rows.append(("total", f"{plural(st.total_steps, 'step')}, {flown}"))
    if st.flight is not None:
        rows.extend(flight_rows(st.flight))
    if st.greedy_optimal is None:
        rows.append(("greedy policy", "grid too large to check here"))
    else:
        sp = st.shortest_path_steps
        if st.greedy_optimal:
            since = (f", since episode {st.greedy_optimal_since_episode}" if st.greedy_optimal_since_episode
                     else "")
            verdict = f"OPTIMAL ({plural(sp, 'step')}{since})"
        else:
            verdict = f"not optimal yet (the shortest path is {plural(sp, 'step')})"
        if st.first_optimal_episode:
            verdict += f"; first optimal after episode {st.first_optimal_episode}"
        rows.append(("greedy policy", verdict))
    if st.proof is not None:
        rows.append(("proof", proof_text(st.proof)))
    if st.drone is not None:
        m = st.drone
        rows.append(("grid → room", m.mapping_text))
        lat, lon, alt = m.gps_origin
        rows.append(("gps origin", f"{lat:.6f},{lon:.6f}, {alt:g} m (the EKF origin and home uavq sets "
                                   f"when the vehicle has no GPS)"))
        if m.mocap:
            rows.append(("mocap", f"{m.mocap}" + (f", body {m.mocap_body}" if m.mocap_body else "")
                         + f", {m.mocap_frame} frame; lands after {m.mocap_timeout_s:g} s without a pose, "
                           f"under {m.mocap_min_rate_hz:g} Hz or on a {m.mocap_jump_m:g} m jump"))
    width = max(len(k) for k, _ in rows)
    sys.stdout.write("".join(f"{k:<{width}}  {v}\n" for k, v in rows))


class QFormat(str, Enum):
    table = "table"
    policy = "policy"
    json = "json"
    csv = "csv"


@handle_errors
def show_q(name: str = typer.Argument(..., help="Session name."),
           fmt: QFormat = typer.Option(QFormat.table, "--format", "-f", help="table, policy, json or csv."),
           level: Optional[int] = typer.Option(None, "--level", help="A room with levels: only this level "
                                               "\\[default: every level, side by side as the width allows]."),
           json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """The Q-table by cell and action, and the greedy policy as arrows over a heat map of state values."""
    from ..summary import q_table_data

    s = open_read(name, sessions_dir)
    if json_out:
        fmt = QFormat.json
    q, grid = s.q, s.grid
    if level is not None:
        if grid.dims != 3:
            raise InvalidConfig("--level is for a room with levels (this session's room is 2-D)")
        if not 1 <= level <= grid.levels:
            raise InvalidConfig(f"--level {level}: the room has levels 1 to {grid.levels}")
    if level is not None and fmt == QFormat.json:
        data = q_table_data(grid, q)
        data["q"] = {k: v for k, v in data["q"].items() if k.endswith(f",{level}")}
        print_json(data)
        return
    if fmt == QFormat.json:
        data = q_table_data(grid, q)
        if s.n_vehicles > 1:  # a team's one table: where each of its vehicles is
            data["vehicles"] = [{"vehicle": v + 1, "cell": list(t.cell), "start": list(t.start),
                                 "returning": t.returning} for v, t in enumerate(s.tracks)]
        print_json(data)
        return
    if fmt == QFormat.csv:
        buf = io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        if grid.dims == 3:  # a room with levels: a z column and six actions, level by level
            wr.writerow(["x", "y", "z", *grid.action_names])
            for z in (range(1, grid.levels + 1) if level is None else (level,)):
                for y in range(1, grid.height + 1):
                    for x in range(1, grid.width + 1):
                        wr.writerow([x, y, z, *[repr(float(v)) for v in q[x - 1, y - 1, z - 1]]])
            sys.stdout.write(buf.getvalue())
            return
        wr.writerow(["x", "y", *ACTION_NAMES])
        for y in range(1, grid.height + 1):
            for x in range(1, grid.width + 1):
                wr.writerow([x, y, *[repr(float(v)) for v in q[x - 1, y - 1]]])
        sys.stdout.write(buf.getvalue())
        return
    from .render import grid_levels_view, grid_view, q_table

    if fmt == QFormat.table:
        console.print(q_table(grid, q, level=level))
    console.print("[bold]greedy policy[/] over state values V(s) = maxₐ Q(s, a) (blue low → red high)"
                  + ("" if grid.dims != 3 else ", level by level (⊙ Up, ⊗ Down)" if level is None else
                     f", level {level} of {grid.levels} (⊙ Up, ⊗ Down)"))
    console.print(grid_view(grid, q=q, arrows=True) if level is None else
                  grid_levels_view(grid, q=q, arrows=True, levels=(level,)))
    if s.n_vehicles > 1:  # one table for the team: say where each vehicle is on it
        console.print(f"one table, learned by the team's {s.n_vehicles} vehicles: " + "; ".join(
            f"vehicle {v + 1} at {format_cell(t.cell)}" + (" flying back" if t.returning else "")
            + f" (start {format_cell(t.start)})" for v, t in enumerate(s.tracks)))


class HistoryFormat(str, Enum):
    csv = "csv"
    jsonl = "jsonl"


@handle_errors
def history(name: str = typer.Argument(..., help="Session name."),
            episodes: bool = typer.Option(False, "--episodes", help="One row per finished episode instead of per step."),
            fmt: HistoryFormat = typer.Option(HistoryFormat.csv, "--format", "-f", help="csv or jsonl."),
            out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write to this file (atomically) instead of stdout."),
            json_out: bool = typer.Option(False, "--json", help="One JSON document: {session, columns, rows} with "
                                                                "a row object per step (or episode)."),
            sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """The session's history for your own analysis: every committed step (episode, k, cell, action, reward,
    next cell, new Q-value, flight time, where the move ended), or with --episodes every finished episode."""
    from ..summary import history_table
    from .common import outcome

    outcome("nothing was changed")
    s = open_read(name, sessions_dir)
    for w in s.warnings:  # e.g. a torn last journal line: it is not part of the history
        sys.stderr.write(f"warning: {w}\n")
    columns, rows = history_table(s, episodes)
    buf = io.StringIO()
    if json_out:
        import json

        buf.write(json.dumps({"session": name, "kind": "episodes" if episodes else "steps", "columns": columns,
                              "rows": [dict(zip(columns, row)) for row in rows]}, indent=2, allow_nan=False) + "\n")
    elif fmt == HistoryFormat.csv:
        wr = csv.writer(buf, lineterminator="\n")
        wr.writerow(columns)
        wr.writerows([repr(v) if isinstance(v, float) else v for v in row] for row in rows)
    else:
        import json

        for row in rows:
            buf.write(json.dumps(dict(zip(columns, row))) + "\n")
    if out is None:
        sys.stdout.write(buf.getvalue())
        return
    if out.exists() and out.is_dir():
        raise InvalidConfig(f"--out: {out} is a folder; give a file name")
    from ..storage import atomic_write_bytes

    atomic_write_bytes(out, buf.getvalue().encode())
    outcome(f"{out} was written ({len(rows)} {'episodes' if episodes else 'steps'})")
    err_console.print(f"wrote {len(rows)} {'episodes' if episodes else 'steps'} to {out}", soft_wrap=True,
                      highlight=False)


def _setting_text(value) -> str:
    """A setting's value as a user types it: a cell ``1,1``, obstacles ``2,2 3,3``, unset ``-``."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):
        if value and all(isinstance(v, list) for v in value):
            return " ".join(",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) for v in value)
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in value) if value else "none"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


@handle_errors
def config_cmd(name: str = typer.Argument(..., help="Session name."), json_out: bool = JsonOption,
               sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Every setting of the session, section by section, with its value and whether it is the default
    (what init gives without the option) or was chosen (by an option of init, or by uavq set)."""
    from ..config import describe_settings

    s = open_read(name, sessions_dir)
    settings = describe_settings(s.config)
    if json_out:
        out: dict = {}
        for st in settings:
            out.setdefault(st.section, {})[st.key] = {"value": st.value, "source": st.source}
        print_json({"session": name, "settings": out})
        return
    key_w = max(len(st.key) for st in settings)
    value_w = 80 - 2 - key_w - 2 - 2 - len("default")
    lines = [f"session {name}: {len(settings)} settings, {sum(st.source == 'chosen' for st in settings)} "
             f"not the default (chosen at init or by uavq set)\n"]
    section = None
    for st in settings:
        if st.section != section:
            section = st.section
            lines.append(f"{section}\n")
        text = _setting_text(st.value)
        if len(text) > value_w:  # the whole value is in --json
            text = text[:value_w - 1] + "…"
        lines.append(f"  {st.key:<{key_w}}  {text:<{value_w}}  {st.source}".rstrip() + "\n")
    sys.stdout.write("".join(lines))


def register(app: typer.Typer) -> None:
    """Add ``status``, ``config``, ``show-q`` and ``history`` to ``app``."""
    app.command()(status)
    app.command("config")(config_cmd)
    app.command("show-q")(show_q)
    app.command("history")(history)
