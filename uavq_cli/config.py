"""A session's configuration: one set of frozen records, :class:`SessionConfig` and its sections, that the
CLI options and the stored file are both validated into, and the only form in which the rest of uavq reads
a configuration.

The records are stdlib dataclasses, and pydantic validates them (each field's ``Field`` bounds and
description, each section's ``__post_init__`` checks): importing pydantic's validation machinery costs
about as much as the rest of ``uavq status`` together, so it is imported only when something is
validated (:mod:`uavq_cli.validation`, the machinery every record shares). A config.json whose SHA-256
matches the one recorded when it was written (so one these records validated) is read with
:func:`trusted_config`, which builds the same records without validating them again and fills in the
defaults for fields older sessions lack. Everything else (a writable open, a hand-edited file, options)
validates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Literal, Optional

from .errors import InvalidConfig
from .grid import SMALL_ROOM_MAX_CELLS, Grid, format_cell
from .validation import Section, construct, first_error, validator

if TYPE_CHECKING:  # the field annotations name Field; validator() imports it when it first builds a validator
    from pydantic import Field, ValidationError

SCHEMA_VERSION = 1  # of config.json and state.json (docs/session-format.md)

# Defaults that CLI option declarations show, named once here and used by the field defaults below.
# The paper gives no epsilon. 0.5 is the value whose median convergence episode over many seeds matches
# the paper's 39 simulated episodes; docs/epsilon.md has the sweep that chose it.
DEFAULT_EPSILON = 0.5
PAPER_KP, PAPER_KI, PAPER_KD = 0.8, 0.0, 0.9  # the paper's tuned PID gains
PAPER_RADIUS_M = 0.3                           # the paper's arrival radius d
DEFAULT_TAU_S = 1.5
DEFAULT_PATIENCE = 10  # train-episode --until-converged: optimal episodes in a row (and reproduce's estimate of it)
# the EKF origin and home uavq gives a vehicle with no global position (indoors, no GPS): ArduPilot's test
# field (CMAC, the ArduPilot SITL's default home). Set your lab's own: the autopilot takes its magnetic
# declination from it.
DEFAULT_GPS_ORIGIN = (-35.363261, 149.16523, 584.0)
MOCAP_FRAMES = ("yup", "zup", "enu", "ned")

MAX_CELLS = 4_000_000  # a 2000x2000 grid: a 128 MB Q-table
MAX_SEED = 2**63 - 1   # a seed fits a signed 64-bit integer, as any tool that reads config.json can hold it


@dataclass(frozen=True)
class GridConfig(Section):
    width: Annotated[int, Field(ge=1, le=10_000, description="cells along x (East)")] = 5
    height: Annotated[int, Field(ge=1, le=10_000, description="cells along y (North)")] = 5
    # (x, y), or (x, y, z) in a room with levels: the length is checked against the room (__post_init__)
    start: Annotated[tuple[int, ...], Field(description="start cell (x, y), or (x, y, z) with levels, 1-based")] = (1, 1)
    goal: Annotated[tuple[int, ...], Field(description="goal cell (x, y), or (x, y, z) with levels, 1-based")] = (5, 5)
    obstacles: Annotated[tuple[tuple[int, ...], ...], Field(description="cells the UAV cannot enter")] = ()
    cell_size_m: Annotated[float, Field(gt=0, le=100, description=(
        "distance between neighbouring cell centres, m"))] = 1.0
    altitude_m: Annotated[float, Field(gt=0, le=100, description=(
        "flight altitude above the floor (a room with levels: the lowest level's), m"))] = 1.0
    # a room with altitude levels (3-D); a 2-D room has none of these keys in config.json (see _trim)
    levels: Annotated[Optional[int], Field(ge=1, le=1000, description=(
        "altitude levels (cells along z, up); absent: the 2-D room at one flight altitude"))] = None
    level_spacing_m: Annotated[float, Field(gt=0, le=100, description=(
        "height between neighbouring levels, m (a room with levels)"))] = 1.0
    floor_m: Annotated[float, Field(ge=0, le=100, description=(
        "safe floor: no level may be lower, and the altitude fence's bottom, m (a room with levels)"))] = 0.5
    ceiling_m: Annotated[float, Field(gt=0, le=1000, description=(
        "the room's ceiling: the highest level plus the fence margin must stay below it, m (a room with "
        "levels)"))] = 3.5

    def __post_init__(self) -> None:
        cells = self.width * self.height * (self.levels or 1)
        if cells > MAX_CELLS:
            size = f"{self.width}x{self.height}" + (f"x{self.levels}" if self.levels is not None else "")
            raise ValueError(f"a {size} grid has {cells:,} cells; uavq keeps "
                             f"its Q-table in memory and allows at most {MAX_CELLS:,}")
        if self.levels is not None:
            self._check_levels()
        g = self.to_grid()
        size = f"{self.width}x{self.height}" + (f"x{self.levels}" if self.levels is not None else "")
        for name, cell in (("start", self.start), ("goal", self.goal)):
            if len(cell) != g.dims:
                raise ValueError(f"{name} {','.join(map(str, cell))} is not a cell of the {size} grid: expected "
                                 + ("X,Y,Z (x, y and the level z)" if g.dims == 3 else "X,Y"))
            if not g.contains(cell):
                raise ValueError(f"{name} {format_cell(cell)} is outside the {size} grid")
            if cell in g.obstacles:
                raise ValueError(f"{name} {format_cell(cell)} is on an obstacle")
        for ob in self.obstacles:
            if len(ob) != g.dims:
                raise ValueError(f"obstacle {','.join(map(str, ob))} is not a cell of the {size} grid: expected "
                                 + ("X,Y,Z" if g.dims == 3 else "X,Y"))
            if not g.contains(ob):
                raise ValueError(f"obstacle {format_cell(ob)} is outside the {size} grid")
        if self.start == self.goal:
            raise ValueError(f"start and goal are the same cell {format_cell(self.start)}")
        # a BFS over a big grid costs seconds, too much for every load: init and train check those
        if cells <= SMALL_ROOM_MAX_CELLS:
            g.check_reachable()

    def _check_levels(self) -> None:
        """Every level above the safe floor and below the ceiling (the fence margin is checked with the
        drone settings, :meth:`SessionConfig.__post_init__`)."""
        top = self.level_altitude_m(self.levels)
        if self.altitude_m < self.floor_m:
            raise ValueError(f"the lowest level flies at {self.altitude_m:g} m, below the safe floor "
                             f"{self.floor_m:g} m")
        if top >= self.ceiling_m:
            raise ValueError(f"level {self.levels} flies at {top:g} m, not below the ceiling {self.ceiling_m:g} m")

    def level_altitude_m(self, z: int) -> float:
        """Altitude above the floor of level ``z`` (a room with levels), m."""
        return self.altitude_m + (z - 1) * self.level_spacing_m

    def _trim(self, data: dict) -> dict:
        if self.levels is None:  # the 2-D room's config.json stays byte for byte what it always was
            for key in _LEVEL_KEYS:
                data.pop(key, None)
        return data

    def to_grid(self) -> Grid:
        return Grid(self.width, self.height, tuple(self.start), tuple(self.goal),
                    frozenset(tuple(o) for o in self.obstacles), self.levels)


_LEVEL_KEYS = ("levels", "level_spacing_m", "floor_m", "ceiling_m")


# |reward| ≤ 1e9: a return sums one reward per step and Q-values are bounded by such sums, so even a
# trillion-step history stays far inside float range (1e308 would overflow on the first update)
MAX_ABS_REWARD = 1e9


@dataclass(frozen=True)
class RewardConfig(Section):
    goal: Annotated[float, Field(ge=-MAX_ABS_REWARD, le=MAX_ABS_REWARD, description=(
        "reward for the step that reaches the goal, within ±1e9"))] = 100.0
    step: Annotated[float, Field(ge=-MAX_ABS_REWARD, le=MAX_ABS_REWARD, description=(
        "reward for every other step, within ±1e9"))] = -1.0


@dataclass(frozen=True)
class LearningConfig(Section):
    alpha: Annotated[float, Field(gt=0, le=1, description="learning rate α in (0, 1]")] = 0.1
    gamma: Annotated[float, Field(ge=0, le=1, description="discount factor γ in [0, 1]")] = 0.9
    epsilon: Annotated[float, Field(ge=0, le=1, description="exploration probability ε in [0, 1]")] = DEFAULT_EPSILON
    epsilon_decay: Annotated[float, Field(gt=0, le=1, description=(
        "ε of episode e is ε·decay^(e−1), in (0, 1]; 1 keeps it constant, as the paper does"))] = 1.0
    epsilon_min: Annotated[float, Field(ge=0, le=1, description=(
        "a decaying ε never falls below this, in [0, ε]"))] = 0.0
    seed: Annotated[int, Field(ge=0, le=MAX_SEED, description=(
        "seed of the session's random generator, 0 to 2**63−1"))] = 0

    def __post_init__(self) -> None:
        if self.epsilon_min > self.epsilon:
            raise ValueError(f"the ε floor {self.epsilon_min:g} is above ε {self.epsilon:g}")


@dataclass(frozen=True)
class ControllerConfig(Section):
    kp: Annotated[float, Field(ge=0, description="proportional gain, (m/s)/m")] = PAPER_KP
    ki: Annotated[float, Field(ge=0, description="integral gain, (m/s)/(m·s)")] = PAPER_KI
    kd: Annotated[float, Field(ge=0, description="derivative gain, (m/s)/(m/s)")] = PAPER_KD
    radius_m: Annotated[float, Field(gt=0, description="arrival radius d around the cell centre, m")] = PAPER_RADIUS_M
    dwell_s: Annotated[float, Field(ge=0, le=60, description=(
        "time to stay inside the radius before arriving, s"))] = 0.2
    max_speed_mps: Annotated[float, Field(gt=0, le=20, description="horizontal speed command clamp, m/s")] = 1.0
    # m·s (the integral of a metre error over seconds), not milliseconds; config.json keeps its first name
    integral_limit_m_s: Annotated[float, Field(gt=0, alias="integral_limit_ms",
                                               description="anti-wind-up bound on |∫e dt|, m·s")] = 1.0
    rate_hz: Annotated[float, Field(ge=1, le=200, description="control loop rate, Hz")] = 20.0
    move_timeout_s: Annotated[float, Field(gt=0, le=3600, description="a move not arrived by then fails, s")] = 30.0


@dataclass(frozen=True)
class SimConfig(Section):
    tau_s: Annotated[float, Field(gt=0, le=60, description=(
        "first-order lag of velocity behind the command, s"))] = DEFAULT_TAU_S
    # bounded: 1e308 is finite, but the simulated position overflows to inf on the first tick
    wind_x_mps: Annotated[float, Field(ge=-100, le=100, description="steady wind along x, m/s, within ±100")] = 0.0
    wind_y_mps: Annotated[float, Field(ge=-100, le=100, description="steady wind along y, m/s, within ±100")] = 0.0
    gust_std_mps: Annotated[float, Field(ge=0, le=100, description=(
        "std of random gusts added to the velocity, m/s"))] = 0.0
    noise_std_m: Annotated[float, Field(ge=0, le=100, description="std of position measurement noise, m")] = 0.0
    yaw_deg: Annotated[float, Field(description=(
        "heading of the simulated body's forward axis from grid x, deg"))] = 0.0


MOVES = ("pid", "trajectory")
DEFAULT_MAX_ACCEL_MPS2 = 2.0  # a conservative indoor limit for a 250 g quad and a 1.5 kg frame alike (docs/moves.md)
# no multirotor uavq flies accelerates harder in the horizontal: a racing quad's tilt limit near 60° is ~17 m/s²
MAX_ACCEL_LIMIT_MPS2 = 20.0


@dataclass(frozen=True)
class FlightConfig(Section):
    """How each move is flown, beyond the paper: a flight setting (``uavq set`` changes it), as nothing learned
    depends on it. Absent from config.json while every field has its default (the paper's PID)."""

    move: Annotated[Literal[MOVES], Field(description=(
        "pid: the paper's PD to each cell behind the speed clamp; trajectory: a profile inside --max-speed and "
        "--max-accel that the autopilot's position controller tracks (docs/moves.md)"))] = "pid"
    max_accel_mps2: Annotated[float, Field(gt=0, le=MAX_ACCEL_LIMIT_MPS2, description=(
        "--move trajectory: the profile's acceleration limit, m/s², above 0 and at most 20"))] = DEFAULT_MAX_ACCEL_MPS2


@dataclass(frozen=True)
class MavlinkConfig(Section):
    connect: Annotated[Optional[str], Field(description=(
        "MAVLink URL, e.g. udpin:0.0.0.0:14550 or tcp:127.0.0.1:5760"))] = None
    origin_n_m: Annotated[float, Field(ge=-1e6, le=1e6, description=(
        "local NED north of cell (1,1)'s centre, m"))] = 0.0
    origin_e_m: Annotated[float, Field(ge=-1e6, le=1e6, description="local NED east of cell (1,1)'s centre, m")] = 0.0
    heading_deg: Annotated[float, Field(ge=-360, le=360, description=(
        "heading of the grid's x axis, degrees clockwise from north (90: grid x is east and the grid's North "
        "action flies north)"))] = 90.0
    fence_margin_m: Annotated[float, Field(ge=0, le=100, description=(
        "geofence: how far outside the grid's box (and above the flight altitude) the vehicle may go before it is"
        " landed, m"))] = 0.5
    fence_lookahead_s: Annotated[float, Field(gt=0, le=10, description=(
        "velocity setpoints are clipped so this much of them stays inside the fence, s"))] = 1.0
    battery_min_pct: Annotated[float, Field(ge=0, le=100, description=(
        "land and pause the episode below this battery charge, %"))] = 25.0
    battery_min_v: Annotated[Optional[float], Field(ge=0, le=100, description=(
        "land and pause below this battery voltage, V (off if unset)"))] = None
    heartbeat_timeout_s: Annotated[float, Field(gt=0, le=600, description=(
        "wall time to wait for the autopilot's first HEARTBEAT, s"))] = 10.0
    link_timeout_s: Annotated[float, Field(gt=0, le=60, description=(
        "no telemetry for this long (wall time) is a lost link, s"))] = 3.0
    command_timeout_s: Annotated[float, Field(gt=0, le=60, description=(
        "wall time to wait for a COMMAND_ACK or a confirmed mode change, s"))] = 5.0
    position_timeout_s: Annotated[float, Field(gt=0, le=3600, description=(
        "wall time to wait for a local position estimate (the EKF origin can take ~40 s), s"))] = 120.0
    prearm_timeout_s: Annotated[float, Field(gt=0, le=3600, description=(
        "wall time to wait for the pre-arm checks to pass, s"))] = 60.0
    takeoff_timeout_s: Annotated[float, Field(gt=0, le=600, description=(
        "vehicle time allowed to reach the flight altitude, s"))] = 30.0
    land_timeout_s: Annotated[float, Field(gt=0, le=600, description=(
        "vehicle time allowed to land and disarm, s"))] = 60.0
    altitude_tolerance_m: Annotated[float, Field(gt=0, le=10, description=(
        "the vehicle is at the flight altitude within this, m"))] = 0.2
    altitude_kp: Annotated[float, Field(gt=0, le=10, description=(
        "vertical P gain holding the flight altitude, (m/s)/m"))] = 1.0
    max_vertical_speed_mps: Annotated[float, Field(gt=0, le=5, description="vertical speed command clamp, m/s")] = 0.5
    gcs_system_id: Annotated[int, Field(ge=1, le=255, description="MAVLink system id uavq sends as")] = 255
    gps_origin: Annotated[tuple[float, float, float], Field(description=(
        "the EKF origin and home uavq sets on a vehicle without a global position (indoors, no GPS): "
        "latitude, longitude (deg) and altitude above sea level (m)"))] = DEFAULT_GPS_ORIGIN
    mocap: Annotated[Optional[str], Field(description=(
        "the motion-capture source uavq streams to the autopilot as external navigation while it flies: "
        "udp:PORT, motioncapture:TYPE[:HOST] or sitl:MAVLINK-URL (none: the autopilot has its own position)"))] = None
    mocap_body: Annotated[Optional[str], Field(description=(
        "the rigid body's name in the mocap stream (none: the only or first one)"))] = None
    mocap_frame: Annotated[Literal[MOCAP_FRAMES], Field(description=(
        "the mocap's axes: yup (OptiTrack, Motion Analysis), zup (Vicon, Qualisys), enu (ROS) or ned; its +X "
        "is local north (enu: +Y)"))] = "yup"
    mocap_timeout_s: Annotated[float, Field(gt=0, le=10, description=(
        "no mocap pose for this long (vehicle time) in flight lands the vehicle, s"))] = 0.3
    mocap_min_rate_hz: Annotated[float, Field(gt=0, le=1000, description=(
        "a mocap stream slower than this (vehicle time) lands the vehicle, Hz"))] = 20.0
    mocap_jump_m: Annotated[float, Field(gt=0, le=100, description=(
        "a step between two consecutive mocap poses longer than this (a tracking swap) lands the vehicle, m"))] = 0.3
    connects: Annotated[tuple[str, ...], Field(description=(
        "a team: vehicles 2 to N's MAVLink URLs, in order (vehicle 1's is connect)"))] = ()
    mocap_bodies: Annotated[tuple[str, ...], Field(description=(
        "a team indoors: vehicles 2 to N's rigid bodies in the mocap stream, in order (vehicle 1's is "
        "mocap_body)"))] = ()
    system_id: Annotated[Optional[int], Field(ge=1, le=255, description=(
        "the autopilot's MAVLink system id on its link: only its HEARTBEAT is taken (a router or one radio "
        "carrying several vehicles); none: the first autopilot heard"))] = None
    system_ids: Annotated[tuple[Annotated[int, Field(ge=1, le=255)], ...], Field(description=(
        "a team: vehicles 2 to N's autopilot system ids, in order (vehicle 1's is system_id)"))] = ()

    def __post_init__(self) -> None:
        lat, lon, alt = self.gps_origin
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= alt <= 10000) or (lat, lon) == (0, 0):
            raise ValueError(f"gps origin {lat:g},{lon:g},{alt:g}: latitude within ±90°, longitude within ±180°, "
                             f"altitude -1000 to 10000 m, and not 0,0 (autopilots read that as unset)")

    def _trim(self, data: dict) -> dict:
        # a one-vehicle session's config.json stays byte for byte
        for key in ("connects", "mocap_bodies", "system_ids"):
            if not data.get(key):
                data.pop(key, None)
        if data.get("system_id") is None:  # as does any session without --sysid
            data.pop("system_id", None)
        return data

    def for_vehicle(self, v: int) -> "MavlinkConfig":
        """The settings vehicle ``v`` (0-based) of a team flies with: its own URL, rigid body and system id
        as ``connect``, ``mocap_body`` and ``system_id`` (vehicle 0's are those already)."""
        if v == 0:
            return self
        body = self.mocap_bodies[v - 1] if self.mocap_bodies else self.mocap_body
        return self.model_copy(update={"connect": self.connects[v - 1] if self.connects else None,
                                       "mocap_body": body, "connects": (), "mocap_bodies": (),
                                       "system_id": self.system_ids[v - 1] if self.system_ids else None,
                                       "system_ids": ()})


