"""The autopilot's parameters over a :class:`~.link.Link`: read one (PARAM_REQUEST_READ) and set one (PARAM_SET,
read back). PX4 sends its integer parameters bytewise in PARAM_VALUE's float field; ArduPilot as numbers.
"""

from __future__ import annotations

import struct
from typing import Optional

from ..errors import BackendError
from .protocol import mav

_INT_PARAM_TYPES = (mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_UINT16,
                    mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_INT32)


def _param_value(link, name: str) -> Optional[float]:
    """A PARAM_VALUE heard, as a number."""
    if name not in link.tel.params:
        return None
    raw, kind = link.tel.params[name]
    if link.firmware.params_bytewise and kind in _INT_PARAM_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def get_param(link, name: str, wall_s: float = 2.0) -> Optional[float]:
    """The autopilot's value of ``name`` (PARAM_REQUEST_READ, asked twice), None if it never says."""
    link.tel.params.pop(name, None)
    conn = link.conn
    for _ in range(2):
        link.send_raw(conn.mav.param_request_read_send, conn.target_system, conn.target_component, name.encode(), -1)
        if link.wait(lambda: name in link.tel.params, f"parameter {name}", wall_s=wall_s / 2.0, fail=False):
            return _param_value(link, name)
    return None


def set_param(link, name: str, value: float, wall_s: float = 3.0) -> float:
    """PARAM_SET of ``name`` in the type the autopilot reports for it, confirmed by reading it back; the
    value read back. BackendError if the autopilot does not know it or does not take it."""
    if get_param(link, name) is None:
        raise BackendError(f"the autopilot has no parameter {name}")
    kind = link.tel.params[name][1]
    raw = float(value)
    if link.firmware.params_bytewise and kind in _INT_PARAM_TYPES:
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
    conn = link.conn
    link.send_raw(conn.mav.param_set_send, conn.target_system, conn.target_component, name.encode(), raw, kind)
    link.wait(lambda: False, "the parameter's echo", wall_s=0.3, fail=False)
    back = get_param(link, name, wall_s)
    if back is None or abs(back - float(value)) > 1e-6 * max(1.0, abs(float(value))):
        raise BackendError(f"the autopilot did not take {name} = {value:g} (it reads back {back})")
    return back
