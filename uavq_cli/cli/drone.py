"""``uavq preflight NAME``: connect to the session's drone and report, without flying.

pymavlink is imported inside the command only, so registering this command costs the sim path nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import InvalidConfig
from .common import (JsonOption, SessionsDirOption, console, err_console, handle_errors, print_json, seconds_option,
                     sessions_root)
from .text import metres_text


MOCAP_CONNECT_TIMEOUT_S = 5.0  # = drone.mocap.CONNECT_TIMEOUT_S (this module imports no drone code at start-up)
QUICK_WAIT_S = 3.0            # without --wait: how long to gather telemetry before reporting, s
WAIT_READY_DEFAULT_S = 120.0  # a bare --wait: ArduCopter's EKF needs ~40 s of vehicle time after boot


def bare_wait_default(argv: list[str]) -> list[str]:
    """``preflight --wait`` with no number waits the default time: click options cannot take an
    optional value through typer, so a bare ``--wait`` gets the default spelled out."""
    if "preflight" not in argv:
        return argv
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == "--wait":
            nxt = out[i + 1] if i + 1 < len(out) else None
            try:
                float(nxt)
            except (TypeError, ValueError):
                out.insert(i + 1, f"{WAIT_READY_DEFAULT_S:g}")
            break
    return out


def _fmt(v, unit: str = "", digits: int = 2) -> str:
    if v is None:
        return "unknown"
    return f"{v:.{digits}f}{unit}" if isinstance(v, float) else f"{v}{unit}"


@handle_errors
def preflight(name: str = typer.Argument(..., help="Session name."),
              connect: Optional[str] = typer.Option(
                  None, "--connect", help="MAVLink URL (tcp:HOST:PORT, udpin:0.0.0.0:14550, udpout:HOST:PORT, "
                                          "/dev/ttyACM0:57600) \\[default: the session's]"),
              wait_s: Optional[float] = typer.Option(
                  None, "--wait", parser=seconds_option(0.1, 3600), metavar="[S]",
                  help=f"Wait up to S s (0.1 to 3600, default {WAIT_READY_DEFAULT_S:g}) until the vehicle is "
                       f"ready to fly (EKF, GPS, pre-arm checks), saying what is pending; exit 0 when ready, 1 "
                       f"at the deadline. Without --wait: report after at most {QUICK_WAIT_S:g} s of telemetry."),
              heartbeat_timeout: Optional[float] = typer.Option(
                  None, "--heartbeat-timeout", help="How long to wait for the autopilot's first HEARTBEAT, s "
                                                    "\\[default: the session's, 10 unless set]."),
              write_params: bool = typer.Option(
                  False, "--write-params", help="Set the autopilot's external-navigation parameters for the "
                                                "session's --mocap (each read back; reboot the autopilot after), "
                                                "then report. uavq writes parameters only when asked."),
              json_out: bool = JsonOption,
              sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Connect to the drone and report link, firmware, mode, armed state, position estimate, battery, the
    mocap stream and what the autopilot says of arming, without flying. Exits 1 when something would stop
    a flight."""
    from ..session import open_session

    with open_session(sessions_root(sessions_dir), name) as s:
        cfg = s.config
    if cfg.team.vehicles > 1:
        raise InvalidConfig(f"session {name} is a team of {cfg.team.vehicles}: preflight checks one vehicle, and a "
                            f"team's vehicles are each checked as train-episode takes them off (docs/teams.md)")
    url = connect or cfg.mavlink.connect
    if not url:
        raise InvalidConfig("preflight needs --connect URL (or a session created with --connect)")
    from ..backend import make_backend
    from ..config import check_mavlink_url, with_heartbeat_timeout

    check_mavlink_url(url)
    cfg = with_heartbeat_timeout(cfg, heartbeat_timeout)
    if write_params and not cfg.mavlink.mocap:
        raise InvalidConfig("--write-params sets the parameters a mocap set-up needs: give the session a source "
                            "first (uavq set NAME --mocap SOURCE)")
    with make_backend(cfg, backend="mavlink", connect=url) as backend:  # pymavlink only now; it checks the URL
        if write_params:
            info = None if json_out else (lambda text: err_console.print(f"[dim]{text}[/]", markup=True))
            backend.on_info = info or (lambda text: None)
            changed = backend.write_params()
            if not json_out:
                for line in changed or ["the external-navigation parameters were already set: nothing written"]:
                    err_console.print(line, markup=False, highlight=False)
                if changed:
                    err_console.print("reboot the autopilot for them to take effect", markup=False)
        report = backend.preflight(on_info=None if json_out else
                                   (lambda text: err_console.print(f"[dim]{text}[/]", markup=True)),
                                   wait_s=QUICK_WAIT_S if wait_s is None else wait_s,
                                   until_ready=wait_s is not None)
    if json_out:
        print_json(report.to_json())
    else:
        from rich.table import Table

        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        t.add_row("link", f"{report.link} (system {report.system_id})")
        t.add_row("firmware", f"{report.firmware} {report.version or '(version unknown)'}")
        t.add_row("mode", f"{report.mode}, {'ARMED' if report.armed else 'disarmed'}")
        pos = report.position_ned_m
        t.add_row("position", "no estimate" if pos is None else
                  f"NED {' '.join(metres_text(v) for v in pos)} m, grid "
                  f"{' '.join(metres_text(v) for v in report.position_grid_m[:2])} m, nearest cell "
                  + ",".join(str(c) for c in report.nearest_cell))
        t.add_row("battery", f"{_fmt(report.battery_pct, '%', 0)}, {_fmt(report.battery_v, ' V')}")
        ekf = report.ekf if report.ekf != "healthy" else f"healthy (flags 0x{report.ekf_flags:04x})"
        t.add_row("EKF", ekf)
        room = report.room
        t.add_row("grid → room", f"cell 1,1 at NED {room['cell_1_1_ned_m']}, heading {room['heading_deg']:g}°, "
                                 f"altitude {room['altitude_m']:g} m above the floor (down "
                                 f"{room['floor_down_m']:g} m)")
        if "levels" in room:  # a room with altitude levels: where each flies, inside the altitude fence
            alts = ", ".join(f"{h:g}" for h in room["level_altitudes_m"])
            t.add_row("levels", f"{room['levels']} at {alts} m above the floor; altitude fence from the safe floor "
                                f"{room['safe_floor_m']:g} m to {room['level_altitudes_m'][-1] + cfg.mavlink.fence_margin_m:g} m "
                                f"(ceiling {room['ceiling_m']:g} m)")
        if report.gps:
            t.add_row("GPS", report.gps)
        if report.origin is not None or report.mocap is not None:
            o, h = report.origin, report.home
            t.add_row("EKF origin", "none" if o is None else f"{o[0]:.6f},{o[1]:.6f}, {o[2]:.1f} m"
                      + ("" if h is None else f"; home {h[0]:.6f},{h[1]:.6f}, {h[2]:.1f} m"))
        if report.origin_case:
            t.add_row("origin from", report.origin_case)
        mc = report.mocap
        if mc is not None:
            if mc.poses:
                p = mc.position_ned_m
                t.add_row("mocap", f"{mc.source} ({mc.frame}): {_fmt(mc.rate_hz, ' Hz', 1)}, latest "
                                   f"{_fmt(mc.age_s, ' s', 3)} old, jitter {_fmt(mc.jitter_ms, ' ms', 1)}, "
                                   f"NED {' '.join(metres_text(v) for v in p[:3])} m, {mc.sent} sent to the autopilot")
            else:
                t.add_row("mocap", f"{mc.source} ({mc.frame}): no pose")
        if report.extnav_params:
            t.add_row("parameters", ", ".join(f"{k} {_fmt(v, digits=0) if v is None else f'{v:g}'}"
                                              for k, v in report.extnav_params.items()))
        t.add_row("verdict", "[green]ready to fly[/]" if report.ready else
                  "[red]not ready:[/] " + "; ".join(report.problems))
        console.print(t)
    if not report.ready:
        raise typer.Exit(1)


