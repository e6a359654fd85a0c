"""``python -m uavq_cli.drone.mavsim``: run the simulated vehicle (:func:`.server.main`)."""

import sys

from .server import main

sys.exit(main())
