"""What every command module shares: the consoles, the one-line error edge, JSON output, the options
several commands declare and their parsers, and opening a session by name.

Only this package (``uavq_cli.cli``) imports typer and rich; the core library never prints.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Optional

import typer

from ..errors import InvalidConfig, UavqError


class _LazyConsole:
    """A rich Console made on first use: importing rich.console costs more than ``uavq status --json``
    should pay, and plain-text commands never need it."""

    def __init__(self, **kwargs):
        self._kwargs = kwargs
        self._console = None

    def real(self):
        if self._console is None:
            from rich.console import Console

            self._console = Console(**self._kwargs)
        # a pipe or a log: one line stays one line, whatever its length (asked each time: tests swap stdout)
        self._console.soft_wrap = not self._console.is_terminal
        return self._console

    def print(self, *objects, **kwargs):
        """Console.print; on a pipe or a log, as wide as the widest renderable needs, so that a table's row
        is never split across lines (a terminal keeps its own width: there the table fits itself to it)."""
        con = self.real()
        if con.is_terminal or kwargs.get("width") is not None:
            return con.print(*objects, **kwargs)
        from rich.measure import Measurement

        wide = con.options.update(width=100_000)
        need = max([Measurement.get(con, wide, o).maximum for o in objects if not isinstance(o, str)] + [0])
        if need <= con.width:
            return con.print(*objects, **kwargs)
        saved = con.width
        con.width = need
        try:
            return con.print(*objects, **kwargs)
        finally:
            con.width = saved

    def renew(self) -> None:
        """Forget the Console: the next print makes a new one. rich drops what a print wrote from its
        buffer only after writing and flushing it, so a Ctrl-C landing in between (right as a progress line
        went out) leaves the line there, and the Console's next print (the error line) wrote it again."""
        self._console = None

    def __getattr__(self, name):
        return getattr(self.real(), name)


console = _LazyConsole(highlight=False)
err_console = _LazyConsole(stderr=True, highlight=False)


@contextlib.contextmanager
def no_control_echo():
    """While a live view is drawn: the terminal echoes a typed Ctrl-C as the raw byte (invisible), not as
    ``^C``. The echo lands where rich left the cursor, at the end of the panel's last line, and wraps it
    onto a new line; the panel's redraw, counted from there, then leaves its top border behind. The
    terminal's settings are put back on the way out (a shell also restores them after a killed job)."""
    import termios

    fd = next((f.fileno() for f in (sys.stdin, sys.stdout) if f is not None and _isatty(f)), None)
    saved = None
    if fd is not None:
        try:
            saved = termios.tcgetattr(fd)
            quiet = list(saved)
            quiet[3] &= ~termios.ECHOCTL
            termios.tcsetattr(fd, termios.TCSANOW, quiet)
        except (termios.error, OSError):
            saved = None
    try:
        yield
    finally:
        if saved is not None:
            try:
                termios.tcsetattr(fd, termios.TCSANOW, saved)
            except (termios.error, OSError):
                pass


def _isatty(f) -> bool:
    try:
        return f.isatty()
    except (ValueError, OSError):  # closed, or swapped for an object without a descriptor (tests)
        return False

DEBUG = {"on": False}


class _EmptyPath(type(Path())):
    """What ``--sessions-dir ""`` parses to: ``Path("")`` is ``.``, so without a mark of its own an empty
    option would quietly make the working folder the sessions root (:func:`sessions_root` refuses it)."""


def _sessions_dir(text: str) -> Path:
    return _EmptyPath() if text == "" else Path(text)


SessionsDirOption = typer.Option(
    None, "--sessions-dir", envvar="UAVQ_SESSIONS_DIR", parser=_sessions_dir, metavar="DIR",
    help="Folder holding the sessions \\[default: ./sessions].", show_default=False)
JsonOption = typer.Option(False, "--json", help="Print machine-readable JSON instead of tables.")


def cell_option(text: Optional[str], option: str, dims: int = 2):
    """Parse an ``X,Y`` option value (``dims`` 3, a room with levels: ``X,Y,Z``; None stays None); a bad
    one is InvalidConfig naming the option."""
    if text is None:
        return None
    from ..grid import parse_cell

    try:
        return parse_cell(text, dims)
    except ValueError as exc:
        raise InvalidConfig(f"{option} {exc}") from None


