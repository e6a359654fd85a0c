"""The paper's Algorithm 1 (PID + Q-learning) over a durable session and any backend.

``train`` never prints: progress reaches the caller through a :class:`TrainingCallback` (Stable-Baselines3's
and Keras's callbacks are the model): ``on_begin``, ``on_move`` (a move about to be flown), ``on_step`` (it
was committed), ``on_episode``, ``on_info``, and ``stop_after_episode``, asked after every finished
episode (:class:`ConvergedFor` is the patience rule); ``fly_policy`` calls ``on_plan`` (the greedy path it
will fly), ``on_policy_step`` and ``on_info``. A step is committed (journalled and fsynced)
only after its move has been flown to arrival; a move that fails leaves the session exactly as it
was before the move, random generator included.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

from .backend import Backend
from .errors import InvalidConfig, MoveFailed, PolicyError, UavqError
from .grid import Cell, format_cell
from .qlearning import draw_uniforms, greedy_is_optimal, greedy_path
from .records import EpisodeSummary, StepRecord, StopReason, TrainEnd, VehicleState
from .session import Session, rng_state


@dataclass
class TrainResult:
    steps: int = 0
    episodes_finished: list[int] = field(default_factory=list)
    stopped: TrainEnd = TrainEnd.EPISODES


@dataclass(frozen=True)
class MoveStart:
    """A learning move about to be flown: from ``cell`` by ``action`` to ``target``, chosen under ``epsilon``."""

    cell: Cell
    action: int
    target: Cell
    epsilon: float


class TrainingCallback:
    """What :func:`train` and :func:`fly_policy` tell their caller as it happens. Override what you need;
    every method does nothing by default. They run on the training thread, between moves: keep them short."""

    def on_begin(self, session: Session) -> None:
        """Training starts (before the take-off)."""

    def on_move(self, session: Session, move: MoveStart) -> None:
        """A learning move is about to be flown (nothing is committed yet)."""

    def on_step(self, session: Session, record: StepRecord) -> None:
        """A step was committed: journalled, fsynced and applied."""

    def on_episode(self, session: Session, summary: EpisodeSummary) -> None:
        """An episode ended at the goal."""

    def on_info(self, text: str) -> None:
        """A line for the user: the backend's progress, a warning."""

    def stop_after_episode(self, session: Session) -> bool:
        """Asked after every finished episode (and once before the first move, at an episode's start):
        True ends training there (``TrainEnd.CONVERGED``)."""
        return False

    def on_plan(self, cells: Sequence[Cell], actions: Sequence[int]) -> None:
        """fly_policy: the greedy path it is about to fly."""

    def on_policy_step(self, cell: Cell, action: int, flight_s: float) -> None:
        """fly_policy: one move of the greedy path flown."""


class CallbackList(TrainingCallback):
    """Several callbacks as one: each is told everything, in order; training stops when any says stop."""

    def __init__(self, *callbacks: Optional[TrainingCallback]):
        self.callbacks = [c for c in callbacks if c is not None]

    def on_begin(self, session):
        for c in self.callbacks:
            c.on_begin(session)

    def on_move(self, session, move):
        for c in self.callbacks:
            c.on_move(session, move)

    def on_step(self, session, record):
        for c in self.callbacks:
            c.on_step(session, record)

    def on_episode(self, session, summary):
        for c in self.callbacks:
            c.on_episode(session, summary)

    def on_info(self, text):
        for c in self.callbacks:
            c.on_info(text)

    def stop_after_episode(self, session):
        return any([c.stop_after_episode(session) for c in self.callbacks])  # every one is asked

    def on_plan(self, cells, actions):
        for c in self.callbacks:
            c.on_plan(cells, actions)

    def on_policy_step(self, cell, action, flight_s):
        for c in self.callbacks:
            c.on_policy_step(cell, action, flight_s)


class ConvergedFor(TrainingCallback):
    """The patience rule: stop once the greedy policy was optimal after each of the last ``patience``
    episodes."""

    def __init__(self, patience: int):
        self.patience = patience

    def stop_after_episode(self, session: Session) -> bool:
        flags = [e.greedy_optimal for e in session.episodes[-self.patience:]]
        return len(flags) == self.patience and all(flags)


def converged_for(patience: int) -> ConvergedFor:
    """:class:`ConvergedFor` ``patience``."""
    return ConvergedFor(patience)


_QUIET = TrainingCallback()


