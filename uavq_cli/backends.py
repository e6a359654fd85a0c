"""Choosing a backend. The MAVLink backend (and pymavlink) is imported only when it is asked for."""

from __future__ import annotations

from typing import Optional

from .backend import Backend
from .config import SessionConfig, check_mavlink_url
from .errors import InvalidConfig

BACKENDS = ("sim", "mavlink")


def make_backend(cfg: SessionConfig, backend: Optional[str] = None, connect: Optional[str] = None,
                 sim_speed: Optional[float] = None) -> Backend:
    """The session's backend, or ``backend``/``connect`` given on the command line instead.
    ``sim_speed`` paces the simulator at that many times real time (ignored by a real vehicle)."""
    kind = backend or cfg.backend
    if kind not in BACKENDS:
        raise InvalidConfig(f"--backend {kind!r}: choose one of {', '.join(BACKENDS)}")
    if kind == "sim":
        from .sim import SimBackend

        return SimBackend(cfg.sim, cfg.controller, cfg.grid.cell_size_m, cfg.learning.seed, speed=sim_speed,
                          grid=cfg.grid.to_grid())
    if sim_speed is not None:
        raise InvalidConfig("--sim-speed paces the simulator; a real vehicle flies at its own speed")
    url = connect or cfg.mavlink.connect
    if not url:
        raise InvalidConfig("the mavlink backend needs --connect URL (e.g. udpin:0.0.0.0:14550 or tcp:127.0.0.1:5760)")
    check_mavlink_url(url)
    try:
        from .mavlink import MavlinkBackend
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise InvalidConfig(f"the mavlink backend is unavailable: {exc}") from None
    return MavlinkBackend(cfg, url)
