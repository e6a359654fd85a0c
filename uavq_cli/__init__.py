"""uavq: teach a UAV to navigate a grid room by tabular Q-learning, every move flown under PID control.

The package is a core library (grid, qlearning, pid, sim, session, training, ...) that never prints,
under a thin Typer CLI (``uavq_cli.cli``). Heavy or optional dependencies (pymavlink, matplotlib)
are imported only by the modules that need them.
"""

__version__ = "0.1.0"


def one_blas_thread() -> None:
    """For a process that uavq starts (the console script, mavsim), before numpy is first imported: OpenBLAS
    then starts no thread pool. uavq's arrays are a Q-table and a few vectors, never a product worth a second
    thread, and the pool costs CPU at every start (0.08-0.1 s of CPU per process on 2 cores, measured: a
    third of ``uavq status``'s). A setting of the user's own is kept. Not at import: importing uavq changes
    no environment (tests/test_import_side_effects.py)."""
    import os

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