class TrainingInterrupted(UavqError):
    """Training (or a policy flight) stopped by a failed move or Ctrl-C; the session holds every committed
    step. ``reason`` says why; ``safe`` is the failed move's word on the vehicle (False: its landing
    could not be confirmed, or a pilot, a failsafe or the autopilot has it), for the user's error line."""

    def __init__(self, message: str, reason: StopReason, safe: bool = True):
        super().__init__(message)
        self.reason = StopReason(reason)
        self.safe = safe


def _begin(backend: Backend, session: Session, info) -> None:
    """Take off (or take over) and fly to the session's cell: no learning step is in flight, so a
    failure here (low battery, fence, Ctrl-C) interrupts training like a failed move does."""
    try:
        backend.begin(session.cell, session.vehicle, info)
    except MoveFailed as exc:
        raise TrainingInterrupted(f"{exc}; no learning move was in flight", exc.reason, exc.safe) from None


def commit_flown_step(session: Session, s, a: int, s2, r: float, done: bool, move) -> StepRecord:
    """Learn from one flown move and make it durable: the learner's Q update (and, with planning, the table the
    step leaves, computed on a copy that goes live at the commit), the greedy policy judged at the goal, one
    journal record. Training and the Gymnasium environment's journal (:mod:`uavq_cli.env`) both commit here."""
    learner, grid, qs = session.learner, session.grid, session.q
    q_new = learner.update_value(qs, s, a, r, s2, done)
    planned = (learner.plan_step(qs, s, a, s2, r, done, q_new, session.total_steps)
               if learner.planner is not None else None)
    try:
        opt = None
        if done:  # judged as if committed, without touching the live table (a Ctrl-C may land here)
            opt = (greedy_is_optimal(planned.q, grid, session.distances) if planned is not None
                   else greedy_is_optimal(qs, grid, session.distances, override=(s, a, q_new)))
        record = StepRecord(episode=session.episode, k=session.k, s=s, a=a, r=r, s2=s2, q=q_new, done=done,
                            flight_s=round(move.flight_time_s, 6), trajectory=move.trajectory,
                            vehicle=VehicleState(move.end_pos_m, move.end_vel_mps),
                            rng=rng_state(session.rng), greedy_optimal=opt)
        session.commit_step(record, planned)
    except BaseException:
        if planned is not None:
            learner.discard(planned)  # no-op once committed
        raise
    return record


def train(session: Session, backend: Backend, episodes: int = 1, max_steps: Optional[int] = None,
          callback: Optional[TrainingCallback] = None, land: bool = True, stop_on_proof: bool = False) -> TrainResult:
    """Fly ``episodes`` episodes to the goal (the one in progress counts as the first), stopping early
    after ``max_steps`` steps (the battery budget; the next call continues the same episode), or after
    the first finished episode for which ``callback.stop_after_episode(session)`` is true (``callback``:
    a :class:`TrainingCallback`, told of the progress too). ``stop_on_proof`` (a session that
    plans): stop as soon as the flown moves prove the greedy path optimal (``Session.proof``), before any
    move if they already do, after any step (mid-episode too: no further flight can improve the path)."""
    cb = _QUIET if callback is None else callback
    grid, learner = session.grid, session.learner
    result = TrainResult()
    try:
        grid.check_reachable(session.distances)  # no episode could end (init checks this too)
    except ValueError as exc:
        raise InvalidConfig(str(exc)) from None
    stop_on_proof = stop_on_proof and session.model is not None
    if stop_on_proof and session.proof(with_moves=False).proved:
        result.stopped = TrainEnd.PROVED
        return result
    if session.k == 0 and cb.stop_after_episode(session):
        result.stopped = TrainEnd.CONVERGED
        return result
    info = cb.on_info
    told = 0

    def tell_warnings() -> None:  # the session's, as they come: loading's, then a snapshot's leftover
        nonlocal told
        for w in session.warnings[told:]:
            info(w)
        told = len(session.warnings)

    tell_warnings()
    cb.on_begin(session)
    try:
        _begin(backend, session, info)
        while len(result.episodes_finished) < episodes:
            if max_steps is not None and result.steps >= max_steps:
                result.stopped = TrainEnd.MAX_STEPS
                break
            s = session.cell
            u_explore, u_pick = draw_uniforms(session.rng)
            qs = session.q
            eps = learner.epsilon_at(session.episode)
            a = learner.act(qs, s, eps, u_explore, u_pick)
            s2, r, done = learner.transition(s, a)
            cb.on_move(session, MoveStart(s, a, s2, eps))
            try:
                move = backend.fly_move(s2, (session.episode, session.k))
            except BaseException as exc:
                session.rewind_rng()  # the move never happened: its draws are undone too
                if isinstance(exc, KeyboardInterrupt):
                    raise TrainingInterrupted(
                        f"interrupted during the move {format_cell(s)} → {format_cell(s2)}; it was not "
                        f"committed", StopReason.INTERRUPTED) from None
                if isinstance(exc, MoveFailed):
                    raise TrainingInterrupted(
                        f"move {format_cell(s)} → {format_cell(s2)} failed and was not committed: {exc}",
                        exc.reason, exc.safe) from None
                raise
            episode = session.episode
            record = commit_flown_step(session, s, a, s2, r, done, move)
            result.steps += 1
            tell_warnings()  # a snapshot the commit took may have one
            cb.on_step(session, record)
            if done:
                result.episodes_finished.append(episode)
                cb.on_episode(session, session.episodes[-1])
            if stop_on_proof and session.proof(with_moves=False).proved:
                result.stopped = TrainEnd.PROVED
                break
            if done:
                if cb.stop_after_episode(session):
                    result.stopped = TrainEnd.CONVERGED
                    break
                if len(result.episodes_finished) < episodes and not (
                        max_steps is not None and result.steps >= max_steps):
                    _begin(backend, session, info)  # back to the start: not a learning step
        try:
            backend.end(land=land)
        except MoveFailed as exc:  # the landing not confirmed: the error line says the vehicle is not safe
            raise TrainingInterrupted(str(exc), exc.reason, exc.safe) from None
    except BaseException as exc:
        session.checkpoint()  # whoever owns the backend closes it: a vehicle still flying is landed then
        if isinstance(exc, KeyboardInterrupt):  # Ctrl-C outside a move (its own case is above)
            raise TrainingInterrupted("interrupted between moves; no move was in flight and every completed "
                                      "step is saved", StopReason.INTERRUPTED) from None
        raise
    session.checkpoint()
    tell_warnings()
    return result


