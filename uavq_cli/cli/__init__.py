"""The uavq command line: a Typer app over the core library, one module per workflow.

Only this package imports typer and rich (tests/test_layering.py checks it). ``app`` is the Typer app (every
command; built when first asked for) and ``main`` the console script (pyproject's ``uavq = "uavq_cli.cli:main"``),
which registers only the commands of the one it runs.
"""

from .program import main

__all__ = ["app", "main"]


def __getattr__(name: str):
    if name == "app":  # built on first use: `uavq status` builds only its own group (program.main)
        import importlib

        return importlib.import_module(f"{__name__}.program").app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