def room_option(text: str) -> tuple[int, int, Optional[int]]:
    """Parse ``--grid WIDTHxHEIGHT`` or, a room with altitude levels, ``WIDTHxHEIGHTxLEVELS``: ``(w, h,
    levels)``, levels None for the 2-D room (:func:`uavq_cli.grid.parse_room`)."""
    from ..grid import parse_room

    try:
        return parse_room(text)
    except ValueError as exc:
        raise InvalidConfig(f"--grid {exc}") from None


def seconds_option(lo: float, hi: float) -> Callable[[str], float]:
    """A parser for a duration option in [lo, hi] s. Not typer's ``min=``/``max=``: the help would show the
    range beside the metavar (``[0.1<=x<=3600]``) and squeeze every option's description to a narrow
    column; the option's help states the range instead."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise typer.BadParameter(f"{text!r} is not a number of seconds") from None
        if not lo <= v <= hi:  # also refuses nan
            raise typer.BadParameter(f"{v:g} s is not in the range {lo:g} to {hi:g} s")
        return v

    return parse


def numbers_option(text: Optional[str], option: str, n: int, expected: str) -> Optional[tuple[float, ...]]:
    """Parse an option value of ``n`` comma-separated numbers; None stays None; ``expected`` says what
    a right one looks like in the one-line error."""
    if text is None:
        return None
    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != n:
            raise ValueError
        return tuple(float(p) for p in parts)
    except ValueError:
        raise InvalidConfig(f"{option} {text!r}: expected {expected}") from None


def pair_option(text: Optional[str], option: str) -> Optional[tuple[float, float]]:
    """Parse an ``A,B`` option value of two numbers (``--wind``, ``--origin``); None stays None."""
    return numbers_option(text, option, 2, "two numbers A,B such as 0.2,0")


def gps_origin_option(text: Optional[str]) -> Optional[tuple[float, float, float]]:
    """Parse ``--gps-origin LAT,LON,ALT`` (degrees, degrees, metres above sea level); None stays None."""
    return numbers_option(text, "--gps-origin", 3, "LAT,LON,ALT (degrees, degrees, metres above sea level) "
                                                   "such as 47.3977,8.5456,488")


# the mocap / no-GPS settings init and `uavq set` both take: option → mavlink field
EXTNAV_OPTIONS = {"--gps-origin": "gps_origin", "--mocap": "mocap", "--mocap-body": "mocap_body",
                  "--mocap-frame": "mocap_frame", "--mocap-timeout": "mocap_timeout_s",
                  "--mocap-min-rate": "mocap_min_rate_hz", "--mocap-jump": "mocap_jump_m"}
EXTNAV_HELP = {
    "--gps-origin": "No GPS: the EKF origin and home uavq sets, LAT,LON,ALT (deg, deg, m above sea level) "
                    "\\[default: -35.363261,149.16523,584, ArduPilot's test field].",
    "--mocap": "Motion capture streamed to the autopilot as external navigation: udp:PORT, "
               "motioncapture:TYPE[:HOST] (optitrack, vicon, qualisys, vrpn, ...), sitl:MAVLINK-URL, or none.",
    "--mocap-body": "The rigid body's name in the mocap stream \\[default: the first one].",
    "--mocap-frame": "The mocap's axes: yup (OptiTrack, Motion Analysis), zup (Vicon, Qualisys), enu (ROS) or "
                     "ned \\[default: yup].",
    "--mocap-timeout": "No mocap pose for this long in flight lands the vehicle, s \\[default: 0.3].",
    "--mocap-min-rate": "A mocap stream slower than this lands the vehicle, Hz \\[default: 20].",
    "--mocap-jump": "A step between two mocap poses longer than this (a tracking swap) lands the vehicle, m "
                    "\\[default: 0.3].",
}


def extnav_settings(gps_origin: Optional[str], mocap: Optional[str], mocap_body: Optional[str],
                    mocap_frame: Optional[str], mocap_timeout: Optional[float], mocap_min_rate: Optional[float],
                    mocap_jump: Optional[float]) -> dict:
    """The mavlink fields the no-GPS options give (only those given; ``--mocap none`` clears the source)."""
    out = {}
    origin = gps_origin_option(gps_origin)
    if origin is not None:
        out["gps_origin"] = origin
    if mocap is not None:
        if mocap.strip().lower() in ("none", "off", ""):
            out["mocap"] = None
        else:
            from ..drone.mocap import parse_source

            parse_source(mocap)
            out["mocap"] = mocap.strip()
    if mocap_body is not None:
        out["mocap_body"] = mocap_body or None
    if mocap_frame is not None:
        from ..config import MOCAP_FRAMES

        if mocap_frame not in MOCAP_FRAMES:
            raise InvalidConfig(f"--mocap-frame {mocap_frame!r}: choose {', '.join(MOCAP_FRAMES)}")
        out["mocap_frame"] = mocap_frame
    for key, value in (("mocap_timeout_s", mocap_timeout), ("mocap_min_rate_hz", mocap_min_rate),
                       ("mocap_jump_m", mocap_jump)):
        if value is not None:
            out[key] = value
    return out


def sessions_root(sessions_dir: Optional[Path]) -> Path:
    """The sessions root: ``--sessions-dir``, else UAVQ_SESSIONS_DIR, else ./sessions. An empty or
    whitespace-only one is InvalidConfig naming which (click reads an empty variable as unset, ``Path("")`` is
    ``.``, and a folder called "  " is a typing slip, not a choice)."""
    env = os.environ.get("UAVQ_SESSIONS_DIR")
    given = None if sessions_dir is None else "" if isinstance(sessions_dir, _EmptyPath) else str(sessions_dir)
    if given is not None and not given.strip() and not (given and given == env):
        raise InvalidConfig(f"--sessions-dir is {'empty' if not given else 'only whitespace'}: give the folder "
                            f"holding the sessions, or leave the option out for ./sessions")
    if env is not None and not env.strip() and (given is None or given == env):
        raise InvalidConfig(f"UAVQ_SESSIONS_DIR is set but {'empty' if not env else 'only whitespace'}: set it to "
                            f"the folder holding the sessions, or unset it for ./sessions")
    return Path(sessions_dir) if sessions_dir else Path(os.getcwd()) / "sessions"


def open_read(name: str, sessions_dir: Optional[Path]):
    """The session opened read-only; a damaged one's error also says how to see the damage and recover."""
    from ..session import open_session

    return _pointing_at_recovery(name, lambda: open_session(sessions_root(sessions_dir), name))


