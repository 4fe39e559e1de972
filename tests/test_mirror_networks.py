"""The ground-station mirror of a fleet on several MAVLink networks.

Every network numbers its vehicles from system id 1, and a ground station knows a vehicle
by its system id alone, so the mirror gives the peer one network of its own: up to 254
vehicles renumbered in fleet order (network 0's first), a larger fleet's network 0 as it
is. The peer is pymavlink (``test_mirror.Peer``), the vehicles the emulator on two
networks over UDP.
"""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
from conftest import free_udp_ports, grid_mission
from pymavlink import mavutil
from test_mirror import PEER_SYSID, Peer, peer_port

from commander.dialect import DEFAULT_HOME
from commander.dialect.codec import Codec
from commander.dialect.signing import Signing
from commander.link import urls
from commander.link.ids import vehicle_id
from commander.link.mirror import (
    Mirror,
    MirrorPlan,
    frames_in,
    mirror_plan,
    readdressed,
    renumbered,
    signature_good,
)
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory
from commander.link.urls import ConnectionStringError, parse
from commander.mission import parse_mission
from commander.swarm import RunOptions, SwarmRun
from commander.swarm.emulator import emulator_config
from sitl.fleet import Fleet

mav = mavutil.mavlink
KEY = bytes(range(1, 33))
FLEET = [1, 2, 3, 257, 258, 259]
"""Six vehicles on two networks: system ids 1..3 on each."""


@pytest.fixture
def peer():
    p = Peer(free_udp_ports(1))
    yield p
    p.close()


def grid(n: int, rows: int, seconds: float = 4.0) -> dict:
    return grid_mission(n, rows, f"mirror_networks_{n}", seconds)


# --- the mapping ------------------------------------------------------------------------

def test_a_small_fleet_on_two_networks_is_renumbered_in_fleet_order():
    plan = mirror_plan([0, 0, 1], FLEET)
    assert plan.renumbered and plan.networks == (0, 1) and plan.left_out == ()
    assert plan.shown == {1: 1, 2: 2, 3: 3, 257: 4, 258: 5, 259: 6}
    assert [plan.vehicle(s) for s in (1, 3, 4, 6, 7, 0)] == [1, 3, 257, 259, None, None]
    assert plan.describe() == "network 0: system 1..3 as 1..3; network 1: system 1..3 as 4..6"
    assert plan.runs() == [{"network": 0, "sysids": [1, 3], "shown_as": [1, 3]},
                           {"network": 1, "sysids": [1, 3], "shown_as": [4, 6]}]


def test_one_network_and_a_large_fleet_keep_the_links_system_ids():
    one = mirror_plan([0])
    assert one == MirrorPlan((0,), False) and one.vehicle(7) == 7 and one.shows(7)
    fleet = [vehicle_id(k, 1 + j) for k in range(4) for j in range(250)]
    big = mirror_plan([0, 1, 2, 3], fleet)
    assert not big.renumbered and big.networks == (0,) and big.left_out == (1, 2, 3)
    assert big.shows(250) and not big.shows(vehicle_id(1, 1)) and big.vehicle(5) == 5
    chosen = mirror_plan([0, 1, 2, 3], fleet, networks=[2])
    assert chosen.networks == (2,) and chosen.vehicle(5) == vehicle_id(2, 5)
    assert chosen.shows(vehicle_id(2, 250)) and not chosen.shows(5)


@pytest.mark.parametrize(("links", "vehicles", "networks", "words"), [
    ([0, 1], None, None, "fleet's vehicle ids are needed"),
    ([0, 1], FLEET, [2], "mirror networks: 2 is not a network of the links (0, 1)"),
    ([0, 1], FLEET, ["1"], "mirror networks: '1' is not a network"),
    ([0, 1], FLEET, [1, 1], "mirror networks: network 1 given twice"),
    ([0, 1], FLEET, [], "mirror networks: none given"),
    ([0, 1], [vehicle_id(k, 1 + j) for k in range(2) for j in range(150)], [0, 1],
     "mirror networks: networks [0, 1] hold 300 vehicles, more than the 254"),
])
def test_a_plan_that_cannot_be_shown_is_refused_naming_the_value(links, vehicles, networks,
                                                                 words):
    with pytest.raises(ValueError) as e:
        mirror_plan(links, vehicles, networks)
    assert words in str(e.value)


