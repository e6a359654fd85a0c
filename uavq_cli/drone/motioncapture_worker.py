"""libmotioncapture on a leash: its connect and its frames in a child process of their own.

``python -m uavq_cli.drone.motioncapture_worker TYPE HOST BODY`` (HOST and BODY may be empty: none, the
first body) connects, prints ``connected`` and then one line a frame on stdout, ``BODY T X Y Z QW QX QY QZ``
in the mocap's own axes (the UDP source's line format, :func:`.mocap.parse_line`, T on this process's
monotonic clock), until its stdout closes or it is killed. A failure is one ``error: ...`` line and exit 1.

Why a process: the library's ``connect`` holds Python's GIL while it blocks (measured: its OptiTrack client
asking 127.0.0.1, where no Motive answers, on a daemon thread, and the main thread did not run once in 6 s),
so no thread can time it out. :class:`.mocap.MotionCaptureSource` starts this, waits for ``connected``
with a deadline, and kills it when done.
"""

from __future__ import annotations

import signal
import sys
import time


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when this ends (it kills it)
    if len(argv) != 3:
        print("error: usage: motioncapture_worker TYPE HOST BODY", flush=True)
        return 2
    kind, host, body = argv[0], argv[1] or None, argv[2] or None
    try:
        import motioncapture
    except ImportError:
        print("error: the motioncapture library is not installed (pip install 'uavq[mocap]', or pip install "
              "motioncapture)", flush=True)
        return 1
    cfg = {} if host is None else {"hostname": host}
    if kind == "mock":  # the library's own mock: a body standing still at the origin, 100 Hz
        cfg = {"rigid_bodies": f"{body or 'uav'}(0,0,0,1,0,0,0)", "frequency": "100"}
    try:
        mc = motioncapture.connect(kind, cfg)
    except RuntimeError as exc:
        print(f"error: {exc}", flush=True)
        return 1
    out = sys.stdout
    out.write("connected\n")
    out.flush()
    try:
        while True:
            try:
                mc.waitForNextFrame()
                bodies = mc.rigidBodies
            except RuntimeError:
                continue
            now = time.monotonic()
            if body is not None:
                name, rb = body, bodies.get(body)
            else:
                name, rb = next(iter(bodies.items()), (None, None))
            if rb is None:
                continue
            x, y, z = (float(v) for v in rb.position)
            r = rb.rotation
            label = name.replace(" ", "_")  # one field of the line
            out.write(f"{label} {now:.6f} {x:.6f} {y:.6f} {z:.6f} {r.w:.7f} {r.x:.7f} {r.y:.7f} {r.z:.7f}\n")
            out.flush()
    except (BrokenPipeError, OSError):
        return 0  # uavq closed the pipe: done


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
