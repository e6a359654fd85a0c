"""The uavq command line: a thin layer that parses options, calls one core function, renders the result."""

from __future__ import annotations

import csv
import io
import sys
from enum import Enum
from pathlib import Path
from typing import List, Optional

import os

# uavq uses no pydantic plugins; not scanning for them saves a tenth of `uavq status`'s start-up
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "1")

import typer  # noqa: E402
import typer.core  # noqa: E402

from . import __version__
from .cli_common import (DEBUG, PLANNING_HELP, PLANNING_STEPS_HELP, JsonOption, SessionsDirOption, cell_option,
                         console, epsilon_text, err_console, fail, grid_option, handle_errors, planning_section,
                         planning_text, print_json, sessions_root, warm_start_text)
from .configview import DEFAULT_TAU_S, PAPER_KD, PAPER_KI, PAPER_KP, PAPER_RADIUS_M
from .errors import InvalidConfig
from .grid import ACTION_NAMES, format_cell

# `uavq --help` lists commands in the order a user meets them, not in the order modules register them
COMMAND_ORDER = ("init", "set", "preflight", "train-episode", "status", "fly-policy", "show-q", "plot", "history",
                 "list", "cp", "rm", "check", "rebuild", "reproduce", "tune")


class _WorkflowGroup(typer.core.TyperGroup):
    def list_commands(self, ctx):
        names = super().list_commands(ctx)
        rank = {n: i for i, n in enumerate(COMMAND_ORDER)}
        return sorted(names, key=lambda n: rank.get(n, len(rank)))


