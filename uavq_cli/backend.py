"""The small protocol every backend (the kinematic simulator, a MAVLink drone) implements, and
:func:`make_backend`, which chooses one.

The training loop only talks to the protocol; it never knows which vehicle it flies. The MAVLink backend
(and pymavlink) is imported only when it is asked for.
"""

from __future__ import annotations

from typing import Callable, Optional, Protocol, Sequence, Union

from .config import SessionConfig, check_mavlink_url
from .drone.url import check_vehicle_links
from .errors import InvalidConfig
from .flight import Move
from .grid import Cell
from .records import VehicleState

InfoCallback = Callable[[str], None]


class Progress(str):
    """An info line that only says a wait is still going on (said again every few seconds, or as what it
    waits for changes, while the wait lasts): a live view or a log shows it, ``train-episode --quiet`` drops
    it. Every other info line says something that happened (connected, resuming, the autopilot's words)."""


class Backend(Protocol):
    name: str
    #: where the vehicle is now, grid-frame metres (x along the grid's x axis), kept current while a move
    #: flies (at the control rate on a drone, through the trajectory when the simulator is paced); None
    #: before ``begin``. The live view reads it; training never does.
    live_position_m: tuple[float, float] | None

    def begin(self, cell: Cell, resume_state: VehicleState | None, on_info: InfoCallback | None = None) -> None:
        """Get the vehicle hovering over ``cell``'s centre at flight altitude: connect, preflight, take
        off and reposition as needed. Repositioning is not a learning step. The training loop calls
        ``begin`` again between episodes (to get back to the start cell) while the vehicle is already
        flying: then it only repositions. ``resume_state`` is the
        vehicle state recorded by the last committed step (``Move.end_pos_m`` / ``end_vel_mps``), which
        the simulator resumes from exactly; a real vehicle ignores it."""

    def fly_move(self, target: Cell, tag: tuple[int, int]) -> Move:
        """Fly to ``target``'s centre under the PID until arrived. ``tag`` is ``(episode, k)`` and seeds any
        simulated noise. Raises MoveFailed (never returns a half move)."""

    def end(self, land: bool = True) -> None:
        """Hover; then land and disarm unless ``land`` is False."""

    def close(self) -> None:
        """Release the link; a vehicle still flying (no :meth:`end`: an exception elsewhere) is landed first.
        Safe to call more than once."""

    def __enter__(self) -> "Backend": ...

    def __exit__(self, *exc) -> None: ...


