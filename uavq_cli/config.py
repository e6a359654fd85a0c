"""A session's configuration: one pydantic model, :class:`SessionConfig`, validates the CLI options and the
stored file alike, and is the only form in which the rest of uavq reads a configuration.

Validating costs start-up (pydantic builds a model's validator on its first use), more than ``uavq status``
may spend. So the models are built lazily (``defer_build``), and a config.json whose SHA-256 matches the
one recorded when it was written, that is one this model validated, is read with :func:`trusted_config`:
the same models, constructed without validation, with the defaults filled in for fields that sessions
written before them lack. Everything else (a writable open, a hand-edited file, options) validates.
"""

from __future__ import annotations

import typing
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import InvalidConfig
from .grid import Grid, format_cell

SCHEMA_VERSION = 1  # of config.json and state.json (docs/session-format.md)

# Defaults that CLI option declarations show, named once here and used by the Field defaults below.
# The paper gives no epsilon. 0.5 is the value whose median convergence episode over many seeds matches
# the paper's 39 simulated episodes; docs/epsilon.md has the sweep that chose it.
DEFAULT_EPSILON = 0.5
PAPER_KP, PAPER_KI, PAPER_KD = 0.8, 0.0, 0.9  # the paper's tuned PID gains
PAPER_RADIUS_M = 0.3                           # the paper's arrival radius d
DEFAULT_TAU_S = 1.5

MAX_CELLS = 4_000_000  # a 2000x2000 grid: a 128 MB Q-table


class _Model(BaseModel):
    # defer_build: a model's validator is built on its first validation, not when this module is imported,
    # so a read that trusts its file (trusted_config) never pays for it
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, defer_build=True)


class GridConfig(_Model):
    width: int = Field(5, ge=1, le=10_000, description="cells along x (East)")
    height: int = Field(5, ge=1, le=10_000, description="cells along y (North)")
    start: tuple[int, int] = Field((1, 1), description="start cell (x, y), 1-based")
    goal: tuple[int, int] = Field((5, 5), description="goal cell (x, y), 1-based")
    obstacles: tuple[tuple[int, int], ...] = Field((), description="cells the UAV cannot enter")
    cell_size_m: float = Field(1.0, gt=0, le=100, description="distance between neighbouring cell centres, m")
    altitude_m: float = Field(1.0, gt=0, le=100, description="flight altitude above the floor, m")

    @model_validator(mode="after")
    def _cells_make_sense(self) -> "GridConfig":
        if self.width * self.height > MAX_CELLS:
            raise ValueError(f"a {self.width}x{self.height} grid has {self.width * self.height:,} cells; uavq keeps "
                             f"its Q-table in memory and allows at most {MAX_CELLS:,}")
        g = self.to_grid()
        for name, cell in (("start", self.start), ("goal", self.goal)):
            if not g.contains(cell):
                raise ValueError(f"{name} {format_cell(cell)} is outside the {self.width}x{self.height} grid")
            if cell in g.obstacles:
                raise ValueError(f"{name} {format_cell(cell)} is on an obstacle")
        for ob in self.obstacles:
            if not g.contains(ob):
                raise ValueError(f"obstacle {format_cell(ob)} is outside the {self.width}x{self.height} grid")
        if self.start == self.goal:
            raise ValueError(f"start and goal are the same cell {format_cell(self.start)}")
        # a BFS over a big grid costs seconds, too much for every load: init and train check those
        if self.width * self.height <= 10_000:
            g.check_reachable()
        return self

    def to_grid(self) -> Grid:
        return Grid(self.width, self.height, tuple(self.start), tuple(self.goal),
                    frozenset(tuple(o) for o in self.obstacles))


# |reward| ≤ 1e9: a return sums one reward per step and Q-values are bounded by such sums, so even a
# trillion-step history stays far inside float range (1e308 would overflow on the first update)
MAX_ABS_REWARD = 1e9


class RewardConfig(_Model):
    goal: float = Field(100.0, ge=-MAX_ABS_REWARD, le=MAX_ABS_REWARD,
                        description="reward for the step that reaches the goal, within ±1e9")
    step: float = Field(-1.0, ge=-MAX_ABS_REWARD, le=MAX_ABS_REWARD,
                        description="reward for every other step, within ±1e9")


