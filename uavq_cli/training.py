"""The paper's Algorithm 1 (PID + Q-learning) over a durable session and any backend.

``train`` never prints: progress reaches the caller through ``on_event(kind, data)`` with kinds
``"begin"``, ``"move"`` (a move about to be flown: cell, action, target, epsilon), ``"step"`` (it was
committed), ``"episode"`` and ``"info"``; ``fly_policy`` sends ``"plan"`` (the greedy path it will fly),
``"policy_step"`` and ``"info"``. A step is committed (journalled and fsynced)
only after its move has been flown to arrival; a move that fails leaves the session exactly as it
was before the move, random generator included.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

from .backend import Backend
from .errors import InvalidConfig, MoveFailed, PolicyError, UavqError
from .grid import Cell, format_cell
from .qlearning import choose_action, draw_uniforms, epsilon_at, greedy_is_optimal, greedy_path, q_update
from .records import StepRecord, StopReason, TrainEnd, VehicleState
from .session import Session, rng_state

EventCallback = Callable[[str, dict], None]


@dataclass
class TrainResult:
    steps: int = 0
    episodes_finished: list[int] = field(default_factory=list)
    stopped: TrainEnd = TrainEnd.EPISODES


def converged_for(patience: int) -> Callable[[Session], bool]:
    """A stop condition: the greedy policy was optimal after each of the last ``patience`` episodes."""
    def done(session: Session) -> bool:
        flags = [e.greedy_optimal for e in session.episodes[-patience:]]
        return len(flags) == patience and all(flags)
    return done


class TrainingInterrupted(UavqError):
    """Training (or a policy flight) stopped by a failed move or Ctrl-C; the session holds every committed
    step. ``reason`` says why; ``safe`` is the failed move's word on the vehicle (False: its landing
    could not be confirmed, or a pilot, a failsafe or the autopilot has it), for the user's error line."""

    def __init__(self, message: str, reason: StopReason, safe: bool = True):
        super().__init__(message)
        self.reason = StopReason(reason)
        self.safe = safe


def _emit(on_event: Optional[EventCallback], kind: str, **data) -> None:
    if on_event is not None:
        on_event(kind, data)


def _begin(backend: Backend, session: Session, info) -> None:
    """Take off (or take over) and fly to the session's cell: no learning step is in flight, so a
    failure here (low battery, fence, Ctrl-C) interrupts training like a failed move does."""
    try:
        backend.begin(session.cell, session.vehicle, info)
    except MoveFailed as exc:
        raise TrainingInterrupted(f"{exc}; no learning move was in flight", exc.reason, exc.safe) from None


