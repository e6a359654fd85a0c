"""The Typer app: its callback (``--debug``, ``--version``), the command groups, and the console script.

Each group lives in its own module and adds its commands with ``register(app)``: making a session
(:mod:`.create`), flying it (:mod:`.train`), reading one (:mod:`.inspect`), managing sessions
(:mod:`.manage`), checking and rebuilding them (:mod:`.integrity`), the drone's preflight (:mod:`.drone`)
and the analysis commands (:mod:`.analysis`). Commands import the heavy parts of the core (sessions,
training, plotting, pymavlink) inside their bodies, and the console script registers only the group of the
command it runs (:data:`COMMANDS` names each command's module): typer turns every registered command's
signature into click parameters before it runs one, and that and the other groups' imports were a tenth of
``uavq status``. ``app`` is the whole app, built when first asked for (tests, ``--help``).
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Optional

import typer
import typer.core

from .. import __version__
from .common import DEBUG, console, err_console

# every command and the module of this package that registers it, in the order `uavq --help` lists them (the
# order a user meets them, not the order modules register them)
COMMANDS = {"init": "create", "set": "manage", "preflight": "drone", "mocap": "drone", "train-episode": "train",
            "status": "inspect", "config": "inspect", "fly-policy": "train", "show-q": "inspect",
            "plot": "analysis", "history": "inspect", "export": "export", "list": "manage", "cp": "manage",
            "rm": "manage", "check": "integrity", "rebuild": "integrity", "reproduce": "analysis",
            "tune": "analysis"}
COMMAND_ORDER = tuple(COMMANDS)
GROUPS = tuple(dict.fromkeys(COMMANDS.values()))


def _reflow(help_text: Optional[str]) -> Optional[str]:
    """A docstring's paragraphs without its source line breaks: typer's rich help prints a single newline
    as a line break, so a docstring wrapped at 120 columns would come out ragged at any other width. A
    paragraph starting with ``\\b`` (click's "keep as written") is left alone."""
    if not help_text:
        return help_text
    paras = help_text.strip().split("\n\n")  # typer took the docstring through inspect.getdoc: dedented
    return "\n\n".join(p if p.startswith("\b") else " ".join(p.split("\n")) for p in paras)


class _WorkflowGroup(typer.core.TyperGroup):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for command in self.commands.values():
            command.help = _reflow(command.help)

    def list_commands(self, ctx):
        names = super().list_commands(ctx)
        rank = {n: i for i, n in enumerate(COMMAND_ORDER)}
        return sorted(names, key=lambda n: rank.get(n, len(rank)))


def _version(value: bool) -> None:
    if value:
        console.print(f"uavq {__version__}")
        raise typer.Exit()


def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Show the version and exit.")) -> None:
    DEBUG["on"] = debug


def build_app(groups: tuple[str, ...] = GROUPS) -> typer.Typer:
    """The uavq Typer app with the commands of ``groups`` (modules of this package, :data:`GROUPS`)."""
    import importlib

    built = typer.Typer(
        cls=_WorkflowGroup,
        name="uavq",
        help="Teach a UAV to navigate a grid room by Q-learning, every move flown under PID control "
             "(Pham, La, Feil-Seifer, Nguyen). Sessions are saved after every step: train between battery swaps.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    built.callback()(_main)
    for group in groups:
        importlib.import_module(f"{__package__}.{group}").register(built)
    return built


def groups_for(argv: list[str]) -> tuple[str, ...]:
    """The groups a command line needs: its command's alone, or all of them when it names none (``--help``,
    ``--version``, no arguments) or one uavq does not have (so click's own error lists the real ones)."""
    for arg in argv:
        if arg == "--help":  # before any command: the top-level help lists them all
            return GROUPS
        if not arg.startswith("-"):
            return (COMMANDS[arg],) if arg in COMMANDS else GROUPS
    return GROUPS


@functools.cache
def _whole_app() -> typer.Typer:
    return build_app()


def __getattr__(name: str):
    if name == "app":  # the whole app, built once when first asked for
        return _whole_app()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _plain_words(message: str) -> str:
    """click's "'abc' is not a valid int range." (or "integer", "float range", "float") in a user's words."""
    import re

    message = re.sub(r"('.*') is not a valid (?:int range|integer)\.", r"\1 is not a whole number.", message)
    return re.sub(r"('.*') is not a valid (?:float range|float)\.", r"\1 is not a number.", message)


def main() -> None:
    """The console script: like ``app()``, but a usage error (a missing argument, a value out of range,
    an unknown option) is one line too, like every other error, and so is a stream that cannot be written
    (``uavq --help >/dev/full``: cli.common.StreamFailed)."""
    from .common import StreamFailed, command_ended, fail, guarded_streams, outcome, stream_failure

    # uavq uses no pydantic plugins; not scanning for them saves a tenth of `uavq status`'s start-up. Set
    # here, where the process starts, not on import: importing uavq must not change a host's environment.
    os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "1")
    try:
        with guarded_streams():
            outcome("nothing was changed")  # the help, the version, a usage error (a command says its own)
            code = _run(sys.argv[1:])
    except StreamFailed as exc:
        sys.exit(stream_failure(exc).exit_code)
    except KeyboardInterrupt:  # before a command's own edge took it (importing its group, parsing): one line
        sys.exit(fail("interrupted", 130).exit_code)
    command_ended()  # a Ctrl-C now would kill the interpreter as it finalizes (exit -2) instead of this exit
    sys.exit(code if isinstance(code, int) else 0)


def _run(argv: list[str]):
    try:
        groups = groups_for(argv)
        if "drone" in groups:
            from .drone import bare_wait_default

            argv = bare_wait_default(argv)
        return build_app(groups)(args=argv, standalone_mode=False)
    except Exception as exc:  # click's UsageError/ClickException, duck-typed: typer vendors click
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        ctx = getattr(exc, "ctx", None)
        where = f" (see: {ctx.command_path} --help)" if ctx is not None else ""
        from rich.markup import escape

        err_console.print(f"[bold red]error:[/] {escape(_plain_words(exc.format_message()))}{where}", markup=True,
                          highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
