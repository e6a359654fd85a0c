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
from .errors import BackendError, InvalidConfig, MoveFailed, PolicyError, UavqError
from .flight import Move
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


def commit_flown_step(session: Session, s, a: int, s2, r: float, done: bool, move, v: int = 0,
                      plan: Sequence[tuple[int, int]] = ()) -> StepRecord:
    """Learn from one flown move of vehicle ``v`` (0-based; a one-vehicle session's is 0) and make it durable:
    the learner's Q update (and, with planning, the table the step leaves, computed on a copy that goes live
    at the commit), the greedy policy judged at the goal, one journal record (a team's carries ``plan``, its
    round's moves still in flight, when it is the round's first). Training and the Gymnasium environment's
    journal (:mod:`uavq_cli.env`) both commit here."""
    learner, grid, qs = session.learner, session.grid, session.q
    track = session.tracks[v]
    q_new = learner.update_value(qs, s, a, r, s2, done)
    planned = (learner.plan_step(qs, s, a, s2, r, done, q_new, session.total_steps)
               if learner.planner is not None else None)
    try:
        opt = None
        if done:  # judged as if committed, without touching the live table (a Ctrl-C may land here)
            opt = (greedy_is_optimal(planned.q, grid, session.distances) if planned is not None
                   else greedy_is_optimal(qs, grid, session.distances, override=(s, a, q_new)))
        record = StepRecord(episode=track.episode, k=track.k, s=s, a=a, r=r, s2=s2, q=q_new, done=done,
                            flight_s=round(move.flight_time_s, 6), trajectory=move.trajectory,
                            vehicle=VehicleState(move.end_pos_m, move.end_vel_mps),
                            rng=rng_state(track.rng), greedy_optimal=opt, team=session.team_tag(v, plan))
        session.commit_step(record, planned)
    except BaseException:
        if planned is not None:
            learner.discard(planned)  # no-op once committed
        raise
    return record


def train(session: Session, backend: Backend, episodes: int = 1, max_steps: Optional[int] = None,
          callback: Optional[TrainingCallback] = None, land: bool = True, stop_on_proof: bool = False,
          on_vehicle_loss: str = "land-all") -> TrainResult:
    """Fly ``episodes`` episodes to the goal (the one in progress counts as the first), stopping early
    after ``max_steps`` steps (the battery budget; the next call continues the same episode), or after
    the first finished episode for which ``callback.stop_after_episode(session)`` is true (``callback``:
    a :class:`TrainingCallback`, told of the progress too). ``stop_on_proof`` (a session that
    plans): stop as soon as the flown moves prove the greedy path optimal (``Session.proof``), before any
    move if they already do, after any step (mid-episode too: no further flight can improve the path).
    ``on_vehicle_loss``: what a team does when one of its vehicles is lost (:func:`train_team`)."""
    if session.n_vehicles > 1:
        return train_team(session, backend, episodes, max_steps, callback, land, stop_on_proof, on_vehicle_loss)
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


@dataclass(frozen=True)
class TeamMove:
    """One vehicle's move in a team's round: a learning move (``learning``), or one cell of its flight back
    to its start (nothing learned)."""

    v: int
    a: int
    s: Cell
    s2: Cell
    r: float = 0.0
    done: bool = False
    eps: float = 0.0
    learning: bool = True


