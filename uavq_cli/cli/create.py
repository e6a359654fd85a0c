"""Making a session: ``uavq init``.

It parses its options into a config (a validation error names the option the user typed), creates the
session with one core call (create_session; with ``--from-session``, warm-started by uavq_cli.warmstart)
and says what it made.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ..config import DEFAULT_EPSILON, DEFAULT_MAX_ACCEL_MPS2, DEFAULT_TAU_S, PAPER_KD, PAPER_KI, PAPER_KP, PAPER_RADIUS_M
from ..errors import InvalidConfig
from ..grid import SMALL_ROOM_MAX_CELLS, format_cell
from .common import (EXTNAV_HELP, MAX_ACCEL_HELP, MOVE_HELP, PLANNING_HELP, PLANNING_STEPS_HELP, TEAM_RULE_HELP, JsonOption,
                     SessionsDirOption, cell_option, check_team_rule,
                     console, extnav_settings, room_option, handle_errors, pair_option, planning_section,
                     print_json, sessions_root)
from .text import epsilon_text, levels_text, planning_text, size_text, warm_start_text

# CLI option → config field, so a validation error names the option the user typed
OPTION_OF_FIELD = {
    "grid.width": "--grid", "grid.height": "--grid", "grid.start": "--start", "grid.goal": "--goal",
    "grid.obstacles": "--obstacle", "grid.cell_size_m": "--cell-size", "grid.altitude_m": "--altitude",
    "grid.levels": "--grid", "grid.level_spacing_m": "--level-spacing", "grid.floor_m": "--floor",
    "grid.ceiling_m": "--ceiling",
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
    "flight.move": "--move", "flight.max_accel_mps2": "--max-accel",
    "mavlink.connects": "--connect", "mavlink.mocap_bodies": "--mocap-body",
    "mavlink.system_id": "--sysid", "mavlink.system_ids": "--sysid",
    "team": "--start", "team.vehicles": "--vehicles", "team.separation": "--separation", "team.starts": "--start",
}


def _build_config(data: dict):
    from pydantic import ValidationError

    from ..config import SessionConfig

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


# init's option groups in its --help
PANEL_GRID = "Grid"
PANEL_LEARNING = "Learning"
PANEL_CONTROLLER = "Controller (PID)"
PANEL_SIM = "Simulator"
PANEL_DRONE = "Drone (MAVLink)"
PANEL_PLANNING = "Planning (beyond the paper)"


@handle_errors
def init(
    name: str = typer.Argument(..., help="Session name (a folder under the sessions root)."),
    grid: str = typer.Option("5x5", "--grid", help="Grid size WIDTHxHEIGHT in cells, or WIDTHxHEIGHTxLEVELS for a room with altitude levels (Up and Down join the actions).", rich_help_panel=PANEL_GRID),
    start: List[str] = typer.Option([], "--start", help="Start cell X,Y (1-based; X,Y,Z with levels) \\[default: 1,1]; with --vehicles, one per vehicle in order \\[default: free cells spread over the room].", rich_help_panel=PANEL_GRID),
    vehicles: int = typer.Option(1, "--vehicles", min=1, max=16, help="A team: vehicles sharing one Q-table and model, each its own episode from its own start (docs/teams.md); on MAVLink one --connect per vehicle.", rich_help_panel=PANEL_GRID),
    separation: int = typer.Option(1, "--separation", min=1, max=100, help="A team: cells any two vehicles hold stay at least K apart (Chebyshev; 1: never the same cell).", rich_help_panel=PANEL_GRID),
    team_rule: Optional[str] = typer.Option(None, "--team-rule", help=TEAM_RULE_HELP, rich_help_panel=PANEL_GRID),
    goal: Optional[str] = typer.Option(None, "--goal", help="Goal cell X,Y \\[default: the far corner]; X,Y,Z with levels.", rich_help_panel=PANEL_GRID),
    obstacle: List[str] = typer.Option([], "--obstacle", help="An obstacle cell X,Y (X,Y,Z with levels); repeat for more.", rich_help_panel=PANEL_GRID),
    cell_size: float = typer.Option(1.0, "--cell-size", help="Distance between cell centres, m.", rich_help_panel=PANEL_GRID),
    altitude: float = typer.Option(1.0, "--altitude", help="Flight altitude (with levels: the lowest level's), m.", rich_help_panel=PANEL_GRID),
    level_spacing: Optional[float] = typer.Option(None, "--level-spacing", help="With levels: height between neighbouring levels, m; above twice the arrival radius \\[default: 1].", rich_help_panel=PANEL_GRID),
    floor: Optional[float] = typer.Option(None, "--floor", help="With levels: the safe floor height no level may be below (the altitude fence's bottom), m \\[default: 0.5].", rich_help_panel=PANEL_GRID),
    ceiling: Optional[float] = typer.Option(None, "--ceiling", help="With levels: the room's ceiling; the top level plus the fence margin stays below it, m \\[default: 3.5].", rich_help_panel=PANEL_GRID),
    alpha: float = typer.Option(0.1, "--alpha", help="Learning rate α in (0, 1].", rich_help_panel=PANEL_LEARNING),
    gamma: float = typer.Option(0.9, "--gamma", help="Discount factor γ in [0, 1].", rich_help_panel=PANEL_LEARNING),
    epsilon: Optional[float] = typer.Option(None, "--epsilon", help="Exploration ε in [0, 1] \\[default: 0.5, see docs/epsilon.md].", rich_help_panel=PANEL_LEARNING),
    epsilon_decay: float = typer.Option(1.0, "--epsilon-decay", help="Beyond the paper: ε of episode e is ε·decay^(e−1), in (0, 1] \\[default: 1, constant as in the paper].", show_default=False, rich_help_panel=PANEL_LEARNING),
    epsilon_min: float = typer.Option(0.0, "--epsilon-min", help="Beyond the paper: floor of a decaying ε, in [0, ε].", rich_help_panel=PANEL_LEARNING),
    seed: int = typer.Option(0, "--seed", help="Seed of the session's random generator, 0 to 2**63−1.", rich_help_panel=PANEL_LEARNING),
    goal_reward: float = typer.Option(100.0, "--goal-reward", help="Reward for reaching the goal, within ±1e9.", rich_help_panel=PANEL_LEARNING),
    step_reward: float = typer.Option(-1.0, "--step-reward", help="Reward for every other step, within ±1e9.", rich_help_panel=PANEL_LEARNING),
    kp: float = typer.Option(PAPER_KP, "--kp", help="PID proportional gain.", rich_help_panel=PANEL_CONTROLLER),
    ki: float = typer.Option(PAPER_KI, "--ki", help="PID integral gain.", rich_help_panel=PANEL_CONTROLLER),
    kd: float = typer.Option(PAPER_KD, "--kd", help="PID derivative gain.", rich_help_panel=PANEL_CONTROLLER),
    radius: float = typer.Option(PAPER_RADIUS_M, "--radius", help="Arrival radius d, m: below half the cell size (and half the level spacing).", rich_help_panel=PANEL_CONTROLLER),
    dwell: float = typer.Option(0.2, "--dwell", help="Time to stay inside the radius before a move counts, s.", rich_help_panel=PANEL_CONTROLLER),
    max_speed: float = typer.Option(1.0, "--max-speed", help="Speed command clamp, m/s.", rich_help_panel=PANEL_CONTROLLER),
    rate: float = typer.Option(20.0, "--rate", help="Control loop rate, Hz.", rich_help_panel=PANEL_CONTROLLER),
    move_timeout: float = typer.Option(30.0, "--move-timeout", help="A move not arrived by then fails, s.", rich_help_panel=PANEL_CONTROLLER),
    move: str = typer.Option("pid", "--move", help=MOVE_HELP, rich_help_panel=PANEL_CONTROLLER),
    max_accel: float = typer.Option(DEFAULT_MAX_ACCEL_MPS2, "--max-accel", help=MAX_ACCEL_HELP, rich_help_panel=PANEL_CONTROLLER),
    tau: float = typer.Option(DEFAULT_TAU_S, "--tau", help="Simulator: velocity lag time constant, s.", rich_help_panel=PANEL_SIM),
    wind: Optional[str] = typer.Option(None, "--wind", help="Simulator: steady wind X,Y in m/s.", rich_help_panel=PANEL_SIM),
    gust: float = typer.Option(0.0, "--gust", help="Simulator: gust std, m/s (seeded).", rich_help_panel=PANEL_SIM),
    noise: float = typer.Option(0.0, "--noise", help="Simulator: position noise std, m (seeded).", rich_help_panel=PANEL_SIM),
    yaw: float = typer.Option(0.0, "--yaw", help="Simulator: body heading from the grid's x axis, deg.", rich_help_panel=PANEL_SIM),
    backend: str = typer.Option("sim", "--backend", help="Where moves are flown: sim or mavlink.", rich_help_panel=PANEL_DRONE),
    connect: List[str] = typer.Option([], "--connect", help="MAVLink URL for --backend mavlink; with --vehicles, one per vehicle in order.", rich_help_panel=PANEL_DRONE),
    sysid: List[int] = typer.Option([], "--sysid", metavar="N", help="MAVLink: the autopilot's system id, 1 to 255: only its HEARTBEAT is taken (a router or one radio carrying several vehicles); with --vehicles, one per vehicle in order, and vehicles with distinct ids may share one TCP --connect URL (docs/teams.md) \\[default: the first autopilot heard].", rich_help_panel=PANEL_DRONE),
    origin: Optional[str] = typer.Option(None, "--origin", help="MAVLink: local NED north,east of cell (1,1), m.", rich_help_panel=PANEL_DRONE),
    heading: Optional[float] = typer.Option(None, "--heading", help="MAVLink: heading of the grid's x axis, deg clockwise from north \\[default: 90, x points east].", rich_help_panel=PANEL_DRONE),
    heartbeat_timeout: Optional[float] = typer.Option(
        None, "--heartbeat-timeout", help="MAVLink: how long to wait for the autopilot's first HEARTBEAT, s "
                                          "\\[default: 10].", rich_help_panel=PANEL_DRONE),
    gps_origin: Optional[str] = typer.Option(None, "--gps-origin", help=EXTNAV_HELP["--gps-origin"], rich_help_panel=PANEL_DRONE),
    mocap: Optional[str] = typer.Option(None, "--mocap", help=EXTNAV_HELP["--mocap"], rich_help_panel=PANEL_DRONE),
    mocap_body: List[str] = typer.Option([], "--mocap-body", help=EXTNAV_HELP["--mocap-body"] + " With --vehicles, one per vehicle in order.", rich_help_panel=PANEL_DRONE),
    mocap_frame: Optional[str] = typer.Option(None, "--mocap-frame", help=EXTNAV_HELP["--mocap-frame"], rich_help_panel=PANEL_DRONE),
    mocap_timeout: Optional[float] = typer.Option(None, "--mocap-timeout", help=EXTNAV_HELP["--mocap-timeout"], rich_help_panel=PANEL_DRONE),
    mocap_min_rate: Optional[float] = typer.Option(None, "--mocap-min-rate", help=EXTNAV_HELP["--mocap-min-rate"], rich_help_panel=PANEL_DRONE),
    mocap_jump: Optional[float] = typer.Option(None, "--mocap-jump", help=EXTNAV_HELP["--mocap-jump"], rich_help_panel=PANEL_DRONE),
    planning: str = typer.Option("none", "--planning", help=PLANNING_HELP, rich_help_panel=PANEL_PLANNING),
    planning_steps: Optional[int] = typer.Option(None, "--planning-steps", help=PLANNING_STEPS_HELP, rich_help_panel=PANEL_PLANNING),
    from_session: Optional[str] = typer.Option(None, "--from-session", help="Warm start: begin from this session's learned Q-values and model of the room (typically one trained on the simulator); grid, start, goal, obstacles and rewards must match. Recorded and shown by status.", rich_help_panel=PANEL_PLANNING),
    force: bool = typer.Option(False, "--force", help="Replace an existing session of that name."),
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Create a training session (Q₀ = 0) with the paper's defaults unless told otherwise."""
    from ..session import create_session

    w, h, levels = room_option(grid)
    dims = 2 if levels is None else 3
    if levels is None and (level_spacing, floor, ceiling) != (None, None, None):
        opt = "--level-spacing" if level_spacing is not None else "--floor" if floor is not None else "--ceiling"
        raise InvalidConfig(f"{opt} is for a room with levels (--grid WIDTHxHEIGHTxLEVELS)")
    wind_xy = pair_option(wind, "--wind") or (0.0, 0.0)
    origin_ne = pair_option(origin, "--origin")
    if backend not in ("sim", "mavlink"):
        raise InvalidConfig(f"--backend {backend!r}: choose sim or mavlink")
    if backend == "mavlink" and not connect:
        raise InvalidConfig("--backend mavlink needs --connect URL (e.g. udpin:0.0.0.0:14550)")
    if len(connect) > 1 and len(connect) != vehicles or vehicles > 1 and backend == "mavlink" and len(connect) != vehicles:
        raise InvalidConfig(f"--connect given {len(connect)} times for {vehicles} vehicle{'s' if vehicles > 1 else ''}: "
                            f"give one MAVLink URL per vehicle, in order")
    if sysid and backend != "mavlink":
        raise InvalidConfig(f"--sysid {sysid[0]}: the simulator has no MAVLink system ids; fly the vehicle with "
                            f"--backend mavlink, or leave --sysid out")
    if sysid and len(sysid) != vehicles:
        raise InvalidConfig(f"--sysid given {len(sysid)} times for {vehicles} vehicle{'s' if vehicles > 1 else ''}: "
                            f"give one system id per vehicle, in order")
    bad = next((i for i in sysid if not 1 <= i <= 255), None)
    if bad is not None:
        raise InvalidConfig(f"--sysid {bad}: a MAVLink system id is 1 to 255")
    if len(mocap_body) > 1 and len(mocap_body) != vehicles:
        raise InvalidConfig(f"--mocap-body given {len(mocap_body)} times for {vehicles} vehicle"
                            f"{'s' if vehicles > 1 else ''}: give one rigid body per vehicle, in order")
    starts = [cell_option(c, "--start", dims) for c in start]
    if len(starts) > 1 and len(starts) != vehicles:
        raise InvalidConfig(f"--start given {len(starts)} times for {vehicles} vehicle{'s' if vehicles > 1 else ''}: "
                            f"give one per vehicle, or none")
    if vehicles == 1 and separation != 1:
        raise InvalidConfig("--separation is for a team (--vehicles N)")
    if vehicles == 1 and team_rule is not None:
        raise InvalidConfig("--team-rule is for a team (--vehicles N)")
    if vehicles > 1 and from_session is not None:
        raise InvalidConfig("--vehicles with --from-session: a team's warm start is not supported yet")
    data = {
        "grid": {"width": w, "height": h, "start": starts[0] if starts else (1,) * dims,
                 "goal": cell_option(goal, "--goal", dims) or (w, h, levels)[:dims],
                 "obstacles": [cell_option(o, "--obstacle", dims) for o in obstacle],
                 "cell_size_m": cell_size, "altitude_m": altitude},
        "rewards": {"goal": goal_reward, "step": step_reward},
        "learning": {"alpha": alpha, "gamma": gamma, "epsilon": DEFAULT_EPSILON if epsilon is None else epsilon,
                     "epsilon_decay": epsilon_decay, "epsilon_min": epsilon_min, "seed": seed},
        "controller": {"kp": kp, "ki": ki, "kd": kd, "radius_m": radius, "dwell_s": dwell,
                       "max_speed_mps": max_speed, "rate_hz": rate, "move_timeout_s": move_timeout},
        "sim": {"tau_s": tau, "wind_x_mps": wind_xy[0], "wind_y_mps": wind_xy[1], "gust_std_mps": gust,
                "noise_std_m": noise, "yaw_deg": yaw},
        "backend": backend,
        "mavlink": {"connect": connect[0] if connect else None},
        "planning": planning_section(planning, planning_steps),
        "flight": {"move": move, "max_accel_mps2": max_accel},
    }
    if levels is not None:
        data["grid"]["levels"] = levels
        for key, value in (("level_spacing_m", level_spacing), ("floor_m", floor), ("ceiling_m", ceiling)):
            if value is not None:
                data["grid"][key] = value
    if origin_ne is not None:
        data["mavlink"].update(origin_n_m=origin_ne[0], origin_e_m=origin_ne[1])
    if heading is not None:
        data["mavlink"]["heading_deg"] = heading
    if heartbeat_timeout is not None:
        data["mavlink"]["heartbeat_timeout_s"] = heartbeat_timeout
    data["mavlink"].update(extnav_settings(gps_origin, mocap, mocap_body[0] if mocap_body else None, mocap_frame,
                                           mocap_timeout, mocap_min_rate, mocap_jump))
    if len(connect) > 1:  # a team: vehicles 2 to N's
        data["mavlink"]["connects"] = connect[1:]
    if len(mocap_body) > 1:
        data["mavlink"]["mocap_bodies"] = mocap_body[1:]
    if sysid:  # absent unless given: a session without --sysid keeps its config.json byte for byte
        data["mavlink"]["system_id"] = sysid[0]
        if len(sysid) > 1:
            data["mavlink"]["system_ids"] = sysid[1:]
    if connect:
        from ..config import check_mavlink_url

        for url in connect:
            check_mavlink_url(url)
    if vehicles > 1:
        data["team"] = {"vehicles": vehicles, "separation": separation, "starts": [list(c) for c in starts[1:]],
                        "rule": check_team_rule(team_rule)}
        if len(starts) < vehicles:  # spread over the room from vehicle 1's start
            from ..team import spread_starts

            try:
                alone = {k: v for k, v in data["mavlink"].items()
                         if k not in ("connects", "mocap_bodies", "mocap", "system_id", "system_ids")}
                room = _build_config({**data, "team": {}, "mavlink": alone}).grid
                spread = spread_starts(room.to_grid(), room.start, vehicles, separation)
            except ValueError as exc:
                raise InvalidConfig(str(exc)) from None
            data["team"]["starts"] = [list(c) for c in spread[1:]]
    cfg = _build_config(data)
    if cfg.grid.obstacles and w * h * (levels or 1) > SMALL_ROOM_MAX_CELLS:  # the model checks small grids itself
        try:
            cfg.grid.to_grid().check_reachable()
        except ValueError as exc:
            raise InvalidConfig(str(exc)) from None
    root = sessions_root(sessions_dir)
    warm = None
    if from_session is not None:
        from ..config import WarmStart
        from ..warmstart import prepare

        warm = prepare(root, from_session, cfg, name)
        cfg = cfg.model_copy(update={"warm_start": WarmStart.model_validate(warm.provenance)})
    path = create_session(root, name, cfg, force=force, initial_q=None if warm is None else warm.q,
                          warm_transitions=None if warm is None else warm.transitions)
    from .common import outcome

    outcome(f"session {name} was created in {path}")
    if json_out:
        print_json({"session": name, "path": str(path), "config": cfg.model_dump(mode="json")})
        return
    g, l, c = cfg.grid, cfg.learning, cfg.controller
    console.print(f"created session [bold]{name}[/] in {path}")
    console.print(f"  grid {size_text(g)}, start {format_cell(g.start)}, goal {format_cell(g.goal)}"
                  + (f", obstacles {' '.join(format_cell(o) for o in g.obstacles)}" if g.obstacles else ""))
    if g.levels is not None:
        console.print(f"  {levels_text(g)}", highlight=False)
    if cfg.team.vehicles > 1:
        from ..team import vehicle_starts

        console.print(f"  a team of {cfg.team.vehicles} vehicles, starts "
                      f"{' '.join(format_cell(c) for c in vehicle_starts(cfg))}, separation {cfg.team.separation}, "
                      f"rule {cfg.team.rule}")
    console.print(f"  α={l.alpha:g} γ={l.gamma:g} ε={epsilon_text(l.epsilon, l.epsilon_decay, l.epsilon_min)} seed={l.seed}   "
                  f"PID Kp={c.kp:g} Ki={c.ki:g} Kd={c.kd:g} d={c.radius_m:g} m   backend {cfg.backend}")
    if cfg.planning.mode != "none":
        console.print(f"  planning {planning_text(cfg.planning.mode, cfg.planning.steps)}")
    if cfg.warm_start is not None:
        console.print(f"  warm start {warm_start_text(cfg.warm_start.model_dump())}")
    console.print(f"next: uavq train-episode {name}")


def register(app: typer.Typer) -> None:
    """Add ``init`` to ``app``."""
    app.command()(init)
