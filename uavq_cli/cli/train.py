"""Making a session and flying it: ``uavq init``, ``uavq train-episode``, ``uavq fly-policy``.

Each command parses its options, builds or opens the session, calls one core function (create_session,
train, fly_policy) and renders what it returns; progress reaches the live views through a ``TrainingCallback``.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import List, Optional

import typer

from ..config import (DEFAULT_EPSILON, DEFAULT_PATIENCE, DEFAULT_TAU_S, PAPER_KD, PAPER_KI, PAPER_KP,
                      PAPER_RADIUS_M)
from ..errors import InvalidConfig
from ..grid import GREEDY_CHECK_MAX_CELLS, SMALL_ROOM_MAX_CELLS, format_cell
from ..records import StopReason
from .common import (EXTNAV_HELP, PLANNING_HELP, PLANNING_STEPS_HELP, JsonOption, SessionsDirOption, cell_option,
                     StderrFailed, console, err_line, extnav_settings, fail, room_option, handle_errors, open_train,
                     no_control_echo, pair_option, planning_section, print_json, sessions_root)
from .text import (episode_line, epsilon_text, levels_text, planning_text, plural, proof_text, size_text,
                   warm_start_text)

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


# init's option groups in its --help (also used by `uavq set` for the drone settings)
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
    start: Optional[str] = typer.Option(None, "--start", help="Start cell X,Y (1-based; X,Y,Z with levels) \\[default: 1,1].", rich_help_panel=PANEL_GRID),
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
    gps_origin: Optional[str] = typer.Option(None, "--gps-origin", help=EXTNAV_HELP["--gps-origin"], rich_help_panel=PANEL_DRONE),
    mocap: Optional[str] = typer.Option(None, "--mocap", help=EXTNAV_HELP["--mocap"], rich_help_panel=PANEL_DRONE),
    mocap_body: Optional[str] = typer.Option(None, "--mocap-body", help=EXTNAV_HELP["--mocap-body"], rich_help_panel=PANEL_DRONE),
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
    data = {
        "grid": {"width": w, "height": h, "start": cell_option(start, "--start", dims) or (1,) * dims,
                 "goal": cell_option(goal, "--goal", dims) or ((w, h) if levels is None else (w, h, levels)),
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
        "mavlink": {"connect": connect},
        "planning": planning_section(planning, planning_steps),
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
    data["mavlink"].update(extnav_settings(gps_origin, mocap, mocap_body, mocap_frame, mocap_timeout,
                                           mocap_min_rate, mocap_jump))
    if connect:
        from ..config import check_mavlink_url

        check_mavlink_url(connect)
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
    if json_out:
        print_json({"session": name, "path": str(path), "config": cfg.model_dump(mode="json")})
        return
    g, l, c = cfg.grid, cfg.learning, cfg.controller
    console.print(f"created session [bold]{name}[/] in {path}")
    console.print(f"  grid {size_text(g)}, start {format_cell(g.start)}, goal {format_cell(g.goal)}"
                  + (f", obstacles {' '.join(format_cell(o) for o in g.obstacles)}" if g.obstacles else ""))
    if g.levels is not None:
        console.print(f"  {levels_text(g)}", highlight=False)
    console.print(f"  α={l.alpha:g} γ={l.gamma:g} ε={epsilon_text(l.epsilon, l.epsilon_decay, l.epsilon_min)} seed={l.seed}   "
                  f"PID Kp={c.kp:g} Ki={c.ki:g} Kd={c.kd:g} d={c.radius_m:g} m   backend {cfg.backend}")
    if cfg.planning.mode != "none":
        console.print(f"  planning {planning_text(cfg.planning.mode, cfg.planning.steps)}")
    if cfg.warm_start is not None:
        console.print(f"  warm start {warm_start_text(cfg.warm_start.model_dump())}")
    console.print(f"next: uavq train-episode {name}")


# what to do before training on, by why it stopped (the others need no advice: the message says it)
_NEXT_STEP = {StopReason.LOW_BATTERY: "swap the battery", StopReason.FENCE: "check the vehicle and the fence",
              StopReason.INTERRUPTED: "when ready",
              StopReason.TAKEN_OVER: "once the pilot or the failsafe has landed it",
              StopReason.POSITION_LOST: "check the position source (with mocap: uavq mocap NAME)"}


def _exit_code(exc) -> int:
    return 130 if exc.reason is StopReason.INTERRUPTED else 1


def _unsafe(exc) -> str:
    """The error line's last words when the failed move could not leave the vehicle safe (landed and
    disarmed, or hovering under uavq): said last, so it is the part read."""
    if exc.safe:
        return ""
    return (" — THE VEHICLE IS NOT CONFIRMED SAFE: watch it, and take over with the RC transmitter or a "
            "ground station if it is still flying")


def _check_run_options(backend: Optional[str], connect: Optional[str], sim_speed: Optional[float],
                       heartbeat_timeout: Optional[float]) -> None:
    """The options of a flight that need no session, refused before the session is opened for training:
    that takes its lock (creating ``lock`` if it is missing), and a refused command changes nothing on disk."""
    from ..backend import check_backend_options
    from ..config import SessionConfig, with_heartbeat_timeout

    check_backend_options(backend, connect, sim_speed)
    if heartbeat_timeout is not None:
        with_heartbeat_timeout(SessionConfig(), heartbeat_timeout)  # its bounds are the model's


# A journal up to this size has every line's CRC checked before training resumes on it: 0.2 s for the
# 81 MB of a 100,000-step 10x10 session on a loaded 2-core machine (the load itself reads only the tail
# after the snapshot, so damage before it would otherwise go unseen until `uavq check`).
VERIFY_HISTORY_MAX_BYTES = 128 * 1024 * 1024


def _verify_history(s, name: str) -> None:
    """Refuse to train on a session whose committed journal fails its CRC chain anywhere (one line pointing
    at ``uavq check``); a journal above VERIFY_HISTORY_MAX_BYTES is left to ``uavq check``."""
    from ..errors import SessionCorrupt

    if s.journal_offset > VERIFY_HISTORY_MAX_BYTES:
        return
    try:
        s.verify_committed_journal()
    except SessionCorrupt as exc:
        raise SessionCorrupt(f"{exc}; not training on it — uavq check {name} reports every damaged file") from None


def _backend_for(s, backend: Optional[str], connect: Optional[str], sim_speed: Optional[float] = None,
                 heartbeat_timeout: Optional[float] = None):
    from ..backend import make_backend
    from ..config import with_heartbeat_timeout

    return make_backend(with_heartbeat_timeout(s.config, heartbeat_timeout), backend, connect, sim_speed)


# bounds on a run's counts, so a mistyped number is refused rather than training for ever: a step costs ~2 ms
# on the simulator (an fsync), so a million episodes is hours of training and 10**8 steps days (and ~30 GB of
# journal)
MAX_EPISODES = 1_000_000
MAX_STEPS = 100_000_000

BackendOption = typer.Option(None, "--backend", help="Override the session's backend: sim or mavlink.")
ConnectOption = typer.Option(None, "--connect", help="Override the session's MAVLink URL.")
NoLandOption = typer.Option(False, "--no-land", help="MAVLink: stay hovering at the end instead of landing.")
HeartbeatTimeoutOption = typer.Option(
    None, "--heartbeat-timeout", help="MAVLink: how long to wait for the autopilot's first HEARTBEAT, s "
                                      "\\[default: the session's, 10 unless set].")
SimSpeedOption = typer.Option(None, "--sim-speed",
                              help="Simulator: fly at this many times real time, to watch it (1 = real time) "
                                   "\\[default: as fast as possible].")


@handle_errors
def train_episode(
    name: str = typer.Argument(..., help="Session name."),
    episodes: Optional[int] = typer.Option(None, "--episodes", "-n", min=1, max=MAX_EPISODES,
                                           help="Episodes to finish (the one in progress counts) \\[default: 1; "
                                                "with --until-converged: at most 1000]."),
    until_converged: bool = typer.Option(False, "--until-converged",
                                         help="Keep training until the greedy policy has been optimal after "
                                              "each of the last --patience episodes, or, with planning, until the "
                                              "flown moves prove it optimal (whichever comes first)."),
    patience: int = typer.Option(DEFAULT_PATIENCE, "--patience", min=1, max=MAX_EPISODES,
                                 help="Episodes in a row for --until-converged."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, max=MAX_STEPS,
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
    from ..training import CallbackList, TrainingCallback, TrainingInterrupted, converged_for, train

    if episodes is None:
        episodes = 1000 if until_converged else 1
    patience_rule = converged_for(patience) if until_converged else None
    _check_run_options(backend, connect, sim_speed, heartbeat_timeout)
    s = open_train(name, sessions_dir)
    try:
        _verify_history(s, name)
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout)
        live_ok = console.is_terminal and not quiet and not json_out
        start_ep, start_k = s.episode, s.k
        lines = [] if json_out else None

        def say(text: str) -> None:
            if json_out:
                lines.append(text)
            else:
                err_line(text)

        from ..drone.room import unconfirmed_mapping_warning

        mapping = unconfirmed_mapping_warning(s.name, s.config, backend)
        if mapping:
            say(mapping)

        view = None
        if live_ok:
            from rich.live import Live

            from .render import TrainingView

            view = TrainingView(s, be, patience if until_converged else None)

            class Shown(TrainingCallback):
                def on_move(self, session, move):
                    view.on_move(move)

                def on_step(self, session, record):
                    view.on_step(record)

                def on_info(self, text):
                    view.last_info = text
                    live.console.print(text, style="dim", markup=False, highlight=False)

                def on_episode(self, session, summary):  # the same verdict line as --quiet, above the panel
                    live.console.print(episode_line(summary), markup=False, highlight=False)

            live = Live(view, console=console.real(), refresh_per_second=8, transient=False)
        else:
            class Shown(TrainingCallback):
                def on_info(self, text):
                    say(text)

                def on_episode(self, session, summary):
                    if not json_out:
                        console.print(episode_line(summary), highlight=False, markup=False)

        callback = CallbackList(Shown(), patience_rule)
        if start_k and not json_out:
            say(f"resuming episode {start_ep} at step {start_k} from cell {format_cell(s.cell)}")
        elif (not until_converged and s.episodes and s.grid.n_cells <= GREEDY_CHECK_MAX_CELLS
              and s.greedy_optimal_now()):
            from ..qlearning import epsilon_at

            lv = s.config.learning
            eps = epsilon_at(lv.epsilon, lv.epsilon_decay, lv.epsilon_min, s.episode)
            say(f"note: the greedy policy is already optimal; this episode still explores (ε={eps:.3g}) and keeps "
                f"learning — uavq fly-policy {name} flies the greedy policy without exploring")
        try:
            with be:  # closed (a vehicle still flying landed) before any error line is printed
                if live_ok:
                    with no_control_echo():
                        try:
                            live.start()
                            result = train(s, be, episodes=episodes, max_steps=max_steps, callback=callback,
                                           land=not no_land, stop_on_proof=until_converged)
                        except BaseException:
                            live.transient = True  # Ctrl-C or a failure: the panel goes, the error line stays
                            raise
                        finally:
                            live.stop()
                else:
                    result = train(s, be, episodes=episodes, max_steps=max_steps, callback=callback,
                                   land=not no_land, stop_on_proof=until_converged)
        except TrainingInterrupted as exc:
            where = (f"episode {s.episode}, step {s.k}, cell {format_cell(s.cell)}")
            what = _NEXT_STEP.get(exc.reason, "").replace("NAME", name) or None
            hint = ""
            if what:
                hint = (f"; {what}, then run: uavq train-episode {name} (it takes off, flies back to the cell "
                        f"and continues the episode)" if s.config.backend == "mavlink" or backend == "mavlink"
                        else f"; {what}, then run: uavq train-episode {name} to continue the episode")
            raise fail(f"{exc} — session saved at {where}{hint}{_unsafe(exc)}", _exit_code(exc)) from None
        if json_out:
            from ..summary import status_data

            d = status_data(s)
            d.update({"steps_this_run": result.steps, "episodes_finished_this_run": result.episodes_finished,
                      "stopped": result.stopped, "messages": lines})
            print_json(d)
            return
        if result.stopped == "max_steps":
            console.print(f"stopped after {result.steps} steps (--max-steps); episode {s.episode} is at step {s.k}, "
                          f"cell {format_cell(s.cell)}: the next train-episode continues it")
        elif result.stopped == "proved":
            p = s.proof()
            where = ("" if s.k == 0 else f"; episode {s.episode} stopped at step {s.k}, cell {format_cell(s.cell)} "
                     f"(the next train-episode continues it)")
            console.print(f"{proof_text(p)}; {plural(result.steps, 'step')} flown in this run, "
                          f"{plural(len(s.episodes), 'episode')} done{where}")
        elif result.stopped == "converged":
            first, conv_at = s.convergence()
            console.print(f"converged: the greedy policy has been optimal since episode {conv_at} "
                          f"({patience} episodes in a row); {result.steps} steps flown in this run, "
                          f"{plural(len(s.episodes), 'episode')} done")
        else:
            conv = s.greedy_optimal_now()
            console.print(f"{plural(result.steps, 'step')} flown; {plural(len(s.episodes), 'episode')} done; "
                          f"greedy policy {'optimal' if conv else 'not optimal yet'}")
            if until_converged:
                from ..summary import optimal_streak

                run = optimal_streak(s.episodes)
                say(f"note: not converged within {plural(episodes, 'episode')}: the greedy policy was optimal after "
                    f"the last {run} in a row, --until-converged needs {patience}; run it again to continue")
    except StderrFailed as exc:  # a progress line could not be written: stopped, saying what is committed
        raise exc.with_committed(f"{plural(s.total_steps, 'step')} committed, the session is consistent; send "
                                 f"stderr somewhere it can be written and run train-episode again") from None
    finally:
        s.close()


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
    from ..training import TrainingCallback, TrainingInterrupted, fly_policy

    _check_run_options(backend, connect, sim_speed, heartbeat_timeout)
    s = open_train(name, sessions_dir)  # the lock: never fly while another trains
    try:
        start = cell_option(frm, "--from", s.grid.dims) or s.grid.start
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout)
        info = [] if json_out else None
        from ..drone.room import unconfirmed_mapping_warning

        mapping = unconfirmed_mapping_warning(s.name, s.config, backend)
        if mapping:
            if json_out:
                info.append(mapping)
            else:
                err_line(mapping)
        live = view = None
        if console.is_terminal and not json_out:
            from rich.live import Live

            from .render import FlightView

            view = FlightView(s, be, [start], [])
            live = Live(view, console=console.real(), refresh_per_second=8, transient=True)

        class Shown(TrainingCallback):
            def on_info(self, text):
                if json_out:
                    info.append(text)
                elif live is not None:
                    view.last_info = text
                    live.console.print(text, style="dim", markup=False, highlight=False)
                else:
                    err_line(text)

            def on_plan(self, cells, actions):
                if view is not None:
                    view.cells, view.actions = list(cells), list(actions)
                    live.start()  # drawn from here to landing; the final grid below replaces it

            def on_policy_step(self, cell, action, flight_s):
                if view is not None:
                    view.on_policy_step(cell, action, flight_s)

        try:
            with be, no_control_echo() if live is not None else contextlib.nullcontext():
                try:
                    flight = fly_policy(s, be, start, callback=Shown(), land=not no_land)
                finally:
                    if live is not None:
                        live.stop()
        except TrainingInterrupted as exc:
            raise fail(f"{exc}{_unsafe(exc)}", _exit_code(exc)) from None
        from ..summary import policy_flight_data

        d = policy_flight_data(s.grid, start, flight)
        if json_out:
            print_json({**d, "messages": info})
            return
        from .render import grid_view

        console.print(grid_view(s.grid, uav=flight.cells[-1], path=flight.cells))
        console.print(" → ".join(format_cell(c) for c in flight.cells))
        console.print(f"{d['steps']} steps (shortest {d['shortest_path_steps']})"
                      f"{' — optimal' if d['optimal'] else ''}, {sum(flight.flight_times_s):.1f} s of flight")
    except StderrFailed as exc:
        raise exc.with_committed("fly-policy writes nothing, the session is as it was; send stderr somewhere it can "
                                 "be written and run fly-policy again") from None
    finally:
        s.close()


def register(app: typer.Typer) -> None:
    """Add ``init``, ``train-episode`` and ``fly-policy`` to ``app``."""
    app.command()(init)
    app.command("train-episode")(train_episode)
    app.command("fly-policy")(fly_policy_cmd)