def open_train(name: str, sessions_dir: Optional[Path]):
    """The session opened for training (its lock taken), with the same recovery hint as :func:`open_read`."""
    from ..session import open_for_training

    return _pointing_at_recovery(name, lambda: open_for_training(sessions_root(sessions_dir), name))


def _pointing_at_recovery(name: str, opener):
    """``opener()``; a damaged session's one line also says how to see all of the damage and recover."""
    from ..errors import SessionCorrupt

    try:
        return opener()
    except SessionCorrupt as exc:
        from .integrity import recovery_hint  # only then: the check/rebuild group is not loaded to read a session

        raise SessionCorrupt(f"{exc} — {recovery_hint(name)}") from None


class StreamFailed(UavqError):
    """A line could not be written to stdout or stderr (a full disk behind ``>FILE`` or ``2>FILE``,
    ``/dev/full``, a closed pipe). The one error line names the stream and, with :meth:`with_committed` (or
    what the command said was done, :func:`outcome`), what of the sessions is done or committed."""

    stream = "a stream"

    def __init__(self, cause: OSError, committed: str = ""):
        self.cause = cause
        self.committed = committed
        why = cause.strerror or str(cause)
        super().__init__(f"writing to {self.stream}: {why}" + (f"; {committed}" if committed else ""))

    def with_committed(self, committed: str) -> "StreamFailed":
        return type(self)(self.cause, committed)


class StderrFailed(StreamFailed):
    """A progress or warning line could not be written to stderr. A command that writes them says, with
    :meth:`with_committed`, what of its session is committed; the error line then goes to stdout."""

    stream = "stderr"


class StdoutFailed(StreamFailed):
    """The command's output could not be written to stdout; the error line goes to stderr."""

    stream = "stdout"


_BROKEN: set[str] = set()  # the streams a write failed on ("stdout", "stderr"): fail() writes to neither
_OUTCOME: list[str] = []  # what the running command has done so far, in its own words (see outcome)


