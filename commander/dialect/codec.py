"""MAVLink 2 framing for one endpoint: pymavlink's codec, datagram-oriented, never raising.

MAVLink over UDP carries whole frames in each datagram, so a datagram that ends inside a
frame is truncated: the partial frame is counted and discarded instead of being glued to
the next datagram (which would corrupt a good frame). Corrupted frames (bad CRC, bad
header), bytes that are not MAVLink, and messages of a dialect we do not know are counted
and dropped; nothing here raises on input.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["Codec", "CodecStats", "mavlink"]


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
    tx_messages: int = 0
    tx_bytes: int = 0


class Codec:
    """Encoder/decoder for one MAVLink system/component (sequence numbers are per endpoint)."""

    def __init__(self, system_id: int, component_id: int, *, stream: bool = False):
        """``stream=True`` for byte streams (TCP, serial): frames may span reads."""
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._stream = stream
        self.stats = CodecStats()

    @property
    def system_id(self) -> int:
        return self._mav.srcSystem

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink object, for its ``*_encode`` message constructors."""
        return self._mav

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """One MAVLink 2 frame for ``msg``, with the next sequence number."""
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        self.stats.tx_messages += 1
        self.stats.tx_bytes += len(buf)
        return bytes(buf)

    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """All good messages of one datagram; everything else is counted and dropped."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        out: list[mavlink.MAVLink_message] = []
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed headers despite robust mode
            msgs = []
            st.rx_bad += 1
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                st.rx_bad += 1
            elif name.startswith("UNKNOWN"):
                st.rx_unknown += 1
            else:
                out.append(m)
        if not self._stream and self._mav.buf_len() > 0:
            st.rx_truncated += 1
            self._reset_parser()
        st.rx_messages += len(out)
        return out

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink.HEADER_LEN_V1 + 2