@dataclass(frozen=True)
class PlanningConfig(Section):
    """Beyond the paper: planning on the model of the room learned from the flown moves (uavq_cli.planning)."""

    mode: Annotated[Literal["none", "dyna", "sweep", "rmax"], Field(description=(
        "none: the paper's Q-learning alone; dyna: Dyna-Q, N replayed Q-learning updates per flown step; sweep: "
        "prioritized sweeping with N full backups per flown step, or value iteration on the learned model when N "
        "is 0; rmax: R-max exploration, untried moves valued as if they reached the goal, exact values of the "
        "learned model (N must be 0)"))] = "none"
    steps: Annotated[int, Field(ge=0, le=1_000_000, description=(
        "N, planned updates per flown step (sweep: 0 = value iteration to convergence)"))] = 0

    def __post_init__(self) -> None:
        if self.mode == "dyna" and self.steps < 1:
            raise ValueError("dyna needs at least one planned update per flown step (N ≥ 1)")
        if self.mode == "none" and self.steps:
            raise ValueError(f"{self.steps} planned updates need a planning mode (--planning dyna or sweep)")
        if self.mode == "rmax" and self.steps:
            raise ValueError("rmax takes no --planning-steps: its values are exact after every flown step (N = 0)")


@dataclass(frozen=True)
class WarmStart(Section):
    """Where a warm-started session's initial values and model came from (``uavq init --from-session``)."""

    session: Annotated[str, Field(description="name of the session the values were copied from")]
    path: Annotated[str, Field(description="its folder at the time of the copy")]
    total_steps: Annotated[int, Field(ge=0, description="steps it had flown")]
    episodes: Annotated[int, Field(ge=0, description="episodes it had finished")]
    transitions: Annotated[int, Field(ge=0, description="tried (cell, action) pairs copied as the model")]
    backend: Annotated[str, Field(description="the backend it was trained on")]
    planning: Annotated[str, Field(description="its planning mode")]
    q_sha256: Annotated[str, Field(description="SHA-256 of the copied Q-table's .npy bytes (warm-q.npy)")]
    model_sha256: Annotated[Optional[str], Field(description="SHA-256 of warm-model.json's bytes (none in "
                                                             "sessions from before it was recorded)")] = None


