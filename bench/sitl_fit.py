"""Measure uavq's flight on the real autopilots (ArduCopter and PX4 SITL) beside mavsim and the built-in
simulator, and fit the simulators' velocity lag to the real thing.

For each vehicle it flies the same one-cell moves (1 m, d = 0.3 m) back and forth along both grid axes,
once with each ``--move`` (the paper's PD; the trajectory profile the autopilot's own position controller
tracks, issue 30), and reports, in vehicle time: the time to first come inside d, the move's flight
time (inside d for the dwell), the overshoot along the track and the largest distance from it; the
LOCAL_POSITION_NED rate the control loop ran at; and the latency of the commands a flight needs (mode
change, arm, takeoff). Then it fits the kinematic simulator's lag τ to ArduCopter's moves (the least
squares of time-to-d and flight time over a grid of τ).

Needs UAVQ_ARDUCOPTER_SITL and UAVQ_PX4_SITL (as the tests do). Usage:
    python bench/sitl_fit.py docs/sitl-fit.md       (run by ``make sitl-fit``)
"""

from __future__ import annotations

import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from mavlink_helpers import SimVehicle  # noqa: E402
from sitl import Autopilot  # noqa: E402
from uavq_cli.config import build_config  # noqa: E402
from uavq_cli.flight import Move  # noqa: E402
from uavq_cli.drone.backend import MavlinkBackend  # noqa: E402
from uavq_cli.drone.moves import SETPOINT_LEAD_S, SETPOINT_TRIM  # noqa: E402
from uavq_cli.sim import KinematicSim, fly_sim_move  # noqa: E402
from uavq_cli.pid import PID  # noqa: E402

# (--move, trajectory profile): the paper's PD, the minimum-jerk profile uavq flies, and the trapezoid beside it
MOVE_KINDS = (("pid", None), ("trajectory", "minimum-jerk"), ("trajectory", "trapezoid"))


def kind_label(move: str, profile) -> str:
    """A row's suffix: none for the PD, ", trajectory" for uavq's profile, ", trajectory (trapezoid)"."""
    if move == "pid":
        return ""
    return ", trajectory" if profile == "minimum-jerk" else f", trajectory ({profile})"
MOVES = [(2, 1), (3, 1), (2, 1), (1, 1), (1, 2), (1, 1)] * 3  # 18 one-cell moves along x and y
CFG = {"grid": {"width": 3, "height": 2, "start": [1, 1], "goal": [3, 2]}, "backend": "mavlink",
       "mavlink": {"heartbeat_timeout_s": 30.0}}


def move_stats(move: Move, start_m: tuple[float, float], radius_m: float) -> dict:
    tx, ty = move.target_m
    pts = [(t / 1000.0, x / 1000.0, y / 1000.0) for t, x, y in move.trajectory]
    sx, sy = start_m
    dx, dy = tx - sx, ty - sy
    length = math.hypot(dx, dy) or 1.0
    along = [((x - sx) * dx + (y - sy) * dy) / length for _, x, y in pts]
    cross = [abs((x - sx) * dy - (y - sy) * dx) / length for _, x, y in pts]
    t_in = next((t for t, x, y in pts if math.hypot(x - tx, y - ty) <= radius_m), math.nan)
    rate = (len(pts) - 1) / pts[-1][0] if len(pts) > 1 and pts[-1][0] > 0 else math.nan
    return {"t_in_s": t_in, "flight_s": move.flight_time_s, "overshoot_m": max(0.0, max(along) - length),
            "cross_m": max(cross), "rate_hz": rate}


