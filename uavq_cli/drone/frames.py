"""The frame maths of motion capture: a mocap's axes (:data:`FRAMES`) into the autopilot's local NED frame,
attitude quaternions, and a geodetic position (a SITL's truth) as NED metres from a reference. Pure
functions, no I/O; :mod:`.mocap` applies them to every pose.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

# mocap axes → NED (rows: north, east, down, as dot products with the mocap vector). The mocap's +X is the
# local north in every frame but ENU (ROS), whose +Y is; the room mapping (origin, heading) does the rest.
FRAMES: dict[str, tuple[tuple[int, int, int], ...]] = {
    "yup": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),   # OptiTrack, Motion Analysis: X, Y up, Z → N = X, E = Z, D = -Y
    "zup": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),  # Vicon, Qualisys: X, Y left, Z up → N = X, E = -Y, D = -Z
    "enu": ((0, 1, 0), (1, 0, 0), (0, 0, -1)),   # ROS ENU: X east, Y north, Z up
    "ned": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),    # already NED (the SITL truth)
}
# the rigid body's own axes → FRD: the body's axes follow its world's convention (a body defined while it
# faces the mocap's +X), except ROS, whose bodies are FLU
BODY_FRAMES = {**FRAMES, "enu": FRAMES["zup"]}
FRAME_HELP = "yup (OptiTrack, Motion Analysis), zup (Vicon, Qualisys), enu (ROS) or ned"
EARTH_RADIUS_M = 6378137.0


def _quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("a zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _matrix_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix → the unit quaternion (w, x, y, z) with w ≥ 0 (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    return tuple(float(v) for v in (q if q[0] >= 0 else [-v for v in q]))


def to_ned(frame: str, xyz, q_wxyz=None) -> tuple[tuple[float, float, float], Optional[tuple]]:
    """A mocap position (m) and orientation (w, x, y, z; None: none) in ``frame`` → local NED position
    and the quaternion of the body's FRD axes in NED."""
    c = np.array(FRAMES[frame], dtype=float)
    ned = tuple(float(v) for v in c @ np.asarray(xyz, dtype=float))
    if q_wxyz is None:
        return ned, None
    b = np.array(BODY_FRAMES[frame], dtype=float)
    return ned, _matrix_to_quat(c @ _quat_to_matrix(q_wxyz) @ b.T)


def euler_from_quat(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of a quaternion (w, x, y, z) of FRD in NED."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, ref: tuple[float, float, float]):
    """A latitude, longitude, altitude → NED metres from ``ref`` (lat, lon, alt): the flat-earth
    approximation the autopilots use over a room's few metres."""
    lat0, lon0, alt0 = ref
    n = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    e = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return n, e, alt0 - alt_m