MAX_VEHICLES = 16


@dataclass(frozen=True)
class TeamConfig(Section):
    """A team of vehicles learning one room (docs/teams.md): vehicle 1 starts at ``grid.start``, vehicles 2 to
    N at ``starts`` (in order). A one-vehicle session has no ``team`` key in config.json (see _trim)."""

    vehicles: Annotated[int, Field(ge=1, le=MAX_VEHICLES, description="vehicles sharing the Q-table")] = 1
    starts: Annotated[tuple[tuple[int, ...], ...], Field(description=(
        "start cells of vehicles 2 to N (vehicle 1's is grid.start)"))] = ()
    separation: Annotated[int, Field(ge=1, le=100, description=(
        "K: cells any two vehicles hold are at least K apart in Chebyshev distance (1: never the same cell)"))] = 1
    rule: Annotated[Literal["naive", "wait", "claims"], Field(description=(
        "how the vehicles share the room (docs/teams.md): naive (a refused vehicle yields), wait (it waits for "
        "a cell its holder is leaving this round), claims (wait, and with rmax a pair another vehicle is "
        "flying this round counts as tried)"))] = "naive"

    def _trim(self, data: dict) -> dict:
        if self.rule == "naive":  # a team from before the rules existed keeps its config.json (and digest)
            data.pop("rule", None)
        return data

    def __post_init__(self) -> None:
        if len(self.starts) != self.vehicles - 1:
            raise ValueError(f"{self.vehicles} vehicles need {self.vehicles} start cells, one per vehicle "
                             f"(vehicle 1's is grid.start); {len(self.starts) + 1} given")


