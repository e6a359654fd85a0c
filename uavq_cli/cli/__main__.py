"""``python -m uavq_cli.cli``: the console script without its installed wrapper."""

from . import main

if __name__ == "__main__":  # only when run: importing this module (a package walk does) must do nothing
    main()
