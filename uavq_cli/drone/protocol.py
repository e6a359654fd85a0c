"""MAVLink 2 as uavq speaks it: the message set, opening a connection, and the names pymavlink gives.

- :data:`mav` is pymavlink's generated MAVLink 2 dialect ``pymavlink.dialects.v20.all`` (the message set
  of pymavlink's own default dialect, ``all``): every constant, message, enum and enum name uavq uses.
  Importing it changes nothing outside it.
- :func:`mavutil` is pymavlink's connection library, imported on first use (when a link opens or a
  firmware is looked up), never at import: importing ``pymavlink.mavutil`` writes its default
  ``MAVLINK_DIALECT`` into ``os.environ``.
- :func:`open_connection` opens a pymavlink connection and :func:`speak_mavlink2` makes it send and parse
  MAVLink 2 by giving it this dialect's encoder. That is chosen per connection, when a link is opened,
  instead of through the process-wide ``MAVLINK20`` environment variable pymavlink otherwise reads.
  A MAVLink 2 parser also reads MAVLink 1 frames, so an older autopilot is still understood.
"""

from __future__ import annotations

import socket
from types import ModuleType
from typing import Optional

from pymavlink.dialects.v20 import all as mav

from ..errors import BackendError

# SET_POSITION_TARGET_LOCAL_NED with only the velocity used: position, acceleration, yaw and yaw rate ignored
# (0x0DC7, 3527). ArduPilot wants all three velocity axes (ArduPilot #2447); uavq always sends them.
VELOCITY_ONLY_MASK = (mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
# ... with position, velocity and acceleration all used (``--move trajectory``): only yaw and yaw rate ignored
# (0x0C00, 3072), so the heading is handled as for velocity setpoints. ArduCopter GUIDED feeds velocity and
# acceleration forward into its position controller (all three axes of each must be given); PX4 OFFBOARD
# takes the same combination as a trajectory setpoint (ardupilot.org "Copter Commands in Guided Mode",
# docs.px4.io "Offboard Mode").
POS_VEL_ACC_MASK = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


class CommandRefused(BackendError):
    """The autopilot answered a command with a refusal (``result`` is the MAV_RESULT)."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


def mavutil() -> ModuleType:
    """``pymavlink.mavutil``, imported now (see the module docstring for why not at import)."""
    from pymavlink import mavutil as module

    return module


def speak_mavlink2(conn):
    """Make a pymavlink connection (a ``mavutil.mavfile``) send and parse MAVLink 2; returns it.

    Its encoder becomes the MAVLink 2 dialect's, and its wire version says 2.0 so that pymavlink's
    first-byte sniffing leaves it (and ``os.environ``) alone."""
    conn.mav = mav.MAVLink(conn, srcSystem=conn.source_system, srcComponent=conn.source_component)
    conn.mav.robust_parsing = conn.robust_parsing
    conn.WIRE_PROTOCOL_VERSION = mav.WIRE_PROTOCOL_VERSION
    return conn


def open_connection(device: str, connect_timeout_s: Optional[float] = None, **options):
    """``mavutil.mavlink_connection(device, **options)``, speaking MAVLink 2. ``connect_timeout_s`` bounds a
    TCP connect: pymavlink's is a blocking ``socket.connect`` with no timeout, which to a listener whose
    backlog is full (or a host that drops the SYN) waits out the kernel's SYN retries, about two minutes,
    saying nothing. Past it, a TimeoutError saying so.

    The bound is the process's default socket timeout while pymavlink makes its socket (it then makes the
    socket non-blocking, which replaces it): uavq opens its links before it starts any other thread."""
    if connect_timeout_s is None or not device.lower().startswith("tcp:"):
        return speak_mavlink2(mavutil().mavlink_connection(device, **options))
    module = mavutil()
    saved = socket.getdefaulttimeout()
    socket.setdefaulttimeout(connect_timeout_s)
    try:
        conn = module.mavlink_connection(device, **options)
    except TimeoutError:
        raise TimeoutError(f"no answer to the TCP connect within {connect_timeout_s:g} s") from None
    finally:
        socket.setdefaulttimeout(saved)
    return speak_mavlink2(conn)


def _words(enum: str, value: Optional[int]) -> Optional[str]:
    """An enum value in words from pymavlink's names: MAV_RESULT 1 → ``temporarily rejected``."""
    if value is None:
        return None
    entry = mav.enums[enum].get(value)
    if entry is None or entry.name.endswith("_ENUM_END"):
        return f"{enum} {value}"
    return entry.name[len(enum) + 1:].lower().replace("_", " ")


def result_name(result: int) -> str:
    """A COMMAND_ACK result in words (``accepted``, ``denied``, ``temporarily rejected``, ...)."""
    return _words("MAV_RESULT", result)


def landed_state_name(state: Optional[int]) -> Optional[str]:
    """EXTENDED_SYS_STATE.landed_state in words (``on ground``, ``in air``, ``takeoff``, ``landing``);
    None when never reported."""
    return _words("MAV_LANDED_STATE", state)


def message_name(msg_id: int) -> str:
    """LOCAL_POSITION_NED for 32; the number for a message the dialect does not know."""
    return mav.mavlink_map[msg_id].msgname if msg_id in mav.mavlink_map else str(msg_id)
