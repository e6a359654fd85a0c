"""A read-only attribute view of a stored config.json, for commands that must start fast.

Importing pydantic and building the config models costs more than ``uavq status`` may spend on start-up,
so read-only commands read config.json through this view when its SHA-256 matches the one recorded when
the session was created and validated. Anything else (a writable open, a hand-edited file) validates it
with :class:`uavq_cli.config.SessionConfig`, the one model that checks options and files alike.
"""

from __future__ import annotations

import hashlib

SCHEMA_VERSION = 1


class ConfigView:
    """``view.grid.width`` etc. over a nested dict; lists of pairs come back as tuples."""

    __slots__ = ("_data",)

    def __init__(self, data: dict):
        object.__setattr__(self, "_data", data)

    def __getattr__(self, name: str):
        try:
            value = self._data[name]
        except KeyError:
            raise AttributeError(name) from None
        if isinstance(value, dict):
            return ConfigView(value)
        if isinstance(value, list):
            return tuple(tuple(v) if isinstance(v, list) else v for v in value)
        return value

    def model_dump(self, mode: str = "json") -> dict:
        return self._data


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# Defaults that CLI option declarations need at import time, kept here (no pydantic) so that registering
# commands costs nothing; uavq_cli.config's Field defaults use these same constants.
# The paper gives no epsilon. 0.5 is the value whose median convergence episode over many seeds matches
# the paper's 39 simulated episodes; docs/epsilon.md has the sweep that chose it.
DEFAULT_EPSILON = 0.5
PAPER_KP, PAPER_KI, PAPER_KD = 0.8, 0.0, 0.9
PAPER_RADIUS_M = 0.3
DEFAULT_TAU_S = 1.5
