"""Domain exceptions. Library code raises these; the CLI turns each into one line and an exit code."""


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


class InvalidName(SessionNotFound):
    """Not a session name: 1 to 64 ASCII letters, digits, '-' or '_' (no such session can exist)."""


class SessionCorrupt(UavqError):
    """A session file is missing, truncated or malformed."""


class SessionLocked(UavqError):
    """Another live process holds the session's lock."""


class MoveFailed(UavqError):
    """A flown move did not arrive (timeout, link loss, low battery, fence breach, interrupt).

    The move is never committed: the session stays as it was before it.
    """

    def __init__(self, message: str, *, reason: str = "failed", trajectory=None, safe: bool = True):
        super().__init__(message)
        self.reason = reason
        self.trajectory = trajectory or []
        self.safe = safe


class PolicyError(UavqError):
    """The greedy policy loops or does not reach the goal."""


class BackendError(UavqError):
    """A backend (simulator or vehicle) could not be set up or refused a command."""