def fly_mavlink(url: str, move_kind: str = "pid", profile=None) -> tuple[list[dict], dict]:
    cfg = build_config({**CFG, "flight": {"move": move_kind}})
    b = MavlinkBackend(cfg, url)
    if profile:
        b.moves.profile = profile
    latency: dict[str, list[float]] = {}
    real_command = b.link.command  # every COMMAND_LONG with its ACK (the firmware's takeoff and landing too)

    def timed(command, what, *params, **kw):
        t0 = b.tel.t_boot_s
        real_command(command, what, *params, **kw)
        if t0 is not None and b.tel.t_boot_s is not None:
            latency.setdefault(what.split(" to ")[0].replace("the ", ""), []).append(b.tel.t_boot_s - t0)

    b.link.command = timed
    armed_at = []
    real_arm = b.checks.arm

    def arm():
        armed_at.append(b.tel.t_boot_s)
        real_arm()

    b.checks.arm = arm
    try:
        b.begin((1, 1), None)
        takeoff_s = b.tel.t_boot_s - armed_at[0]
        stats = []
        for k, cell in enumerate(MOVES):
            start = b.live_position_m
            move = b.fly_move(cell, (1, k))
            stats.append(move_stats(move, start, cfg.controller.radius_m))
        b.end()
    finally:
        b.close()
    lat = {k: statistics.median(v) for k, v in latency.items()}
    lat["arm to hover at 1 m (s)"] = takeoff_s
    return stats, lat


def fly_kinematic(tau_s: float, move_kind: str = "pid") -> list[dict]:
    cfg = build_config({"grid": CFG["grid"], "sim": {"tau_s": tau_s}, "flight": {"move": move_kind}})
    ctl = cfg.controller
    pid = PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps, ctl.integral_limit_m_s)
    sim = KinematicSim(tau_s)
    stats = []
    for cell in MOVES:
        start = (sim.x, sim.y)
        move = fly_sim_move(sim, pid, (cell[0] - 1.0, cell[1] - 1.0), ctl, flight=cfg.flight)
        stats.append(move_stats(move, start, ctl.radius_m))
    return stats


def med(stats: list[dict], key: str) -> float:
    return statistics.median(s[key] for s in stats)


