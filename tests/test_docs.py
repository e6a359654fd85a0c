"""Every command has help text (sqlite-utils test_docs style), and the top-level help lists the core."""

import pytest
from typer.main import get_command

from uavq_cli.cli import app

CORE = ["init", "train-episode", "status", "show-q", "fly-policy"]


def _commands():
    return {name: cmd for name, cmd in get_command(app).commands.items()}


def test_every_registered_command_has_a_docstring():
    assert app.registered_commands
    for info in app.registered_commands:
        text = (info.help or info.callback.__doc__ or "").strip()
        assert len(text) > 15, f"{info.name or info.callback.__name__} has no help text"


@pytest.mark.parametrize("name", sorted(_commands()))
def test_command_help(runner, name):
    cmd = _commands()[name]
    assert (cmd.help or "").strip(), f"uavq {name} has no help"
    for p in cmd.params:
        if getattr(p, "hidden", False) or p.name == "help":
            continue
        if p.param_type_name == "option":
            assert (p.help or "").strip(), f"uavq {name} {p.opts[0]} has no help"
    r = runner.invoke(app, [name, "--help"])
    assert r.exit_code == 0 and "Usage" in r.stdout


def test_top_level_help_lists_the_core_commands(runner):
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for name in CORE:
        assert name in r.stdout, name
    assert set(CORE) <= set(_commands())


def test_no_arguments_shows_help(runner):
    r = runner.invoke(app, [])
    assert "Usage" in r.output and "train-episode" in r.output
