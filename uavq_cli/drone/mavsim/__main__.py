"""``python -m uavq_cli.drone.mavsim``: run the simulated vehicle (:func:`.server.main`)."""

import sys

from .server import main

if __name__ == "__main__":  # importing the package's modules (tests walk them all) runs nothing
    sys.exit(main())
