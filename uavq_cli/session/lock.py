"""One trainer per session: the flock'd lock file, and SIGINT held off inside a commit."""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import threading
from pathlib import Path


from ..errors import SessionLocked, StorageError
from .layout import LOCK_FILE


class _HeldInterrupt:
    """Hold Ctrl-C (SIGINT) off for the few microseconds of a commit: a SIGINT that arrives inside is
    recorded and raised as KeyboardInterrupt on the way out. Masking the signal would not do (numpy's
    worker threads would take it, and Python would still raise in the main thread), and swapping the
    handler per step costs more than the rest of the commit; so one handler checks a flag. It is
    installed, in place of Python's default, only while a session is open for training in the main
    thread (:meth:`acquire` / :meth:`release`), and the default is put back when it closes: importing
    uavq or reading a session changes no signal handler."""

    critical = False
    pending = False

    @classmethod
    def _handler(cls, signum, frame):
        if cls.critical:
            cls.pending = True
        else:
            raise KeyboardInterrupt

    @classmethod
    def acquire(cls) -> bool:
        """Install the handler in place of Python's default (or of itself, left by a close that was
        interrupted); True if it is installed. Someone else's handler, or a thread other than the main
        one, is left alone. One trainer per process (the CLI runs one): the first close puts the default
        back."""
        if threading.current_thread() is not threading.main_thread():
            return False
        current = signal.getsignal(signal.SIGINT)
        if current is not signal.default_int_handler and current != cls._handler:
            return False
        signal.signal(signal.SIGINT, cls._handler)
        return True

    @classmethod
    def release(cls) -> None:
        """Put Python's default handler back, unless someone replaced ours since."""
        if signal.getsignal(signal.SIGINT) == cls._handler:
            signal.signal(signal.SIGINT, signal.default_int_handler)

    def __enter__(self):
        _HeldInterrupt.critical = True
        return self

    def __exit__(self, *exc) -> None:
        cls = _HeldInterrupt
        cls.critical = False
        if cls.pending:
            cls.pending = False
            raise KeyboardInterrupt


_HELD = _HeldInterrupt()


def _flock_holder(fd: int) -> int | None:
    """The pid holding a flock on ``fd``'s file or folder, as the kernel says (/proc/locks), or None if it
    cannot say. Not the pid written in ``lock``: that file can be replaced (or rewritten) by anyone, and it
    then names a process that is not the holder."""
    try:
        st = os.fstat(fd)
        with open("/proc/locks", "rb") as fh:
            table = fh.read().decode("ascii", "replace")
    except OSError:
        return None
    where = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in table.splitlines():
        # "1: FLOCK  ADVISORY  WRITE 1234 00:2a:5678 0 EOF"; a waiter's line has "->" after the number
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == where and fields[4].isdigit():
            return int(fields[4])
    return None


class SessionLock:
    """Exclusive flocks on the session folder itself and on ``lock``: released by the kernel when their
    holder dies, however it dies.

    The folder's lock is the one that decides: a path can be deleted or replaced under a running trainer
    (``rm sessions/s/lock``), letting a second one lock a fresh file, but the folder cannot be swapped
    while it holds the session's files, and a second trainer locks the same folder inode. ``lock`` is
    flock'd too (older uavq versions lock only that) and holds the holder's pid for the refusal message.
    """

    def __init__(self, directory: Path, name: str):
        self.path = directory / LOCK_FILE
        self.fd = self.dir_fd = -1
        self.pid_error: OSError | None = None
        # no try statement nested in this one: CPython 3.11 leaves an inner ``try:`` line outside the outer
        # handler, and tests/test_crash.py delivers a Ctrl-C at every line
        try:
            self.dir_fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
            self._flock(self.dir_fd, name)
            self.fd = self._open_file()
            self._flock(self.fd, name)
            self.pid_error = self._write_pid()
        except BaseException:  # a refusal, or a Ctrl-C landing here: never leave an fd (and lock) open
            self.release()
            raise

    def _open_file(self) -> int:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StorageError(self.path, "opening the lock file", exc,
                               f"nothing was written, the session is as the last run left it; "
                               f"{StorageError.remedy_for(exc)} and try again") from None

    def _write_pid(self) -> OSError | None:
        """Put the holder's pid in ``lock`` for the refusal message; a disk error is returned, for the
        caller to report once it knows what is committed."""
        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:
            return exc
        return None

    def _flock(self, fd: int, name: str) -> None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = _flock_holder(fd)
            who = f"process {holder}" if holder is not None else "another process"
            raise SessionLocked(f"session '{name}' is in use by {who}: one trainer at a time") from None

    def release(self) -> None:
        if self.fd >= 0:
            try:
                os.ftruncate(self.fd, 0)
            except OSError:
                pass
            os.close(self.fd)  # closing drops the flock
            self.fd = -1
        if self.dir_fd >= 0:
            os.close(self.dir_fd)
            self.dir_fd = -1