# --- frames, without sockets ----------------------------------------------------------------

def position(codec: Codec, x: float) -> bytes:
    return codec.encode(codec.mav.local_position_ned_encode(1000, x, 2.0, -3.0, 0.0, 0.0, 0.0))


def test_a_renumbered_frame_is_intact_under_its_new_system_id():
    vehicle = Codec(1, 1)
    frame = position(vehicle, 1.5)
    (got,), dropped, end = frames_in(frame)
    assert got == (frame, 32) and dropped == 0 and end == len(frame)
    (msg,) = Codec(255, 190).decode(renumbered(frame, 4))
    assert msg.get_srcSystem() == 4 and msg.get_srcComponent() == 1 and msg.x == 1.5
    # A signed frame: the signature covers the header, so it goes; the frame stays good.
    signed = Codec(1, 1, signing=Signing(KEY, time.time))
    sframe = position(signed, 2.5)
    assert signature_good(sframe, KEY) and not signature_good(sframe, bytes(32))
    assert not signature_good(frame, KEY)
    out = renumbered(sframe, 5)
    assert len(out) == len(sframe) - 13 and not out[2] & 1
    (msg,) = Codec(255, 190).decode(out)
    assert msg.get_srcSystem() == 5 and msg.x == 2.5
    # MAVLink 1 too.
    v1 = mavutil.mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = bytes(v1.heartbeat_encode(2, 12, 0, 0, 3).pack(v1, force_mavlink1=True))
    (msg,) = Codec(255, 190).decode(renumbered(frames_in(hb)[0][0][0], 6))
    assert msg.get_srcSystem() == 6 and msg.get_type() == "HEARTBEAT"


def test_what_is_not_an_intact_frame_is_counted_and_skipped():
    vehicle = Codec(1, 1)
    a, b = position(vehicle, 1.0), position(vehicle, 2.0)
    corrupt = bytearray(position(vehicle, 3.0))
    corrupt[-5] ^= 0xFF  # a payload byte: bad CRC
    data = b"junk" + a + bytes(corrupt) + b + b[:9]
    got, dropped, end = frames_in(data)
    assert [f for f, _ in got] == [a, b]
    assert dropped == 2 and end == len(data) - 9  # the junk, the bad frame; a tail begun


def test_the_peers_message_is_readdressed_keeping_its_sender():
    gcs = Codec(PEER_SYSID, 190)
    raw = gcs.encode(gcs.mav.command_long_encode(5, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0,
                                                 0, 0, 0))
    (msg,) = Codec(255, 190).decode(raw)
    (out,) = Codec(1, 1).decode(readdressed(msg, 2))
    assert out.target_system == 2 and out.command == mav.MAV_CMD_NAV_LAND
    assert (out.get_srcSystem(), out.get_srcComponent(), out.get_seq()) == (PEER_SYSID, 190, 0)


# --- over sockets ------------------------------------------------------------------------------

async def start(n: int = 6, networks: int = 2, key: bytes | None = None):
    mission = parse_mission(grid(n, 2), source="test")
    base = free_udp_ports(n)
    cfg = emulator_config(mission, base, DEFAULT_HOME, speed=1.0, position_rate=10.0,
                          takeoff_alt=1.5, faults=None, seed=3)
    cfg.networks = networks
    cfg.px4_quirks = False
    cfg.signing_key = key
    fleet = Fleet(cfg)
    await fleet.start()
    groups = cfg.connect_urls()
    station = Station(mav_factory())
    ids = [vehicle_id(k, s) for k, s in cfg.layout()]
    station.expect(ids)
    loop = asyncio.get_running_loop()
    endpoints = [e for g in groups for e in urls.parse(g)]
    tr = Transport(endpoints, station, clock=loop.time,
                   networks=[k for k, g in enumerate(groups) for _ in urls.parse(g)],
                   signing=Signing(key, time.time) if key is not None else None)
    await tr.open()
    assert await tr.wait_for(lambda: len(tr.routes) == n, 10.0), sorted(tr.routes)
    return fleet, station, tr


