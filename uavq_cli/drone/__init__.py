"""The MAVLink drone: fly a session on ArduPilot Copter (GUIDED) or PX4 (OFFBOARD), and mavsim to test it.

Nothing is imported here: ``uavq status`` reads the room mapping (:mod:`.room`) without pymavlink.
"""
