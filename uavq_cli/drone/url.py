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
