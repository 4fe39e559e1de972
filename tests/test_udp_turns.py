"""A commander behind on its sockets reads every socket in short turns of the loop.

Traced at 1,000 vehicles (4 networks, 1,000 UDP sockets) on a busy 2-core machine: the
commander fell behind the telemetry, and with every ready socket drained up to
``UDP_DRAIN`` datagrams per wake-up one turn of the loop grew to 15-35 s. The turn read
the sockets one network after another, so vehicles whose sockets came late looked silent
for seconds (preflight: "no recent position from 746 of 1000 vehicle(s)"), and no timer
ran meanwhile (command retries, the phases' waits). The drains now share a budget per
turn (``UDP_TURN_BUDGET``); and what a command's ACK makes a link send, or a batch of
commands awaited together, no longer costs a flush of every link each. These tests count
datagrams per turn and visits, not seconds.
"""

from __future__ import annotations

import asyncio
import itertools
import socket

from commander.dialect import Codec
from commander.link import transport as transport_module
from commander.link import urls
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory

SOCKETS = 8
BACKLOG = 60
"""Datagrams queued in each socket before the loop reads any (fits the default buffer)."""


async def _first_turn(udp_ports, monkeypatch, budget: int) -> tuple[list[int], list[int]]:
    """Queue BACKLOG datagrams in each of SOCKETS sockets, let the loop read; return the
    datagrams each socket had read when the first turn ended, and in the end."""
    monkeypatch.setattr(transport_module, "UDP_TURN_BUDGET", budget, raising=False)
    base = udp_ports(SOCKETS)
    station = Station(mav_factory())
    loop = asyncio.get_running_loop()
    tr = Transport(urls.parse_all([f"udpin://127.0.0.1:{base}+{SOCKETS}"]), station,
                   clock=loop.time)
    await tr.open()
    assert len(tr.conns) == SOCKETS
    at_turn_end: list[int] = []
    seen = [False]
    for conn in tr.conns:
        inner = conn.received

        def counted(data, addr, inner=inner):
            if not seen[0]:
                # Runs in the next turn: what was read by then is this turn's work.
                seen[0] = True
                loop.call_soon(lambda: at_turn_end.extend(
                    c.stats.rx_datagrams for c in tr.conns))
            inner(data, addr)

        conn.received = counted
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for j in range(SOCKETS):
            tx = Codec(1 + j, 1)
            for k in range(BACKLOG):
                sock.sendto(tx.encode(tx.mav.local_position_ned_encode(
                    k, float(k), 0, 0, 0, 0, 0)), ("127.0.0.1", base + j))
        for _ in range(4 * BACKLOG):
            if sum(c.stats.rx_datagrams for c in tr.conns) == SOCKETS * BACKLOG:
                break
            await asyncio.sleep(0)
        while not at_turn_end:
            await asyncio.sleep(0)
        final = [c.stats.rx_datagrams for c in tr.conns]
    finally:
        sock.close()
        tr.close()
    return at_turn_end, final


async def test_a_turn_reads_every_socket_within_the_budget(udp_ports, monkeypatch):
    """Every socket with a backlog is read in the first turn, and the turn reads at most
    the budget beyond asyncio's one datagram per socket; the backlog is still all read,
    over the following turns."""
    budget = 16
    first, final = await _first_turn(udp_ports, monkeypatch, budget)
    assert len(first) == SOCKETS
    assert all(n >= 1 for n in first)
    assert sum(first) <= SOCKETS + budget
    assert final == [BACKLOG] * SOCKETS


async def test_one_socket_alone_is_still_read_dry(udp_ports, monkeypatch):
    """With the budget large enough for every socket's full drain, a turn reads each
    socket's backlog up to UDP_DRAIN (the flood case of test_security.py)."""
    first, final = await _first_turn(udp_ports, monkeypatch,
                                     SOCKETS * transport_module.UDP_DRAIN)
    assert first == [BACKLOG] * SOCKETS
    assert final == [BACKLOG] * SOCKETS


class _Conn:
    """A connection that keeps what is sent to it."""

    network = 0

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes, addr) -> None:
        self.sent.append(data)


def _heard_fleet(n: int) -> tuple[Transport, Station, _Conn]:
    """A transport (no sockets) whose station has heard vehicles 1..n on one route."""
    station = Station(mav_factory())
    station.expect(list(range(1, n + 1)))
    tr = Transport([], station, clock=lambda: 0.0)
    conn = _Conn()
    gcs = Codec(255, 190)
    for sysid in range(1, n + 1):
        tx = Codec(sysid, 1)
        hb = tx.mav.heartbeat_encode(2, 12, 0, 0, 3)
        tr._received(conn, gcs.decode(tx.encode(hb)), ("127.0.0.1", 14540 + sysid))
    tr.flush()
    conn.sent.clear()
    return tr, station, conn


