"""A ground station watching the flight: every vehicle's MAVLink copied to one more endpoint.

``swarm run`` holds the vehicles' links, so QGroundControl (or MAVProxy) cannot open them
itself. The mirror hands it the vehicles' traffic instead: every datagram the transport
receives is sent on, unchanged, to the mirror's peer (``udpout://127.0.0.1:14550`` for a
QGroundControl on the same machine), so the ground station sees each vehicle with its own
system id, sequence numbers and signatures, as if it were on the vehicles' link itself.
What the commander sends the vehicles is not mirrored: the peer sees the vehicles' side.

The peer's own messages (its heartbeat, parameter and mission requests, commands) are
**dropped and counted** by default: two ground stations commanding one swarm is how
vehicles get lost. With ``read_write`` the messages that name a target system are passed
to that vehicle (0: to every vehicle) on the route the transport last heard it on, raw as
the peer sent them, so the vehicle answers the peer (its COMMAND_ACK carries the peer's
system id and comes back through the mirror); every command passed is reported to
``log`` (the run's events). Messages without a target (the peer's heartbeat) are never
passed: the vehicles' ground-station-loss failsafe must follow the commander alone.

The transport's only part in this is one hook, ``Transport.mirror``, called with every
datagram (or stream read) as received; the mirror owns its own socket.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..dialect.codec import Codec, mavlink
from ..dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from .urls import ConnectionStringError, Endpoint

if TYPE_CHECKING:
    from .transport import Transport

COMMAND_MESSAGES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_COUNT",
    "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "SETUP_SIGNING"})
"""Messages from the peer that change a vehicle's state at once: each one passed is logged
(the others, requests and streams, are only counted)."""


@dataclass
class MirrorStats:
    forwarded: int = 0
    """Datagrams sent on to the peer."""
    forwarded_bytes: int = 0
    unsent: int = 0
    """Datagrams received while no peer was known (a ``udpin`` mirror not yet called)."""
    send_errors: int = 0
    from_peer: int = 0
    """Messages received from the peer."""
    dropped: int = 0
    """Messages from the peer not passed to any vehicle."""
    passed: int = 0
    """Messages from the peer passed to a vehicle."""
    dropped_by_type: Counter = field(default_factory=Counter)
    passed_by_type: Counter = field(default_factory=Counter)


class Mirror:
    """Copies the transport's received datagrams to a ground station; its messages back
    only when ``read_write``."""

    def __init__(self, endpoint: Endpoint, *, read_write: bool = False,
                 log: Callable[..., None] | None = None):
        """``log(text, **fields)``: where a passed command (and the first dropped one) is
        reported."""
        if endpoint.kind not in ("udpin", "udpout", "tcpout", "serial"):
            raise ConnectionStringError(f"mirror {endpoint}: unsupported kind")
        self.endpoint = endpoint
        self.read_write = read_write
        self.log = log
        self.stats = MirrorStats()
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID,
                           stream=endpoint.kind in ("tcpout", "serial"))
        self.transport: Transport | None = None
        self.peers: list[Any] = [(endpoint.host, endpoint.port)] \
            if endpoint.kind == "udpout" else []
        self._send: Callable[[bytes, Any], None] | None = None
        self._close: Callable[[], None] | None = None
        self._told_dropped = False

    # --- life ---------------------------------------------------------------------------

    async def open(self, transport: Transport) -> None:
        """Open the peer's endpoint and tap ``transport``'s received datagrams."""
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        try:
            if ep.kind in ("udpin", "udpout"):
                local = (ep.host, ep.port) if ep.kind == "udpin" else ("0.0.0.0", 0)
                dt, _ = await loop.create_datagram_endpoint(lambda: _MirrorUdp(self),
                                                            local_addr=local)
                self._send, self._close = dt.sendto, dt.close
            else:
                if ep.kind == "tcpout":
                    reader, writer = await asyncio.open_connection(ep.host, ep.port)
                else:
                    try:
                        import serial_asyncio  # type: ignore[import-not-found]
                    except ImportError:
                        raise ConnectionStringError(
                            f"mirror {ep}: serial links need the pyserial-asyncio package "
                            "(pip install pyserial-asyncio)") from None
                    reader, writer = await serial_asyncio.open_serial_connection(
                        url=ep.device, baudrate=ep.port)
                self.peers = [str(ep)]
                task = asyncio.create_task(self._read(reader))
                self._send = lambda data, _peer: writer.write(data)

                def close() -> None:
                    task.cancel()
                    writer.close()

                self._close = close
        except OSError as e:
            raise ConnectionStringError(f"mirror: cannot open {ep}: {e.strerror or e}") from e
        self.transport = transport
        transport.mirror = self.forward

    def close(self) -> None:
        if self.transport is not None and self.transport.mirror == self.forward:
            self.transport.mirror = None
        if self._close is not None:
            self._close()
            self._close = self._send = None

    async def _read(self, reader: asyncio.StreamReader) -> None:
        while data := await reader.read(4096):
            self.from_peer(data, self.peers[0])

    # --- vehicles -> peer ---------------------------------------------------------------

    def forward(self, data: bytes) -> None:
        """One datagram as the transport received it, sent on to every known peer."""
        if self._send is None or not self.peers:
            self.stats.unsent += 1
            return
        for peer in self.peers:
            try:
                self._send(data, peer)
            except OSError:
                self.stats.send_errors += 1
                continue
            self.stats.forwarded += 1
            self.stats.forwarded_bytes += len(data)

    # --- peer -> vehicles ---------------------------------------------------------------

    def from_peer(self, data: bytes, addr: Any) -> None:
        """What the peer sent: dropped (counted), or passed to the vehicles it names."""
        if addr not in self.peers:
            self.peers.append(addr)
        for msg in self.codec.decode(data):
            self.stats.from_peer += 1
            name = msg.get_type()
            target = getattr(msg, "target_system", None)
            sent = self._pass(msg, target) if self.read_write and target is not None else []
            if not sent:
                self.stats.dropped += 1
                self.stats.dropped_by_type[name] += 1
                if name in COMMAND_MESSAGES and not self._told_dropped and self.log:
                    self._told_dropped = True
                    self.log(f"mirror: {_describe(msg)} from the ground station dropped "
                             + ("(read-only mirror; --mirror-rw passes it)"
                                if not self.read_write else "(no such vehicle)"),
                             message=name, target=target)
                continue
            self.stats.passed += 1
            self.stats.passed_by_type[name] += 1
            if name in COMMAND_MESSAGES and self.log:
                self.log(f"mirror: {_describe(msg)} from the ground station passed to "
                         f"vehicle(s) {sent}", message=name, target=target, sysids=sent,
                         src_system=msg.get_srcSystem())

    def _pass(self, msg: mavlink.MAVLink_message, target: int) -> list[int]:
        """Send the peer's frame, raw, to its target vehicle(s); the system ids it went to."""
        if self.transport is None:
            return []
        routes = self.transport.routes
        ids = sorted(routes) if target == 0 else [target] if target in routes else []
        data = bytes(msg.get_msgbuf())
        for s in ids:
            conn, addr = routes[s]
            conn.send(data, addr)
        return ids

    def summary(self) -> dict[str, Any]:
        """For summary.json and the live status."""
        st = self.stats
        return {"endpoint": str(self.endpoint), "read_write": self.read_write,
                "forwarded": st.forwarded, "forwarded_bytes": st.forwarded_bytes,
                "unsent": st.unsent, "send_errors": st.send_errors,
                "from_peer": st.from_peer, "dropped": st.dropped, "passed": st.passed,
                "dropped_by_type": dict(st.dropped_by_type),
                "passed_by_type": dict(st.passed_by_type)}


def _describe(msg: mavlink.MAVLink_message) -> str:
    name = msg.get_type()
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        cmd = mavlink.enums["MAV_CMD"].get(msg.command)
        return f"{name} {cmd.name if cmd is not None else msg.command}"
    return name


class _MirrorUdp(asyncio.DatagramProtocol):
    def __init__(self, mirror: Mirror):
        self.mirror = mirror

    def datagram_received(self, data: bytes, addr) -> None:
        self.mirror.from_peer(data, addr)

    def error_received(self, exc: Exception) -> None:
        # No ground station listening yet (ICMP port unreachable): keep sending.
        self.mirror.stats.send_errors += 1
