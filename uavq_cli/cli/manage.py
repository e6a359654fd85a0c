"""``uavq list``, ``uavq cp``, ``uavq rm`` and ``uavq set``: sessions as things a user manages. The work
is in uavq_cli.manage; this module parses and renders."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ..errors import InvalidConfig
from .common import (EXTNAV_HELP, EXTNAV_OPTIONS, MAX_ACCEL_HELP, MOVE_HELP, JsonOption, SessionsDirOption,
                     console, err_console, err_line, extnav_settings, handle_errors, outcome, pair_option, print_json,
                     sessions_root)
from .text import plural

# `uavq set` option → mavlink field; everything else a session has shaped what it learned
SET_OPTIONS = {"--connect": "connect", "--heading": "heading_deg", "--fence-margin": "fence_margin_m",
               "--fence-lookahead": "fence_lookahead_s", "--battery-min": "battery_min_pct",
               "--battery-min-v": "battery_min_v", "--heartbeat-timeout": "heartbeat_timeout_s",
               "--link-timeout": "link_timeout_s", "--command-timeout": "command_timeout_s",
               "--position-timeout": "position_timeout_s", "--prearm-timeout": "prearm_timeout_s",
               "--takeoff-timeout": "takeoff_timeout_s", "--land-timeout": "land_timeout_s", **EXTNAV_OPTIONS}


def _option_of(field: str) -> str:
    for opt, f in SET_OPTIONS.items():
        if field.endswith(f):
            return opt
    return "--origin" if "origin" in field else field


@handle_errors
def list_cmd(json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """The sessions under the sessions root: episodes, steps, greedy policy optimal now, backend, last trained."""
    from dataclasses import asdict

    from ..summary import summarize_sessions

    outcome("nothing was changed")
    rows = summarize_sessions(sessions_root(sessions_dir))
    if json_out:
        # "converged": the old name of greedy_optimal, for scripts written before the rename (deprecated)
        print_json({"sessions": [{**asdict(r), "converged": r.greedy_optimal} for r in rows]})
        return
    if not rows:
        err_console.print(f"no sessions in {sessions_root(sessions_dir)} (create one with: uavq init NAME)",
                          markup=False, soft_wrap=True)
        return
    table = [("name", "episodes", "steps", "greedy optimal", "backend", "last trained")]
    for r in rows:
        if r.problem:
            table.append((r.name, "-", "-", "-", "-", f"DAMAGED: {r.problem}"))
            continue
        conv = "?" if r.greedy_optimal is None else ("yes" if r.greedy_optimal else "no")
        last = r.last_trained.replace("T", " ").replace("+00:00", " UTC") if r.last_trained else "never"
        table.append((r.name, str(r.episodes), str(r.steps), conv, r.backend, last))
    widths = [max(len(row[i]) for row in table) for i in range(5)]
    sys.stdout.write("".join("  ".join(f"{c:<{w}}" if i == 0 or i > 2 else f"{c:>{w}}"
                                       for i, (c, w) in enumerate(zip(row[:5], widths))) + f"  {row[5]}\n"
                             for row in table))


@handle_errors
def cp_cmd(name: str = typer.Argument(..., help="Session to copy."),
           new: str = typer.Argument(..., help="Name of the copy."),
           json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Copy a session with everything it learned, to try something on the copy (set, train, fly)."""
    from ..manage import copy_session

    path = copy_session(sessions_root(sessions_dir), name, new)
    outcome(f"session {name} was copied to {new} ({path})")
    if json_out:
        print_json({"session": new, "copied_from": name, "path": str(path)})
        return
    console.print(f"copied session {name} to {new} ({path})", markup=False, highlight=False)


def _ask_yes_no(prompt: str):
    """Ask on stderr, read one answer from stdin: True for y/yes, False for n/no/empty, None at end of input
    (Ctrl-D, ``< /dev/null``), "interrupted" on Ctrl-C; anything else asks again. The line the prompt is on
    is always ended, so what follows starts a line of its own (an answer read from a pipe is not echoed)."""
    echoed = sys.stdin.isatty() and sys.stderr.isatty()  # the terminal shows the answer and its Enter
    while True:
        try:  # a Ctrl-C can land while the prompt is being written, as well as during the read
            sys.stderr.write(prompt)
            sys.stderr.flush()
            line = sys.stdin.readline()
        except KeyboardInterrupt:
            sys.stderr.write("\n")
            return "interrupted"
        if not line or not line.endswith("\n") or not echoed:
            sys.stderr.write("\n")
        if not line:
            return None
        word = line.strip().lower()
        if word in ("y", "yes"):
            return True
        if word in ("", "n", "no"):
            return False


