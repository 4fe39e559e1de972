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
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from .signing import Signing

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

    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """All good messages of one datagram; everything else is counted and dropped."""
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        out: list[mavlink.MAVLink_message] = []
        if self.rejected:
            self.rejected = []
        sg = self.signing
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
            elif sg is not None and sg.key is not None and not sg.check(m):
                st.rx_rejected += 1
                self.rejected.append((m, sg.last_reason))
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