@dataclass(frozen=True)
class SessionConfig(Section):
    schema_version: Literal[1] = SCHEMA_VERSION
    grid: GridConfig = field(default_factory=GridConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    backend: Literal["sim", "mavlink", "none"] = "sim"  # none: journalled by uavq/Room-v0 with flight="none"
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    warm_start: Optional[WarmStart] = None
    flight: FlightConfig = field(default_factory=FlightConfig)
    team: TeamConfig = field(default_factory=TeamConfig)

    def __post_init__(self) -> None:
        g = self.grid
        self._check_radius()
        self._check_team()
        self._check_team_links()
        self._check_rmax_rewards()
        if g.levels is not None:  # the altitude fence (the levels + its margin) must fit under the ceiling
            top = g.level_altitude_m(g.levels) + self.mavlink.fence_margin_m
            if top > g.ceiling_m:
                raise ValueError(f"level {g.levels} at {g.level_altitude_m(g.levels):g} m plus the fence margin "
                                 f"{self.mavlink.fence_margin_m:g} m reaches {top:g} m, above the ceiling "
                                 f"{g.ceiling_m:g} m")

    def _check_team(self) -> None:
        """Every vehicle's start a free cell of the room, none the goal, any two at least the separation apart."""
        t, g = self.team, self.grid
        if t.vehicles == 1:
            return
        from .team import check_starts

        check_starts(g.to_grid(), (tuple(g.start),) + tuple(tuple(c) for c in t.starts), t.separation)

    def _check_team_links(self) -> None:
        """A team's per-vehicle URLs and rigid bodies: none, or one for each of vehicles 2 to N."""
        n, m = self.team.vehicles, self.mavlink
        for what, values, opt in (("MAVLink URLs", m.connects, "--connect"), ("rigid bodies", m.mocap_bodies,
                                                                              "--mocap-body")):
            if values and len(values) != n - 1:
                raise ValueError(f"{len(values) + 1} {what} ({opt}) for {n} vehicles: give one per vehicle")
        if m.system_ids and (len(m.system_ids) != n - 1 or m.system_id is None):  # (a vehicle's own: system_id)
            raise ValueError(f"{len(m.system_ids) + (m.system_id is not None)} system ids (--sysid) for {n} "
                             f"vehicles: give one per vehicle, or none")
        from .drone.url import check_vehicle_links

        try:
            check_vehicle_links([m.connect, *m.connects], [m.system_id, *m.system_ids], m.gcs_system_id,
                                m.mocap is not None)
        except InvalidConfig as exc:
            raise ValueError(str(exc)) from None
        if n > 1 and m.mocap and (m.mocap_body is None or len(m.mocap_bodies) != n - 1):
            raise ValueError(f"a team of {n} indoors needs one --mocap-body per vehicle, in order: each vehicle "
                             f"flies on its own rigid body")

    def _check_rmax_rewards(self) -> None:
        """rmax values a route by its length: that needs rewards under which a shorter path is worth more
        (γ > 0 and step < (1 − γ)·goal), as the proof and the paper's "optimal" (fewest moves) assume."""
        if self.planning.mode != "rmax":
            return
        g, goal, step = self.learning.gamma, self.rewards.goal, self.rewards.step
        if not (g > 0 and step < (1 - g) * goal):
            raise ValueError(f"--planning rmax needs rewards under which a shorter path is worth more: γ > 0 and "
                             f"step reward < (1 − γ) × goal reward (here γ={g:g}, step {step:g}, goal {goal:g})")

    def _check_radius(self) -> None:
        """The arrival radius d below half the cell size: arriving then means being nearer the target cell's
        centre than any neighbour's (a radius as large as a cell would count a move as arrived before it
        left its start). Between levels, d below the level spacing: the target's sphere never holds the
        cell the move left. A new room must also keep its levels apart as its cells are, which
        :meth:`check_levels_distinct` checks when a session is created: not here, so that a session an older
        uavq made (levels 0.5 m apart by default, d = 0.3 m) still loads, trains and takes ``uavq set``."""
        d, g = self.controller.radius_m, self.grid
        if d >= g.cell_size_m / 2:
            raise ValueError(f"the arrival radius {d:g} m (--radius) must be below half the cell size "
                             f"{g.cell_size_m:g} m (--cell-size), so that arriving means being over the target cell")
        if g.levels is not None and g.levels > 1 and d >= g.level_spacing_m:
            raise ValueError(f"the arrival radius {d:g} m (--radius) must be below the level spacing "
                             f"{g.level_spacing_m:g} m (--level-spacing), so that a move up or down cannot arrive "
                             f"where it started")

    def check_levels_distinct(self) -> None:
        """For a new session: the arrival radius d below half the level spacing, as it is below half the cell
        size, so the arrival spheres of neighbouring levels do not overlap and a climb or a descent only
        arrives nearer its target level than the one it left. InvalidConfig (naming the options) if not."""
        d, g = self.controller.radius_m, self.grid
        if g.levels is not None and g.levels > 1 and d >= g.level_spacing_m / 2:
            raise InvalidConfig(f"the arrival radius {d:g} m (--radius) must be below half the level spacing "
                                f"{g.level_spacing_m:g} m (--level-spacing): neighbouring levels' arrival spheres "
                                f"would overlap, so a move up or down could arrive short of its level (give a "
                                f"--level-spacing above {2 * d:g} m, or a smaller --radius)")

    def _trim(self, data: dict) -> dict:
        data["grid"] = self.grid._trim(data["grid"])
        data["mavlink"] = self.mavlink._trim(data["mavlink"])
        if self.flight == FlightConfig():  # a session flown as the paper flies keeps its config.json byte for byte
            data.pop("flight", None)
        if self.team == TeamConfig():  # a one-vehicle session too
            data.pop("team", None)
        else:
            data["team"] = self.team._trim(data["team"])
        return data


_SECTIONS = {"grid": GridConfig, "rewards": RewardConfig, "learning": LearningConfig,
             "controller": ControllerConfig, "sim": SimConfig, "mavlink": MavlinkConfig, "planning": PlanningConfig,
             "flight": FlightConfig, "team": TeamConfig}


# the sections `uavq set` may change: where and how moves are flown. Everything else shaped what was learned.
FLIGHT_SECTIONS = ("backend", "mavlink", "flight")


def learning_digest(config: "SessionConfig") -> str:
    """SHA-256 of the configuration that shapes learning: every field but the flight settings
    (:data:`FLIGHT_SECTIONS`), as the validated record dumps it (so a file from before a field existed,
    rewritten by ``uavq set`` with that field's default, digests the same). A journal's header records it:
    a config edited past its flight settings no longer matches the journal it would be read with."""
    return _digest_of({k: v for k, v in config.model_dump(mode="json").items() if k not in FLIGHT_SECTIONS})


def _digest_of(body: dict) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()).hexdigest()