@handle_errors
def rm_cmd(name: str = typer.Argument(..., help="Session to delete."),
           yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask first."),
           json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Delete a session and everything it learned (asks first unless --yes). Refused while it trains."""
    from ..manage import removable_session, remove_session
    from ..summary import summarize_sessions

    root = sessions_root(sessions_dir)
    outcome("nothing was deleted")
    removable_session(root, name)  # no such session (or a link): say so before asking anything
    if not yes:
        if json_out:
            raise InvalidConfig("rm --json needs --yes (there is no one to ask)")
        row = next((r for r in summarize_sessions(root) if r.name == name), None)
        what = (f" ({plural(row.episodes, 'episode')}, {plural(row.steps, 'step')})"
                if row and row.problem is None else "")
        answer = _ask_yes_no(f"delete session {name}{what}? [y/N]: ")
        if answer is not True:
            err_line("nothing deleted")
            raise typer.Exit(130 if answer == "interrupted" else 1)
    path = remove_session(root, name)
    outcome(f"session {name} was deleted ({path})")
    if json_out:
        print_json({"session": name, "removed": str(path)})
        return
    console.print(f"deleted session {name} ({path})", markup=False, highlight=False)


@handle_errors
def set_cmd(
    ctx: typer.Context,
    name: str = typer.Argument(..., help="Session name."),
    backend: Optional[str] = typer.Option(None, "--backend", help="Where moves are flown: sim or mavlink."),
    connect: Optional[str] = typer.Option(None, "--connect", help="MAVLink URL."),
    origin: Optional[str] = typer.Option(None, "--origin", help="Local NED north,east of cell (1,1), m."),
    heading: Optional[float] = typer.Option(None, "--heading",
                                            help="Heading of the grid's x axis, deg clockwise from north."),
    fence_margin: Optional[float] = typer.Option(None, "--fence-margin",
                                                 help="Geofence margin outside the grid's box, m."),
    fence_lookahead: Optional[float] = typer.Option(None, "--fence-lookahead",
                                                    help="Geofence look-ahead of the velocity, s."),
    battery_min: Optional[float] = typer.Option(None, "--battery-min",
                                                help="Land and pause the episode below this charge, %."),
    battery_min_v: Optional[float] = typer.Option(None, "--battery-min-v",
                                                  help="Land and pause below this voltage, V."),
    heartbeat_timeout: Optional[float] = typer.Option(None, "--heartbeat-timeout",
                                                      help="Wait for the first HEARTBEAT, s."),
    link_timeout: Optional[float] = typer.Option(None, "--link-timeout", help="Link silence that fails, s."),
    command_timeout: Optional[float] = typer.Option(None, "--command-timeout", help="Command ACK wait, s."),
    position_timeout: Optional[float] = typer.Option(None, "--position-timeout",
                                                     help="Wait for a position estimate, s."),
    prearm_timeout: Optional[float] = typer.Option(None, "--prearm-timeout", help="Wait for pre-arm checks, s."),
    takeoff_timeout: Optional[float] = typer.Option(None, "--takeoff-timeout", help="Takeoff deadline, s."),
    land_timeout: Optional[float] = typer.Option(None, "--land-timeout", help="Landing deadline, s."),
    gps_origin: Optional[str] = typer.Option(None, "--gps-origin", help=EXTNAV_HELP["--gps-origin"]),
    mocap: Optional[str] = typer.Option(None, "--mocap", help=EXTNAV_HELP["--mocap"]),
    mocap_body: Optional[str] = typer.Option(None, "--mocap-body", help=EXTNAV_HELP["--mocap-body"]),
    mocap_frame: Optional[str] = typer.Option(None, "--mocap-frame", help=EXTNAV_HELP["--mocap-frame"]),
    mocap_timeout: Optional[float] = typer.Option(None, "--mocap-timeout", help=EXTNAV_HELP["--mocap-timeout"]),
    mocap_min_rate: Optional[float] = typer.Option(None, "--mocap-min-rate", help=EXTNAV_HELP["--mocap-min-rate"]),
    mocap_jump: Optional[float] = typer.Option(None, "--mocap-jump", help=EXTNAV_HELP["--mocap-jump"]),
    move: Optional[str] = typer.Option(None, "--move", help=MOVE_HELP),
    max_accel: Optional[float] = typer.Option(None, "--max-accel", help=MAX_ACCEL_HELP),
    json_out: bool = JsonOption,
    sessions_dir: Optional[Path] = SessionsDirOption,
) -> None:
    """Change a session's flight settings after init (the room mapping, battery minimum, fence, timeouts,
    backend and URL, how each move is flown) without touching what it learned. Grid, rewards, learning, PID and simulator
    settings shaped the Q-table and are refused: copy the session's config into a new init instead."""
    from ..manage import update_flight_settings

    extra = [a for a in ctx.args if a.startswith("-")]
    if extra:
        opt = extra[0].split("=")[0]
        raise InvalidConfig(f"{opt} is not a flight setting: it shaped what session {name} learned, so uavq set "
                            f"does not change it (start a new session with uavq init)")
    if ctx.args:
        raise InvalidConfig(f"unexpected argument {ctx.args[0]!r}")
    if backend is not None and backend not in ("sim", "mavlink"):
        raise InvalidConfig(f"--backend {backend!r}: choose sim or mavlink")
    if connect is not None:
        from ..config import check_mavlink_url

        check_mavlink_url(connect)
    given = {"connect": connect, "heading_deg": heading, "fence_margin_m": fence_margin,
             "fence_lookahead_s": fence_lookahead, "battery_min_pct": battery_min, "battery_min_v": battery_min_v,
             "heartbeat_timeout_s": heartbeat_timeout, "link_timeout_s": link_timeout,
             "command_timeout_s": command_timeout, "position_timeout_s": position_timeout,
             "prearm_timeout_s": prearm_timeout, "takeoff_timeout_s": takeoff_timeout,
             "land_timeout_s": land_timeout}
    updates = {k: v for k, v in given.items() if v is not None}
    updates.update(extnav_settings(gps_origin, mocap, mocap_body, mocap_frame, mocap_timeout, mocap_min_rate,
                                   mocap_jump))
    origin_ne = pair_option(origin, "--origin")
    if origin_ne is not None:
        updates.update(origin_n_m=origin_ne[0], origin_e_m=origin_ne[1])
    try:
        flight = {k: v for k, v in (("move", move), ("max_accel_mps2", max_accel)) if v is not None}
        change = update_flight_settings(sessions_root(sessions_dir), name, updates, backend, flight)
    except InvalidConfig as exc:
        text = str(exc)
        field = text.split(":", 1)[0]
        if field.startswith("mavlink."):
            raise InvalidConfig(f"{_option_of(field)}: {text.split(': ', 1)[-1]}") from None
        if field in ("flight.move", "flight.max_accel_mps2"):
            opt = "--move" if field == "flight.move" else "--max-accel"
            raise InvalidConfig(f"{opt}: {text.split(': ', 1)[-1]}") from None
        raise
    if change.changed:
        outcome(f"session {name}: {', '.join(f'{k} {o} → {n}' for k, (o, n) in change.changed.items())} (changed; "
                f"nothing learned was touched)")
    else:
        outcome(f"session {name}: nothing changed" + (", state.json resealed" if change.resealed else ""))
    if json_out:
        print_json({"session": name, "changed": {k: {"old": o, "new": n} for k, (o, n) in change.changed.items()},
                    "mavlink": change.config.mavlink.model_dump(mode="json"), "backend": change.config.backend,
                    "flight": change.config.flight.model_dump(mode="json"),
                    "resealed": change.resealed})
        return
    if change.resealed and not change.changed:
        sys.stdout.write(f"session {name}: no flight setting changed; state.json now records config.json as it is "
                         f"(an interrupted uavq set had left the old config's SHA-256 in it)\n")
        return
    if not change.changed:
        from ..drone.room import mapping_summary

        sys.stdout.write(f"session {name}: nothing changed (give an option to change it; see uavq set --help)\n"
                         f"  backend {change.config.backend}, connect {change.config.mavlink.connect or '-'}\n"
                         f"  grid → room: {mapping_summary(change.config)}\n")
        return
    out = [f"session {name}: {len(change.changed)} flight setting{'s' if len(change.changed) > 1 else ''} "
           f"changed, nothing learned was touched\n"]
    out += [f"  {k}: {o} → {n}\n" for k, (o, n) in change.changed.items()]
    sys.stdout.write("".join(out))


def register(app: typer.Typer) -> None:
    """Add ``list``, ``cp``, ``rm`` and ``set`` to ``app``."""
    app.command("list")(list_cmd)
    app.command("cp")(cp_cmd)
    app.command("rm")(rm_cmd)
    app.command("set", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})(set_cmd)