class LearningConfig(_Model):
    alpha: float = Field(0.1, gt=0, le=1, description="learning rate α in (0, 1]")
    gamma: float = Field(0.9, ge=0, le=1, description="discount factor γ in [0, 1]")
    epsilon: float = Field(DEFAULT_EPSILON, ge=0, le=1, description="exploration probability ε in [0, 1]")
    epsilon_decay: float = Field(1.0, gt=0, le=1, description="ε of episode e is ε·decay^(e−1), in (0, 1]; 1 keeps "
                                                             "it constant, as the paper does")
    epsilon_min: float = Field(0.0, ge=0, le=1, description="a decaying ε never falls below this, in [0, ε]")
    seed: int = Field(0, ge=0, description="seed of the session's random generator")

    @model_validator(mode="after")
    def _epsilon_floor(self) -> "LearningConfig":
        if self.epsilon_min > self.epsilon:
            raise ValueError(f"the ε floor {self.epsilon_min:g} is above ε {self.epsilon:g}")
        return self


class ControllerConfig(_Model):
    kp: float = Field(PAPER_KP, ge=0, description="proportional gain, (m/s)/m")
    ki: float = Field(PAPER_KI, ge=0, description="integral gain, (m/s)/(m·s)")
    kd: float = Field(PAPER_KD, ge=0, description="derivative gain, (m/s)/(m/s)")
    radius_m: float = Field(PAPER_RADIUS_M, gt=0, description="arrival radius d around the cell centre, m")
    dwell_s: float = Field(0.2, ge=0, le=60, description="time to stay inside the radius before arriving, s")
    max_speed_mps: float = Field(1.0, gt=0, le=20, description="horizontal speed command clamp, m/s")
    integral_limit_ms: float = Field(1.0, gt=0, description="anti-wind-up bound on |∫e dt|, m·s")
    rate_hz: float = Field(20.0, ge=1, le=200, description="control loop rate, Hz")
    move_timeout_s: float = Field(30.0, gt=0, le=3600, description="a move not arrived by then fails, s")


class SimConfig(_Model):
    tau_s: float = Field(DEFAULT_TAU_S, gt=0, le=60,
                         description="first-order lag of velocity behind the command, s")
    # bounded: 1e308 is finite, but the simulated position overflows to inf on the first tick
    wind_x_mps: float = Field(0.0, ge=-100, le=100, description="steady wind along x, m/s, within ±100")
    wind_y_mps: float = Field(0.0, ge=-100, le=100, description="steady wind along y, m/s, within ±100")
    gust_std_mps: float = Field(0.0, ge=0, le=100, description="std of random gusts added to the velocity, m/s")
    noise_std_m: float = Field(0.0, ge=0, le=100, description="std of position measurement noise, m")
    yaw_deg: float = Field(0.0, description="heading of the simulated body's forward axis from grid x, deg")


