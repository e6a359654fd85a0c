"""The room as a Gymnasium environment that flies every step: ``uavq/Room-v0`` (``pip install 'uavq[gym]'``).

    import gymnasium as gym
    import uavq_cli.env  # registers uavq/Room-v0

    env = gym.make("uavq/Room-v0", grid="5x5", flight="sim")

- **Observations** are the cell the UAV hovers over, ``Discrete(cells)``, numbered as the Q-table's cell axes
  in C order (:meth:`RoomEnv.cell_of` and ``info["cell"]`` give the cell); **actions** North, West, South,
  East (a room with levels adds Up and Down: ``Discrete(6)``); **rewards** the paper's (+100 at the goal, −1
  for every other step); ``terminated`` at the goal, ``truncated`` by the step limit ``gymnasium.make`` puts on
  it (``max_episode_steps``, 200 unless told). The room, its moves and its rewards are the sessions' own:
  :meth:`uavq_cli.learner.Learner.transition`, not a copy.
- **flight**: ``"none"``, a move simply arrives (the tabular room alone, for fast agents); ``"sim"``, every
  move flown by the PID on the built-in simulator, as a session flies it; ``"mavlink"``, on a drone or an
  autopilot's SITL at ``connect`` (``reset`` takes off the first time and flies back to the start after;
  ``close`` lands). On the simulator ``reset(seed=...)`` starts afresh (the vehicle at rest over the start,
  its gusts and noise drawn from that seed); an unseeded reset flies back to the start, as a drone does.
- **session** ``(root, name)``: every transition is journalled into that uavq session (created with the
  environment's config if it does not exist; locked while the environment is open), one fsynced line a step
  (:func:`uavq_cli.training.commit_flown_step`), so an outside agent's flights survive any crash. The session
  learns the paper's Q-learning off-policy from them; ``uavq status``/``history``/``plot`` read it, and
  ``uavq init NAME --from-session`` warm-starts a new session from it. A reset before the goal is journalled
  as the episode starting over.

The room's settings: ``grid``/``start``/``goal``/``obstacles`` for the room, or ``config`` (a
:class:`~uavq_cli.config.SessionConfig`, or its dict) for everything (rewards, PID, simulator, MAVLink); the
room keywords override its grid. A bad value is :class:`~uavq_cli.errors.InvalidConfig` with one line.

A team of vehicles is :func:`parallel_env`, a PettingZoo ParallelEnv (``pip install 'uavq[pettingzoo]'``,
:mod:`uavq_cli.env_parallel`); this module imports without PettingZoo.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from .backend import make_backend, sim_levels_m
from .config import SessionConfig, build_config
from .errors import InvalidConfig
from .flight import Move
from .grid import Cell, format_cell, parse_room, room_center_m
from .learner import Learner, flat_cell
from .records import VehicleState

ENV_ID = "uavq/Room-v0"
DEFAULT_MAX_EPISODE_STEPS = 200
FLIGHTS = ("none", "sim", "mavlink")


def room_config(config: SessionConfig | dict | None = None, grid: Optional[str] = None,
                start: Optional[Sequence[int]] = None, goal: Optional[Sequence[int]] = None,
                obstacles: Optional[Sequence[Sequence[int]]] = None) -> SessionConfig:
    """A validated SessionConfig: ``config`` (default: the paper's) with the room keywords applied."""
    if isinstance(config, SessionConfig):
        data = config.model_dump(mode="json")
    else:
        data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in (config or {}).items()}
    g = data.setdefault("grid", {})
    if grid is not None:
        try:
            w, h, levels = parse_room(grid)
        except ValueError as exc:
            raise InvalidConfig(f"grid {exc}") from None
        g.update(width=w, height=h)
        if levels is None:
            g.pop("levels", None)
        else:
            g["levels"] = levels
        dims = 2 if levels is None else 3
        g["start"] = tuple(start) if start is not None else (1,) * dims
        g["goal"] = tuple(goal) if goal is not None else ((w, h) if levels is None else (w, h, levels))
        g.setdefault("obstacles", [])
    else:
        if start is not None:
            g["start"] = tuple(start)
        if goal is not None:
            g["goal"] = tuple(goal)
    if obstacles is not None:
        g["obstacles"] = [tuple(o) for o in obstacles]
    return build_config(data)


