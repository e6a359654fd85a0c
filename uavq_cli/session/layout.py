"""A session's place on disk: the folder under the sessions root, its files' names and config.json, the
sessions there, and the leftovers of writers that died (docs/session-format.md)."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path


from ..config import SCHEMA_VERSION, SessionConfig, first_error
from ..errors import InvalidName, SessionCorrupt
from ..storage import read_json


CONFIG_FILE = "config.json"
STATE_FILE = "state.json"
JOURNAL_FILE = "journal.jsonl"
LOCK_FILE = "lock"
WARM_MODEL_FILE = "warm-model.json"
WARM_Q_FILE = "warm-q.npy"  # a warm start's initial Q-table: where replaying the journal starts
NAME_MAX_CHARS = 64  # leaves room under the file system's 255 for init's ``.NAME.new-PID`` folder
_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def validate_name(name: str) -> str:
    """``name`` if it is a session name: 1 to 64 ASCII letters, digits, '-' or '_' (InvalidName otherwise).
    The message shows the name escaped and shortened, so a name holding a terminal escape never reaches
    the terminal as one."""
    if not _NAME_RE.fullmatch(name) or len(name) > NAME_MAX_CHARS:
        shown = repr(name[:40]) + ("…" if len(name) > 40 else "")
        why = (f"longer than {NAME_MAX_CHARS} characters ({len(name)})" if _NAME_RE.fullmatch(name)
               else "use only ASCII letters, digits, '-' or '_'")
        raise InvalidName(f"{shown} is not a session name: {why}")
    return name


def session_dir(root: Path, name: str) -> Path:
    return Path(root) / validate_name(name)


def read_config_file(directory: Path) -> tuple[bytes, dict]:
    """config.json's bytes and its JSON object, checked for the schema version only."""
    path = directory / CONFIG_FILE
    data = read_json(path)
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise SessionCorrupt(f"{path}: schema_version {version!r} is not one this uavq reads ({SCHEMA_VERSION})")
    return path.read_bytes(), data


def validate_config(directory: Path, data: dict) -> SessionConfig:
    """The stored config through the SessionConfig model: one SessionCorrupt line if it is wrong."""
    from pydantic import ValidationError

    try:
        return SessionConfig.model_validate(data)
    except ValidationError as exc:
        raise SessionCorrupt(f"{directory / CONFIG_FILE}: {first_error(exc)}") from None


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):  # no process can have it
        return False
    return True


# ``.NAME.new-PID``: the folder an init or a cp builds before renaming it in; ``.NAME.old-PID``: a session an
# init --force or an rm moved aside before removing it
_LEFTOVER = re.compile(r"\.[A-Za-z0-9_-]{1,64}\.(new|old)-(\d{1,12})")


def remove_dead_leftovers(root: Path) -> None:
    """Remove ``root``'s ``.NAME.new-PID`` / ``.NAME.old-PID`` entries whose PID is gone: left by an init, a
    cp or an rm killed part-way. A symbolic link (an older uavq moved a linked session aside as one) is
    unlinked, never followed; a leftover of a live process, or one that cannot be removed, is left."""
    try:
        entries = list(os.scandir(root))
    except OSError:
        return
    for entry in entries:
        m = _LEFTOVER.fullmatch(entry.name)
        if m is None or _pid_alive(int(m.group(2))):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                os.unlink(entry.path)
        except OSError:
            pass


def list_sessions(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and (p / CONFIG_FILE).exists())
