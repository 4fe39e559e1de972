"""The thin asyncio shell around ``Station``: sockets, timers, routing by vehicle id.

One ``Transport`` serves every connection of a run (UDP listen/connect, TCP, serial when
pyserial is installed). Each connection belongs to a MAVLink network (``networks``; by
default all to network 0): system ids are 8 bits, so a fleet of more than 254 vehicles
flies as several networks, each with its own system ids from 1. Messages are
demultiplexed by (network, system id), the station's vehicle id
(``commander.link.protocol.vehicle_id``); each vehicle is pinned to the address it was
discovered on (the station drops what claims its id from elsewhere,
``VehicleLink.admit``) and answered there.
Every frame in and out can be tapped (the run's ``flight.tlog``).

As aioquic's ``QuicConnectionProtocol``: after every datagram, timer and flush the
station's events are taken (a finished command completes whoever awaits it; all of them
are queued in ``events`` for the orchestration), and one loop timer is re-armed at the
station's next deadline (``get_timer``): nothing polls.

With a ``signing`` state every frame sent is signed and only correctly signed frames reach
the station (``commander.dialect.signing``: refusals counted per vehicle and reason).
Vehicles in ``provision`` that are heard sending unsigned frames (a PX4 without a key) are
sent SETUP_SIGNING with the key, at most once per ``PROVISION_RETRY`` seconds. PX4 takes a
first key unsigned on any link, but never while armed, and once it holds a key it changes
or clears it only on a SETUP_SIGNING signed with that key; the message carries the key in
clear, so provision over a link nobody else can listen to.
"""

from __future__ import annotations

import asyncio
import math
import select
import socket
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..dialect.codec import SETPOINT_FRAME, Codec, mavlink
from ..dialect.constants import AUTOPILOT_COMPONENT_ID, GCS_COMPONENT_ID, GCS_SYSTEM_ID
from ..dialect.signing import Signing
from .errors import CommandError
from .events import (
    ArmedChanged,
    CommandFinished,
    LandedStateChanged,
    LinkEvent,
    ModeChanged,
    RouteChanged,
    SecondSource,
    StatusText,
    VehicleHeard,
    VehicleRebooted,
    VehicleReturned,
)
from .protocol import NETWORK_STRIDE, PendingCommand, Station, vehicle_id
from .urls import ConnectionStringError, Endpoint

EARLIER_ONLY_EVENTS = frozenset({VehicleHeard, VehicleReturned, ModeChanged, ArmedChanged,
                                 LandedStateChanged, StatusText, SecondSource, RouteChanged,
                                 VehicleRebooted})
"""Events of a received message after which no deadline is later than before: at most the
receiving vehicle's own (a first TIMESYNC request due at once) and the staleness check
move earlier."""
LOCAL_EVENTS = EARLIER_ONLY_EVENTS | {CommandFinished}
"""Events after which only the receiving vehicles' deadlines moved: the timer is re-armed
from theirs (``_rearm_earlier``). A command answered takes its retry deadline away (the
timer, armed for it, then fires early, finds nothing due and is re-armed in full) and may
send the vehicle's next command (its deadline is the vehicle's). After others the timer is
re-armed in full, once the loop has read what is ready: at a thousand vehicles answering
connect's commands, a full re-arm per turn of the loop visited every vehicle each time."""
TIMER_ROUNDING = 1e-9
"""[s] How far the commander's clock may fall short of the deadline the timer was armed for
when it fires and the deadline is still run."""
WAITER_PERIOD = 0.02
"""[s, loop time] between two checks of the waiters' predicates after datagrams: a phase
sees what it waits for at most this much later."""
EVENT_BACKLOG = 4096
"""Events kept for the orchestration; the oldest go first when nobody takes them."""
PROVISION_RETRY = 1.0
"""[s, commander time] between two SETUP_SIGNING sent to one vehicle still unsigned."""


class TimerLoop(Protocol):
    """What the transport needs of the event loop for its timer (a fake one in tests)."""

    def time(self) -> float: ...

    def call_at(self, when: float, callback: Callable[[], object]) -> asyncio.TimerHandle: ...


@dataclass
class ConnectionStats:
    rx_bytes: int = 0
    tx_bytes: int = 0
    rx_datagrams: int = 0
    tx_datagrams: int = 0
    send_errors: int = 0