class MavlinkConfig(_Model):
    connect: Optional[str] = Field(None, description="MAVLink URL, e.g. udpin:0.0.0.0:14550 or tcp:127.0.0.1:5760")
    origin_n_m: float = Field(0.0, ge=-1e6, le=1e6, description="local NED north of cell (1,1)'s centre, m")
    origin_e_m: float = Field(0.0, ge=-1e6, le=1e6, description="local NED east of cell (1,1)'s centre, m")
    heading_deg: float = Field(90.0, ge=-360, le=360,
                               description="heading of the grid's x axis, degrees clockwise from north "
                                           "(90: grid x is east and the grid's North action flies north)")
    fence_margin_m: float = Field(0.5, ge=0, le=100,
                                  description="geofence: how far outside the grid's box (and above the flight "
                                              "altitude) the vehicle may go before it is landed, m")
    fence_lookahead_s: float = Field(1.0, gt=0, le=10,
                                     description="velocity setpoints are clipped so this much of them stays "
                                                 "inside the fence, s")
    battery_min_pct: float = Field(25.0, ge=0, le=100,
                                   description="land and pause the episode below this battery charge, %")
    battery_min_v: Optional[float] = Field(None, ge=0, le=100,
                                           description="land and pause below this battery voltage, V (off if unset)")
    heartbeat_timeout_s: float = Field(10.0, gt=0, le=600,
                                       description="wall time to wait for the autopilot's first HEARTBEAT, s")
    link_timeout_s: float = Field(3.0, gt=0, le=60,
                                  description="no telemetry for this long (wall time) is a lost link, s")
    command_timeout_s: float = Field(5.0, gt=0, le=60,
                                     description="wall time to wait for a COMMAND_ACK or a confirmed mode change, s")
    position_timeout_s: float = Field(120.0, gt=0, le=3600,
                                      description="wall time to wait for a local position estimate "
                                                  "(the EKF origin can take ~40 s), s")
    prearm_timeout_s: float = Field(60.0, gt=0, le=3600,
                                    description="wall time to wait for the pre-arm checks to pass, s")
    takeoff_timeout_s: float = Field(30.0, gt=0, le=600,
                                     description="vehicle time allowed to reach the flight altitude, s")
    land_timeout_s: float = Field(60.0, gt=0, le=600,
                                  description="vehicle time allowed to land and disarm, s")
    altitude_tolerance_m: float = Field(0.2, gt=0, le=10,
                                        description="the vehicle is at the flight altitude within this, m")
    altitude_kp: float = Field(1.0, gt=0, le=10,
                               description="vertical P gain holding the flight altitude, (m/s)/m")
    max_vertical_speed_mps: float = Field(0.5, gt=0, le=5, description="vertical speed command clamp, m/s")
    gcs_system_id: int = Field(255, ge=1, le=255, description="MAVLink system id uavq sends as")


class PlanningConfig(_Model):
    """Beyond the paper: planning on the model of the room learned from the flown moves (uavq_cli.planning)."""

    mode: Literal["none", "dyna", "sweep"] = Field(
        "none", description="none: the paper's Q-learning alone; dyna: Dyna-Q, N replayed Q-learning updates per "
                            "flown step; sweep: prioritized sweeping with N full backups per flown step, or value "
                            "iteration on the learned model when N is 0")
    steps: int = Field(0, ge=0, le=1_000_000, description="N, planned updates per flown step (sweep: 0 = value "
                                                          "iteration to convergence)")

    @model_validator(mode="after")
    def _steps_fit_the_mode(self) -> "PlanningConfig":
        if self.mode == "dyna" and self.steps < 1:
            raise ValueError("dyna needs at least one planned update per flown step (N ≥ 1)")
        if self.mode == "none" and self.steps:
            raise ValueError(f"{self.steps} planned updates need a planning mode (--planning dyna or sweep)")
        return self


class WarmStart(_Model):
    """Where a warm-started session's initial values and model came from (``uavq init --from-session``)."""

    session: str = Field(description="name of the session the values were copied from")
    path: str = Field(description="its folder at the time of the copy")
    total_steps: int = Field(ge=0, description="steps it had flown")
    episodes: int = Field(ge=0, description="episodes it had finished")
    transitions: int = Field(ge=0, description="tried (cell, action) pairs copied as the model")
    backend: str = Field(description="the backend it was trained on")
    planning: str = Field(description="its planning mode")
    q_sha256: str = Field(description="SHA-256 of the copied Q-table's .npy bytes")


class SessionConfig(_Model):
    # sections default through factories: a default instance made here, at class creation, would build
    # every section's validator on import
    schema_version: Literal[1] = SCHEMA_VERSION
    grid: GridConfig = Field(default_factory=GridConfig)
    rewards: RewardConfig = Field(default_factory=RewardConfig)
    learning: LearningConfig = Field(default_factory=LearningConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    backend: Literal["sim", "mavlink"] = "sim"
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)
    planning: PlanningConfig = Field(default_factory=PlanningConfig)
    warm_start: Optional[WarmStart] = None