@handle_errors
def mocap(name: str = typer.Argument(..., help="Session name."),
          source: Optional[str] = typer.Option(None, "--source", help="A mocap source to look at instead of the "
                                                                      "session's (udp:PORT, motioncapture:TYPE[:HOST], "
                                                                      "sitl:URL)."),
          seconds: Optional[float] = typer.Option(None, "--seconds", parser=seconds_option(0.1, 86400), metavar="S",
                                                  help="Watch S s (0.1 to 86400), then report \\[default: until "
                                                       "Ctrl-C; 3 with --json]."),
          connect_timeout_s: float = typer.Option(
              MOCAP_CONNECT_TIMEOUT_S, "--connect-timeout", parser=seconds_option(0.1, 600), metavar="S",
              help="Give up on a source that has not connected within S s (0.1 to 600), naming its host "
                   "(preflight and train-episode wait the default)."),
          json_out: bool = JsonOption,
          sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Watch the session's motion-capture stream without an autopilot: its rate, the age of the latest pose,
    the jitter, and the pose in the mocap's frame, in local NED, in grid metres and as a cell. Exits 1 if the
    stream would land a flight (no poses, too slow, a jump)."""
    import time

    from ..session import open_session

    with open_session(sessions_root(sessions_dir), name) as s:
        cfg = s.config
    m = cfg.mavlink
    spec = source or m.mocap
    if not spec:
        raise InvalidConfig(f"session {name} has no mocap source: uavq set {name} --mocap SOURCE (or --source)")
    from ..drone.mocap import Bridge, connect_wait_s, open_source
    from ..drone.room import room_from_config

    room, grid = room_from_config(cfg), cfg.grid.to_grid()
    wait_s = connect_wait_s(spec, connect_timeout_s)
    if wait_s and not json_out:  # a source may take a while to answer (or never): say what uavq waits for
        err_console.print(f"[dim]connecting to mocap {spec} (up to {wait_s:g} s)[/]", markup=True)
    src = open_source(spec, m.mocap_frame, m.mocap_body, m.gps_origin, connect_timeout_s)
    bridge = Bridge(src, None, m.mocap_timeout_s, m.mocap_min_rate_hz, m.mocap_jump_m)
    limit = seconds if seconds is not None else (3.0 if json_out else None)

    def snapshot() -> dict:
        st = bridge.stats()
        d = {"source": src.describe, "frame": src.frame, "body": m.mocap_body, "poses": st.poses,
             "rate_hz": None if st.rate_hz is None else round(st.rate_hz, 1),
             "age_s": None if st.age_s is None else round(st.age_s, 3),
             "jitter_ms": None if st.jitter_ms is None else round(st.jitter_ms, 2),
             "bad_lines": getattr(src, "bad", 0), "problem": bridge.problem,
             "position_mocap_m": None, "position_ned_m": None, "position_grid_m": None, "cell": None,
             "in_grid": None}
        if st.last is not None:
            n, e, dn = st.last.ned_m
            x, y = room.ned_to_grid(n, e)
            cell = room.ned_to_cell(n, e, dn)
            d.update(position_mocap_m=[round(v, 3) for v in st.last.raw_m],
                     position_ned_m=[round(n, 3), round(e, 3), round(dn, 3)],
                     position_grid_m=[round(x, 3), round(y, 3)], cell=list(cell), in_grid=grid.contains(cell))
        return d

    def text(d: dict) -> str:
        head = (f"{d['source']} ({d['frame']}): {d['poses']} poses, "
                f"{_fmt(d['rate_hz'], ' Hz', 1)}, latest {_fmt(d['age_s'], ' s', 3)} old, "
                f"jitter {_fmt(d['jitter_ms'], ' ms', 1)}" + (f", {d['bad_lines']} bad lines" if d["bad_lines"] else ""))
        if d["position_ned_m"] is not None:
            pm, pn, pg = d["position_mocap_m"], d["position_ned_m"], d["position_grid_m"]
            head += (f"\n  mocap {pm[0]:.3f} {pm[1]:.3f} {pm[2]:.3f} m → NED {pn[0]:.3f} {pn[1]:.3f} {pn[2]:.3f} m"
                     f" → grid {metres_text(pg[0])} {metres_text(pg[1])} m, cell {','.join(str(c) for c in d['cell'])}"
                     + ("" if d["in_grid"] else " (outside the grid)"))
        return head + (f"\n  [red]{d['problem']}[/]" if d["problem"] else "\n  [green]flyable[/]")

    start = time.monotonic()
    last = snapshot()
    try:
        if json_out:
            time.sleep(limit)
            last = snapshot()
        elif console.is_terminal:
            from rich.live import Live

            with Live(text(last), console=console.real(), refresh_per_second=4, transient=False) as live:
                while limit is None or time.monotonic() - start < limit:
                    time.sleep(0.25)
                    last = snapshot()
                    live.update(text(last))
        else:
            while limit is None or time.monotonic() - start < limit:
                time.sleep(min(1.0, limit or 1.0))
                last = snapshot()
                console.print(text(last), highlight=False)
    except KeyboardInterrupt:
        pass
    finally:
        bridge.close()
    if json_out:
        print_json(last)
    if last["problem"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``preflight`` and ``mocap`` to ``app``."""
    app.command()(preflight)
    app.command()(mocap)
