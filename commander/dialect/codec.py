"""MAVLink 2 framing for one endpoint: pymavlink's codec, datagram-oriented, never raising.

MAVLink over UDP carries whole frames in each datagram, so a datagram that ends inside a
frame is truncated: the partial frame is counted and discarded instead of being glued to
the next datagram (which would corrupt a good frame). Corrupted frames (bad CRC, bad
header), bytes that are not MAVLink, and messages of a dialect we do not know are counted
and dropped; nothing here raises on input.

With a ``signing`` state (``commander.dialect.signing``) every frame sent is signed and
every message received must pass its check (signature, per-stream replay rules, the
messages allowed unsigned); refused ones are counted there by reason and sending system,
and dropped here (``rx_rejected``).

The fast path. pymavlink's parser takes about 20 us of pure Python per frame, most of it
byte-at-a-time buffer handling and generic field shuffling. A datagram made only of
MAVLink 2 frames of the message types in ``FAST_TYPES`` (every common message without
arrays or strings: the telemetry streams, setpoints, commands and their answers) is
decoded here instead: frame by frame, header checked, CRC (with the message's CRC extra)
checked by the same C CRC pymavlink uses (fastcrc), payload unpacked by the message's own
precompiled ``struct.Struct`` and the message object built as pymavlink builds it (same
class, fields, header, buffer, CRC). Anything else in the datagram (a bad CRC or header,
a stray byte, a truncated frame, an unknown or other message type, MAVLink 1) sends the
whole datagram through pymavlink's parser as before, so what is counted and dropped, and
how, does not change. Signed frames take the fast path too; their signature is checked
afterwards as for every frame (``Signing.check``). Unsigned frames are encoded the same
way (``encode``); signed ones by pymavlink.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from operator import attrgetter, itemgetter

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .signing import Signing

__all__ = ["FAST_TYPES", "POSITION_FRAME", "SETPOINT_FRAME", "Codec", "CodecStats",
           "encode_fields", "encode_positions", "frame_crcs", "mavlink", "setpoint_frame",
           "timesync_frame"]

_crc16 = getattr(mavlink, "mcrf4xx", None)
"""fastcrc's CRC-16/MCRF4XX (C), or None without fastcrc: then there is no fast path."""
_HEADER = struct.Struct("<BBBBBBBHB")
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN


class _Fast:
    """One message type's precompiled codec."""

    __slots__ = ("base", "cls", "crc_extra", "extra", "fields", "names", "new", "order",
                 "pack", "size", "unpack")

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.new = cls.__new__
        self.names = cls.fieldnames
        # What the generated constructor puts on every message besides the header, the
        # buffers and the fields (``MAVLink_message.__init__`` and the subclass's own).
        self.base = {"_fieldnames": cls.fieldnames, "_type": cls.msgname, "_signed": False,
                     "_link_id": None, "_instances": None,
                     "_instance_field": cls.instance_field,
                     "_instance_offset": cls.instance_offset}
        self.crc_extra = cls.crc_extra
        self.extra = bytes((cls.crc_extra,))
        self.size = cls.unpacker.size
        self.unpack = cls.unpacker.unpack
        self.pack = cls.unpacker.pack
        n = len(cls.ordered_fieldnames)
        # pack takes the fields in wire order; the constructor in declaration order.
        self.fields = attrgetter(*cls.ordered_fieldnames) if n > 1 else \
            (lambda m, f=cls.ordered_fieldnames[0]: (getattr(m, f),))
        self.order = itemgetter(*cls.orders) if n > 1 else (lambda t: (t[0],))


def _fast_types() -> dict[int, _Fast]:
    out = {}
    for msg_id, cls in mavlink.mavlink_map.items():
        if (sum(cls.lengths) == len(cls.lengths) and "char" not in cls.fieldtypes
                and cls.fieldnames):
            out[msg_id] = _Fast(cls)
    return out


