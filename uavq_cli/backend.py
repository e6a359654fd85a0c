"""The small protocol every backend (the kinematic simulator, a MAVLink drone) implements.

The training loop only talks to this; it never knows which vehicle it flies.
"""

from __future__ import annotations

from typing import Callable, Protocol

from .flight import Move
from .grid import Cell

InfoCallback = Callable[[str], None]


class Backend(Protocol):
    name: str
    #: where the vehicle is now, grid-frame metres (x along the grid's x axis), kept current while a move
    #: flies (at the control rate on a drone, through the trajectory when the simulator is paced); None
    #: before ``begin``. The live view reads it; training never does.
    live_position_m: tuple[float, float] | None

    def begin(self, cell: Cell, resume_state: dict | None, on_info: InfoCallback | None = None) -> None:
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
        """Release the link. Safe to call more than once."""