_COMPARED_SECTIONS = ("learning", "planning", "controller", "sim")  # (the room and rewards: warmstart.differences)


def _settings_differences(session_cfg: SessionConfig, cfg: SessionConfig, asked) -> list[str]:
    """What the caller's ``config`` asked of the settings that shape learning and flying (α, γ, ε, seed,
    planning, PID, simulator) that the session, made before, holds otherwise, as phrases ``learning.alpha 0.1
    there, 0.5 here``: the session's own are what it journals with, so a difference is refused, never kept
    silently. A dict counts the keys it gives; a SessionConfig, every one. The flight settings (backend,
    mavlink) are the run's, not the session's."""
    if asked is None:
        return []
    given = asked.model_dump(mode="json") if isinstance(asked, SessionConfig) else asked
    there, here = session_cfg.model_dump(mode="json"), cfg.model_dump(mode="json")
    out = []
    for section in _COMPARED_SECTIONS:
        keys = given.get(section)
        if not isinstance(keys, dict):
            continue
        for key in sorted(keys):
            a, b = there.get(section, {}).get(key), here.get(section, {}).get(key)
            if a != b:
                out.append(f"{section}.{key} {a} there, {b} here")
    return out


def open_journal_session(session: tuple[str | Path, str], cfg: SessionConfig, flight: str,
                         asked: SessionConfig | dict | None = None):
    """The session ``(root, name)`` an environment journals into, opened for training (locked): created with
    ``cfg`` if it does not exist (a session ``flight="none"`` made says its moves were not flown: backend
    none); else it must be ``cfg``'s room and rewards, its team (vehicles, starts, separation), and hold the
    settings ``asked`` gives, or InvalidConfig with one line and the lock released."""
    from .session import create_session, open_for_training, session_dir
    from .team import vehicle_starts
    from .warmstart import differences

    root, name = Path(session[0]), session[1]
    if not session_dir(root, name).exists():
        create_session(root, name, cfg if flight != "none" else cfg.model_copy(update={"backend": "none"}))
    s = open_for_training(root, name)
    if s.n_vehicles != cfg.team.vehicles:
        n = s.n_vehicles
        s.close()
        if cfg.team.vehicles == 1:
            raise InvalidConfig(f"session '{name}' in {root} is a team of {n} vehicles; the Gymnasium environment "
                                f"journals one vehicle's session (a team's is uavq_cli.env.parallel_env's)")
        raise InvalidConfig(f"session '{name}' in {root} is {'one vehicle' if n == 1 else f'a team of {n} vehicles'}, "
                            f"not {cfg.team.vehicles}; journal into a new session")
    room = differences(s.config, cfg)  # the room and its rewards, as a warm start compares them
    unlike = room + _settings_differences(s.config, cfg, asked)
    if cfg.team.vehicles > 1:
        there, here = vehicle_starts(s.config), vehicle_starts(cfg)
        if there != here:
            unlike.append(f"starts {' '.join(map(format_cell, there))} there, {' '.join(map(format_cell, here))} here")
        if s.config.team.separation != cfg.team.separation:
            unlike.append(f"separation {s.config.team.separation} there, {cfg.team.separation} here")
    if unlike:
        s.close()
        what = "another room" if room else "made with other settings"
        raise InvalidConfig(f"session '{name}' in {root} is {what} ({'; '.join(unlike)}); journal into a new session")
    return s