class _Conn:
    """One open endpoint."""

    def __init__(self, transport: Transport, endpoint: Endpoint, network: int = 0):
        self.t = transport
        self.endpoint = endpoint
        self.network = network
        """The MAVLink network this connection belongs to (0-based)."""
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID, stream=endpoint.kind in
                           ("tcpout", "serial"), signing=transport.rx_signing(network))
        self.stats = ConnectionStats()
        self.peers: list = []

    def received(self, data: bytes, addr) -> None:
        self.stats.rx_bytes += len(data)
        self.stats.rx_datagrams += 1
        t = self.t
        if t.mirror is not None:
            t.mirror(data, self.network, self)
        if t.lean_rx:
            frame = self.codec.position_frame(data)
            if frame is not None and t._take_position(self, frame, data, addr):
                return
        msgs = self.codec.decode(data)
        if self.codec.rejected:
            self.t._refused(self, self.codec.rejected, addr)
        self.t._received(self, msgs, addr)

    def send(self, data: bytes, addr) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


LEAN_RX = True
"""Whether a datagram holding one unsigned LOCAL_POSITION_NED frame of a vehicle already
heard on that route skips the message object (``Codec.position_frame``,
``Station.take_position``): at a thousand vehicles that is two thirds of what arrives,
and the state it leaves is the same as ``receive``'s (tests/test_lean_rx.py). False: every
datagram is decoded into messages."""

LEAN_TX = True
"""Whether a flush encodes its setpoints in one vectorised pass (``Codec.encode_setpoints``:
the same bytes as one ``encode`` per setpoint, tests/test_lean_rx.py) after its other
messages; False: one message object and one encode per setpoint, in the links' order.
Signed traffic always takes the per-message path."""

EPOLL = True
"""Read the UDP sockets through one epoll where there is one (False: each socket watched
by the event loop, as on platforms without epoll)."""

UDP_DRAIN = 64
"""Datagrams read from one socket per turn of the loop beyond the first, at most."""

UDP_TURN_BUDGET = 128
"""Datagrams the UDP sockets together read per turn of the loop, at most (``_UdpReader``);
each ready socket is read up to ``1 + min(UDP_DRAIN, UDP_TURN_BUDGET // sockets)`` times
(``Transport.drain_share``), round by round. One socket flooded is still read dry (its
share is UDP_DRAIN); a thousand sockets each with a backlog are read one datagram each
over eight turns, so a turn stays short (128 datagrams are 2-4 ms of the commander's
time, where a control tick may start 25 ms late at most) and the timers (control ticks,
command retries, the phases' waits) run between turns. With every socket drained up to UDP_DRAIN,
a commander that fell behind at 1,000 vehicles read its sockets in turns of 15-35 s, one
network after another, and vehicles whose sockets came late in a turn looked silent for
seconds (preflight failed on "no recent position")."""


class _UdpConn(_Conn):
    """One UDP socket, read by the transport's ``_UdpReader`` with every other."""

    def __init__(self, transport: Transport, endpoint: Endpoint, network: int = 0,
                 sock: socket.socket | None = None):
        _Conn.__init__(self, transport, endpoint, network)
        self.sock = sock
        if endpoint.kind == "udpout":
            self.peers = [(endpoint.host, endpoint.port)]

    def read(self) -> bool:
        """Take one datagram if one is there; False when the socket had none."""
        sock = self.sock
        if sock is None:
            return False
        try:
            data, addr = sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            # An error queued on the socket (ICMP of an earlier send, where reported).
            self.stats.send_errors += 1
            return True
        if addr not in self.peers and self.endpoint.kind == "udpin":
            self.peers.append(addr)
        self.received(data, addr)
        return True

    def send(self, data: bytes, addr) -> None:
        sock = self.sock
        if sock is None:
            return
        try:
            sock.sendto(data, addr)
        except OSError:
            # A full send buffer, no route: a datagram lost, as on the wire.
            self.stats.send_errors += 1
            return
        self.stats.tx_bytes += len(data)
        self.stats.tx_datagrams += 1

    def close(self) -> None:
        if self.sock is not None:
            if self.t._udp is not None:
                self.t._udp.remove(self)
            self.sock.close()
            self.sock = None


