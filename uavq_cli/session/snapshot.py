"""state.json and the files a replay starts from: the snapshot's fields and seal, the journal it covers, the
config's seal, the generator's state, the initial snapshot, and a warm start's Q-table and model."""

from __future__ import annotations

import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..config import SCHEMA_VERSION, SessionConfig, learning_digest
from ..errors import SessionCorrupt
from ..qlearning import new_q_table
from ..records import EpisodeSummary, VehicleState, rng_state_of
from ..storage import line_before, line_crc, read_file, read_json, sha256_hex
from .layout import CONFIG_FILE, WARM_MODEL_FILE, WARM_Q_FILE


@dataclass
class Snapshot:
    """The contents of state.json. Checked by hand rather than by a pydantic model: it is read by every
    command, and building models costs more start-up than ``uavq status`` may spend."""

    generation: int
    q_file: str
    journal_offset: int
    journal_records: int
    rng: tuple[int, int]
    episode: int
    k: int
    cell: tuple[int, int]
    ep_return: float
    ep_flight_s: float
    vehicle: Optional[VehicleState]
    episodes: list[EpisodeSummary]
    total_steps: int
    total_flight_s: float
    config_sha256: Optional[str] = None
    q_sha256: Optional[str] = None            # of the q_file's bytes; None in sessions written before checksums
    journal_last_crc32: Optional[str] = None  # CRC field of the journal line ending at journal_offset
    format: str = "uavq-state"
    schema_version: int = SCHEMA_VERSION
    # a team's (docs/teams.md): {"round", "plan" (its moves still in flight), "tracks" (vehicles 2 to N, each as
    # vehicle 1's top-level fields)}; absent in a one-vehicle session's state.json
    team: Optional[dict] = None

    def to_json(self) -> dict:
        """The state.json object, sealed with ``state_sha256`` over all its other fields."""
        d = asdict(self)
        if self.team is None:
            d.pop("team")
        d["rng"], d["cell"] = list(self.rng), list(self.cell)
        d["vehicle"] = None if self.vehicle is None else self.vehicle.to_json()
        d["episodes"] = [e.to_json() for e in self.episodes]
        d["state_sha256"] = state_digest(d)
        return d

    @classmethod
    def from_json(cls, data: dict, path: Path, dims: int = 2) -> "Snapshot":
        """``dims``: the room's cell coordinates (3 with levels: the cell and the vehicle state have three)."""
        def bad(what: str) -> SessionCorrupt:
            return SessionCorrupt(f"{path}: {what}")

        def get(key: str, types, nonneg: bool = False):
            if key not in data:
                raise bad(f"missing field '{key}'")
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, types):
                raise bad(f"field '{key}' should be {_TYPE_NAMES.get(types, 'a value')}, found {v!r:.40}")
            if nonneg and v < 0:
                raise bad(f"field '{key}' is negative ({v})")
            if isinstance(v, float) and not math.isfinite(v):  # JSON's NaN and Infinity, which Python reads
                raise bad(f"field '{key}' is not a finite number ({v})")
            return v

        def pair(key: str, types) -> tuple:
            get(key, list)  # present, and a list
            return _pair_of(data, key, types, bad)

        def rng_of() -> tuple:
            pair("rng", int)
            try:
                return rng_state_of(data["rng"])
            except ValueError as exc:
                raise bad(f"field 'rng': {exc}") from None

        def cell_of(key: str) -> tuple:
            if dims == 3:
                get(key, list)
                return _triple_of(data, key, int, bad)
            return pair(key, int)

        if data.get("format") != "uavq-state":
            raise bad("not a uavq state file (format is not 'uavq-state')")

        if data.get("schema_version") != SCHEMA_VERSION:
            raise bad(f"schema_version {data.get('schema_version')!r} is not one this uavq reads ({SCHEMA_VERSION})")
        num = (int, float)
        vehicle = data.get("vehicle")
        if vehicle is not None:
            if not isinstance(vehicle, dict):
                raise bad("field 'vehicle' should be an object or null")
            vec_of = _triple_of if dims == 3 else _pair_of
            vehicle = VehicleState(*(tuple(float(x) for x in vec_of(vehicle, key, num, bad, "vehicle."))
                                     for key in ("pos_m", "vel_mps")))
            if not all(math.isfinite(x) for x in vehicle.pos_m + vehicle.vel_mps):
                raise bad("field 'vehicle' holds a value that is not a finite number")
        episodes = get("episodes", list)
        team = data.get("team")
        if team is not None and not (isinstance(team, dict) and isinstance(team.get("round"), int)
                                     and isinstance(team.get("plan"), list) and isinstance(team.get("tracks"), list)):
            raise bad("field 'team' should be an object with a round, a plan and tracks")
        for i, e in enumerate(episodes):
            if not isinstance(e, dict) or not (set(e) == _EPISODE_KEYS or (team is not None and set(e) == _TEAM_EPISODE_KEYS
                                                                          and isinstance(e["vehicle"], int))):
                raise bad(f"episodes[{i}] should have exactly the fields {sorted(_EPISODE_KEYS)}")
            if not (isinstance(e["episode"], int) and isinstance(e["steps"], int)
                    and isinstance(e["ret"], num) and isinstance(e["flight_time_s"], num)
                    and isinstance(e["greedy_optimal"], bool)
                    and math.isfinite(e["ret"]) and math.isfinite(e["flight_time_s"])):
                raise bad(f"episodes[{i}] has a value of the wrong type")
        sealed = data.get("state_sha256")  # after the field checks: a wrong type is the more useful message
        if sealed is not None and sealed != state_digest(data):
            raise bad("fails its checksum (state_sha256): the file was altered or damaged")
        return cls(generation=get("generation", int, True), q_file=get("q_file", str),
                   journal_offset=get("journal_offset", int, True), journal_records=get("journal_records", int, True),
                   rng=rng_of(), episode=get("episode", int, True), k=get("k", int, True),
                   cell=cell_of("cell"), ep_return=float(get("ep_return", num)),
                   ep_flight_s=float(get("ep_flight_s", num)), vehicle=vehicle,
                   episodes=[EpisodeSummary.from_json(e) for e in episodes],
                   total_steps=get("total_steps", int, True), total_flight_s=float(get("total_flight_s", num)),
                   config_sha256=_str_or_none(data, "config_sha256"), q_sha256=_str_or_none(data, "q_sha256"),
                   journal_last_crc32=_str_or_none(data, "journal_last_crc32"), team=team)