class RoomEnv(gymnasium.Env):
    """The paper's room as a Gymnasium environment (see the module docstring)."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, grid: Optional[str] = None, start: Optional[Sequence[int]] = None,
                 goal: Optional[Sequence[int]] = None, obstacles: Optional[Sequence[Sequence[int]]] = None,
                 config: SessionConfig | dict | None = None, flight: str = "none", connect: Optional[str] = None,
                 session: Optional[tuple[str | Path, str]] = None, render_mode: Optional[str] = None):
        if flight not in FLIGHTS:
            raise InvalidConfig(f"flight {flight!r}: choose none, sim or mavlink")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidConfig(f"render_mode {render_mode!r}: choose ansi (or none)")
        cfg = room_config(config, grid, start, goal, obstacles)
        if flight == "mavlink":  # a journal session says where it was flown
            cfg = cfg.model_copy(update={"backend": "mavlink", "mavlink": cfg.mavlink.model_copy(
                update={"connect": connect or cfg.mavlink.connect})})
        self.config = cfg
        self.learner = Learner.of(self.config)  # the room's transition and reward: the sessions' own
        self.grid = self.learner.grid
        self.observation_space = spaces.Discrete(self.grid.n_cells)
        self.action_space = spaces.Discrete(self.grid.n_actions)
        self.render_mode = render_mode
        self.flight = flight
        self.session = None
        self.backend = None
        self._levels_m = sim_levels_m(self.config)
        self._cell: Optional[Cell] = None
        self._done = False
        self._episode, self._k = 0, 0
        self._vehicle: Optional[VehicleState] = None
        self.info_lines: list[str] = []  # what the backend said (takeoff, repositioning, landing)
        if session is not None:
            self.session = open_journal_session(session, self.config, flight, config)
            self.learner = self.session.learner  # the session's learner (its rewards, its planner and model)
        if flight != "none":
            try:
                self.backend = make_backend(self.config, flight, connect)
            except BaseException:
                self.close()  # the session's lock is not left held by an environment that never was
                raise

    # ------------------------------------------------------------------ the cells
    def obs_of(self, cell: Cell) -> int:
        """The observation of ``cell``."""
        return flat_cell(self.grid, cell)

    def cell_of(self, obs: int) -> Cell:
        """The cell of observation ``obs``."""
        return tuple(int(i) + 1 for i in np.unravel_index(int(obs), self.grid.shape))

    def _info(self, flight_s: float) -> dict[str, Any]:
        return {"cell": self._cell, "flight_s": flight_s}

    # ------------------------------------------------------------------ the Gymnasium API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if self.session is not None:
            self.session.restart_episode()  # an episode left before the goal starts over (journalled)
        if seed is not None and self.flight == "sim":
            # a seeded reset on the simulator starts afresh: the vehicle at rest over the start cell, its gusts
            # and position noise drawn from this seed (a real vehicle is wherever it is: it flies back)
            self.backend.seed, self._vehicle, self._episode = int(seed), None, 0
        self._episode += 1
        self._cell, self._k, self._done = self.grid.start, 0, False
        if self.backend is not None:  # take off, or fly back to the start: not a step
            self.backend.begin(self._cell, self._vehicle, self.info_lines.append)
        return self.obs_of(self._cell), self._info(0.0)

    def step(self, action):
        if self._cell is None or self._done:
            raise gymnasium.error.ResetNeeded("call reset() before step(), and again after an episode ends")
        a = int(action)
        if not self.action_space.contains(a):
            raise InvalidConfig(f"action {action!r} is not one of 0..{self.action_space.n - 1}")
        s = self._cell
        s2, r, done = self.learner.transition(s, a)
        if self.backend is not None:
            episode, k = (self.session.episode, self.session.k) if self.session is not None else (self._episode, self._k)
            move = self.backend.fly_move(s2, (episode, k))
            self._vehicle = VehicleState(move.end_pos_m, move.end_vel_mps)
        else:
            target = room_center_m(s2, self.config.grid.cell_size_m, self._levels_m)
            move = Move(target_m=target, flight_time_s=0.0, end_pos_m=target, end_vel_mps=(0.0,) * len(target))
        if self.session is not None:
            from .training import commit_flown_step

            commit_flown_step(self.session, s, a, s2, r, done, move)
        self._cell, self._k, self._done = s2, self._k + 1, done
        return self.obs_of(s2), float(r), bool(done), False, self._info(move.flight_time_s)

    def render(self):
        if self.render_mode != "ansi":
            return None
        g = self.grid
        levels = range(1, (g.levels or 1) + 1)
        blocks = []
        for z in levels:
            rows = []
            for y in range(g.height, 0, -1):
                row = ""
                for x in range(1, g.width + 1):
                    c = (x, y) if g.levels is None else (x, y, z)
                    row += ("U" if c == self._cell else "G" if c == g.goal else "S" if c == g.start
                            else "#" if not g.is_free(c) else ".")
                rows.append(row)
            blocks.append(("" if g.levels is None else f"level {z}\n") + "\n".join(rows))
        return "\n\n".join(blocks) + "\n"

    def close(self) -> None:
        backend, self.backend = self.backend, None
        try:
            if backend is not None:
                with backend:  # lands a vehicle still flying, then releases the link
                    backend.end(land=True)
        finally:
            if self.session is not None:
                self.session.checkpoint()
                self.session.close()
                self.session = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="uavq_cli.env:RoomEnv", max_episode_steps=DEFAULT_MAX_EPISODE_STEPS)


def team_config(config: SessionConfig | dict | None = None, grid: Optional[str] = None,
                start: Optional[Sequence[int]] = None, goal: Optional[Sequence[int]] = None,
                obstacles: Optional[Sequence[Sequence[int]]] = None, vehicles: Optional[int] = None,
                starts: Optional[Sequence[Sequence[int]]] = None, separation: Optional[int] = None) -> SessionConfig:
    """:func:`room_config` for a team: ``vehicles`` (default: ``config``'s team, else 2), every vehicle's start
    in ``starts`` (vehicle 1's first; it is the room's start) or, left out, vehicle 1's at ``start`` and the
    others spread over the room as ``uavq init --vehicles`` spreads them (:func:`uavq_cli.team.spread_starts`),
    ``separation`` K cells (default 1). A bad value is InvalidConfig with one line."""
    from .team import check_starts, spread_starts

    if starts is not None:
        if start is not None:
            raise InvalidConfig("give start (vehicle 1's, the others spread) or starts (every vehicle's), not both")
        starts = [tuple(int(x) for x in c) for c in starts]
        start = starts[0] if starts else None
    cfg = room_config(config, grid, start, goal, obstacles)
    team = cfg.team
    n = team.vehicles if vehicles is None and team.vehicles > 1 else (2 if vehicles is None else int(vehicles))
    sep = team.separation if separation is None else int(separation)
    room = cfg.grid.to_grid()
    try:
        if starts is None:
            starts = ([tuple(cfg.grid.start)] + [tuple(c) for c in team.starts] if team.vehicles == n
                      and vehicles is None else spread_starts(room, tuple(cfg.grid.start), n, sep))
        if len(starts) != n:
            raise ValueError(f"{n} vehicles need {n} starts, vehicle 1's first; {len(starts)} given")
        check_starts(room, starts, sep)
    except ValueError as exc:
        raise InvalidConfig(str(exc)) from None
    data = cfg.model_dump(mode="json")
    data["team"] = {"vehicles": n, "separation": sep, "starts": [list(c) for c in starts[1:]]}
    return build_config(data)


def parallel_env(grid: Optional[str] = None, vehicles: Optional[int] = None, flight: str = "none",
                 session: Optional[tuple[str | Path, str]] = None, **kwargs):
    """The room as a PettingZoo ParallelEnv whose agents are a team's vehicles, ``uav_1`` .. ``uav_N``
    (``pip install 'uavq[pettingzoo]'``): :class:`uavq_cli.env_parallel.TeamRoomEnv`, docs/gymnasium.md and
    docs/teams.md. ``kwargs``: ``start``/``starts``/``goal``/``obstacles``/``separation``/``config`` (as
    :func:`team_config`), ``max_cycles`` (rounds an episode may last, 200 unless told), ``render_mode``."""
    try:
        from .env_parallel import TeamRoomEnv
    except ImportError as exc:
        if not (exc.name or "").startswith("pettingzoo"):
            raise
        raise InvalidConfig("parallel_env needs PettingZoo: pip install 'uavq[pettingzoo]'") from None
    return TeamRoomEnv(grid=grid, vehicles=vehicles, flight=flight, session=session, **kwargs)