def plan_round(session: Session, lost: Optional[dict] = None) -> list[TeamMove]:
    """The moves of the team's next round (docs/teams.md), deciding vehicle by vehicle in index order on the
    table as the last round left it: a learning vehicle draws its ε-greedy action from its own stream; a
    vehicle back from the goal takes the next cell of a shortest free path to its start. Each reserves its
    target on top of its own cell; a target another vehicle holds or reserved (nearer than the separation)
    is refused: the vehicle yields to the free action of highest value that moves it (lowest index on ties),
    so it makes way rather than holding its cell; else to a move into a wall (it stays, and learns the
    wall), else it waits this round, its draws undone. Vehicles back from the goal decide first. The team's
    rule (``team.rule``, :data:`uavq_cli.team.TEAM_RULES`): ``wait`` and ``claims`` make a learner refused only
    by cells their vehicles are leaving this round wait for it instead of yielding; ``claims``, with rmax,
    has each learner decide as if the untried pairs the learners before it fly this round were tried. A
    round a kill interrupted (``session.pending``) is the rest of that round, flown as it was planned.
    ``lost``: vehicles out of play in this run (index → the cells each still holds), which fly no more;
    while there are any, a learning vehicle whose choice is refused takes the next cell of a shortest free
    path to the goal instead of yielding."""
    grid, learner, tracks = session.grid, session.learner, session.tracks
    sep = session.config.team.separation
    if session.pending:
        out = []
        for vno, a in session.pending:
            v, t = vno - 1, tracks[vno - 1]
            if t.returning:
                out.append(TeamMove(v, a, t.cell, grid.step(t.cell, a), learning=False))
            else:
                draw_uniforms(t.rng)  # the draws it made when the round was planned
                s2, r, done = learner.transition(t.cell, a)
                out.append(TeamMove(v, a, t.cell, s2, r, done, learner.epsilon_at(t.episode)))
        return out
    from .team import TEAM_RULES, refused_cells, step_toward, vacated_next_round

    lost = lost or {}
    waits, claims = TEAM_RULES[session.config.team.rule]
    q = session.q
    tried = []  # (claims) the untried pairs the vehicles decided before this one fly this round
    held = [list(lost[v]) if v in lost else [t.cell] for v, t in enumerate(tracks)]
    moving = [False] * len(tracks)  # decided this round, and leaving its cell
    out = []
    # the vehicles back from the goal decide first (they clear the goal and the cells around it), then the
    # learning ones, each in index order
    for v in sorted(range(len(tracks)), key=lambda w: (not tracks[w].returning, w)):
        if v in lost:
            continue
        t = tracks[v]
        refused = refused_cells([c for w, cells in enumerate(held) if w != v for c in cells], sep, t.cell)
        if t.returning:
            a = step_toward(grid, t.cell, t.start, refused)
            if a is not None:
                s2 = grid.step(t.cell, a)
                held[v].append(s2)
                moving[v] = True
                out.append(TeamMove(v, a, t.cell, s2, learning=False))
            continue
        u_explore, u_pick = draw_uniforms(t.rng)
        eps = learner.epsilon_at(t.episode)
        if tried:
            q = learner.as_if_tried(session.q, tried)
        a = learner.act(q, t.cell, eps, u_explore, u_pick)
        s2, r, done = learner.transition(t.cell, a)
        if s2 in refused and lost:
            # vehicles out of play hold their cells for the rest of the run: a yield would circle round them for
            # ever (rmax keeps wanting the pair they block), so head for the goal around every held cell
            a = step_toward(grid, t.cell, grid.goal, refused)
            if a is None:
                session.rewind_rng(v)
                continue
            s2, r, done = learner.transition(t.cell, a)
        elif s2 in refused:
            if waits and vacated_next_round(s2, held, moving, v, sep):
                session.rewind_rng(v)  # it waits for the cell, free next round: not a step, nothing drawn
                continue
            row = q[grid.index(t.cell)].tolist()
            free = [b for b in range(grid.n_actions) if grid.step(t.cell, b) not in refused]
            if not free:
                session.rewind_rng(v)  # a wait is not a step: nothing drawn, nothing learned
                continue
            a = max(free, key=lambda b: (grid.step(t.cell, b) != t.cell, row[b], -b))
            s2, r, done = learner.transition(t.cell, a)
        if claims and learner.untried(t.cell, a):
            tried.append((t.cell, a))
        held[v].append(s2)
        moving[v] = s2 != t.cell
        out.append(TeamMove(v, a, t.cell, s2, r, done, eps))
    return out