FAST_TYPES: dict[int, _Fast] = _fast_types() if _crc16 is not None else {}
"""Message id -> its fast codec: every common message without arrays or strings."""
_LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_LPN = FAST_TYPES.get(_LPN_ID)
assert _LPN is None or mavlink.MAVLink_local_position_ned_message.ordered_fieldnames == [
    "time_boot_ms", "x", "y", "z", "vx", "vy", "vz"]  # the wire order position_frame gives


SETPOINT_FRAME = np.dtype([
    ("magic", "u1"), ("len", "u1"), ("incompat", "u1"), ("compat", "u1"), ("seq", "u1"),
    ("sysid", "u1"), ("compid", "u1"), ("msgid", "u1", (3,)),
    ("time_boot_ms", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("vx", "<f4"),
    ("vy", "<f4"), ("vz", "<f4"), ("afx", "<f4"), ("afy", "<f4"), ("afz", "<f4"),
    ("yaw", "<f4"), ("yaw_rate", "<f4"), ("type_mask", "<u2"), ("target_system", "u1"),
    ("target_component", "u1"), ("coordinate_frame", "u1"), ("crc", "<u2")])
"""One unsigned MAVLink 2 SET_POSITION_TARGET_LOCAL_NED frame as a numpy record: header,
the payload in wire order (``MAVLink_set_position_target_local_ned_message``), CRC. Its
last payload byte, the frame, is never 0 here (MAV_FRAME_LOCAL_NED), so MAVLink 2 trims
nothing and every frame is 65 bytes."""
_SPT = mavlink.MAVLink_set_position_target_local_ned_message
assert SETPOINT_FRAME.itemsize == 12 + _SPT.unpacker.size
assert [n for n in SETPOINT_FRAME.names[8:-1]] == _SPT.ordered_fieldnames


def _crc_tables(length: int) -> tuple[np.ndarray, int]:
    """CRC-16/MCRF4XX over ``length`` bytes as a sum over GF(2) (it is affine in the
    bytes): ``crc(b) = c0 ^ xor_k T[k, b[k]]``, with ``T[k, v]`` the CRC from 0 of byte v
    followed by ``length - 1 - k`` zero bytes, and ``c0`` the CRC of ``length`` zero bytes
    from the usual 0xFFFF. Checked against the C CRC in the tests."""
    table = np.empty((length, 256), np.uint16)
    for k in range(length):
        tail = bytes(length - 1 - k)
        table[k] = [_crc16(bytes((v,)) + tail, 0) for v in range(256)]
    return table, _crc16(bytes(length))


_CRC_TABLES: dict[int, tuple[np.ndarray, int]] = {}
"""``_crc_tables(length)`` by length (built at first use)."""


def frame_crcs(frames: np.ndarray, crc_extra: int) -> np.ndarray:
    """The MAVLink CRC of every row of ``frames`` (records of one unsigned MAVLink 2 frame
    each, whole: magic, header, payload, CRC field), vectorised: over bytes 1 .. the
    payload's end, then the message's ``crc_extra``. Every row must hold the same
    (untrimmed) payload length."""
    size = frames.dtype.itemsize
    tables = _CRC_TABLES.get(size - 2)
    if tables is None:
        tables = _CRC_TABLES[size - 2] = _crc_tables(size - 2)
    table, c0 = tables
    raw = frames.view(np.uint8).reshape(len(frames), size)
    body = raw[:, 1:size - 1].copy()
    body[:, -1] = crc_extra  # the CRC runs over bytes 1 .. size-3 and then the CRC extra
    k = np.arange(body.shape[1])
    return np.bitwise_xor.reduce(table[k, body], axis=1) ^ np.uint16(c0)


def setpoint_crcs(frames: np.ndarray) -> np.ndarray:
    """The CRC of every frame of ``frames`` (SETPOINT_FRAME records), vectorised."""
    return frame_crcs(frames, _SPT.crc_extra)


POSITION_FRAME = np.dtype([
    ("magic", "u1"), ("len", "u1"), ("incompat", "u1"), ("compat", "u1"), ("seq", "u1"),
    ("sysid", "u1"), ("compid", "u1"), ("msgid", "u1", (3,)),
    ("time_boot_ms", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("vx", "<f4"),
    ("vy", "<f4"), ("vz", "<f4"), ("crc", "<u2")])
"""One unsigned MAVLink 2 LOCAL_POSITION_NED frame with its whole payload (28 bytes,
``MAVLink_local_position_ned_message``'s wire order): 40 bytes."""
_LPN_CLS = mavlink.MAVLink_local_position_ned_message
assert POSITION_FRAME.itemsize == 12 + _LPN_CLS.unpacker.size
assert list(POSITION_FRAME.names[8:-1]) == _LPN_CLS.ordered_fieldnames


def encode_positions(seq: np.ndarray, sysid: np.ndarray, compid: np.ndarray,
                     time_ms: np.ndarray, pos: np.ndarray, vel: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned LOCAL_POSITION_NED frames of many senders in one vectorised pass, row k
    with sequence number ``seq[k]`` from ``sysid[k]``/``compid[k]``: the bytes
    ``Codec.encode`` makes of ``local_position_ned_encode(time_ms[k], *pos[k], *vel[k])``.
    Returns (the POSITION_FRAME records, whether each row is such a frame). A row is not
    when MAVLink 2 would trim its payload (a last field that packs to zero bytes, vz ==
    0.0) or a value does not fit float32 as ``struct`` packs it: encode those one by
    one. The caller checks that nothing is to be signed and advances the sequence
    numbers (one frame per row)."""
    n = len(seq)
    f = np.zeros(n, POSITION_FRAME)
    f["magic"] = 253
    f["len"] = _LPN_CLS.unpacker.size
    f["seq"] = seq
    f["sysid"] = sysid
    f["compid"] = compid
    f["msgid"] = (_LPN_CLS.id & 0xFF, (_LPN_CLS.id >> 8) & 0xFF, _LPN_CLS.id >> 16)
    f["time_boot_ms"] = time_ms
    with np.errstate(over="ignore", invalid="ignore"):
        f["x"], f["y"], f["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
        f["vx"], f["vy"], f["vz"] = vel[:, 0], vel[:, 1], vel[:, 2]
    # struct packs NaN and inf as float32 too, but raises on a finite value beyond its
    # range; MAVLink 2 trims a payload whose last bytes are zero (vz packing to +0.0).
    raw = f.view(np.uint8).reshape(n, POSITION_FRAME.itemsize)
    values = np.concatenate([pos, vel], axis=1)
    fits = ~(np.isfinite(values) & (np.abs(values) > np.finfo(np.float32).max)).any(axis=1)
    ok = fits & (raw[:, 34:38] != 0).any(axis=1)
    f["crc"] = frame_crcs(f, _LPN_CLS.crc_extra)
    return f, ok


_SPT_ID = _SPT.id
_SPT_FAST = FAST_TYPES.get(_SPT_ID)


def setpoint_frame(data: bytes) -> tuple | None:
    """The lean lane of a vehicle's commonest datagram, one unsigned MAVLink 2
    SET_POSITION_TARGET_LOCAL_NED frame: ``(sysid, compid, seq, fields)``, the fields in
    wire order (``MAVLink_set_position_target_local_ned_message.ordered_fieldnames``) as
    ``Codec.decode`` would set them, without building a message object; None for any
    other datagram (several frames, a signed one, MAVLink 1, a bad CRC), and without
    fastcrc. Nothing is counted and no signature is checked: the caller counts the
    datagram as ``decode`` would, and takes this lane only where ``decode`` would check
    no signature."""
    return _one_frame(data, _SPT_ID, _SPT_FAST)


def _one_frame(data: bytes, msg_id: int, fast: _Fast | None) -> tuple | None:
    """``(sysid, compid, seq, fields)`` of a datagram that is exactly one unsigned MAVLink 2
    frame of ``msg_id`` with a good CRC, its payload unpacked by ``fast`` (zero-padded where
    MAVLink 2 trimmed it, extensions beyond it dropped); None for anything else."""
    n = len(data)
    if (fast is None or n < 12 or n - 12 != data[1] or data[0] != 253 or data[2]
            or data[7] != msg_id or data[8] or data[9]):
        return None
    mlen = n - 12
    if _crc16(fast.extra, _crc16(data[1:10 + mlen])) != data[n - 2] | data[n - 1] << 8:
        return None
    payload = data[10:10 + mlen]
    if mlen < fast.size:
        payload += bytes(fast.size - mlen)
    elif mlen > fast.size:
        payload = payload[:fast.size]
    return data[5], data[6], data[4], fast.unpack(payload)


_TIMESYNC_FAST = FAST_TYPES.get(mavlink.MAVLINK_MSG_ID_TIMESYNC)


def timesync_frame(data: bytes) -> tuple | None:
    """``setpoint_frame`` for one unsigned MAVLink 2 TIMESYNC frame: ``(sysid, compid,
    seq, fields)``, the fields in wire order; None for any other datagram."""
    return _one_frame(data, mavlink.MAVLINK_MSG_ID_TIMESYNC, _TIMESYNC_FAST)


def encode_fields(codec: Codec, msg_id: int, fields: tuple) -> bytes | None:
    """The frame ``codec.encode`` makes of an unsigned message of ``FAST_TYPES`` whose
    fields are ``fields`` in wire order, with the codec's next sequence number (advanced,
    and counted, as ``encode`` does), without a message object; None (nothing done)
    where ``encode`` would take another way: a type outside ``FAST_TYPES``, signing
    active, fields that do not pack."""
    fast = FAST_TYPES.get(msg_id)
    sg = codec.signing
    if fast is None or (sg is not None and sg.active):
        return None
    mav = codec._mav
    frame = _unsigned_frame(mav, msg_id, fast, fields)
    if frame is None:
        return None
    buf = frame[0]
    mav.seq = (mav.seq + 1) & 0xFF
    st = codec.stats
    st.tx_messages += 1
    st.tx_bytes += len(buf)
    return buf



def _unsigned_frame(mav: mavlink.MAVLink, msg_id: int, fast: _Fast, fields: tuple
                    ) -> tuple[bytes, bytes, int] | None:
    """(frame, payload, CRC) of an unsigned MAVLink 2 frame of ``fields`` in wire order,
    at ``mav``'s sequence number (not advanced), the payload trimmed as MAVLink 2 trims
    it; None if the fields do not pack."""
    try:
        payload = fast.pack(*fields)
    except (struct.error, TypeError):
        return None
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 trims trailing zeros
        plen -= 1
    payload = payload[:plen]
    head = _HEADER.pack(253, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                        msg_id & 0xFFFF, msg_id >> 16)
    crc = _crc16(fast.extra, _crc16(payload, _crc16(head[1:])))
    return head + payload + bytes((crc & 0xFF, crc >> 8)), payload, crc

@dataclass
class CodecStats:
    """Counters of one endpoint's traffic."""

    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    """Frames with a bad CRC or header, and runs of bytes that are not MAVLink."""
    rx_truncated: int = 0
    """Datagrams that ended inside a frame."""
    rx_unknown: int = 0
    """Well-formed frames of message ids outside the common dialect."""
    rx_rejected: int = 0
    """Good frames refused by the signing check (see ``Signing.rejected`` for why)."""
    tx_messages: int = 0
    tx_bytes: int = 0


class Codec:
    """Encoder/decoder for one MAVLink system/component (sequence numbers are per endpoint)."""

    def __init__(self, system_id: int, component_id: int, *, stream: bool = False,
                 signing: Signing | None = None):
        """``stream=True`` for byte streams (TCP, serial): frames may span reads.
        ``signing``: sign what is sent and check what is received (may be shared by the
        codecs of one endpoint's connections)."""
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._stream = stream
        self.signing = signing
        self._signer: mavlink.MAVLink | None = None
        """pymavlink object that signs; the parser's own never holds the key, so pymavlink
        does not run its receive check (see ``signing``'s docstring for why)."""
        self.rejected: list[tuple[mavlink.MAVLink_message, str]] = []
        """Messages the last ``decode`` refused for their signature, with the reason."""
        self.stats = CodecStats()

    @property
    def system_id(self) -> int:
        return self._mav.srcSystem

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink object, for its ``*_encode`` message constructors."""
        return self._mav

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """One MAVLink 2 frame for ``msg``, with the next sequence number (signed when
        the signing state has a key)."""
        sg = self.signing
        fast = FAST_TYPES.get(msg._header.msgId)
        if fast is not None and (sg is None or not sg.active):
            buf = self._encode_fast(msg, fast)
            if buf is not None:
                self._mav.seq = (self._mav.seq + 1) & 0xFF
                self.stats.tx_messages += 1
                self.stats.tx_bytes += len(buf)
                return buf
        if sg is not None and sg.active:
            if self._signer is None:
                self._signer = mavlink.MAVLink(None, srcSystem=self._mav.srcSystem,
                                               srcComponent=self._mav.srcComponent)
            self._signer.seq = self._mav.seq
            sg.arm_encoder(self._signer)
            buf = msg.pack(self._signer)
        else:
            buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        self.stats.tx_messages += 1
        self.stats.tx_bytes += len(buf)
        return bytes(buf)

    def encode_setpoints(self, time_ms: np.ndarray, target: np.ndarray, compid: np.ndarray,
                         mask: np.ndarray, v: np.ndarray, yaw: np.ndarray) -> bytes:
        """Unsigned SET_POSITION_TARGET_LOCAL_NED frames, one per row, with the next sequence
        numbers, in one buffer of ``SETPOINT_FRAME.itemsize`` bytes per frame: exactly the
        bytes ``encode`` makes of each setpoint (``VehicleLink.set_velocity``'s message),
        in one vectorised pass instead of a message object and a pack per vehicle. The
        caller checks that nothing is to be signed."""
        n = len(time_ms)
        mav = self._mav
        f = np.zeros(n, SETPOINT_FRAME)
        f["magic"] = 253
        f["len"] = _SPT.unpacker.size
        f["seq"] = (mav.seq + np.arange(n)) & 0xFF
        f["sysid"] = mav.srcSystem
        f["compid"] = mav.srcComponent
        f["msgid"] = (_SPT.id & 0xFF, (_SPT.id >> 8) & 0xFF, _SPT.id >> 16)
        f["time_boot_ms"] = time_ms
        f["vx"], f["vy"], f["vz"] = v[:, 0], v[:, 1], v[:, 2]
        f["yaw"] = yaw
        f["type_mask"] = mask
        f["target_system"] = target
        f["target_component"] = compid
        f["coordinate_frame"] = mavlink.MAV_FRAME_LOCAL_NED
        f["crc"] = setpoint_crcs(f)
        mav.seq = (mav.seq + n) & 0xFF
        st = self.stats
        st.tx_messages += n
        st.tx_bytes += n * SETPOINT_FRAME.itemsize
        return f.tobytes()

    def _encode_fast(self, msg: mavlink.MAVLink_message, fast: _Fast) -> bytes | None:
        """What pymavlink's ``pack`` makes of an unsigned frame (and leaves on ``msg``:
        header, payload, buffer, CRC); None if the fields do not pack (pymavlink then
        raises as it always did)."""
        mav = self._mav
        msg_id = msg._header.msgId
        frame = _unsigned_frame(mav, msg_id, fast, fast.fields(msg))
        if frame is None:
            return None
        buf, payload, crc = frame
        msg._header = mavlink.MAVLink_header(msg_id, 0, 0, len(payload), mav.seq,
                                             mav.srcSystem, mav.srcComponent)
        msg._payload = payload
        msg._crc = crc
        msg._msgbuf = bytearray(buf)
        return buf

    def _decode_fast(self, data: bytes) -> list[mavlink.MAVLink_message] | None:
        """The messages of a datagram made only of good MAVLink 2 frames of ``FAST_TYPES``,
        exactly as pymavlink decodes them; None for anything else (pymavlink's turn)."""
        out = []
        n = len(data)
        i = 0
        header = mavlink.MAVLink_header
        while i < n:
            if n - i < 12 or data[i] != 253:
                return None
            mlen = data[i + 1]
            incompat = data[i + 2]
            if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return None
            sig = _SIGNATURE_LEN if incompat else 0
            end_payload = i + 10 + mlen
            end = end_payload + 2 + sig
            if end > n:
                return None
            msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            fast = FAST_TYPES.get(msg_id)
            if fast is None:
                return None
            crc = data[end_payload] | data[end_payload + 1] << 8
            if _crc16(fast.extra, _crc16(data[i + 1:end_payload])) != crc:
                return None
            payload = data[i + 10:end_payload]
            size = fast.size
            if mlen < size:
                payload += bytes(size - mlen)
            elif mlen > size:
                payload = payload[:size]
            # The object pymavlink's constructor would build, without running it.
            m = fast.new(fast.cls)
            d = m.__dict__
            d.update(fast.base)
            msgbuf = bytearray(data[i:end])
            d["_header"] = header(msg_id, incompat, data[i + 3], mlen, data[i + 4],
                                  data[i + 5], data[i + 6])
            d["_payload"] = msgbuf[6:-(2 + sig)]
            d["_msgbuf"] = msgbuf
            d["_crc"] = crc
            d.update(zip(fast.names, fast.order(fast.unpack(payload)), strict=True))
            out.append(m)
            i = end
        return out

    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """All good messages of one datagram; everything else is counted and dropped."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        out: list[mavlink.MAVLink_message] = []
        if self.rejected:
            self.rejected = []
        sg = self.signing
        msgs = None if self._stream or not FAST_TYPES else self._decode_fast(data)
        if msgs is None:
            msgs = self._parse(data)
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                st.rx_bad += 1
            elif name.startswith("UNKNOWN"):
                st.rx_unknown += 1
            elif sg is not None and sg.key is not None and not sg.check(m):
                st.rx_rejected += 1
                self.rejected.append((m, sg.last_reason))
            else:
                out.append(m)
        st.rx_messages += len(out)
        return out

    def position_frame(self, data: bytes) -> tuple | None:
        """The lean lane of the commonest datagram, one unsigned LOCAL_POSITION_NED frame:
        ``(sysid, compid, seq, (time_boot_ms, x, y, z, vx, vy, vz))`` without building a
        message object; None for any other datagram, for a bad CRC, or where ``decode``
        would check a signature. Nothing is counted: a caller that takes the frame this way
        calls ``count_position``, one that does not gives the datagram to ``decode``."""
        if self._stream:
            return None
        sg = self.signing
        if sg is not None and sg.key is not None:
            return None
        return _one_frame(data, _LPN_ID, _LPN)

    def count_position(self, data: bytes) -> None:
        """Count a datagram taken by ``position_frame`` as ``decode`` would have."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        st.rx_messages += 1

    def _parse(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """pymavlink's parser on one datagram (or stream read); a datagram that ends inside
        a frame is counted and the partial frame dropped."""
        st = self.stats
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed headers despite robust mode
            msgs = []
            st.rx_bad += 1
        if not self._stream and self._mav.buf_len() > 0:
            st.rx_truncated += 1
            self._reset_parser()
        return msgs

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink.HEADER_LEN_V1 + 2
