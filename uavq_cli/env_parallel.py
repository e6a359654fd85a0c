"""A team in the room as a PettingZoo ParallelEnv (``pip install 'uavq[pettingzoo]'``), made by
:func:`uavq_cli.env.parallel_env` (docs/gymnasium.md, docs/teams.md):

    from uavq_cli.env import parallel_env

    env = parallel_env(grid="5x5", vehicles=2, flight="sim", session=("sessions", "team"))
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: policy(obs[a]) for a in env.agents})

- **Agents** are the vehicles, ``uav_1`` .. ``uav_N``; vehicle v starts on the team's v-th start cell.
- **One step is one round**: every live agent's move is flown side by side (on the simulator, in simulated
  time), as a team's ``train-episode`` flies its rounds, and they are committed in the order they land.
- **Observations** are the agent's own cell, ``Discrete(cells)``, numbered as :class:`uavq_cli.env.RoomEnv`
  numbers them; the other vehicles' cells are not in it (the room's transition does not depend on them and
  the shared Q-table's state is the cell: the paper's); :meth:`TeamRoomEnv.state` gives every vehicle's cell.
- **Reservations**: the vehicles decide in the order a team's round does (the vehicles flying back to their
  starts first, then the agents by number); each reserves its target on top of its own cell. A move whose
  target is nearer than the separation to a cell another vehicle holds or reserved does not happen: the
  vehicle hovers where it is. That agent's reward is 0, its observation unchanged, ``info["moved"]`` False
  and ``info["blocked_by"]`` names the vehicles in the way; it is not a step (nothing is journalled, the
  episode's step count does not advance), and an agent should learn nothing from it, as the session learns
  nothing: every transition the session learns is the room's own. A move into a wall is never refused.
- **Rewards** the paper's (+100 at the goal, −1 for every other step); ``terminated`` at the goal, after
  which the agent leaves ``agents`` (PettingZoo's way) and its vehicle flies back to its start one cell a
  round, through the same reservations (journalled ``return`` moves, nothing learned); ``truncated`` for
  every agent still flying once the episode has lasted ``max_cycles`` rounds.
- **reset** starts every vehicle's episode over (a vehicle still on its way is journalled as a ``reset``)
  and flies each back to its start first, in rounds of return moves. ``reset(seed=...)`` on the simulator
  then puts the vehicles at rest over their starts with gusts and noise drawn from that seed; without a
  session it also starts the episodes' count afresh, so a seed gives the same flights (and, into a new
  session, the same journal) every time.
- **session** ``(root, name)``: a uavq team session (created with the environment's config when it does
  not exist), every committed move one fsynced journal line, so ``uavq status``/``history``/``check`` read
  what an outside learner did, and ``train-episode`` carries it on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .backend import make_backend, sim_levels_m
from .config import SessionConfig
from .env import DEFAULT_MAX_EPISODE_STEPS, FLIGHTS, open_journal_session, team_config
from .errors import InvalidConfig
from .flight import Move
from .grid import Cell, room_center_m
from .learner import Learner, flat_cell
from .records import VehicleState
from .team import refused_cells, step_toward, too_close, vehicle_starts
from .training import TeamMove, commit_round, plan_round


class TeamRoomEnv(ParallelEnv):
    """A team of vehicles learning one room, as a PettingZoo ParallelEnv (see the module docstring)."""

    metadata = {"name": "uavq_room_team_v0", "render_modes": ["ansi"], "render_fps": 4, "is_parallelizable": True}

    def __init__(self, grid: Optional[str] = None, vehicles: Optional[int] = None,
                 start: Optional[Sequence[int]] = None, starts: Optional[Sequence[Sequence[int]]] = None,
                 goal: Optional[Sequence[int]] = None, obstacles: Optional[Sequence[Sequence[int]]] = None,
                 separation: Optional[int] = None, config: SessionConfig | dict | None = None, flight: str = "none",
                 session: Optional[tuple[str | Path, str]] = None, max_cycles: int = DEFAULT_MAX_EPISODE_STEPS,
                 render_mode: Optional[str] = None):
        if flight not in FLIGHTS:
            raise InvalidConfig(f"flight {flight!r}: choose none, sim or mavlink")
        if flight == "mavlink":
            raise InvalidConfig("a team's parallel_env flies on the simulator for now: flight=\"sim\" or \"none\"")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidConfig(f"render_mode {render_mode!r}: choose ansi (or none)")
        self.config = team_config(config, grid, start, goal, obstacles, vehicles, starts, separation)
        self.learner = Learner.of(self.config)
        self.grid = self.learner.grid
        self.starts: list[Cell] = vehicle_starts(self.config)
        n = len(self.starts)
        self.possible_agents = [f"uav_{v}" for v in range(1, n + 1)]
        self.agents: list[str] = []
        self._observation_spaces = {a: spaces.Discrete(self.grid.n_cells) for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(self.grid.n_actions) for a in self.possible_agents}
        self.state_space = spaces.MultiDiscrete([self.grid.n_cells] * n)
        self.max_cycles = int(max_cycles)
        self.render_mode = render_mode
        self.flight = flight
        self.session = None
        self.backends = None  # one per vehicle (a Fleet), begun at the first reset
        self._begun = False
        self._levels_m = sim_levels_m(self.config)
        # every vehicle's own part: the cell it holds, its episode and step, where its simulator left it
        self._cells: list[Cell] = list(self.starts)
        self._episode, self._k = [1] * n, [0] * n
        self._vstate: list[Optional[VehicleState]] = [None] * n
        self._cycles = 0
        self.info_lines: list[str] = []  # what the backends said (take-off, landing)
        if session is not None:
            self.session = open_journal_session(session, self.config, flight, config)
            self.learner = self.session.learner
            for v, t in enumerate(self.session.tracks):
                self._cells[v], self._episode[v], self._k[v], self._vstate[v] = t.cell, t.episode, t.k, t.vehicle
        if flight != "none":
            try:
                self.backends = make_backend(self.config, flight)
                if n == 1:
                    self.backends = [self.backends]
            except BaseException:
                self.close()  # the session's lock is not left held by an environment that never was
                raise

    # ------------------------------------------------------------------ spaces and cells
    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]  # (one object per agent: seeding it sticks)

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    def obs_of(self, cell: Cell) -> int:
        """The observation of ``cell``."""
        return flat_cell(self.grid, cell)

    def cell_of(self, obs: int) -> Cell:
        """The cell of observation ``obs``."""
        return tuple(int(i) + 1 for i in np.unravel_index(int(obs), self.grid.shape))

    def state(self) -> np.ndarray:
        """Every vehicle's cell (as its observation), vehicle 1's first: the team's global state."""
        return np.array([self.obs_of(c) for c in self._cells], dtype=np.int64)

    @property
    def cells(self) -> list[Cell]:
        """The cell each vehicle holds, vehicle 1's first."""
        return list(self._cells)

    def _info(self, v: int, flight_s: float = 0.0, blocked_by: Optional[list[str]] = None) -> dict[str, Any]:
        info = {"cell": self._cells[v], "episode": self._episode[v], "step": self._k[v], "flight_s": flight_s,
                "moved": blocked_by is None}
        if blocked_by is not None:
            info["blocked_by"] = blocked_by
        return info

    # ------------------------------------------------------------------ a round
    def _fly(self, moves: list[TeamMove]) -> list[tuple[TeamMove, Move]]:
        """Fly a round's moves side by side (each on its vehicle's simulator; with no flight, a move simply
        arrives), then commit them in the order they land and take them on."""
        flown = []
        for m in moves:
            if self.backends is not None:
                tag = (self._episode[m.v], self._k[m.v]) if m.learning else (0, self._episode[m.v])
                move = self.backends[m.v].fly_move(m.s2, tag)
            else:
                c = room_center_m(m.s2, self.config.grid.cell_size_m, self._levels_m)
                move = Move(target_m=c, flight_time_s=0.0, end_pos_m=c, end_vel_mps=(0.0,) * len(c))
            flown.append((m, move))
        if self.session is not None:
            commit_round(self.session, flown, fresh=not self.session.pending)
        for m, move in flown:
            v = m.v
            self._cells[v], self._vstate[v] = m.s2, VehicleState(move.end_pos_m, move.end_vel_mps)
            if m.learning:
                self._k[v] += 1
                if m.done:
                    self._episode[v], self._k[v] = self._episode[v] + 1, 0
                    if len(self._cells) == 1:  # a vehicle alone is put back at its start (it flies straight back)
                        self._cells[v] = self.starts[v]
        return flown

    def _begin(self) -> None:
        """Take off (on the simulator: every vehicle placed where the session left it)."""
        for v in range(len(self._cells)):
            self.backends[v].begin(self._cells[v], self._vstate[v], self.info_lines.append)
        self._begun = True

    def _returning(self, v: int) -> bool:
        return self._k[v] == 0 and self._cells[v] != self.starts[v]

    def _return_moves(self, held: list[list[Cell]]) -> list[TeamMove]:
        """The next cell of every vehicle flying back to its start (decided first, in vehicle order), each
        reserving its target in ``held``: a team's flight back (:func:`uavq_cli.team.step_toward`)."""
        sep = self.config.team.separation
        out = []
        for v in range(len(self._cells)):
            if not self._returning(v):
                continue
            cell = self._cells[v]
            others = [c for w, cs in enumerate(held) if w != v for c in cs]
            a = step_toward(self.grid, cell, self.starts[v], refused_cells(others, sep, cell))
            if a is not None:
                s2 = self.grid.step(cell, a)
                held[v].append(s2)
                out.append(TeamMove(v, a, cell, s2, learning=False))
        return out

    def _fly_back(self) -> None:
        """Rounds of return moves until every vehicle holds its start (at a reset)."""
        limit = 2 * self.grid.n_cells + 20
        for _ in range(limit):
            if not any(self._returning(v) for v in range(len(self._cells))):
                return
            moves = self._return_moves([[c] for c in self._cells])
            if not moves:
                break
            self._fly(moves)
        if any(self._returning(v) for v in range(len(self._cells))):
            raise InvalidConfig("the team's vehicles hold each other's ways back to their starts")

    # ------------------------------------------------------------------ the PettingZoo API
    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        n = len(self._cells)
        if self.session is not None and self.session.pending:  # a round a kill interrupted: fly its rest
            moves = plan_round(self.session)
            for m in moves:  # (an outside agent chose them: no vehicle's stream was drawn)
                self.session.rewind_rng(m.v)
            if not self._begun and self.backends is not None:
                self._begin()
            self._fly(moves)
        fresh = seed is not None and self.session is None
        for v in range(n):
            if self._k[v] > 0:  # an episode left before the goal starts over (journalled)
                if self.session is not None:
                    self.session.restart_episode(v)
                self._k[v] = 0
                if n == 1:
                    self._cells[v] = self.starts[v]
        if fresh:  # no journal to follow on: the vehicles start afresh on their starts
            self._cells, self._episode = list(self.starts), [1] * n
        if self.backends is not None and not self._begun:
            self._begin()
        self._fly_back()
        if self.backends is not None and (seed is not None or n == 1):
            for v in range(n):
                if seed is not None and self.flight == "sim":  # at rest over the start, gusts and noise from seed
                    self.backends[v].seed, self._vstate[v] = int(seed), None
                self.backends[v].begin(self._cells[v], self._vstate[v], self.info_lines.append)
        self.agents = list(self.possible_agents)
        self._cycles = 0
        return ({a: self.obs_of(self._cells[v]) for v, a in enumerate(self.possible_agents)},
                {a: self._info(v) for v, a in enumerate(self.possible_agents)})

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise gymnasium.error.ResetNeeded("call reset() before step(), and again once every agent is done")
        unknown = [a for a in actions if a not in self.possible_agents]
        if unknown:
            raise InvalidConfig(f"no agent {unknown[0]!r}: the agents are {', '.join(self.possible_agents)}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise InvalidConfig(f"no action for {', '.join(missing)}: every live agent moves each step")
        index = {a: v for v, a in enumerate(self.possible_agents)}
        live = [index[a] for a in self.agents]
        sep = self.config.team.separation
        held = [[c] for c in self._cells]
        moves = self._return_moves(held)  # the vehicles flying back decide first
        blocked: dict[int, list[str]] = {}
        for v in live:
            name = self.possible_agents[v]
            a = actions[name]
            if isinstance(a, np.ndarray) and a.shape == ():
                a = a.item()
            if not self.action_space(name).contains(a):
                raise InvalidConfig(f"{name}'s action {actions[name]!r} is not one of 0..{self.grid.n_actions - 1}")
            a, cell = int(a), self._cells[v]
            s2, r, done = self.learner.transition(cell, a)
            if s2 != cell:
                near = [self.possible_agents[w] for w, cs in enumerate(held) if w != v and too_close(s2, cs, sep)]
                if near:  # the move does not happen: the vehicle hovers where it is
                    blocked[v] = near
                    continue
            held[v].append(s2)
            moves.append(TeamMove(v, a, cell, s2, r, done))
        episode, k = list(self._episode), list(self._k)  # (a move to the goal reports the episode it ended)
        flown = {m.v: (m, move) for m, move in self._fly(moves) if m.learning}
        self._cycles += 1
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        for v in live:
            name = self.possible_agents[v]
            obs[name] = self.obs_of(self._cells[v])
            if v in flown:
                m, move = flown[v]
                rewards[name], terms[name] = float(m.r), bool(m.done)
                infos[name] = self._info(v, move.flight_time_s)
                if m.done:
                    infos[name].update(episode=episode[v], step=k[v] + 1)
            else:
                rewards[name], terms[name] = 0.0, False
                infos[name] = self._info(v, 0.0, blocked[v])
            truncs[name] = not terms[name] and self._cycles >= self.max_cycles
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def render(self):
        if self.render_mode != "ansi":
            return None
        g = self.grid
        where = {c: str(v % 10) for v, c in reversed(list(enumerate(self._cells, 1)))}
        blocks = []
        for z in range(1, (g.levels or 1) + 1):
            rows = []
            for y in range(g.height, 0, -1):
                row = ""
                for x in range(1, g.width + 1):
                    c = (x, y) if g.levels is None else (x, y, z)
                    row += where.get(c) or ("G" if c == g.goal else "#" if not g.is_free(c) else ".")
                rows.append(row)
            blocks.append(("" if g.levels is None else f"level {z}\n") + "\n".join(rows))
        return "\n\n".join(blocks) + "\n"

    def close(self) -> None:
        backends, self.backends = self.backends, None
        try:
            if backends is not None:
                try:
                    if self._begun:
                        for be in backends:
                            be.end(land=True)
                finally:
                    for be in backends:
                        be.close()
        finally:
            if self.session is not None:
                self.session.checkpoint()
                self.session.close()
                self.session = None
