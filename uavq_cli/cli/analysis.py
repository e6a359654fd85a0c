"""The analysis commands: ``uavq plot``, ``uavq reproduce``, ``uavq tune``.

``app.py`` calls :func:`register` to add them to the app. Each command validates its options through the
same pydantic config models as ``uavq init``, calls one core function and renders the result; matplotlib
is imported only inside the commands that draw.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import List, Optional

import typer

from ..config import (DEFAULT_EPSILON, DEFAULT_MAX_ACCEL_MPS2, DEFAULT_PATIENCE, DEFAULT_TAU_S, MAX_SEED, PAPER_KD, PAPER_KI, PAPER_KP,
                      PAPER_RADIUS_M)
from ..errors import InvalidConfig
from ..grid import SMALL_ROOM_MAX_CELLS, format_cell
from .common import (MAX_ACCEL_HELP, PLANNING_HELP, PLANNING_STEPS_HELP, TEAM_RULE_HELP, JsonOption, SessionsDirOption,
                     cell_option, check_team_rule, console,
                     err_console, room_option, handle_errors, planning_section, print_json, sessions_root)
from .text import epsilon_text, planning_text, plural, size_text

PLANNING_OPTIONS = {"planning.mode": "--planning", "planning.steps": "--planning-steps", "planning": "--planning-steps",
                    "flight.move": "--move", "flight.max_accel_mps2": "--max-accel"}


def _reproduce_team(cfg, seed_range, vehicles: int, episodes: int, patience: int, json_out: bool, rule: str) -> None:
    from ..analysis.reproduce import run_team_seeds, summarize_team
    from .common import outcome

    try:
        rows = run_team_seeds(cfg, seed_range, vehicles, episodes, patience,
                              on_seed=_progress(not json_out), rule=rule)
    except ValueError as exc:  # no room for the team
        raise InvalidConfig(f"--vehicles: {exc}") from None
    summary = summarize_team(rows, vehicles, rule)
    outcome("no session was touched (each seed trained a throwaway session in a temporary folder, removed)")
    if json_out:
        print_json(summary)
        return
    def m(d):
        return "—" if d is None or d["median"] is None else f"{d['median']:g} (p10 {d['p10']:g}, p90 {d['p90']:g})"
    console.print(f"uavq reproduce --vehicles {vehicles} --team-rule {rule}: {plural(len(rows), 'seed')}, "
                  f"{size_text(cfg.grid)} grid; "
                  f"{summary['seeds_converged']} converged with {vehicles}, "
                  f"{summary['one_vehicle']['seeds_converged']} with one", highlight=False)
    console.print(f"  team, elapsed moves to stop (--until-converged): {m(summary['until_converged']['moves'])}",
                  highlight=False)
    console.print(f"  team, elapsed moves to proof: {m(summary['moves_to_proof'])}", highlight=False)
    console.print(f"  each vehicle's own moves: {m(summary['per_vehicle_moves'])}", highlight=False)
    console.print(f"  one vehicle, moves to stop: {m(summary['one_vehicle']['until_converged']['moves'])}",
                  highlight=False)
    if "elapsed_ratio_median" in summary:
        console.print(f"  the team's elapsed moves are {summary['elapsed_ratio_median']:.2f}× one vehicle's (medians)",
                      highlight=False)


def _reproduce_config(data: dict):
    """build_config, with a planning error naming the option (as init's errors do)."""
    from ..config import build_config

    try:
        return build_config(data)
    except InvalidConfig as exc:
        loc, sep, msg = str(exc).partition(": ")
        if sep and loc in PLANNING_OPTIONS:
            raise InvalidConfig(f"{PLANNING_OPTIONS[loc]}: {msg}") from None
        raise


def _progress(show: bool):
    """An ``on_seed`` callback writing ``seed i/N`` over itself on a terminal's stderr (None: no progress)."""
    if not show or not err_console.is_terminal:
        return None

    def on_seed(done: int, total: int) -> None:
        err_console.file.write(f"\rseed {done}/{total}" + ("\r\033[K" if done == total else ""))
        err_console.file.flush()
    return on_seed


MAX_SEED_CELLS = 4_000_000  # seeds × cells reproduce holds at once (×4 actions × 8 bytes = 128 MB)


def _fmt(v: Optional[float]) -> str:
    if v is None:
        return "—"
    return f"{v:.0f}" if float(v).is_integer() else f"{v:.1f}"


def _stat(p: dict) -> tuple[str, str]:
    """The median and the p10–p90 range as table cells; both ends of the range with the same decimals
    (``875.0–1164.1``, never ``875–1164.1``)."""
    lo, hi = p["p10"], p["p90"]
    if lo is None or hi is None or (float(lo).is_integer() and float(hi).is_integer()):
        return _fmt(p["median"]), f"{_fmt(lo)}–{_fmt(hi)}"
    return _fmt(p["median"]), f"{lo:.1f}–{hi:.1f}"


@handle_errors
def plot_cmd(
    name: str = typer.Argument(..., help="Session name."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the figures \\[default: the session's figures/]."),
    fmt: str = typer.Option("png", "--format", help="png, svg or pdf."),
    dpi: int = typer.Option(120, "--dpi", min=30, max=1200, help="Resolution of png figures, dots per inch."),
    sessions_dir: Optional[Path] = SessionsDirOption,
    json_out: bool = JsonOption,
) -> None:
    """Draw a session's figures (PNG, SVG or PDF): steps per episode, distance error, trajectory, state values.

    Writes steps_per_episode.png, distance_error.png (the flown moves' distance to their target cell), trajectory_last_episode.png, state_values.png (heat map with the greedy arrows and obstacles) and, once the greedy policy reaches the goal, trajectory_greedy_policy.png (that policy flown on the simulator; nothing is saved)."""
    from ..analysis.plots import FORMATS, NothingToPlot, plot_session
    from ..session import open_session

    if fmt not in FORMATS:
        raise InvalidConfig(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")

    session = open_session(sessions_root(sessions_dir), name)
    if not session.episodes and session.total_steps == 0:
        raise NothingToPlot(f"session '{name}' has no steps yet: train it first (uavq train-episode {name})")
    out_dir = Path(out) if out is not None else session.path / "figures"
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidConfig(f"--out: {out_dir} exists and is not a folder")
    notes: list[str] = []
    paths = plot_session(session, out_dir, on_info=notes.append, fmt=fmt, dpi=dpi)
    if json_out:
        print_json({"session": name, "files": [str(p) for p in paths], "notes": notes})
        return
    for note in notes:
        console.print(note)
    for p in paths:
        console.print(f"wrote {p}")


@handle_errors
def reproduce_cmd(
    seeds: int = typer.Option(1000, "--seeds", help="Number of seeds (runs) to train."),
    first_seed: int = typer.Option(0, "--first-seed", help="Seeds are first-seed, first-seed+1, ... (at most 2**63−1)."),
    episodes: int = typer.Option(100, "--episodes", help="Episodes per seed."),
    grid: str = typer.Option("5x5", "--grid", help="Grid size WxH, or WxHxL for a room with altitude levels."),
    start: Optional[str] = typer.Option(None, "--start", help="Start cell X,Y (X,Y,Z with levels) \\[default: 1,1; 1,1,1 with levels]."),
    goal: Optional[str] = typer.Option(None, "--goal", help="Goal cell X,Y (X,Y,Z with levels) \\[default: the far corner, as for init]."),
    obstacle: Optional[List[str]] = typer.Option(None, "--obstacle", help="Obstacle cell X,Y (X,Y,Z with levels; repeatable)."),
    alpha: float = typer.Option(0.1, "--alpha", help="Learning rate α in (0, 1]."),
    gamma: float = typer.Option(0.9, "--gamma", help="Discount factor γ in [0, 1]."),
    epsilon: float = typer.Option(DEFAULT_EPSILON, "--epsilon", help="Exploration probability ε in [0, 1]."),
    epsilon_decay: float = typer.Option(1.0, "--epsilon-decay", help="Beyond the paper: ε of episode e is ε·decay^(e−1), in (0, 1] \\[default: 1, constant].", show_default=False),
    epsilon_min: float = typer.Option(0.0, "--epsilon-min", help="Beyond the paper: floor of a decaying ε, in [0, ε]."),
    goal_reward: float = typer.Option(100.0, "--goal-reward", help="Reward for reaching the goal."),
    step_reward: float = typer.Option(-1.0, "--step-reward", help="Reward for every other step."),
    planning: str = typer.Option("none", "--planning", help=PLANNING_HELP),
    planning_steps: Optional[int] = typer.Option(None, "--planning-steps", help=PLANNING_STEPS_HELP),
    patience: int = typer.Option(DEFAULT_PATIENCE, "--patience", min=1, max=100_000,
                                 help="train-episode --until-converged's --patience, for the moves it would fly."),
    move: Optional[List[str]] = typer.Option(None, "--move", help="Also estimate the flight time and batteries "
                                             "to converge flown this way, pid or trajectory (repeat for both, side "
                                             "by side): each seed's moves times the simulator's mean move over a "
                                             "seeded walk of the room (docs/moves.md)."),
    max_accel: float = typer.Option(DEFAULT_MAX_ACCEL_MPS2, "--max-accel", help=MAX_ACCEL_HELP),
    png: Optional[Path] = typer.Option(None, "--png", help="Also draw a histogram of the convergence episodes here."),
    csv_out: Optional[Path] = typer.Option(None, "--csv", help="Also write one row per seed here (seed, first "
                                           "optimal and converged episode, steps; 0 = none)."),
    vehicles: int = typer.Option(1, "--vehicles", min=1, max=16, help="A team (docs/teams.md): per seed, N vehicles from starts spread over the room, and one vehicle beside them, each trained as a simulator session until --until-converged would stop: the team's elapsed moves (side by side counting once), every vehicle's own, and the ratio."),
    team_rule: Optional[str] = typer.Option(None, "--team-rule", help=TEAM_RULE_HELP),
    json_out: bool = JsonOption,
) -> None:
    """Run the paper's simulation experiment over many seeds and compare it with the paper's numbers.

    Vectorised across seeds, no flight: it makes exactly the decisions a simulator session with the same seed makes. With --planning the seeds run one after another (planning needs each seed's whole table), with a progress line on a terminal."""
    from ..analysis.reproduce import run_seeds, summarize

    if seeds < 1 or seeds > 1_000_000:
        raise InvalidConfig(f"--seeds: {seeds} is not between 1 and 1000000")
    if episodes < 1 or episodes > 100_000:
        raise InvalidConfig(f"--episodes: {episodes} is not between 1 and 100000")
    if first_seed < 0:
        raise InvalidConfig(f"--first-seed: {first_seed} is negative")
    if first_seed + seeds - 1 > MAX_SEED:
        raise InvalidConfig(f"--first-seed: {first_seed} + {seeds} seeds goes past the largest seed, 2**63−1 "
                            f"({MAX_SEED})")
    w, h, levels = room_option(grid)
    dims = 2 if levels is None else 3
    room = {"width": w, "height": h, "start": cell_option(start, "--start", dims) or (1,) * dims,
            "goal": cell_option(goal, "--goal", dims) or (w, h, levels)[:dims],
            "obstacles": [cell_option(o, "--obstacle", dims) for o in (obstacle or [])]}
    if levels is not None:  # nothing is flown: the levels' altitudes are not limited by any room's ceiling
        room.update(levels=levels, ceiling_m=1000.0)
    cells = w * h * (levels or 1)
    cfg = _reproduce_config({
        "grid": room,
        "learning": {"alpha": alpha, "gamma": gamma, "epsilon": epsilon, "epsilon_decay": epsilon_decay,
                     "epsilon_min": epsilon_min},
        "rewards": {"goal": goal_reward, "step": step_reward},
        "planning": planning_section(planning, planning_steps),
    })
    moves = list(dict.fromkeys(move or ()))
    flights = {m: _reproduce_config({"flight": {"move": m, "max_accel_mps2": max_accel}}).flight for m in moves}
    if cells > SMALL_ROOM_MAX_CELLS:
        raise InvalidConfig(f"--grid: {grid} has more than {SMALL_ROOM_MAX_CELLS} cells; reproduce keeps one table "
                            f"per seed")
    if seeds * cells > MAX_SEED_CELLS:
        raise InvalidConfig(f"--seeds {seeds} × {cells} cells is more than {MAX_SEED_CELLS:,} Q-table rows "
                            f"in memory at once; use fewer seeds (at most {MAX_SEED_CELLS // cells})")
    for opt, path in (("--png", png), ("--csv", csv_out)):
        if path is not None and path.exists() and path.is_dir():
            raise InvalidConfig(f"{opt}: {path} is a folder; give a file name")
    from .common import outcome

    if team_rule is not None and vehicles == 1:
        raise InvalidConfig("--team-rule is for a team (--vehicles N)")
    if vehicles > 1:
        if flights or png is not None or csv_out is not None or seeds > 1000 or levels is not None:
            raise InvalidConfig("--vehicles: a team's reproduce takes at most 1000 seeds, a flat room, and no --move, "
                                "--png or --csv yet")
        return _reproduce_team(cfg, seed_range=range(first_seed, first_seed + seeds), vehicles=vehicles,
                               episodes=episodes, patience=patience, json_out=json_out,
                               rule=check_team_rule(team_rule))
    outcome("no session was touched and no file written")
    t0 = time.perf_counter()
    kw = dict(episodes=episodes, alpha=alpha, gamma=gamma, epsilon=epsilon, goal_reward=goal_reward,
              step_reward=step_reward, epsilon_decay=epsilon_decay, epsilon_min=epsilon_min,
              planning=cfg.planning.mode, planning_steps=cfg.planning.steps, patience=patience)
    seed_range = range(first_seed, first_seed + seeds)
    if cfg.planning.mode == "none" and err_console.is_terminal and not json_out:  # never a blank screen
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(TextColumn("training {task.fields[seeds]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("episodes"), TimeRemainingColumn(), console=err_console.real(),
                      transient=True) as bar:
            task = bar.add_task("reproduce", total=seeds * episodes, seeds=plural(seeds, "seed"))
            runs = run_seeds(cfg.grid.to_grid(), seed_range, **kw,
                             on_progress=lambda done, total: bar.update(task, completed=done))
    else:  # with planning the seeds run one at a time: "seed i/N"
        runs = run_seeds(cfg.grid.to_grid(), seed_range, **kw,
                         on_seed=_progress(cfg.planning.mode != "none" and not json_out))
    elapsed = time.perf_counter() - t0
    move_times = None
    if flights:
        from ..backend import sim_levels_m
        from ..sim import sample_move_times

        move_times = {m: sample_move_times(cfg.grid.to_grid(), cfg.controller, cfg.sim, f, cfg.grid.cell_size_m,
                                           sim_levels_m(cfg)) for m, f in flights.items()}
    summary = summarize(runs, move_times)
    if csv_out is not None:
        import csv
        import io

        from ..analysis.reproduce import per_seed_columns, per_seed_rows
        from ..storage import atomic_write_bytes

        buf = io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        wr.writerow(per_seed_columns(runs))
        wr.writerows(per_seed_rows(runs))
        atomic_write_bytes(csv_out, buf.getvalue().encode())
        summary["csv"] = str(csv_out)
        outcome(f"no session was touched; {csv_out} was written")
    if png is not None:
        if png.exists() and png.is_dir():
            raise InvalidConfig(f"--png: {png} is a folder; give a .png file name")
        from ..analysis.plots import plot_convergence

        plot_convergence(runs.converged_at, runs.first_optimal, png)
        summary["png"] = str(png)
        outcome(f"no session was touched; {', '.join(summary[k] for k in ('csv', 'png') if k in summary)} written")
    if json_out:
        print_json(summary)
        return
    paper = summary["paper"]
    is_paper_setup = (w, h, cfg.grid.start, cfg.grid.goal, cfg.grid.obstacles) == (5, 5, (1, 1), (5, 5), ())
    pp = (lambda text: text) if is_paper_setup else (lambda text: f"{text} (5x5)")
    from rich.table import Table

    table = Table(title=f"uavq reproduce: {plural(seeds, 'seed')} × {plural(episodes, 'episode')}, "
                        f"{size_text(cfg.grid)} grid "
                        f"{format_cell(cfg.grid.start)} → {format_cell(cfg.grid.goal)}, "
                        f"α={alpha:g} γ={gamma:g} ε={epsilon_text(epsilon, epsilon_decay, epsilon_min)}"
                        + ("" if cfg.planning.mode == "none" else
                           f", planning {cfg.planning.mode} N={cfg.planning.steps}"))
    table.add_column("quantity")
    table.add_column("paper", justify="right")
    table.add_column("uavq median", justify="right")
    table.add_column("uavq p10–p90", justify="right")
    table.add_row("episodes to converge",
                  pp(f"{paper['episodes_to_converge_sim']} sim / {paper['episodes_to_converge_real']} real"),
                  *_stat(summary["episodes_to_converge"]))
    table.add_row("first optimal episode", "—", *_stat(summary["first_optimal_episode"]))
    table.add_row("optimal steps", pp(str(paper["optimal_steps"])),
                  str(summary["optimal_steps"]), "")
    table.add_row("first-episode steps", pp(f"{paper['first_episode_steps_real']} real"),
                  *_stat(summary["first_episode_steps"]))
    table.add_row("steps flown to converge", "not reported", *_stat(summary["real_steps_to_converge"]))
    table.add_row("steps/episode afterwards", pp(f"{paper['optimal_steps']} real"),
                  *_stat(summary["steps_per_episode_after_convergence"]))
    table.add_row("batteries to converge (110 moves each)", "—", *_stat(summary["batteries_to_converge"]))
    if "moves_to_proof" in summary:
        table.add_row(f"moves to proof ({summary['seeds_proved']} of {plural(seeds, 'seed')})", "—",
                      *_stat(summary["moves_to_proof"]))
    uc = summary["until_converged"]
    if cfg.planning.mode != "none":  # the paper's table stays as it was (the JSON has the numbers)
        table.add_row(
            f"moves until --until-converged stops ({uc['seeds_stopped']} of {plural(seeds, 'seed')})", "—",
            *_stat(uc["moves"]))
    for m, est in summary.get("flight", {}).items():
        if m == "battery_model":
            continue
        table.add_row(f"flight to converge, --move {m} (s; {est['move_s']['mean']:.2f} s a move)", "—",
                      *_stat(est["flight_s_to_converge"]))
        table.add_row(f"batteries to converge, --move {m} "
                      f"({summary['flight']['battery_model']['flight_s_per_battery']:g} s each)", "—",
                      *_stat(est["batteries_to_converge"]))
    console.print(table)
    if cfg.planning.mode != "none":
        console.print(f"planning: {planning_text(cfg.planning.mode, cfg.planning.steps)}; "
                      f"{summary['planning']['compute_ms_per_flown_step']:.3f} ms of compute per flown step")
    updates = summary["total_learning_steps"]
    console.print(f"{summary['seeds_converged']} of {plural(seeds, 'seed')} converged within "
                  f"{plural(episodes, 'episode')}; {updates:,} Q-update{'' if updates == 1 else 's'} in "
                  f"{elapsed:.2f} s")
    if png is not None:
        console.print(f"wrote {png}")
    if csv_out is not None:
        console.print(f"wrote {csv_out} ({plural(seeds, 'seed')})")


@handle_errors
def tune_cmd(
    kp: float = typer.Option(PAPER_KP, "--kp", help="Proportional gain, (m/s)/m."),
    ki: float = typer.Option(PAPER_KI, "--ki", help="Integral gain, (m/s)/(m·s)."),
    kd: float = typer.Option(PAPER_KD, "--kd", help="Derivative gain, (m/s)/(m/s)."),
    radius: float = typer.Option(PAPER_RADIUS_M, "--radius", help="Arrival radius d, m."),
    tau: float = typer.Option(DEFAULT_TAU_S, "--tau", help="Simulator velocity lag time constant, s."),
    cell_size: float = typer.Option(1.0, "--cell-size", help="Distance of the move (one cell), m."),
    duration: float = typer.Option(10.0, "--duration", help="How long to fly the step response, s."),
    out: Optional[Path] = typer.Option(None, "--out", help="PNG of both distance-error curves "
                                       "\\[default: tune.png in the sessions folder, not the working copy]."),
    no_png: bool = typer.Option(False, "--no-png", help="Do not write the PNG."),
    json_out: bool = JsonOption,
) -> None:
    """Fly one cell-to-cell move on the simulator, P-only beside the given gains: the step responses.

    Reports overshoot, the time to enter and to stay inside the radius d, and the steady-state error, and draws both distance-error curves in one PNG."""
    from ..config import build_config
    from ..analysis.tune import compare

    if not (0 < duration <= 600):
        raise InvalidConfig(f"--duration: {duration:g} s is not in (0, 600]")
    cfg = build_config({"controller": {"kp": kp, "ki": ki, "kd": kd, "radius_m": radius},
                        "sim": {"tau_s": tau}, "grid": {"cell_size_m": cell_size}})
    if out is None:  # beside the sessions (ignored by git), not wherever the command was run
        out = sessions_root(os.environ.get("UAVQ_SESSIONS_DIR") or None) / "tune.png"
        if not no_png:
            out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and out.is_dir():
        raise InvalidConfig(f"--out: {out} is a folder; give a .png file name")
    before, after = compare(cfg.controller, cfg.sim, cfg.grid.cell_size_m, duration)
    png = None
    if not no_png:
        from ..analysis.plots import plot_tune

        png = plot_tune([before, after], cfg.controller.radius_m, out)
    if json_out:
        print_json({"radius_m": radius, "step_m": cell_size, "duration_s": duration, "tau_s": tau,
                    "p_only": before.to_dict(), "given": after.to_dict(),
                    "png": None if png is None else str(png)})
        return
    from rich.table import Table

    table = Table(title=f"One {cell_size:g} m move flown {duration:g} s: d = {radius:g} m, lag τ = {tau:g} s")
    table.add_column("")
    table.add_column(before.label, justify="right")
    table.add_column(after.label, justify="right")

    def s(v):
        return "never" if v is None else f"{v:.2f} s"

    rows = (("overshoot", lambda r: f"{r.overshoot_m:.3f} m ({r.overshoot_pct:.1f} %)"),
            ("first inside d", lambda r: s(r.enter_s)),
            ("stays inside d from", lambda r: s(r.settle_s)),
            ("arrived (inside for dwell)", lambda r: s(r.arrive_s)),
            ("steady-state error, last 1 s", lambda r: f"{r.steady_state_error_m:.3f} m"))
    for label, f in rows:
        table.add_row(label, f(before), f(after))
    console.print(table)
    if png is not None:
        console.print(f"wrote {png}")


def register(app: typer.Typer) -> None:
    """Add ``plot``, ``reproduce`` and ``tune`` to ``app``."""
    app.command("plot")(plot_cmd)
    app.command("reproduce")(reproduce_cmd)
    app.command("tune")(tune_cmd)
