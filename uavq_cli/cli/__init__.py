"""The uavq command line: a Typer app over the core library, one module per workflow.

Only this package imports typer and rich (tests/test_layering.py checks it). ``app`` is the Typer app and
``main`` the console script (pyproject's ``uavq = "uavq_cli.cli:main"``).
"""

from .app import app, main

__all__ = ["app", "main"]