@dataclass
class PolicyFlight:
    cells: list[Cell]
    actions: list[int]
    flight_times_s: list[float]
    trajectories: list


def fly_policy(session: Session, backend: Backend, frm: Cell, callback: Optional[TrainingCallback] = None,
               land: bool = True) -> PolicyFlight:
    """Fly the greedy policy from ``frm`` to the goal: no learning, no exploration, nothing written."""
    grid = session.grid
    if not grid.is_free(frm):
        size = f"{grid.width}x{grid.height}" + (f"x{grid.levels}" if grid.dims == 3 else "")
        raise InvalidConfig(f"--from {format_cell(frm)} is not a free cell of the {size} grid")
    if session.total_steps == 0 and not session.q.any():  # nothing learned: not a policy that "stays put"
        raise PolicyError(f"session '{session.name}' has no steps yet: train it first (uavq train-episode "
                          f"{session.name})")
    cells, actions, outcome = greedy_path(session.q, grid, frm)
    if outcome != "goal":
        if outcome == "loop" and len(cells) >= 2 and cells[-1] == cells[-2]:
            why = (f"stays put at {format_cell(cells[-1])} (its best action there runs into a wall or an "
                   f"obstacle)")
        else:
            shown = " → ".join(format_cell(c) for c in cells[-6:])
            why = f"loops (… {shown})" if outcome == "loop" else f"does not reach the goal (… {shown})"
        raise PolicyError(f"the greedy policy from {format_cell(frm)} {why}; train more episodes first")
    cb = _QUIET if callback is None else callback
    info = cb.on_info
    flight = PolicyFlight([frm], [], [], [])
    cb.on_plan(cells, actions)
    try:
        backend.begin(frm, None, info)
        for a, nxt in zip(actions, cells[1:]):
            move = backend.fly_move(nxt, (0, len(flight.actions)))
            flight.cells.append(nxt)
            flight.actions.append(a)
            flight.flight_times_s.append(move.flight_time_s)
            flight.trajectories.append(move.trajectory)
            cb.on_policy_step(nxt, a, move.flight_time_s)
        backend.end(land=land)
    except KeyboardInterrupt:
        raise TrainingInterrupted("interrupted while flying the policy", StopReason.INTERRUPTED) from None
    except MoveFailed as exc:
        raise TrainingInterrupted(f"policy flight failed: {exc}", exc.reason, exc.safe) from None
    return flight
