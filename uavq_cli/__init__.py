"""uavq: teach a UAV to navigate a grid room by tabular Q-learning, every move flown under PID control.

The package is a core library (grid, qlearning, pid, sim, session, training, ...) that never prints,
under a thin Typer CLI (``uavq_cli.cli``). Heavy or optional dependencies (pymavlink, matplotlib)
are imported only by the modules that need them.
"""

__version__ = "0.1.0"