class _UdpReader:
    """Every UDP socket of a transport behind one readiness source of the event loop.

    asyncio reads a UDP socket with one callback per ready socket per turn of the loop
    (a handle scheduled, run, and one datagram read): with a socket per vehicle, about
    5 of the 25 us a position datagram cost the commander (254 sockets, 8,800 datagrams
    a second, measured on a 2-core machine). Here the sockets are registered in one
    epoll whose own descriptor the loop watches: when any socket is ready the loop calls
    ``ready`` once, which reads the ready sockets in rounds, one datagram from each per
    round: at most ``1 + drain_share`` rounds, and at most ``UDP_TURN_BUDGET`` datagrams
    in all. So a turn of the loop stays short whatever the backlog (a control tick due
    waits for one turn), one flooded socket is read up to UDP_DRAIN deep, and of a
    thousand backed-up sockets each is read in turn: epoll hands out the ready sockets in
    the order they became ready and puts those it handed out at the back, so the sockets
    not reached in one turn come first in the next. Without epoll (not Linux) each socket
    is watched by the loop itself, read ``1 + drain_share`` deep per turn."""

    def __init__(self, transport: Transport, loop: asyncio.AbstractEventLoop):
        self.t = transport
        self.loop = loop
        self.ep = select.epoll() if hasattr(select, "epoll") and EPOLL else None
        if self.ep is not None:
            loop.add_reader(self.ep.fileno(), self.ready)
        self.by_fd: dict[int, _UdpConn] = {}

    @property
    def count(self) -> int:
        return len(self.by_fd)

    def add(self, conn: _UdpConn) -> None:
        assert conn.sock is not None
        fd = conn.sock.fileno()
        self.by_fd[fd] = conn
        if self.ep is not None:
            self.ep.register(fd, select.EPOLLIN)
        else:
            self.loop.add_reader(fd, self._read_one, conn)

    def remove(self, conn: _UdpConn) -> None:
        if conn.sock is None:
            return
        fd = conn.sock.fileno()
        if self.by_fd.pop(fd, None) is None:
            return
        if self.ep is not None:
            self.ep.unregister(fd)
        else:
            self.loop.remove_reader(fd)

    def _read_one(self, conn: _UdpConn) -> None:
        for _ in range(1 + self.t.drain_share):
            if not conn.read():
                return

    def ready(self) -> None:
        budget = UDP_TURN_BUDGET
        by_fd = self.by_fd
        for _ in range(1 + self.t.drain_share):
            ep = self.ep
            if ep is None or budget <= 0:  # closed by what a datagram set off
                return
            events = ep.poll(0, budget)
            if not events:
                return
            budget -= len(events)
            for fd, _ in events:
                conn = by_fd.get(fd)
                if conn is not None:
                    conn.read()

    def close(self) -> None:
        if self.ep is not None:
            self.loop.remove_reader(self.ep.fileno())
            self.ep.close()
            self.ep = None


class _StreamConn(_Conn):
    def __init__(self, transport: Transport, endpoint: Endpoint, reader, writer,
                 network: int = 0):
        super().__init__(transport, endpoint, network)
        self.reader, self.writer = reader, writer
        self.peers = [endpoint.host or endpoint.device]
        self.task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        while True:
            data = await self.reader.read(4096)
            if not data:
                self.t._connection_lost(self)
                return
            self.received(data, self.peers[0])

    def send(self, data: bytes, addr) -> None:
        if not self.writer.is_closing():
            self.writer.write(data)
            self.stats.tx_bytes += len(data)
            self.stats.tx_datagrams += 1

    def close(self) -> None:
        self.task.cancel()
        self.writer.close()