def train(session: Session, backend: Backend, episodes: int = 1, max_steps: Optional[int] = None,
          on_event: Optional[EventCallback] = None, land: bool = True,
          stop_when: Optional[Callable[[Session], bool]] = None, stop_on_proof: bool = False) -> TrainResult:
    """Fly ``episodes`` episodes to the goal (the one in progress counts as the first), stopping early
    after ``max_steps`` steps (the battery budget; the next call continues the same episode), or after
    the first finished episode for which ``stop_when(session)`` is true. ``stop_on_proof`` (a session that
    plans): stop as soon as the flown moves prove the greedy path optimal (``Session.proof``), before any
    move if they already do, after any step (mid-episode too: no further flight can improve the path)."""
    cfg = session.config
    grid, learn, rew = session.grid, cfg.learning, cfg.rewards
    ix = grid.index
    result = TrainResult()
    try:
        grid.check_reachable(session.distances)  # no episode could end (init checks this too)
    except ValueError as exc:
        raise InvalidConfig(str(exc)) from None
    stop_on_proof = stop_on_proof and session.model is not None
    if stop_on_proof and session.proof(with_moves=False).proved:
        result.stopped = TrainEnd.PROVED
        return result
    if stop_when is not None and session.k == 0 and stop_when(session):
        result.stopped = TrainEnd.CONVERGED
        return result
    info = (lambda text: _emit(on_event, "info", text=text))
    told = 0

    def tell_warnings() -> None:  # the session's, as they come: loading's, then a snapshot's leftover
        nonlocal told
        for w in session.warnings[told:]:
            info(w)
        told = len(session.warnings)

    tell_warnings()
    _emit(on_event, "begin", session=session)
    try:
        _begin(backend, session, info)
        while len(result.episodes_finished) < episodes:
            if max_steps is not None and result.steps >= max_steps:
                result.stopped = TrainEnd.MAX_STEPS
                break
            s = session.cell
            u_explore, u_pick = draw_uniforms(session.rng)
            qs = session.q
            eps = epsilon_at(learn.epsilon, learn.epsilon_decay, learn.epsilon_min, session.episode)
            si = ix(s)  # (x-1, y-1), or (x-1, y-1, z-1) in a room with levels
            a = choose_action(qs[si].tolist(), eps, u_explore, u_pick)
            s2 = grid.step(s, a)
            _emit(on_event, "move", session=session, cell=s, action=a, target=s2, epsilon=eps)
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
            done = s2 == grid.goal
            r = rew.goal if done else rew.step
            q_new = q_update(float(qs[si + (a,)]), r, max(qs[ix(s2)].tolist()),
                             learn.alpha, learn.gamma, terminal=done)
            # with planning, the table the step leaves is computed now, on a copy; it goes live at the commit
            planned = session.plan_step(s, a, s2, r, done, q_new) if session.planner is not None else None
            try:
                opt = None
                if done:  # judged as if committed, without touching the live table (a Ctrl-C may land here)
                    opt = (greedy_is_optimal(planned.q, grid, session.distances) if planned is not None
                           else greedy_is_optimal(qs, grid, session.distances, override=(s, a, q_new)))
                record = StepRecord(episode=session.episode, k=session.k, s=s, a=a, r=r, s2=s2, q=q_new, done=done,
                                    flight_s=round(move.flight_time_s, 6), trajectory=move.trajectory,
                                    vehicle=VehicleState(move.end_pos_m, move.end_vel_mps),
                                    rng=rng_state(session.rng), greedy_optimal=opt)
                episode = session.episode
                session.commit_step(record, planned)
            except BaseException:
                if planned is not None:
                    session.discard_plan(planned)  # no-op once committed
                raise
            result.steps += 1
            tell_warnings()  # a snapshot the commit took may have one
            _emit(on_event, "step", session=session, record=record)
            if stop_on_proof and session.proof(with_moves=False).proved:
                if done:
                    result.episodes_finished.append(episode)
                    _emit(on_event, "episode", session=session, summary=session.episodes[-1])
                result.stopped = TrainEnd.PROVED
                break
            if done:
                result.episodes_finished.append(episode)
                _emit(on_event, "episode", session=session, summary=session.episodes[-1])
                if stop_when is not None and stop_when(session):
                    result.stopped = TrainEnd.CONVERGED
                    break
                if len(result.episodes_finished) < episodes and not (
                        max_steps is not None and result.steps >= max_steps):
                    _begin(backend, session, info)  # back to the start: not a learning step
        backend.end(land=land)
    except BaseException as exc:
        try:
            session.checkpoint()
        finally:
            backend.close()  # a vehicle still flying is landed, even if the snapshot cannot be written
        if isinstance(exc, KeyboardInterrupt):  # Ctrl-C outside a move (its own case is above)
            raise TrainingInterrupted("interrupted between moves; no move was in flight and every completed "
                                      "step is saved", StopReason.INTERRUPTED) from None
        raise
    try:
        session.checkpoint()
    finally:
        backend.close()
    tell_warnings()
    return result


@dataclass
class PolicyFlight:
    cells: list[Cell]
    actions: list[int]
    flight_times_s: list[float]
    trajectories: list


def fly_policy(session: Session, backend: Backend, frm: Cell, on_event: Optional[EventCallback] = None,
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
    info = (lambda text: _emit(on_event, "info", text=text))
    flight = PolicyFlight([frm], [], [], [])
    _emit(on_event, "plan", cells=cells, actions=actions)
    try:
        backend.begin(frm, None, info)
        for a, nxt in zip(actions, cells[1:]):
            move = backend.fly_move(nxt, (0, len(flight.actions)))
            flight.cells.append(nxt)
            flight.actions.append(a)
            flight.flight_times_s.append(move.flight_time_s)
            flight.trajectories.append(move.trajectory)
            _emit(on_event, "policy_step", cell=nxt, action=a, flight_s=move.flight_time_s)
        backend.end(land=land)
    except KeyboardInterrupt:
        raise TrainingInterrupted("interrupted while flying the policy", StopReason.INTERRUPTED) from None
    except MoveFailed as exc:
        raise TrainingInterrupted(f"policy flight failed: {exc}", exc.reason, exc.safe) from None
    finally:
        backend.close()
    return flight
