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
to that vehicle (0: to every vehicle shown) on the route the transport last heard it on,
raw as the peer sent them, so the vehicle answers the peer (its COMMAND_ACK carries the
peer's system id and comes back through the mirror); every command passed is reported to
``log`` (the run's events). Messages without a target (the peer's heartbeat) are never
passed: the vehicles' ground-station-loss failsafe must follow the commander alone.

**Several MAVLink networks** (a fleet of more than 254 vehicles, ``commander.link.ids``).
Every network numbers its vehicles from system id 1, and a ground station knows a vehicle
by its system id alone: QGroundControl takes two vehicles with one id on two links for one
vehicle heard twice. So the peer is given one network of its own (``mirror_plan``):

- **a fleet of up to 254 vehicles on several networks is renumbered**: the peer sees the
  vehicle at place ``i`` of the fleet (network 0's vehicles first, then network 1's, ...,
  each in system-id order; the mission's order) as system id ``i + 1``. Network 0's
  vehicles keep their ids; on network 1 of a 3 + 3 fleet system 1 is shown as 4. Those
  frames are rewritten: the header's system id, the CRC, and no signature (it would no
  longer match; on signed links a vehicle's frame is shown only if its signature, checked
  here without replay state, is good). What the peer sends system 4 is re-addressed to
  system 1 of network 1 (``target_system`` and CRC, re-encoded unsigned): on signed links
  that would be refused by the vehicle, so it is refused here instead, with a reason in the
  log. Frames from systems outside the fleet are not shown. The mapping is logged when the
  mirror opens and kept in its summary (``shown_as``). What a vehicle says of its own id
  inside a message (its ``MAV_SYS_ID`` parameter) stays its id on its own network.
- **a larger fleet shows only network 0** (with a warning naming the networks left out),
  its frames as they are; no single ground station can tell more than 254 vehicles apart.
  ``networks=[k]`` shows network ``k`` instead (as on its own link), ``networks=[...]``
  several networks renumbered as above if they hold at most 254 vehicles.

The transport's part in this is one hook, ``Transport.mirror``, called with every datagram
(or stream read) as received; on several networks the mirror taps each connection instead,
to know the network a datagram came from (``Transport.mirror`` does not say). The mirror
owns its own socket. The framing, renumbering and mapping are pure functions here
(``frames_in``, ``renumbered``, ``readdressed``, ``mirror_plan``).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..dialect.codec import Codec, mavlink
from ..dialect.constants import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from .ids import NETWORK_STRIDE, split_vehicle_id, vehicle_id, vehicle_list, vehicle_name
from .urls import ConnectionStringError, Endpoint

if TYPE_CHECKING:
    from .transport import Transport

COMMAND_MESSAGES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_COUNT",
    "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "SETUP_SIGNING"})
"""Messages from the peer that change a vehicle's state at once: each one passed is logged
(the others, requests and streams, are only counted)."""

MAX_SHOWN = 254
"""System ids one ground station tells apart (1..254; 255 is a ground station's)."""

_V1 = mavlink.PROTOCOL_MARKER_V1
_V2 = mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_CRC = struct.Struct("<H")


# --- the mapping --------------------------------------------------------------------------

@dataclass(frozen=True)
class MirrorPlan:
    """Which networks the peer is shown, and as which system ids."""

    networks: tuple[int, ...]
    """The networks shown, ascending."""
    renumbered: bool
    """False: one network, its frames as they are (the peer's system id t is system t of
    that network). True: ``shown`` gives each vehicle's system id in the mirror."""
    shown: dict[int, int] = field(default_factory=dict)
    """Vehicle id -> system id the peer sees (every fleet vehicle shown; when not
    renumbered, its own system id)."""
    left_out: tuple[int, ...] = ()
    """Networks of the links the peer is not shown."""
    _vehicle_of: dict[int, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_vehicle_of", {s: v for v, s in self.shown.items()})

    def shows(self, vid: int) -> bool:
        """Whether the peer sees vehicle ``vid``."""
        if self.renumbered:
            return vid in self.shown
        return vid // NETWORK_STRIDE == self.networks[0]

    def vehicle(self, sysid: int) -> int | None:
        """The vehicle id behind the peer's system id ``sysid`` (None: none)."""
        if self.renumbered:
            return self._vehicle_of.get(sysid)
        return vehicle_id(self.networks[0], sysid) if 1 <= sysid <= MAX_SHOWN else None

    def runs(self) -> list[dict[str, Any]]:
        """The mapping in runs of consecutive system ids: ``{"network", "sysids": [a, b],
        "shown_as": [c, d]}`` (for logs and summaries: a few lines, not one per vehicle)."""
        out: list[dict[str, Any]] = []
        for vid, shown in sorted(self.shown.items()):
            net, sysid = split_vehicle_id(vid)
            last = out[-1] if out else None
            if (last is not None and last["network"] == net and last["sysids"][1] + 1 == sysid
                    and last["shown_as"][1] + 1 == shown):
                last["sysids"][1], last["shown_as"][1] = sysid, shown
            else:
                out.append({"network": net, "sysids": [sysid, sysid],
                            "shown_as": [shown, shown]})
        return out

    def describe(self) -> str:
        """The mapping in words, e.g. ``network 0: 1..3 as 1..3; network 1: 1..3 as 4..6``."""
        def span(a: int, b: int) -> str:
            return str(a) if a == b else f"{a}..{b}"

        return "; ".join(f"network {r['network']}: system {span(*r['sysids'])} as "
                         f"{span(*r['shown_as'])}" for r in self.runs())


def mirror_plan(link_networks: Iterable[int], vehicles: Iterable[int] | None = None,
                networks: Sequence[int] | None = None) -> MirrorPlan:
    """What the peer is shown (see the module's notes). ``link_networks``: the networks of
    the transport's connections; ``vehicles``: the fleet's vehicle ids (needed when several
    networks are shown); ``networks``: the networks to show (None: every one if the fleet
    holds at most 254 vehicles, else network 0). ValueError naming the value when the plan
    cannot be made."""
    links = sorted(set(link_networks)) or [0]
    fleet = sorted(set(vehicles)) if vehicles is not None else None
    if networks is None:
        if len(links) == 1 or (fleet is not None and len(fleet) > MAX_SHOWN):
            chosen = [links[0]]
        elif fleet is None:
            raise ValueError(f"mirror: the links are {len(links)} MAVLink networks, whose "
                             "system ids repeat; the fleet's vehicle ids are needed to give "
                             "the ground station one system id per vehicle")
        else:
            chosen = links
    else:
        chosen = []
        for k in networks:
            if isinstance(k, bool) or not isinstance(k, int) or k not in links:
                raise ValueError(f"mirror networks: {k!r} is not a network of the links "
                                 f"({', '.join(map(str, links))})")
            if k in chosen:
                raise ValueError(f"mirror networks: network {k} given twice")
            chosen.append(k)
        if not chosen:
            raise ValueError("mirror networks: none given")
        chosen.sort()
    left_out = tuple(k for k in links if k not in chosen)
    if len(chosen) == 1:
        shown = {v: v % NETWORK_STRIDE for v in fleet or () if v // NETWORK_STRIDE == chosen[0]}
        return MirrorPlan(tuple(chosen), False, shown, left_out)
    if fleet is None:
        raise ValueError(f"mirror networks: showing networks {chosen} as one needs the "
                         "fleet's vehicle ids")
    mirrored = [v for v in fleet if v // NETWORK_STRIDE in chosen]
    if len(mirrored) > MAX_SHOWN:
        raise ValueError(f"mirror networks: networks {chosen} hold {len(mirrored)} vehicles, "
                         f"more than the {MAX_SHOWN} system ids one ground station tells "
                         "apart; show fewer networks")
    return MirrorPlan(tuple(chosen), True, {v: i + 1 for i, v in enumerate(mirrored)},
                      left_out)


# --- framing, without sockets -------------------------------------------------------------

def _crc_extra(msgid: int) -> int | None:
    cls = mavlink.mavlink_map.get(msgid)
    return None if cls is None else cls.crc_extra


_EXTRA = [bytes((k,)) for k in range(256)]
_crc16 = getattr(mavlink, "mcrf4xx", None)
"""fastcrc's CRC-16/MCRF4XX in C, as the codec uses it; None without fastcrc."""


def _crc(head: bytes | bytearray | memoryview, extra: int) -> int:
    """The MAVLink CRC of a frame's header and payload (``head``, magic included)."""
    if _crc16 is not None:
        return _crc16(_EXTRA[extra], _crc16(head[1:]))
    crc = mavlink.x25crc(bytes(head[1:]))
    crc.accumulate(_EXTRA[extra])
    return crc.crc


def frames_in(buf: bytes) -> tuple[list[tuple[bytes, int]], int, int]:
    """The whole, intact frames of ``buf`` with their message ids; how many stretches were
    dropped (bytes that are not MAVLink, a bad CRC, a message outside the dialect); and
    where an unfinished last frame begins (``len(buf)`` if none: for a byte stream, the
    rest to keep; for a datagram, a truncated frame)."""
    out: list[tuple[bytes, int]] = []
    dropped = 0
    i, n = 0, len(buf)
    view = memoryview(buf)
    junk = False
    while i < n:
        b = buf[i]
        if b == _V2:
            if n - i < 10:
                break
            head = 10 + buf[i + 1]
            size = head + 2 + (_SIGNATURE if buf[i + 2] & _SIGNED else 0)
            msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
        elif b == _V1:
            if n - i < 6:
                break
            head = 6 + buf[i + 1]
            size = head + 2
            msgid = buf[i + 5]
        else:
            if not junk:
                dropped += 1
            junk = True
            i += 1
            continue
        if i + size > n:
            break
        extra = _crc_extra(msgid)
        if extra is None:  # not ours to re-check: the whole frame goes
            dropped += 1
            junk = False
            i += size
            continue
        if _CRC.unpack_from(buf, i + head)[0] != _crc(view[i:i + head], extra):
            if not junk:
                dropped += 1
            junk = True
            i += 1
            continue
        junk = False
        out.append((bytes(buf[i:i + size]), msgid))
        i += size
    return out, dropped, i


def frame_sysid(frame: bytes) -> int:
    return frame[5] if frame[0] == _V2 else frame[3]


def renumbered(frame: bytes, sysid: int) -> bytes:
    """An intact frame (``frames_in``) with the sender's system id ``sysid``: new CRC, and
    no signature (it covers the header, so it would no longer match)."""
    if frame[0] == _V2:
        head = bytearray(frame[:10 + frame[1]])
        head[2] &= ~_SIGNED & 0xFF
        head[5] = sysid
        msgid = head[7] | head[8] << 8 | head[9] << 16
    else:
        head = bytearray(frame[:6 + frame[1]])
        head[3] = sysid
        msgid = head[5]
    extra = _crc_extra(msgid)
    assert extra is not None, "renumbered: only frames frames_in passed"
    return bytes(head) + _CRC.pack(_crc(head, extra))


def signature_good(frame: bytes, key: bytes) -> bool:
    """Whether ``frame`` carries a signature made with ``key`` (its timestamp unjudged:
    replays are the transport's to refuse, and the mirror keeps no stream state)."""
    if len(frame) < 12 + _SIGNATURE or frame[0] != _V2 or not frame[2] & _SIGNED:
        return False
    return hmac.compare_digest(hashlib.sha256(key + frame[:-6]).digest()[:6], frame[-6:])


def readdressed(msg: mavlink.MAVLink_message, target_system: int) -> bytes:
    """The peer's message re-encoded for ``target_system``: its sender, component and
    sequence number kept, unsigned, MAVLink 1 if it came so."""
    v1 = msg.get_msgbuf()[0] == _V1
    enc = mavlink.MAVLink(None, srcSystem=msg.get_srcSystem(),
                          srcComponent=msg.get_srcComponent())
    enc.seq = msg.get_seq()
    msg.target_system = target_system
    return bytes(msg.pack(enc, force_mavlink1=v1))


# --- the mirror -----------------------------------------------------------------------------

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
    not_mirrored: int = 0
    """Datagrams from a network the peer is not shown."""
    renumbered: int = 0
    """Vehicles' frames sent to the peer under another system id."""
    not_shown: int = 0
    """Frames of systems outside the fleet on a renumbered network."""
    bad_frames: int = 0
    """Stretches of a renumbered network's datagrams that were not intact frames."""
    unsigned: int = 0
    """Vehicles' frames on signed links whose signature was missing or wrong (renumbered
    networks: not shown)."""
    readdressed: int = 0
    """The peer's messages passed to a vehicle under its own network's system id."""
    refused: int = 0
    """The peer's messages not passed because re-addressing them would void the
    signature the links require."""


class Mirror:
    """Copies the transport's received datagrams to a ground station; its messages back
    only when ``read_write``."""

    def __init__(self, endpoint: Endpoint, *, read_write: bool = False,
                 log: Callable[..., None] | None = None,
                 networks: Sequence[int] | None = None,
                 vehicles: Sequence[int] | None = None):
        """``log(text, **fields)``: where a passed command (and the first dropped one) is
        reported, and the mapping on several networks; ``networks``: the networks to show
        (None: as ``mirror_plan`` chooses); ``vehicles``: the fleet's vehicle ids (None: the
        ones the transport's station expects)."""
        if endpoint.kind not in ("udpin", "udpout", "tcpout", "serial"):
            raise ConnectionStringError(f"mirror {endpoint}: unsupported kind")
        self.endpoint = endpoint
        self.read_write = read_write
        self.log = log
        self.requested = list(networks) if networks is not None else None
        self.vehicles = list(vehicles) if vehicles is not None else None
        self.stats = MirrorStats()
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID,
                           stream=endpoint.kind in ("tcpout", "serial"))
        self.transport: Transport | None = None
        self.plan = MirrorPlan((0,), False)
        """What the peer is shown (``mirror_plan``), set by ``open``; before: network 0 as
        it is."""
        self.peers: list[Any] = [(endpoint.host, endpoint.port)] \
            if endpoint.kind == "udpout" else []
        self._send: Callable[[bytes, Any], None] | None = None
        self._close: Callable[[], None] | None = None
        self._told_dropped = False
        self._told_refused = False
        self._shown_runs: list[dict[str, Any]] = []
        self._rest: dict[int, bytes] = {}
        """A byte stream's unfinished frame, by connection (renumbered networks)."""

    # --- life ---------------------------------------------------------------------------

    def _make_plan(self, transport: Transport) -> MirrorPlan:
        links = list(getattr(transport, "networks", None) or [0])
        vehicles = self.vehicles
        if vehicles is None:
            expected = getattr(getattr(transport, "station", None), "expected", None)
            vehicles = sorted(expected) if expected else None
        try:
            return mirror_plan(links, vehicles, self.requested)
        except ValueError as e:
            raise ConnectionStringError(f"{e}") from None

    async def open(self, transport: Transport) -> None:
        """Open the peer's endpoint and tap ``transport``'s received datagrams."""
        plan = self._make_plan(transport)  # refused before a socket is opened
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
        self.plan = plan
        self._shown_runs = plan.runs() if plan.renumbered else []
        self.transport = transport
        links = set(getattr(transport, "networks", None) or [0])
        transport.mirror = self.forward
        self._tell_plan(links)

    def _tell_plan(self, links: set[int]) -> None:
        plan = self.plan
        if self.log is None or len(links) == 1:
            return
        fields = {"networks": list(plan.networks), "left_out": list(plan.left_out),
                  "shown_as": plan.runs()}
        if plan.renumbered:
            self.log(f"mirror: {len(links)} MAVLink networks shown to the ground station as "
                     f"one, {len(plan.shown)} vehicles numbered in fleet order: "
                     f"{plan.describe()}", **fields)
        else:
            net = plan.networks[0]
            if plan.left_out:
                why = (f" ({len(self.vehicles or self._fleet())} vehicles: one ground "
                       f"station tells at most {MAX_SHOWN} apart)"
                       if self.requested is None else "")
                self.log(f"mirror: warning: only network {net} is mirrored{why}, its "
                         f"system ids as on its link; network(s) "
                         f"{', '.join(map(str, plan.left_out))} not shown", **fields)

    def _fleet(self) -> list[int]:
        expected = getattr(getattr(self.transport, "station", None), "expected", None)
        return sorted(expected or ())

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

    def forward(self, data: bytes, network: int = 0, conn: Any = None) -> None:
        """One datagram (or stream read) as connection ``conn`` of ``network`` received it,
        sent on to every known peer: as it is, or renumbered (``MirrorPlan``)."""
        plan = self.plan
        if network not in plan.networks:
            self.stats.not_mirrored += 1
            return
        if plan.renumbered:
            data = self._renumber(data, network, conn)
            if not data:
                return
        self._to_peers(data)

    def _renumber(self, data: bytes, network: int, conn: Any) -> bytes:
        st = self.stats
        stream = conn is not None and conn.endpoint.kind in ("tcpout", "serial")
        if stream:
            data = self._rest.pop(id(conn), b"") + data
        frames, dropped, end = frames_in(data)
        if end < len(data):
            if stream:
                self._rest[id(conn)] = data[end:]
            else:
                dropped += 1
        st.bad_frames += dropped
        signing = getattr(self.transport, "signing", None)
        key = signing.key if signing is not None else None
        shown_of = self.plan.shown
        out = []
        for frame, msgid in frames:
            sysid = frame_sysid(frame)
            shown = shown_of.get(network * NETWORK_STRIDE + sysid)
            if shown is None:
                st.not_shown += 1
                continue
            if key is not None and not signature_good(frame, key) \
                    and msgid not in signing.allow_unsigned:
                st.unsigned += 1
                continue
            if shown != sysid:
                frame = renumbered(frame, shown)
                st.renumbered += 1
            out.append(frame)
        return b"".join(out)

    def _to_peers(self, data: bytes) -> None:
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
            desc = _describe(msg) if name in COMMAND_MESSAGES else name
            sent, refusal = (self._pass(msg, target) if self.read_write and target is not None
                             else ([], None))
            if not sent:
                self.stats.dropped += 1
                self.stats.dropped_by_type[name] += 1
                if refusal is not None:
                    self.stats.refused += 1
                    if self.log and (name in COMMAND_MESSAGES or not self._told_refused):
                        self._told_refused = True
                        self.log(f"mirror: {desc} from the ground station to system {target} "
                                 f"refused: {refusal}", message=name, target=target)
                elif name in COMMAND_MESSAGES and not self._told_dropped and self.log:
                    self._told_dropped = True
                    self.log(f"mirror: {desc} from the ground station dropped "
                             + ("(read-only mirror; --mirror-rw passes it)"
                                if not self.read_write else "(no such vehicle)"),
                             message=name, target=target)
                continue
            self.stats.passed += 1
            self.stats.passed_by_type[name] += 1
            if name in COMMAND_MESSAGES and self.log:
                renamed = (f" (its system {target} in the mirror)"
                           if target and any(v % NETWORK_STRIDE != target for v in sent)
                           else "")
                self.log(f"mirror: {desc} from the ground station passed to "
                         f"vehicle(s) {vehicle_list(sent)}{renamed}", message=name,
                         target=target, sysids=sent, src_system=msg.get_srcSystem())

    def _pass(self, msg: mavlink.MAVLink_message, target: int) -> tuple[list[int], str | None]:
        """Send the peer's frame to its target vehicle(s): raw, or re-addressed to the
        vehicle's own system id when the mirror renumbers it. The vehicle ids it went to,
        and why it was refused (None: not refused)."""
        if self.transport is None:
            return [], None
        routes = self.transport.routes
        plan = self.plan
        raw = bytes(msg.get_msgbuf())
        if target == 0:
            ids = sorted(v for v in routes if plan.shows(v))
            for v in ids:
                conn, addr = routes[v]
                conn.send(raw, addr)
            return ids, None
        vid = plan.vehicle(target)
        if vid is None or vid not in routes:
            return [], None
        own = vid % NETWORK_STRIDE
        data = raw
        if own != target:
            signing = getattr(self.transport, "signing", None)
            if signing is not None and signing.key is not None:
                return [], (f"it is vehicle {vehicle_name(vid)} (system {own} on its own "
                            f"network); the links are signed, and the re-addressed frame "
                            f"could carry no valid signature")
            data = readdressed(msg, own)
            self.stats.readdressed += 1
        conn, addr = routes[vid]
        conn.send(data, addr)
        return [vid], None

    def summary(self) -> dict[str, Any]:
        """For summary.json and the live status."""
        st = self.stats
        plan = self.plan
        return {"endpoint": str(self.endpoint), "read_write": self.read_write,
                "networks": list(plan.networks), "left_out": list(plan.left_out),
                "numbering": "fleet order" if plan.renumbered else "as on the link",
                "shown_as": self._shown_runs,
                "forwarded": st.forwarded, "forwarded_bytes": st.forwarded_bytes,
                "unsent": st.unsent, "send_errors": st.send_errors,
                "from_peer": st.from_peer, "dropped": st.dropped, "passed": st.passed,
                "dropped_by_type": dict(st.dropped_by_type),
                "passed_by_type": dict(st.passed_by_type),
                "not_mirrored": st.not_mirrored, "renumbered": st.renumbered,
                "not_shown": st.not_shown, "bad_frames": st.bad_frames,
                "unsigned": st.unsigned, "readdressed": st.readdressed,
                "refused": st.refused}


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
