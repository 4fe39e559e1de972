"""The ground-station mirror: the vehicles' MAVLink copied to a peer; its messages held back.

The peer is pymavlink, as MAVProxy and QGroundControl's own test tools use it; it listens
(``udpin``) and the commander sends to it (``--mirror udpout://...``), as with a
QGroundControl on port 14550.
"""

from __future__ import annotations

import asyncio
import io
import math
import re
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import free_udp_ports
from pymavlink import mavutil
from rich.console import Console

from commander.dialect import DEFAULT_HOME
from commander.dialect.codec import Codec
from commander.link.mirror import Mirror
from commander.link.protocol import Station
from commander.link.transport import Transport, mav_factory
from commander.link.urls import Endpoint, parse, parse_all
from commander.mission import load_mission
from commander.swarm import Display, RunOptions, SwarmRun
from commander.swarm.emulator import emulator_config
from sitl.fleet import Fleet

mav = mavutil.mavlink
MISSION = Path(__file__).parent / "missions" / "quick_3.yaml"
PEER_SYSID = 250
"""The peer's own system id: the vehicles' answers to it are addressed to 250, which the
commander's links ignore (their ACKs must name 255 or 0)."""
SPEED = 2.0


class Peer:
    """A pymavlink ground station in a thread: keeps every message by type and sender."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}",
                                               source_system=PEER_SYSID, source_component=190)
        self.msgs: dict[tuple[str, int], list] = defaultdict(list)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            with self.lock:
                self.msgs[(m.get_type(), m.get_srcSystem())].append(m)

    def heard(self, name: str) -> set[int]:
        with self.lock:
            return {s for (n, s), v in self.msgs.items() if n == name and v}

    def got(self, name: str, sysid: int) -> list:
        with self.lock:
            return list(self.msgs.get((name, sysid), []))

    def acks(self, sysid: int, command: int) -> list:
        return [m for m in self.got("COMMAND_ACK", sysid)
                if m.command == command and m.target_system == PEER_SYSID]

    def ask_interval(self, target: int) -> None:
        """A command every vehicle answers and that changes nothing (the interval of its
        position stream)."""
        self.conn.mav.command_long_send(target, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self.conn.close()


@pytest.fixture
def peer():
    p = Peer(free_udp_ports(1))
    yield p
    p.close()


def peer_port(p: Peer) -> int:
    return p.conn.port.getsockname()[1]


# --- the routing rules, without sockets ---------------------------------------------------

class FakeConn:
    def __init__(self):
        self.sent: list[tuple[bytes, object]] = []

    def send(self, data: bytes, addr) -> None:
        self.sent.append((data, addr))


def rig(read_write: bool):
    conns = {s: FakeConn() for s in (1, 2, 3)}
    transport = type("T", (), {})()
    transport.routes = {s: (c, ("127.0.0.1", 14540 + s)) for s, c in conns.items()}
    transport.mirror = None
    logged: list[tuple[str, dict]] = []
    m = Mirror(Endpoint("udpout", "127.0.0.1", 14550), read_write=read_write,
               log=lambda text, **f: logged.append((text, f)))
    m.transport = transport
    sent: list[tuple[bytes, object]] = []
    m._send = lambda data, peer: sent.append((data, peer))
    return m, conns, logged, sent


def encoded(*msgs) -> list[bytes]:
    c = Codec(PEER_SYSID, 190)
    return [c.encode(m) for m in msgs]


def frames(*msgs) -> bytes:
    return b"".join(encoded(*msgs))


def peer_messages():
    p = mav_factory()
    return [
        p.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        p.command_long_encode(2, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0),
        p.param_request_list_encode(3, 1),
        p.command_long_encode(0, 0, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 32, 0, 0, 0, 0, 0, 0),
        p.command_long_encode(9, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0),
    ]


def test_read_only_mirror_drops_and_counts_everything_the_peer_sends():
    m, conns, logged, _ = rig(read_write=False)
    m.from_peer(frames(*peer_messages()), ("127.0.0.1", 14550))
    assert all(not c.sent for c in conns.values())
    assert m.stats.dropped == 5 and m.stats.passed == 0
    assert m.stats.dropped_by_type == {"HEARTBEAT": 1, "COMMAND_LONG": 3,
                                       "PARAM_REQUEST_LIST": 1}
    assert len(logged) == 1 and "MAV_CMD_NAV_LAND" in logged[0][0]  # the first, once
    assert "read-only" in logged[0][0]
    assert m.summary()["dropped"] == 5


def test_read_write_mirror_passes_by_target_system_and_logs_each_command():
    m, conns, logged, _ = rig(read_write=True)
    raw = encoded(*peer_messages())
    m.from_peer(b"".join(raw), ("127.0.0.1", 14550))
    land = raw[1]
    # NAV_LAND to 2 only, raw as sent; PARAM_REQUEST_LIST to 3; target 0 to every vehicle.
    assert conns[2].sent[0][0] == land
    assert len(conns[1].sent) == 1 and len(conns[2].sent) == 2 and len(conns[3].sent) == 2
    assert conns[2].sent[0][1] == ("127.0.0.1", 14542)
    # The heartbeat (no target) and the command to a system that is not ours stay here.
    assert m.stats.passed == 3 and m.stats.dropped == 2
    assert m.stats.dropped_by_type == {"HEARTBEAT": 1, "COMMAND_LONG": 1}
    passed = [f for text, f in logged if "passed" in text]
    assert [f["sysids"] for f in passed] == [[2], [1, 2, 3]]  # commands only, not requests
    assert all(f["src_system"] == PEER_SYSID for f in passed)


def test_every_received_datagram_goes_to_the_peer_unchanged():
    m, _, _, sent = rig(read_write=False)
    data = frames(mav_factory().heartbeat_encode(2, 12, 0, 0, 0))
    m.forward(data)
    m.forward(data[:7])  # a broken datagram is the peer's business, as on the vehicles' link
    assert sent == [(data, ("127.0.0.1", 14550)), (data[:7], ("127.0.0.1", 14550))]
    assert m.stats.forwarded == 2 and m.stats.forwarded_bytes == len(data) + 7
    listening = Mirror(parse("udpin://127.0.0.1:14551")[0])
    listening._send = lambda data, peer: sent.append((data, peer))
    listening.forward(data)  # nobody called in yet
    assert listening.stats.unsent == 1 and listening.stats.forwarded == 0


# --- over sockets: a flight, and a command passed --------------------------------------------

def test_mirror_shows_the_whole_flight_to_the_peer_and_drops_its_command(peer, tmp_path):
    mission = load_mission(MISSION)
    url = f"udpout://127.0.0.1:{peer_port(peer)}"
    # The live table as in a terminal, recorded: the run's wiring of snapshot and drawing.
    console = Console(record=True, width=100, height=30, file=io.StringIO(),
                      force_terminal=True)
    run = SwarmRun(mission, RunOptions(speed=SPEED, display="live", out_dir=tmp_path,
                                       plots=False, mirror=url),
                   display=Display("live", console=console))
    sent_at: list[float] = []

    async def fly():
        async def command_during_flight():
            while run.phase != "mission":
                await asyncio.sleep(0.05)
            peer.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            peer.ask_interval(2)
            sent_at.append(run.now())

        side = asyncio.create_task(command_during_flight())
        try:
            return await run.run()
        finally:
            side.cancel()

    res = asyncio.run(fly())
    assert res.outcome == "completed", res.reason
    assert sent_at, "the mission loop was never reached"
    time.sleep(0.2)  # the last datagrams reach the peer's thread
    assert peer.heard("HEARTBEAT") >= {1, 2, 3}
    assert peer.heard("LOCAL_POSITION_NED") == peer.heard("GLOBAL_POSITION_INT") == {1, 2, 3}
    for s in (1, 2, 3):
        tel = run.station.links[s].telemetry
        # The commander's last position is one the peer was shown too.
        seen = np.array([(m.x, m.y, m.z) for m in peer.got("LOCAL_POSITION_NED", s)[-20:]])
        assert np.min(np.linalg.norm(seen - tel.position, axis=1)) < 1e-4
        glob = np.array([(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                         for m in peer.got("GLOBAL_POSITION_INT", s)[-20:]])
        assert np.min(np.max(np.abs(glob - tel.global_position[:3]), axis=1)) < 1e-6
        assert len(peer.got("LOCAL_POSITION_NED", s)) > 100
    # Read-only: the command never reached vehicle 2 (no ACK came back) and was counted.
    assert not peer.acks(2, mav.MAV_CMD_GET_MESSAGE_INTERVAL)
    summary = res.summary["mirror"]
    assert summary["dropped_by_type"].get("COMMAND_LONG") == 1
    assert summary["dropped_by_type"].get("HEARTBEAT", 0) >= 1
    assert summary["passed"] == 0 and summary["forwarded"] > 300
    events = (res.run_dir / "events.jsonl").read_text()
    assert "MAV_CMD_GET_MESSAGE_INTERVAL from the ground station dropped" in events
    shown = console.export_text()
    assert run.display.draws > 10
    assert "in formation 3/3" in shown and "on slot 3/3" in shown
    dropped = [int(x) for x in re.findall(r"from the ground station (\d+) dropped", shown)]
    assert max(dropped) == summary["dropped"] >= 2  # its heartbeat and its command
    rows = [ln.split() for ln in shown.splitlines() if ln.strip()[:1].isdigit()]
    assert {r[0] for r in rows if r[1] == "OFFBOARD" and "formation" in r} == {"1", "2", "3"}


def test_read_write_mirror_delivers_the_peers_command(peer):
    mission = load_mission(MISSION)
    base = free_udp_ports(mission.n)

    async def scenario():
        fleet = Fleet(emulator_config(mission, base, DEFAULT_HOME, speed=SPEED,
                                      position_rate=10.0, takeoff_alt=1.5, faults=None,
                                      seed=1))
        await fleet.start()
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        station = Station(mav_factory())
        station.expect([1, 2, 3])
        transport = Transport(parse_all([f"udpin://127.0.0.1:{base}+3"]), station,
                              clock=lambda: (loop.time() - t0) * SPEED, speed=SPEED)
        await transport.open()
        logged: list[str] = []
        mirror = Mirror(parse(f"udpout://127.0.0.1:{peer_port(peer)}")[0], read_write=True,
                        log=lambda text, **f: logged.append(text))
        try:
            assert await transport.wait_for(lambda: len(transport.routes) == 3, 5.0)
            await mirror.open(transport)
            deadline = loop.time() + 5.0
            while peer.heard("HEARTBEAT") < {1, 2, 3} and loop.time() < deadline:
                await asyncio.sleep(0.05)
            peer.ask_interval(2)
            peer.ask_interval(0)  # every vehicle
            deadline = loop.time() + 5.0
            while (not all(peer.acks(s, mav.MAV_CMD_GET_MESSAGE_INTERVAL) for s in (1, 2, 3))
                   and loop.time() < deadline):
                await asyncio.sleep(0.05)
        finally:
            mirror.close()
            transport.close()
            await fleet.stop()
        return mirror, logged

    mirror, logged = asyncio.run(scenario())
    assert len(peer.acks(2, mav.MAV_CMD_GET_MESSAGE_INTERVAL)) == 2  # its own and the fleet's
    for s in (1, 3):
        assert len(peer.acks(s, mav.MAV_CMD_GET_MESSAGE_INTERVAL)) == 1
    ack = peer.acks(2, mav.MAV_CMD_GET_MESSAGE_INTERVAL)[0]
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    # The vehicle answered the peer (MESSAGE_INTERVAL for LOCAL_POSITION_NED, 10 Hz).
    iv = [m for m in peer.got("MESSAGE_INTERVAL", 2) if m.message_id == 32]
    assert iv and math.isclose(iv[0].interval_us, 1e5, rel_tol=1e-3)
    assert mirror.stats.passed == 2 and mirror.stats.passed_by_type == {"COMMAND_LONG": 2}
    assert logged[0].endswith("passed to vehicle(s) [2]")
    assert logged[1].endswith("passed to vehicle(s) [1, 2, 3]")


def test_mirror_flags_are_checked_before_anything_flies(capsys):
    from commander import cli

    assert cli.run(["run", str(MISSION), "--mirror-rw"]) == 2
    assert "--mirror-rw needs --mirror URL" in capsys.readouterr().err
    assert cli.run(["run", str(MISSION), "--mirror", "udpout://127.0.0.1:14550+3"]) == 2
    assert "one endpoint, not a range" in capsys.readouterr().err
    assert cli.run(["run", str(MISSION), "--mirror", "carrier-pigeon://x"]) == 2
    assert "--mirror:" in capsys.readouterr().err