async def until(predicate, seconds: float = 5.0) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + seconds
    while not predicate() and loop.time() < deadline:
        await asyncio.sleep(0.02)
    return predicate()


def test_the_peer_sees_six_vehicles_and_its_commands_reach_the_right_one(peer):
    async def scenario():
        fleet, station, tr = await start()
        logged: list[tuple[str, dict]] = []
        mirror = Mirror(parse(f"udpout://127.0.0.1:{peer_port(peer)}")[0], read_write=True,
                        log=lambda text, **f: logged.append((text, f)))
        try:
            await mirror.open(tr)
            assert await until(lambda: peer.heard("GLOBAL_POSITION_INT") == set(range(1, 7)))
            shown_at = {s: np.array([(m.lat * 1e-7, m.lon * 1e-7)
                                     for m in peer.got("GLOBAL_POSITION_INT", s)[-10:]])
                        for s in range(1, 7)}
            truth = {v: np.array(station.links[v].telemetry.global_position[:2]) for v in FLEET}
            peer.ask_interval(5)  # vehicle 1:2, system 2 on network 1
            assert await until(lambda: peer.acks(5, mav.MAV_CMD_GET_MESSAGE_INTERVAL))
            peer.ask_interval(0)  # every vehicle shown
            assert await until(lambda: all(peer.acks(s, mav.MAV_CMD_GET_MESSAGE_INTERVAL)
                                           for s in range(1, 7)))
            peer.ask_interval(7)  # nobody
            assert await until(lambda: mirror.stats.dropped >= 1)
            assert await until(lambda: peer.heard("HEARTBEAT") == set(range(1, 7)))
        finally:
            mirror.close()
            tr.close()
            await fleet.stop()
        return mirror, logged, shown_at, truth

    mirror, logged, shown_at, truth = asyncio.run(scenario())
    # System 4 on the peer is vehicle 1:1: its positions, not vehicle 1's (2 m apart).
    for shown, vid in zip(range(1, 7), FLEET, strict=True):
        d = np.max(np.abs(shown_at[shown] - truth[vid]), axis=1)
        assert np.min(d) < 2e-6, (shown, vid, d)
    assert np.max(np.abs(truth[1] - truth[257])) > 1e-5
    # The command to system 5 was answered by 1:2 alone (its ACK renumbered to 5) and by
    # nobody on network 0 (system 2 there answered only the broadcast).
    assert len(peer.acks(5, mav.MAV_CMD_GET_MESSAGE_INTERVAL)) == 2
    assert len(peer.acks(2, mav.MAV_CMD_GET_MESSAGE_INTERVAL)) == 1
    assert mirror.stats.readdressed == 1 and mirror.stats.passed == 2
    assert mirror.stats.renumbered > 0 and mirror.stats.not_mirrored == 0
    texts = [t for t, _ in logged]
    assert texts[0] == ("mirror: 2 MAVLink networks shown to the ground station as one, 6 "
                        "vehicles numbered in fleet order: network 0: system 1..3 as 1..3; "
                        "network 1: system 1..3 as 4..6")
    assert any(t.endswith("passed to vehicle(s) [1:2] (its system 5 in the mirror)")
               for t in texts)
    assert any(t.endswith("passed to vehicle(s) [1, 2, 3, 1:1, 1:2, 1:3]") for t in texts)
    assert any("dropped (no such vehicle)" in t for t in texts)
    s = mirror.summary()
    assert s["numbering"] == "fleet order" and s["networks"] == [0, 1]
    assert s["shown_as"][1] == {"network": 1, "sysids": [1, 3], "shown_as": [4, 6]}
    assert mirror.summary()["passed_by_type"] == {"COMMAND_LONG": 2}