def outcome(text: str) -> None:
    """Say what the running command has done (or, before it acts, that nothing is changed yet): a stream that
    fails after this gives one error line ending in ``text``, e.g. ``writing to stdout: No space left on
    device; session s: heading_deg 0 → 20 (changed)``. The last call counts."""
    _OUTCOME[:] = [text]


class _Guarded:
    """sys.stdout or sys.stderr while a command runs: a write or flush that fails is a :class:`StreamFailed`
    naming the stream (never a bare ``[Errno 28]`` or a traceback), and the stream's descriptor is pointed at
    the null device, so what is still buffered cannot fail again at exit (exit code 120, "Exception ignored")."""

    def __init__(self, raw, error: type):
        self._raw, self._error = raw, error

    def write(self, text):
        try:
            return self._raw.write(text)
        except OSError as exc:
            raise self._broken(exc) from None

    def flush(self):
        try:
            return self._raw.flush()
        except OSError as exc:
            raise self._broken(exc) from None

    def _broken(self, exc: OSError) -> StreamFailed:
        _BROKEN.add(self._error.stream)
        raw, self._raw = self._raw, open(os.devnull, "w")
        try:
            fd = raw.fileno()
        except (OSError, ValueError, AttributeError):  # not a real descriptor (a test's capture): nothing buffered
            pass
        else:
            try:
                null = os.open(os.devnull, os.O_WRONLY)
                os.dup2(null, fd)
                os.close(null)
            except OSError:
                pass
        return self._error(exc)

    def __getattr__(self, name):
        return getattr(self._raw, name)


@contextlib.contextmanager
def guarded_streams():
    """sys.stdout and sys.stderr guarded (:class:`_Guarded`) for the block; a block inside one keeps its guard."""
    saved = sys.stdout, sys.stderr
    if not isinstance(sys.stdout, _Guarded):
        sys.stdout = _Guarded(sys.stdout, StdoutFailed)
    if not isinstance(sys.stderr, _Guarded):
        sys.stderr = _Guarded(sys.stderr, StderrFailed)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved


def err_line(text: str) -> None:
    """Write one plain line (no markup) to stderr; an OSError is StderrFailed."""
    try:
        err_console.print(text, highlight=False, markup=False, soft_wrap=True)
    except OSError as exc:
        raise StderrFailed(exc) from None


CONSOLE_SCRIPT = {"on": False}  # set by program.main: this process is the uavq command itself


def command_ended() -> None:
    """The command is over: what is left is its one line and the exit. In the console script's process, a
    further Ctrl-C (SIGINT) is ignored from here: a second Ctrl-C during the first one's cleanup would
    otherwise cut the line short (click turns a KeyboardInterrupt into a silent exit 130), raise where no
    handler is left (a traceback) or kill the interpreter as it finalizes (exit -2, not 130). An in-process
    caller (a test's CliRunner, a notebook) keeps its own handler."""
    if not CONSOLE_SCRIPT["on"]:
        return
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def fail(message: str, code: int = 1) -> "typer.Exit":
    """Print one error line to stderr (to stdout if stderr cannot be written) and return the Exit to raise.
    The command has ended (:func:`command_ended`): a second Ctrl-C cannot cut the line or the exit short."""
    command_ended()
    from rich.markup import escape

    err_console.renew()  # not the Console a Ctrl-C may have cut mid-print: it would repeat that line

    if "stderr" in _BROKEN:  # it failed once (its descriptor now points at the null device): say it on stdout
        if "stdout" not in _BROKEN:
            _error_on_stdout(message)
        return typer.Exit(code)
    try:
        # escaped: a path or value in the message that looks like markup ("[bold]") is printed as typed
        err_console.print(f"[bold red]error:[/] {escape(message)}", markup=True, highlight=False, soft_wrap=True)
    except (OSError, StreamFailed):  # the one line must still reach the user
        _stderr_unwritable()
        _error_on_stdout(message)
    return typer.Exit(code)


def _error_on_stdout(message: str) -> None:
    """The error line on stdout, for a stderr that cannot be written; nothing if stdout cannot be either."""
    try:
        sys.stdout.write(f"error: {message}\n")
        sys.stdout.flush()
    except (OSError, StreamFailed):
        pass


