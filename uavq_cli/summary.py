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


@dataclass(frozen=True)
class RoomStatus:
    """The room of a status: its size, start, goal and obstacles; with levels (None in the flat room) their
    altitudes, spacing, safe floor and ceiling."""

    width: int
    height: int
    start: tuple[int, ...]
    goal: tuple[int, ...]
    obstacles: list[tuple[int, ...]]
    levels: Optional[int] = None
    level_altitudes_m: Optional[list[float]] = None
    level_spacing_m: Optional[float] = None
    floor_m: Optional[float] = None
    ceiling_m: Optional[float] = None

    def to_json(self) -> dict:
        d = {"width": self.width, "height": self.height, "start": list(self.start), "goal": list(self.goal),
             "obstacles": [list(o) for o in self.obstacles]}
        if self.levels is not None:  # the flat room's status has no such keys
            d.update(levels=self.levels, level_altitudes_m=self.level_altitudes_m, level_spacing_m=self.level_spacing_m,
                     floor_m=self.floor_m, ceiling_m=self.ceiling_m)
        return d


@dataclass(frozen=True)
class InProgress:
    """The episode in progress: its number, the steps it has flown, the cell it is at."""

    episode: int
    steps: int
    cell: tuple[int, ...]


@dataclass(frozen=True)
class DroneStatus:
    """A session set up for a drone: the link, the no-GPS origin, the mocap settings, and the grid → room
    mapping (as numbers and in words)."""

    connect: Optional[str]
    gps_origin: tuple[float, float, float]
    mocap: Optional[str]
    mocap_body: Optional[str]
    mocap_frame: str
    mocap_timeout_s: float
    mocap_min_rate_hz: float
    mocap_jump_m: float
    mapping: dict
    mapping_text: str

    def to_json(self) -> dict:
        m = {"connect": self.connect, "gps_origin": list(self.gps_origin), "mocap": self.mocap}
        if self.mocap:
            m.update(mocap_body=self.mocap_body, mocap_frame=self.mocap_frame, mocap_timeout_s=self.mocap_timeout_s,
                     mocap_min_rate_hz=self.mocap_min_rate_hz, mocap_jump_m=self.mocap_jump_m)
        return m


@dataclass(frozen=True)
class SessionStatus:
    """What ``uavq status`` says of a session (:func:`session_status`); :meth:`to_json` is ``status --json``.
    ``greedy_optimal`` and ``shortest_path_steps`` are None in a room too large to check on a read;
    ``proof`` (:class:`uavq_cli.planning.Proof`) None for the paper's algorithm; ``drone`` None for a session
    of the simulator with no MAVLink URL."""

    session: str
    path: str
    room: RoomStatus
    backend: str
    epsilon: float
    epsilon_decay: float
    epsilon_min: float
    epsilon_now: float  # the next step's
    alpha: float
    gamma: float
    seed: int
    episodes: list[EpisodeSummary]
    total_steps: int
    total_flight_time_s: float
    in_progress: Optional[InProgress]
    current_cell: tuple[int, ...]
    greedy_optimal: Optional[bool]
    greedy_optimal_since_episode: Optional[int]
    first_optimal_episode: Optional[int]
    shortest_path_steps: Optional[int]
    warnings: list[str]
    planning_mode: str
    planning_steps: int
    proof: Optional[object]
    warm_start: Optional[dict]
    drone: Optional[DroneStatus]
    flight: Optional[object] = None  # :class:`uavq_cli.analysis.flight_time.FlightTime`
    vehicles: Optional[list[dict]] = None  # a team's: one row per vehicle (team_status); None alone
    team: Optional[dict] = None  # a team's separation and rule (docs/teams.md); None alone

    @property
    def episode_steps(self) -> list[int]:
        return [e.steps for e in self.episodes]

    def to_json(self) -> dict:
        p = self.proof
        data = {
            "session": self.session,
            "path": self.path,
            "grid": self.room.to_json(),
            "backend": self.backend,
            "epsilon": self.epsilon,
            "epsilon_decay": self.epsilon_decay,
            "epsilon_min": self.epsilon_min,
            "epsilon_now": self.epsilon_now,
            "alpha": self.alpha,
            "gamma": self.gamma,
            "seed": self.seed,
            "episodes_completed": len(self.episodes),
            "episode_steps": self.episode_steps,
            "episode_returns": [e.ret for e in self.episodes],
            "episode_flight_time_s": [round(e.flight_time_s, 3) for e in self.episodes],
            "total_steps": self.total_steps,
            "total_flight_time_s": round(self.total_flight_time_s, 3),
            # flown seconds in batteries, the move-time model, and what is left to fly (flight_time.py)
            "flight": None if self.flight is None else self.flight.to_json(),
            "in_progress": None if self.in_progress is None else {
                "episode": self.in_progress.episode, "steps": self.in_progress.steps,
                "cell": list(self.in_progress.cell)},
            "current_cell": list(self.current_cell),
            # "converged" is train-episode's --until-converged: optimal --patience episodes in a row; here it
            # is whether the greedy policy is optimal now, and since which episode it has been after every one
            "greedy_optimal": self.greedy_optimal,
            "greedy_optimal_since_episode": self.greedy_optimal_since_episode,
            "first_optimal_episode": self.first_optimal_episode,
            "shortest_path_steps": self.shortest_path_steps,
            "warnings": list(self.warnings),
            "planning": {"mode": self.planning_mode, "steps": self.planning_steps},
            # with planning: whether the flown moves prove the greedy path optimal (null for the paper's)
            "proof": None if p is None else {"proved": p.proved, "after_moves": p.after_moves, "steps": p.steps},
            "warm_start": self.warm_start,
        }
        if self.drone is not None:
            data["mavlink"] = self.drone.to_json()
            data["mapping"] = self.drone.mapping
            data["mapping_text"] = self.drone.mapping_text
        if self.vehicles is not None:
            data["vehicles"] = self.vehicles
            data["rounds"] = self.vehicles[0]["rounds"] if self.vehicles else 0
            data["team"] = self.team
        # the keys' old names, for scripts written before the rename (deprecated: docs/guide.md)
        data["converged"], data["converged_at_episode"] = self.greedy_optimal, self.greedy_optimal_since_episode
        return data