def train_team(session: Session, fleet, episodes: int = 1, max_steps: Optional[int] = None,
               callback: Optional[TrainingCallback] = None, land: bool = True,
               stop_on_proof: bool = False, on_vehicle_loss: str = "land-all") -> TrainResult:
    """:func:`train` for a team (docs/teams.md): ``fleet`` holds one backend per vehicle (``fleet[v]``). The
    vehicles fly in lockstep rounds (:func:`plan_round`); a round's moves land in the order of their flight
    times (ties by vehicle) and are committed in that order, the first carrying the others' plan. Training
    stops only between rounds, never cutting one (so a session stopped and resumed is the session flown in
    one go): after the round in which the run's ``episodes``-th episode ended, after the round in which its
    ``max_steps``-th learning step landed, when a finished episode's
    ``callback.stop_after_episode`` says so, or, ``stop_on_proof``, when the flown moves prove the greedy path
    from the room's start optimal.

    Faults (docs/teams.md): a vehicle whose move fails is lost for the run: the round's moves that landed
    are committed all the same, its own is not (a ``lost`` record says why), and it keeps its cells reserved
    (the one it left and the one it was bound for) unless it was confirmed landed. Then, ``on_vehicle_loss``
    ``"land-all"``: every other vehicle lands and training stops; ``"continue"``: each other vehicle flies on
    to the end of the episode it is in and back to its start, then hovers there out of play until all have,
    and the run ends (or sooner, at its usual stop) with the loss as its error. Ctrl-C lands
    every vehicle, committing the moves that landed."""
    from .backend import Fleet
    from .records import LostRecord

    if not isinstance(fleet, Fleet):  # a plain list of backends: flown one after another
        fleet = Fleet(fleet)

    cb = _QUIET if callback is None else callback
    result = TrainResult()
    try:
        session.grid.check_reachable(session.distances)
    except ValueError as exc:
        raise InvalidConfig(str(exc)) from None
    stop_on_proof = stop_on_proof and session.model is not None
    if not session.pending:
        if stop_on_proof and session.proof(with_moves=False).proved:
            result.stopped = TrainEnd.PROVED
            return result
        if all(t.k == 0 for t in session.tracks) and cb.stop_after_episode(session):
            result.stopped = TrainEnd.CONVERGED
            return result
    info = cb.on_info
    for w in session.warnings:
        info(w)
    idle, idle_limit = 0, 2 * session.grid.n_cells + 20  # rounds in a row without a learning step
    cb.on_begin(session)
    lost: dict[int, list] = {}  # vehicles out of play in this run (lost, or parked) → the cells each still holds
    losses: list[tuple[int, Exception]] = []
    try:
        _begin_team(session, fleet, info)
        while True:
            finished_before = len(result.episodes_finished)
            if not session.pending:  # a round boundary: the only place a team stops
                if len(result.episodes_finished) >= episodes:
                    break
                if max_steps is not None and result.steps >= max_steps:
                    result.stopped = TrainEnd.MAX_STEPS
                    break
                if len(lost) == len(session.tracks):
                    break
            fresh = not session.pending  # (a round a kill interrupted: its plan is in the journal already)
            moves = plan_round(session, lost)
            for m in moves:
                if m.learning:
                    cb.on_move(session, MoveStart(m.s, m.a, m.s2, m.eps))
            interrupted = False
            try:
                outcomes = fleet.fly_round([(m.v, m.s2, (session.tracks[m.v].episode, session.tracks[m.v].k)
                                             if m.learning else (0, session.tracks[m.v].episode)) for m in moves])
                # a paced simulator: the round played back side by side (a Ctrl-C in it commits nothing)
                fleet.pace_round([(m.v, o) for m, o in zip(moves, outcomes) if isinstance(o, Move)])
            except KeyboardInterrupt as exc:
                outcomes = getattr(exc, "outcomes", None)
                if outcomes is None:  # the simulator's round, flown in simulated time: nothing of it landed
                    for m in moves:
                        session.rewind_rng(m.v)
                    raise TrainingInterrupted("interrupted during a round of moves; none of them was committed",
                                              StopReason.INTERRUPTED) from None
                interrupted = True
            flown = [(m, o) for m, o in zip(moves, outcomes) if isinstance(o, Move)]
            failed = [(m, o) for m, o in zip(moves, outcomes) if not isinstance(o, Move)]
            for m, _ in failed:
                session.rewind_rng(m.v)  # the move never happened: its draws are undone too
            # the round's records (its steps, returns and losses, in landing order) are one group: each written
            # and applied as it comes, all made durable by one fsync as it ends (Session.group)
            with session.group():
                for m, record in commits_of_round(session, flown, fresh):
                    if not m.learning:
                        continue
                    result.steps += 1
                    cb.on_step(session, record)
                    if m.done:
                        result.episodes_finished.append(record.episode)
                        cb.on_episode(session, session.episodes[-1])
                rnd = session.round if flown else session.round + 1  # the round the lost vehicles flew in
                for m, exc in failed:
                    if not isinstance(exc, (MoveFailed, BackendError, KeyboardInterrupt)):
                        raise exc  # not the vehicle's failure (a stream that cannot be written, a bug): said as it is,
                        # the landed moves committed; whoever owns the fleet lands every vehicle as it closes it
                    reason = exc.reason if isinstance(exc, MoveFailed) else (
                        StopReason.INTERRUPTED if isinstance(exc, KeyboardInterrupt) else StopReason.FAILED)
                    if interrupted and reason == StopReason.INTERRUPTED:
                        continue  # Ctrl-C, not a loss
                    safe = exc.safe if isinstance(exc, MoveFailed) else False
                    text = f"move {format_cell(m.s)} → {format_cell(m.s2)} failed and was not committed: {exc}"
                    session.commit_loss(LostRecord(m.v + 1, rnd, m.s, m.s2, str(reason), text, safe))
                    lost[m.v] = [] if safe else [m.s, m.s2]  # confirmed landed: its cells are free again
                    losses.append((m.v, exc))
                    info(f"vehicle {m.v + 1} lost: {text}")
            if interrupted:
                raise KeyboardInterrupt
            if losses and on_vehicle_loss == "land-all":
                break
            if losses:  # continue: a vehicle back on its start since (its episode and flight back over) is out of
                for m, _ in flown:  # play, hovering there
                    if m.v not in lost and not m.learning and not session.tracks[m.v].returning:
                        lost[m.v] = [session.tracks[m.v].cell]
            idle = 0 if any(m.learning for m in moves) else idle + 1
            if idle > idle_limit:  # (a safety net: no rule above is known to come here)
                raise TrainingInterrupted(f"no vehicle of the team learned a step in {idle} rounds (they hold each "
                                          f"other's ways); every completed step is saved", StopReason.FAILED)
            if stop_on_proof and session.proof(with_moves=False).proved:
                result.stopped = TrainEnd.PROVED
                break
            if len(result.episodes_finished) > finished_before and cb.stop_after_episode(session):
                result.stopped = TrainEnd.CONVERGED
                break
        gone = {v for v, _ in losses}
        ended = fleet.end_all(land=land, vehicles=[v for v in range(len(fleet)) if v not in gone])
        for exc in ended:
            if isinstance(exc, MoveFailed):
                raise TrainingInterrupted(str(exc), exc.reason, exc.safe) from None
            if isinstance(exc, BaseException):
                raise exc
        if losses:
            raise _team_loss(losses, on_vehicle_loss, len(session.tracks))
    except BaseException as exc:
        session.checkpoint()
        if isinstance(exc, KeyboardInterrupt):
            raise TrainingInterrupted("interrupted; every vehicle was told to land and every landed move is "
                                      "committed", StopReason.INTERRUPTED) from None
        raise
    session.checkpoint()
    return result