def test_on_signed_links_forged_frames_are_not_shown_and_readdressing_is_refused(peer):
    async def scenario():
        fleet, _, tr = await start(key=KEY)
        logged: list[str] = []
        mirror = Mirror(parse(f"udpout://127.0.0.1:{peer_port(peer)}")[0], read_write=True,
                        log=lambda text, **f: logged.append(text))
        try:
            await mirror.open(tr)
            assert await until(lambda: peer.heard("HEARTBEAT") == set(range(1, 7)))
            # A forger on network 1 claims to be its system 1 (shown as 4), unsigned.
            import socket

            forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            codec = Codec(1, 1)
            port = tr.conns[3].endpoint.port  # network 1's first port
            assert tr.networks[3] == 1
            forger.sendto(position(codec, 99.0), ("127.0.0.1", port))
            forger.close()
            assert await until(lambda: mirror.stats.unsigned >= 1)
            peer.ask_interval(5)
            assert await until(lambda: mirror.stats.refused >= 1)
        finally:
            mirror.close()
            tr.close()
            await fleet.stop()
        return mirror, logged

    mirror, logged = asyncio.run(scenario())
    assert all(m.x != 99.0 for m in peer.got("LOCAL_POSITION_NED", 4))
    assert mirror.stats.renumbered > 0  # the vehicles' own, signed, frames were shown
    assert mirror.stats.passed == 0 and mirror.stats.readdressed == 0
    assert any("MAV_CMD_GET_MESSAGE_INTERVAL from the ground station to system 5 refused: "
               "it is vehicle 1:2 (system 2 on its own network); the links are signed" in t
               for t in logged), logged


class FakeTransport:
    """Only what the mirror reads: the links' networks, the fleet, routes, connections."""

    def __init__(self, networks: list[int], fleet: list[int]):
        self.networks = networks
        self.station = type("S", (), {"expected": set(fleet)})()
        self.routes: dict = {}
        self.conns: list = []
        self.mirror = None
        self.signing = None


def test_a_fleet_too_large_for_one_ground_station_shows_network_0_and_says_so(peer):
    fleet = [vehicle_id(k, 1 + j) for k in range(2) for j in range(150)]
    tr = FakeTransport([0, 1], fleet)
    logged: list[str] = []

    async def scenario():
        mirror = Mirror(parse(f"udpout://127.0.0.1:{peer_port(peer)}")[0],
                        log=lambda text, **f: logged.append(text))
        await mirror.open(tr)
        try:
            mirror.forward(position(Codec(1, 1), 1.0), 0)
            mirror.forward(position(Codec(1, 1), 2.0), 1)
            assert await until(lambda: peer.got("LOCAL_POSITION_NED", 1))
        finally:
            mirror.close()
        return mirror

    mirror = asyncio.run(scenario())
    assert [m.x for m in peer.got("LOCAL_POSITION_NED", 1)] == [1.0]
    assert mirror.stats.not_mirrored == 1 and mirror.stats.forwarded == 1
    assert logged == ["mirror: warning: only network 0 is mirrored (300 vehicles: one ground "
                      "station tells at most 254 apart), its system ids as on its link; "
                      "network(s) 1 not shown"]
    assert mirror.summary()["left_out"] == [1]


def test_a_mirror_that_cannot_be_planned_fails_before_a_socket_opens():
    async def scenario():
        tr = FakeTransport([0, 1], FLEET)
        tr.station.expected = None
        m = Mirror(parse("udpout://127.0.0.1:9")[0])
        with pytest.raises(ConnectionStringError, match="fleet's vehicle ids are needed"):
            await m.open(tr)
        assert m._close is None
        m = Mirror(parse("udpout://127.0.0.1:9")[0], networks=[3])
        with pytest.raises(ConnectionStringError, match="mirror networks: 3 is not"):
            await m.open(FakeTransport([0, 1], FLEET))

    asyncio.run(scenario())