def session_status(s) -> SessionStatus:
    """The status of a loaded session."""
    from .analysis.flight_time import session_flight_time

    first, conv_at = s.convergence()
    big = s.grid.n_cells > GREEDY_CHECK_MAX_CELLS
    cfg = s.config
    lv, g = cfg.learning, cfg.grid
    levels = {} if g.levels is None else dict(
        levels=g.levels, level_altitudes_m=[g.level_altitude_m(z) for z in range(1, g.levels + 1)],
        level_spacing_m=g.level_spacing_m, floor_m=g.floor_m, ceiling_m=g.ceiling_m)
    room = RoomStatus(s.grid.width, s.grid.height, tuple(s.grid.start), tuple(s.grid.goal), sorted(s.grid.obstacles),
                      **levels)
    drone = None
    if cfg.backend == "mavlink" or cfg.mavlink.connect:
        from .drone.room import mapping_summary, room_from_config  # grid ↔ local NED (no pymavlink)

        m = cfg.mavlink
        drone = DroneStatus(m.connect, tuple(m.gps_origin), m.mocap, m.mocap_body, m.mocap_frame, m.mocap_timeout_s,
                            m.mocap_min_rate_hz, m.mocap_jump_m, room_from_config(cfg).describe(), mapping_summary(cfg))
    return SessionStatus(
        session=s.name, path=str(s.path), room=room, backend=cfg.backend,
        epsilon=lv.epsilon, epsilon_decay=lv.epsilon_decay, epsilon_min=lv.epsilon_min,
        epsilon_now=s.learner.epsilon_at(s.episode),
        alpha=lv.alpha, gamma=lv.gamma, seed=lv.seed, episodes=list(s.episodes), total_steps=s.total_steps,
        total_flight_time_s=s.total_flight_s,
        in_progress=None if s.k == 0 else InProgress(s.episode, s.k, tuple(s.cell)), current_cell=tuple(s.cell),
        greedy_optimal=None if big else bool(s.greedy_optimal_now()), greedy_optimal_since_episode=conv_at,
        first_optimal_episode=first, shortest_path_steps=None if big else s.grid.shortest_path_steps(dist=s.distances),
        warnings=list(s.warnings), planning_mode=cfg.planning.mode, planning_steps=cfg.planning.steps,
        proof=s.proof(),
        # asdict, not model_dump: a read that trusts its config imports no validation machinery
        warm_start=None if cfg.warm_start is None else asdict(cfg.warm_start), drone=drone,
        flight=session_flight_time(s), vehicles=team_status(s),
        team=None if s.n_vehicles == 1 else {"separation": cfg.team.separation, "rule": cfg.team.rule})


def team_status(s) -> Optional[list[dict]]:
    """A team's vehicles (docs/teams.md), one dict each: its number, start, episode, steps into it, the cell it
    holds, whether it is flying back to its start, the episodes it finished, and (``lost``) its latest loss if it
    has not flown since; None for one vehicle."""
    if s.n_vehicles == 1:
        return None
    done = [0] * s.n_vehicles
    for e in s.episodes:
        done[e.vehicle - 1] += 1
    return [{"vehicle": v, "start": list(t.start), "episode": t.episode, "steps": t.k, "cell": list(t.cell),
             "returning": t.returning, "episodes_completed": done[v - 1], "rounds": s.round,
             **({"lost": s.lost[v]} if v in s.lost else {})}
            for v, t in enumerate(s.tracks, 1)]


def status_data(s) -> dict:
    """``uavq status --json`` of a loaded session: :func:`session_status` as plain data."""
    return session_status(s).to_json()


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
    finished episode (:data:`EPISODE_COLUMNS`); a team's rows start with a ``vehicle`` column (docs/teams.md)."""
    team = s.n_vehicles > 1

    def cols(columns):
        return ["vehicle", *columns] if team else columns

    def who(tag):
        return [] if tag is None else [tag if isinstance(tag, int) else tag.vehicle]

    if episodes:
        return cols(EPISODE_COLUMNS), [[*who(e.vehicle), e.episode, e.steps, e.ret, round(e.flight_time_s, 6),
                                        e.greedy_optimal] for e in s.episodes]
    if s.grid.dims == 3:
        names = s.grid.action_names
        return cols(STEP_COLUMNS_3D), [[*who(r.team), r.episode, r.k, *r.s, names[r.a], r.r, *r.s2, r.q, r.done,
                                        r.flight_s, *r.vehicle.pos_m] for r in s.read_steps()]
    return cols(STEP_COLUMNS), [[*who(r.team), r.episode, r.k, r.s[0], r.s[1], ACTION_NAMES[r.a], r.r, r.s2[0], r.s2[1],
                                 r.q, r.done, r.flight_s, r.vehicle.pos_m[0], r.vehicle.pos_m[1]] for r in s.read_steps()]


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
