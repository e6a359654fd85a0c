"""``python -m uavq_cli.drone.mavsim``: run the simulated vehicle (:func:`.server.main`)."""

import sys

if __name__ == "__main__":  # importing the package's modules (tests walk them all) runs nothing
    from ... import one_blas_thread

    one_blas_thread()  # (before numpy: the server imports it)
    from .server import main

    sys.exit(main())
