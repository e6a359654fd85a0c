"""``uavq preflight NAME``: connect to the session's drone and report, without flying.

pymavlink is imported inside the command only, so registering this command costs the sim path nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import InvalidConfig
from .common import JsonOption, SessionsDirOption, console, err_console, handle_errors, print_json, sessions_root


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
                  None, "--wait", min=0.1, max=3600, metavar="[SECONDS]",
                  help=f"Wait until the vehicle is ready to fly (EKF, GPS, pre-arm checks), saying what is "
                       f"pending; exit 0 when ready, 1 at the deadline. SECONDS defaults to "
                       f"{WAIT_READY_DEFAULT_S:g}. Without --wait: report after at most "
                       f"{QUICK_WAIT_S:g} s of telemetry."),
              heartbeat_timeout: Optional[float] = typer.Option(
                  None, "--heartbeat-timeout", help="How long to wait for the autopilot's first HEARTBEAT, s "
                                                    "\\[default: the session's, 10 unless set]."),
              json_out: bool = JsonOption,
              sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Connect to the drone and report link, firmware, mode, armed state, position estimate and battery,
    without flying. Exits 1 when something would stop a flight."""
    from ..session import open_session

    with open_session(sessions_root(sessions_dir), name) as s:
        cfg = s.config
    url = connect or cfg.mavlink.connect
    if not url:
        raise InvalidConfig("preflight needs --connect URL (or a session created with --connect)")
    from ..config import check_mavlink_url, with_heartbeat_timeout

    check_mavlink_url(url)
    cfg = with_heartbeat_timeout(cfg, heartbeat_timeout)
    from ..drone.backend import MavlinkBackend  # pymavlink only now

    backend = MavlinkBackend(cfg, url)
    try:
        report = backend.preflight(on_info=None if json_out else
                                   (lambda text: err_console.print(f"[dim]{text}[/]", markup=True)),
                                   wait_s=QUICK_WAIT_S if wait_s is None else wait_s,
                                   until_ready=wait_s is not None)
    finally:
        backend.close()
    if json_out:
        print_json(report)
    else:
        from rich.table import Table

        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        t.add_row("link", f"{report['link']} (system {report['system_id']})")
        t.add_row("firmware", f"{report['firmware']} {report['version'] or '(version unknown)'}")
        t.add_row("mode", f"{report['mode']}, {'ARMED' if report['armed'] else 'disarmed'}")
        pos = report["position_ned_m"]
        t.add_row("position", "no estimate" if pos is None else
                  f"NED {pos[0]:.2f} {pos[1]:.2f} {pos[2]:.2f} m, grid {report['position_grid_m'][0]:.2f} "
                  f"{report['position_grid_m'][1]:.2f} m, nearest cell "
                  + ",".join(str(c) for c in report["nearest_cell"]))
        t.add_row("battery", f"{_fmt(report['battery_pct'], '%', 0)}, {_fmt(report['battery_v'], ' V')}")
        ekf = report["ekf"] if report["ekf"] != "healthy" else f"healthy (flags 0x{report['ekf_flags']:04x})"
        t.add_row("EKF", ekf)
        room = report["room"]
        t.add_row("grid → room", f"cell 1,1 at NED {room['cell_1_1_ned_m']}, heading {room['heading_deg']:g}°, "
                                 f"altitude {room['altitude_m']:g} m above the floor (down "
                                 f"{room['floor_down_m']:g} m)")
        if "levels" in room:  # a room with altitude levels: where each flies, inside the altitude fence
            alts = ", ".join(f"{h:g}" for h in room["level_altitudes_m"])
            t.add_row("levels", f"{room['levels']} at {alts} m above the floor; altitude fence from the safe floor "
                                f"{room['safe_floor_m']:g} m to {room['level_altitudes_m'][-1] + cfg.mavlink.fence_margin_m:g} m "
                                f"(ceiling {room['ceiling_m']:g} m)")
        if report["gps"]:
            t.add_row("GPS", report["gps"])
        t.add_row("verdict", "[green]ready to fly[/]" if report["ready"] else
                  "[red]not ready:[/] " + "; ".join(report["problems"]))
        console.print(t)
    if not report["ready"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``preflight`` to ``app``."""
    app.command()(preflight)
