"""``python -m uavq_cli.cli``: the console script without its installed wrapper."""

from .app import main

main()
