"""A training session on disk: everything needed to continue learning after any interruption.

``sessions/NAME/`` holds

- ``config.json``: the SessionConfig (schema-versioned), written once at init;
- ``state.json`` + ``q-<generation>.npy``: the latest snapshot (atomic), naming the journal byte offset
  and record count it covers;
- ``journal.jsonl``: one self-checking line per committed step, appended and fsynced before the step
  counts (the write-ahead log, and the full history);
- ``lock``: flock'd by the one process allowed to train the session;
- ``warm-model.json``: only in a session started with ``uavq init --from-session``: the model copied from
  the other session (its tried transitions), written once at init.

A session with planning (``config.planning.mode`` other than ``none``) derives its model of the room from
``warm-model.json`` and the journal on every load, and re-runs each replayed step's planning: planning is
deterministic (:mod:`uavq_cli.planning`), so the replay rebuilds the Q-table bit for bit.

Loading reads the snapshot and replays the journal past it, so a step's cost never depends on the size
of the Q-table and an interruption loses at most the step in flight. docs/session-format.md documents it.
"""

from .core import SNAPSHOT_EVERY, SNAPSHOT_EVERY_PLANNING, Session, open_for_training, open_session
from .create import create_session
from .layout import (CONFIG_FILE, JOURNAL_FILE, LOCK_FILE, NAME_MAX_CHARS, STATE_FILE, WARM_MODEL_FILE, WARM_Q_FILE,
                     list_sessions, read_config_file, remove_dead_leftovers, session_dir, validate_config,
                     validate_name)
from .lock import SessionLock, _HeldInterrupt
from ..learner import PlannedStep, flat_cell, planner_of
from .snapshot import (Snapshot, check_config_seal, check_journal_covers, decode_q_table, initial_snapshot, read_header,
                       read_warm_model, read_warm_q, rng_state, state_digest, verify_warm_start,
                       warm_transition)

__all__ = [
    "CONFIG_FILE", "JOURNAL_FILE", "LOCK_FILE", "NAME_MAX_CHARS", "SNAPSHOT_EVERY", "SNAPSHOT_EVERY_PLANNING",
    "STATE_FILE", "WARM_MODEL_FILE", "WARM_Q_FILE", "PlannedStep", "Session", "SessionLock", "Snapshot",
    "_HeldInterrupt", "check_config_seal", "check_journal_covers", "create_session", "decode_q_table", "flat_cell",
    "initial_snapshot", "list_sessions", "open_for_training", "open_session", "planner_of", "read_config_file",
    "read_header", "read_warm_model", "read_warm_q", "remove_dead_leftovers", "rng_state", "session_dir",
    "state_digest", "validate_config", "validate_name", "verify_warm_start", "warm_transition",
]