class Owned:
    """What makes a backend a context manager: whoever builds one (:func:`make_backend`) owns it and closes
    it, ``with make_backend(cfg) as backend: train(session, backend)``; :func:`uavq_cli.training.train` and
    ``fly_policy`` fly the backend they are handed and never close it."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RoundInterrupted(KeyboardInterrupt):
    """Ctrl-C while a team's vehicles flew side by side: ``outcomes`` is each call's, as :meth:`Fleet.fly_round`
    returns them (a Move for each that landed first, the failure of each that was stopped)."""

    def __init__(self, outcomes: list):
        super().__init__()
        self.outcomes = outcomes


class Fleet(Owned, list):
    """A team's backends, one per vehicle (``fleet[v]``), owned and closed together. The one place a team's
    vehicles are flown together: :meth:`fly_round` flies a lockstep round's moves, :meth:`begin_all` and
    :meth:`end_all` take off and land every vehicle. On the simulator (``parallel`` False) they fly one
    after another in simulated time, so a team stays deterministic; on real vehicles side by side, a thread
    per vehicle: every move of a round started together, the round over when all have landed or failed.
    ``speed``: a paced simulator's factor (:meth:`pace_round`)."""

    name = "fleet"
    live_position_m = None

    def __init__(self, backends=(), parallel: bool = False, speed: Optional[float] = None):
        super().__init__(backends)
        self.parallel = parallel
        self.speed = speed

    def pace_round(self, flown) -> None:
        """A round's moves flown, ``(vehicle index, Move)`` pairs: on a paced simulator (``--sim-speed``),
        played back side by side, so the round's wall time follows its longest flight; else nothing."""
        if self.speed:
            from .sim import play_back

            play_back([(self[v], move) for v, move in flown], self.speed)

    def fly_round(self, moves: Sequence[tuple[int, Cell, tuple[int, int]]]) -> list:
        """Fly ``(vehicle, target, tag)`` moves, one per vehicle: each one's :class:`~uavq_cli.flight.Move`,
        or the exception its flight raised (MoveFailed, BackendError, ...), in ``moves``' order. A Ctrl-C
        while vehicles fly reaches every vehicle flying (each lands, as one vehicle does) and is raised once
        all have stopped."""
        return self._each([(v, lambda v=v, target=target, tag=tag: self[v].fly_move(target, tag))
                           for v, target, tag in moves])

    def begin_all(self, cells: Sequence[Cell], states: Sequence, on_info: Optional[InfoCallback] = None) -> list:
        """Every vehicle's ``begin`` over its own cell (each takes off and lands on its own, reserved cell, so
        side by side is safe): None for each that began, else the exception it raised."""
        return self._each([(v, lambda v=v: self[v].begin(cells[v], states[v], self._said_by(v, on_info)))
                           for v in range(len(self))])

    def end_all(self, land: bool = True, vehicles: Optional[Sequence[int]] = None) -> list:
        """``end`` of every vehicle (or of ``vehicles``), side by side: None for each that ended, else the
        exception."""
        chosen = range(len(self)) if vehicles is None else vehicles
        return self._each([(v, lambda v=v: self[v].end(land=land)) for v in chosen])

    def _said_by(self, v: int, on_info: Optional[InfoCallback]) -> Optional[InfoCallback]:
        if on_info is None or len(self) == 1:
            return on_info
        return lambda text: on_info(f"vehicle {v + 1}: {text}")

    def _each(self, calls: list) -> list:
        if not self.parallel or len(calls) <= 1:
            out = []
            for _, call in calls:
                try:
                    out.append(call())
                except KeyboardInterrupt:
                    raise
                except Exception as exc:  # noqa: BLE001 - each vehicle's outcome is its caller's to judge
                    out.append(exc)
            return out
        import threading

        out: list = [None] * len(calls)

        def run(i: int, call) -> None:
            try:
                out[i] = call()
            except BaseException as exc:  # noqa: BLE001 - handed back to the training thread
                out[i] = exc

        threads = [threading.Thread(target=run, args=(i, call), name=f"uavq-vehicle-{v + 1}", daemon=True)
                   for i, (v, call) in enumerate(calls)]
        for t in threads:
            t.start()
        interrupted = False
        for t in threads:
            while t.is_alive():
                try:
                    t.join(0.1)
                except KeyboardInterrupt:  # every vehicle still flying is told, as one vehicle is by SIGINT
                    interrupted = True
                    for (v, _), other in zip(calls, threads):
                        if other.is_alive():
                            self[v].interrupt()
        for v, _ in calls:
            self[v].interrupt(False)  # (one whose call ended before it was told)
        if interrupted or any(isinstance(o, KeyboardInterrupt) for o in out):
            raise RoundInterrupted(out)
        return out

    def close(self) -> None:
        """Close every vehicle's backend (each lands first if it still flies under uavq), side by side; the
        first error, once all are closed."""
        for outcome in self._each([(v, self[v].close) for v in range(len(self))]):
            if isinstance(outcome, BaseException):
                raise outcome


BACKENDS = ("sim", "mavlink")


def sim_levels_m(cfg: SessionConfig) -> Optional[tuple[float, float]]:
    """The simulator's ``levels_m`` for a session: ``(lowest level's altitude, spacing)`` in a room with
    levels, None in the 2-D room."""
    g = cfg.grid
    return None if g.levels is None else (g.altitude_m, g.level_spacing_m)


def check_backend_options(backend: Optional[str] = None, connect: Union[str, Sequence[str], None] = None,
                          sim_speed: Optional[float] = None, sysid: Optional[Sequence[int]] = None) -> None:
    """What :func:`make_backend` refuses without looking at a session: an unknown ``backend``, a
    ``sim_speed`` that is not a positive factor (or is given with the mavlink backend), a ``connect`` that
    is not a MAVLink URL (a team: one per vehicle). So a command can refuse them before it opens (and locks)
    the session."""
    if backend is not None and backend not in BACKENDS:
        raise InvalidConfig(f"--backend {backend!r}: choose one of {', '.join(BACKENDS)}")
    if sim_speed is not None and not sim_speed > 0:  # NaN too
        raise InvalidConfig(f"--sim-speed {sim_speed:g}: must be a positive factor, e.g. 1 for real time")
    if sim_speed is not None and backend == "mavlink":
        raise InvalidConfig("--sim-speed paces the simulator; a real vehicle flies at its own speed")
    for url in _urls(connect):
        check_mavlink_url(url)
        if backend == "sim":  # taken silently, a URL would look used: the run would fly the simulator anyway
            raise InvalidConfig(f"--connect {url}: the simulator connects to nothing; fly the vehicle there with "
                                f"--backend mavlink, or leave --connect out")
    for sid in sysid or ():
        if not 1 <= sid <= 255:
            raise InvalidConfig(f"--sysid {sid}: a MAVLink system id is 1 to 255")
        if backend == "sim":
            raise InvalidConfig(f"--sysid {sid}: the simulator has no MAVLink system ids; fly the vehicle with "
                                f"--backend mavlink, or leave --sysid out")


