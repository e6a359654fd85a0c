"""Flying a session: ``uavq train-episode`` and ``uavq fly-policy`` (``uavq init`` makes one: :mod:`.create`).

Each command parses its options, opens the session, calls one core function (train, fly_policy) and
renders what it returns; progress reaches the live views through a ``TrainingCallback``. The options and
helpers both commands share (the backend overrides, the error line of an interrupted flight) live here.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import List, Optional

import typer

from ..backend import Progress
from ..config import DEFAULT_PATIENCE
from ..errors import InvalidConfig
from ..grid import GREEDY_CHECK_MAX_CELLS, format_cell
from ..records import StopReason
from .common import (JsonOption, SessionsDirOption, StreamFailed, cell_option, console, err_line, fail,
                     handle_errors, no_control_echo, open_train, print_json)
from .text import episode_line, plural, proof_text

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


def _check_run_options(backend: Optional[str], connect, sim_speed: Optional[float],
                       heartbeat_timeout: Optional[float], sysid=None) -> None:
    """The options of a flight that need no session, refused before the session is opened for training:
    that takes its lock (creating ``lock`` if it is missing), and a refused command changes nothing on disk."""
    from ..backend import check_backend_options
    from ..config import SessionConfig, with_heartbeat_timeout

    check_backend_options(backend, connect, sim_speed, sysid)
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


def _backend_for(s, backend: Optional[str], connect, sim_speed: Optional[float] = None,
                 heartbeat_timeout: Optional[float] = None, sysid=None):
    from ..backend import make_backend
    from ..config import with_heartbeat_timeout

    return make_backend(with_heartbeat_timeout(s.config, heartbeat_timeout), backend, connect, sim_speed, sysid)


# bounds on a run's counts, so a mistyped number is refused rather than training for ever: a step costs ~2 ms
# on the simulator (an fsync), so a million episodes is hours of training and 10**8 steps days (and ~30 GB of
# journal)
MAX_EPISODES = 1_000_000
MAX_STEPS = 100_000_000

BackendOption = typer.Option(None, "--backend", help="Override the session's backend: sim or mavlink.")
ConnectOption = typer.Option(None, "--connect", help="Override the session's MAVLink URL.")
TeamConnectOption = typer.Option([], "--connect", help="Override the session's MAVLink URL; a team: one per "
                                                      "vehicle, in order.")
SysidOption = typer.Option(None, "--sysid", metavar="N",
                           help="Override the session's autopilot system id (a router: pick one vehicle).")
TeamSysidOption = typer.Option([], "--sysid", metavar="N",
                               help="Override the session's autopilot system ids; a team: one per vehicle, in order "
                                    "(vehicles behind one router share its --connect URL).")
VEHICLE_LOSS = ("land-all", "continue")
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
    connect: List[str] = TeamConnectOption,
    sysid: List[int] = TeamSysidOption,
    no_land: bool = NoLandOption,
    sim_speed: Optional[float] = SimSpeedOption,
    heartbeat_timeout: Optional[float] = HeartbeatTimeoutOption,
    on_vehicle_loss: str = typer.Option("land-all", "--on-vehicle-loss",
                                        help="A team: when one vehicle is lost (link, battery, failsafe), land-all "
                                             "lands the others; continue flies them on (docs/teams.md)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only the closing summary line on stdout: no live "
                                                             "view, no line per episode, no repeated 'still "
                                                             "waiting' progress. What happens once (connected, "
                                                             "resuming, the autopilot's messages), warnings and "
                                                             "errors still go to stderr, a line each."),
    tensorboard: Optional[Path] = typer.Option(
        None, "--tensorboard", help="Also write each episode's scalars (steps, return, ε, greedy-optimal, flight "
                                    "time) to a new TensorBoard event file in this folder as it ends; view with: "
                                    "tensorboard --logdir DIR. Needs uavq\\[tensorboard]."),
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Fly and learn: one episode to the goal (or N), saved after every step; resumes mid-episode."""
    from ..training import CallbackList, TrainingCallback, TrainingInterrupted, converged_for, train

    if episodes is None:
        episodes = 1000 if until_converged else 1
    patience_rule = converged_for(patience) if until_converged else None
    if on_vehicle_loss not in VEHICLE_LOSS:
        raise InvalidConfig(f"--on-vehicle-loss {on_vehicle_loss!r}: choose {' or '.join(VEHICLE_LOSS)}")
    connect, sysid = connect or None, sysid or None
    _check_run_options(backend, connect, sim_speed, heartbeat_timeout, sysid)
    s = open_train(name, sessions_dir)
    scalars = None
    try:
        if tensorboard is not None:  # refused now, before any flight, if tensorboardX is missing
            from ..tensorboard import LiveScalars

            scalars = LiveScalars(tensorboard, name)
        _verify_history(s, name)
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout, sysid)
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

                def on_episode(self, session, summary):  # the verdict line a pipe gets, above the panel
                    live.console.print(episode_line(summary), markup=False, highlight=False)

            live = Live(view, console=console.real(), refresh_per_second=8, transient=False)
        else:
            class Shown(TrainingCallback):
                def on_info(self, text):
                    if not (quiet and isinstance(text, Progress)):  # --quiet: no "still waiting" every few seconds
                        say(text)

                def on_episode(self, session, summary):
                    if not json_out and not quiet:
                        console.print(episode_line(summary), highlight=False, markup=False)

        callback = CallbackList(Shown(), patience_rule, scalars)
        if s.n_vehicles > 1 and not json_out and any(t.k or t.returning for t in s.tracks):
            say("resuming " + "; ".join(f"vehicle {v}: episode {t.episode} at step {t.k} from cell {format_cell(t.cell)}"
                                        + (" (flying back to its start)" if t.returning else "")
                                        for v, t in enumerate(s.tracks, 1)))
        elif start_k and not json_out:
            say(f"resuming episode {start_ep} at step {start_k} from cell {format_cell(s.cell)}")
        elif (not until_converged and s.episodes and s.grid.n_cells <= GREEDY_CHECK_MAX_CELLS
              and s.greedy_optimal_now()):
            eps = s.learner.epsilon_at(s.episode)
            say(f"note: the greedy policy is already optimal; this episode still explores (ε={eps:.3g}) and keeps "
                f"learning — uavq fly-policy {name} flies the greedy policy without exploring")
        try:
            with be:  # closed (a vehicle still flying landed) before any error line is printed
                if live_ok:
                    with no_control_echo():
                        try:
                            live.start()
                            result = train(s, be, episodes=episodes, max_steps=max_steps, callback=callback,
                                           land=not no_land, stop_on_proof=until_converged,
                                           on_vehicle_loss=on_vehicle_loss)
                        except BaseException:
                            live.transient = True  # Ctrl-C or a failure: the panel goes, the error line stays
                            raise
                        finally:
                            live.stop()
                else:
                    result = train(s, be, episodes=episodes, max_steps=max_steps, callback=callback,
                                   land=not no_land, stop_on_proof=until_converged, on_vehicle_loss=on_vehicle_loss)
        except TrainingInterrupted as exc:
            where = (f"episode {s.episode}, step {s.k}, cell {format_cell(s.cell)}" if s.n_vehicles == 1 else
                     f"round {s.round}, " + ", ".join(f"vehicle {v} at cell {format_cell(t.cell)}"
                                                      for v, t in enumerate(s.tracks, 1)))
            what = _NEXT_STEP.get(exc.reason, "").replace("NAME", name) or None
            hint = ""
            if what:
                hint = (f"; {what}, then run: uavq train-episode {name} (it takes off, flies back to the cell "
                        f"and continues the episode)" if s.config.backend == "mavlink" or backend == "mavlink"
                        else f"; {what}, then run: uavq train-episode {name} to continue the episode")
            if s.n_vehicles > 1 and s.lost:  # a team's lost vehicle is taken off again from the cell it holds
                hint = (f"; put {' and '.join(f'vehicle {v} back on cell {format_cell(s.tracks[v - 1].cell)}' for v in sorted(s.lost))}"
                        f", then run: uavq train-episode {name} (every vehicle takes off from its cell and carries on)")
            raise fail(f"{exc} — session saved at {where}{hint}{_unsafe(exc)}", _exit_code(exc)) from None
        if scalars is not None and not scalars.episodes:
            say(f"--tensorboard: no episode finished in this run, so no event file was written to {tensorboard}")
        if json_out:
            from ..summary import status_data

            d = status_data(s)
            d.update({"steps_this_run": result.steps, "episodes_finished_this_run": result.episodes_finished,
                      "stopped": result.stopped, "messages": lines})
            print_json(d)
            return
        if result.stopped == "max_steps" and s.n_vehicles > 1:
            console.print(f"stopped after {plural(result.steps, 'step')} (--max-steps, at the end of the round it was "
                          f"reached in); the next train-episode continues every vehicle's episode")
        elif result.stopped == "max_steps":
            console.print(f"stopped after {plural(result.steps, 'step')} (--max-steps); episode {s.episode} is at "
                          f"step {s.k}, cell {format_cell(s.cell)}: the next train-episode continues it")
        elif result.stopped == "proved":
            p = s.proof()
            where = ("" if s.k == 0 else f"; episode {s.episode} stopped at step {s.k}, cell {format_cell(s.cell)} "
                     f"(the next train-episode continues it)")
            console.print(f"{proof_text(p)}; {plural(result.steps, 'step')} flown in this run, "
                          f"{plural(len(s.episodes), 'episode')} done{where}")
        elif result.stopped == "converged":
            first, conv_at = s.convergence()
            console.print(f"converged: the greedy policy has been optimal since episode {conv_at} "
                          f"({plural(patience, 'episode')} in a row); {plural(result.steps, 'step')} flown in this "
                          f"run, {plural(len(s.episodes), 'episode')} done")
        else:
            conv = s.greedy_optimal_now()
            console.print(f"{plural(result.steps, 'step')} flown; {plural(len(s.episodes), 'episode')} done; "
                          f"greedy policy {'optimal' if conv else 'not optimal yet'}")
            if until_converged:
                from ..summary import optimal_streak

                run = optimal_streak(s.episodes)
                say(f"note: not converged within {plural(episodes, 'episode')}: the greedy policy was optimal after "
                    f"the last {run} in a row, --until-converged needs {patience}; run it again to continue")
    except StreamFailed as exc:  # a progress line could not be written: stopped, saying what is committed
        raise exc.with_committed(f"{plural(s.total_steps, 'step')} committed, the session is consistent; send "
                                 f"{exc.stream} somewhere it can be written and run train-episode again") from None
    finally:
        if scalars is not None:
            scalars.close()
        s.close()


