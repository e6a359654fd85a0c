"""Plain-text phrases the commands share: a sparkline, ε and planning in words, an episode's verdict.

No rich here: ``uavq status`` prints with these and must start fast.
"""

from __future__ import annotations

from typing import Sequence


SPARK = "▁▂▃▄▅▆▇█"


def metres_text(value: float) -> str:
    """A length in metres to the centimetre, ``0.00`` for a value that rounds to zero (never ``-0.00``)."""
    text = f"{value:.2f}"
    return "0.00" if text == "-0.00" else text


def sparkline(values: Sequence[float], width: int = 60) -> str:
    """Values as a one-line bar chart, the most recent ``width`` of them."""
    vals = list(values)[-width:]
    if not vals:
        return ""
    lo, hi = min(vals), max(vals)
    span = (hi - lo) or 1.0
    return "".join(SPARK[min(len(SPARK) - 1, int((v - lo) / span * (len(SPARK) - 1) + 0.5))] for v in vals)


def epsilon_text(epsilon: float, decay: float, floor: float, now: float | None = None) -> str:
    """``0.5``, or for a decaying ε ``0.5×0.93^(e−1) ≥ 0.05 (now 0.12)``."""
    if decay == 1.0:
        return f"{epsilon:g}"
    text = f"{epsilon:g}×{decay:g}^(e−1)" + (f" ≥ {floor:g}" if floor > 0 else "")
    return text + (f" (now {now:.3g})" if now is not None else "")


def planning_text(mode: str, steps: int) -> str:
    """``sweep, value iteration on the learned model`` etc. (status and init)."""
    if mode == "none":
        return "none (the paper's Q-learning)"
    if mode == "dyna":
        return f"dyna, {steps} replayed updates per flown step"
    if mode == "rmax":
        return "rmax, R-max exploration (untried moves valued as if they reached the goal) after every flown step"
    if steps == 0:
        return "sweep, value iteration on the learned model after every flown step"
    return f"sweep, up to {steps} prioritized backups per flown step"


def proof_text(p) -> str:
    """A session's proof verdict (``Session.proof``) in one phrase, for status, train-episode and the live view."""
    if p.proved:
        return (f"proved optimal after {plural(p.after_moves, 'move')}: no further flight can improve it "
                f"({plural(p.steps, 'step')} from the start)")
    return "not proved yet: an untried move could still lead to a shorter path"


def warm_start_text(ws) -> str:
    return (f"from session {ws['session']} ({plural(ws['total_steps'], 'step')}, {plural(ws['episodes'], 'episode')}, "
            f"{plural(ws['transitions'], 'transition')}, backend {ws['backend']}, planning {ws['planning']})")


def episode_line(e) -> str:
    """One finished episode's verdict (an :class:`~uavq_cli.records.EpisodeSummary`), the same with and
    without the live view."""
    who = "" if getattr(e, "vehicle", None) is None else f"vehicle {e.vehicle} "
    return (f"{who}episode {e.episode}: {plural(e.steps, 'step')}, return {e.ret:.0f}, flight {e.flight_time_s:.1f} s, "
            f"greedy policy {'optimal' if e.greedy_optimal else 'not optimal yet'}")


def battery_text(flight_s: float) -> str:
    """``0.37 of a 352 s battery``: flight seconds under the battery model (:mod:`uavq_cli.analysis.flight_time`)."""
    from ..analysis.flight_time import BATTERY_FLIGHT_S, batteries

    return f"{batteries(flight_s):.2f} of a {BATTERY_FLIGHT_S:.0f} s battery"


def flight_rows(f) -> list[tuple[str, str]]:
    """``status``'s rows of a session's flight time (a :class:`~uavq_cli.analysis.flight_time.FlightTime`): what
    was flown in batteries, the move-time model, and what is left to fly where an estimate can be made."""
    from ..analysis.flight_time import BATTERY_BASIS

    m, left = f.model, f.left
    rows = []
    if m is not None:
        per = "" if f.mean_move_s is None else f", {f.mean_move_s:.2f} s a move"  # the seconds: the total row's
        rows.append(("flown", f"{battery_text(round(f.flown_s, 3))}{per} (a battery: {BATTERY_BASIS})"))
        if f.vehicles_flown_s is not None:  # a team: that is every vehicle's together; each has a battery of its own
            rows.append(("each vehicle", "; ".join(f"vehicle {v} {battery_text(round(s, 3))}"
                                                   for v, s in enumerate(f.vehicles_flown_s, 1))))
        rows.append(("move model", f"--move {m.move}: {m.median_s:.2f} s median, {m.mean_s:.2f} s mean a move, "
                                   f"{m.refused_s:.2f} s a refused one ({m.source})"))
    if left.moves is None:
        rows.append(("left to fly", left.basis))
    elif m is None or left.moves == 0:
        rows.append(("left to fly", f"{plural(left.moves, 'move')} ({left.basis})"))
    else:
        refused = f" ({left.refused} refused by a wall or an obstacle)" if left.refused else ""
        rows.append(("left to fly", f"{plural(left.moves, 'move')}{refused}, about {f.left_s:.0f} s at the model's "
                                    f"times: {battery_text(f.left_s)} ({left.basis})"))
    return rows


def plural(count: int, noun: str) -> str:
    """``1 step``, ``2 steps``."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def size_text(g) -> str:
    """``5x5``, or ``5x5x3`` for a room with levels (``g``: a GridConfig or a Grid)."""
    levels = getattr(g, "levels", None)
    return f"{g.width}x{g.height}" + ("" if levels is None else f"x{levels}")


def levels_text(g, label: bool = True) -> str:
    """Where a room's levels fly (``g``: a GridConfig with levels); ``label``: begin with the word "levels"."""
    alts = [g.level_altitude_m(z) for z in range(1, g.levels + 1)]
    shown = ", ".join(f"{a:g}" for a in alts) if len(alts) <= 6 else f"{alts[0]:g} … {alts[-1]:g}"
    return (f"{'levels ' if label else ''}{g.levels} at {shown} m above the floor ({g.level_spacing_m:g} m apart); "
            f"safe floor {g.floor_m:g} m, ceiling {g.ceiling_m:g} m")
