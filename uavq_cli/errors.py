"""Domain exceptions. Library code raises these; the CLI turns each into one line and an exit code."""

from __future__ import annotations

from .records import StopReason


class UavqError(Exception):
    """Base class of every error uavq reports to the user as one line."""

    exit_code = 1


class InvalidConfig(UavqError):
    """A parameter or option value is out of range or inconsistent."""

    exit_code = 2


class SessionExists(UavqError):
    """A session of that name already exists (use --force to replace it)."""

    exit_code = 2


class SessionNotFound(UavqError):
    """No session of that name exists."""

    exit_code = 2


class SessionMoved(UavqError):
    """The session's folder is no longer the one at its path (moved or replaced while a trainer held it)."""


class InvalidName(SessionNotFound):
    """Not a session name: 1 to 64 ASCII letters, digits, '-' or '_' (no such session can exist)."""


class SessionCorrupt(UavqError):
    """A session file is missing, truncated or malformed."""


class SessionLocked(UavqError):
    """Another live process holds the session's lock."""


class MoveFailed(UavqError):
    """A flown move did not arrive (timeout, link loss, low battery, fence breach, interrupt).

    The move is never committed: the session stays as it was before it. ``safe``: the vehicle was left
    landed and disarmed, or hovering under uavq (False: landing could not be confirmed, or someone or
    something else has it).
    """

    def __init__(self, message: str, *, reason: StopReason = StopReason.FAILED, trajectory=None, safe: bool = True):
        super().__init__(message)
        self.reason = StopReason(reason)
        self.trajectory = trajectory or []
        self.safe = safe


class PolicyError(UavqError):
    """The greedy policy loops or does not reach the goal."""


class BackendError(UavqError):
    """A backend (simulator or vehicle) could not be set up or refused a command."""


class StorageError(UavqError):
    """A file could not be written or synced (disk full, I/O error, quota, read-only file system).

    The message names the file and the operation (never a temporary file) and, where a session was being
    written, what is committed: ``…/journal.jsonl: appending step 7 of episode 3 failed (No space left on
    device); 43 steps committed, the session is consistent; free space and run train-episode again``.
    """

    REMEDY = {28: "free space", 122: "free space or raise the quota", 30: "make the file system writable",
              5: "check the disk"}  # ENOSPC, EDQUOT, EROFS, EIO

    def __init__(self, path, operation: str, cause: OSError, committed: str = ""):
        self.path, self.operation, self.cause, self.committed = path, operation, cause, committed
        why = cause.strerror or str(cause)
        super().__init__(f"{path}: {operation} failed ({why})" + (f"; {committed}" if committed else ""))

    @property
    def remedy(self) -> str:
        """What to do about the cause, e.g. ``free space``."""
        return self.remedy_for(self.cause)

    @classmethod
    def remedy_for(cls, cause: OSError) -> str:
        return cls.REMEDY.get(getattr(cause, "errno", None), "fix the cause")

    def with_committed(self, committed: str) -> "StorageError":
        return StorageError(self.path, self.operation, self.cause, committed)