def commits_of_round(session: Session, flown: Sequence[tuple[TeamMove, object]], fresh: bool = True):
    """Commit a team's flown round ``flown`` (``(TeamMove, Move)`` pairs), yielding each ``(TeamMove,
    record)`` as it is committed: in the order the moves land (their flight times, ties by vehicle), the first
    carrying, when the round is ``fresh`` (not the rest of a round a kill interrupted), the plan of the others
    still in flight; a return move as a ``return`` record, a learning one through :func:`commit_flown_step`.
    Iterate it inside :meth:`~uavq_cli.session.core.Session.group` (one fsync for the round)."""
    from .records import ReturnRecord

    order = sorted(flown, key=lambda mm: (mm[1].flight_time_s, mm[0].v))
    for i, (m, move) in enumerate(order):
        plan = ([(o.v + 1, o.a) for o, _ in sorted(order[i + 1:], key=lambda mm: mm[0].v)]
                if i == 0 and fresh else ())
        if m.learning:
            yield m, commit_flown_step(session, m.s, m.a, m.s2, m.r, m.done, move, m.v, plan)
        else:
            rec = ReturnRecord(m.s, m.s2, m.a, round(move.flight_time_s, 6),
                               VehicleState(move.end_pos_m, move.end_vel_mps), session.team_tag(m.v, plan))
            session.commit_return(rec)
            yield m, rec


def commit_round(session: Session, flown: Sequence[tuple[TeamMove, object]], fresh: bool = True) -> list:
    """:func:`commits_of_round` in one group (one fsync for the round), as :func:`train_team` commits a round:
    the committed records, in landing order. (The PettingZoo environment, :mod:`uavq_cli.env_parallel`,
    commits its rounds here.)"""
    with session.group():
        return [rec for _, rec in commits_of_round(session, flown, fresh)]


def _begin_team(session: Session, fleet, info) -> None:
    """Every vehicle of the team up over its own cell (side by side on real vehicles); when one cannot begin,
    every vehicle that did lands and training stops, naming the first that failed."""
    outcomes = fleet.begin_all([t.cell for t in session.tracks], [t.vehicle for t in session.tracks], info)
    failed = [(v, exc) for v, exc in enumerate(outcomes) if exc is not None]
    if not failed:
        return
    fleet.end_all(vehicles=[v for v, exc in enumerate(outcomes) if exc is None])
    v, exc = failed[0]
    if isinstance(exc, MoveFailed):
        raise TrainingInterrupted(f"vehicle {v + 1}: {exc}; no learning move was in flight", exc.reason,
                                  exc.safe) from None
    raise exc


def _team_loss(losses, on_vehicle_loss: str, n: int) -> TrainingInterrupted:
    """The error a run that lost vehicles ends with: each loss, and what the others did."""
    said = "; ".join(f"vehicle {v + 1} was lost: {exc}" for v, exc in losses)
    others = ("every other vehicle landed (--on-vehicle-loss land-all)" if on_vehicle_loss == "land-all"
              else "the others flew on and landed (--on-vehicle-loss continue)") if len(losses) < n else ""
    first = losses[0][1]
    reason = first.reason if isinstance(first, MoveFailed) else StopReason.FAILED
    safe = all(exc.safe if isinstance(exc, MoveFailed) else False for _, exc in losses)
    return TrainingInterrupted(f"{said}{'; ' + others if others else ''}; every landed move is committed",
                               reason, safe)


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
    if isinstance(backend, list):  # a team's fleet: its first vehicle flies the policy
        backend = backend[0]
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
