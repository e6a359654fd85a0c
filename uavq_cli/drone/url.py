"""The MAVLink connection URLs uavq accepts, in one place (issue 21): ``--connect`` is checked against the
same parse that opens the link, so a URL that passes is opened as written.

Network links are pymavlink's ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT``, ``udpbcast:HOST:PORT``
(broadcast), ``udp:HOST:PORT`` (pymavlink's legacy listen), ``tcp:HOST:PORT`` and ``tcpin:HOST:PORT``; the
scheme may be written in any case and is handed to pymavlink in lower case (pymavlink's own test is
case-sensitive: ``UDPIN:…`` would have opened a serial device). A serial device is ``/dev/ttyACM0``,
``COM3`` or an existing path, with an optional baud after ``:`` or ``,`` (default 115200).

Pure Python: config validation imports it without pymavlink.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from ..errors import InvalidConfig

NETWORK_SCHEMES = ("udpin:", "udpout:", "udpbcast:", "udp:", "tcpin:", "tcp:")
DEFAULT_BAUD = 115200


@dataclass(frozen=True)
class MavlinkUrl:
    """A parsed ``--connect``: ``device`` as pymavlink's ``mavlink_connection`` takes it, ``baud`` (serial
    only; pymavlink ignores it for network links), ``network`` whether it is a UDP or TCP link."""

    device: str
    baud: int
    network: bool


def parse_mavlink_url(url: str) -> MavlinkUrl:
    """``url`` parsed, else InvalidConfig in one line saying what is wrong: a mistyped URL is a usage error,
    not a serial-port failure."""
    text = url.strip()
    for scheme in NETWORK_SCHEMES:
        if text.lower().startswith(scheme):
            host, _, port = text[len(scheme):].rpartition(":")
            if host and port.isdigit() and 0 < int(port) < 65536:  # pymavlink's own split
                return MavlinkUrl(scheme + text[len(scheme):], DEFAULT_BAUD, True)
            if host and port.isdigit():
                raise InvalidConfig(f"--connect {url!r}: port {int(port)} is out of range 1–65535")
            raise InvalidConfig(f"--connect {url!r}: not a MAVLink URL: {scheme} needs HOST:PORT, "
                                f"e.g. {scheme}127.0.0.1:14550")
    match = re.fullmatch(r"(.+?)(?:[:,](\d+))?", text)
    device, baud = match.group(1), match.group(2)
    if device.startswith("/dev/") or re.fullmatch(r"(?i)com\d+", device) or (device.startswith("/") and
                                                                             os.path.exists(device)):
        return MavlinkUrl(device, int(baud) if baud else DEFAULT_BAUD, False)
    raise InvalidConfig(f"--connect {url!r}: not a MAVLink URL (udpin:0.0.0.0:14550, udpout:HOST:PORT, "
                        f"tcp:HOST:PORT, or a serial device such as /dev/ttyACM0:57600 or COM3)")


def check_vehicle_links(urls: list, system_ids: list, gcs_system_id: int = 255, mocap: bool = False) -> None:
    """Each vehicle's URL (None: not given) and autopilot system id (None: the first autopilot heard), in
    order, else InvalidConfig in one line. Several vehicles may share one URL (a mavlink-router, one radio)
    only when each has its own ``--sysid``, and only on a TCP link: every vehicle's link opens its own
    connection to the router's TCP server and takes the frames of its system only. A UDP port cannot be
    bound twice (``udpin``), and a UDP server endpoint answers one client at a time; a serial device opens
    once. Indoors (``mocap``) a shared link is refused: VISION_POSITION_ESTIMATE and ODOMETRY carry no
    target system, so every autopilot behind the router would fuse every vehicle's pose."""
    for i, sid in enumerate(system_ids):
        if sid is None:
            continue
        if not 1 <= sid <= 255:
            raise InvalidConfig(f"--sysid {sid}: a MAVLink system id is 1 to 255")
        if sid == gcs_system_id:
            raise InvalidConfig(f"--sysid {sid}: that is uavq's own system id (the ground station's); give the "
                                f"autopilot's")
    by_url: dict = {}
    for v, url in enumerate(urls):
        if url is not None:
            by_url.setdefault(parse_mavlink_url(url).device, []).append(v)
    for device, vehicles in by_url.items():
        if len(vehicles) < 2:
            continue
        ids = [system_ids[v] if v < len(system_ids) else None for v in vehicles]
        numbers = " and ".join(str(v + 1) for v in vehicles)
        url = urls[vehicles[0]]
        if None in ids:
            raise InvalidConfig(f"--connect {url} is given for vehicles {numbers}: give each vehicle its own link, "
                                f"or, behind one router, each vehicle's --sysid")
        twice = next((s for i, s in enumerate(ids) if s in ids[:i]), None)
        if twice is not None:
            raise InvalidConfig(f"--sysid {twice} is given twice for vehicles on {url}: the vehicles on one link "
                                f"are told apart by their system ids, one each")
        if mocap:
            raise InvalidConfig(f"--connect {url} for vehicles {numbers} with --mocap: a pose "
                                f"(VISION_POSITION_ESTIMATE, ODOMETRY) has no target system, so every autopilot on "
                                f"that link would fuse every vehicle's; indoors give each vehicle its own link")
        if not device.startswith("tcp:"):
            raise InvalidConfig(f"--connect {url} for vehicles {numbers}: only a TCP link (tcp:HOST:PORT, e.g. a "
                                f"mavlink-router TCP server) can be opened once per vehicle; give each vehicle its "
                                f"own link or the router's TCP port")
