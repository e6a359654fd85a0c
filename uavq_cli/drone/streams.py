"""The telemetry streams uavq asks an autopilot for, and the watch that they keep coming.

:class:`Streams` asks with SET_MESSAGE_INTERVAL for every stream uavq needs (LOCAL_POSITION_NED at the
control rate, the estimator's report, SYS_STATUS, BATTERY_STATUS, EXTENDED_SYS_STATE, SYSTEM_TIME), asks again
for any that stopped or never came (a lost request on a lossy radio; an autopilot that rebooted and forgot
them), and falls back to REQUEST_DATA_STREAM for an older ArduPilot that refuses the interval. It sends
through its :class:`~.link.Link` (whose pump calls :meth:`Streams.watch` when :meth:`Streams.due`).
"""

from __future__ import annotations

import time

from .protocol import mav, message_name

STREAM_RATES_HZ = {mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0, mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
                   mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                   mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}  # its time_boot_ms going back = a reboot
ESTIMATOR_RATE_HZ = 2.0
STREAM_WATCH_EVERY_S = 1.0  # how often the streams are checked for ones that stopped (wall)
STREAM_REASK_S = 2.0        # a stream missing this long (and at least 3 of its periods) is asked for again
LEGACY_STREAMS_AFTER_S = 2.0  # no position this long after asking: ask the classic way too (ArduPilot)


class Streams:
    """The streams of one link (see the module docstring)."""

    def __init__(self, link):
        self.link = link
        self.asked_at, self.legacy_sent = 0.0, False
        self.rates: dict[int, float] = {}        # the streams asked for, Hz
        self.reasked: dict[int, float] = {}      # message id → wall time last asked for
        self.watched_at = 0.0

    def request(self) -> None:
        """Ask for every stream uavq needs (again, after a reboot: an autopilot forgets them)."""
        link = self.link
        now = time.monotonic()
        self.asked_at, self.legacy_sent = now, False
        rates = dict(STREAM_RATES_HZ)
        rates[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = link.position_rate_hz
        rates[link.firmware.estimator_msg_id] = ESTIMATOR_RATE_HZ
        self.rates = rates
        for msg_id, hz in rates.items():
            link.command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            self.reasked[msg_id] = now

    def once_a_second(self, msg_id: int) -> None:
        """One more stream at 1 Hz, not watched (GPS_RAW_INT: a mocap lab has none)."""
        self.link.command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6)

    def due(self, now: float) -> bool:
        return bool(self.rates) and now - self.watched_at >= STREAM_WATCH_EVERY_S

    def watch(self, now: float) -> None:
        """Ask again for any stream that stopped or never came. A stream that had been arriving and stopped
        gets all of them asked for again, and is said; one that never came (LOCAL_POSITION_NED before the EKF
        has an origin) is asked for again quietly."""
        link, rx = self.link, self.link.tel.rx_by_id
        self.watched_at = now
        stale = [msg_id for msg_id, hz in self.rates.items()
                 if now - max(rx.get(msg_id, 0.0), self.reasked.get(msg_id, 0.0)) > max(STREAM_REASK_S, 3.0 / hz)]
        stopped = [msg_id for msg_id in stale if msg_id in rx]
        for msg_id in (self.rates if stopped else stale):
            link.command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / self.rates[msg_id])
            self.reasked[msg_id] = now
        if stopped:
            link.on_info(f"{', '.join(message_name(i) for i in stopped)} stopped arriving: asked for every "
                         f"stream again")

    def legacy(self) -> None:
        """Older ArduPilot refuses or ignores SET_MESSAGE_INTERVAL: ask the classic way (REQUEST_DATA_STREAM)
        once, as soon as it says so, or after 2 s without a position (a ``check`` for :meth:`Link.wait`)."""
        link, tel = self.link, self.link.tel
        if not link.firmware.legacy_streams or self.legacy_sent or tel.ned_m is not None:
            return
        refused = tel.acks.get(mav.MAV_CMD_SET_MESSAGE_INTERVAL) in (
            mav.MAV_RESULT_UNSUPPORTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED)
        if refused or time.monotonic() - self.asked_at > LEGACY_STREAMS_AFTER_S:
            self.legacy_sent = True
            conn = link.conn
            for stream in (mav.MAV_DATA_STREAM_POSITION, mav.MAV_DATA_STREAM_EXTENDED_STATUS):
                link.send_raw(conn.mav.request_data_stream_send, conn.target_system, conn.target_component, stream,
                              int(link.position_rate_hz), 1)
