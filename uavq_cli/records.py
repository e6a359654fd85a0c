"""The typed records core modules pass each other: why a flight stopped, how training ended, what a
committed step holds. One module owns them; the journal, the CLI and the figures read the same types."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Optional, Sequence

from .grid import Cell


class StopReason(str, Enum):
    """Why a move, or the training around it, stopped short (``MoveFailed.reason``,
    ``TrainingInterrupted.reason``). The values are the words the journal-free parts of uavq print."""

    TIMEOUT = "timeout"              # the move did not arrive inside d within the move timeout
    INTERRUPTED = "interrupted"      # Ctrl-C
    LINK_LOST = "link_lost"          # the MAVLink link went silent or closed
    POSITION_LOST = "position_lost"  # the position estimate stopped or the EKF lost its aiding
    LOW_BATTERY = "low_battery"
    FENCE = "fence"                  # the measured position left the grid's box + margin
    TAKEN_OVER = "taken_over"        # a pilot, a failsafe or a reboot took the vehicle out of uavq's mode
    FAILED = "failed"                # anything else

    def __str__(self) -> str:
        return self.value


class TrainEnd(str, Enum):
    """Why a ``train`` call returned normally."""

    EPISODES = "episodes"    # the asked-for episodes are done
    MAX_STEPS = "max_steps"  # the battery budget (--max-steps) is spent; the episode continues next time
    CONVERGED = "converged"  # the stop condition (--until-converged) held
    PROVED = "proved"        # the flown moves prove the greedy path optimal (--until-converged, with planning)

    def __str__(self) -> str:
        return self.value


# (t_ms, x_mm, y_mm) in the grid frame, t from the start of the move; (t_ms, x_mm, y_mm, z_mm) with levels,
# z the altitude above the floor
Sample = tuple[int, ...]


@dataclass(frozen=True)
class EpisodeSummary:
    """One finished episode, as state.json keeps it (``episodes``) and the CLI, the figures and the stop
    rules read it: its number, its steps, its return, its flight time and whether the greedy policy was
    optimal after it. The values keep the JSON types they were read with, so a snapshot rewrites them byte
    for byte."""

    episode: int
    steps: int
    ret: float
    flight_time_s: float
    greedy_optimal: bool
    vehicle: Optional[int] = None  # a team's: the vehicle (1 to N) whose episode it was; None alone

    FIELDS = ("episode", "steps", "ret", "flight_time_s", "greedy_optimal")

    def to_json(self) -> dict:
        d = {"episode": self.episode, "steps": self.steps, "ret": self.ret, "flight_time_s": self.flight_time_s,
             "greedy_optimal": self.greedy_optimal}
        if self.vehicle is not None:
            d["vehicle"] = self.vehicle
        return d

    @classmethod
    def from_json(cls, d: dict) -> "EpisodeSummary":
        return cls(d["episode"], d["steps"], d["ret"], d["flight_time_s"], d["greedy_optimal"], d.get("vehicle"))


@dataclass(frozen=True)
class VehicleState:
    """Where the vehicle was, and how fast it moved, when a step was committed (grid frame; in a room with
    levels three components, z the altitude above the floor). The simulator resumes from it exactly; a real
    vehicle is wherever it is."""

    pos_m: tuple[float, ...]
    vel_mps: tuple[float, ...]

    def to_json(self) -> dict:
        return {"pos_m": list(self.pos_m), "vel_mps": list(self.vel_mps)}


@dataclass(frozen=True)
class StepRecord:
    """One committed learning step: the journal's ``{"t": "step", ...}`` line (docs/session-format.md).

    ``s --a--> s2`` with reward ``r``; ``q`` is Q(s, a) after this step's own update; ``done``: s2 is the
    goal; ``flight_s`` the move's flight time; ``trajectory`` its samples; ``vehicle`` where it ended;
    ``rng`` the generator's state after the step's draws; ``greedy_optimal`` only on an episode's last
    step (was the greedy policy optimal once it was committed), None on every other."""

    episode: int
    k: int
    s: Cell
    a: int
    r: float
    s2: Cell
    q: float
    done: bool
    flight_s: float
    trajectory: Sequence[Sample]
    vehicle: VehicleState
    rng: tuple[int, int]
    greedy_optimal: Optional[bool] = None
    team: Optional["TeamTag"] = None  # a team's step: which vehicle, which round; None alone

    def to_json(self) -> dict:
        """The journal line's object (key names and order as every uavq version wrote them). The
        trajectory is stored as three flat columns: compact, and several times cheaper to encode than a
        list of triples."""
        d = {"t": "step", "episode": self.episode, "k": self.k, "s": list(self.s), "a": self.a, "r": self.r,
             "s2": list(self.s2), "q": self.q, "done": self.done, "flight_s": self.flight_s,
             "traj": trajectory_columns(self.trajectory), "pos_m": list(self.vehicle.pos_m),
             "vel_mps": list(self.vehicle.vel_mps), "rng": list(self.rng)}
        if self.greedy_optimal is not None:
            d["opt"] = self.greedy_optimal
        if self.team is not None:
            d.update(self.team.to_json())
        return d

    @classmethod
    def from_json(cls, d: dict, trajectory: bool = True) -> "StepRecord":
        """A journal step object → the record; ValueError (or KeyError/TypeError/IndexError) if malformed.
        The caller names the file and line. ``trajectory`` False: the samples are left out (empty), for a
        replay, which needs everything but them."""
        s, s2, rng = d["s"], d["s2"], d["rng"]
        opt = d.get("opt")
        traj = trajectory_rows(d.get("traj", [])) if trajectory else ()
        team = TeamTag.from_json(d) if "vehicle" in d else None
        if len(s) == 3:  # a room with levels: 3-element cells, positions and velocities
            return cls(episode=_int(d["episode"]), k=_int(d["k"]), s=(_int(s[0]), _int(s[1]), _int(s[2])),
                       a=_int(d["a"]), r=_finite(d["r"], "r"), s2=(_int(s2[0]), _int(s2[1]), _int(s2[2])),
                       q=_finite(d["q"], "q"), done=bool(d["done"]), flight_s=_finite(d["flight_s"], "flight_s"),
                       trajectory=traj,
                       vehicle=VehicleState(_triple(d["pos_m"]), _triple(d["vel_mps"])),
                       rng=rng_state_of(rng), greedy_optimal=None if opt is None else bool(opt), team=team)
        return cls(episode=_int(d["episode"]), k=_int(d["k"]), s=(_int(s[0]), _int(s[1])), a=_int(d["a"]),
                   r=_finite(d["r"], "r"), s2=(_int(s2[0]), _int(s2[1])), q=_finite(d["q"], "q"), done=bool(d["done"]),
                   flight_s=_finite(d["flight_s"], "flight_s"), trajectory=traj,
                   vehicle=VehicleState(_pair(d["pos_m"]), _pair(d["vel_mps"])),
                   rng=rng_state_of(rng), greedy_optimal=None if opt is None else bool(opt), team=team)


@dataclass(frozen=True)
class TeamTag:
    """What a team's journal record adds (docs/teams.md): ``vehicle`` (1 to N) flew it in ``round`` (the
    team's lockstep rounds, 1-based: moves flown side by side share one); the first record committed in a
    round carries ``plan``, the ``(vehicle, action)`` moves of the round's other vehicles, then in flight, so a
    kill before they land loses nothing a resume cannot fly again exactly."""

    vehicle: int
    round: int
    plan: tuple[tuple[int, int], ...] = ()

    def to_json(self) -> dict:
        d = {"vehicle": self.vehicle, "round": self.round}
        if self.plan:
            d["plan"] = [list(m) for m in self.plan]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "TeamTag":
        return cls(_int(d["vehicle"]), _int(d["round"]), tuple((_int(v), _int(a)) for v, a in d.get("plan", ())))


RETURN_TYPE = "return"  # a journal record: a team vehicle's move back toward its start after its episode


@dataclass(frozen=True)
class ReturnRecord:
    """One committed move of a team vehicle flying back to its start after reaching the goal: the journal's
    ``{"t": "return", ...}`` line. Not a learning step: nothing is learned from it; it moves the vehicle's
    held cell, so a resume finds every vehicle where it is."""

    s: Cell
    s2: Cell
    a: int
    flight_s: float
    vehicle: VehicleState
    team: TeamTag

    def to_json(self) -> dict:
        return {"t": RETURN_TYPE, "s": list(self.s), "a": self.a, "s2": list(self.s2), "flight_s": self.flight_s,
                "pos_m": list(self.vehicle.pos_m), "vel_mps": list(self.vehicle.vel_mps), **self.team.to_json()}

    @classmethod
    def from_json(cls, d: dict) -> "ReturnRecord":
        vec = _triple if len(d["s"]) == 3 else _pair
        return cls(tuple(_int(x) for x in d["s"]), tuple(_int(x) for x in d["s2"]), _int(d["a"]),
                   _finite(d["flight_s"], "flight_s"), VehicleState(vec(d["pos_m"]), vec(d["vel_mps"])),
                   TeamTag.from_json(d))


LOST_TYPE = "lost"  # a journal record: a team vehicle lost in flight (its move not committed), and why


@dataclass(frozen=True)
class LostRecord:
    """A team vehicle lost in a round (docs/teams.md "Faults"): the journal's ``{"t": "lost", ...}`` line.
    Nothing is learned from it and its move is not committed: the vehicle holds its last committed cell, from
    which a resumed ``train-episode`` flies it again. ``reason`` is a :class:`StopReason`'s value; ``safe``
    whether it was confirmed landed (else its cells stayed reserved for the rest of that run)."""

    vehicle: int
    round: int
    s: Cell           # the move in flight, not committed: from s (the cell the vehicle holds) to s2
    s2: Cell
    reason: str
    message: str
    safe: bool

    def to_json(self) -> dict:
        return {"t": LOST_TYPE, "vehicle": self.vehicle, "round": self.round, "s": list(self.s), "s2": list(self.s2),
                "reason": self.reason, "message": self.message, "safe": self.safe}

    @classmethod
    def from_json(cls, d: dict) -> "LostRecord":
        if not isinstance(d["message"], str) or not isinstance(d["reason"], str) or not isinstance(d["safe"], bool):
            raise TypeError("reason, message and safe of the wrong type")
        return cls(_int(d["vehicle"]), _int(d["round"]), tuple(_int(x) for x in d["s"]),
                   tuple(_int(x) for x in d["s2"]), d["reason"], d["message"], d["safe"])


RNG_STATE_BOUND = 2**128  # PCG64's state and increment are 128-bit unsigned integers


def rng_state_of(v) -> tuple[int, int]:
    """A recorded generator state ``[state, inc]`` (a journal step's ``rng``, state.json's ``rng``) as the pair
    of whole numbers in [0, 2^128) that PCG64 holds; ValueError saying what is wrong otherwise. Every reader
    of a recorded state goes through here, so a value the generator cannot take is damage, named once."""
    if type(v) is list and len(v) == 2:  # (the fast path: every replayed step comes through here)
        a, b = v
        if type(a) is int and type(b) is int and 0 <= a < RNG_STATE_BOUND and 0 <= b < RNG_STATE_BOUND:
            return a, b
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ValueError(f"rng {v!r:.60} is not a pair [state, inc]")
    out = []
    for what, x in zip(("state", "inc"), v):
        if isinstance(x, bool) or not isinstance(x, int):
            raise ValueError(f"rng {what} {x!r:.60} is not a whole number")
        if not 0 <= x < RNG_STATE_BOUND:
            raise ValueError(f"rng {what} {x:.3e} is outside PCG64's range 0 to 2^128 - 1")
        out.append(x)
    return out[0], out[1]


def _finite(v, what: str = "value") -> float:
    """``v`` as a float if it is a finite number (JSON's NaN and Infinity, which Python reads, are not)."""
    if type(v) is float and v - v == 0.0:  # (the fast path; v - v is NaN for NaN and ±inf)
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{what} {v!r:.40} is not a number")
    f = float(v)
    if f != f or f in (float("inf"), float("-inf")):
        raise ValueError(f"{what} {v!r} is not a finite number")
    return f


def _int(v) -> int:
    if type(v) is int:
        return v
    if isinstance(v, bool) or int(v) != v:
        raise ValueError(f"{v!r} is not a whole number")
    return int(v)


def _pair(v) -> tuple[float, float]:
    if len(v) != 2:
        raise ValueError(f"{v!r} is not a pair")
    return _finite(v[0]), _finite(v[1])


def _triple(v) -> tuple[float, float, float]:
    if len(v) != 3:
        raise ValueError(f"{v!r} is not a triple")
    return _finite(v[0]), _finite(v[1]), _finite(v[2])


def trajectory_columns(trajectory: Sequence[Sample]) -> dict:
    """``(t_ms, x_mm, y_mm)`` samples as the journal stores them: three flat columns (four with levels:
    ``(t_ms, x_mm, y_mm, z_mm)`` samples add ``z_mm``)."""
    if not trajectory:
        return {"t_ms": [], "x_mm": [], "y_mm": []}
    if len(trajectory[0]) == 4:
        t, x, y, z = zip(*trajectory)
        return {"t_ms": t, "x_mm": x, "y_mm": y, "z_mm": z}
    t, x, y = zip(*trajectory)
    return {"t_ms": t, "x_mm": x, "y_mm": y}


def trajectory_rows(columns) -> list[Sample]:
    """Inverse of :func:`trajectory_columns` (a list of rows, as the oldest journals stored it, passes); a
    ValueError if it is not samples of numbers (:func:`check_trajectory`)."""
    check_trajectory(columns)
    if isinstance(columns, list):
        return [tuple(r) for r in columns]
    if "z_mm" in columns:
        return list(zip(columns["t_ms"], columns["x_mm"], columns["y_mm"], columns["z_mm"]))
    return list(zip(columns["t_ms"], columns["x_mm"], columns["y_mm"]))


_SAMPLE_TYPES = {int, float}


def check_trajectory(columns) -> None:
    """A step's ``traj`` is samples of numbers (ms, mm): three or four columns of one length, or (the oldest
    journals) a list of 3- or 4-number rows; a ValueError saying what is not. Checked a column at a time
    (``check`` runs it on every line of the journal)."""
    if isinstance(columns, list):
        cols = list(zip(*columns)) if columns else []
        if any(len(r) not in (3, 4) or len(r) != len(columns[0]) for r in columns):
            raise ValueError("traj rows are not 3 or 4 numbers each")
        keys = ("t_ms", "x_mm", "y_mm", "z_mm")
    elif isinstance(columns, dict):
        keys = ("t_ms", "x_mm", "y_mm", "z_mm") if "z_mm" in columns else ("t_ms", "x_mm", "y_mm")
        cols = [columns.get(k) for k in keys]
        if any(not isinstance(c, list) or len(c) != len(cols[0]) for c in cols):
            raise ValueError(f"traj columns {', '.join(keys)} are not lists of one length")
    else:
        raise ValueError(f"traj {columns!r:.40} is not samples")
    for key, col in zip(keys, cols):
        if not set(map(type, col)) <= _SAMPLE_TYPES or (float in set(map(type, col))
                                                       and not all(map(math.isfinite, col))):
            bad = next((v for v in col if type(v) not in _SAMPLE_TYPES or not math.isfinite(v)), None)
            raise ValueError(f"traj {key} holds {bad!r:.40}, not a number")
