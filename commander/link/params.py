"""PX4 parameters on the wire, sans I/O: the PARAM_REQUEST_READ the station sends and the
PARAM_VALUE it takes.

PX4 sends every parameter as PARAM_VALUE's float ``param_value``: a REAL32 as itself, an
integer *bytewise* (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: the integer's
little-endian bytes are the float's four bytes), as ``sitl.autopilot.param_to_wire`` does.
"""

from __future__ import annotations

import math
import struct

from ..dialect.codec import mavlink

PARAM_ID_LEN = 16
"""PARAM_VALUE / PARAM_REQUEST_READ ``param_id``: up to 16 characters, NUL padded."""

_BYTEWISE = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}
"""Integer types that fit the float's four bytes, and how to read them from those bytes.
The 64-bit types and REAL64 do not fit; a PARAM_VALUE claiming one says nothing."""


def param_name(param_id: str | bytes) -> str | None:
    """The parameter's name, or None when ``param_id`` is not one (empty, too long, not
    printable ASCII)."""
    if isinstance(param_id, bytes):
        try:
            param_id = param_id.decode("ascii")
        except UnicodeDecodeError:
            return None
    if not isinstance(param_id, str):
        return None
    name = param_id.rstrip("\x00")
    if not name or len(name) > PARAM_ID_LEN or not (name.isascii() and name.isprintable()):
        return None
    return name


def value_from_wire(value: float, ptype: int) -> float | None:
    """The parameter's value from PARAM_VALUE's ``param_value`` and ``param_type``; None
    for a type that does not fit the float or a REAL32 that is not finite."""
    if not isinstance(value, (int, float)):
        return None
    if ptype == mavlink.MAV_PARAM_TYPE_REAL32:
        value = float(value)
        return value if math.isfinite(value) else None
    fmt = _BYTEWISE.get(ptype)
    if fmt is None:
        return None
    try:
        raw = struct.pack("<f", value)
    except (OverflowError, struct.error):
        return None
    return float(struct.unpack_from(fmt, raw)[0])


def decode_param_value(msg: mavlink.MAVLink_message) -> tuple[str, float] | None:
    """(name, value) of a PARAM_VALUE, or None when it is malformed."""
    name = param_name(getattr(msg, "param_id", b""))
    if name is None:
        return None
    value = value_from_wire(getattr(msg, "param_value", math.nan),
                            getattr(msg, "param_type", -1))
    return None if value is None else (name, value)


def encode_param_id(name: str) -> bytes:
    """``param_id`` for a request: the name as ASCII (the codec pads it with NULs)."""
    raw = name.encode("ascii")
    if not raw or len(raw) > PARAM_ID_LEN:
        raise ValueError(f"parameter name {name!r}: 1 to {PARAM_ID_LEN} ASCII characters")
    return raw
