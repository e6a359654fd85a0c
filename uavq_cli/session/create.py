"""``uavq init``: a new session folder, written whole under a temporary name and renamed into place."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..config import learning_digest
from ..errors import SessionExists, StorageError
from ..qlearning import new_q_table
from ..storage import (atomic_write_bytes, atomic_write_json, atomic_write_npy, encode_record, fsync_dir,
                       header_record, json_bytes, npy_bytes, sha256_hex)
from .layout import (CONFIG_FILE, JOURNAL_FILE, STATE_FILE, WARM_MODEL_FILE, WARM_Q_FILE, remove_dead_leftovers,
                     session_dir)
from .lock import SessionLock
from .snapshot import initial_snapshot


def create_session(root: Path, name: str, config, force: bool = False, initial_q: np.ndarray | None = None,
                   warm_transitions: list[tuple] | None = None) -> Path:
    """Create ``root/name`` with Q₀ = 0 (or ``initial_q``, a warm start, with its model
    ``warm_transitions`` of ``(x, y, a, r, x2, y2, done)``) and a fresh generator seeded from the config;
    atomic as a whole."""
    config.check_levels_distinct()  # a new room only: sessions an older uavq made still load (config.py)
    root = Path(root)
    final = session_dir(root, name)
    if final.is_symlink():  # replacing it would rename the link aside, and never remove the session it names
        target = Path(os.path.realpath(final))
        raise SessionExists(f"{final} is a symbolic link to {target}: uavq does not replace a session through a link; "
                            f"remove the link yourself (rm {final}) and run init again, or replace the session it "
                            f"points to with: uavq init {target.name} --force --sessions-dir {target.parent}")
    root.mkdir(parents=True, exist_ok=True)
    old_lock = None
    if final.exists():
        if not force:
            raise SessionExists(f"session '{name}' already exists in {root} (use --force to replace it)")
        if not final.is_dir():
            raise SessionExists(f"{final} exists and is not a session folder")
        old_lock = SessionLock(final, name)  # never replace a session someone is training
    remove_dead_leftovers(root)
    tmp = root / f".{name}.new-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        warm_q = warm_model = None
        if initial_q is not None:  # a warm start: the table replay starts from, kept for check and rebuild
            warm_q = npy_bytes(initial_q)
            warm_model = json_bytes({"format": "uavq-warm-model",
                                     "transitions": [list(t) for t in (warm_transitions or [])]})
            if config.warm_start is not None:  # sealed by config.json, which the journal's header seals
                from dataclasses import replace

                config = replace(config, warm_start=replace(config.warm_start, q_sha256=sha256_hex(warm_q),
                                                            model_sha256=sha256_hex(warm_model)))
        atomic_write_json(tmp / CONFIG_FILE, config.model_dump(mode="json"))
        config_sha = sha256_hex((tmp / CONFIG_FILE).read_bytes())
        g = config.grid
        q_file = "q-000000.npy"
        q_sha = atomic_write_npy(tmp / q_file, new_q_table(g.width, g.height, g.levels) if initial_q is None else initial_q)
        if warm_q is not None:
            atomic_write_bytes(tmp / WARM_Q_FILE, warm_q)
            atomic_write_bytes(tmp / WARM_MODEL_FILE, warm_model)
        header = encode_record(header_record(learning_digest(config)))
        with open(tmp / JOURNAL_FILE, "wb") as fh:
            fh.write(header)
            fh.flush()
            os.fsync(fh.fileno())
        snap, _ = initial_snapshot(config, config_sha)
        snap.q_sha256 = q_sha
        snap.journal_offset, snap.journal_records, snap.journal_last_crc32 = len(header), 1, header[:8].decode()
        atomic_write_json(tmp / STATE_FILE, snap.to_json())
        fsync_dir(tmp)
        if final.exists():
            trash = root / f".{name}.old-{os.getpid()}"
            os.replace(final, trash)
            os.replace(tmp, final)
            if old_lock:
                old_lock.release()
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, (OSError, StorageError)):  # named as the session, never as init's temp folder
            cause = exc.cause if isinstance(exc, StorageError) else exc
            kept = "the existing session is unchanged" if old_lock else "nothing was created"
            raise StorageError(final, "creating the session", cause,
                               f"{kept}; {StorageError.remedy_for(cause)} and run init again") from None
        raise
    finally:
        if old_lock:
            old_lock.release()
    try:
        fsync_dir(root)
    except OSError as exc:
        raise StorageError(root, f"syncing the folder after creating {name}", exc,
                           f"the session was created but may not survive a power cut; "
                           f"{StorageError.remedy_for(exc)}") from None
    return final
