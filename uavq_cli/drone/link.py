"""The link to one autopilot: connection, message pump, GCS heartbeat, commands, streams, waits.

:class:`Link` opens a pymavlink connection speaking MAVLink 2 (:mod:`.protocol`), waits for the
autopilot's HEARTBEAT (which says the firmware, :mod:`.firmware`), asks for the streams uavq needs and
watches that they keep coming (:mod:`.streams`), decodes everything into :attr:`Link.tel`
(:mod:`.telemetry`), sends COMMAND_LONG under the MAVLink command protocol (resent with its confirmation
counted while no COMMAND_ACK comes, and judged by the vehicle's state as well as by the ACK:
:meth:`Link.command`), and is the one place velocity setpoints leave uavq (:meth:`Link.send_setpoint_ned`).

Threads: the caller's thread does all receiving. One small daemon thread (the *keeper*) sends the GCS
heartbeat at 1 Hz of vehicle time and, while :attr:`Link.streaming`, fills any gap of 1.5 control periods
in the setpoint stream (for example while the training loop commits a step) with :attr:`Link.hover`, the
hover the flight sequence wants (in a ``--move trajectory`` move, with that move's latest full setpoint,
:attr:`Link.track`): PX4 leaves OFFBOARD without a steady stream. While the caller waits
(:meth:`Link.wait`) the same hold answers each position sample.

Every wait has a deadline; every receive a no-traffic watchdog (:class:`LinkLost` after
``link_timeout_s`` of silence, or when the other end closes the link).
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Optional

from ..backend import Progress
from ..config import MavlinkConfig
from ..errors import BackendError
from .firmware import Firmware, firmware_for_autopilot
from .protocol import POS_VEL_ACC_MASK, VELOCITY_ONLY_MASK, CommandRefused, mav, open_connection, result_name
from .px4_events import event_of_frame
from .setpoints import Hover, NedSetpoint
from .streams import Streams
from .telemetry import Telemetry, TelemetryDecoder
from .url import parse_mavlink_url

PROGRESS_EVERY_S = 5.0
# a command is sent up to this many times (confirmation 0, 1, ...) within its timeout while no COMMAND_ACK
# comes: at 30 % loss each way a send and its ACK both arrive half the time, so 8 sends miss 1 in 200
COMMAND_SENDS = 8

class LinkLost(Exception):
    """The link went silent, was closed by the vehicle, or the vehicle rebooted under uavq."""


class Rebooted(LinkLost):
    """The autopilot rebooted (its clock went back) when no reboot was expected: under uavq that is a lost
    vehicle (the message says so); on the ground, :attr:`on_ground` is the line to say."""

    def __init__(self, what: str):
        super().__init__(f"{what} with the vehicle under uavq")
        self.what = what
        self.on_ground = f"{what} during the preflight; check it, then run the command again"


def parse_connect(url: str) -> tuple[str, int]:
    """A connect URL → (pymavlink device, baud), by :func:`.url.parse_mavlink_url` (which checked it)."""
    parsed = parse_mavlink_url(url)
    return parsed.device, parsed.baud


class Link:
    """One MAVLink connection to one autopilot. ``url`` is a pymavlink URL (``tcp:HOST:PORT``,
    ``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``, ``/dev/ttyACM0:57600``); ``position_rate_hz`` the
    LOCAL_POSITION_NED rate to ask for. Nothing is opened until :meth:`open`.

    What flows in is data, never a call back: the flight sequence sets :attr:`hover` (a
    :class:`~.setpoints.Hover`: what to send while waiting or on a gap), :attr:`expect_reboot` (a reboot now
    is waited out, with its streams asked for again; otherwise it raises :class:`Rebooted`) and
    :attr:`on_info` (progress lines)."""

    def __init__(self, url: str, cfg: MavlinkConfig, position_rate_hz: float):
        self.url, self.cfg, self.position_rate_hz = url, cfg, position_rate_hz
        self.conn = None
        self.tel = Telemetry()
        self.decoder = TelemetryDecoder(self.tel, cfg.gcs_system_id)
        self.firmware: Optional[Firmware] = None
        self.on_info: Callable[[str], None] = lambda text: None
        self.hover: Optional[Hover] = None
        #: the full setpoint of the profiled move being flown (``--move trajectory``), which fills a gap in the
        #: stream instead of the hover; None outside such a move
        self.track: Optional[NedSetpoint] = None
        self.expect_reboot = False
        self.streaming = False  # setpoints are ours to send (the vehicle is in GUIDED/OFFBOARD under uavq)
        #: set from another thread (a team's Ctrl-C): the next receive raises KeyboardInterrupt once, as SIGINT
        #: does on the training thread
        self.interrupt = threading.Event()
        self._send_lock = threading.Lock()
        self._keeper: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._last_setpoint_wall = 0.0
        self._eof = False
        self.streams = Streams(self)  # what uavq asks the autopilot to send, and the watch that it does

    @property
    def system_id(self) -> Optional[int]:
        """The autopilot's MAVLink system id (once found)."""
        return None if self.conn is None else self.conn.target_system

    # ------------------------------------------------------------------ opening and closing
    def open(self) -> None:
        """Connect, start the keeper, find the autopilot and ask for its streams (once; then a no-op)."""
        if self.conn is not None:
            return
        device, baud = parse_connect(self.url)
        try:
            # a TCP connect is part of the wait for the autopilot's first word: bounded by the same timeout
            conn = open_connection(device, connect_timeout_s=self.cfg.heartbeat_timeout_s, baud=baud,
                                   source_system=self.cfg.gcs_system_id,
                                   source_component=mav.MAV_COMP_ID_MISSIONPLANNER, autoreconnect=False, retries=1)
        except (OSError, ValueError) as exc:  # pyserial's SerialException is an OSError
            raise BackendError(f"cannot open MAVLink link {self.url}: {exc}") from None
        except ImportError as exc:
            raise BackendError(f"cannot open MAVLink link {self.url}: {exc} (serial links need pyserial: "
                               f"pip install pyserial)") from None
        # pymavlink's TCP client prints and spins on EOF without autoreconnect: note it and stop instead
        conn.handle_eof = conn.handle_disconnect = self._on_eof
        self.conn = conn
        self._stop.clear()
        self._keeper = threading.Thread(target=self._keep, name="uavq-mavlink-keeper", daemon=True)
        self._keeper.start()
        self._wait_heartbeat()
        self.streams.request()
        self._request_version()
        self.on_info(f"connected to {self.firmware.name} {self.tel.version or '(version unknown)'} at {self.url} "
                     f"(system {self.conn.target_system}), {self.firmware.mode_name(self.tel.custom_mode)}, "
                     f"{'armed' if self.tel.armed else 'disarmed'}")

    def go_silent(self) -> None:
        """Stop every setpoint and the GCS heartbeat: should the link come back, the autopilot's own GCS
        failsafe stays in charge."""
        self.streaming = False
        self._stop.set()

    def close(self) -> None:
        """Stop the keeper and release the connection. Safe to call more than once."""
        self.streaming = False
        self._stop.set()
        if self._keeper is not None:
            self._keeper.join(timeout=2.0)
        if self.conn is None:
            return
        try:
            self.conn.close()
        except OSError:
            pass
        self.conn = None

    def _on_eof(self) -> None:
        self._eof = True

    def _wait_heartbeat(self) -> None:
        """The autopilot's first HEARTBEAT, which makes it the link's target; with ``cfg.system_id`` (a router
        or one radio carrying several vehicles) only that system's. The error at the deadline names the
        autopilots heard, so a wrong ``--sysid`` shows at once."""
        wanted = self.cfg.system_id
        which = "" if wanted is None else f" of system {wanted}"
        self.on_info(f"waiting for a heartbeat{which} on {self.url}, {self.cfg.heartbeat_timeout_s:g} s")
        heard: set[int] = set()
        deadline = time.monotonic() + self.cfg.heartbeat_timeout_s
        while time.monotonic() < deadline:
            msg = self._recv(0.1)
            if msg is None or msg.get_type() != "HEARTBEAT":
                if self._eof:
                    raise BackendError(f"the MAVLink link {self.url} was closed by the other end")
                continue
            if msg.type == mav.MAV_TYPE_GCS or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                continue
            if wanted is not None and msg.get_srcSystem() != wanted:
                heard.add(msg.get_srcSystem())
                continue
            self.firmware = firmware_for_autopilot(msg.autopilot)
            if self.firmware is None:
                raise BackendError(f"the autopilot at {self.url} is neither ArduPilot nor PX4 "
                                   f"(MAV_AUTOPILOT {msg.autopilot}); uavq flies only those two")
            self.conn.target_system, self.conn.target_component = msg.get_srcSystem(), msg.get_srcComponent()
            self.decoder.autopilot_component = msg.get_srcComponent()
            self.decoder.decode(msg, time.monotonic())
            return
        if heard:
            ids = ", ".join(str(i) for i in sorted(heard))
            raise BackendError(f"no HEARTBEAT from system {wanted} on {self.url} within "
                               f"{self.cfg.heartbeat_timeout_s:g} s; the autopilots heard there are "
                               f"system{'s' if len(heard) > 1 else ''} {ids} (--sysid)")
        raise BackendError(f"no autopilot HEARTBEAT{which} from {self.url} within {self.cfg.heartbeat_timeout_s:g} s")

    def _request_version(self) -> None:
        self.command_nowait(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        self.wait(lambda: self.tel.version is not None, "AUTOPILOT_VERSION", wall_s=1.5, fail=False)

    # ------------------------------------------------------------------ receiving
    def _recv(self, timeout_s: float):
        """The next message from anyone, or None after ``timeout_s``."""
        try:
            msg = self.conn.recv_msg()
            if msg is None:
                self.conn.select(timeout_s)
                msg = self.conn.recv_msg()
        except OSError:
            self._eof = True
            return None
        if msg is not None and msg.get_type() in ("BAD_DATA", "UNKNOWN_410"):
            msg = event_of_frame(msg.data)  # PX4's EVENT: pymavlink has no message 410 (drone/px4_events.py)
        return msg

    def pump(self, timeout_s: float = 0.05) -> Optional[str]:
        """Receive and decode what the autopilot sends within ``timeout_s``; return the last message type.
        Raises LinkLost when nothing has come from the vehicle for ``link_timeout_s`` (wall time), and
        KeyboardInterrupt once after :attr:`interrupt` was set."""
        if self.interrupt.is_set():
            self.interrupt.clear()
            raise KeyboardInterrupt
        msg = self._recv(timeout_s)
        kind = None
        while msg is not None:
            if msg.get_srcSystem() == self.conn.target_system:
                kind = msg.get_type()
                text = self.decoder.decode(msg, time.monotonic())
                if text is not None:
                    self.on_info(f"autopilot: {text}")
            elif getattr(msg, "target_system", 0) in (0, self.conn.target_system):
                # another ground station, through a router: who else sets this port's rates (what it addresses
                # to another vehicle behind the same router does not touch this one's)
                self.decoder.decode_other(msg)
            msg = self._recv(0.0)
        now = time.monotonic()
        if self._eof:
            raise LinkLost(f"the MAVLink link {self.url} was closed by the vehicle")
        if now - self.tel.rx_wall > self.cfg.link_timeout_s:
            raise LinkLost(f"no telemetry from {self.url} for {self.cfg.link_timeout_s:g} s")
        if self.decoder.reboot is not None:
            before, after = self.decoder.reboot
            self.decoder.reboot = None
            what = f"the autopilot rebooted (its clock went back from {before:.1f} s to {after:.1f} s)"
            if self.tel.armed:
                raise Rebooted(what)
            self.streams.request()  # a rebooted autopilot has forgotten every stream interval
            if not self.expect_reboot:
                raise Rebooted(what)
            self.on_info(f"{what}: asked for its streams again; waiting for its position estimate")
        if self.streams.due(now):
            self.streams.watch(now)
        self.streams.keep(now)
        return kind

    def wait(self, done: Callable[[], bool], what: str, wall_s: Optional[float] = None,
             vehicle_s: Optional[float] = None, fail: bool = True, progress: Optional[Callable[[], str]] = None,
             check: Optional[Callable[[], None]] = None) -> bool:
        """Pump until ``done()``; give up after ``wall_s`` of wall time or ``vehicle_s`` of vehicle time
        (a vehicle-time wait also ends after the same wall time plus the link timeout: vehicle clocks
        never run slower than the wall). ``check()`` may raise to abort. While streaming, each position
        sample is answered with the hover (:meth:`send_hold`). Returns False at the deadline unless ``fail`` (then
        BackendError, naming ``what`` and the autopilot's latest STATUSTEXT)."""
        start_wall = time.monotonic()
        start_vehicle = self.tel.t_boot_s
        limit_wall = wall_s if wall_s is not None else vehicle_s + self.cfg.link_timeout_s + 2.0
        next_progress = start_wall + PROGRESS_EVERY_S
        seq = self.tel.position_seq
        while not done():
            self.pump(0.05)
            if self.streaming and self.tel.position_seq != seq:
                seq = self.tel.position_seq
                self.send_hold()  # while we wait, the stream rides on the position stream: hold
            if check is not None:
                check()
            now = time.monotonic()
            over_vehicle = (vehicle_s is not None and start_vehicle is not None and self.tel.t_boot_s is not None
                            and self.tel.t_boot_s - start_vehicle > vehicle_s)
            if now - start_wall > limit_wall or over_vehicle:
                if not fail:
                    return False
                limit = f"{vehicle_s:g} s of vehicle time" if vehicle_s is not None else f"{wall_s:g} s"
                said = f" (autopilot: {self.tel.texts[-1]})" if self.tel.texts else ""
                raise BackendError(f"timed out after {limit} waiting for {what}{said}")
            if progress is not None and now >= next_progress:
                next_progress = now + PROGRESS_EVERY_S
                self.on_info(Progress(f"still waiting for {what} ({now - start_wall:.0f} s): {progress()}"))
        return True

    # ------------------------------------------------------------------ sending
    def send_raw(self, fn: Callable, *args) -> None:
        """Send one message (a pymavlink ``*_send`` and its arguments) under the link's send lock: for the
        threads that send besides the flight sequence (the mocap bridge)."""
        self._send(fn, *args)

    def _send(self, fn: Callable, *args) -> None:
        with self._send_lock:
            try:
                fn(*args)
            except OSError:
                self._eof = True

    def command_nowait(self, command: int, *params: float, confirmation: int = 0) -> None:
        """COMMAND_LONG to the autopilot, up to seven params (the rest 0). The first send (``confirmation``
        0) forgets the command's last ACK; a resend keeps it (the first send's ACK may still come)."""
        p = (list(params) + [0.0] * 7)[:7]
        if confirmation == 0:
            self.tel.acks.pop(command, None)
        self._send(self.conn.mav.command_long_send, self.conn.target_system, self.conn.target_component,
                   command, confirmation, *p)

    def command(self, command: int, what: str, *params: float, done: Optional[Callable[[], bool]] = None,
                timeout_s: Optional[float] = None) -> None:
        """COMMAND_LONG under the MAVLink command protocol (mavlink.io "Command Protocol"): sent, and while
        no COMMAND_ACK comes (the command or its ACK lost: they look alike from here) sent again every
        ``timeout_s / COMMAND_SENDS`` (``command_timeout_s`` by default) with its ``confirmation`` counted
        1, 2, ...; MAV_RESULT_IN_PROGRESS waits for the final ACK without a resend.

        The autopilot may have executed a send whose ACK was lost, so the outcome is judged by the vehicle's
        state as well: ``done()`` (e.g. the HEARTBEAT in the mode asked for) ends the wait as an acceptance
        with every ACK lost, and a refusal of a *resend* counts as an acceptance when ``done()`` comes within
        the time left (ArduCopter answers a takeoff resent while the first one climbs with FAILED). Any other
        refusal is a CommandRefused that quotes the autopilot; no answer and no ``done()`` a BackendError."""
        limit_s = self.cfg.command_timeout_s if timeout_s is None else timeout_s
        every_s = limit_s / COMMAND_SENDS
        texts_before = len(self.tel.texts)
        state_says = (lambda: False) if done is None else done
        result = lambda: self.tel.acks.get(command)  # noqa: E731
        answered = lambda: result() is not None and result() != mav.MAV_RESULT_IN_PROGRESS  # noqa: E731
        start = time.monotonic()
        left_s = lambda: max(0.0, limit_s - (time.monotonic() - start))  # noqa: E731
        confirmation = 0
        while True:
            self.command_nowait(command, *params, confirmation=confirmation)
            self.wait(lambda: answered() or state_says(), what, wall_s=min(every_s, left_s()), fail=False)
            if state_says() or answered():
                break
            if result() == mav.MAV_RESULT_IN_PROGRESS:  # running: no resend, the final ACK is coming
                self.wait(lambda: answered() or state_says(), what, wall_s=left_s(), fail=False)
                break
            if left_s() <= 0.0:
                break
            confirmation += 1
        if state_says():
            return  # the vehicle did it, whatever became of the ACKs (or a resend's refusal)
        if not answered():
            said = f" (autopilot: {self.tel.texts[-1]})" if self.tel.texts else ""
            raise BackendError(f"timed out after {limit_s:g} s and {confirmation + 1} sends waiting for the autopilot's "
                               f"answer to {what}{said}")
        if result() != mav.MAV_RESULT_ACCEPTED and confirmation and done is not None:
            # a resend refused: the first send may be the one that worked; give the vehicle the time left
            if self.wait(state_says, what, wall_s=max(left_s(), every_s), fail=False):
                return
        if result() != mav.MAV_RESULT_ACCEPTED:
            code = result()
            self.pump(0.1)  # the STATUSTEXT explaining a refusal usually follows the ACK
            said = "; ".join(self.tel.texts[texts_before:])
            raise CommandRefused(f"{what} refused by the autopilot ({result_name(code)})"
                                 + (f": {said}" if said else ""), code)

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE, confirmed by a HEARTBEAT in that mode (not only by the ACK): a HEARTBEAT in
        that mode is an acceptance whatever became of the ACK; an accepted change whose HEARTBEAT does not
        come is asked for once more."""
        fw = self.firmware
        if fw.mode_is(self.tel.custom_mode, custom_mode):
            return
        name = fw.mode_name(custom_mode)
        self.tel.heartbeat_wall = 0.0
        confirmed = lambda: self.tel.heartbeat_wall > 0.0 and fw.mode_is(self.tel.custom_mode, custom_mode)  # noqa: E731
        for attempt in range(2):
            self.command(mav.MAV_CMD_DO_SET_MODE, f"the mode change to {name}", mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                         *fw.set_mode_params(custom_mode), done=confirmed)
            if self.wait(confirmed, f"a HEARTBEAT confirming {name}", wall_s=self.cfg.command_timeout_s,
                         fail=attempt == 1):
                return

    def in_mode(self, custom_mode: int) -> bool:
        return self.firmware.mode_is(self.tel.custom_mode, custom_mode)

    def send_hold(self) -> None:
        """The hover (:attr:`hover`) from the latest position; nothing before the flight sequence sets one.
        A position hold (``--move trajectory``) goes out as a full setpoint."""
        hover = self.hover
        if hover is None:
            return
        full = hover.full_setpoint()
        if full is not None:
            self.send_setpoint_pva_ned(full)
        else:
            self.send_setpoint_ned(*hover.setpoint(self.tel.ned_m))

    def send_setpoint_ned(self, vn_mps: float, ve_mps: float, vd_mps: float) -> None:
        """The one place velocity setpoints leave uavq: LOCAL_NED, velocity only, all three axes. The
        autopilot flies its velocity *estimate* at the setpoint, so the estimate's measured offset from
        the position's motion is added: the vehicle then moves at the commanded rate over the ground."""
        self._send_target(VELOCITY_ONLY_MASK, (0.0, 0.0, 0.0), (vn_mps, ve_mps, vd_mps), (0.0, 0.0, 0.0))

    def send_setpoint_pva_ned(self, setpoint: NedSetpoint) -> None:
        """The sibling of :meth:`send_setpoint_ned` for ``--move trajectory``: one full setpoint, LOCAL_NED
        position + velocity + acceleration (yaw and yaw rate ignored, as for velocity), all three axes of
        each. The velocity feed-forward gets the same estimate correction as a velocity setpoint; the
        position is the autopilot's to close its loop on. Any gap is filled with the hover as before."""
        self._send_target(POS_VEL_ACC_MASK, *setpoint)

    def _send_target(self, mask: int, pos_ned_m, vel_ned_mps, acc_ned_mps2) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with ``mask``, stamped with the vehicle's clock, the velocity
        corrected by the estimate's measured bias (both setpoint kinds above)."""
        (n, e, d), (vn, ve, vd), (an, ae, ad) = pos_ned_m, vel_ned_mps, acc_ned_mps2
        t_ms = int((self.tel.t_boot_s or 0.0) * 1000) & 0xFFFFFFFF
        bn, be, bd = self.tel.vel_bias_ned_mps
        self._last_setpoint_wall = time.monotonic()
        self._send(self.conn.mav.set_position_target_local_ned_send, t_ms, self.conn.target_system,
                   self.conn.target_component, mav.MAV_FRAME_LOCAL_NED, mask,
                   n, e, d, vn + bn, ve + be, vd + bd, an, ae, ad, 0.0, 0.0)

    def _keep(self) -> None:
        """The keeper thread: GCS heartbeat at 1 Hz of vehicle time; hold setpoints to fill gaps."""
        last_hb = 0.0
        while not self._stop.is_set():
            ratio = self.tel.clock_ratio
            gap_s = min(0.2, max(0.002, 1.5 / (self.position_rate_hz * ratio)))
            # streaming: look twice a gap; otherwise only the heartbeat is due (checked every 50 ms, so a
            # stream that starts is watched at once): an idle link must not wake its process 250 times a second
            self._stop.wait(gap_s / 2.0 if self.streaming else 0.05)
            now = time.monotonic()
            try:
                if now - last_hb >= min(1.0, 1.0 / ratio):
                    last_hb = now
                    self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                               mav.MAV_STATE_ACTIVE)
                if self.streaming and now - self._last_setpoint_wall > gap_s:
                    track = self.track
                    if track is not None:  # in a profiled move: its latest setpoint again, never a jump to the hover
                        self.send_setpoint_pva_ned(track)
                    else:
                        self.send_hold()
            except Exception:  # the keeper must outlive any glitch; the main loop sees a dead link itself
                pass
