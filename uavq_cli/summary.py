"""What a session amounts to, as plain data: its status, the sessions under a root, its history as a
table, its Q-table by cell, a flown policy. The CLI renders these; tests and other tools call them
without the CLI.

Never prints. Every function takes a loaded :class:`uavq_cli.session.Session` (or a root) and returns
lists, dicts or dataclasses of plain values.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional, Sequence

from .errors import UavqError
from .grid import ACTION_NAMES, GREEDY_CHECK_MAX_CELLS, Grid, format_cell
from .records import EpisodeSummary
from .session import JOURNAL_FILE, list_sessions, open_session


def _proof_data(s) -> dict | None:
    p = s.proof()
    if p is None:
        return None
    return {"proved": p.proved, "after_moves": p.after_moves, "steps": p.steps}


def status_data(s) -> dict:
    """The status of a loaded session as plain data (also ``uavq status --json``)."""
    from .qlearning import epsilon_at

    first, conv_at = s.convergence()
    big = s.grid.n_cells > GREEDY_CHECK_MAX_CELLS
    cfg = s.config
    lv = cfg.learning
    data = {
        "session": s.name,
        "path": str(s.path),
        "grid": {"width": s.grid.width, "height": s.grid.height, "start": list(s.grid.start),
                 "goal": list(s.grid.goal), "obstacles": [list(o) for o in sorted(s.grid.obstacles)]},
        "backend": cfg.backend,
        "epsilon": lv.epsilon,
        "epsilon_decay": lv.epsilon_decay,
        "epsilon_min": lv.epsilon_min,
        "epsilon_now": epsilon_at(lv.epsilon, lv.epsilon_decay, lv.epsilon_min, s.episode),  # the next step's
        "alpha": lv.alpha,
        "gamma": lv.gamma,
        "seed": lv.seed,
        "episodes_completed": len(s.episodes),
        "episode_steps": [e.steps for e in s.episodes],
        "episode_returns": [e.ret for e in s.episodes],
        "episode_flight_time_s": [round(e.flight_time_s, 3) for e in s.episodes],
        "total_steps": s.total_steps,
        "total_flight_time_s": round(s.total_flight_s, 3),
        "in_progress": None if s.k == 0 else {"episode": s.episode, "steps": s.k, "cell": list(s.cell)},
        "current_cell": list(s.cell),
        # "converged" is train-episode's --until-converged: optimal --patience episodes in a row; here it is
        # whether the greedy policy is optimal now, and since which episode it has been after every one
        "greedy_optimal": None if big else bool(s.greedy_optimal_now()),
        "greedy_optimal_since_episode": conv_at,
        "first_optimal_episode": first,
        "shortest_path_steps": None if big else s.grid.shortest_path_steps(),
        "warnings": list(s.warnings),
        "planning": {"mode": cfg.planning.mode, "steps": cfg.planning.steps},
        # with planning: whether the flown moves prove the greedy path optimal (null for the paper's algorithm)
        "proof": _proof_data(s),
        # asdict, not model_dump: a read that trusts its config imports no validation machinery
        "warm_start": None if cfg.warm_start is None else asdict(cfg.warm_start),
    }
    if s.grid.dims == 3:  # a room with levels (the 2-D room's status has no such keys)
        g = cfg.grid
        data["grid"].update(levels=g.levels, level_altitudes_m=[g.level_altitude_m(z) for z in range(1, g.levels + 1)],
                            level_spacing_m=g.level_spacing_m, floor_m=g.floor_m, ceiling_m=g.ceiling_m)
    if cfg.backend == "mavlink" or cfg.mavlink.connect:
        from .drone.room import mapping_summary, room_from_config  # grid ↔ local NED (no pymavlink)

        m = cfg.mavlink
        data["mavlink"] = {"connect": m.connect, "gps_origin": list(m.gps_origin), "mocap": m.mocap}
        if m.mocap:
            data["mavlink"].update(mocap_body=m.mocap_body, mocap_frame=m.mocap_frame,
                                   mocap_timeout_s=m.mocap_timeout_s, mocap_min_rate_hz=m.mocap_min_rate_hz,
                                   mocap_jump_m=m.mocap_jump_m)
        data["mapping"] = room_from_config(cfg).describe()
        data["mapping_text"] = mapping_summary(cfg)
    # the keys' old names, for scripts written before the rename (deprecated: docs/guide.md)
    data["converged"], data["converged_at_episode"] = data["greedy_optimal"], data["greedy_optimal_since_episode"]
    return data


def optimal_streak(episodes: Sequence[EpisodeSummary]) -> int:
    """How many episodes in a row, counting back from the last, the greedy policy was optimal after."""
    run = 0
    for e in reversed(episodes):
        if not e.greedy_optimal:
            break
        run += 1
    return run


@dataclass
class SessionSummary:
    """One row of ``uavq list``."""
    name: str
    episodes: Optional[int] = None
    steps: Optional[int] = None
    greedy_optimal: Optional[bool] = None  # the greedy policy optimal now; None: too large to check, or damaged
    backend: Optional[str] = None
    last_trained: Optional[str] = None    # ISO 8601 UTC of the last committed step; None: never trained
    problem: Optional[str] = None         # why the session could not be read


def summarize_sessions(root: Path) -> list[SessionSummary]:
    """Every session under ``root``, sorted by name; a damaged one is listed with its problem."""
    out = []
    for name in list_sessions(root):
        row = SessionSummary(name)
        try:
            s = open_session(root, name)
        except UavqError as exc:
            row.problem = str(exc)
            out.append(row)
            continue
        try:
            row.episodes, row.steps, row.backend = len(s.episodes), s.total_steps, s.config.backend
            if s.grid.n_cells <= GREEDY_CHECK_MAX_CELLS:
                row.greedy_optimal = bool(s.greedy_optimal_now())
            journal = s.path / JOURNAL_FILE
            if s.total_steps and journal.exists():
                row.last_trained = datetime.fromtimestamp(journal.stat().st_mtime, timezone.utc) \
                    .isoformat(timespec="seconds")
        finally:
            s.close()
        out.append(row)
    return out


STEP_COLUMNS = ["episode", "k", "x", "y", "action", "reward", "x2", "y2", "q", "done", "flight_s",
                "end_x_m", "end_y_m"]
# a room with levels: z beside x and y
STEP_COLUMNS_3D = ["episode", "k", "x", "y", "z", "action", "reward", "x2", "y2", "z2", "q", "done", "flight_s",
                   "end_x_m", "end_y_m", "end_z_m"]
EPISODE_COLUMNS = ["episode", "steps", "return", "flight_time_s", "greedy_optimal"]


def history_table(s, episodes: bool = False) -> tuple[list[str], list[list]]:
    """``(columns, rows)``: one row per committed step (:data:`STEP_COLUMNS`), or with ``episodes`` one per
    finished episode (:data:`EPISODE_COLUMNS`)."""
    if episodes:
        return EPISODE_COLUMNS, [[e.episode, e.steps, e.ret, round(e.flight_time_s, 6),
                                  e.greedy_optimal] for e in s.episodes]
    if s.grid.dims == 3:
        names = s.grid.action_names
        return STEP_COLUMNS_3D, [[r.episode, r.k, *r.s, names[r.a], r.r, *r.s2, r.q, r.done, r.flight_s,
                                  *r.vehicle.pos_m] for r in s.read_steps()]
    return STEP_COLUMNS, [[r.episode, r.k, r.s[0], r.s[1], ACTION_NAMES[r.a], r.r, r.s2[0], r.s2[1], r.q, r.done,
                           r.flight_s, r.vehicle.pos_m[0], r.vehicle.pos_m[1]] for r in s.read_steps()]


def q_table_data(grid: Grid, q) -> dict:
    """The Q-table as ``{"actions": [...], "q": {"x,y": [Q per action]}}``, row by row from y = 1 (a room
    with levels: ``"x,y,z"`` keys and six actions, level by level from z = 1)."""
    if grid.dims == 3:
        return {"actions": list(grid.action_names),
                "q": {format_cell(c): [float(v) for v in q[grid.index(c)]] for c in _all_cells(grid)}}
    return {"actions": list(ACTION_NAMES),
            "q": {format_cell((x, y)): [float(v) for v in q[x - 1, y - 1]]
                  for y in range(1, grid.height + 1) for x in range(1, grid.width + 1)}}


def _all_cells(grid: Grid) -> list:
    """Every cell of a room with levels, obstacles too: level by level, row by row from y = 1."""
    return [(x, y, z) for z in range(1, grid.levels + 1) for y in range(1, grid.height + 1)
            for x in range(1, grid.width + 1)]


def policy_flight_data(grid: Grid, start, flight) -> dict:
    """A greedy-policy flight (``uavq_cli.training.fly_policy``'s result) from ``start`` as plain data:
    the path, actions, steps against the shortest path, flight times."""
    steps = len(flight.actions)
    shortest = grid.shortest_path_steps(start)
    return {"from": list(start), "path": [list(c) for c in flight.cells],
            "actions": [grid.action_names[a] for a in flight.actions], "steps": steps,
            "shortest_path_steps": shortest, "optimal": steps == shortest,
            "flight_times_s": [round(t, 3) for t in flight.flight_times_s],
            "total_flight_time_s": round(sum(flight.flight_times_s), 3)}
