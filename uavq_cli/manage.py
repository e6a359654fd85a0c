"""Sessions as things a user manages: a copy to try something on, removal, and a change of a session's
flight settings after ``init`` that leaves what was learned untouched (their listing is
:func:`uavq_cli.summary.summarize_sessions`).

Never prints. Every change takes the session's lock first (never while someone trains it) and writes
through the same atomic replace as the rest of the session files.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .errors import InvalidConfig, SessionCorrupt, SessionExists, SessionNotFound
from .session import (CONFIG_FILE, JOURNAL_FILE, LOCK_FILE, STATE_FILE, SessionLock, check_config_seal,
                      read_config_file, read_header, remove_dead_leftovers, session_dir, state_digest, validate_config)
from .storage import atomic_write_json, fsync_dir, read_json, sha256_hex

# mavlink.* fields `uavq set` may change: how the grid sits in the room and how the vehicle is flown. The
# grid, rewards, learning, controller and simulator settings shaped the Q-table, so they stay as init made them.
FLIGHT_SETTINGS = ("connect", "origin_n_m", "origin_e_m", "heading_deg", "fence_margin_m", "fence_lookahead_s",
                   "battery_min_pct", "battery_min_v", "heartbeat_timeout_s", "link_timeout_s", "command_timeout_s",
                   "position_timeout_s", "prearm_timeout_s", "takeoff_timeout_s", "land_timeout_s", "gps_origin",
                   "mocap", "mocap_body", "mocap_frame", "mocap_timeout_s", "mocap_min_rate_hz", "mocap_jump_m")
# flight.* fields: how each move is flown (uavq_cli.config.FlightConfig), all of them flight settings
MOVE_SETTINGS = ("move", "max_accel_mps2")


def _existing(root: Path, name: str) -> Path:
    d = session_dir(root, name)
    if not (d / CONFIG_FILE).exists():
        raise SessionNotFound(f"no session '{name}' in {root}")
    return d


def copy_session(root: Path, name: str, new: str) -> Path:
    """``root/new``, a copy of session ``name`` with every committed step (taken under ``name``'s lock, so
    no trainer writes while it is copied); the whole copy appears at once or not at all."""
    root = Path(root)
    src = _existing(root, name)
    dst = session_dir(root, new)
    _refuse_existing(root, new, dst)
    remove_dead_leftovers(root)
    lock = SessionLock(src, name)
    tmp = root / f".{new}.new-{os.getpid()}"
    try:
        _sound_to_copy(src, name)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for f in sorted(src.iterdir()):
            if f.is_file() and f.name != LOCK_FILE:
                shutil.copy2(f, tmp / f.name)
                with open(tmp / f.name, "rb+") as fh:
                    os.fsync(fh.fileno())
        fsync_dir(tmp)
        _refuse_existing(root, new, dst)  # again: another process may have made it meanwhile
        os.replace(tmp, dst)
        fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        lock.release()
    return dst


def _sound_to_copy(src: Path, name: str) -> None:
    """The session at ``src`` is one that loads (config.json against its seals, the snapshot and its Q-table,
    the journal tail), whose warm start's files are the ones config.json sealed and whose every committed
    journal line checks in the chain: what a copy carries is never a file ``uavq check`` calls damaged.
    SessionCorrupt naming the file otherwise. (The snapshot's agreement with a replay of the whole journal is
    ``check``'s alone: the copy is exactly as sound as the original there.)"""
    from .session import Session, verify_warm_start

    try:
        s = Session(src, name, writable=False)
        s.close()
        verify_warm_start(src, s.config)
        s.verify_committed_journal()
    except SessionCorrupt as exc:
        raise SessionCorrupt(f"{exc}; cp copies only a sound session (uavq check {name} lists the damage)") from None


def _refuse_existing(root: Path, name: str, dst: Path) -> None:
    """SessionExists if ``dst`` is taken: by a session or anything else, or by a symbolic link, live or
    dangling (a dangling one "does not exist", and the copy's rename onto it failed with "Not a directory"
    naming the copy's temporary folder)."""
    if dst.is_symlink():
        target = Path(os.path.realpath(dst))
        raise SessionExists(f"{dst} is a symbolic link to {target}{'' if target.exists() else ' (missing)'}: uavq "
                            f"does not copy a session onto a link; remove the link yourself (rm {dst}) or choose "
                            "another name")
    if dst.exists():
        raise SessionExists(f"session '{name}' already exists in {root}; choose another name or uavq rm {name}")


def removable_session(root: Path, name: str) -> Path:
    """The folder of session ``name`` if :func:`remove_session` could delete it: SessionNotFound if there
    is none, InvalidConfig if it is a symbolic link (so ``uavq rm`` refuses before it asks)."""
    root = Path(root)
    d = session_dir(root, name)
    if d.is_symlink():  # renaming it aside would move the link, and rmtree refuses a link: nothing deleted
        target = Path(os.path.realpath(d))
        raise InvalidConfig(f"{d} is a symbolic link to {target}: uavq does not delete through a link; remove the "
                            f"link yourself (rm {d}), or delete the session it points to with: uavq rm "
                            f"{target.name} --sessions-dir {target.parent}")
    return _existing(root, name)


def remove_session(root: Path, name: str) -> Path:
    """Delete session ``name`` (refused while someone trains it): moved aside in one rename, then removed,
    so a crash part-way never leaves a half session under its name."""
    root = Path(root)
    d = removable_session(root, name)
    remove_dead_leftovers(root)
    lock = SessionLock(d, name)
    trash = root / f".{name}.old-{os.getpid()}"
    try:
        os.replace(d, trash)
        fsync_dir(root)
    finally:
        lock.release()
    shutil.rmtree(trash, ignore_errors=True)
    return d


@dataclass
class SettingsChange:
    changed: dict          # field → (old, new), only the fields whose value changed
    config: object         # the new SessionConfig
    resealed: bool = False  # state.json's config_sha256 did not match config.json, and now does


def update_flight_settings(root: Path, name: str, mavlink: dict, backend: Optional[str] = None,
                           flight: Optional[dict] = None) -> SettingsChange:
    """Change session ``name``'s ``mavlink.*`` flight settings (and, if given, its backend and its ``flight.*``
    settings, how moves are flown), validated by the same model as init. config.json is replaced atomically and state.json's ``config_sha256`` (and its
    seal) follow it, so ``uavq check`` still finds the session sound; the Q-table, journal and generator
    are not touched."""
    flight = flight or {}
    unknown = (set(mavlink) - set(FLIGHT_SETTINGS)) | {f"flight.{k}" for k in set(flight) - set(MOVE_SETTINGS)}
    if unknown:
        raise InvalidConfig(f"not a flight setting: {', '.join(sorted(unknown))}")
    from pydantic import ValidationError

    from .config import SessionConfig, first_error

    root = Path(root)
    d = _existing(root, name)
    lock = SessionLock(d, name)
    try:
        raw, data = read_config_file(d)
        old = validate_config(d, data)
        new_data = old.model_dump(mode="json")
        new_data["mavlink"].update(mavlink)
        if flight:
            new_data["flight"] = {**old.flight.model_dump(mode="json"), **flight}
        if backend is not None:
            new_data["backend"] = backend
        try:
            new = SessionConfig.model_validate(new_data)
        except ValidationError as exc:
            raise InvalidConfig(first_error(exc)) from None
        if backend == "mavlink" and not new.mavlink.connect:  # as init refuses it: the next train would fail
            raise InvalidConfig("--backend mavlink needs --connect URL (e.g. udpin:0.0.0.0:14550)")
        changed = {}
        before, after = old.mavlink.model_dump(), new.mavlink.model_dump()
        for k in FLIGHT_SETTINGS:
            if before[k] != after[k]:
                changed[f"mavlink.{k}"] = (before[k], after[k])
        before, after = old.flight.model_dump(), new.flight.model_dump()
        for k in MOVE_SETTINGS:
            if before[k] != after[k]:
                changed[f"flight.{k}"] = (before[k], after[k])
        if old.backend != new.backend:
            changed["backend"] = (old.backend, new.backend)
        header = read_header(d / JOURNAL_FILE)
        if header is not None:  # never seal a file edited beyond its flight settings (the header says so)
            check_config_seal(d, raw, old, header, None)
        state = read_json(d / STATE_FILE)
        if "state_sha256" in state and state["state_sha256"] != state_digest(state):  # never seal over damage
            raise SessionCorrupt(f"{d / STATE_FILE}: fails its checksum (state_sha256): the file was altered or "
                                 f"damaged")
        # a set killed between its two replaces left the new config.json under the old config_sha256: seal it
        # now, even with nothing to change, or check notes the config as edited since for ever
        unsealed = state.get("config_sha256") is not None and state["config_sha256"] != sha256_hex(raw)
        if changed or unsealed:
            atomic_write_json(d / CONFIG_FILE, new.model_dump(mode="json"))
            state["config_sha256"] = sha256_hex((d / CONFIG_FILE).read_bytes())
            if "state_sha256" in state:  # sessions from before the checksums have no seal to renew
                state["state_sha256"] = state_digest(state)
            atomic_write_json(d / STATE_FILE, state)
        return SettingsChange(changed, new, resealed=unsealed)
    finally:
        lock.release()