def state_digest(data: dict) -> str:
    """SHA-256 of a state.json object's canonical JSON, every field but ``state_sha256`` itself."""
    body = {k: v for k, v in data.items() if k != "state_sha256"}
    return sha256_hex(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())


def _str_or_none(data: dict, key: str) -> Optional[str]:
    v = data.get(key)
    return v if isinstance(v, str) else None


_EPISODE_KEYS = set(EpisodeSummary.FIELDS)
_TEAM_EPISODE_KEYS = _EPISODE_KEYS | {"vehicle"}

TEAM_STREAM = 31  # vehicle v > 1's generator is seeded [seed, TEAM_STREAM, v - 1]; vehicle 1's with the seed alone


def team_rng_seed(seed: int, v: int):
    """The seed of vehicle ``v``'s (0-based) random stream: the session's seed for the first, as a one-vehicle
    session has it; for the others, derived from it."""
    return seed if v == 0 else [seed, TEAM_STREAM, v]


def _track_of(start, row, seed: int, v: int, bad):
    """Vehicle ``v``'s (0-based, v ≥ 1) track from its state.json row (``team.tracks[v - 1]``), or its
    initial track when ``row`` is None (a fresh session)."""
    from .state import Track

    if row is None:
        return Track(start, 1, 0, start, 0.0, 0.0, None, rng_state(np.random.default_rng(team_rng_seed(seed, v))))
    try:
        veh = row["vehicle"]
        vehicle = None if veh is None else VehicleState(tuple(float(x) for x in veh["pos_m"]),
                                                        tuple(float(x) for x in veh["vel_mps"]))
        return Track(start, int(row["episode"]), int(row["k"]), tuple(int(x) for x in row["cell"]),
                     float(row["ep_return"]), float(row["ep_flight_s"]), vehicle, rng_state_of(row["rng"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise bad(f"malformed ({exc!s})") from None
_TYPE_NAMES = {int: "a whole number", str: "a string", list: "a list", (int, float): "a number"}


def _pair_of(obj: dict, key: str, types, bad, prefix: str = "") -> tuple:
    """``obj[key]`` as a 2-tuple of ``types`` (bools refused), or ``bad(...)`` naming the field."""
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != 2 or any(isinstance(x, bool) or not isinstance(x, types) for x in v):
        raise bad(f"field '{prefix}{key}' should be a pair of numbers, found {v!r:.40}")
    return tuple(v)


def _triple_of(obj: dict, key: str, types, bad, prefix: str = "") -> tuple:
    """``obj[key]`` as a 3-tuple of ``types`` (a room with levels), or ``bad(...)`` naming the field."""
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != 3 or any(isinstance(x, bool) or not isinstance(x, types) for x in v):
        raise bad(f"field '{prefix}{key}' should be three numbers (a room with levels), found {v!r:.40}")
    return tuple(v)


def check_journal_covers(jpath: Path, snap: Snapshot, chained: bool = False) -> None:
    """The journal holds the lines ``snap`` covers: at least ``journal_offset`` bytes, ending there in a
    complete line, the one whose CRC the snapshot recorded (when it did). In a chained journal that CRC is
    the chain's over every line before, and the line is checked against the one before it. Reads two
    lines, not the file."""
    try:
        size = jpath.stat().st_size
    except FileNotFoundError:
        raise SessionCorrupt(f"{jpath}: missing (the journal is part of every session)") from None
    off = snap.journal_offset
    if off > size:
        raise SessionCorrupt(f"{jpath}: shorter ({size} bytes) than the snapshot says it was ({off} bytes): "
                             f"the journal was truncated")
    if off == 0:
        return
    line = line_before(jpath, off)
    crc = line_crc(line)
    if crc is not None and chained and not _continues_chain(jpath, off - len(line), line):
        crc = None
    if crc is None:
        raise SessionCorrupt(f"{jpath}: the {off} bytes state.json covers do not end in a complete journal line: "
                             f"the journal was altered or replaced")
    if snap.journal_last_crc32 is not None and crc != snap.journal_last_crc32:
        raise SessionCorrupt(f"{jpath}: the line ending at byte {off} is not the one state.json covers "
                             f"(CRC {crc}, recorded {snap.journal_last_crc32}): the journal was altered or replaced")


def _continues_chain(jpath: Path, start: int, line: bytes) -> bool:
    """Whether ``line`` (starting at byte ``start``) checks against the CRC of the line before it."""
    from ..storage import _parse_line

    prev = line_before(jpath, start)
    return _parse_line(line[:-1], int(prev[:8], 16) if prev else None) is not None


def read_header(jpath: Path) -> Optional[dict]:
    """The journal's header record (its first line; see uavq_cli.storage.header_record), or None for a
    journal from before the chained format."""
    from ..storage import journal_header

    return journal_header(jpath)


def check_config_seal(directory: Path, raw: bytes, config: SessionConfig, header: Optional[dict],
                      recorded_sha256: Optional[str]) -> None:
    """config.json is the configuration the session was recorded under: its learning settings (every field
    but the flight settings ``uavq set`` changes) digest to the journal header's ``learning_sha256``. A
    journal from before the header has only state.json's ``config_sha256`` of the whole file
    (``recorded_sha256``), so there any difference is refused. SessionCorrupt naming the file otherwise."""
    path = directory / CONFIG_FILE
    if header is not None:
        if header.get("learning_sha256") != learning_digest(config):
            raise SessionCorrupt(f"{path}: its learning settings differ from those the journal was recorded under "
                                 f"(journal.jsonl's header seals them): the file was edited beyond the flight settings "
                                 f"uavq set changes; put it back as it was")
    elif recorded_sha256 is not None and recorded_sha256 != sha256_hex(raw):
        raise SessionCorrupt(f"{path}: differs from the file state.json sealed (config_sha256): the file was edited; "
                             f"put it back as it was (flight settings change with uavq set)")


def _rng_from(state: tuple[int, int]) -> np.random.Generator:
    return _rng_to(np.random.default_rng(0), state)


def _rng_to(rng: np.random.Generator, state: tuple[int, int]) -> np.random.Generator:
    """``rng`` put back to a recorded ``state`` (in place: a seventh of the cost of a new generator, which
    rewinding a move's draws would otherwise build every time)."""
    rng.bit_generator.state = {"bit_generator": "PCG64", "state": {"state": int(state[0]), "inc": int(state[1])},
                               "has_uint32": 0, "uinteger": 0}
    return rng


def rng_state(rng: np.random.Generator) -> tuple[int, int]:
    st = rng.bit_generator.state
    if st.get("has_uint32"):  # uavq only draws doubles, which never leave a cached half
        raise RuntimeError("generator holds a cached 32-bit half; uavq never draws those")
    return int(st["state"]["state"]), int(st["state"]["inc"])


def initial_snapshot(config, config_sha256: Optional[str],
                     directory: Optional[Path] = None) -> tuple[Snapshot, np.ndarray]:
    """Generation 0 of a session and its Q-table: Q₀ = 0, or for a warm start (``init --from-session``)
    the table it was started from, kept in ``directory``'s ``warm-q.npy`` (q_sha256 not yet known)."""
    g = config.grid
    rng = np.random.default_rng(config.learning.seed)
    snap = Snapshot(generation=0, q_file="q-000000.npy", journal_offset=0, journal_records=0, rng=rng_state(rng),
                    episode=1, k=0, cell=tuple(g.start), ep_return=0.0, ep_flight_s=0.0, vehicle=None,
                    episodes=[], total_steps=0, total_flight_s=0.0, config_sha256=config_sha256)
    if config.team.vehicles > 1:  # every vehicle's initial track, as the journal replayed to its header has them
        from ..team import vehicle_starts

        snap.team = {"round": 0, "plan": [], "tracks": [
            _track_of(start, None, config.learning.seed, v, None).to_json()
            for v, start in enumerate(vehicle_starts(config)[1:], 1)]}
    if directory is not None and config.warm_start is not None:
        return snap, read_warm_q(directory / WARM_Q_FILE, config.warm_start.q_sha256, g.width, g.height, g.levels)
    return snap, new_q_table(g.width, g.height, g.levels)


def _read_warm_file(path: Path, sha256: str, field: str, name: str, what: str) -> bytes:
    """A warm start's file, whose SHA-256 config.json's ``warm_start.<field>`` records; SessionCorrupt if
    it is missing, unreadable or not those bytes. ``name`` and ``what``: the file, short and whole, as the
    messages say it."""
    raw = read_file(path, f"config.json's warm_start names it: {what}")
    if sha256_hex(raw) != sha256:
        raise SessionCorrupt(f"{path}: fails its checksum (config.json's warm_start.{field}): the warm start's "
                             f"{name} was altered or damaged")
    return raw


def read_warm_q(path: Path, q_sha256: str, width: int, height: int, levels: Optional[int] = None) -> np.ndarray:
    """warm-q.npy, the table a warm start began from, checked against config.json's ``warm_start.q_sha256``."""
    raw = _read_warm_file(path, q_sha256, "q_sha256", "Q-table",
                          "the Q-table the session started from, where replaying the journal begins")
    return decode_q_table(path, raw, None, width, height, levels)


def decode_q_table(path: Path, raw: bytes, q_sha256: Optional[str], width: int, height: int,
                   levels: Optional[int] = None) -> np.ndarray:
    """A Q-table file's bytes → the (width, height, 4) float64 table (with ``levels``: (width, height,
    levels, 6)), or SessionCorrupt naming ``path``:
    its checksum when one was recorded (a Q-table file is written once under a new name and never
    changed, so a mismatch is damage), then a readable .npy, the shape and finite values."""
    if q_sha256 is not None and sha256_hex(raw) != q_sha256:
        raise SessionCorrupt(f"{path}: fails its checksum (state.json's q_sha256): the Q-table was altered or "
                             f"damaged")
    try:
        q = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise SessionCorrupt(f"{path}: not a readable .npy Q-table ({exc})") from None
    if levels is not None:
        if q.shape != (width, height, levels, 6) or q.dtype != np.float64:
            raise SessionCorrupt(f"{path}: Q-table has shape {q.shape} {q.dtype}, expected "
                                 f"({width}, {height}, {levels}, 6) float64")
    elif q.shape != (width, height, 4) or q.dtype != np.float64:
        raise SessionCorrupt(f"{path}: Q-table has shape {q.shape} {q.dtype}, expected "
                             f"({width}, {height}, 4) float64")
    if not np.all(np.isfinite(q)):
        raise SessionCorrupt(f"{path}: Q-table holds NaN or infinite values")
    return q


def verify_warm_start(directory: Path, config) -> None:
    """A warm-started session's ``warm-q.npy`` and ``warm-model.json`` are the files config.json's
    ``warm_start`` sealed (SessionCorrupt naming the first that is not); nothing to do without a warm start.
    Whatever opens a session to write from it, or to carry it into another (a trainer, ``rebuild``, ``init
    --from-session``), checks them here, so a file ``uavq check`` calls damaged is never used or copied, even by
    a session whose load does not read it (without planning, nothing reads the model)."""
    ws = config.warm_start
    if ws is None:
        return
    g = config.grid
    read_warm_q(directory / WARM_Q_FILE, ws.q_sha256, g.width, g.height, g.levels)
    read_warm_model(directory, ws)


def warm_transition(t: tuple) -> tuple:
    """A warm-model transition as ``(cell, a, r, cell2, done)``: from ``(x, y, a, r, x2, y2, done)``, or in
    a room with levels ``(x, y, z, a, r, x2, y2, z2, done)``."""
    if len(t) == 9:
        return (t[0], t[1], t[2]), t[3], t[4], (t[5], t[6], t[7]), t[8]
    return (t[0], t[1]), t[2], t[3], (t[4], t[5]), t[6]


def read_warm_model(directory: Path, warm_start=None) -> list[tuple]:
    """``warm-model.json``'s transitions ``(x, y, a, r, x2, y2, done)`` (a room with levels: ``(x, y, z,
    a, r, x2, y2, z2, done)``); none if the file is absent and nothing says it should be there.
    ``warm_start``: the config's record of the warm start; its ``model_sha256`` (recorded since uavq
    sealed the file) must be the file's, and with one recorded a missing file is damage."""
    path = directory / WARM_MODEL_FILE
    sealed = getattr(warm_start, "model_sha256", None)
    if sealed is not None:
        _read_warm_file(path, sealed, "model_sha256", "model", "the model of the room the session started from")
    elif not path.exists():
        return []
    data = read_json(path)
    try:
        if data.get("format") != "uavq-warm-model":
            raise ValueError("not a uavq warm-model file")
        out = []
        for t in data["transitions"]:
            if len(t) == 9:
                x, y, z, a, r, x2, y2, z2, d = t
                out.append((int(x), int(y), int(z), int(a), float(r), int(x2), int(y2), int(z2), bool(d)))
            else:
                x, y, a, r, x2, y2, d = t
                out.append((int(x), int(y), int(a), float(r), int(x2), int(y2), bool(d)))
        return out
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionCorrupt(f"{path}: {exc}") from None
