"""Flight time, counted in batteries: the battery model, the move-time model, and what a session has flown and
has left to fly (``uavq status``, the live view, ``reproduce --move``).

The battery model: a battery is :data:`BATTERY_FLIGHT_S` seconds of flight in the room whatever the moves are,
the :data:`MOVES_PER_BATTERY` moves one battery of ArduCopter SITL flew in the 5x5 room (issue 8) times
ArduCopter SITL's median PID move at 1x (3.20 s, docs/sitl-fit.md). A trajectory move tilts at most ~11° at
2 m/s² (2 % more thrust than a hover), counted the same.

The move-time model: the simulator's flight seconds of chained moves of a seeded walk of the room
(:func:`uavq_cli.sim.sample_move_times`), flown the way the session's ``--move`` says. A session does not record
its autopilot's firmware, so a MAVLink session's estimate uses the simulator's model too, and says so.

What is left (:func:`session_flight_time`): the moves ``train-episode --until-converged`` (at the default
patience) would fly from where the session is, found by going on with its learning without flight
(:func:`moves_left`: a copy of its Q-table, model and random stream through the learner's own steps; nothing
learned depends on how a move is flown, so this is the moves that command will fly, on the simulator and on
a drone alike), each at the move-time model's time. Where that cannot be done cheaply on a read, no estimate
is made and the reason is given.

Never prints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

MOVES_PER_BATTERY = 110  # one battery of ArduCopter SITL flying the 5x5 room (issue 8)
PID_MOVE_S_ARDUCOPTER_SITL = 3.20  # ArduCopter SITL's median PID move at 1x, 1 m cells (docs/sitl-fit.md)
BATTERY_FLIGHT_S = MOVES_PER_BATTERY * PID_MOVE_S_ARDUCOPTER_SITL
BATTERY_BASIS = f"{MOVES_PER_BATTERY} moves x {PID_MOVE_S_ARDUCOPTER_SITL:g} s, ArduCopter SITL's median PID move"
MODEL_MOVES = 60  # moves of the seeded walk status's move-time model flies: the mean within 3 % of reproduce's 300
# status goes on with the learning (moves_left) of rooms up to 20x20 for at most 5,000 moves: 0.1 s on a loaded
# 2-core machine. Planning costs more a move (0.2 ms for rmax in 10x10, 0.6 ms for dyna with 10 steps): with it,
# rooms up to 10x10 and at most 10,000 / max(10, planning steps) moves, about half a second at the most.
REPLAY_MAX_CELLS = 400
REPLAY_MAX_MOVES = 5_000
REPLAY_PLANNED_MAX_CELLS = 100
REPLAY_PLANNED_WORK = 10_000
UNTIL_CONVERGED_EPISODES = 1000  # train-episode --until-converged flies at most so many episodes


def battery_model() -> dict:
    """The battery model as plain data, for every ``--json`` that counts batteries."""
    return {"flight_s_per_battery": round(BATTERY_FLIGHT_S, 3), "basis": BATTERY_BASIS}


def batteries(flight_s: float) -> float:
    """``flight_s`` as a fraction of batteries (not rounded up)."""
    return flight_s / BATTERY_FLIGHT_S


@dataclass(frozen=True)
class MoveModel:
    """The median and mean cell-to-cell move of the move-time model for one ``--move``, a refused move's time (a
    wall or an obstacle: the vehicle stays and settles for the dwell), and where they were measured."""

    move: str
    median_s: float
    mean_s: float
    p90_s: float
    refused_s: float
    moves_sampled: int
    source: str

    def to_json(self) -> dict:
        return {"move": self.move, "median_s": round(self.median_s, 3), "mean_s": round(self.mean_s, 3),
                "p90_s": round(self.p90_s, 3), "refused_s": round(self.refused_s, 3),
                "moves_sampled": self.moves_sampled, "source": self.source}


def move_model(cfg) -> MoveModel:
    """The move-time model of a session's config: its room and ``--move`` flown on the simulator (the session's
    lag τ, no gusts or noise)."""
    import numpy as np

    from ..backend import sim_levels_m
    from ..grid import room_center_m
    from ..pid import PID
    from ..sim import KinematicSim, fly_sim_move, sample_move_times

    g, ctl, levels_m = cfg.grid, cfg.controller, sim_levels_m(cfg)
    times = sample_move_times(g.to_grid(), ctl, cfg.sim, cfg.flight, g.cell_size_m, levels_m, moves=MODEL_MOVES)
    p90, med = np.percentile(times, [90, 50])
    here = room_center_m(tuple(g.start), g.cell_size_m, levels_m)  # a refused move: to where the vehicle is
    refused = fly_sim_move(KinematicSim(cfg.sim.tau_s, here), PID(ctl.kp, ctl.ki, ctl.kd, ctl.max_speed_mps,
                                                                   ctl.integral_limit_m_s),
                           here, ctl, flight=cfg.flight).flight_time_s
    why = "" if cfg.backend == "sim" else "; the session does not record its autopilot's firmware"
    return MoveModel(cfg.flight.move, float(med), float(np.mean(times)), float(p90), float(refused), MODEL_MOVES,
                     f"simulator (τ = {cfg.sim.tau_s:g} s, no gusts), {MODEL_MOVES} moves of a seeded walk of the "
                     f"room{why}")


@dataclass(frozen=True)
class MovesLeft:
    """The moves left until ``train-episode --until-converged`` stops: ``moves`` (None: no estimate), how many
    of them a wall or an obstacle refuses (``refused``), how it was found (``basis``) or why none could be made."""

    moves: Optional[int]
    basis: str
    refused: int = 0


def moves_left(s, patience: Optional[int] = None) -> MovesLeft:
    """The moves ``train-episode --until-converged --patience P`` would fly from where a loaded session is, found
    by going on with its learning without flight: from a copy of its Q-table, model and random stream, through
    the learner's own steps, to the stop that command would make (the flown moves prove the greedy path
    optimal, with planning, after any step; or P optimal episodes in a row; or its 1000 episodes). The session
    is not touched. At most :data:`REPLAY_MAX_MOVES` moves are gone through (with planning fewer, as it
    costs); beyond them, or in a room too large (:data:`REPLAY_MAX_CELLS`, with planning
    :data:`REPLAY_PLANNED_MAX_CELLS`), no estimate (None, with the reason)."""
    import copy

    from ..config import DEFAULT_PATIENCE
    from ..planning import proof
    from ..qlearning import draw_uniforms, greedy_is_optimal

    patience = DEFAULT_PATIENCE if patience is None else patience
    rule = f"train-episode --until-converged (patience {patience})"
    planned = s.model is not None
    if planned and s.proof(with_moves=False).proved:
        return MovesLeft(0, "the flown moves prove the greedy path optimal")
    flags = [e.greedy_optimal for e in s.episodes]

    def converged() -> bool:  # the patience rule (training.ConvergedFor), on the flags so far
        return len(flags) >= patience and all(flags[len(flags) - patience:])

    if s.k == 0 and converged():
        return MovesLeft(0, f"{rule} stops at once: the greedy policy was optimal after the last "
                            f"{_episodes(patience)}")
    if s.n_vehicles > 1:  # (the going-on below is one vehicle's learning, not a team's rounds)
        return MovesLeft(None, "no estimate for a team of vehicles yet: `uavq reproduce --vehicles N` measures "
                               "a team's moves to converge")
    grid = s.grid
    max_cells = REPLAY_PLANNED_MAX_CELLS if planned else REPLAY_MAX_CELLS
    if grid.n_cells > max_cells:
        return MovesLeft(None, f"no estimate: a room of more than {max_cells} cells"
                               + (" with planning" if planned else "") + " is not gone through on a read")
    budget = REPLAY_PLANNED_WORK // max(10, s.config.planning.steps) if planned else REPLAY_MAX_MOVES
    learner = copy.deepcopy(s.learner)  # its model and planner too: the session's stay as they are
    q, rng = s.q.copy(), copy.deepcopy(s.rng)
    start, dist = s.cell_index(grid.start), s.distances
    cell, episode, total = tuple(s.cell), s.episode, s.total_steps
    finished = moves = refused = 0
    while moves < budget:
        u_explore, u_pick = draw_uniforms(rng)
        a = learner.act(q, cell, learner.epsilon_at(episode), u_explore, u_pick)
        s2, r, done = learner.transition(cell, a)
        learner.apply(q, cell, a, s2, r, done, learner.update_value(q, cell, a, r, s2, done), total)
        total, moves, refused = total + 1, moves + 1, refused + (s2 == cell)
        if planned and proof(q.reshape(-1, grid.n_actions), learner.model, start, with_moves=False).proved:
            return MovesLeft(moves, f"going on from here without flight, the flown moves prove the greedy path "
                                    f"optimal after move {total}", refused)
        cell = s2
        if done:
            flags.append(greedy_is_optimal(q, grid, dist))
            episode, finished, cell = episode + 1, finished + 1, tuple(grid.start)
            if converged():
                return MovesLeft(moves, f"going on from here without flight, {rule} stops after move {total}",
                                 refused)
            if finished == UNTIL_CONVERGED_EPISODES:
                return MovesLeft(moves, f"going on from here without flight, {rule} ends its "
                                        f"{UNTIL_CONVERGED_EPISODES} episodes after move {total} unconverged",
                                 refused)
    return MovesLeft(None, f"no estimate: more than {budget} moves (going on from here without flight, {rule} had "
                           f"not stopped)")


def _episodes(n: int) -> str:
    return f"{n} episode{'' if n == 1 else 's'}"


@dataclass(frozen=True)
class FlightTime:
    """A session's flight time (:func:`session_flight_time`): what its journal's moves flew (a real
    vehicle's measured seconds, the simulator's simulated ones) and, where an estimate can be made, what is
    left to fly until ``train-episode --until-converged`` stops."""

    flown_s: float
    moves: int
    model: Optional[MoveModel]  # None: the session flies nothing (flight "none")
    left: MovesLeft
    # a team's: each vehicle's own flight seconds, its own battery's (flown_s is all of theirs); None alone
    vehicles_flown_s: Optional[tuple[float, ...]] = None

    @property
    def batteries_flown(self) -> float:
        return batteries(self.flown_s)

    @property
    def mean_move_s(self) -> Optional[float]:
        return self.flown_s / self.moves if self.moves else None

    @property
    def left_s(self) -> Optional[float]:
        """The moves left flown at the model's times: each cell-to-cell move its mean move (a sum of many
        moves: the mean, as reproduce's), each refused one its refused move."""
        left, m = self.left, self.model
        if left.moves is None or m is None:
            return None
        return (left.moves - left.refused) * m.mean_s + left.refused * m.refused_s

    def to_json(self) -> dict:
        left_s = self.left_s
        return {
            "battery_model": battery_model(),
            "flown_s": round(self.flown_s, 3), "moves_flown": self.moves,
            "flown_mean_move_s": None if self.mean_move_s is None else round(self.mean_move_s, 3),
            "batteries_flown": round(self.batteries_flown, 3),
            "move_model": None if self.model is None else self.model.to_json(),
            "left": {"moves": self.left.moves, "refused_moves": self.left.refused, "basis": self.left.basis,
                     "flight_s": None if left_s is None else round(left_s, 3),
                     "batteries": None if left_s is None else round(batteries(left_s), 3)},
            **({} if self.vehicles_flown_s is None else {"vehicles": [
                {"vehicle": v, "flown_s": round(f, 3), "batteries_flown": round(batteries(f), 3)}
                for v, f in enumerate(self.vehicles_flown_s, 1)]}),
        }


def session_flight_time(s) -> FlightTime:
    """The flight time of a loaded session (:class:`FlightTime`)."""
    model = None if s.config.backend == "none" else move_model(s.config)
    per_vehicle = None
    if s.n_vehicles > 1:  # each vehicle flies on its own battery: its finished episodes + this one
        per_vehicle = tuple(sum(e.flight_time_s for e in s.episodes if e.vehicle == v) + t.ep_flight_s
                            for v, t in enumerate(s.tracks, 1))
    return FlightTime(s.total_flight_s, s.total_steps, model, moves_left(s), per_vehicle)