def test_an_ack_sends_the_next_command_without_visiting_the_fleet(monkeypatch):
    """A vehicle's next queued command goes out as its ACK is read, without a flush of
    every link (connect: 22 commands per vehicle, one in flight at a time)."""
    from commander.dialect import mavlink

    tr, station, conn = _heard_fleet(50)
    lk = station.link(7)
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    first = lk.set_message_interval(lpn, 10.0, 0.0)
    second = lk.set_message_interval(att, 0.0, 0.0)
    tr.flush()
    assert len(conn.sent) == 1 and not first.done and not second.done
    visits = []
    for name in ("output", "messages_to_send"):
        inner = getattr(station, name)
        monkeypatch.setattr(station, name, lambda *a, inner=inner, name=name: (
            visits.append(name), inner(*a))[1])
    tx = Codec(7, 1)
    ack = tx.mav.command_ack_encode(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 0, 255, 190)
    tr._received(conn, Codec(255, 190).decode(tx.encode(ack)), ("127.0.0.1", 14547))
    assert first.done and first.error is None
    assert visits == []
    assert len(conn.sent) == 2
    (cmd,) = Codec(1, 1).decode(conn.sent[1])
    assert cmd.get_type() == "COMMAND_LONG" and cmd.target_system == 7
    assert int(cmd.param1) == att


async def test_commands_awaited_together_are_flushed_once(monkeypatch):
    tr, station, _ = _heard_fleet(40)
    pcs = [station.link(s).arm(0.0) for s in range(1, 41)]
    for pc in pcs:  # answered already: run_all returns at once
        pc.done = True
    flushes = []
    inner = tr.flush
    monkeypatch.setattr(tr, "flush", lambda: (flushes.append(1), inner())[1])
    res = await tr.run_all(pcs)
    assert res == dict.fromkeys(range(1, 41))
    assert len(flushes) == 1


async def test_the_loop_watches_one_descriptor_for_every_socket(udp_ports):
    """The sockets are read through one epoll the loop watches, not one callback per
    socket per turn; what arrives on each still reaches its own connection."""
    await _watched_and_read(udp_ports, 1)


async def test_sockets_are_watched_one_by_one_without_epoll(udp_ports, monkeypatch):
    """A platform without epoll: each socket is watched by the loop, with the same
    reads."""
    monkeypatch.setattr(transport_module, "EPOLL", False)
    await _watched_and_read(udp_ports, SOCKETS)


async def _watched_and_read(udp_ports, descriptors: int) -> None:
    """Open SOCKETS sockets: the loop watches ``descriptors`` more, every socket's
    datagrams reach its connection, and closing gives the descriptors back."""
    base = udp_ports(SOCKETS)
    loop = asyncio.get_running_loop()
    watched = len(loop._selector.get_map())
    tr = Transport(urls.parse_all([f"udpin://127.0.0.1:{base}+{SOCKETS}"]),
                   Station(mav_factory()), clock=loop.time)
    await tr.open()
    try:
        assert len(loop._selector.get_map()) == watched + descriptors
        await _send_and_read(tr, base)
    finally:
        tr.close()
    assert len(loop._selector.get_map()) == watched


async def _send_and_read(tr: Transport, base: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        for j in range(SOCKETS):
            tx = Codec(1 + j, 1)
            for k in range(j + 1):
                sock.sendto(tx.encode(tx.mav.heartbeat_encode(2, 12, 0, k, 3)),
                            ("127.0.0.1", base + j))
        for _ in range(200):
            if sum(c.stats.rx_datagrams for c in tr.conns) == SOCKETS * (SOCKETS + 1) // 2:
                break
            await asyncio.sleep(0.005)
        assert [c.stats.rx_datagrams for c in tr.conns] == list(range(1, SOCKETS + 1))
        assert all(c.peers == [sock.getsockname()] for c in tr.conns)
    finally:
        sock.close()



async def test_sockets_not_reached_in_a_turn_come_first_in_the_next(udp_ports, monkeypatch):
    """A budget smaller than the sockets with a backlog: a turn reads the budget, one
    datagram per socket, and the next turn starts with the sockets the first did not
    reach, so every socket is read once in two turns."""
    monkeypatch.setattr(transport_module, "UDP_TURN_BUDGET", SOCKETS // 2)
    base = udp_ports(SOCKETS)
    loop = asyncio.get_running_loop()
    tr = Transport(urls.parse_all([f"udpin://127.0.0.1:{base}+{SOCKETS}"]),
                   Station(mav_factory()), clock=loop.time)
    await tr.open()
    turns: list[list[int]] = []

    def snapshot() -> None:  # runs at the start of each turn: what the last one read
        turns.append([c.stats.rx_datagrams for c in tr.conns])
        if len(turns) < 8:
            loop.call_soon(snapshot)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for j in range(SOCKETS):
            tx = Codec(1 + j, 1)
            for k in range(4):
                sock.sendto(tx.encode(tx.mav.heartbeat_encode(2, 12, 0, k, 3)),
                            ("127.0.0.1", base + j))
        loop.call_soon(snapshot)  # all queued before the loop reads any
        while len(turns) < 8:
            await asyncio.sleep(0)
    finally:
        sock.close()
        tr.close()
    reads = [[b - a for a, b in zip(x, y, strict=True)] for x, y in itertools.pairwise(turns)]
    busy = [r for r in reads if any(r)]
    assert len(busy) >= 2
    assert all(sum(r) <= SOCKETS // 2 and max(r) <= 1 for r in busy)
    first_two = [a + b for a, b in zip(busy[0], busy[1], strict=True)]
    assert first_two == [1] * SOCKETS
