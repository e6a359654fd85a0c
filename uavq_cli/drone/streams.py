"""The telemetry streams uavq asks an autopilot for, and the watch that they keep coming.

:class:`Streams` asks with SET_MESSAGE_INTERVAL for every stream uavq needs (LOCAL_POSITION_NED at the
control rate, the estimator's report, SYS_STATUS, BATTERY_STATUS, EXTENDED_SYS_STATE, SYSTEM_TIME), asks again
for any that stopped or never came (a lost request on a lossy radio; an autopilot that rebooted and forgot
them), and falls back to REQUEST_DATA_STREAM for an older ArduPilot that refuses the interval. It sends
through its :class:`~.link.Link` (whose pump calls :meth:`Streams.watch` when :meth:`Streams.due`, and
:meth:`Streams.keep` on every pump).

Rates belong to the autopilot's port, not to a client: another ground station on the same port (MAVProxy's
``--streamrate 4`` re-sends REQUEST_DATA_STREAM(ALL, 4 Hz) every 15 s; a GCS may ask SET_MESSAGE_INTERVAL)
lowers LOCAL_POSITION_NED for uavq too, the last request winning. :meth:`Streams.keep` notices the control
stream falling under what uavq asked for, asks again at once, and says in one line, once, who keeps doing it
(the other ground stations seen on the link, :attr:`~.telemetry.Telemetry.others`); below
:data:`MIN_POSITION_RATE_HZ` the moves hold (:meth:`Streams.position_too_slow`, :mod:`.moves`).
"""

from __future__ import annotations

import time
from typing import Optional

from .protocol import mav, message_name

STREAM_RATES_HZ = {mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0, mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
                   mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                   mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}  # its time_boot_ms going back = a reboot
ESTIMATOR_RATE_HZ = 2.0
STREAM_WATCH_EVERY_S = 1.0  # how often the streams are checked for ones that stopped (wall)
STREAM_REASK_S = 2.0        # a stream missing this long (and at least 3 of its periods) is asked for again
LEGACY_STREAMS_AFTER_S = 2.0  # no position this long after asking: ask the classic way too (ArduPilot)
# the documented minimum control rate (docs/drone.md): a move is not flown on a slower LOCAL_POSITION_NED
MIN_POSITION_RATE_HZ = 10.0
RATE_LOW_FRACTION = 0.75  # LOCAL_POSITION_NED under this share of the asked rate has been lowered by someone
RATE_REASK_S = 0.25       # a lowered stream is asked for again at most this often (vehicle time)
OVERRIDES_SAID_AFTER = 2  # this many lowerings within OVERRIDE_WINDOW_S: say who keeps overriding, once
OVERRIDE_WINDOW_S = 120.0


class Streams:
    """The streams of one link (see the module docstring)."""

    def __init__(self, link):
        self.link = link
        self.asked_at, self.legacy_sent = 0.0, False
        self.rates: dict[int, float] = {}        # the streams asked for, Hz
        self.reasked: dict[int, float] = {}      # message id → wall time last asked for
        self.watched_at = 0.0
        self.interval_seen_at = 0.0              # wall time of the last MESSAGE_INTERVAL answer looked at
        self.lowered_at: list[float] = []        # wall times it was found set lower (within OVERRIDE_WINDOW_S)
        self.set_hz: set[float] = set()         # the lower rates the autopilot said it was set to, Hz
        self.said_who: Optional[frozenset] = None  # the ground stations the override line named
        self.overrides = 0                       # every time it was found set lower, over the link's life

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

    def position_too_slow(self) -> bool:
        """LOCAL_POSITION_NED arrives slower than the documented minimum (vehicle time): hold, fly no move."""
        rate = self.link.tel.position_rate_hz
        return rate is not None and rate < MIN_POSITION_RATE_HZ

    def keep(self, now: float) -> None:
        """Keep the control stream at the rate asked for (called on every pump). Once LOCAL_POSITION_NED falls
        under :data:`RATE_LOW_FRACTION` of it, ask what the autopilot has it set to (MAV_CMD_GET_MESSAGE_INTERVAL:
        a slower interval is another ground station's doing; a few lost packets are not) and ask for it again
        (SET_MESSAGE_INTERVAL, and the classic request too if this autopilot needed it), at most every
        :data:`RATE_REASK_S`. Once it has been set lower :data:`OVERRIDES_SAID_AFTER` times, say who does it."""
        msg_id = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        asked_hz = self.rates.get(msg_id)
        if asked_hz is None:
            return
        tel = self.link.tel
        answer = tel.intervals_us.get(msg_id)
        if answer is not None and answer[1] > self.interval_seen_at:
            self.interval_seen_at = answer[1]
            interval_us = answer[0]
            set_hz = 0.0 if interval_us <= 0 else 1e6 / interval_us
            if set_hz < RATE_LOW_FRACTION * asked_hz:  # set lower than uavq asked: someone else did it
                self.overrides += 1
                self.set_hz.add(round(set_hz, 1))
                self.lowered_at = [t for t in self.lowered_at if now - t <= OVERRIDE_WINDOW_S] + [now]
                if len(self.lowered_at) >= OVERRIDES_SAID_AFTER:
                    self._say_who(asked_hz)
        rate = tel.position_rate_hz
        if rate is None:
            return
        # the next sample overdue while the rest of the telemetry still comes counts at once (at 1 Hz uavq would
        # otherwise hear of it a second later); a link silent as a whole (a reboot, a lost radio) is not a rate
        overdue = (tel.rx_wall > tel.position_wall
                   and (now - tel.position_wall) * tel.clock_ratio > 3.0 / asked_hz)
        if rate >= RATE_LOW_FRACTION * asked_hz and not overdue:
            return
        if now - self.reasked.get(msg_id, 0.0) >= RATE_REASK_S / tel.clock_ratio:  # a SITL's clock runs faster
            self.reasked[msg_id] = now
            link = self.link
            link.command_nowait(mav.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)  # answered before the next: as set now
            link.command_nowait(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / asked_hz)
            if self.legacy_sent:
                conn = link.conn
                link.send_raw(conn.mav.request_data_stream_send, conn.target_system, conn.target_component,
                              mav.MAV_DATA_STREAM_POSITION, int(asked_hz), 1)

    def _say_who(self, asked_hz: float) -> None:
        others = self.link.tel.others
        if self.said_who is not None and self.said_who >= frozenset(others):
            return  # said already, and nobody new
        self.said_who = frozenset(others)
        if others:
            who = "; ".join(f"system {s} component {c} ({', '.join(hows)})" for (s, c), hows in others.items())
            who = f"seen on this link: {who} (a router in between asks unseen: MAVProxy every 15 s unless run " \
                  f"with --streamrate -1)"
        else:
            who = ("none seen on this link (a router such as MAVProxy forwards the vehicle's messages, not "
                   "another client's; MAVProxy itself asks every 15 s unless run with --streamrate -1)")
        self.link.on_info(
            f"another ground station keeps overriding uavq's rates: the autopilot had LOCAL_POSITION_NED set to "
            f"{' or '.join(f'{hz:g} Hz' for hz in sorted(self.set_hz, reverse=True))}, not the {asked_hz:g} Hz "
            f"uavq asks for, {len(self.lowered_at)} times in "
            f"{OVERRIDE_WINDOW_S:.0f} s; uavq asks again each time and holds its moves under "
            f"{MIN_POSITION_RATE_HZ:g} Hz. Who: {who}. Let uavq own the rates (docs/drone.md, \"Beside other "
            f"ground stations\")")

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