def trusted_config(data: dict) -> SessionConfig:
    """``data`` (a config.json object this model validated when it was written, as its recorded SHA-256
    shows) as a SessionConfig without validating it again: each section constructed as the validator would
    have left it (lists as tuples, whole numbers in float fields as floats), and the defaults filled in for
    fields and sections it lacks (sessions written before they existed)."""
    return _construct(SessionConfig, data)


def _construct(cls: type[_Model], data: dict) -> _Model:
    values = {}
    for name, field in cls.model_fields.items():
        key = field.alias if field.alias is not None and field.alias in data else name
        model = _model_in(field.annotation)
        if model is not None and (data.get(key) is not None or field.default is not None):
            values[name] = _construct(model, data.get(key) or {})  # never the default factory: it validates
        elif key in data:
            values[name] = _as_validated(field.annotation, data[key])
    return cls.model_construct(**values)


def _model_in(annotation) -> Optional[type[_Model]]:
    """The model class of a ``Model`` or ``Optional[Model]`` field, else None."""
    for t in (annotation, *typing.get_args(annotation)):
        if isinstance(t, type) and issubclass(t, _Model):
            return t
    return None


def _as_validated(annotation, value):
    """A JSON value as validation gives it for ``annotation``: tuples for lists, floats for float fields."""
    if isinstance(value, list):
        return tuple(_as_validated(None, v) for v in value)
    if (isinstance(value, int) and not isinstance(value, bool)
            and (annotation is float or float in typing.get_args(annotation))):
        return float(value)
    return value


def first_error(exc: ValidationError) -> str:
    """One readable line from a pydantic ValidationError."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("__root__",))
    msg = err.get("msg", "invalid value")
    msg = msg.removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg


def build_config(data: dict) -> SessionConfig:
    """Validate a nested dict into a SessionConfig, raising InvalidConfig with one line on failure."""
    try:
        return SessionConfig.model_validate(data)
    except ValidationError as exc:
        raise InvalidConfig(first_error(exc)) from None


MAVLINK_URL_SCHEMES = ("udp:", "udpin:", "udpout:", "udpbcast:", "tcp:", "tcpin:")


def check_mavlink_url(url: str) -> str:
    """``url`` if it is a MAVLink connection pymavlink understands (``udpin:0.0.0.0:14550``,
    ``tcp:HOST:PORT``, a serial device ``/dev/ttyACM0:57600`` or ``COM3``), else InvalidConfig saying so:
    a mistyped URL is a usage error, not a serial-port failure."""
    import os
    import re

    text = url.strip()
    for scheme in MAVLINK_URL_SCHEMES:
        if text.lower().startswith(scheme):
            host, _, port = text[len(scheme):].rpartition(":")
            if host and port.isdigit() and 0 < int(port) < 65536:  # pymavlink's own split
                return url
            raise InvalidConfig(f"--connect {url!r}: not a MAVLink URL: {scheme} needs HOST:PORT, "
                                f"e.g. {scheme}127.0.0.1:14550")
    device = re.split(r"[:,]\d+$", text)[0]
    if device.startswith("/dev/") or re.fullmatch(r"(?i)com\d+", device) or (device.startswith("/") and
                                                                             os.path.exists(device)):
        return url
    raise InvalidConfig(f"--connect {url!r}: not a MAVLink URL (udpin:0.0.0.0:14550, udpout:HOST:PORT, "
                        f"tcp:HOST:PORT, or a serial device such as /dev/ttyACM0:57600 or COM3)")


def with_heartbeat_timeout(cfg: "SessionConfig", timeout_s: Optional[float]) -> "SessionConfig":
    """``cfg`` with ``mavlink.heartbeat_timeout_s`` replaced for one run (None: unchanged); bounds as the model's."""
    if timeout_s is None:
        return cfg
    try:
        m = MavlinkConfig.model_validate({**cfg.mavlink.model_dump(), "heartbeat_timeout_s": timeout_s})
    except ValidationError as exc:
        raise InvalidConfig(f"--heartbeat-timeout: {first_error(exc).split(': ', 1)[-1]}") from None
    return cfg.model_copy(update={"mavlink": m})
