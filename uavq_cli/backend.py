"""The small protocol every backend (the kinematic simulator, a MAVLink drone) implements, and
:func:`make_backend`, which chooses one.

The training loop only talks to the protocol; it never knows which vehicle it flies. The MAVLink backend
(and pymavlink) is imported only when it is asked for.
"""

from __future__ import annotations

from typing import Callable, Optional, Protocol

from .config import SessionConfig, check_mavlink_url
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


class Fleet(Owned, list):
    """A team's backends, one per vehicle (``fleet[v]``), owned and closed together."""

    name = "fleet"
    live_position_m = None

    def close(self) -> None:
        for be in self:
            be.close()


BACKENDS = ("sim", "mavlink")


def sim_levels_m(cfg: SessionConfig) -> Optional[tuple[float, float]]:
    """The simulator's ``levels_m`` for a session: ``(lowest level's altitude, spacing)`` in a room with
    levels, None in the 2-D room."""
    g = cfg.grid
    return None if g.levels is None else (g.altitude_m, g.level_spacing_m)


def check_backend_options(backend: Optional[str] = None, connect: Optional[str] = None,
                          sim_speed: Optional[float] = None) -> None:
    """What :func:`make_backend` refuses without looking at a session: an unknown ``backend``, a
    ``sim_speed`` that is not a positive factor (or is given with the mavlink backend), a ``connect`` that
    is not a MAVLink URL. So a command can refuse them before it opens (and locks) the session."""
    if backend is not None and backend not in BACKENDS:
        raise InvalidConfig(f"--backend {backend!r}: choose one of {', '.join(BACKENDS)}")
    if sim_speed is not None and not sim_speed > 0:  # NaN too
        raise InvalidConfig(f"--sim-speed {sim_speed:g}: must be a positive factor, e.g. 1 for real time")
    if sim_speed is not None and backend == "mavlink":
        raise InvalidConfig("--sim-speed paces the simulator; a real vehicle flies at its own speed")
    if connect is not None:
        check_mavlink_url(connect)
        if backend == "sim":  # taken silently, a URL would look used: the run would fly the simulator anyway
            raise InvalidConfig(f"--connect {connect}: the simulator connects to nothing; fly the vehicle there with "
                                f"--backend mavlink, or leave --connect out")


def make_backend(cfg: SessionConfig, backend: Optional[str] = None, connect: Optional[str] = None,
                 sim_speed: Optional[float] = None) -> Backend:
    """The session's backend, or ``backend``/``connect`` given on the command line instead.
    ``sim_speed`` paces the simulator at that many times real time (ignored by a real vehicle)."""
    kind = backend or cfg.backend
    if kind == "none":
        raise InvalidConfig("the session's moves were journalled without flight (an environment with flight=\"none\", "
                            "backend none): fly it with --backend sim, or --backend mavlink --connect URL (uavq set "
                            "NAME --backend ... makes that its default)")
    check_backend_options(kind, connect, sim_speed)
    if cfg.team.vehicles > 1:
        if kind != "sim" or sim_speed is not None:
            raise InvalidConfig(f"a team of {cfg.team.vehicles} vehicles flies on the simulator, unpaced, for now: "
                                f"leave out --backend mavlink and --sim-speed")
        from .sim import SimBackend

        return Fleet([SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed,
                                 grid=cfg.grid.to_grid(), levels_m=sim_levels_m(cfg), flight=cfg.flight, vehicle=v)
                      for v in range(cfg.team.vehicles)])
    if kind == "sim":
        from .sim import SimBackend

        return SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed, speed=sim_speed,
                          grid=cfg.grid.to_grid(), levels_m=sim_levels_m(cfg), flight=cfg.flight)
    url = connect or cfg.mavlink.connect
    if not url:
        raise InvalidConfig("the mavlink backend needs --connect URL (e.g. udpin:0.0.0.0:14550 or tcp:127.0.0.1:5760)")
    check_mavlink_url(url)
    try:
        from .drone.backend import MavlinkBackend
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise InvalidConfig(f"the mavlink backend is unavailable: {exc}") from None
    return MavlinkBackend(cfg, url)
