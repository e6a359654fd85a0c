"""The Typer app: its callback (``--debug``, ``--version``), the command groups, and the console script.

Each group lives in its own module and adds its commands with ``register(app)``: making a session
(:mod:`.create`), flying it (:mod:`.train`), reading one (:mod:`.inspect`), managing sessions
(:mod:`.manage`), checking and rebuilding them (:mod:`.integrity`), the drone's preflight (:mod:`.drone`)
and the analysis commands (:mod:`.analysis`). Commands import the heavy parts of the core (sessions,
training, plotting, pymavlink) inside their bodies, so that registering all of them costs ``uavq status``
nothing.
"""

from __future__ import annotations

import os
import sys
from typing import Optional

import typer
import typer.core

from .. import __version__
from . import analysis, create, drone, export, integrity, inspect, manage, train
from .common import DEBUG, console, err_console

# `uavq --help` lists commands in the order a user meets them, not in the order modules register them
COMMAND_ORDER = ("init", "set", "preflight", "mocap", "train-episode", "status", "config", "fly-policy", "show-q", "plot", "history", "export",
                 "list", "cp", "rm", "check", "rebuild", "reproduce", "tune")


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


app = typer.Typer(
    cls=_WorkflowGroup,
    name="uavq",
    help="Teach a UAV to navigate a grid room by Q-learning, every move flown under PID control "
         "(Pham, La, Feil-Seifer, Nguyen). Sessions are saved after every step: train between battery swaps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        console.print(f"uavq {__version__}")
        raise typer.Exit()


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Show the version and exit.")) -> None:
    DEBUG["on"] = debug


for _group in (create, train, inspect, manage, integrity, drone, analysis, export):
    _group.register(app)


def _plain_words(message: str) -> str:
    """click's "'abc' is not a valid int range." (or "integer", "float range", "float") in a user's words."""
    import re

    message = re.sub(r"('.*') is not a valid (?:int range|integer)\.", r"\1 is not a whole number.", message)
    return re.sub(r"('.*') is not a valid (?:float range|float)\.", r"\1 is not a number.", message)


def main() -> None:
    """The console script: like ``app()``, but a usage error (a missing argument, a value out of range,
    an unknown option) is one line too, like every other error."""
    # uavq uses no pydantic plugins; not scanning for them saves a tenth of `uavq status`'s start-up. Set
    # here, where the process starts, not on import: importing uavq must not change a host's environment.
    os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "1")
    try:
        code = app(args=drone.bare_wait_default(sys.argv[1:]), standalone_mode=False)
    except Exception as exc:  # click's UsageError/ClickException, duck-typed: typer vendors click
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        ctx = getattr(exc, "ctx", None)
        where = f" (see: {ctx.command_path} --help)" if ctx is not None else ""
        from rich.markup import escape

        err_console.print(f"[bold red]error:[/] {escape(_plain_words(exc.format_message()))}{where}", markup=True,
                          highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    sys.exit(code if isinstance(code, int) else 0)
