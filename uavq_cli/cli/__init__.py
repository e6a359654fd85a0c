"""The uavq command line: a Typer app over the core library, one module per workflow.

Only this package imports typer and rich (tests/test_layering.py checks it). ``app`` is the Typer app (every
command; built when first asked for) and ``main`` the console script (pyproject's ``uavq = "uavq_cli.cli:main"``),
which registers only the commands of the one it runs.
"""

__all__ = ["app", "main"]


def main() -> None:
    """The console script (:func:`.program.main`), imported when called: a Ctrl-C while typer, rich and the
    rest load is then the same one line and exit 130 as a Ctrl-C anywhere later, not a traceback. This
    process is the command, so once it has ended a further Ctrl-C is ignored (``common.command_ended``; not
    in a process that calls ``program.main`` itself, such as a test's, whose later children would inherit an
    ignored SIGINT)."""
    from .. import one_blas_thread

    one_blas_thread()
    try:
        from .common import CONSOLE_SCRIPT
        from .program import main as program_main
    except KeyboardInterrupt:
        import signal
        import sys

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command has ended: a second Ctrl-C cuts nothing short
        sys.stderr.write("error: interrupted\n")
        sys.exit(130)
    CONSOLE_SCRIPT["on"] = True
    program_main()


def __getattr__(name: str):
    if name == "app":  # built on first use: `uavq status` builds only its own group (program.main)
        import importlib

        return importlib.import_module(f"{__name__}.program").app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