class Transport:
    """Connections + the station's timers, on the running event loop."""

    def __init__(self, endpoints: list[Endpoint], station: Station, *,
                 clock: Callable[[], float], speed: float = 1.0,
                 tap: Callable[[str, bytes], None] | None = None,
                 loop: TimerLoop | None = None, signing: Signing | None = None,
                 provision: set[int] | None = None, networks: list[int] | None = None):
        """``clock()``: commander time [s] (scaled by ``speed`` from the wall clock);
        ``signing``: sign and check every frame (shared by all connections);
        ``provision``: vehicle ids to send the key to by SETUP_SIGNING if they send unsigned;
        ``networks``: the MAVLink network (0-based) of each endpoint (default: all 0);
        ``tap(direction, frame)``: sees every frame, direction ``"rx"`` or ``"tx"``;
        ``loop``: where the timer is armed (default: the running event loop)."""
        self.endpoints = endpoints
        self.networks = list(networks) if networks is not None else [0] * len(endpoints)
        if len(self.networks) != len(endpoints):
            raise ValueError("networks: one network index per endpoint")
        self.station = station
        self.clock = clock
        self.speed = speed
        self.signing = signing
        self._rx_signing: dict[int, Signing] = {}
        """The receive check of each network after the first: a signing stream is named by
        (system id, component, link id), which repeat from one network to the next."""
        self.provision = set(provision or ())
        self.provisioned: dict[int, int] = {}
        """SETUP_SIGNING messages sent, by vehicle id."""
        self._provision_at: dict[int, float] = {}
        self.tap = tap
        self.mirror: Callable[[bytes, int, _Conn], None] | None = None
        """Called with every datagram (or stream read) as received, before decoding, with
        the network and the connection it came on: the ground-station mirror
        (``commander.link.mirror``)."""
        self.conns: list[_Conn] = []
        self.routes: dict[int, tuple[_Conn, object]] = {}
        self._encoder = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing=signing)
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future]] = []
        self._rearm_check: asyncio.Handle | None = None
        """The full re-arm due once the loop has read the datagrams ready now."""
        self._waiter_check: asyncio.Handle | None = None
        """The waiters' check due once the loop has read the datagrams ready now."""
        self._waiters_checked = -math.inf
        """[s, loop time] of the last check of the waiters after datagrams."""
        self._commands: dict[tuple[int, int], list[tuple[PendingCommand, asyncio.Future]]] = {}
        """Awaited commands by (vehicle id, MAV_CMD): completed by CommandFinished."""
        self.events: deque[LinkEvent] = deque(maxlen=EVENT_BACKLOG)
        """The station's events, oldest first, for the orchestration to take."""
        self._loop = loop
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = math.inf
        """Commander time [s] the armed timer stands for (inf: none armed)."""
        self._open = False
        self.lost_connections: list[str] = []
        self.lean_rx = LEAN_RX
        """Take datagrams of one LOCAL_POSITION_NED through the lean lane (``LEAN_RX``)."""
        self.lean_tx = LEAN_TX
        """Encode the setpoints of a flush together (``LEAN_TX``)."""
        self._udp: _UdpReader | None = None
        """The reader of every UDP socket (made when the connections open)."""
        self.drain_share = UDP_DRAIN
        """Datagrams each UDP socket reads per turn beyond the first: its share of
        ``UDP_TURN_BUDGET`` (set when the connections open)."""

    def rx_signing(self, network: int) -> Signing | None:
        """The signing state that checks what arrives on ``network`` (network 0: the
        transport's own, which also signs what is sent)."""
        sg = self.signing
        if network == 0 or sg is None:
            return sg
        if network not in self._rx_signing:
            self._rx_signing[network] = Signing(sg.key, sg.clock, link_id=sg.link_id,
                                                allow_unsigned=sg.allow_unsigned)
        return self._rx_signing[network]

    def _signings(self) -> list[tuple[int, Signing]]:
        out = [(0, self.signing)] if self.signing is not None else []
        return out + sorted(self._rx_signing.items())

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self._loop is None:
            self._loop = loop
        try:
            for ep, net in zip(self.endpoints, self.networks, strict=True):
                if ep.kind in ("udpin", "udpout"):
                    conn = _UdpConn(self, ep, net, await self._udp_socket(loop, ep))
                    if self._udp is None:
                        self._udp = _UdpReader(self, loop)
                    self._udp.add(conn)
                elif ep.kind == "tcpout":
                    reader, writer = await asyncio.open_connection(ep.host, ep.port)
                    conn = _StreamConn(self, ep, reader, writer, net)
                else:
                    conn = await self._open_serial(ep, net)
                self.conns.append(conn)
        except OSError as e:
            self.close()
            raise ConnectionStringError(f"cannot open {ep}: {e.strerror or e}") from e
        self._open = True
        udp = self._udp.count if self._udp is not None else 0
        self.drain_share = min(UDP_DRAIN, UDP_TURN_BUDGET // max(udp, 1))
        self._rearm()

    @staticmethod
    async def _udp_socket(loop: asyncio.AbstractEventLoop, ep: Endpoint) -> socket.socket:
        """A non-blocking UDP socket: bound to the endpoint's address (udpin), or to any
        port of the family of its peer's (udpout)."""
        host = ep.host or ("0.0.0.0" if ep.kind == "udpin" else "127.0.0.1")
        infos = await loop.getaddrinfo(host, ep.port, type=socket.SOCK_DGRAM)
        if not infos:
            raise OSError(f"no address for {host}")
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if ep.kind == "udpin":
                sock.bind(addr)
            else:
                sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
        except OSError:
            sock.close()
            raise
        return sock

    async def _open_serial(self, ep: Endpoint, network: int = 0) -> _Conn:
        try:
            import serial_asyncio  # type: ignore[import-not-found]
        except ImportError:
            raise ConnectionStringError(
                f"{ep}: serial links need the pyserial-asyncio package "
                "(pip install pyserial-asyncio)") from None
        reader, writer = await serial_asyncio.open_serial_connection(url=ep.device,
                                                                     baudrate=ep.port)
        return _StreamConn(self, ep, reader, writer, network)

    def close(self) -> None:
        self._open = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer, self._timer_at = None, math.inf
        if self._waiter_check is not None:
            self._waiter_check.cancel()
            self._waiter_check = None
        if self._rearm_check is not None:
            self._rearm_check.cancel()
            self._rearm_check = None
        for c in self.conns:
            c.close()
        self.conns = []
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        for _, fut in self._waiters:
            if not fut.done():
                fut.cancel()
        self._waiters = []
        for waiting in self._commands.values():
            for _, fut in waiting:
                if not fut.done():
                    fut.cancel()
        self._commands = {}

    # --- rx ---------------------------------------------------------------------------

    def _take_position(self, conn: _Conn, frame: tuple, data: bytes, addr) -> bool:
        """One datagram of a single LOCAL_POSITION_NED (``Codec.position_frame``) through
        the station's lean lane (``Station.take_position``): what ``_received`` does with
        it, without a message object. False (nothing done) when the station needs the
        message: then the datagram is decoded and received as any other."""
        sysid, compid, seq, fields = frame
        now = self.clock()
        link = self.station.take_position(sysid, compid, seq, fields, now, addr,
                                          getattr(conn, "network", 0))
        if link is None:
            return False
        conn.codec.count_position(data)
        if self.tap is not None:
            self.tap("rx", data)
        route = self.routes.get(link.sysid)
        if route is None or route[0] is not conn or route[1] != addr:
            self.routes[link.sysid] = (conn, addr)
        self._settle([link], link.has_output, True)
        return True

    def _received(self, conn: _Conn, msgs: list, addr) -> None:
        now = self.clock()
        answer = False
        touched = []
        routes = self.routes
        network = getattr(conn, "network", 0)  # duck-typed connections: network 0
        for msg in msgs:
            if self.tap is not None:
                self.tap("rx", bytes(msg.get_msgbuf()))
            link = self.station.receive(msg, now, source=addr, network=network)
            if link is not None:
                route = routes.get(link.sysid)
                if route is None or route[0] is not conn or route[1] != addr:
                    routes[link.sysid] = (conn, addr)
                touched.append(link)
                answer = answer or link.has_output
        self._settle(touched, answer, bool(msgs))

    def _settle(self, touched: list, answer: bool, msgs: bool) -> None:
        """After the messages of a datagram (``msgs``: there were any): answer at once what
        wants it, take the events, move the timer, check the waiters."""
        pacer = self.station.pacer
        if pacer is not None and pacer.released:
            # An answer freed places in the station's window: the requests that waited
            # for them (other vehicles' commands) go out now, as an answer would.
            touched = touched + pacer.take_released()
            answer = True
        if answer:
            # A message that wants an answer at once (the vehicle's TIMESYNC request: a
            # late answer would be read as link delay; a command's ACK, after which the
            # link sends the next command it queued): what these links queued goes out
            # now. Not a whole flush: that visits every vehicle and re-arms in full, and
            # a thousand vehicles acknowledging 22 commands each during connect were 22,000
            # flushes of 1,000 links, seconds of a loop that then read its sockets late.
            self._send_output(touched)
        if answer or msgs:
            # Telemetry moves no deadline; what does (a vehicle heard first or again, a
            # command answered) comes with an event, so only then is the timer looked at.
            # An IN_PROGRESS answer only postpones a retry: the timer then fires once
            # early, finds nothing due, and is re-armed at the new deadline.
            kinds: set[type] = set()
            if self._process_events(kinds):
                if kinds <= LOCAL_EVENTS:
                    self._rearm_earlier(touched)
                else:
                    # Once the loop has read the datagrams ready now, not per answer: a
                    # full re-arm visits every vehicle, and a thousand vehicles answering
                    # a command were a million visits.
                    self._rearm_soon()
            elif answer:
                self._rearm_earlier(touched)  # the deadlines of what was just sent
        if msgs and self._waiters:
            self._check_waiters_soon()

    def _refused(self, conn: _Conn, refused: list, addr) -> None:
        """Frames the signing check refused (already counted): answer an unsigned vehicle
        we are to provision with SETUP_SIGNING, on the route it was heard on."""
        if not self.provision or self.signing is None or self.signing.key is None:
            return
        now = self.clock()
        for msg, why in refused:
            target = msg.get_srcSystem()
            vid = vehicle_id(getattr(conn, "network", 0), target)
            if (why != "unsigned" or vid not in self.provision
                    or now - self._provision_at.get(vid, -math.inf) < PROVISION_RETRY):
                continue
            self._provision_at[vid] = now
            self.provisioned[vid] = self.provisioned.get(vid, 0) + 1
            msg_out = self._encoder.mav.setup_signing_encode(
                target, AUTOPILOT_COMPONENT_ID, list(self.signing.key), self.signing.timestamp)
            data = self._encoder.encode(msg_out)
            if self.tap is not None:
                self.tap("tx", data)
            conn.send(data, addr)

    def _connection_lost(self, conn: _Conn) -> None:
        self.lost_connections.append(str(conn.endpoint))

    def _check_waiters_soon(self) -> None:
        """Check the waiters once the loop has read what is ready now, and at most once
        per ``WAITER_PERIOD``: not per message, nor per turn of the loop. A predicate that
        visits every vehicle, checked on each of a thousand vehicles' messages, would cost
        more than the messages themselves and back the sockets up until datagrams are
        lost; checked on every turn (128 datagrams) it was as costly as the turn."""
        if self._waiter_check is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # driven by hand, outside a loop
            self._check_waiters()
            return
        at = self._waiters_checked + WAITER_PERIOD
        self._waiter_check = (loop.call_soon(self._run_waiter_check) if loop.time() >= at
                              else loop.call_at(at, self._run_waiter_check))

    def _run_waiter_check(self) -> None:
        self._waiter_check = None
        self._waiters_checked = asyncio.get_running_loop().time()
        self._check_waiters()

    def _check_waiters(self) -> None:
        if not self._waiters:
            return
        keep = []
        for pred, fut in self._waiters:
            if fut.done():
                continue
            try:
                ok = pred()
            except Exception as e:  # a broken predicate must not kill the receive path
                fut.set_exception(e)
                continue
            if ok:
                fut.set_result(True)
            else:
                keep.append((pred, fut))
        self._waiters = keep

    # --- events -----------------------------------------------------------------------

    def _process_events(self, kinds: set[type] | None = None) -> int:
        """Take the station's events: complete the awaited commands, queue all of them.
        Returns how many there were; ``kinds`` collects their types."""
        n = 0
        while (ev := self.station.next_event()) is not None:
            n += 1
            if kinds is not None:
                kinds.add(type(ev))
            if isinstance(ev, CommandFinished):
                key = (ev.sysid, ev.command)
                waiting = self._commands.get(key)
                if waiting:
                    keep = []
                    for pc, fut in waiting:
                        if pc.done:
                            if not fut.done():
                                fut.set_result(None)
                        else:
                            keep.append((pc, fut))
                    if keep:
                        self._commands[key] = keep
                    else:
                        del self._commands[key]
            self.events.append(ev)
        return n

    def take_events(self) -> list[LinkEvent]:
        """Every queued event, oldest first; the queue is empty afterwards."""
        out = list(self.events)
        self.events.clear()
        return out

    # --- the timer ----------------------------------------------------------------------

    def _rearm(self) -> None:
        """Arm the one timer at the station's next deadline, if that moved."""
        if not self._open or self._loop is None:
            return
        at = self.station.get_timer()
        if at == self._timer_at:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._timer_at = at
        if at < math.inf:
            when = self._loop.time() + max(0.0, at - self.clock()) / self.speed
            self._timer = self._loop.call_at(when, self._on_timer)

    def _rearm_soon(self) -> None:
        """``_rearm`` once the loop has read what is ready now (at once outside a loop)."""
        if self._rearm_check is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # driven by hand, outside a loop
            self._rearm()
            return
        self._rearm_check = loop.call_soon(self._run_rearm)

    def _run_rearm(self) -> None:
        self._rearm_check = None
        self._rearm()

    def _rearm_earlier(self, links: list) -> None:
        """Re-arm after events that can only have moved deadlines earlier, and only those of
        ``links`` and the station's own (``EARLIER_ONLY_EVENTS``): the new deadline is the
        earlier of the armed one and theirs, found without visiting every vehicle (with a
        thousand vehicles heard for the first time, a full ``get_timer`` per datagram is a
        million calls). Should the armed time be earlier than needed, the timer fires,
        finds nothing due and is re-armed in full."""
        if not self._open or self._loop is None:
            return
        at = min(self.station.own_deadline(), *(lk.next_timer() for lk in links)) \
            if links else self.station.own_deadline()
        if at >= self._timer_at:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._timer_at = at
        when = self._loop.time() + max(0.0, at - self.clock()) / self.speed
        self._timer = self._loop.call_at(when, self._on_timer)

    def _on_timer(self) -> None:
        # Retries, setpoint repeats, heartbeats, staleness; new commands and setpoints
        # went out at once through flush(). The deadline the timer was armed for is due
        # now, if the clock misses it by no more than the rounding of its conversion to
        # the loop's clock and back (a clock that stands still is not moved on).
        due = self._timer_at
        self._timer, self._timer_at = None, math.inf
        now = self.clock()
        self.station.handle_timer(due if 0.0 < due - now <= TIMER_ROUNDING else now)
        self.flush()
        self._check_waiters()

    # --- tx ---------------------------------------------------------------------------

    def flush(self) -> None:
        """Send everything the station has due now, then take its events and re-arm.

        The setpoints are encoded together, in one vectorised pass
        (``Codec.encode_setpoints``), after the other messages, unless what is sent is
        signed (``lean_tx``)."""
        now = self.clock()
        sg = self.signing
        if self.lean_tx and (sg is None or not sg.active):
            msgs, setpoints = self.station.output(now)
        else:
            msgs, setpoints = self.station.messages_to_send(now), []
        for msg, vid in msgs:
            self._send(self._encoder.encode(msg), vid)
        if setpoints:
            self._send_setpoints(setpoints)
        self._process_events()
        self._rearm()

    def _send_output(self, links: list) -> None:
        """Send what ``links`` queued (each message encoded on its own), without visiting
        the others; the station's own heartbeat and the setpoint batch are left to
        ``flush``."""
        for lk in links:
            if lk.has_output:
                vid = lk.sysid
                for msg in lk.messages_to_send():
                    self._send(self._encoder.encode(msg), vid)

    def _send_setpoints(self, setpoints: list) -> None:
        rows = np.array([sp for sp, _ in setpoints], dtype=np.float64)
        buf = self._encoder.encode_setpoints(
            rows[:, 0].astype(np.uint32), rows[:, 1].astype(np.uint8),
            rows[:, 2].astype(np.uint8), rows[:, 3].astype(np.uint16), rows[:, 4:7],
            rows[:, 7])
        size = SETPOINT_FRAME.itemsize
        for k, (_, vid) in enumerate(setpoints):
            self._send(buf[k * size:(k + 1) * size], vid)

    def _send(self, data: bytes, vid: int | None) -> None:
        """One frame to vehicle ``vid`` on its route (None: to every peer)."""
        if self.tap is not None:
            self.tap("tx", data)
        if vid is None:
            for c in self.conns:
                for peer in c.peers:
                    c.send(data, peer)
            return
        route = self.routes.get(vid)
        if route is not None:
            route[0].send(data, route[1])
        else:
            # Not heard yet: try every peer we know on its network (e.g. udpout to a
            # vehicle).
            network = vid // NETWORK_STRIDE
            for c in self.conns:
                if getattr(c, "network", 0) == network:
                    for peer in c.peers:
                        c.send(data, peer)

    # --- awaiting ---------------------------------------------------------------------

    async def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` holds (checked after every batch of datagrams the
        loop reads at once, and after every timer), at most ``timeout`` commander seconds.
        Returns False on timeout."""
        if predicate():
            return True
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((predicate, fut))
        try:
            await asyncio.wait_for(fut, timeout=timeout / self.speed)
            return True
        except TimeoutError:
            return False

    async def run(self, pc: PendingCommand, *, flush: bool = True) -> None:
        """Await a command; raises its CommandError when refused or not acknowledged.
        ``flush``: send what is queued first (``run_all`` does so once for all)."""
        if flush:
            self.flush()
        if not pc.done:
            fut = asyncio.get_running_loop().create_future()
            key = (pc.sysid, pc.command)
            self._commands.setdefault(key, []).append((pc, fut))
            try:
                await fut
            finally:  # cancelled or closed: forget the waiter
                waiting = [w for w in self._commands.get(key, []) if w[1] is not fut]
                if waiting:
                    self._commands[key] = waiting
                else:
                    self._commands.pop(key, None)
        if pc.error is not None:
            raise pc.error

    async def run_all(self, pcs: list[PendingCommand]) -> dict[int, CommandError | None]:
        """Await several commands; result per vehicle id (None = accepted)."""
        out: dict[int, CommandError | None] = {}

        async def one(pc: PendingCommand) -> None:
            try:
                await self.run(pc, flush=False)
                out[pc.sysid] = None
            except CommandError as e:
                out[pc.sysid] = e

        # One flush for all: a flush visits every vehicle, and one per command made
        # arming 1,000 vehicles a million visits (a 5 s stall of the loop).
        self.flush()
        await asyncio.gather(*(one(pc) for pc in pcs))
        return out

    def stats(self) -> dict:
        rx_bad = sum(c.codec.stats.rx_bad for c in self.conns)
        return {
            "connections": [str(c.endpoint) for c in self.conns],
            "rx_bytes": sum(c.stats.rx_bytes for c in self.conns),
            "tx_bytes": sum(c.stats.tx_bytes for c in self.conns),
            "rx_messages": sum(c.codec.stats.rx_messages for c in self.conns),
            "tx_messages": self._encoder.stats.tx_messages,
            "malformed": rx_bad + sum(c.codec.stats.rx_truncated for c in self.conns),
            "unknown_messages": sum(c.codec.stats.rx_unknown for c in self.conns),
            "send_errors": sum(c.stats.send_errors for c in self.conns),
            "unknown_systems": dict(self.station.unknown_systems),
            "command_retries": sum(lk.counters.command_retries
                                   for lk in self.station.links.values()),
            "command_timeouts": sum(lk.counters.command_timeouts
                                    for lk in self.station.links.values()),
            "setpoints": sum(lk.counters.setpoints for lk in self.station.links.values()),
            "second_source": {lk.sysid: lk.counters.rx_second_source
                              for lk in self.station.links.values()
                              if lk.counters.rx_second_source},
            **{key: sum(getattr(lk.counters, f"rx_{key}") for lk in self.station.links.values())
               for key in ("out_of_order", "ahead", "non_finite")},
            "param_values": sum(lk.counters.param_values for lk in self.station.links.values()),
            "bad_params": sum(lk.counters.rx_bad_params for lk in self.station.links.values()),
            "signing": self.signing_stats(),
            "pacing": None if self.station.pacer is None else self.station.pacer.stats(),
        }

    def signing_stats(self) -> dict:
        """Whether frames are signed, and the frames refused by reason, in all and per
        vehicle (vehicle id as a string, JSON's keys)."""
        sg = self.signing
        if sg is None or sg.key is None:
            return {"active": False}
        rejected = dict.fromkeys(sg.rejected_total(), 0)
        by_vehicle = {}
        for net, s in self._signings():
            for r, n in s.rejected_total().items():
                rejected[r] += n
            for sysid in sorted(s.rejected):
                by_vehicle[str(vehicle_id(net, sysid))] = s.rejected_by(sysid)
        return {"active": True, "rejected": rejected, "rejected_by_vehicle": by_vehicle,
                "unsigned_allowed": sum(sum(s.unsigned_allowed.values())
                                        for _, s in self._signings()),
                "provisioned": {str(s): n for s, n in sorted(self.provisioned.items())}}

    def rejected_by(self, vid: int) -> dict[str, int]:
        """Frames of one vehicle the signing check refused, by reason."""
        net, sysid = divmod(vid, NETWORK_STRIDE)
        sg = self.signing if net == 0 else self._rx_signing.get(net)
        return sg.rejected_by(sysid) if sg is not None else {}

    def failing(self, vids: list[int]) -> dict[int, dict[str, int]]:
        """Of ``vids``: the vehicles heard only through frames the signing check refused,
        with their refusals by reason (``Signing.failing``, over every network)."""
        out: dict[int, dict[str, int]] = {}
        for net, s in self._signings():
            mine = [v % NETWORK_STRIDE for v in vids if v // NETWORK_STRIDE == net]
            out.update({vehicle_id(net, k): why for k, why in s.failing(mine).items()})
        return out


def mav_factory() -> mavlink.MAVLink:
    """A pymavlink object used only to build messages for the station (system 255/190)."""
    return mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)