def test_swarm_run_mirrors_a_two_network_fleet_as_six_vehicles(peer, tmp_path):
    mission = parse_mission(grid(6, 2), source="test")

    async def fly():
        base = free_udp_ports(6)
        cfg = emulator_config(mission, base, DEFAULT_HOME, speed=1.0, position_rate=10.0,
                              takeoff_alt=1.5, faults=None, seed=3)
        cfg.networks = 2
        cfg.px4_quirks = False
        fleet = Fleet(cfg)
        await fleet.start()
        try:
            run = SwarmRun(mission, RunOptions(
                connect=[[u] for u in cfg.connect_urls()], display="quiet", out_dir=tmp_path,
                plots=False, mirror=f"udpout://127.0.0.1:{peer_port(peer)}"))
            return await run.run()
        finally:
            await fleet.stop()

    res = asyncio.run(fly())
    assert res.outcome == "completed", res.reason
    six = set(range(1, 7))
    deadline = time.monotonic() + 5.0  # the peer's thread may still be reading
    while time.monotonic() < deadline and not (
            peer.heard("HEARTBEAT") == peer.heard("LOCAL_POSITION_NED") == six):
        time.sleep(0.02)
    assert peer.heard("HEARTBEAT") == peer.heard("LOCAL_POSITION_NED") == six
    summary = json.loads((res.run_dir / "summary.json").read_text())["mirror"]
    assert summary["numbering"] == "fleet order" and summary["renumbered"] > 100
    events = (res.run_dir / "events.jsonl").read_text()
    assert "network 1: system 1..3 as 4..6" in events


# --- without sockets: streams, a chosen network ---------------------------------------------

class FakeConn:
    def __init__(self, kind: str = "udpin", network: int = 0):
        self.endpoint = type("E", (), {"kind": kind})()
        self.network = network
        self.sent: list[tuple[bytes, object]] = []

    def send(self, data: bytes, addr) -> None:
        self.sent.append((data, addr))


def attached(plan: MirrorPlan, tr: FakeTransport | None = None, **kw) -> tuple[Mirror, list]:
    m = Mirror(parse("udpout://127.0.0.1:9")[0], **kw)
    m.plan, m.transport = plan, tr
    sent: list[bytes] = []
    m._send = lambda data, _peer: sent.append(data)
    return m, sent


def test_a_byte_stream_of_a_renumbered_network_is_reassembled():
    m, sent = attached(mirror_plan([0, 1], FLEET))
    conn = FakeConn("tcpout", 1)
    vehicle = Codec(2, 1)
    data = position(vehicle, 1.0) + position(vehicle, 2.0)
    for i in range(0, len(data), 7):  # reads that cut frames anywhere
        m.forward(data[i:i + 7], 1, conn)
    msgs = Codec(255, 190, stream=True).decode(b"".join(sent))
    assert [(x.get_srcSystem(), x.x) for x in msgs] == [(5, 1.0), (5, 2.0)]
    assert m.stats.bad_frames == 0 and m.stats.renumbered == 2
    # A datagram that ends inside a frame is a truncated one: not kept for the next.
    m.forward(data[:20], 1, FakeConn("udpin", 1))
    assert m.stats.bad_frames == 1
    # Network 0's vehicles keep their ids, and their frames go as they are; a system
    # outside the fleet is not shown.
    sent.clear()
    own = position(Codec(3, 1), 4.0)
    m.forward(own + position(Codec(9, 1), 5.0), 0, FakeConn("udpin", 0))
    assert sent == [own] and m.stats.not_shown == 1


def test_a_chosen_network_is_shown_as_it_is_and_commands_reach_its_vehicles():
    tr = FakeTransport([0, 1], FLEET)
    conns = {v: FakeConn("udpin", v // 256) for v in FLEET}
    tr.routes = {v: (c, ("127.0.0.1", 14000 + v)) for v, c in conns.items()}
    m, sent = attached(mirror_plan([0, 1], FLEET, networks=[1]), tr, read_write=True)
    frame = position(Codec(1, 1), 1.0)
    m.forward(frame, 1)
    m.forward(frame, 0)
    assert sent == [frame] and m.stats.not_mirrored == 1
    gcs = Codec(PEER_SYSID, 190)
    land = gcs.encode(gcs.mav.command_long_encode(2, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0,
                                                  0, 0, 0))
    everyone = gcs.encode(gcs.mav.param_request_list_encode(0, 0))
    m.from_peer(land + everyone, ("127.0.0.1", 14550))
    assert conns[258].sent == [(land, ("127.0.0.1", 14258)),
                               (everyone, ("127.0.0.1", 14258))]
    assert not conns[2].sent and not conns[1].sent
    assert all(len(conns[v].sent) == 1 for v in (257, 259))
    assert m.stats.readdressed == 0 and m.stats.passed == 2
