"""Sending a session's curves elsewhere: ``uavq export NAME --tensorboard DIR``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import InvalidConfig
from .common import JsonOption, SessionsDirOption, console, handle_errors, open_read, print_json
from .text import plural


@handle_errors
def export(name: str = typer.Argument(..., help="Session name."),
           tensorboard: Optional[Path] = typer.Option(
               None, "--tensorboard", help="Write TensorBoard scalars per finished episode (steps, return, ε, "
                                           "greedy-optimal, flight time) to a new event file in this folder; "
                                           "view with: tensorboard --logdir DIR. Needs uavq\\[tensorboard]."),
           json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Export a session's training curves (to TensorBoard)."""
    if tensorboard is None:
        raise InvalidConfig("say where to: --tensorboard DIR")
    from ..tensorboard import TAGS, write_tensorboard

    s = open_read(name, sessions_dir)
    path, n = write_tensorboard(s, tensorboard)
    if json_out:
        print_json({"session": name, "event_file": str(path), "scalars": n, "episodes": len(s.episodes),
                    "tags": list(TAGS)})
        return
    console.print(f"wrote {plural(n, 'scalar')} ({plural(len(s.episodes), 'episode')} × {len(TAGS)} tags) to {path}",
                  soft_wrap=True,
                  highlight=False)
    console.print(f"view them with: tensorboard --logdir {tensorboard}", soft_wrap=True, highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``export`` to ``app``."""
    app.command()(export)
