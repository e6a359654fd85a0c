"""A MAVLink 2 vehicle simulator for testing the MAVLink backend without hardware.

``python -m uavq_cli.drone.mavsim --listen tcp:127.0.0.1:0 --firmware ardupilot --speedup 20`` starts a
simulated multicopter that speaks real MAVLink 2 bytes over TCP or UDP on 127.0.0.1 only. It prints
one line, ``mavsim listening on tcp:127.0.0.1:PORT``, then runs until SIGTERM/SIGINT. Connect with
``tcp:127.0.0.1:PORT`` or, for ``udp:``, ``udpout:127.0.0.1:PORT`` (the simulator answers whoever
wrote to it last, like an autopilot's UDP port). ``--send-to udp:127.0.0.1:PORT`` instead pushes to a
GCS listening with ``udpin:127.0.0.1:PORT``, as a telemetry radio or MAVLink router does.
``--listen serial`` opens a pseudo-terminal and prints ``mavsim listening on serial:/dev/pts/N``: connect
with ``/dev/pts/N:57600`` (a serial device through pyserial; the baud is accepted and has no effect).

What it implements, as ArduCopter or PX4 would (``--firmware``; one :class:`VehicleRules` class per
firmware, whose mode numbers, names and packing are the backend's own, from :mod:`uavq_cli.drone.firmware`):

- HEARTBEAT (1 Hz vehicle time) with the firmware's ``autopilot`` id and its custom-mode encoding
  (ArduCopter: GUIDED 4 / LOITER 5 / LAND 9 / BRAKE 17; PX4: ``main << 16 | sub << 24``, OFFBOARD 6,
  AUTO.TAKEOFF/LOITER/LAND 4.2/4.3/4.6; OFFBOARD only after 1 s of setpoints); MAV_CMD_DO_SET_MODE,
  arm/disarm, NAV_TAKEOFF, NAV_LAND, each answered with COMMAND_ACK; refusals explain themselves in
  STATUSTEXT.
- Only HEARTBEAT, STATUSTEXT and COMMAND_ACK until asked: LOCAL_POSITION_NED, SYS_STATUS,
  BATTERY_STATUS, EXTENDED_SYS_STATE and the estimator's health (EKF_STATUS_REPORT on ArduPilot,
  ESTIMATOR_STATUS on PX4) follow MAV_CMD_SET_MESSAGE_INTERVAL (vehicle time), or, with
  ``--legacy-streams``, only REQUEST_DATA_STREAM; AUTOPILOT_VERSION answers MAV_CMD_REQUEST_MESSAGE.
- Velocity setpoints (SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, velocity-only mask) move the vehicle:
  horizontally with :class:`uavq_cli.sim.KinematicSim` (north as its x, east as its y), vertically with
  a first-order lag. ArduCopter ignores them outside GUIDED, aborts a takeoff on one, and stops after
  3 s (vehicle time) without one; PX4 enters OFFBOARD only while they stream and, 1 s without one, its
  offboard-loss failsafe says "Failsafe activated" and descends to land in POSCTL (as PX4 SITL does without
  RC). A NAV_TAKEOFF while one is under way is FAILED (ArduCopter SITL answers a resent takeoff so).
- LAND descends and disarms 2 s after touchdown. Without a GCS heartbeat for ``--gcs-timeout-s`` while
  armed, the GCS failsafe lands (the indoor setting docs/drone.md recommends).
- ``--speedup``: the vehicle clock (``time_boot_ms`` and every vehicle timeout) runs that many times
  faster than the wall clock.
- Faults, timed in vehicle seconds since arming: ``--drop-link-after-s`` (radio goes silent),
  ``--die-after-s`` (the process SIGKILLs itself: a vehicle gone mid-move, its socket closed by the kernel),
  ``--battery-low-after-s`` (charge falls to ``--battery-low-pct``), ``--pilot-takeover-after-s`` (the
  mode switch goes to LOITER/POSCTL), ``--position-lost-after-s`` (LOCAL_POSITION_NED stops while the
  heartbeat goes on), ``--drift-after-s`` with
  ``--drift-mps`` (a wind pushing the vehicle east, out of the fence), ``--refuse-arm TEXT``,
  ``--refuse-mode``, ``--refuse-takeoff``; ``--position-delay-s`` withholds the position estimate
  (the EKF origin) for a while after boot; ``--ekf-bad-after-s`` (the EKF drops to constant-position
  mode while LOCAL_POSITION_NED goes on), ``--ekf-bad`` (so from boot), ``--no-ekf-report``;
  ``--reboot-at-s`` (a reboot at that vehicle time since boot: silent for a moment, then disarmed, a clock
  from 0, every stream interval forgotten), ``--ignore-first-intervals`` (each first stream request is
  acknowledged and lost).
- The GPS, EKF origin and home (:mod:`.gps`): GPS_RAW_INT (a 3D fix at ``--home``, or "no GPS" while
  the driver probes, ``--gps-probe-s``, or for good without one), GPS_GLOBAL_ORIGIN / HOME_POSITION (the
  first origin wins: SET_GPS_GLOBAL_ORIGIN or the first fix), MAV_CMD_DO_SET_HOME (COMMAND_INT), and the
  GPS parameters on PARAM_REQUEST_READ / PARAM_SET (``--param GPS1_TYPE=0``: a vehicle without GPS).
- ``--sysid N`` (default 1): its MAVLink system id. As ArduPilot's and PX4's routing do, a message
  addressed to another system (``target_system`` neither N nor 0) is not executed; each kind is logged
  once as a ``not_for_me`` event and counted in the ``exit`` line (several vehicles behind one router).
- ``--events FILE``: one JSON line per event (mode change, arm, takeoff, setpoint timeout, land,
  disarm, faults, and an ``exit`` line with the final state) for tests to check what was commanded.
"""

from .options import Options, build_parser
from .rules import RULES, ArduCopterRules, PX4Rules, VehicleRules
from .server import Server, main, open_pty_link, parse_address
from .vehicle import Vehicle

__all__ = ["RULES", "ArduCopterRules", "Options", "PX4Rules", "Server", "Vehicle", "VehicleRules", "build_parser",
           "main", "open_pty_link", "parse_address"]