def p90(stats: list[dict], key: str) -> float:
    v = sorted(s[key] for s in stats)
    return v[min(len(v) - 1, int(0.9 * len(v)))]


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    rows, lat_rows = {}, {}
    with tempfile.TemporaryDirectory(prefix="uavq-fit-") as tmp:
        tmp = Path(tmp)
        for firmware, label in (("ardupilot", "ArduCopter 4.7 SITL"), ("px4", "PX4 1.16 SITL (SIH)")):
            ap = None
            try:
                for i, (kind, profile) in enumerate(MOVE_KINDS):  # three flights (a landing between them)
                    if ap is None or firmware == "px4":
                        # PX4 SIH's velocity offset drifts its landings (1.1-1.3 m seen), so far that the next
                        # flight's preflight refuses the vehicle outside the grid's box: a fresh boot per flight
                        if ap is not None:
                            ap.release()
                        workdir = tmp / f"{firmware}-{i}"
                        workdir.mkdir()
                        ap = Autopilot(firmware, workdir)
                        ap.start()
                    print(f"flying {label}, --move {kind} {profile or ''} ...", file=sys.stderr, flush=True)
                    name = label + kind_label(kind, profile)
                    rows[name], lat_rows[name] = fly_mavlink(ap.url, kind, profile)
            finally:
                if ap is not None:
                    ap.release()
            v = SimVehicle(tmp, len(rows), firmware=firmware, speedup=10.0)
            try:
                for kind, profile in MOVE_KINDS[:2]:
                    print(f"flying mavsim ({firmware}), --move {kind} ...", file=sys.stderr, flush=True)
                    name = f"mavsim --firmware {firmware}" + kind_label(kind, profile)
                    rows[name], lat_rows[name] = fly_mavlink(v.url, kind, profile)
            finally:
                v.stop()
    from uavq_cli.config import DEFAULT_TAU_S

    rows[f"kinematic sim, τ = {DEFAULT_TAU_S:g} s (default)"] = fly_kinematic(DEFAULT_TAU_S)
    rows[f"kinematic sim, τ = {DEFAULT_TAU_S:g} s (default), trajectory"] = fly_kinematic(DEFAULT_TAU_S, "trajectory")
    ref = rows["ArduCopter 4.7 SITL"]
    target = (med(ref, "t_in_s"), med(ref, "flight_s"))
    taus = [round(0.2 + 0.05 * i, 2) for i in range(57)]  # 0.2 .. 3.0 s

    def cost(tau: float) -> float:
        st = fly_kinematic(tau)
        return (med(st, "t_in_s") - target[0]) ** 2 + (med(st, "flight_s") - target[1]) ** 2

    best = min(taus, key=cost)
    rows[f"kinematic sim, τ = {best:g} s (fitted to ArduCopter)"] = fly_kinematic(best)

    lines = [
        "# uavq's flight on the real autopilots, beside its simulators\n",
        f"Measured by `make sitl-fit` (bench/sitl_fit.py) on {time.strftime('%Y-%m-%d', time.gmtime())}: the same "
        f"{len(MOVES)} one-cell moves (1 m, d = 0.3 m, dwell 0.2 s) back and forth along both "
        "grid axes on each vehicle, after the takeoff: rows without a suffix fly the paper's PD (Kp 0.8, Kd 0.9, "
        "1 m/s clamp), rows marked *trajectory* fly `--move trajectory` (minimum-jerk profile inside --max-speed "
        "1 m/s and --max-accel 2 m/s², streamed as position + velocity + acceleration setpoints, on ArduCopter "
        f"{SETPOINT_LEAD_S['ardupilot']:g} s ahead of the vehicle's clock with no acceleration, on PX4 "
        f"{SETPOINT_LEAD_S['px4']:g} s ahead with its position trimmed by the integral of the vehicle's lag behind "
        f"it at {SETPOINT_TRIM['px4'][0]:g}/s), "
        "rows marked *(trapezoid)* the same with the trapezoid profile in its place "
        "(measured beside it, not flown by uavq). Times are vehicle time; medians, with p90 where the spread "
        "matters. ArduCopter SITL ran at 10×, PX4 SITL at 4×, mavsim at 10× real time.\n",
        "| vehicle | time to inside d (s) | move flight time, median / p90 (s) | overshoot, median / max (m) "
        "| off the track, median / max (m) | control ticks = setpoints sent (Hz, vehicle time) |",
        "|---|---|---|---|---|---|",
    ]
    for label, st in rows.items():
        lines.append(f"| {label} | {med(st, 't_in_s'):.2f} | {med(st, 'flight_s'):.2f} / {p90(st, 'flight_s'):.2f} "
                     f"| {med(st, 'overshoot_m'):.3f} / {max(s['overshoot_m'] for s in st):.3f} "
                     f"| {med(st, 'cross_m'):.3f} / {max(s['cross_m'] for s in st):.3f} "
                     f"| {med(st, 'rate_hz'):.1f} |")
    lines += ["", "Command latencies, vehicle seconds from sending the command to its confirmation (COMMAND_ACK, "
              "then the HEARTBEAT for a mode change); the last row is from the arm command to hovering at 1 m:\n",
              "| vehicle | " + " | ".join(sorted({k for v in lat_rows.values() for k in v})) + " |",
              "|---|" + "---|" * len({k for v in lat_rows.values() for k in v})]
    keys = sorted({k for v in lat_rows.values() for k in v})
    for label, lat in lat_rows.items():
        lines.append(f"| {label} | " + " | ".join(f"{lat[k]:.2f}" if k in lat else "—" for k in keys) + " |")
    lines += ["", f"Fitted: the kinematic simulator's lag that best matches ArduCopter's time to d and flight time "
              f"is τ = {best:g} s (least squares over τ = 0.2 … 3.0 s in 0.05 s steps).\n",
              "Control ticks are the LOCAL_POSITION_NED samples the PID ran on (uavq asks for 20 Hz). On a machine "
              "too loaded to keep up with a sped-up SITL the loop falls to about 9 Hz of vehicle time; the moves "
              "then get faster and overshoot (one such run fitted τ = 0.45 s), so fit on a quiet machine.\n"]
    text = "\n".join(lines)
    print(text)
    if out:
        out.write_text(text)
        print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