def config_trusted(data: dict, file_sha256: str, recorded_sha256, header: Optional[dict]) -> bool:
    """Whether a config.json object may be read without validating it again (:func:`trusted_config`): its
    SHA-256 is the one state.json recorded when it was validated, and, in a journal with a header, its
    learning settings as the file holds them digest to the header's ``learning_sha256`` — the seal a trainer
    checks (state.json's hash alone can be recomputed along with an edit). Anything else is validated and
    compared with the header (:func:`learning_digest`), so every reader refuses what a trainer refuses. A
    file from before a field existed digests otherwise than its validated record: it is validated, as
    before."""
    if recorded_sha256 != file_sha256:
        return False
    if header is None:  # a journal from before the header: state.json's hash is the only seal there is
        return True
    try:
        body = {k: v for k, v in data.items() if k not in FLIGHT_SECTIONS}
        return header.get("learning_sha256") == _digest_of(body)
    except (TypeError, ValueError):  # a value JSON cannot dump canonically: validation says what
        return False


def trusted_config(data: dict) -> Optional[SessionConfig]:
    """``data``, a config.json object these records validated when it was written (its recorded SHA-256
    says so), as a SessionConfig without validating it again: lists become tuples as validation makes them,
    and fields or sections the file lacks (it predates them) take their defaults. None if ``data`` is not
    shaped like one (a key this uavq does not know, a required field missing): validate it instead."""
    try:
        values = {k: v for k, v in data.items() if k not in _SECTIONS and k != "warm_start"}
        values.update({name: construct(cls, data.get(name) or {}) for name, cls in _SECTIONS.items()})
        ws = data.get("warm_start")
        values["warm_start"] = None if ws is None else construct(WarmStart, ws)
        return construct(SessionConfig, values)
    except (KeyError, TypeError, AttributeError):
        return None