def stream_failure(exc: StreamFailed) -> "typer.Exit":
    """The one line for a stream that could not be written, ending in what the command said it had done."""
    if not exc.committed and _OUTCOME:
        exc = exc.with_committed(_OUTCOME[-1])
    return fail(str(exc), exc.exit_code)


def _stderr_unwritable() -> None:
    """Point sys.stderr at the null device: what is stuck in the old one's buffer is dropped, rather than
    failing again at every later write and at exit (which would turn the exit code into 120)."""
    try:
        sys.stderr = open(os.devnull, "w")
    except OSError:
        pass


def handle_errors(fn: Callable) -> Callable:
    """Translate domain errors (and bad input) into one line and a non-zero exit, once, at the edge."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _OUTCOME.clear()
        _BROKEN.clear()
        try:
            with guarded_streams():
                return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except StreamFailed as exc:
            if DEBUG["on"]:
                traceback.print_exc()
            raise stream_failure(exc) from None
        except UavqError as exc:
            if DEBUG["on"]:
                traceback.print_exc()
            raise fail(str(exc), exc.exit_code) from None
        except KeyboardInterrupt:
            raise fail("interrupted", 130) from None
        except (OSError, ValueError) as exc:
            if DEBUG["on"]:
                traceback.print_exc()
            if isinstance(exc, OSError) and exc.filename and exc.strerror:  # "path: reason", not "[Errno 28] …"
                raise fail(f"{exc.filename}: {exc.strerror}", 1) from None
            raise fail(str(exc), 1) from None

    return wrapper


PLANNING_HELP = ("Beyond the paper: plan on the model of the room learned from the flown moves. none (the paper's "
                 "Q-learning alone), dyna (Dyna-Q: --planning-steps N replayed Q-learning updates per flown step) or "
                 "sweep (prioritized sweeping: up to N full backups per flown step; N = 0 runs value iteration on "
                 "the learned model to convergence) or rmax (R-max: untried moves valued as if they reached the goal, "
                 "so every move that could shorten the path is tried, and the learner knows when it is done). "
                 "Planning flies nothing: it costs compute only.")
# no "[default: ...]" here: rich reads square brackets in help text as markup and drops them
PLANNING_STEPS_HELP = ("N for --planning: dyna's replayed updates per flown step, at least 1 (default 50); "
                       "sweep's budget of backups per flown step, 0 meaning full value iteration (default 0); rmax: 0.")
DEFAULT_DYNA_STEPS = 50


MOVE_HELP = ("How each move is flown (a flight setting: uavq set changes it, nothing learned depends on it). pid: the "
             "paper's PD to the cell behind --max-speed (default); trajectory: beyond the paper, a minimum-jerk "
             "path inside --max-speed and --max-accel that the autopilot's position controller tracks "
             "(docs/moves.md).")
TEAM_RULE_HELP = ("A team (docs/teams.md): how its vehicles share the room. naive (a vehicle whose target another holds "
                  "yields), wait (it waits instead for a cell its holder is leaving this round: two vehicles that "
                  "each want the other's cell otherwise trade yields forever) or claims (wait, and with --planning "
                  "rmax the untried moves other vehicles fly this round count as tried) \\[default: wait].")


def check_team_rule(value):
    """``--team-rule``'s value (None: the default for a new team), or InvalidConfig naming the choices."""
    from ..team import DEFAULT_TEAM_RULE, TEAM_RULES

    if value is None:
        return DEFAULT_TEAM_RULE
    if value not in TEAM_RULES:
        raise InvalidConfig(f"--team-rule {value}: expected one of {', '.join(TEAM_RULES)}")
    return value


MAX_ACCEL_HELP = ("--move trajectory: acceleration limit of each move, m/s², above 0 and at most 20 (default 2: "
                  "conservative indoors for a 250 g quad and a 1.5 kg frame, see docs/moves.md).")


def planning_section(planning: str, planning_steps: Optional[int]) -> dict:
    """The config's planning section from the two options (N defaults by mode)."""
    if planning_steps is None:
        planning_steps = DEFAULT_DYNA_STEPS if planning == "dyna" else 0
    return {"mode": planning, "steps": planning_steps}


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")
    sys.stdout.flush()