app = typer.Typer(
    cls=_WorkflowGroup,
    name="uavq",
    help="Teach a UAV to navigate a grid room by Q-learning, every move flown under PID control "
         "(Pham, La, Feil-Seifer, Nguyen). Sessions are saved after every step: train between battery swaps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# CLI option → config field, so a validation error names the option the user typed
OPTION_OF_FIELD = {
    "grid.width": "--grid", "grid.height": "--grid", "grid.start": "--start", "grid.goal": "--goal",
    "grid.obstacles": "--obstacle", "grid.cell_size_m": "--cell-size", "grid.altitude_m": "--altitude",
    "learning.alpha": "--alpha", "learning.gamma": "--gamma", "learning.epsilon": "--epsilon",
    "learning.epsilon_decay": "--epsilon-decay", "learning.epsilon_min": "--epsilon-min", "learning": "--epsilon-min",
    "learning.seed": "--seed", "controller.kp": "--kp", "controller.ki": "--ki", "controller.kd": "--kd",
    "controller.radius_m": "--radius", "controller.dwell_s": "--dwell", "controller.max_speed_mps": "--max-speed",
    "controller.rate_hz": "--rate", "controller.move_timeout_s": "--move-timeout", "sim.tau_s": "--tau",
    "sim.gust_std_mps": "--gust", "sim.noise_std_m": "--noise", "mavlink.heading_deg": "--heading",
    "sim.wind_x_mps": "--wind", "sim.wind_y_mps": "--wind", "sim.yaw_deg": "--yaw",
    "rewards.goal": "--goal-reward", "rewards.step": "--step-reward",
    "mavlink.origin_n_m": "--origin", "mavlink.origin_e_m": "--origin",
    "mavlink.heartbeat_timeout_s": "--heartbeat-timeout",
    "planning.mode": "--planning", "planning.steps": "--planning-steps", "planning": "--planning-steps",
}


def _version(value: bool) -> None:
    if value:
        console.print(f"uavq {__version__}")
        raise typer.Exit()


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Show the version and exit.")) -> None:
    DEBUG["on"] = debug


def _pair_opt(text: Optional[str], option: str) -> Optional[tuple[float, float]]:
    if text is None:
        return None
    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise InvalidConfig(f"{option} {text!r}: expected two numbers A,B such as 0.2,0") from None


def _build_config(data: dict):
    from pydantic import ValidationError

    from .config import SessionConfig

    try:
        return SessionConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = err.get("msg", "invalid value").removeprefix("Value error, ")
        opt = OPTION_OF_FIELD.get(loc)
        if opt:
            raise InvalidConfig(f"{opt}: {msg}") from None
        raise InvalidConfig(f"{loc}: {msg}" if loc and not loc.startswith("grid") else msg) from None


# init's option groups in its --help (also used by `uavq set` for the drone settings)
PANEL_GRID = "Grid"
PANEL_LEARNING = "Learning"
PANEL_CONTROLLER = "Controller (PID)"
PANEL_SIM = "Simulator"
PANEL_DRONE = "Drone (MAVLink)"
PANEL_PLANNING = "Planning (beyond the paper)"


@app.command()
@handle_errors
def init(
    name: str = typer.Argument(..., help="Session name (a folder under the sessions root)."),
    grid: str = typer.Option("5x5", "--grid", help="Grid size WIDTHxHEIGHT in cells.", rich_help_panel=PANEL_GRID),
    start: str = typer.Option("1,1", "--start", help="Start cell X,Y (1-based).", rich_help_panel=PANEL_GRID),
    goal: Optional[str] = typer.Option(None, "--goal", help="Goal cell X,Y \\[default: the far corner].", rich_help_panel=PANEL_GRID),
    obstacle: List[str] = typer.Option([], "--obstacle", help="An obstacle cell X,Y; repeat for more.", rich_help_panel=PANEL_GRID),
    cell_size: float = typer.Option(1.0, "--cell-size", help="Distance between cell centres, m.", rich_help_panel=PANEL_GRID),
    altitude: float = typer.Option(1.0, "--altitude", help="Flight altitude, m.", rich_help_panel=PANEL_GRID),
    alpha: float = typer.Option(0.1, "--alpha", help="Learning rate α in (0, 1].", rich_help_panel=PANEL_LEARNING),
    gamma: float = typer.Option(0.9, "--gamma", help="Discount factor γ in [0, 1].", rich_help_panel=PANEL_LEARNING),
    epsilon: Optional[float] = typer.Option(None, "--epsilon", help="Exploration ε in [0, 1] \\[default: 0.5, see docs/epsilon.md].", rich_help_panel=PANEL_LEARNING),
    epsilon_decay: float = typer.Option(1.0, "--epsilon-decay", help="Beyond the paper: ε of episode e is ε·decay^(e−1), in (0, 1] \\[default: 1, constant as in the paper].", show_default=False, rich_help_panel=PANEL_LEARNING),
    epsilon_min: float = typer.Option(0.0, "--epsilon-min", help="Beyond the paper: floor of a decaying ε, in [0, ε].", rich_help_panel=PANEL_LEARNING),
    seed: int = typer.Option(0, "--seed", help="Seed of the session's random generator.", rich_help_panel=PANEL_LEARNING),
    goal_reward: float = typer.Option(100.0, "--goal-reward", help="Reward for reaching the goal, within ±1e9.", rich_help_panel=PANEL_LEARNING),
    step_reward: float = typer.Option(-1.0, "--step-reward", help="Reward for every other step, within ±1e9.", rich_help_panel=PANEL_LEARNING),
    kp: float = typer.Option(PAPER_KP, "--kp", help="PID proportional gain.", rich_help_panel=PANEL_CONTROLLER),
    ki: float = typer.Option(PAPER_KI, "--ki", help="PID integral gain.", rich_help_panel=PANEL_CONTROLLER),
    kd: float = typer.Option(PAPER_KD, "--kd", help="PID derivative gain.", rich_help_panel=PANEL_CONTROLLER),
    radius: float = typer.Option(PAPER_RADIUS_M, "--radius", help="Arrival radius d, m.", rich_help_panel=PANEL_CONTROLLER),
    dwell: float = typer.Option(0.2, "--dwell", help="Time to stay inside the radius before a move counts, s.", rich_help_panel=PANEL_CONTROLLER),
    max_speed: float = typer.Option(1.0, "--max-speed", help="Speed command clamp, m/s.", rich_help_panel=PANEL_CONTROLLER),
    rate: float = typer.Option(20.0, "--rate", help="Control loop rate, Hz.", rich_help_panel=PANEL_CONTROLLER),
    move_timeout: float = typer.Option(30.0, "--move-timeout", help="A move not arrived by then fails, s.", rich_help_panel=PANEL_CONTROLLER),
    tau: float = typer.Option(DEFAULT_TAU_S, "--tau", help="Simulator: velocity lag time constant, s.", rich_help_panel=PANEL_SIM),
    wind: Optional[str] = typer.Option(None, "--wind", help="Simulator: steady wind X,Y in m/s.", rich_help_panel=PANEL_SIM),
    gust: float = typer.Option(0.0, "--gust", help="Simulator: gust std, m/s (seeded).", rich_help_panel=PANEL_SIM),
    noise: float = typer.Option(0.0, "--noise", help="Simulator: position noise std, m (seeded).", rich_help_panel=PANEL_SIM),
    yaw: float = typer.Option(0.0, "--yaw", help="Simulator: body heading from the grid's x axis, deg.", rich_help_panel=PANEL_SIM),
    backend: str = typer.Option("sim", "--backend", help="Where moves are flown: sim or mavlink.", rich_help_panel=PANEL_DRONE),
    connect: Optional[str] = typer.Option(None, "--connect", help="MAVLink URL for --backend mavlink.", rich_help_panel=PANEL_DRONE),
    origin: Optional[str] = typer.Option(None, "--origin", help="MAVLink: local NED north,east of cell (1,1), m.", rich_help_panel=PANEL_DRONE),
    heading: Optional[float] = typer.Option(None, "--heading", help="MAVLink: heading of the grid's x axis, deg clockwise from north \\[default: 90, x points east].", rich_help_panel=PANEL_DRONE),
    heartbeat_timeout: Optional[float] = typer.Option(
        None, "--heartbeat-timeout", help="MAVLink: how long to wait for the autopilot's first HEARTBEAT, s "
                                          "\\[default: 10].", rich_help_panel=PANEL_DRONE),
    planning: str = typer.Option("none", "--planning", help=PLANNING_HELP, rich_help_panel=PANEL_PLANNING),
    planning_steps: Optional[int] = typer.Option(None, "--planning-steps", help=PLANNING_STEPS_HELP, rich_help_panel=PANEL_PLANNING),
    from_session: Optional[str] = typer.Option(None, "--from-session", help="Warm start: begin from this session's learned Q-values and model of the room (typically one trained on the simulator); grid, start, goal, obstacles and rewards must match. Recorded and shown by status.", rich_help_panel=PANEL_PLANNING),
    force: bool = typer.Option(False, "--force", help="Replace an existing session of that name."),
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Create a training session (Q₀ = 0) with the paper's defaults unless told otherwise."""
    from .configview import DEFAULT_EPSILON
    from .session import create_session

    w, h = grid_option(grid)
    wind_xy = _pair_opt(wind, "--wind") or (0.0, 0.0)
    origin_ne = _pair_opt(origin, "--origin")
    if backend not in ("sim", "mavlink"):
        raise InvalidConfig(f"--backend {backend!r}: choose sim or mavlink")
    if backend == "mavlink" and not connect:
        raise InvalidConfig("--backend mavlink needs --connect URL (e.g. udpin:0.0.0.0:14550)")
    data = {
        "grid": {"width": w, "height": h, "start": cell_option(start, "--start"),
                 "goal": cell_option(goal, "--goal") or (w, h),
                 "obstacles": [cell_option(o, "--obstacle") for o in obstacle],
                 "cell_size_m": cell_size, "altitude_m": altitude},
        "rewards": {"goal": goal_reward, "step": step_reward},
        "learning": {"alpha": alpha, "gamma": gamma, "epsilon": DEFAULT_EPSILON if epsilon is None else epsilon,
                     "epsilon_decay": epsilon_decay, "epsilon_min": epsilon_min, "seed": seed},
        "controller": {"kp": kp, "ki": ki, "kd": kd, "radius_m": radius, "dwell_s": dwell,
                       "max_speed_mps": max_speed, "rate_hz": rate, "move_timeout_s": move_timeout},
        "sim": {"tau_s": tau, "wind_x_mps": wind_xy[0], "wind_y_mps": wind_xy[1], "gust_std_mps": gust,
                "noise_std_m": noise, "yaw_deg": yaw},
        "backend": backend,
        "mavlink": {"connect": connect},
        "planning": planning_section(planning, planning_steps),
    }
    if origin_ne is not None:
        data["mavlink"].update(origin_n_m=origin_ne[0], origin_e_m=origin_ne[1])
    if heading is not None:
        data["mavlink"]["heading_deg"] = heading
    if heartbeat_timeout is not None:
        data["mavlink"]["heartbeat_timeout_s"] = heartbeat_timeout
    if connect:
        from .config import check_mavlink_url

        check_mavlink_url(connect)
    cfg = _build_config(data)
    if cfg.grid.obstacles and w * h > 10_000:  # the model checks small grids itself
        try:
            cfg.grid.to_grid().check_reachable()
        except ValueError as exc:
            raise InvalidConfig(str(exc)) from None
    root = sessions_root(sessions_dir)
    warm = None
    if from_session is not None:
        from .config import WarmStart
        from .warmstart import prepare

        warm = prepare(root, from_session, cfg, name)
        cfg = cfg.model_copy(update={"warm_start": WarmStart.model_validate(warm.provenance)})
    path = create_session(root, name, cfg, force=force, initial_q=None if warm is None else warm.q,
                          warm_transitions=None if warm is None else warm.transitions)
    if json_out:
        print_json({"session": name, "path": str(path), "config": cfg.model_dump(mode="json")})
        return
    g, l, c = cfg.grid, cfg.learning, cfg.controller
    console.print(f"created session [bold]{name}[/] in {path}")
    console.print(f"  grid {g.width}x{g.height}, start {format_cell(g.start)}, goal {format_cell(g.goal)}"
                  + (f", obstacles {' '.join(format_cell(o) for o in g.obstacles)}" if g.obstacles else ""))
    console.print(f"  α={l.alpha:g} γ={l.gamma:g} ε={epsilon_text(l.epsilon, l.epsilon_decay, l.epsilon_min)} seed={l.seed}   "
                  f"PID Kp={c.kp:g} Ki={c.ki:g} Kd={c.kd:g} d={c.radius_m:g} m   backend {cfg.backend}")
    if cfg.planning.mode != "none":
        console.print(f"  planning {planning_text(cfg.planning.mode, cfg.planning.steps)}")
    if cfg.warm_start is not None:
        console.print(f"  warm start {warm_start_text(cfg.warm_start.model_dump())}")
    console.print(f"next: uavq train-episode {name}")


def _episode_line(e: dict) -> str:
    """One finished episode's verdict, the same with and without the live view."""
    return (f"episode {e['episode']}: {e['steps']} steps, return {e['ret']:.0f}, flight {e['flight_time_s']:.1f} s, "
            f"greedy policy {'optimal' if e['greedy_optimal'] else 'not optimal yet'}")


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _open_read(name: str, sessions_dir: Optional[Path]):
    from .session import open_session

    return _pointing_at_recovery(name, lambda: open_session(sessions_root(sessions_dir), name))


def _open_train(name: str, sessions_dir: Optional[Path]):
    from .session import open_for_training

    return _pointing_at_recovery(name, lambda: open_for_training(sessions_root(sessions_dir), name))


def _pointing_at_recovery(name: str, opener):
    """``opener()``; a damaged session's one line also says how to see all of the damage and recover."""
    from .cli_integrity import recovery_hint
    from .errors import SessionCorrupt

    try:
        return opener()
    except SessionCorrupt as exc:
        raise SessionCorrupt(f"{exc} — {recovery_hint(name)}") from None


def status_data(s) -> dict:
    """The status of a loaded session as plain data (also the --json output)."""
    first, conv_at = s.convergence()
    big = s.grid.width * s.grid.height > 250_000
    shortest = None if big else s.grid.shortest_path_steps()
    from .qlearning import epsilon_at

    lv = s.view.learning
    decay, floor = getattr(lv, "epsilon_decay", 1.0), getattr(lv, "epsilon_min", 0.0)  # absent from older sessions
    data = {
        "session": s.name,
        "path": str(s.path),
        "grid": {"width": s.grid.width, "height": s.grid.height, "start": list(s.grid.start),
                 "goal": list(s.grid.goal), "obstacles": [list(o) for o in sorted(s.grid.obstacles)]},
        "backend": s.view.backend,
        "epsilon": s.view.learning.epsilon,
        "epsilon_decay": decay,
        "epsilon_min": floor,
        "epsilon_now": epsilon_at(lv.epsilon, decay, floor, s.episode),  # what the next step explores with
        "alpha": s.view.learning.alpha,
        "gamma": s.view.learning.gamma,
        "seed": s.view.learning.seed,
        "episodes_completed": len(s.episodes),
        "episode_steps": [e["steps"] for e in s.episodes],
        "episode_returns": [e["ret"] for e in s.episodes],
        "episode_flight_time_s": [round(e["flight_time_s"], 3) for e in s.episodes],
        "total_steps": s.total_steps,
        "total_flight_time_s": round(s.total_flight_s, 3),
        "in_progress": None if s.k == 0 else {"episode": s.episode, "steps": s.k, "cell": list(s.cell)},
        "current_cell": list(s.cell),
        "converged": None if big else bool(s.greedy_optimal_now()),
        "converged_at_episode": conv_at,
        "first_optimal_episode": first,
        "shortest_path_steps": shortest,
        "warnings": list(s.warnings),
    }
    pv = getattr(s.view, "planning", None)  # absent from sessions made before planning
    data["planning"] = {"mode": getattr(pv, "mode", "none"), "steps": getattr(pv, "steps", 0)}
    ws = getattr(s.view, "warm_start", None)
    data["warm_start"] = None if ws is None else dict(ws.model_dump())
    if s.view.backend == "mavlink" or s.view.mavlink.connect:
        data["mavlink"] = {"connect": s.view.mavlink.connect}
        from .drone.room import mapping_summary, room_from_config  # grid ↔ local NED (no pymavlink)

        data["mapping"] = room_from_config(s.config).describe()
        data["mapping_text"] = mapping_summary(s.config)
    return data


@app.command()
@handle_errors
def status(name: str = typer.Argument(..., help="Session name."), json_out: bool = JsonOption,
           sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Episodes done and their steps, the episode in progress, whether the greedy policy is optimal yet."""
    s = _open_read(name, sessions_dir)
    d = status_data(s)
    if json_out:
        print_json(d)
        return
    from .cli_common import sparkline

    for w in d["warnings"]:
        sys.stderr.write(f"warning: {w}\n")
    rows = []  # plain aligned text: status must start fast, and it reads fine without a table widget
    g = d["grid"]
    rows.append(("session", f"{name}  ({d['path']})"))
    rows.append(("grid", f"{g['width']}x{g['height']}, start {format_cell(g['start'])}, goal {format_cell(g['goal'])}"
                 + (f", {len(g['obstacles'])} obstacles" if g["obstacles"] else "")))
    eps = epsilon_text(d["epsilon"], d["epsilon_decay"], d["epsilon_min"], d["epsilon_now"])
    rows.append(("learning", f"α={d['alpha']:g} γ={d['gamma']:g} ε={eps} seed={d['seed']}, "
                             f"backend {d['backend']}"))
    steps = d["episode_steps"]
    rows.append(("planning", planning_text(d["planning"]["mode"], d["planning"]["steps"])))
    if d["warm_start"] is not None:
        rows.append(("warm start", warm_start_text(d["warm_start"])))
    rows.append(("episodes done", str(d["episodes_completed"])))
    if steps:
        rows.append(("steps/episode", sparkline(steps, 60)))
        rows.append(("", f"first {steps[0]}, last {steps[-1]}, fewest {min(steps)}, most {max(steps)}"
                         + (f" (last {min(60, len(steps))} episodes drawn)" if len(steps) > 60 else "")))
    ip = d["in_progress"]
    rows.append(("in progress", "none (the next episode starts at the start cell)" if ip is None else
                 f"episode {ip['episode']}: {ip['steps']} steps so far, UAV at {format_cell(ip['cell'])}"))
    rows.append(("total", f"{d['total_steps']} steps, {d['total_flight_time_s']:.1f} s of flight"))
    if d["converged"] is None:
        rows.append(("greedy policy", "grid too large to check here"))
    else:
        sp = d["shortest_path_steps"]
        if d["converged"]:
            since = f", since episode {d['converged_at_episode']}" if d["converged_at_episode"] else ""
            verdict = f"OPTIMAL ({sp} steps{since})"
        else:
            verdict = f"not optimal yet (the shortest path is {sp} steps)"
        if d["first_optimal_episode"]:
            verdict += f"; first optimal after episode {d['first_optimal_episode']}"
        rows.append(("greedy policy", verdict))
    if "mapping_text" in d:
        rows.append(("grid → room", d["mapping_text"]))
    width = max(len(k) for k, _ in rows)
    sys.stdout.write("".join(f"{k:<{width}}  {v}\n" for k, v in rows))


class QFormat(str, Enum):
    table = "table"
    policy = "policy"
    json = "json"
    csv = "csv"


@app.command("show-q")
@handle_errors
def show_q(name: str = typer.Argument(..., help="Session name."),
           fmt: QFormat = typer.Option(QFormat.table, "--format", "-f", help="table, policy, json or csv."),
           json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """The Q-table by cell and action, and the greedy policy as arrows over a heat map of state values."""
    s = _open_read(name, sessions_dir)
    if json_out:
        fmt = QFormat.json
    q, grid = s.q, s.grid
    if fmt == QFormat.json:
        print_json({"actions": list(ACTION_NAMES),
                    "q": {format_cell((x, y)): [float(v) for v in q[x - 1, y - 1]]
                          for y in range(1, grid.height + 1) for x in range(1, grid.width + 1)}})
        return
    if fmt == QFormat.csv:
        buf = io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        wr.writerow(["x", "y", *ACTION_NAMES])
        for y in range(1, grid.height + 1):
            for x in range(1, grid.width + 1):
                wr.writerow([x, y, *[repr(float(v)) for v in q[x - 1, y - 1]]])
        sys.stdout.write(buf.getvalue())
        return
    from .render import grid_view, q_table

    if fmt == QFormat.table:
        console.print(q_table(grid, q))
    console.print("[bold]greedy policy[/] over state values V(s) = maxₐ Q(s, a) (blue low → red high)")
    console.print(grid_view(grid, q=q, arrows=True))


class HistoryFormat(str, Enum):
    csv = "csv"
    jsonl = "jsonl"


STEP_COLUMNS = ["episode", "k", "x", "y", "action", "reward", "x2", "y2", "q", "done", "flight_s",
                "end_x_m", "end_y_m"]
EPISODE_COLUMNS = ["episode", "steps", "return", "flight_time_s", "greedy_optimal"]


@app.command("history")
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
    s = _open_read(name, sessions_dir)
    for w in s.warnings:  # e.g. a torn last journal line: it is not part of the history
        sys.stderr.write(f"warning: {w}\n")
    if episodes:
        rows = [[e["episode"], e["steps"], e["ret"], round(e["flight_time_s"], 6), e["greedy_optimal"]]
                for e in s.episodes]
        columns = EPISODE_COLUMNS
    else:
        rows = [[r.episode, r.k, r.s[0], r.s[1], ACTION_NAMES[r.a], r.r, r.s2[0], r.s2[1], r.q, r.done, r.flight_s,
                 r.vehicle.pos_m[0], r.vehicle.pos_m[1]] for r in s.read_steps()]
        columns = STEP_COLUMNS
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
    from .storage import atomic_write_bytes

    atomic_write_bytes(out, buf.getvalue().encode())
    err_console.print(f"wrote {len(rows)} {'episodes' if episodes else 'steps'} to {out}", soft_wrap=True,
                      highlight=False)


def _backend_for(s, backend: Optional[str], connect: Optional[str], sim_speed: Optional[float] = None,
                 heartbeat_timeout: Optional[float] = None):
    from .backend import make_backend
    from .config import with_heartbeat_timeout

    if sim_speed is not None and not sim_speed > 0:
        raise InvalidConfig(f"--sim-speed {sim_speed:g}: must be a positive factor, e.g. 1 for real time")
    return make_backend(with_heartbeat_timeout(s.config, heartbeat_timeout), backend, connect, sim_speed)


def _unconfirmed_mapping(s, backend: Optional[str]) -> Optional[str]:
    """A warning when a session made for the simulator is flown on a drone with the grid → room mapping
    nobody gave (cell 1,1 at local NED 0,0, x pointing east): it is taken silently otherwise."""
    cfg = s.config
    if (backend or cfg.backend) != "mavlink" or cfg.backend == "mavlink":
        return None
    m = cfg.mavlink
    if (m.origin_n_m, m.origin_e_m, m.heading_deg) != (0.0, 0.0, 90.0):
        return None
    return (f"warning: session {s.name} was made for the simulator and its grid → room mapping was never given: "
            f"flying with cell 1,1 at local NED 0,0 and the grid's x axis heading 90° (east); set the real one "
            f"with: uavq set {s.name} --origin N,E --heading DEG --backend mavlink")


BackendOption = typer.Option(None, "--backend", help="Override the session's backend: sim or mavlink.")
ConnectOption = typer.Option(None, "--connect", help="Override the session's MAVLink URL.")
NoLandOption = typer.Option(False, "--no-land", help="MAVLink: stay hovering at the end instead of landing.")
HeartbeatTimeoutOption = typer.Option(
    None, "--heartbeat-timeout", help="MAVLink: how long to wait for the autopilot's first HEARTBEAT, s "
                                      "\\[default: the session's, 10 unless set].")
SimSpeedOption = typer.Option(None, "--sim-speed",
                              help="Simulator: fly at this many times real time, to watch it (1 = real time) "
                                   "\\[default: as fast as possible].")


@app.command("train-episode")
@handle_errors
def train_episode(
    name: str = typer.Argument(..., help="Session name."),
    episodes: Optional[int] = typer.Option(None, "--episodes", "-n", min=1,
                                           help="Episodes to finish (the one in progress counts) \\[default: 1; "
                                                "with --until-converged: at most 1000]."),
    until_converged: bool = typer.Option(False, "--until-converged",
                                         help="Keep training until the greedy policy has been optimal after "
                                              "each of the last --patience episodes."),
    patience: int = typer.Option(10, "--patience", min=1, help="Episodes in a row for --until-converged."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1,
                                            help="Battery budget: stop after this many steps, even mid-episode."),
    backend: Optional[str] = BackendOption,
    connect: Optional[str] = ConnectOption,
    no_land: bool = NoLandOption,
    sim_speed: Optional[float] = SimSpeedOption,
    heartbeat_timeout: Optional[float] = HeartbeatTimeoutOption,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Plain lines, no live view."),
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Fly and learn: one episode to the goal (or N), saved after every step; resumes mid-episode."""
    from .training import TrainingInterrupted, converged_for, train

    if episodes is None:
        episodes = 1000 if until_converged else 1
    stop_when = converged_for(patience) if until_converged else None
    s = _open_train(name, sessions_dir)
    try:
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout)
        live_ok = console.is_terminal and not quiet and not json_out
        start_ep, start_k = s.episode, s.k
        lines = [] if json_out else None

        def say(text: str) -> None:
            if json_out:
                lines.append(text)
            else:
                err_console.print(text, highlight=False, markup=False, soft_wrap=True)

        mapping = _unconfirmed_mapping(s, backend)
        if mapping:
            say(mapping)

        view = None
        if live_ok:
            from rich.live import Live

            from .render import TrainingView

            view = TrainingView(s, be, patience if until_converged else None)

            def on_event(kind, data):
                if kind == "move":
                    view.on_move(data)
                elif kind == "step":
                    view.on_step(data["record"])
                elif kind == "info":
                    view.last_info = data["text"]
                    live.console.print(data["text"], style="dim", markup=False, highlight=False)
                elif kind == "episode":  # the same verdict line as --quiet, kept above the live panel
                    live.console.print(_episode_line(data["summary"]), markup=False, highlight=False)

            live = Live(view, console=console.real(), refresh_per_second=8, transient=False)
        else:
            def on_event(kind, data):
                if kind == "info":
                    say(data["text"])
                elif kind == "episode" and not json_out:
                    console.print(_episode_line(data["summary"]), highlight=False, markup=False)

        if start_k and not json_out:
            say(f"resuming episode {start_ep} at step {start_k} from cell {format_cell(s.cell)}")
        elif (not until_converged and s.episodes and s.grid.width * s.grid.height <= 250_000
              and s.greedy_optimal_now()):
            from .qlearning import epsilon_at

            lv = s.config.learning
            eps = epsilon_at(lv.epsilon, lv.epsilon_decay, lv.epsilon_min, s.episode)
            say(f"note: the greedy policy is already optimal; this episode still explores (ε={eps:.3g}) and keeps "
                f"learning — uavq fly-policy {name} flies the greedy policy without exploring")
        try:
            if live_ok:
                try:
                    live.start()
                    result = train(s, be, episodes=episodes, max_steps=max_steps, on_event=on_event,
                                   land=not no_land, stop_when=stop_when)
                except BaseException:
                    live.transient = True  # Ctrl-C or a failure: the panel goes, the one error line stays
                    raise
                finally:
                    live.stop()
            else:
                result = train(s, be, episodes=episodes, max_steps=max_steps, on_event=on_event, land=not no_land,
                               stop_when=stop_when)
        except TrainingInterrupted as exc:
            where = (f"episode {s.episode}, step {s.k}, cell {format_cell(s.cell)}")
            hint = ""
            if exc.reason in ("low_battery", "interrupted", "fence"):
                what = {"low_battery": "swap the battery", "fence": "check the vehicle and the fence",
                        "interrupted": "when ready"}[exc.reason]
                hint = (f"; {what}, then run: uavq train-episode {name} (it takes off, flies back to the cell "
                        f"and continues the episode)" if s.config.backend == "mavlink" or backend == "mavlink"
                        else f"; {what}, then run: uavq train-episode {name} to continue the episode")
            code = 130 if exc.reason == "interrupted" else 1
            raise fail(f"{exc} — session saved at {where}{hint}", code) from None
        if json_out:
            d = status_data(s)
            d.update({"steps_this_run": result.steps, "episodes_finished_this_run": result.episodes_finished,
                      "stopped": result.stopped, "messages": lines})
            print_json(d)
            return
        if result.stopped == "max_steps":
            console.print(f"stopped after {result.steps} steps (--max-steps); episode {s.episode} is at step {s.k}, "
                          f"cell {format_cell(s.cell)}: the next train-episode continues it")
        elif result.stopped == "converged":
            first, conv_at = s.convergence()
            console.print(f"converged: the greedy policy has been optimal since episode {conv_at} "
                          f"({patience} episodes in a row); {result.steps} steps flown in this run, "
                          f"{_n(len(s.episodes), 'episode')} done")
        else:
            conv = s.greedy_optimal_now()
            console.print(f"{_n(result.steps, 'step')} flown; {_n(len(s.episodes), 'episode')} done; greedy policy "
                          f"{'optimal' if conv else 'not optimal yet'}")
            if until_converged:
                run = 0
                for e in reversed(s.episodes):
                    if not e["greedy_optimal"]:
                        break
                    run += 1
                say(f"note: not converged within {_n(episodes, 'episode')}: the greedy policy was optimal after the "
                    f"last {run} in a row, --until-converged needs {patience}; run it again to continue")
    finally:
        s.close()


@app.command("fly-policy")
@handle_errors
def fly_policy_cmd(
    name: str = typer.Argument(..., help="Session name."),
    frm: Optional[str] = typer.Option(None, "--from", help="Start cell X,Y \\[default: the session's start]."),
    backend: Optional[str] = BackendOption,
    connect: Optional[str] = ConnectOption,
    no_land: bool = NoLandOption,
    sim_speed: Optional[float] = SimSpeedOption,
    heartbeat_timeout: Optional[float] = HeartbeatTimeoutOption,
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Fly the greedy policy to the goal: no learning, no exploration. Refuses a policy that loops."""
    from .training import TrainingInterrupted, fly_policy

    s = _open_train(name, sessions_dir)  # the lock: never fly while another trains
    try:
        start = cell_option(frm, "--from") or s.grid.start
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout)
        info = [] if json_out else None
        mapping = _unconfirmed_mapping(s, backend)
        if mapping:
            if json_out:
                info.append(mapping)
            else:
                err_console.print(mapping, markup=False, highlight=False, soft_wrap=True)
        live = view = None
        if console.is_terminal and not json_out:
            from rich.live import Live

            from .render import FlightView

            view = FlightView(s, be, [start], [])
            live = Live(view, console=console.real(), refresh_per_second=8, transient=True)

        def on_event(kind, data):
            if kind == "info":
                if json_out:
                    info.append(data["text"])
                elif live is not None:
                    view.last_info = data["text"]
                    live.console.print(data["text"], style="dim", markup=False, highlight=False)
                else:
                    err_console.print(data["text"], markup=False, highlight=False)
            elif kind == "plan" and view is not None:
                view.cells, view.actions = list(data["cells"]), list(data["actions"])
                live.start()  # drawn from here to landing; the final grid below replaces it
            elif kind == "policy_step" and view is not None:
                view.on_policy_step(data)

        try:
            try:
                flight = fly_policy(s, be, start, on_event=on_event, land=not no_land)
            finally:
                if live is not None:
                    live.stop()
        except TrainingInterrupted as exc:
            raise fail(str(exc), 130 if exc.reason == "interrupted" else 1) from None
        steps = len(flight.actions)
        shortest = s.grid.shortest_path_steps(start)
        if json_out:
            print_json({"from": list(start), "path": [list(c) for c in flight.cells],
                        "actions": [ACTION_NAMES[a] for a in flight.actions], "steps": steps,
                        "shortest_path_steps": shortest, "optimal": steps == shortest,
                        "flight_times_s": [round(t, 3) for t in flight.flight_times_s],
                        "total_flight_time_s": round(sum(flight.flight_times_s), 3), "messages": info})
            return
        from .render import grid_view

        console.print(grid_view(s.grid, uav=flight.cells[-1], path=flight.cells))
        console.print(" → ".join(format_cell(c) for c in flight.cells))
        console.print(f"{steps} steps (shortest {shortest}){' — optimal' if steps == shortest else ''}, "
                      f"{sum(flight.flight_times_s):.1f} s of flight")
    finally:
        s.close()


@app.command("list")
@handle_errors
def list_cmd(json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """The sessions under the sessions root: episodes, steps, converged, backend, last trained."""
    from dataclasses import asdict

    from .manage import summarize_sessions

    rows = summarize_sessions(sessions_root(sessions_dir))
    if json_out:
        print_json({"sessions": [asdict(r) for r in rows]})
        return
    if not rows:
        err_console.print(f"no sessions in {sessions_root(sessions_dir)} (create one with: uavq init NAME)",
                          markup=False, soft_wrap=True)
        return
    table = [("name", "episodes", "steps", "converged", "backend", "last trained")]
    for r in rows:
        if r.problem:
            table.append((r.name, "-", "-", "-", "-", f"DAMAGED: {r.problem}"))
            continue
        conv = "?" if r.converged is None else ("yes" if r.converged else "no")
        last = r.last_trained.replace("T", " ").replace("+00:00", " UTC") if r.last_trained else "never"
        table.append((r.name, str(r.episodes), str(r.steps), conv, r.backend, last))
    widths = [max(len(row[i]) for row in table) for i in range(5)]
    sys.stdout.write("".join("  ".join(f"{c:<{w}}" if i == 0 or i > 2 else f"{c:>{w}}"
                                       for i, (c, w) in enumerate(zip(row[:5], widths))) + f"  {row[5]}\n"
                             for row in table))


def _register_optional() -> None:
    """Commands from other modules (plots and analysis; the drone's preflight) register themselves."""
    for mod in ("cli_analysis", "cli_drone", "cli_integrity", "cli_manage"):
        try:
            module = __import__(f"{__package__}.{mod}", fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name == f"{__package__}.{mod}":
                continue
            raise
        module.register(app)


_register_optional()


def main() -> None:
    """The console script: like ``app()``, but a usage error (a missing argument, a value out of range,
    an unknown option) is one line too, like every other error."""
    from .cli_drone import bare_wait_default

    try:
        code = app(args=bare_wait_default(sys.argv[1:]), standalone_mode=False)
    except Exception as exc:  # click's UsageError/ClickException, duck-typed: typer vendors click
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        ctx = getattr(exc, "ctx", None)
        where = f" (see: {ctx.command_path} --help)" if ctx is not None else ""
        err_console.print(f"[bold red]error:[/] {exc.format_message()}{where}", markup=True, highlight=False,
                          soft_wrap=True)
        sys.exit(exc.exit_code)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