def _urls(connect: Union[str, Sequence[str], None]) -> list[str]:
    if connect is None:
        return []
    return [connect] if isinstance(connect, str) else list(connect)


def make_backend(cfg: SessionConfig, backend: Optional[str] = None, connect: Union[str, Sequence[str], None] = None,
                 sim_speed: Optional[float] = None, sysid: Optional[Sequence[int]] = None) -> Backend:
    """The session's backend, or ``backend``/``connect``/``sysid`` given on the command line instead (a team: a
    :class:`Fleet`, and ``connect`` and ``sysid`` one per vehicle, in order; vehicles with distinct system ids
    may share a TCP URL, a router's). ``sim_speed`` paces the simulator at that many times real time (ignored
    by a real vehicle)."""
    kind = backend or cfg.backend
    if kind == "none":
        raise InvalidConfig("the session's moves were journalled without flight (an environment with flight=\"none\", "
                            "backend none): fly it with --backend sim, or --backend mavlink --connect URL (uavq set "
                            "NAME --backend ... makes that its default)")
    check_backend_options(kind, connect, sim_speed, sysid)
    urls = _urls(connect)
    n = cfg.team.vehicles
    m = cfg.mavlink
    if sysid and len(sysid) != n:
        raise InvalidConfig(f"--sysid given {len(sysid)} times for {'a team of ' if n > 1 else 'a session of '}{n} "
                            f"vehicle{'s' if n > 1 else ''}: give one system id per vehicle, in order")
    ids = list(sysid) if sysid else [m.system_id, *m.system_ids]
    ids += [None] * (n - len(ids))  # (none given: each vehicle's link takes the first autopilot it hears)
    if n > 1:
        if kind == "sim":
            from .sim import SimBackend

            return Fleet([SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed,
                                     grid=cfg.grid.to_grid(), levels_m=sim_levels_m(cfg), flight=cfg.flight, vehicle=v)
                          for v in range(n)], speed=sim_speed)  # (paced a round at a time)
        if urls and len(urls) != n:
            raise InvalidConfig(f"--connect given {len(urls)} times for a team of {n} vehicles: give one MAVLink URL "
                                f"per vehicle, in order")
        if not urls:
            urls = [m.connect, *m.connects] if m.connect and len(m.connects) == n - 1 else []
        if not urls:
            raise InvalidConfig(f"a team of {n} vehicles on the mavlink backend needs one --connect URL per vehicle, "
                                f"in order")
        # two links to one autopilot would make two vehicles of the team one drone: one URL for several
        # vehicles only with a system id each (a router's TCP port)
        check_vehicle_links(urls, ids, m.gcs_system_id, m.mocap is not None)
        MavlinkBackend = _mavlink_backend()
        return Fleet([MavlinkBackend(cfg.model_copy(update={"mavlink": m.for_vehicle(v).model_copy(
            update={"connect": urls[v], "system_id": ids[v]})}), urls[v], anchor=m.mocap is None)
            for v in range(n)], parallel=True)
    if len(urls) > 1:
        raise InvalidConfig(f"--connect given {len(urls)} times for a session of one vehicle: give one MAVLink URL")
    if kind == "sim":
        from .sim import SimBackend

        return SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed, speed=sim_speed,
                          grid=cfg.grid.to_grid(), levels_m=sim_levels_m(cfg), flight=cfg.flight)
    url = (urls[0] if urls else None) or cfg.mavlink.connect
    if not url:
        raise InvalidConfig("the mavlink backend needs --connect URL (e.g. udpin:0.0.0.0:14550 or tcp:127.0.0.1:5760)")
    check_mavlink_url(url)
    check_vehicle_links([url], ids, m.gcs_system_id)
    if ids[0] != m.system_id:
        cfg = cfg.model_copy(update={"mavlink": m.model_copy(update={"system_id": ids[0]})})
    return _mavlink_backend()(cfg, url)


def _mavlink_backend():
    try:
        from .drone.backend import MavlinkBackend
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise InvalidConfig(f"the mavlink backend is unavailable: {exc}") from None
    return MavlinkBackend