@handle_errors
def fly_policy_cmd(
    name: str = typer.Argument(..., help="Session name."),
    frm: Optional[str] = typer.Option(None, "--from", help="Start cell X,Y \\[default: the session's start]."),
    backend: Optional[str] = BackendOption,
    connect: Optional[str] = ConnectOption,
    sysid: Optional[int] = SysidOption,
    no_land: bool = NoLandOption,
    sim_speed: Optional[float] = SimSpeedOption,
    heartbeat_timeout: Optional[float] = HeartbeatTimeoutOption,
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Fly the greedy policy to the goal: no learning, no exploration. Refuses a policy that loops."""
    from ..training import TrainingCallback, TrainingInterrupted, fly_policy

    sysids = None if sysid is None else [sysid]
    _check_run_options(backend, connect, sim_speed, heartbeat_timeout, sysids)
    s = open_train(name, sessions_dir)  # the lock: never fly while another trains
    try:
        start = cell_option(frm, "--from", s.grid.dims) or s.grid.start
        be = _backend_for(s, backend, connect, sim_speed, heartbeat_timeout, sysids)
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

        console.print(grid_view(s.grid, uav=flight.cells[-1], path=flight.cells, start=start))
        console.print(" → ".join(format_cell(c) for c in flight.cells))
        console.print(f"{plural(d['steps'], 'step')} (shortest {d['shortest_path_steps']}) — "
                      f"{'optimal' if d['optimal'] else 'not optimal'}, {sum(flight.flight_times_s):.1f} s of flight")
    except StreamFailed as exc:
        raise exc.with_committed(f"fly-policy writes nothing, the session is as it was; send {exc.stream} somewhere "
                                 f"it can be written and run fly-policy again") from None
    finally:
        s.close()


def register(app: typer.Typer) -> None:
    """Add ``train-episode`` and ``fly-policy`` to ``app``."""
    app.command("train-episode")(train_episode)
    app.command("fly-policy")(fly_policy_cmd)