def build_config(data: dict) -> SessionConfig:
    """Validate a nested dict into a SessionConfig, raising InvalidConfig with one line on failure."""
    from pydantic import ValidationError

    try:
        return SessionConfig.model_validate(data)
    except ValidationError as exc:
        raise InvalidConfig(first_error(exc)) from None


def check_mavlink_url(url: str) -> str:
    """``url`` if it is a MAVLink connection uavq can open (:func:`uavq_cli.drone.url.parse_mavlink_url`,
    the one owner of the grammar), else InvalidConfig saying so."""
    from .drone.url import parse_mavlink_url

    parse_mavlink_url(url)
    return url


def with_heartbeat_timeout(cfg: "SessionConfig", timeout_s: Optional[float]) -> "SessionConfig":
    """``cfg`` with ``mavlink.heartbeat_timeout_s`` replaced for one run (None: unchanged); bounds as the model's."""
    if timeout_s is None:
        return cfg
    from pydantic import ValidationError

    try:
        m = MavlinkConfig.model_validate({**cfg.mavlink.model_dump(), "heartbeat_timeout_s": timeout_s})
    except ValidationError as exc:
        raise InvalidConfig(f"--heartbeat-timeout: {first_error(exc).split(': ', 1)[-1]}") from None
    return cfg.model_copy(update={"mavlink": m})


