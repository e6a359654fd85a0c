"""``uavq check`` and ``uavq rebuild``: a session's files verified against each other, and its snapshot
rewritten from the journal. The work is in uavq_cli.integrity; this module only renders it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from .common import JsonOption, SessionsDirOption, err_console, handle_errors, outcome, print_json, sessions_root
from .text import plural

RECOVERY_HINT = "uavq check {name} reports every damaged file; uavq rebuild {name} rewrites a damaged snapshot " \
                "from the journal"


def recovery_hint(name: str) -> str:
    """What to run when loading session ``name`` found damage (status, show-q, train-episode add it)."""
    return RECOVERY_HINT.format(name=name)


@handle_errors
def check_cmd(name: str = typer.Argument(..., help="Session name."), json_out: bool = JsonOption,
              sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Verify every file of a session, like git fsck: config.json against its model and the settings the
    journal was recorded under, state.json's checksum, the Q-table's and a warm start's checksums, every
    journal line's chained CRC, every record following on, and the snapshot agreeing with the journal
    replayed to its offset. Changes nothing; exit 0 when sound, 1 when damaged."""
    from ..integrity import check_session

    outcome("nothing was changed")
    report = check_session(sessions_root(sessions_dir), name)
    if json_out:
        print_json({"session": name, "path": str(report.path), "sound": report.sound,
                    "journal_records": report.journal_records, "snapshot_records": report.snapshot_records,
                    "steps": report.steps,
                    "findings": [{"file": f.file, "status": f.status, "detail": f.detail}
                                 for f in report.findings]})
    else:
        width = max(len(f.file) for f in report.findings)
        out = [f"checking session {name} ({report.path})\n"]
        out += [f"  {f.status:<7}  {f.file:<{width}}  {f.detail}\n" for f in report.findings]
        damaged = [f for f in report.findings if f.status == "damaged"]
        if damaged:
            out.append(f"session {name} is DAMAGED ({len(damaged)} problem{'s' if len(damaged) > 1 else ''})\n")
        else:
            out.append(f"session {name} is sound: {plural(report.steps, 'committed step')}\n")
        sys.stdout.write("".join(out))
    if not report.sound:
        raise typer.Exit(1)


@handle_errors
def rebuild_cmd(name: str = typer.Argument(..., help="Session name."),
                force: bool = typer.Option(False, "--force",
                                           help="Rebuild even when the snapshot covers more steps than the "
                                                "journal holds (those steps are lost)."),
                json_out: bool = JsonOption, sessions_dir: Optional[Path] = SessionsDirOption) -> None:
    """Rewrite the snapshot (state.json and its Q-table) from the journal alone, the session's whole
    history: recovers a damaged or deleted snapshot. Takes the session's lock; refuses a damaged journal."""
    from ..integrity import rebuild_session

    r = rebuild_session(sessions_root(sessions_dir), name, force=force)
    outcome(f"session {name} was rebuilt: {r.records} journal records replayed into state.json and {r.q_file}")
    if json_out:
        print_json({"session": name, "records": r.records, "generation": r.generation, "q_file": r.q_file,
                    "previous": r.previous, "warnings": r.warnings})
        return
    for w in r.warnings:
        err_console.print(f"warning: {w}", markup=False, highlight=False, soft_wrap=True)
    sys.stdout.write(f"rebuilt session {name}: {r.records} journal records replayed into state.json and "
                     f"{r.q_file}; {r.previous}\n")


def register(app: typer.Typer) -> None:
    """Add ``check`` and ``rebuild`` to ``app``."""
    app.command("check")(check_cmd)
    app.command("rebuild")(rebuild_cmd)