@dataclass(frozen=True)
class Setting:
    """One setting of a session, for ``uavq config``: where it lives in config.json, its value (JSON types)
    and where it came from: "default" (what init gives when the option is not given) or "chosen" (an
    option of init, or uavq set, gave another value; which of the two is not recorded)."""

    section: str
    key: str
    value: object
    source: str


def describe_settings(cfg: SessionConfig) -> list[Setting]:
    """Every setting of ``cfg``, section by section in config.json's order, each against its default."""
    out = []
    for section, cls in (("grid", GridConfig), ("rewards", RewardConfig), ("learning", LearningConfig),
                         ("controller", ControllerConfig), ("sim", SimConfig), ("planning", PlanningConfig),
                         ("mavlink", MavlinkConfig), ("flight", FlightConfig)):
        record = getattr(cfg, section)
        values = record.model_dump(mode="json")
        defaults = validator(cls).dump_python(cls(), mode="json", by_alias=True)
        if section == "grid":  # init's defaults follow the room: start at its first cell, goal at the far corner
            dims = 2 if record.levels is None else 3
            defaults["start"] = [1] * dims
            defaults["goal"] = [record.width, record.height] + ([] if dims == 2 else [record.levels])
        for key, value in values.items():
            out.append(Setting(section, key, value, "default" if value == defaults.get(key) else "chosen"))
    if cfg.team.vehicles > 1:  # a team's (a one-vehicle session's settings are listed as they always were)
        out += [Setting("team", k, v, "chosen") for k, v in cfg.team.model_dump(mode="json").items()]
    out.append(Setting("session", "backend", cfg.backend, "default" if cfg.backend == "sim" else "chosen"))
    if cfg.warm_start is None:
        out.append(Setting("session", "warm_start", None, "default"))
    else:  # init --from-session: where its table came from, each field its own row
        out += [Setting("warm_start", k, v, "chosen") for k, v in cfg.warm_start.model_dump(mode="json").items()]
    return out
